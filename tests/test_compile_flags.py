"""`compile_flags`: the CPU compile flags go into XLA_FLAGS only for a CPU process, and the caller's win."""

from trackvla_jax import compile_flags


def test_flags_are_added_for_a_cpu_process_and_the_callers_values_win():
    env = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_backend_optimization_level=3 --xla_dump_to=/tmp/x"}
    assert compile_flags.use_fast_cpu_compiles(env)
    flags = env["XLA_FLAGS"].split()
    assert "--xla_backend_optimization_level=3" in flags and "--xla_dump_to=/tmp/x" in flags
    assert "--xla_backend_optimization_level=2" not in flags
    assert {"--xla_llvm_disable_expensive_passes=true", "--xla_cpu_use_fusion_emitters=false"} <= set(flags)
    before = env["XLA_FLAGS"]
    assert compile_flags.use_fast_cpu_compiles(env) and env["XLA_FLAGS"] == before  # nothing doubled


def test_an_accelerator_process_keeps_xlas_defaults():
    for platforms in ("cuda", "cpu,cuda", "tpu"):
        env = {"JAX_PLATFORMS": platforms}
        assert not compile_flags.use_fast_cpu_compiles(env)
        assert env == {"JAX_PLATFORMS": platforms}
