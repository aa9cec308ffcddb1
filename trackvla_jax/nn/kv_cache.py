"""The KV cache of the Qwen2 decoder: keys and values of every layer for incremental decoding.

`KVCache` holds them in ``max_len`` slots, the validity of each slot (so the pads of a prefill stay masked
while decoding) and the per-row next RoPE position; `nn.qwen2.Qwen2.forward_embeds` appends to it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from trackvla_jax._checks import check_positive_int, is_concrete
from trackvla_jax.nn.qwen2_config import Qwen2Config

__all__ = ["KVCache", "check_cache", "init_cache"]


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


def check_cache(cache: KVCache, config: Qwen2Config, batch: int, length: int) -> None:
    """Raise a ValueError naming ``cache`` when it does not fit ``config`` and ``batch`` rows, or has no
    room for ``length`` more tokens (when its length is concrete)."""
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
