"""Test-session settings: CPU only, a session-wide XLA compilation cache, cheaper compiles.

The suite compiles the same environments and models from several files (subprocesses inherit the cache):
a persistent compilation cache in a per-session temporary folder lets every later compile of an
identical computation load the executable instead (set ``JAX_COMPILATION_CACHE_DIR`` to keep one
across sessions). Compile time dominates the suite, so it runs with `trackvla_jax.compile_flags` (the
demo's XLA:CPU flags); subprocesses and notebook kernels inherit both through the environment.
"""

import atexit
import os
import shutil
import tempfile

from hypothesis import HealthCheck, settings

from trackvla_jax import compile_flags

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="trackvla-jax-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
compile_flags.use_fast_cpu_compiles()

settings.register_profile(
    "ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile(
    "dev", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


# Files whose tests take longest on 2 cores (compile-bound; measured with --durations), handed to the
# workers first so that no long file starts last while the other worker idles. Order only: every test runs.
_HEAVY_FIRST = (
    "tests/train/test_dagger.py",
    "tests/test_model.py",
    "tests/sim/test_env.py",
    "tests/test_policy.py",
    "tests/sim/test_wrappers.py",
    "tests/test_sharding.py",
    "tests/sim/test_tasks.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    # a stable sort: the other files keep their order
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))
