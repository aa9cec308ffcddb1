"""The decoder layer of Qwen2 as pure functions on arrays: RMSNorm, rotary embeddings, grouped-query
attention (XLA or cuDNN's fused kernel), the pre-norm layer and the layer stack under ``lax.scan``
(with a KV cache or without). `nn.qwen2.Qwen2` holds the parameters and calls `run_layers`.

One layer, as transformers' ``Qwen2ForCausalLM`` computes it with eager attention:

    h      = E[ids]                                  (or embeddings given by the caller)
    x      = RMSNorm(h);  q, k, v = x Wq + bq, x Wk + bk, x Wv + bv      (no bias on Wo)
    q, k   = RoPE(q, pos), RoPE(k, pos)              (rotate-half form, inv_freq = theta^(-2i/hd))
    h     += softmax(q k^T / sqrt(hd) + mask) v Wo    (GQA: query head j reads kv head j // (H / Kv))
    x      = RMSNorm(h);  h += (silu(x Wg) * (x Wu)) Wd
    out    = RMSNorm(h);  logits = out W^T           (W = E when the head is tied)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.nn import fp8
from trackvla_jax.nn.qwen2_config import Qwen2Config
from trackvla_jax.sharding import constrain_batch

__all__ = ["attention", "layer", "rms_norm", "rope", "rope_tables", "run_layers"]

_NEG = float(np.finfo(np.float32).min)  # score of a masked (query, key) pair, before the softmax


def rms_norm(x: jax.Array, weight: jax.Array, eps: float) -> jax.Array:
    """[..., D] -> [..., D]; statistics in float32, result cast back to x's dtype, then scaled."""
    x32 = x.astype(jnp.float32)
    normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + eps)
    return weight * normed.astype(x.dtype)


def rope_tables(positions: jax.Array, head_dim: int, theta: float, dtype) -> tuple[jax.Array, jax.Array]:
    """int [B, T] -> cos, sin [B, T, hd]: angles in float32, both halves repeat the hd/2 frequencies."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles).astype(dtype), jnp.sin(angles).astype(dtype)


def rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x [B, T, heads, hd] rotated by cos/sin [B, T, hd] (pairs are (i, i + hd/2))."""
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)
    return x * cos[:, :, None, :] + rotated * sin[:, :, None, :]


def attention(q: jax.Array, k: jax.Array, v: jax.Array, allowed: jax.Array, impl: str = "xla") -> jax.Array:
    """Grouped-query attention.

    Args: q [B, T, H, hd]; k, v [B, S, Kv, hd]; allowed bool [B, T, S]; impl as `Qwen2Config.attn_impl`.
    Returns: [B, T, H*hd]. ``"xla"``: scores and softmax in float32; a row with nothing allowed averages
    the values. ``"cudnn"``: the fused kernel, the mask applied as a large negative bias; a single query
    (one-token decoding, scores of only [H, S]) keeps the einsum path.
    """
    b, t, h, hd = q.shape
    if impl == "cudnn" and t > 1:
        # the mask spelled out per head: a [B, 1, T, S] mask is reshaped to [B, H, T, S] inside the kernel's
        # wrapper, which fails once vmap adds a batch axis in front (the vmapped policy step)
        mask = jnp.broadcast_to(allowed[:, None], (b, h, t, k.shape[1]))
        out = jax.nn.dot_product_attention(q, k, v, mask=mask, scale=hd**-0.5, implementation="cudnn")
        return out.reshape(b, t, h * hd)
    kv = k.shape[2]
    q = q.reshape(b, t, kv, h // kv, hd)
    scores = jnp.einsum("btkgd,bskd->bkgts", q, k, preferred_element_type=jnp.float32) * (hd**-0.5)
    scores = jnp.where(allowed[:, None, None], scores, _NEG)
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return jnp.einsum("bkgts,bskd->btkgd", probs, v).reshape(b, t, h * hd)


def layer(config: Qwen2Config, p: dict, h: jax.Array, cos_sin, allowed: jax.Array, kv):
    """One decoder layer on h [B, T, D].

    ``cos_sin``: the `rope_tables` of the tokens' positions. ``kv`` is None (attend within the chunk) or
    ``(k_all, v_all, index, start)``: the cache buffers
    [L, B, M, Kv, hd], this layer's index and the first slot to write. Returns (h, None or (k_all, v_all)).
    """
    h = constrain_batch(h)
    b, t, _ = h.shape
    eps, hd = config.rms_norm_eps, config.head_dim
    x = rms_norm(h, p["attn_norm"], eps)
    qkv = x @ p["qkv_kernel"] + p["qkv_bias"]
    nq, nkv = config.q_dim, config.kv_dim
    q = qkv[..., :nq].reshape(b, t, config.num_attention_heads, hd)
    k = qkv[..., nq : nq + nkv].reshape(b, t, config.num_key_value_heads, hd)
    v = qkv[..., nq + nkv :].reshape(b, t, config.num_key_value_heads, hd)
    q, k = rope(q, *cos_sin), rope(k, *cos_sin)
    if kv is not None:
        k_all, v_all, index, start = kv
        at = (index, 0, start, 0, 0)
        k_all = jax.lax.dynamic_update_slice(k_all, k[None].astype(k_all.dtype), at)
        v_all = jax.lax.dynamic_update_slice(v_all, v[None].astype(v_all.dtype), at)
        k = jax.lax.dynamic_index_in_dim(k_all, index, 0, keepdims=False).astype(h.dtype)
        v = jax.lax.dynamic_index_in_dim(v_all, index, 0, keepdims=False).astype(h.dtype)
        kv = (k_all, v_all)
    h = h + attention(q, k, v, allowed, config.attn_impl) @ p["o_kernel"]
    x = rms_norm(h, p["mlp_norm"], eps)
    gate, up = jnp.split(x @ p["gate_up_kernel"], 2, axis=-1)
    h = h + (jax.nn.silu(gate) * up) @ p["down_kernel"]
    return h, kv


def run_layers(config: Qwen2Config, stacked: dict, h: jax.Array, cos_sin, allowed: jax.Array, cache_kv):
    """Scan `layer` over the stacked parameters. ``cache_kv``: None or (k_all, v_all, start)."""

    def cast(p):  # one layer's weights to the compute dtype; fp8 kernels dequantized (`nn.fp8`)
        return fp8.dequantize_layer(p, h.dtype)

    def maybe_remat(body):
        return jax.checkpoint(body, prevent_cse=False) if config.remat else body

    if cache_kv is None:

        def body(h, p):
            return layer(config, cast(p), h, cos_sin, allowed, None)[0], None

        h, _ = jax.lax.scan(maybe_remat(body), h, stacked, unroll=config.scan_unroll)
        return h, None

    k_all, v_all, start = cache_kv

    def cached_body(carry, xs):
        h, k_all, v_all = carry
        p, index = xs
        h, (k_all, v_all) = layer(config, cast(p), h, cos_sin, allowed, (k_all, v_all, index, start))
        return (h, k_all, v_all), None

    layers = jnp.arange(config.num_hidden_layers, dtype=jnp.int32)
    (h, k_all, v_all), _ = jax.lax.scan(
        maybe_remat(cached_body), (h, k_all, v_all), (stacked, layers), unroll=config.scan_unroll
    )
    return h, (k_all, v_all)
