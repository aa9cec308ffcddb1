"""The SigLIP vision tower in Flax NNX, numerically matching ``transformers.SiglipVisionModel``.

Forward: patch embedding (stride-``p`` conv) + learned position embeddings (bicubic-resized to the image's
patch grid when it is not the native one, as HF does with ``interpolate_pos_encoding=True``), a stack of
pre-LN encoder layers run with one `jax.lax.scan`, the final ``post_layernorm`` (HF's
``last_hidden_state``), and optionally the multi-head attention-pooling head (HF's ``pooler_output``).

Loading accepts the layouts found on the Hub and written by transformers:

* a ``SiglipVisionModel`` with ``vision_model.``-prefixed keys (transformers 4 and the Hub);
* a bare vision tower, keys ``embeddings...``, ``encoder...`` (what transformers 5's ``save_pretrained``
  writes for a ``SiglipVisionModel``);
* a full ``SiglipModel`` (``config.json`` with a ``vision_config`` sub-dict): the vision keys are
  ``vision_model.*``; the text-tower keys, ``logit_scale`` and ``logit_bias`` are skipped.
"""

from __future__ import annotations

import dataclasses
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from trackvla_jax.nn import vit
from trackvla_jax.nn.interpolate import interpolate_grid
from trackvla_jax.nn.loading import Rule, SafetensorsFolder, load_into, read_config, transpose

__all__ = ["CONFIGS", "SiglipOutput", "SiglipVision", "SiglipVisionConfig", "count_params", "from_pretrained"]


@dataclasses.dataclass(frozen=True)
class SiglipVisionConfig(vit.PatchGridConfig):
    """Sizes of a SigLIP vision tower. Defaults are those of transformers' ``SiglipVisionConfig``.

    ``use_head`` is HF's ``vision_use_head`` (the attention-pooling head). ``attn_impl`` picks the attention
    kernel (`vit.dot_attention`); it is not part of the checkpoint.
    """

    hidden_size: int = 768
    intermediate_size: int = 3072
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    num_channels: int = 3
    image_size: int = 224
    patch_size: int = 16
    hidden_act: str = "gelu_pytorch_tanh"
    layer_norm_eps: float = 1e-6
    use_head: bool = True
    attn_impl: str = "xla"

    def __post_init__(self):
        self._check_vit()

    @classmethod
    def from_hf_dict(cls, d: dict, **overrides) -> SiglipVisionConfig:
        """From a HF ``config.json`` dict: a vision config, or a full SigLIP config with ``vision_config``."""
        if "vision_config" in d:
            d = d["vision_config"] or {}
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in names and k != "use_head"}
        if "vision_use_head" in d:
            kwargs["use_head"] = bool(d["vision_use_head"])
        kwargs.update(overrides)
        return cls(**kwargs)


_SO400M = dict(
    hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16, patch_size=14
)

#: Named configs, keyed by the Hugging Face repository name (``google/<name>``).
CONFIGS: dict[str, SiglipVisionConfig] = {
    "siglip-so400m-patch14-224": SiglipVisionConfig(**_SO400M, image_size=224),
    "siglip-so400m-patch14-384": SiglipVisionConfig(**_SO400M, image_size=384),
}


class SiglipOutput(NamedTuple):
    """``last_hidden_state [B, P, D]`` and ``pooler_output [B, D]`` (None without the head)."""

    last_hidden_state: jax.Array
    pooler_output: jax.Array | None


class EncoderLayer(nnx.Module):
    """Pre-LN block: ``x + attn(ln1(x))`` then ``x + mlp(ln2(x))``. ``[B, T, D] -> [B, T, D]``."""

    def __init__(self, cfg: SiglipVisionConfig, *, dtype, rngs: nnx.Rngs):
        d = cfg.hidden_size
        self.norm1 = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)
        self.attn = vit.SelfAttention(d, cfg.num_attention_heads, impl=cfg.attn_impl, dtype=dtype, rngs=rngs)
        self.norm2 = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)
        self.mlp = vit.Mlp(d, cfg.intermediate_size, cfg.hidden_act, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PoolingHead(nnx.Module):
    """Attention pooling: one learned probe attends over the tokens, then ``h + mlp(ln(h))``.

    ``[B, T, D] -> [B, D]``.
    """

    def __init__(self, cfg: SiglipVisionConfig, *, dtype, rngs: nnx.Rngs):
        d = cfg.hidden_size
        self.heads = cfg.num_attention_heads
        self.probe = nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (1, d), dtype))
        self.q = vit.Dense(d, d, dtype=dtype, rngs=rngs)
        self.k = vit.Dense(d, d, dtype=dtype, rngs=rngs)
        self.v = vit.Dense(d, d, dtype=dtype, rngs=rngs)
        self.o = vit.Dense(d, d, dtype=dtype, rngs=rngs)
        self.norm = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)
        self.mlp = vit.Mlp(d, cfg.intermediate_size, cfg.hidden_act, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, t, d = x.shape
        hd = d // self.heads
        probe = jnp.broadcast_to(self.probe[...], (b, 1, d))
        q = self.q(probe).reshape(b, 1, self.heads, hd)
        k = self.k(x).reshape(b, t, self.heads, hd)
        v = self.v(x).reshape(b, t, self.heads, hd)
        h = self.o(vit.dot_attention(q, k, v).reshape(b, 1, d))  # one query: the explicit kernel suffices
        h = h + self.mlp(self.norm(h))
        return h[:, 0]


class SiglipVision(nnx.Module):
    """SigLIP vision tower.

    ``__call__(images [B, H, W, C]) -> last_hidden_state [B, (H/p) * (W/p), D]`` (after ``post_layernorm``);
    `encode` also returns the pooled ``[B, D]`` output of the attention-pooling head when ``cfg.use_head``.

    ``H`` and ``W`` must be multiples of the patch size (or both equal ``cfg.image_size``, whose remainder
    is dropped like HF's convolution does, e.g. 384 with 14-pixel patches -> 27 x 27). Any grid other
    than the native square one uses position embeddings resized with torch's bicubic kernel (HF's
    ``interpolate_pos_encoding=True``).
    Parameters are stored (and matmuls run) in ``dtype``.
    """

    def __init__(self, cfg: SiglipVisionConfig, *, dtype=jnp.float32, remat: bool = False, rngs: nnx.Rngs):
        self.cfg, self.remat = cfg, remat
        d = cfg.hidden_size
        self.patch = vit.PatchEmbed(cfg.patch_size, cfg.num_channels, d, dtype=dtype, rngs=rngs)
        self.pos_embed = nnx.Param(
            nnx.initializers.normal(d**-0.5)(rngs.params(), (cfg.num_patches, d), dtype)
        )
        self.layers = vit.stacked(
            lambda r: EncoderLayer(cfg, dtype=dtype, rngs=r), cfg.num_hidden_layers, rngs
        )
        self.post_norm = vit.LayerNorm(d, eps=cfg.layer_norm_eps, dtype=dtype)
        self.head = PoolingHead(cfg, dtype=dtype, rngs=rngs) if cfg.use_head else None

    def embed(self, images: jax.Array) -> jax.Array:
        """Patch tokens plus position embeddings, ``[B, P, D]``."""
        vit.check_images(images, self.cfg.num_channels, self.cfg.patch_size, self.cfg.image_size)
        x, grid = self.patch(images)
        return x + interpolate_grid(self.pos_embed[...], grid).astype(x.dtype)

    def __call__(self, images: jax.Array) -> jax.Array:
        x = vit.run_stacked(self.layers, self.embed(images), remat=self.remat)
        return self.post_norm(x)

    def pool(self, last_hidden_state: jax.Array) -> jax.Array:
        """The attention-pooling head on ``last_hidden_state [B, P, D]`` -> ``[B, D]``."""
        if self.head is None:
            raise ValueError("pool: this tower was built with use_head=False (no pooling head)")
        return self.head(last_hidden_state)

    def encode(self, images: jax.Array) -> SiglipOutput:
        """Both outputs: ``SiglipOutput(last_hidden_state [B, P, D], pooler_output [B, D] or None)``."""
        h = self(images)
        return SiglipOutput(h, self.head(h) if self.head is not None else None)


def count_params(cfg: SiglipVisionConfig) -> int:
    """Parameter scalars of `SiglipVision` (found with ``eval_shape``; nothing is allocated).

    Same definition as summing ``numel`` over ``transformers.SiglipVisionModel(cfg).parameters()``: the
    pooling head is included when ``cfg.use_head`` (HF's default), the ``position_ids`` buffer is not.
    """
    return vit.count_module_params(lambda: SiglipVision(cfg, rngs=nnx.Rngs(0)))


# ----------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------


def _conv_to_hwio(w):
    return w.transpose(2, 3, 1, 0)


def _rows(start: int, stop: int, then_transpose: bool):
    def hook(w):
        part = w[start:stop]
        return part.T if then_transpose else part

    return hook


def _dense_rules(target: str, source: str) -> list[Rule]:
    return [Rule(f"{target}.kernel", f"{source}.weight", transpose), Rule(f"{target}.bias", f"{source}.bias")]


def _norm_rules(target: str, source: str) -> list[Rule]:
    return [Rule(f"{target}.scale", f"{source}.weight"), Rule(f"{target}.bias", f"{source}.bias")]


def hf_rules(cfg: SiglipVisionConfig) -> list[Rule]:
    """The key map from HF ``SiglipVisionModel`` names (without the ``vision_model.`` prefix)."""
    layer = "encoder.layers.{i}"
    rules = [
        Rule("patch.kernel", "embeddings.patch_embedding.weight", _conv_to_hwio),
        Rule("patch.bias", "embeddings.patch_embedding.bias"),
        Rule("pos_embed", "embeddings.position_embedding.weight"),
        *_norm_rules("layers.norm1", f"{layer}.layer_norm1"),
        *_dense_rules("layers.attn.q", f"{layer}.self_attn.q_proj"),
        *_dense_rules("layers.attn.k", f"{layer}.self_attn.k_proj"),
        *_dense_rules("layers.attn.v", f"{layer}.self_attn.v_proj"),
        *_dense_rules("layers.attn.o", f"{layer}.self_attn.out_proj"),
        *_norm_rules("layers.norm2", f"{layer}.layer_norm2"),
        *_dense_rules("layers.mlp.fc1", f"{layer}.mlp.fc1"),
        *_dense_rules("layers.mlp.fc2", f"{layer}.mlp.fc2"),
        *_norm_rules("post_norm", "post_layernorm"),
    ]
    if cfg.use_head:
        d = cfg.hidden_size
        rules.append(Rule("head.probe", "head.probe", lambda w: w.reshape(w.shape[-2:])))
        # torch's MultiheadAttention keeps q, k, v stacked in one [3D, D] in_proj matrix
        for n, name in enumerate("qkv"):
            rules.append(
                Rule(f"head.{name}.kernel", "head.attention.in_proj_weight", _rows(n * d, (n + 1) * d, True))
            )
            rules.append(
                Rule(f"head.{name}.bias", "head.attention.in_proj_bias", _rows(n * d, (n + 1) * d, False))
            )
        rules += [
            *_dense_rules("head.o", "head.attention.out_proj"),
            *_norm_rules("head.norm", "head.layernorm"),
            *_dense_rules("head.mlp.fc1", "head.mlp.fc1"),
            *_dense_rules("head.mlp.fc2", "head.mlp.fc2"),
        ]
    return rules


_TEXT_KEYS = (r"^text_model\.", r"^logit_scale$", r"^logit_bias$")


def from_pretrained(
    path: str | os.PathLike, dtype=jnp.float32, *, remat: bool = False, attn_impl: str = "xla"
) -> SiglipVision:
    """Load a SigLIP vision tower from a HF folder (``config.json`` + safetensors, single or sharded).

    The module is built abstractly (`nnx.eval_shape`) and each parameter is read, cast to ``dtype`` and
    placed on the device once.

    Raises:
      CheckpointError: unreadable folder or file (absent, truncated, corrupt).
      KeyMismatchError: missing, unexpected or mis-shaped keys (all listed).
    """
    raw = read_config(path)
    full_model = "vision_config" in raw
    cfg = SiglipVisionConfig.from_hf_dict(raw, attn_impl=attn_impl)
    reader = SafetensorsFolder(path, strip_prefixes=("vision_model.",))
    module = nnx.eval_shape(lambda: SiglipVision(cfg, dtype=dtype, remat=remat, rngs=nnx.Rngs(0)))
    ignore = (*_TEXT_KEYS, r"position_ids$") if full_model else (r"position_ids$",)
    return load_into(module, reader, hf_rules(cfg), dtype=dtype, ignore=ignore)
