"""Qwen2 decoder (the language backbone of TrackVLA++) as a Flax NNX module, loadable from HF folders.

The layer math (`nn.decoder`) follows transformers' ``Qwen2ForCausalLM`` with eager attention.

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

KV cache (`nn.kv_cache`). A call with T tokens writes slots [length, length + T) of the cache with
``dynamic_update_slice`` and attends over all slots, masked by validity and slot order. Shapes are static
under ``jit``; see `Qwen2.forward_embeds` for what happens when the cache is full.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from trackvla_jax._checks import check_axis, check_positive_int, check_rank, is_concrete
from trackvla_jax.nn import fp8
from trackvla_jax.nn.decoder import rms_norm, rope_tables, run_layers
from trackvla_jax.nn.kv_cache import KVCache, check_cache, init_cache
from trackvla_jax.nn.loading import (
    Rule,
    SafetensorsFolder,
    load_into,
    read_config,
    transpose,
    write_safetensors,
)
from trackvla_jax.nn.qwen2_config import Qwen2Config

__all__ = [
    "DecoderStack",
    "Qwen2",
    "count_params",
    "from_pretrained",
    "hf_rules",
    "hf_state_dict",
    "save_pretrained",
]

_INIT_STD = 0.02  # std of freshly initialised kernels and embeddings (HF's initializer_range)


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
        self._names = tuple(name for name, _, _ in _LAYER_PARAMS)
        if config.weight_format == "fp8":  # E4M3 kernels with their scales (`nn.fp8`)
            for name in fp8.KERNELS:
                kernel, scale = fp8.quantize(getattr(self, name)[...])
                setattr(self, name, nnx.Param(kernel))
                setattr(self, fp8.scale_name(name), nnx.Param(scale))
            self._names += tuple(fp8.scale_name(name) for name in fp8.KERNELS)

    def arrays(self) -> dict[str, jax.Array]:
        """The stacked parameters as plain arrays, the ``xs`` of the layer scan (with the fp8 format, the
        E4M3 kernels and their ``*_scale`` arrays)."""
        return {name: getattr(self, name)[...] for name in self._names}


def _token_mask(attention_mask, batch: int, length: int) -> jax.Array:
    if attention_mask is None:
        return jnp.ones((batch, length), bool)
    if tuple(np.shape(attention_mask)) != (batch, length):
        raise ValueError(
            f"attention_mask: expected shape {(batch, length)} ([B, T], 1 = keep), "
            f"got {np.shape(attention_mask)}"
        )
    return jnp.asarray(attention_mask) != 0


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
            check_cache(cache, cfg, b, t)
        offset = jnp.zeros((b,), jnp.int32) if cache is None else cache.next_pos
        if positions is None:
            positions = jnp.maximum(offset[:, None] + jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
        elif tuple(np.shape(positions)) != (b, t):
            raise ValueError(f"positions: expected shape {(b, t)} ([B, T] ints), got {np.shape(positions)}")
        positions = jnp.asarray(positions, jnp.int32)
        h = inputs_embeds.astype(cfg.dtype)
        rope = rope_tables(positions, cfg.head_dim, cfg.rope_theta, cfg.dtype)
        stacked = self.layers.arrays()
        if cache is None:
            causal = jnp.tril(jnp.ones((t, t), bool))
            h, _ = run_layers(cfg, stacked, h, rope, mask[:, None, :] & causal, None)
            new_cache = None
        else:
            start = cache.length
            valid = jax.lax.dynamic_update_slice(cache.valid, mask, (0, start))
            query_slot = start + jnp.arange(t)
            causal = jnp.arange(cache.max_len)[None, :] <= query_slot[:, None]
            h, (k, v) = run_layers(
                cfg, stacked, h, rope, valid[:, None, :] & causal, (cache.k, cache.v, start)
            )
            last = jnp.max(jnp.where(mask, positions + 1, 0), axis=1)
            new_cache = KVCache(k=k, v=v, valid=valid, length=start + t, next_pos=jnp.maximum(offset, last))
        h = rms_norm(h, self.norm[...].astype(cfg.dtype), cfg.rms_norm_eps)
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
    if model.config.weight_format != "dense":
        raise ValueError(
            f"model: weight_format {model.config.weight_format!r} has no HF layout; save the dense "
            "parameters it was made from"
        )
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
