"""Test-session settings: CPU only, a session-wide XLA compilation cache, cheaper compiles.

The suite compiles the same environments and models from several files (subprocesses inherit the cache):
a persistent compilation cache in a per-session temporary folder lets every later compile of an
identical computation load the executable instead (set ``JAX_COMPILATION_CACHE_DIR`` to keep one
across sessions). The XLA flags cut compile time, which dominates the suite: the LLVM flag skips
expensive optimisation passes, and CPU fusions go through XLA's classic elemental emitters rather than
the MLIR fusion emitters (a 30-step MJX rollout: 75 s to compile instead of 135-170 s on a loaded 2-core
machine, and it runs no slower); LLVM at optimisation level 2 instead of 3 compiles a batched MJX reset
in ~8 s instead of ~13.5 s (a tiny train step 11.5 s instead of 13.2 s) and runs them as fast. Subprocesses
and notebook kernels inherit both.
"""

import atexit
import os
import shutil
import tempfile

from hypothesis import HealthCheck, settings

os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="trackvla-jax-xla-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
_XLA_FLAGS = {
    "xla_llvm_disable_expensive_passes": "true",
    "xla_cpu_use_fusion_emitters": "false",
    "xla_backend_optimization_level": "2",
}
for _flag, _value in _XLA_FLAGS.items():
    if _flag not in os.environ.get("XLA_FLAGS", ""):  # a value set by the caller wins
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_flag}={_value}").strip()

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
