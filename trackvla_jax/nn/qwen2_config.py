"""Hyper-parameters of a Qwen2 decoder, read from and written to Hugging Face ``config.json`` dicts, and
the published sizes (Qwen2-0.5B, 1.5B, 7B).

    cfg = QWEN2_7B                       # or Qwen2Config.from_hf_dict(json.load(open(".../config.json")))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

from trackvla_jax._checks import check_positive_int
from trackvla_jax.nn.fp8 import WEIGHT_FORMATS
from trackvla_jax.nn.vit import ATTENTION_IMPLS

__all__ = ["CONFIGS", "QWEN2_0_5B", "QWEN2_1_5B", "QWEN2_7B", "Qwen2Config"]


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
      weight_format: ``"dense"`` (the decoder kernels in ``param_dtype``) or ``"fp8"`` (E4M3 with one
        scale per output channel, `nn.fp8`; inference only, made from dense parameters).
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
    weight_format: str = "dense"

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
        if self.weight_format not in WEIGHT_FORMATS:
            raise ValueError(f"weight_format: expected one of {WEIGHT_FORMATS}, got {self.weight_format!r}")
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
