"""XLA:CPU flags for short CPU jobs, where compiling takes longer than running: the demo and the tests.

    from trackvla_jax import compile_flags
    compile_flags.use_fast_cpu_compiles()    # before JAX starts its backend; returns whether it applied

The LLVM flag skips expensive optimisation passes; CPU fusions go through XLA's classic elemental emitters
instead of the MLIR fusion emitters; LLVM runs at optimisation level 2 instead of 3. On a 2-core CPU they
cut compile times to 0.4-0.7 of XLA's defaults; a train step runs as fast, the simulator's programs
1.2-1.4x slower (`experiments/compile_time.py`, docs/design.md section 9), which a short job gains back
many times over. Results then agree with a run under XLA's defaults only to rounding. The flags are added
to ``XLA_FLAGS`` (one the caller set keeps its value) only when the process will run on the CPU:
``JAX_PLATFORMS=cpu``, or no accelerator plugin installed. This module imports nothing of JAX, so
importing it starts no backend.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import pkgutil
import sys
from collections.abc import MutableMapping

__all__ = ["CPU_FAST_COMPILE", "use_fast_cpu_compiles"]

CPU_FAST_COMPILE = {
    "xla_llvm_disable_expensive_passes": "true",
    "xla_cpu_use_fusion_emitters": "false",
    "xla_backend_optimization_level": "2",
}


def _cpu_only(environ: MutableMapping[str, str]) -> bool:
    """Whether JAX will run on the CPU: ``JAX_PLATFORMS`` names only ``cpu``, or none is named and no
    accelerator plugin (a ``jax_plugins`` module or entry point) is installed."""
    platforms = [p.strip() for p in environ.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    if platforms:
        return platforms == ["cpu"]
    if importlib.metadata.entry_points(group="jax_plugins"):
        return False
    spec = importlib.util.find_spec("jax_plugins")
    return spec is None or not any(pkgutil.iter_modules(spec.submodule_search_locations or []))


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # another JAX layout: assume the worst
        return True


def use_fast_cpu_compiles(environ: MutableMapping[str, str] | None = None) -> bool:
    """Add `CPU_FAST_COMPILE` to ``environ["XLA_FLAGS"]`` (default ``os.environ``) when the process runs
    on the CPU and JAX's backend has not started (it reads the flags once, when it starts); a flag already
    in ``XLA_FLAGS`` keeps the caller's value. Returns whether the flags are in effect for this process."""
    environ = os.environ if environ is None else environ
    if not _cpu_only(environ) or (environ is os.environ and _backend_started()):
        return False
    flags = environ.get("XLA_FLAGS", "")
    for name, value in CPU_FAST_COMPILE.items():
        if f"--{name}=" not in flags:
            flags = f"{flags} --{name}={value}".strip()
    environ["XLA_FLAGS"] = flags
    return True
