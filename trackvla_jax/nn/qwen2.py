"""Qwen2 decoder (the language backbone of TrackVLA++) as a Flax NNX module, loadable from HF folders.

The computation follows transformers' ``Qwen2ForCausalLM`` with eager attention:

    h      = E[ids]                                  (or embeddings given by the caller)
    x      = RMSNorm(h);  q, k, v = x Wq + bq, x Wk + bk, x Wv + bv      (no bias on Wo)
    q, k   = RoPE(q, pos), RoPE(k, pos)              (rotate-half form, inv_freq = theta^(-2i/hd))
    h     += softmax(q k^T / sqrt(hd) + mask) v Wo    (GQA: query head j reads kv head j // (H / Kv))
    x      = RMSNorm(h);  h += (silu(x Wg) * (x Wu)) Wd
    out    = RMSNorm(h);  logits = out W^T           (W = E when the head is tied)

Layout. The per-layer parameters are stacked along a leading layer axis (``layers.o_kernel`` is
[L, H*hd, D], ...) and the layers run under ``jax.lax.scan``, so one layer is traced and compiled
whatever the depth. ``Qwen2Config.remat`` wraps the scanned body in ``jax.checkpoint``. Kernels are
stored [in, out]; Wq, Wk, Wv (and their biases) are stored side by side as one ``qkv_kernel``, Wg and
Wu as one ``gate_up_kernel`` (`DecoderStack`); the key map splits and joins them for HF checkpoints.
The LM head (when untied) is stored like the embedding, [V, D].

Precision. Parameters live in ``param_dtype`` and are cast one layer at a time to the compute
``dtype``. RMSNorm statistics, RoPE angles, attention scores and the softmax are float32 (the
normalised value is cast back to the compute dtype before the weight multiplies it, as in HF).
Logits accumulate in float32 and are returned as float32 whatever the compute dtype.

Masks and positions. ``attention_mask`` [B, T] (nonzero = real token) is combined with the causal
mask. When ``positions`` is not given, a token's RoPE position is the number of real tokens before it
in its row, ``cumsum(mask) - 1`` (clipped at 0 for leading pads) plus the cache's per-row next
position. A left-padded prompt therefore gets the same positions as the unpadded prompt, which is what
HF ``generate`` does. Padded positions still produce finite outputs of no meaning; they never reach
real positions.

KV cache. `KVCache` holds keys and values of every layer in ``max_len`` slots, the validity of each
slot (so the pads of a prefill stay masked while decoding) and the per-row next position. A call with
T tokens writes slots [length, length + T) with ``dynamic_update_slice`` and attends over all slots,
masked by validity and slot order. Shapes are static under ``jit``; see `Qwen2.forward_embeds` for
what happens when the cache is full.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from trackvla_jax._checks import check_axis, check_positive_int, check_rank, is_concrete
from trackvla_jax.nn.loading import (
    Rule,
    SafetensorsFolder,
    load_into,
    read_config,
    transpose,
    write_safetensors,
)
from trackvla_jax.nn.vit import ATTENTION_IMPLS

__all__ = [
    "CONFIGS",
    "QWEN2_0_5B",
    "QWEN2_1_5B",
    "QWEN2_7B",
    "DecoderStack",
    "KVCache",
    "Qwen2",
    "Qwen2Config",
    "count_params",
    "from_pretrained",
    "hf_rules",
    "hf_state_dict",
    "init_cache",
    "save_pretrained",
]

_NEG = float(np.finfo(np.float32).min)  # score of a masked (query, key) pair, before the softmax
_INIT_STD = 0.02  # std of freshly initialised kernels and embeddings (HF's initializer_range)


# --------------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class Qwen2Config:
    """Hyper-parameters of a Qwen2 decoder.

    Attributes:
      vocab_size, hidden_size (D), intermediate_size (F), num_hidden_layers (L),
      num_attention_heads (H), num_key_value_heads (Kv, divides H): the architecture.
      head_dim: per-head size (hd, even); ``None`` means ``hidden_size // num_attention_heads``.
      rope_theta: RoPE base.
      rms_norm_eps: RMSNorm epsilon.
      tie_word_embeddings: the LM head reuses the embedding matrix.
      max_position_embeddings: kept from the HF config for reference; nothing here depends on it.
      remat: recompute each layer in the backward pass (``jax.checkpoint`` on the scanned body).
      scan_unroll: layers per iteration of the layer scan (``True``: all of them). Unrolling lets XLA
        see static per-layer weight slices, at the price of compiling every layer.
      attn_impl: ``"xla"`` (explicit einsums, float32 scores) or ``"cudnn"`` (cuDNN's fused attention
        through `jax.nn.dot_product_attention`: NVIDIA GPUs, float16/bfloat16). Not part of a checkpoint.
      dtype: compute dtype. param_dtype: storage dtype of the parameters.
    """

    vocab_size: int
    hidden_size: int
    intermediate_size: int
    num_hidden_layers: int
    num_attention_heads: int
    num_key_value_heads: int
    head_dim: int | None = None
    rope_theta: float = 10000.0
    rms_norm_eps: float = 1e-6
    tie_word_embeddings: bool = False
    max_position_embeddings: int = 32768
    remat: bool = False
    scan_unroll: int | bool = 1
    attn_impl: str = "xla"
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    def __post_init__(self):
        for name in (
            "vocab_size",
            "hidden_size",
            "intermediate_size",
            "num_hidden_layers",
            "num_attention_heads",
            "num_key_value_heads",
        ):
            check_positive_int(name, getattr(self, name))
        if self.head_dim is None:
            if self.hidden_size % self.num_attention_heads:
                raise ValueError(
                    f"head_dim: not given and hidden_size {self.hidden_size} is not a multiple of "
                    f"num_attention_heads {self.num_attention_heads}"
                )
            object.__setattr__(self, "head_dim", self.hidden_size // self.num_attention_heads)
        check_positive_int("head_dim", self.head_dim)
        if self.head_dim % 2:
            raise ValueError(f"head_dim: expected an even size (RoPE rotates halves), got {self.head_dim}")
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(
                f"num_key_value_heads: expected a divisor of num_attention_heads {self.num_attention_heads}, "
                f"got {self.num_key_value_heads}"
            )
        if not isinstance(self.scan_unroll, bool):
            check_positive_int("scan_unroll", self.scan_unroll)
        if self.attn_impl not in ATTENTION_IMPLS:
            raise ValueError(f"attn_impl: expected one of {ATTENTION_IMPLS}, got {self.attn_impl!r}")
        if not self.rope_theta > 0:
            raise ValueError(f"rope_theta: expected a positive base, got {self.rope_theta}")
        if not self.rms_norm_eps >= 0:
            raise ValueError(f"rms_norm_eps: expected >= 0, got {self.rms_norm_eps}")
        object.__setattr__(self, "dtype", jnp.dtype(self.dtype))
        object.__setattr__(self, "param_dtype", jnp.dtype(self.param_dtype))

    @property
    def q_dim(self) -> int:
        return self.num_attention_heads * self.head_dim

    @property
    def kv_dim(self) -> int:
        return self.num_key_value_heads * self.head_dim

    @classmethod
    def from_hf_dict(cls, d: Mapping[str, Any], **overrides) -> Qwen2Config:
        """Read a HF ``config.json`` dict; ``overrides`` (e.g. ``dtype``, ``remat``) replace fields.

        RoPE base: ``rope_parameters["rope_theta"]`` (transformers 5) or top-level ``rope_theta``
        (transformers 4), default 10000. Only the default RoPE type, SiLU and full attention on every
        layer are supported; anything else raises ValueError rather than loading a different model.
        """
        required = (
            "vocab_size",
            "hidden_size",
            "intermediate_size",
            "num_hidden_layers",
            "num_attention_heads",
        )
        absent = [k for k in required if k not in d]
        if absent:
            raise ValueError(f"config: missing required key(s) {absent}")
        act = d.get("hidden_act", "silu")
        if act != "silu":
            raise ValueError(f"config: hidden_act {act!r} is not supported (expected 'silu')")
        if d.get("use_sliding_window"):
            raise ValueError("config: use_sliding_window=true is not supported (full attention only)")
        kinds = set(d.get("layer_types") or ["full_attention"])
        if kinds != {"full_attention"}:
            raise ValueError(f"config: layer_types {sorted(kinds)} not supported (expected 'full_attention')")
        fields = dict(
            vocab_size=d["vocab_size"],
            hidden_size=d["hidden_size"],
            intermediate_size=d["intermediate_size"],
            num_hidden_layers=d["num_hidden_layers"],
            num_attention_heads=d["num_attention_heads"],
            num_key_value_heads=d.get("num_key_value_heads") or d["num_attention_heads"],
            head_dim=d.get("head_dim"),
            rope_theta=_rope_theta(d),
            rms_norm_eps=float(d.get("rms_norm_eps", 1e-6)),
            tie_word_embeddings=bool(d.get("tie_word_embeddings", False)),
            max_position_embeddings=int(d.get("max_position_embeddings", 32768)),
        )
        fields.update(overrides)
        return cls(**fields)

    def to_hf_dict(self) -> dict[str, Any]:
        """The HF ``config.json`` dict of this architecture (transformers-4 style RoPE keys)."""
        return {
            "architectures": ["Qwen2ForCausalLM"],
            "model_type": "qwen2",
            "vocab_size": self.vocab_size,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "num_key_value_heads": self.num_key_value_heads,
            "head_dim": self.head_dim,
            "hidden_act": "silu",
            "rope_theta": self.rope_theta,
            "rms_norm_eps": self.rms_norm_eps,
            "tie_word_embeddings": self.tie_word_embeddings,
            "max_position_embeddings": self.max_position_embeddings,
            "use_sliding_window": False,
        }


def _rope_theta(d: Mapping[str, Any]) -> float:
    params = d.get("rope_parameters")
    if params is not None:
        if "rope_theta" not in params and isinstance(params.get("full_attention"), Mapping):
            params = params["full_attention"]  # per-layer-type form
        kind = params.get("rope_type", params.get("type", "default"))
        theta = params.get("rope_theta", d.get("rope_theta", 10000.0))
    else:
        scaling = d.get("rope_scaling") or {}
        kind = scaling.get("rope_type", scaling.get("type", "default"))
        theta = d.get("rope_theta", 10000.0)
    if kind != "default":
        raise ValueError(f"config: RoPE type {kind!r} is not supported (expected 'default')")
    return float(theta)


# Published sizes (Hugging Face config.json of Qwen/Qwen2-0.5B, Qwen2-1.5B, Qwen2-7B).
QWEN2_0_5B = Qwen2Config(
    vocab_size=151936, hidden_size=896, intermediate_size=4864, num_hidden_layers=24,
    num_attention_heads=14, num_key_value_heads=2, rope_theta=1e6, rms_norm_eps=1e-6,
    tie_word_embeddings=True, max_position_embeddings=131072,
)  # fmt: skip
QWEN2_1_5B = Qwen2Config(
    vocab_size=151936, hidden_size=1536, intermediate_size=8960, num_hidden_layers=28,
    num_attention_heads=12, num_key_value_heads=2, rope_theta=1e6, rms_norm_eps=1e-6,
    tie_word_embeddings=True, max_position_embeddings=131072,
)  # fmt: skip
QWEN2_7B = Qwen2Config(
    vocab_size=152064, hidden_size=3584, intermediate_size=18944, num_hidden_layers=28,
    num_attention_heads=28, num_key_value_heads=4, rope_theta=1e6, rms_norm_eps=1e-6,
    tie_word_embeddings=False, max_position_embeddings=131072,
)  # fmt: skip
CONFIGS: dict[str, Qwen2Config] = {"qwen2-0.5b": QWEN2_0_5B, "qwen2-1.5b": QWEN2_1_5B, "qwen2-7b": QWEN2_7B}


# --------------------------------------------------------------------------------------------------
# KV cache


@struct.dataclass
class KVCache:
    """Keys and values of every layer for incremental decoding (a pytree; all shapes static).

    Attributes:
      k, v: [L, B, max_len, Kv, hd] keys (after RoPE) and values, slot-major.
      valid: bool [B, max_len], True where a slot holds a real (unpadded) token.
      length: int32 [], number of slots written so far (the same for every row).
      next_pos: int32 [B], default RoPE position of each row's next real token.
    """

    k: jax.Array
    v: jax.Array
    valid: jax.Array
    length: jax.Array
    next_pos: jax.Array

    @property
    def batch(self) -> int:
        return self.k.shape[1]

    @property
    def max_len(self) -> int:
        return self.k.shape[2]


def init_cache(config: Qwen2Config, batch: int, max_len: int, dtype=None) -> KVCache:
    """An empty cache for ``batch`` rows of up to ``max_len`` tokens (``dtype``: default compute dtype)."""
    check_positive_int("batch", batch)
    check_positive_int("max_len", max_len)
    shape = (config.num_hidden_layers, batch, max_len, config.num_key_value_heads, config.head_dim)
    dtype = config.dtype if dtype is None else dtype
    return KVCache(
        k=jnp.zeros(shape, dtype),
        v=jnp.zeros(shape, dtype),
        valid=jnp.zeros((batch, max_len), bool),
        length=jnp.zeros((), jnp.int32),
        next_pos=jnp.zeros((batch,), jnp.int32),
    )


# --------------------------------------------------------------------------------------------------
# Parameters

# (stacked parameter, the HF keys under model.layers.{i}. that fill it, joined along the last axis in this
# order; whether they are torch Linear weights [out, in]). q/k/v and gate/up are fused: one matmul each.
_LAYER_PARAMS: tuple[tuple[str, tuple[str, ...], bool], ...] = (
    ("attn_norm", ("input_layernorm.weight",), False),
    ("qkv_kernel", ("self_attn.q_proj.weight", "self_attn.k_proj.weight", "self_attn.v_proj.weight"), True),
    ("qkv_bias", ("self_attn.q_proj.bias", "self_attn.k_proj.bias", "self_attn.v_proj.bias"), False),
    ("o_kernel", ("self_attn.o_proj.weight",), True),
    ("mlp_norm", ("post_attention_layernorm.weight",), False),
    ("gate_up_kernel", ("mlp.gate_proj.weight", "mlp.up_proj.weight"), True),
    ("down_kernel", ("mlp.down_proj.weight",), True),
)


def _part_sizes(config: Qwen2Config, name: str) -> list[int]:
    """Sizes along the last axis of the HF tensors fused into stacked parameter ``name``."""
    if name.startswith("qkv_"):
        return [config.q_dim, config.kv_dim, config.kv_dim]
    if name == "gate_up_kernel":
        return [config.intermediate_size, config.intermediate_size]
    return []


def _normal(rngs: nnx.Rngs, shape: tuple[int, ...], dtype) -> nnx.Param:
    return nnx.Param(_INIT_STD * jax.random.normal(rngs.params(), shape, dtype))


class DecoderStack(nnx.Module):
    """All decoder layers, each parameter stacked on a leading axis of size L.

    Shapes: attn_norm, mlp_norm [L, D]; qkv_kernel [L, D, (H + 2 Kv) hd] and qkv_bias [L, (H + 2 Kv) hd]
    (the q, k and v projections side by side, in that order); o_kernel [L, H*hd, D]; gate_up_kernel
    [L, D, 2F] (gate, then up); down_kernel [L, F, D]. Fusing the projections makes one matmul of each
    group, which matters most when decoding one token (every matmul is a weight-streaming pass).
    """

    def __init__(self, config: Qwen2Config, *, rngs: nnx.Rngs):
        n, d, f, pd = (
            config.num_hidden_layers,
            config.hidden_size,
            config.intermediate_size,
            config.param_dtype,
        )
        q, kv = config.q_dim, config.kv_dim
        self.attn_norm = nnx.Param(jnp.ones((n, d), pd))
        self.qkv_kernel = _normal(rngs, (n, d, q + 2 * kv), pd)
        self.qkv_bias = nnx.Param(jnp.zeros((n, q + 2 * kv), pd))
        self.o_kernel = _normal(rngs, (n, q, d), pd)
        self.mlp_norm = nnx.Param(jnp.ones((n, d), pd))
        self.gate_up_kernel = _normal(rngs, (n, d, 2 * f), pd)
        self.down_kernel = _normal(rngs, (n, f, d), pd)

    def arrays(self) -> dict[str, jax.Array]:
        """The stacked parameters as plain arrays, the ``xs`` of the layer scan."""
        return {name: getattr(self, name)[...] for name, _, _ in _LAYER_PARAMS}


# --------------------------------------------------------------------------------------------------
# Layer math (pure functions on arrays)


def _rms_norm(x: jax.Array, weight: jax.Array, eps: float) -> jax.Array:
    """[..., D] -> [..., D]; statistics in float32, result cast back to x's dtype, then scaled."""
    x32 = x.astype(jnp.float32)
    normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + eps)
    return weight * normed.astype(x.dtype)


def _rope_tables(positions: jax.Array, head_dim: int, theta: float, dtype) -> tuple[jax.Array, jax.Array]:
    """int [B, T] -> cos, sin [B, T, hd]: angles in float32, both halves repeat the hd/2 frequencies."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles).astype(dtype), jnp.sin(angles).astype(dtype)


def _rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x [B, T, heads, hd] rotated by cos/sin [B, T, hd] (pairs are (i, i + hd/2))."""
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)
    return x * cos[:, :, None, :] + rotated * sin[:, :, None, :]


def _attention(q: jax.Array, k: jax.Array, v: jax.Array, allowed: jax.Array, impl: str = "xla") -> jax.Array:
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


def _layer(config: Qwen2Config, p: dict, h: jax.Array, rope, allowed: jax.Array, kv):
    """One decoder layer on h [B, T, D].

    ``kv`` is None (attend within the chunk) or ``(k_all, v_all, layer, start)``: the cache buffers
    [L, B, M, Kv, hd], this layer's index and the first slot to write. Returns (h, None or (k_all, v_all)).
    """
    b, t, _ = h.shape
    eps, hd = config.rms_norm_eps, config.head_dim
    x = _rms_norm(h, p["attn_norm"], eps)
    qkv = x @ p["qkv_kernel"] + p["qkv_bias"]
    nq, nkv = config.q_dim, config.kv_dim
    q = qkv[..., :nq].reshape(b, t, config.num_attention_heads, hd)
    k = qkv[..., nq : nq + nkv].reshape(b, t, config.num_key_value_heads, hd)
    v = qkv[..., nq + nkv :].reshape(b, t, config.num_key_value_heads, hd)
    q, k = _rope(q, *rope), _rope(k, *rope)
    if kv is not None:
        k_all, v_all, layer, start = kv
        at = (layer, 0, start, 0, 0)
        k_all = jax.lax.dynamic_update_slice(k_all, k[None].astype(k_all.dtype), at)
        v_all = jax.lax.dynamic_update_slice(v_all, v[None].astype(v_all.dtype), at)
        k = jax.lax.dynamic_index_in_dim(k_all, layer, 0, keepdims=False).astype(h.dtype)
        v = jax.lax.dynamic_index_in_dim(v_all, layer, 0, keepdims=False).astype(h.dtype)
        kv = (k_all, v_all)
    h = h + _attention(q, k, v, allowed, config.attn_impl) @ p["o_kernel"]
    x = _rms_norm(h, p["mlp_norm"], eps)
    gate, up = jnp.split(x @ p["gate_up_kernel"], 2, axis=-1)
    h = h + (jax.nn.silu(gate) * up) @ p["down_kernel"]
    return h, kv


def _run_layers(config: Qwen2Config, stacked: dict, h: jax.Array, rope, allowed: jax.Array, cache_kv):
    """Scan `_layer` over the stacked parameters. ``cache_kv``: None or (k_all, v_all, start)."""

    def cast(p):
        return jax.tree.map(lambda a: a.astype(h.dtype), p)

    def maybe_remat(body):
        return jax.checkpoint(body, prevent_cse=False) if config.remat else body

    if cache_kv is None:

        def body(h, p):
            return _layer(config, cast(p), h, rope, allowed, None)[0], None

        h, _ = jax.lax.scan(maybe_remat(body), h, stacked, unroll=config.scan_unroll)
        return h, None

    k_all, v_all, start = cache_kv

    def cached_body(carry, xs):
        h, k_all, v_all = carry
        p, layer = xs
        h, (k_all, v_all) = _layer(config, cast(p), h, rope, allowed, (k_all, v_all, layer, start))
        return (h, k_all, v_all), None

    layers = jnp.arange(config.num_hidden_layers, dtype=jnp.int32)
    (h, k_all, v_all), _ = jax.lax.scan(
        maybe_remat(cached_body), (h, k_all, v_all), (stacked, layers), unroll=config.scan_unroll
    )
    return h, (k_all, v_all)


def _token_mask(attention_mask, batch: int, length: int) -> jax.Array:
    if attention_mask is None:
        return jnp.ones((batch, length), bool)
    if tuple(np.shape(attention_mask)) != (batch, length):
        raise ValueError(
            f"attention_mask: expected shape {(batch, length)} ([B, T], 1 = keep), "
            f"got {np.shape(attention_mask)}"
        )
    return jnp.asarray(attention_mask) != 0


def _check_cache(cache: KVCache, config: Qwen2Config, batch: int, length: int) -> None:
    want = (config.num_hidden_layers, batch, config.num_key_value_heads, config.head_dim)
    got = tuple(cache.k.shape[i] for i in (0, 1, 3, 4)) if cache.k.ndim == 5 else None
    if got != want:
        raise ValueError(
            f"cache: expected k/v [L, B, max_len, Kv, hd] with (L, B, Kv, hd) = {want}, got {cache.k.shape}"
        )
    if length > cache.max_len:
        raise ValueError(f"cache: {length} tokens do not fit a cache of max_len {cache.max_len}")
    if is_concrete(cache.length) and int(cache.length) + length > cache.max_len:
        raise ValueError(
            f"cache: holds {int(cache.length)} of {cache.max_len} slots, no room for {length} more tokens"
        )


# --------------------------------------------------------------------------------------------------
# Module


class Qwen2(nnx.Module):
    """Qwen2 causal language model.

    Parameters: ``embed_tokens`` [V, D]; ``layers`` (`DecoderStack`, stacked over L); ``norm`` [D];
    ``lm_head`` [V, D] when the head is untied (``None`` when tied).
    """

    def __init__(self, config: Qwen2Config, *, rngs: nnx.Rngs):
        self.config = config
        pd = config.param_dtype
        self.embed_tokens = _normal(rngs, (config.vocab_size, config.hidden_size), pd)
        self.layers = DecoderStack(config, rngs=rngs)
        self.norm = nnx.Param(jnp.ones((config.hidden_size,), pd))
        self.lm_head = (
            None if config.tie_word_embeddings else _normal(rngs, (config.vocab_size, config.hidden_size), pd)
        )

    # ---- pieces a multimodal model combines

    def embed(self, input_ids: jax.Array) -> jax.Array:
        """int [...] -> [..., D], compute dtype. Out-of-range ids raise when concrete, give NaN under jit."""
        ids = jnp.asarray(input_ids)
        if not jnp.issubdtype(ids.dtype, jnp.integer):
            raise ValueError(f"input_ids: expected integer token ids, got dtype {ids.dtype}")
        if is_concrete(ids) and ids.size:
            lo, hi = int(np.min(np.asarray(ids))), int(np.max(np.asarray(ids)))
            if lo < 0 or hi >= self.config.vocab_size:
                raise ValueError(
                    f"input_ids: expected ids in [0, {self.config.vocab_size}), got range [{lo}, {hi}]"
                )
        return jnp.take(self.embed_tokens[...], ids, axis=0, mode="fill").astype(self.config.dtype)

    def lm_head_weight(self) -> jax.Array:
        """[V, D]: the LM head matrix (the embedding matrix when tied), in the storage dtype."""
        return self.embed_tokens[...] if self.lm_head is None else self.lm_head[...]

    def logits(self, hidden: jax.Array, rows: slice | jax.Array | None = None) -> jax.Array:
        """[..., D] -> float32 [..., V]; with ``rows`` (a slice or int [R]) only those vocabulary rows."""
        check_axis("hidden", hidden, -1, self.config.hidden_size, "[..., D] with D = hidden_size")
        w = self.lm_head_weight()
        if rows is not None:
            if not isinstance(rows, slice):
                rows = jnp.asarray(rows)
                check_rank("rows", rows, 1, "a slice or int [R] of vocabulary rows")
            w = w[rows]
        dtype = self.config.dtype
        return jnp.einsum(
            "...d,vd->...v", hidden.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32
        )

    def init_cache(self, batch: int, max_len: int, dtype=None) -> KVCache:
        """An empty `KVCache` (see `init_cache`)."""
        return init_cache(self.config, batch, max_len, dtype)

    # ---- forward passes

    def forward_embeds(
        self,
        inputs_embeds: jax.Array,
        attention_mask: jax.Array | None = None,
        positions: jax.Array | None = None,
        cache: KVCache | None = None,
    ) -> tuple[jax.Array, KVCache | None]:
        """Run the decoder on embeddings.

        Args:
          inputs_embeds: [B, T, D].
          attention_mask: bool/int [B, T], nonzero = real token; ``None`` = all real.
          positions: int [B, T] RoPE positions; ``None`` = count of real tokens before each token (plus
            ``cache.next_pos``), see the module docstring.
          cache: `KVCache` to append the T tokens to (slots ``[cache.length, cache.length + T)``), or None.
        Returns:
          (hidden [B, T, D] after the final norm, in the compute dtype; the updated cache or None).

        A cache without room raises ValueError when its length is concrete; under ``jit`` the write
        position is clamped by ``dynamic_update_slice`` instead and the result is wrong, so size
        ``max_len`` for prompt plus generated tokens.
        """
        cfg = self.config
        check_rank("inputs_embeds", inputs_embeds, 3, "[B, T, D]")
        check_axis("inputs_embeds", inputs_embeds, -1, cfg.hidden_size, "[B, T, D] with D = hidden_size")
        b, t, _ = inputs_embeds.shape
        mask = _token_mask(attention_mask, b, t)
        if cache is not None:
            _check_cache(cache, cfg, b, t)
        offset = jnp.zeros((b,), jnp.int32) if cache is None else cache.next_pos
        if positions is None:
            positions = jnp.maximum(offset[:, None] + jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
        elif tuple(np.shape(positions)) != (b, t):
            raise ValueError(f"positions: expected shape {(b, t)} ([B, T] ints), got {np.shape(positions)}")
        positions = jnp.asarray(positions, jnp.int32)
        h = inputs_embeds.astype(cfg.dtype)
        rope = _rope_tables(positions, cfg.head_dim, cfg.rope_theta, cfg.dtype)
        stacked = self.layers.arrays()
        if cache is None:
            causal = jnp.tril(jnp.ones((t, t), bool))
            h, _ = _run_layers(cfg, stacked, h, rope, mask[:, None, :] & causal, None)
            new_cache = None
        else:
            start = cache.length
            valid = jax.lax.dynamic_update_slice(cache.valid, mask, (0, start))
            query_slot = start + jnp.arange(t)
            causal = jnp.arange(cache.max_len)[None, :] <= query_slot[:, None]
            h, (k, v) = _run_layers(
                cfg, stacked, h, rope, valid[:, None, :] & causal, (cache.k, cache.v, start)
            )
            last = jnp.max(jnp.where(mask, positions + 1, 0), axis=1)
            new_cache = KVCache(k=k, v=v, valid=valid, length=start + t, next_pos=jnp.maximum(offset, last))
        h = _rms_norm(h, self.norm[...].astype(cfg.dtype), cfg.rms_norm_eps)
        return h, new_cache

    def forward(
        self,
        input_ids: jax.Array,
        attention_mask: jax.Array | None = None,
        positions: jax.Array | None = None,
        cache: KVCache | None = None,
    ) -> tuple[jax.Array, KVCache | None]:
        """int [B, T] -> (float32 logits [B, T, V], updated cache or None); arguments as `forward_embeds`."""
        check_rank("input_ids", input_ids, 2, "[B, T] token ids")
        hidden, cache = self.forward_embeds(self.embed(input_ids), attention_mask, positions, cache)
        return self.logits(hidden), cache

    def __call__(self, input_ids: jax.Array, attention_mask=None, positions=None) -> jax.Array:
        """int [B, T] -> float32 logits [B, T, V] (no cache)."""
        return self.forward(input_ids, attention_mask, positions)[0]

    # ---- vocabulary growth

    def resize_vocab(self, new_size: int, rng: jax.Array, std: float = _INIT_STD) -> Qwen2:
        """A new model with ``new_size`` vocabulary rows; this one is left untouched.

        Existing rows are kept (truncated when shrinking); added rows of the embedding and, if untied,
        of the LM head are drawn from N(0, std^2) with ``rng`` (a JAX PRNG key).
        """
        check_positive_int("new_size", new_size)
        config = dataclasses.replace(self.config, vocab_size=new_size)
        new = nnx.eval_shape(lambda: Qwen2(config, rngs=nnx.Rngs(0)))
        nnx.update(new.layers, nnx.state(self.layers))
        new.norm.set_value(self.norm.get_value())
        k_embed, k_head = jax.random.split(rng)
        new.embed_tokens.set_value(_resize_rows(self.embed_tokens.get_value(), new_size, k_embed, std))
        if self.lm_head is not None:
            new.lm_head.set_value(_resize_rows(self.lm_head.get_value(), new_size, k_head, std))
        return new


def _resize_rows(w: jax.Array, n: int, key: jax.Array, std: float) -> jax.Array:
    if n <= w.shape[0]:
        return w[:n]
    extra = std * jax.random.normal(key, (n - w.shape[0], w.shape[1]), jnp.float32)
    return jnp.concatenate([w, extra.astype(w.dtype)], axis=0)


# --------------------------------------------------------------------------------------------------
# Checkpoints and sizes

_IGNORED_KEYS = (r"rotary_emb\.inv_freq$",)


def hf_rules(config: Qwen2Config) -> list[Rule]:
    """The key map from a HF ``Qwen2ForCausalLM`` checkpoint to this module's parameters."""
    rules = [Rule("embed_tokens", "model.embed_tokens.weight")]
    for name, keys, is_linear in _LAYER_PARAMS:
        source = tuple(f"model.layers.{{i}}.{k}" for k in keys)
        rules.append(Rule(f"layers.{name}", source, transpose if is_linear else None))
    rules.append(Rule("norm", "model.norm.weight"))
    if not config.tie_word_embeddings:
        rules.append(Rule("lm_head", "lm_head.weight"))
    return rules


def from_pretrained(
    path: str | os.PathLike,
    dtype=jnp.float32,
    *,
    param_dtype=None,
    remat: bool = False,
    attn_impl: str = "xla",
) -> Qwen2:
    """Load a HF Qwen2 folder (``config.json`` + ``model.safetensors`` or a sharded index).

    The module is built abstractly (``nnx.eval_shape``) and filled one tensor at a time, so no second
    copy of the weights is made. ``dtype`` is the compute dtype and, unless ``param_dtype`` is given,
    the storage dtype. A tied checkpoint may carry ``lm_head.weight``; it is skipped (the embedding
    is the head, as in HF). ``attn_impl``: see `Qwen2Config` (``"cudnn"`` on NVIDIA GPUs). Raises
    `KeyMismatchError` for missing/unexpected/mis-shaped keys and `CheckpointError` for unreadable files.
    """
    config = Qwen2Config.from_hf_dict(
        read_config(path),
        dtype=dtype,
        param_dtype=dtype if param_dtype is None else param_dtype,
        remat=remat,
        attn_impl=attn_impl,
    )
    reader = SafetensorsFolder(path)
    model = nnx.eval_shape(lambda: Qwen2(config, rngs=nnx.Rngs(0)))
    ignore = list(_IGNORED_KEYS) + ([r"^lm_head\.weight$"] if config.tie_word_embeddings else [])
    return load_into(model, reader, hf_rules(config), dtype=config.param_dtype, ignore=ignore)


def hf_state_dict(model: Qwen2) -> dict[str, np.ndarray]:
    """The model's parameters under HF names and layouts (host numpy arrays)."""
    out = {"model.embed_tokens.weight": np.asarray(model.embed_tokens[...])}
    for name, keys, is_linear in _LAYER_PARAMS:
        stacked = np.asarray(getattr(model.layers, name)[...])
        cuts = np.cumsum(_part_sizes(model.config, name))[:-1]
        for i, w in enumerate(stacked):
            for key, part in zip(keys, np.split(w, cuts, axis=-1), strict=True):
                out[f"model.layers.{i}.{key}"] = np.ascontiguousarray(part.T if is_linear else part)
    out["model.norm.weight"] = np.asarray(model.norm[...])
    if model.lm_head is not None:
        out["lm_head.weight"] = np.asarray(model.lm_head[...])
    return out


def save_pretrained(model: Qwen2, path: str | os.PathLike) -> None:
    """Write ``config.json`` and ``model.safetensors`` that `from_pretrained` (and transformers) read."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(model.config.to_hf_dict(), indent=2))
    write_safetensors(path / "model.safetensors", hf_state_dict(model), {"format": "pt"})


def count_params(config: Qwen2Config) -> int:
    """Number of parameters (tied head counted once), from shapes only: nothing is allocated."""
    abstract = nnx.eval_shape(lambda: Qwen2(config, rngs=nnx.Rngs(0)))
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(nnx.state(abstract, nnx.Param)))
