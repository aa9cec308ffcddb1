"""Vision-transformer pieces shared by the SigLIP and DINOv2 towers.

Conventions used throughout:

* images are NHWC ``[B, H, W, C]``, already normalised;
* a linear kernel is ``[in, out]`` (the transpose of a torch ``nn.Linear.weight``);
* the patch-embedding kernel is HWIO ``[ph, pw, C, D]``;
* token sequences are ``[B, T, D]``; a stack of ``L`` encoder layers keeps every parameter with a leading
  layer axis ``[L, ...]`` and runs through one `jax.lax.scan` (one compiled layer body).

Numerics: LayerNorm statistics and the attention softmax are computed in float32 whatever the parameter
dtype; matmuls run in the parameter dtype.

The position-embedding grids are resized with torch's bicubic kernel (`nn.interpolate`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from trackvla_jax._checks import check_field_types
from trackvla_jax.sharding import constrain_batch

__all__ = [
    "ACTIVATIONS",
    "ATTENTION_IMPLS",
    "Dense",
    "LayerNorm",
    "Mlp",
    "PatchEmbed",
    "SelfAttention",
    "SwiGLU",
    "activation",
    "check_images",
    "count_module_params",
    "dot_attention",
    "init_params",
    "run_stacked",
    "stacked",
]

ATTENTION_IMPLS = ("xla", "cudnn")

# ----------------------------------------------------------------------------------------------------------
# Layers
# ----------------------------------------------------------------------------------------------------------

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "quick_gelu": lambda x: x * jax.nn.sigmoid(1.702 * x),
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    if name not in ACTIVATIONS:
        raise ValueError(f"hidden_act: expected one of {sorted(ACTIVATIONS)}, got {name!r}")
    return ACTIVATIONS[name]


_kernel_init = nnx.initializers.truncated_normal(0.02)


class Dense(nnx.Module):
    """``y = x @ kernel + bias``; kernel ``[d_in, d_out]``, bias ``[d_out]``. Runs in the kernel's dtype."""

    def __init__(self, d_in: int, d_out: int, *, bias: bool = True, dtype=jnp.float32, rngs: nnx.Rngs):
        self.kernel = nnx.Param(_kernel_init(rngs.params(), (d_in, d_out), dtype))
        self.bias = nnx.Param(jnp.zeros((d_out,), dtype)) if bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.kernel[...]
        y = jnp.dot(x.astype(kernel.dtype), kernel)
        if self.bias is not None:
            y = y + self.bias[...]
        return y


class LayerNorm(nnx.Module):
    """LayerNorm over the last axis with statistics in float32; output in the parameter dtype."""

    def __init__(self, dim: int, *, eps: float, dtype=jnp.float32):
        self.eps = float(eps)
        self.scale = nnx.Param(jnp.ones((dim,), dtype))
        self.bias = nnx.Param(jnp.zeros((dim,), dtype))

    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.scale[...]
        h = x.astype(jnp.float32)
        mean = h.mean(-1, keepdims=True)
        var = jnp.square(h - mean).mean(-1, keepdims=True)
        h = (h - mean) * jax.lax.rsqrt(var + self.eps)
        h = h * scale.astype(jnp.float32) + self.bias[...].astype(jnp.float32)
        return h.astype(scale.dtype)


class PatchEmbed(nnx.Module):
    """Non-overlapping ``p x p`` patches projected to ``D`` (a stride-``p`` convolution, done as one matmul).

    ``__call__(images [B, H, W, C]) -> ([B, (H//p) * (W//p), D], (H//p, W//p))``, patches in row-major
    order; trailing rows/columns that do not fill a patch are dropped.
    """

    def __init__(self, patch: int, channels: int, dim: int, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.patch = int(patch)
        self.kernel = nnx.Param(_kernel_init(rngs.params(), (patch, patch, channels, dim), dtype))
        self.bias = nnx.Param(jnp.zeros((dim,), dtype))

    def __call__(self, images: jax.Array) -> tuple[jax.Array, tuple[int, int]]:
        kernel = self.kernel[...]
        p = self.patch
        b, h, w, c = images.shape
        gh, gw = h // p, w // p
        images = images[
            :, : gh * p, : gw * p
        ]  # a remainder (only allowed by check_images at the native size)
        x = images.astype(kernel.dtype).reshape(b, gh, p, gw, p, c).transpose(0, 1, 3, 2, 4, 5)
        x = x.reshape(b, gh * gw, p * p * c)
        y = jnp.dot(x, kernel.reshape(p * p * c, -1)) + self.bias[...]
        return y, (gh, gw)


def dot_attention(q: jax.Array, k: jax.Array, v: jax.Array, impl: str = "xla") -> jax.Array:
    """Unmasked multi-head attention; ``q [B, Tq, H, hd]``, ``k, v [B, Tk, H, hd]`` -> ``[B, Tq, H, hd]``.

    ``impl="xla"``: explicit einsums, logits and softmax in float32, probabilities cast back to ``v``'s
    dtype for the second matmul. ``impl="cudnn"``: cuDNN's fused attention through
    `jax.nn.dot_product_attention` (NVIDIA GPUs, float16/bfloat16 only).
    """
    scale = q.shape[-1] ** -0.5
    if impl == "cudnn":
        return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation="cudnn")
    if impl != "xla":
        raise ValueError(f"impl: expected 'xla' or 'cudnn', got {impl!r}")
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, v)


class SelfAttention(nnx.Module):
    """Multi-head self-attention with separate q/k/v/out projections. ``[B, T, D] -> [B, T, D]``."""

    def __init__(
        self,
        dim: int,
        heads: int,
        *,
        qkv_bias: bool = True,
        impl: str = "xla",
        dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        if dim % heads:
            raise ValueError(f"num_attention_heads: {heads} does not divide hidden_size {dim}")
        self.heads, self.impl = int(heads), impl
        self.q = Dense(dim, dim, bias=qkv_bias, dtype=dtype, rngs=rngs)
        self.k = Dense(dim, dim, bias=qkv_bias, dtype=dtype, rngs=rngs)
        self.v = Dense(dim, dim, bias=qkv_bias, dtype=dtype, rngs=rngs)
        self.o = Dense(dim, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, t, d = x.shape
        split = lambda y: y.reshape(b, t, self.heads, d // self.heads)
        out = dot_attention(split(self.q(x)), split(self.k(x)), split(self.v(x)), self.impl)
        return self.o(out.reshape(b, t, d))


class Mlp(nnx.Module):
    """``fc2(act(fc1(x)))``. ``[..., D] -> [..., D]``."""

    def __init__(self, dim: int, hidden: int, act: str, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.act_name = act
        activation(act)
        self.fc1 = Dense(dim, hidden, dtype=dtype, rngs=rngs)
        self.fc2 = Dense(hidden, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(activation(self.act_name)(self.fc1(x)))


class SwiGLU(nnx.Module):
    """``down(silu(gate(x)) * up(x))``. ``[..., D] -> [..., D]``."""

    def __init__(self, dim: int, hidden: int, *, dtype=jnp.float32, rngs: nnx.Rngs):
        self.gate = Dense(dim, hidden, dtype=dtype, rngs=rngs)
        self.up = Dense(dim, hidden, dtype=dtype, rngs=rngs)
        self.down = Dense(hidden, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.down(jax.nn.silu(self.gate(x)) * self.up(x))


# ----------------------------------------------------------------------------------------------------------
# Stacked layers
# ----------------------------------------------------------------------------------------------------------


def stacked(make: Callable[[nnx.Rngs], nnx.Module], n: int, rngs: nnx.Rngs) -> nnx.Module:
    """``n`` independently initialised copies of ``make(rngs)`` as one module whose parameters carry a
    leading layer axis ``[n, ...]``."""

    @nnx.split_rngs(splits=n)
    @nnx.vmap(in_axes=(0,), out_axes=0, axis_size=n)
    def build(r: nnx.Rngs) -> nnx.Module:
        return make(r)

    return build(rngs)


def run_stacked(layers: nnx.Module, x: jax.Array, *, remat: bool = False) -> jax.Array:
    """Apply a `stacked` module's layers in order with one `jax.lax.scan` (optionally rematerialised)."""
    graphdef, state = nnx.split(layers)

    def body(h, layer_state):
        return nnx.merge(graphdef, layer_state)(constrain_batch(h)), None

    if remat:
        body = jax.checkpoint(body, prevent_cse=False)
    x, _ = jax.lax.scan(body, x, state)
    return x


# ----------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------


def check_images(images, channels: int, patch: int, native: int | None = None) -> None:
    """Raise ValueError naming ``images`` unless it is a float ``[B, H, W, channels]`` array whose H and W
    are positive multiples of ``patch``.

    ``native`` (the checkpoint's ``image_size``) is also accepted for both sides when it is not a multiple
    of the patch (SigLIP-384 with 14-pixel patches): its trailing ``native % patch`` rows and columns are
    then dropped, as the stride-``patch`` convolution of the reference does.
    """
    shape = tuple(np.shape(images))
    if len(shape) != 4:
        raise ValueError(f"images: expected rank 4 [B, H, W, {channels}] (NHWC), got shape {shape}")
    if shape[-1] != channels:
        raise ValueError(f"images: expected {channels} channels on the last axis (NHWC), got shape {shape}")
    h, w = shape[1], shape[2]
    if not (native is not None and h == w == native):
        if h < patch or w < patch or h % patch or w % patch:
            raise ValueError(
                f"images: expected H and W to be positive multiples of the patch size {patch}"
                + (f" (or both {native})" if native is not None and native % patch else "")
                + f", got shape {shape}"
            )
    dtype = images.dtype if hasattr(images, "dtype") else np.asarray(images).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"images: expected a floating dtype (normalised pixels), got {dtype}")


def init_params(factory: Callable[[], nnx.Module]) -> nnx.Module:
    """Build ``factory()`` with its random initialisation compiled and run on the default device (no host
    copy of the weights)."""
    graphdef, abstract = nnx.split(nnx.eval_shape(factory))
    del abstract
    state = jax.jit(lambda: nnx.state(factory()))()
    return nnx.merge(graphdef, state)


def count_module_params(factory: Callable[[], nnx.Module]) -> int:
    """Number of parameter scalars of ``factory()``, found abstractly (nothing is allocated)."""
    module = nnx.eval_shape(factory)
    leaves = jax.tree_util.tree_leaves(nnx.state(module, nnx.Param))
    return int(sum(math.prod(leaf.shape) for leaf in leaves))


class PatchGridConfig:
    """Checks and derived sizes shared by the ViT configs (mixed into their frozen dataclasses)."""

    def _check_vit(self) -> None:
        check_field_types(self)
        if self.hidden_size % self.num_attention_heads:
            heads, dim = self.num_attention_heads, self.hidden_size
            raise ValueError(f"num_attention_heads: {heads} does not divide hidden_size {dim}")
        if self.image_size < self.patch_size:
            raise ValueError(f"image_size: {self.image_size} is smaller than patch_size {self.patch_size}")
        activation(self.hidden_act)
        if self.attn_impl not in ATTENTION_IMPLS:
            raise ValueError(f"attn_impl: expected one of {ATTENTION_IMPLS}, got {self.attn_impl!r}")

    @property
    def grid(self) -> int:
        """Side of the native (square) patch grid."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid
