"""DINOv2 (with or without register tokens) in Flax NNX, numerically matching ``transformers.Dinov2Model``
and ``transformers.Dinov2WithRegistersModel``.

Forward: patch embedding, a CLS token, position embeddings for CLS + patches (the patch part
bicubic-resized in float32 when the image's patch grid is not the native one), optional register tokens
inserted after CLS (they get no position embedding), pre-LN layers with LayerScale and a GELU MLP or a
SwiGLU FFN (giant), run with one `jax.lax.scan`, and the final ``layernorm`` (HF's ``last_hidden_state``).

The two HF models resize position embeddings differently: ``Dinov2Model`` with the plain bicubic kernel,
``Dinov2WithRegistersModel`` with ``antialias=True``; ``Dinov2Config.interpolate_antialias`` records which
(set from ``model_type`` by `Dinov2Config.from_hf_dict`).

Checkpoint names: the Hub files (and ``save_pretrained``) use the original names
(``attention.attention.query``, ``attention.output.dense``, a fused ``mlp.weights_in`` for SwiGLU);
transformers 5 renames them in memory (``attention.q_proj``, ``mlp.gate_proj``/``up_proj``/``down_proj``).
`from_pretrained` reads either.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
from flax import nnx

from trackvla_jax.nn import vit
from trackvla_jax.nn.interpolate import interpolate_grid
from trackvla_jax.nn.loading import Rule, SafetensorsFolder, load_into, read_config, transpose

__all__ = ["CONFIGS", "Dinov2", "Dinov2Config", "count_params", "from_pretrained"]


@dataclasses.dataclass(frozen=True)
class Dinov2Config(vit.PatchGridConfig):
    """Sizes of a DINOv2 backbone. Defaults are those of transformers' ``Dinov2Config``.

    ``num_register_tokens`` > 0 and ``interpolate_antialias`` describe the with-registers variant;
    ``use_mask_token`` only decides whether the (pre-training) mask token parameter exists.
    ``attn_impl`` picks the attention kernel (`vit.dot_attention`); it is not part of the checkpoint.
    """

    hidden_size: int = 768
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    mlp_ratio: float = 4
    hidden_act: str = "gelu"
    layer_norm_eps: float = 1e-6
    image_size: int = 224
    patch_size: int = 14
    num_channels: int = 3
    qkv_bias: bool = True
    layerscale_value: float = 1.0
    use_swiglu_ffn: bool = False
    use_mask_token: bool = True
    num_register_tokens: int = 0
    interpolate_antialias: bool = False
    attn_impl: str = "xla"

    def __post_init__(self):
        self._check_vit()
        if self.num_register_tokens < 0:
            raise ValueError(f"num_register_tokens: expected >= 0, got {self.num_register_tokens}")

    @property
    def ffn_hidden(self) -> int:
        """Hidden width of the FFN: ``int(D * mlp_ratio)``; for SwiGLU two thirds of it, rounded up to a
        multiple of 8."""
        hidden = int(self.hidden_size * self.mlp_ratio)
        return (int(hidden * 2 / 3) + 7) // 8 * 8 if self.use_swiglu_ffn else hidden

    @classmethod
    def from_hf_dict(cls, d: dict, **overrides) -> Dinov2Config:
        """From a HF ``config.json`` dict (``model_type`` ``dinov2`` or ``dinov2_with_registers``)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"interpolate_antialias", "attn_impl"}
        kwargs = {k: v for k, v in d.items() if k in names}
        if d.get("model_type") == "dinov2_with_registers":
            kwargs.setdefault("num_register_tokens", 4)  # that config's defaults
            kwargs.setdefault("patch_size", 16)
            kwargs["use_mask_token"] = True  # the with-registers model always has one
            kwargs["interpolate_antialias"] = True
        else:
            kwargs.pop("num_register_tokens", None)
        kwargs.update(overrides)
        return cls(**kwargs)


def _named(
    hidden: int, layers: int, heads: int, registers: bool = False, swiglu: bool = False
) -> Dinov2Config:
    return Dinov2Config(
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        image_size=518,
        use_swiglu_ffn=swiglu,
        num_register_tokens=4 if registers else 0,
        interpolate_antialias=registers,
    )


_SIZES = {"small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16), "giant": (1536, 40, 24)}

#: Named configs, keyed by the Hugging Face repository name (``facebook/<name>``).
CONFIGS: dict[str, Dinov2Config] = {
    **{f"dinov2-{k}": _named(*v, swiglu=k == "giant") for k, v in _SIZES.items()},
    **{
        f"dinov2-with-registers-{k}": _named(*v, registers=True, swiglu=k == "giant")
        for k, v in _SIZES.items()
    },
}


class LayerScale(nnx.Module):
    """Per-channel scale ``x * gamma``, ``gamma [D]``."""

    def __init__(self, dim: int, value: float, *, dtype):
        self.gamma = nnx.Param(jnp.full((dim,), value, dtype))

    def __call__(self, x: jax.Array) -> jax.Array:
        return x * self.gamma[...]


class Block(nnx.Module):
    """``x + ls1(attn(norm1(x)))`` then ``x + ls2(ffn(norm2(x)))``. ``[B, T, D] -> [B, T, D]``."""

    def __init__(self, cfg: Dinov2Config, *, dtype, rngs: nnx.Rngs):
        d = cfg.hidden_size
        self.norm1 = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)
        self.attn = vit.SelfAttention(
            d, cfg.num_attention_heads, qkv_bias=cfg.qkv_bias, impl=cfg.attn_impl, dtype=dtype, rngs=rngs
        )
        self.ls1 = LayerScale(d, cfg.layerscale_value, dtype=dtype)
        self.norm2 = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)
        if cfg.use_swiglu_ffn:
            self.mlp = vit.SwiGLU(d, cfg.ffn_hidden, dtype=dtype, rngs=rngs)
        else:
            self.mlp = vit.Mlp(d, cfg.ffn_hidden, cfg.hidden_act, dtype=dtype, rngs=rngs)
        self.ls2 = LayerScale(d, cfg.layerscale_value, dtype=dtype)

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class Dinov2(nnx.Module):
    """DINOv2 backbone.

    ``__call__(images [B, H, W, C], masked=None) -> last_hidden_state [B, 1 + R + P, D]``: the CLS token,
    ``R = cfg.num_register_tokens`` registers, then ``P = (H/p) * (W/p)`` patch tokens in row-major order,
    after the final LayerNorm. ``masked`` (optional bool ``[B, P]``) replaces those patch embeddings by
    the mask token before position embeddings are added (needs ``cfg.use_mask_token``).

    ``H`` and ``W`` must be multiples of the patch size (or both ``cfg.image_size``); other grids than the
    native one use resized position embeddings, as HF does. Parameters are stored in ``dtype``.
    """

    def __init__(self, cfg: Dinov2Config, *, dtype=jnp.float32, remat: bool = False, rngs: nnx.Rngs):
        self.cfg, self.remat = cfg, remat
        d = cfg.hidden_size
        init = nnx.initializers.truncated_normal(0.02)
        self.patch = vit.PatchEmbed(cfg.patch_size, cfg.num_channels, d, dtype=dtype, rngs=rngs)
        self.cls_token = nnx.Param(init(rngs.params(), (1, d), dtype))
        self.registers = (
            nnx.Param(jnp.zeros((cfg.num_register_tokens, d), dtype)) if cfg.num_register_tokens else None
        )
        self.mask_token = nnx.Param(jnp.zeros((1, d), dtype)) if cfg.use_mask_token else None
        self.pos_embed = nnx.Param(init(rngs.params(), (1 + cfg.num_patches, d), dtype))
        self.layers = vit.stacked(lambda r: Block(cfg, dtype=dtype, rngs=r), cfg.num_hidden_layers, rngs)
        self.norm = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)

    @property
    def num_prefix_tokens(self) -> int:
        """CLS plus registers: the patch tokens start at this index."""
        return 1 + self.cfg.num_register_tokens

    def embed(self, images: jax.Array, masked: jax.Array | None = None) -> jax.Array:
        """Token sequence before the encoder, ``[B, 1 + R + P, D]``."""
        cfg = self.cfg
        vit.check_images(images, cfg.num_channels, cfg.patch_size, cfg.image_size)
        x, grid = self.patch(images)
        b, p, d = x.shape
        if masked is not None:
            if self.mask_token is None:
                raise ValueError("masked: this model was built with use_mask_token=False")
            if tuple(masked.shape) != (b, p):
                raise ValueError(
                    f"masked: expected shape {(b, p)} (batch, patches), got {tuple(masked.shape)}"
                )
            x = jnp.where(masked[..., None], self.mask_token[...].astype(x.dtype), x)
        pos = self.pos_embed[...]
        patch_pos = interpolate_grid(pos[1:], grid, antialias=cfg.interpolate_antialias)
        cls = jnp.broadcast_to(self.cls_token[...] + pos[:1], (b, 1, d))
        parts = [cls.astype(x.dtype)]
        if self.registers is not None:
            parts.append(
                jnp.broadcast_to(self.registers[...], (b, cfg.num_register_tokens, d)).astype(x.dtype)
            )
        parts.append(x + patch_pos.astype(x.dtype))
        return jnp.concatenate(parts, axis=1)

    def __call__(self, images: jax.Array, masked: jax.Array | None = None) -> jax.Array:
        x = vit.run_stacked(self.layers, self.embed(images, masked), remat=self.remat)
        return self.norm(x)


def count_params(cfg: Dinov2Config) -> int:
    """Parameter scalars of `Dinov2` (found with ``eval_shape``; nothing is allocated).

    Same definition as summing ``numel`` over ``transformers.Dinov2Model(cfg).parameters()``: the mask token
    is included when ``cfg.use_mask_token`` (HF's default, always true with registers).
    """
    return vit.count_module_params(lambda: Dinov2(cfg, rngs=nnx.Rngs(0)))


# ----------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------


def _dense_rules(target: str, source: str, bias: bool = True, hooks=(transpose, None)) -> list[Rule]:
    rules = [Rule(f"{target}.kernel", f"{source}.weight", hooks[0])]
    if bias:
        rules.append(Rule(f"{target}.bias", f"{source}.bias", hooks[1]))
    return rules


def _norm_rules(target: str, source: str) -> list[Rule]:
    return [Rule(f"{target}.scale", f"{source}.weight"), Rule(f"{target}.bias", f"{source}.bias")]


def _half(first: bool, n: int, then_transpose: bool):
    def hook(w):
        part = w[:n] if first else w[n:]
        return part.T if then_transpose else part

    return hook


def _ffn_rules(cfg: Dinov2Config, layer: str, renamed: bool) -> list[Rule]:
    if not cfg.use_swiglu_ffn:
        return [
            *_dense_rules("layers.mlp.fc1", f"{layer}.mlp.fc1"),
            *_dense_rules("layers.mlp.fc2", f"{layer}.mlp.fc2"),
        ]
    if renamed:
        return [
            *_dense_rules("layers.mlp.gate", f"{layer}.mlp.gate_proj"),
            *_dense_rules("layers.mlp.up", f"{layer}.mlp.up_proj"),
            *_dense_rules("layers.mlp.down", f"{layer}.mlp.down_proj"),
        ]
    n = cfg.ffn_hidden  # weights_in stacks [gate; up] along its output rows
    return [
        *_dense_rules(
            "layers.mlp.gate", f"{layer}.mlp.weights_in", hooks=(_half(True, n, True), _half(True, n, False))
        ),
        *_dense_rules(
            "layers.mlp.up", f"{layer}.mlp.weights_in", hooks=(_half(False, n, True), _half(False, n, False))
        ),
        *_dense_rules("layers.mlp.down", f"{layer}.mlp.weights_out"),
    ]


def hf_rules(cfg: Dinov2Config, renamed: bool = False) -> list[Rule]:
    """The key map from HF names: the original ones (``renamed=False``, as on the Hub) or transformers 5's
    in-memory names (``renamed=True``)."""
    layer = "encoder.layer.{i}"
    attn = {
        False: (
            "attention.attention.query",
            "attention.attention.key",
            "attention.attention.value",
            "attention.output.dense",
        ),
        True: ("attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj"),
    }[renamed]
    rules = [
        Rule(
            "patch.kernel", "embeddings.patch_embeddings.projection.weight", lambda w: w.transpose(2, 3, 1, 0)
        ),
        Rule("patch.bias", "embeddings.patch_embeddings.projection.bias"),
        Rule("cls_token", "embeddings.cls_token", lambda w: w.reshape(w.shape[-2:])),
        Rule("pos_embed", "embeddings.position_embeddings", lambda w: w.reshape(w.shape[-2:])),
        *_norm_rules("layers.norm1", f"{layer}.norm1"),
        *_dense_rules("layers.attn.q", f"{layer}.{attn[0]}", bias=cfg.qkv_bias),
        *_dense_rules("layers.attn.k", f"{layer}.{attn[1]}", bias=cfg.qkv_bias),
        *_dense_rules("layers.attn.v", f"{layer}.{attn[2]}", bias=cfg.qkv_bias),
        *_dense_rules("layers.attn.o", f"{layer}.{attn[3]}"),
        Rule("layers.ls1.gamma", f"{layer}.layer_scale1.lambda1"),
        *_norm_rules("layers.norm2", f"{layer}.norm2"),
        *_ffn_rules(cfg, layer, renamed),
        Rule("layers.ls2.gamma", f"{layer}.layer_scale2.lambda1"),
        *_norm_rules("norm", "layernorm"),
    ]
    if cfg.use_mask_token:
        rules.append(Rule("mask_token", "embeddings.mask_token", lambda w: w.reshape(1, w.shape[-1])))
    if cfg.num_register_tokens:
        rules.append(Rule("registers", "embeddings.register_tokens", lambda w: w.reshape(w.shape[-2:])))
    return rules


def from_pretrained(
    path: str | os.PathLike, dtype=jnp.float32, *, remat: bool = False, attn_impl: str = "xla"
) -> Dinov2:
    """Load a ``Dinov2Model`` or ``Dinov2WithRegistersModel`` HF folder (single or sharded safetensors).

    The module is built abstractly (`nnx.eval_shape`) and each parameter is read, cast to ``dtype`` and
    placed on the device once.

    Raises:
      CheckpointError: unreadable folder or file (absent, truncated, corrupt).
      KeyMismatchError: missing, unexpected or mis-shaped keys (all listed).
    """
    cfg = Dinov2Config.from_hf_dict(read_config(path), attn_impl=attn_impl)
    reader = SafetensorsFolder(path)
    renamed = "encoder.layer.0.attention.q_proj.weight" in reader
    module = nnx.eval_shape(lambda: Dinov2(cfg, dtype=dtype, remat=remat, rngs=nnx.Rngs(0)))
    return load_into(module, reader, hf_rules(cfg, renamed), dtype=dtype)
