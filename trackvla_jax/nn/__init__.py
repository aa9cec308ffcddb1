"""Flax NNX backbones (Qwen2, SigLIP, DINOv2) and their Hugging Face safetensors loaders."""

from __future__ import annotations

import jax

__all__ = ["GPU_COMPILER_OPTIONS", "compiler_options"]

# Every matmul to cuBLAS rather than XLA's Triton GEMM fusions. At the backbones' inference shapes
# the Triton fusions, which take the layer-scan's weight slices into their kernels, are the slower
# choice: Qwen2-7B in bfloat16 on one H200, 800-token prefill 29.5 -> 24.8 ms and one-token decode
# 11.1 -> 6.8 ms (experiments/profile_qwen2.py, results/qwen2_profile_nvidia_h200.json).
GPU_COMPILER_OPTIONS: dict[str, bool] = {"xla_gpu_enable_triton_gemm": False}


def compiler_options(backend: str | None = None) -> dict[str, bool]:
    """XLA options for compiling backbone code on ``backend`` (default: JAX's default backend).

    Use as ``jax.jit(fn, compiler_options=compiler_options())`` or ``lowered.compile(...)``. Returns a
    copy of `GPU_COMPILER_OPTIONS` on ``"gpu"``/``"cuda"``/``"rocm"`` and ``{}`` elsewhere.
    """
    backend = jax.default_backend() if backend is None else backend
    if not isinstance(backend, str):
        raise ValueError(f"backend: expected a platform name such as 'gpu' or 'cpu', got {backend!r}")
    return dict(GPU_COMPILER_OPTIONS) if backend.lower() in ("gpu", "cuda", "rocm") else {}
