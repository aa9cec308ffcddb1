"""fp8 (E4M3) storage of the decoder's kernels for inference, one float32 scale per output channel.

    q, scale = quantize(w)                 # w [..., in, out] -> E4M3 [..., in, out], float32 [..., out]
    w_approx = dequantize(q, scale, jnp.bfloat16)

A kernel's output channel j keeps ``scale[j] = max_i |w[i, j]| / 448`` (448: E4M3's largest finite value),
so its largest weight is stored exactly and every other one within E4M3's half-step: a relative error of
at most 2^-4 for normal values, and an absolute one of at most 2^-10 scale[j] in the subnormal range
(``docs/design.md``, section 10). Only the four stacked decoder kernels are stored this way (``KERNELS``);
norms, biases, embeddings and the LM head stay in the compute dtype. A model stored in fp8 is for
inference: it is made from trained dense parameters (`quantize_stack`), never trained itself.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from trackvla_jax._checks import is_concrete

__all__ = [
    "E4M3",
    "E4M3_MAX",
    "KERNELS",
    "WEIGHT_FORMATS",
    "dequantize",
    "dequantize_layer",
    "is_fp8",
    "quantize",
    "quantize_stack",
    "scale_name",
]

E4M3 = jnp.float8_e4m3fn
E4M3_MAX = float(jnp.finfo(E4M3).max)  # 448
KERNELS = ("qkv_kernel", "o_kernel", "gate_up_kernel", "down_kernel")
WEIGHT_FORMATS = ("dense", "fp8")


def scale_name(kernel: str) -> str:
    """The name of a stored kernel's scale: ``"qkv_kernel"`` -> ``"qkv_scale"``."""
    return kernel.removesuffix("_kernel") + "_scale"


def is_fp8(x) -> bool:
    return jnp.dtype(x.dtype) == jnp.dtype(E4M3)


def quantize(w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """w [..., in, out] (any float dtype) -> (E4M3 [..., in, out], float32 scale [..., out]).

    An all-zero output channel gets scale 1 (and zero weights); non-finite weights raise when concrete.
    """
    if w.ndim < 2 or not jnp.issubdtype(w.dtype, jnp.floating) or is_fp8(w):
        raise ValueError(f"w: expected a float kernel [..., in, out] of rank >= 2, got {w.dtype}{w.shape}")
    w32 = w.astype(jnp.float32)
    if is_concrete(w32) and not bool(jnp.all(jnp.isfinite(w32))):
        raise ValueError("w: expected finite weights, got NaN or inf")
    amax = jnp.max(jnp.abs(w32), axis=-2)
    scale = jnp.where(amax > 0, amax / E4M3_MAX, 1.0)
    q = jnp.clip(w32 / scale[..., None, :], -E4M3_MAX, E4M3_MAX).astype(E4M3)
    return q, scale


def dequantize(q: jax.Array, scale: jax.Array, dtype) -> jax.Array:
    """E4M3 [..., in, out] and scale [..., out] -> [..., in, out] in ``dtype`` (product in float32)."""
    if not is_fp8(q):
        raise ValueError(f"q: expected an E4M3 kernel, got dtype {q.dtype}")
    want = (*q.shape[:-2], q.shape[-1])
    if tuple(scale.shape) != want:
        raise ValueError(f"scale: expected shape {want} ([..., out]), got {tuple(scale.shape)}")
    return (q.astype(jnp.float32) * scale.astype(jnp.float32)[..., None, :]).astype(dtype)


def dequantize_layer(p: dict, dtype) -> dict:
    """One decoder layer's arrays (the ``xs`` of the layer scan) -> every array in ``dtype``: E4M3
    kernels are dequantized with their scales, and the scales dropped."""
    out = {}
    for name, a in p.items():
        if name in KERNELS and is_fp8(a):
            out[name] = dequantize(a, p[scale_name(name)], dtype)
        elif not name.endswith("_scale"):
            out[name] = a.astype(dtype)
    return out


def quantize_stack(arrays: dict) -> dict:
    """A decoder stack's dense arrays (``DecoderStack.arrays``, or its entry of
    ``nnx.State.to_pure_dict``) -> the same with each of ``KERNELS`` in E4M3 and its scale beside it."""
    missing = [k for k in KERNELS if k not in arrays]
    if missing:
        raise ValueError(f"arrays: expected a decoder stack holding {KERNELS}, missing {missing}")
    out = dict(arrays)
    for k in KERNELS:
        out[k], out[scale_name(k)] = quantize(jnp.asarray(arrays[k]))
    return out
