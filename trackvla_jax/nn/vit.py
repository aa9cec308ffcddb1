"""Vision-transformer pieces shared by the SigLIP and DINOv2 towers.

Conventions used throughout:

* images are NHWC ``[B, H, W, C]``, already normalised;
* a linear kernel is ``[in, out]`` (the transpose of a torch ``nn.Linear.weight``);
* the patch-embedding kernel is HWIO ``[ph, pw, C, D]``;
* token sequences are ``[B, T, D]``; a stack of ``L`` encoder layers keeps every parameter with a leading
  layer axis ``[L, ...]`` and runs through one `jax.lax.scan` (one compiled layer body).

Numerics: LayerNorm statistics and the attention softmax are computed in float32 whatever the parameter
dtype; matmuls run in the parameter dtype.

The bicubic resize of position-embedding grids reproduces torch's ``interpolate(mode="bicubic")`` with and
without ``antialias`` as two static ``[out, in]`` weight matrices applied by einsum (pure, traceable).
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
    "bicubic_matrix",
    "bicubic_resize",
    "check_images",
    "count_module_params",
    "dot_attention",
    "init_params",
    "interpolate_grid",
    "run_stacked",
    "stacked",
]

_HIGHEST = jax.lax.Precision.HIGHEST
ATTENTION_IMPLS = ("xla", "cudnn")

# ----------------------------------------------------------------------------------------------------------
# Bicubic resampling with torch's semantics
# ----------------------------------------------------------------------------------------------------------


def _torch_resize_plan(in_size: int, size: int | None, scale_factor: float | None) -> tuple[int, np.float32]:
    """Output length and the float32 input/output step torch uses for one axis.

    With ``size`` the step is ``in / out``; with ``scale_factor`` the output length is
    ``floor(in * scale_factor)`` but the step stays ``1 / scale_factor`` (not ``in / out``), which is why
    the two ways of asking for the same output size can give different values.
    """
    if (size is None) == (scale_factor is None):
        raise ValueError("size/scale_factor: give exactly one of them")
    if size is not None:
        out = int(size)
        if out < 1:
            raise ValueError(f"size: expected a positive output length, got {size}")
        return out, np.float32(in_size) / np.float32(out)
    scale_factor = float(scale_factor)
    if not scale_factor > 0:
        raise ValueError(f"scale_factor: expected a positive factor, got {scale_factor}")
    out = math.floor(in_size * scale_factor)
    if out < 1:
        raise ValueError(f"scale_factor: {scale_factor} shrinks an axis of {in_size} to nothing")
    return out, np.float32(1.0 / scale_factor)


def _cubic_conv(x: np.ndarray, a: float) -> np.ndarray:
    """The Keys cubic-convolution kernel with constant ``a``, evaluated at distances ``x``."""
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


def _plain_bicubic_matrix(in_size: int, out: int, step: np.float32) -> np.ndarray:
    """torch's ``upsample_bicubic2d`` along one axis: four taps, A = -0.75, indices clamped to the border."""
    # the float32 step times a double-precision index, rounded once to float32 (as torch's CPU kernel does)
    src = (np.float64(step) * (np.arange(out) + 0.5) - 0.5).astype(np.float32)
    base = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    frac = np.clip(src - base.astype(np.float32), 0.0, 1.0).astype(np.float64)
    taps = np.stack([frac + 1.0, frac, 1.0 - frac, 2.0 - frac], axis=1)  # distances to the 4 neighbours
    weights = _cubic_conv(taps, -0.75)
    index = np.clip(base[:, None] + np.arange(-1, 3)[None, :], 0, in_size - 1)
    matrix = np.zeros((out, in_size), np.float64)
    np.add.at(matrix, (np.repeat(np.arange(out), 4), index.ravel()), weights.ravel())
    return matrix


def _antialias_bicubic_matrix(in_size: int, out: int, step: np.float32) -> np.ndarray:
    """torch's ``_upsample_bicubic2d_aa`` along one axis (A = -0.5, window truncated and renormalised).

    torch leaves an axis whose length does not change untouched, even when a ``scale_factor`` other than
    1 was asked for, so that case is the identity here too.
    """
    if out == in_size:
        return np.eye(in_size)
    step = float(step)
    support = 2.0 * step if step >= 1.0 else 2.0
    inv = 1.0 / step if step >= 1.0 else 1.0
    matrix = np.zeros((out, in_size), np.float64)
    for i in range(out):
        center = float(np.float32(step * (i + 0.5)))
        lo = max(int(center - support + 0.5), 0)  # int() truncates toward zero, as the C++ cast does
        hi = min(int(center + support + 0.5), in_size)
        taps = np.arange(lo, hi)
        w = _cubic_conv((taps - center + 0.5) * inv, -0.5)
        total = w.sum()
        matrix[i, lo:hi] = w / total if total != 0.0 else w
    return matrix


def bicubic_matrix(
    in_size: int, size: int | None = None, *, scale_factor: float | None = None, antialias: bool = False
) -> np.ndarray:
    """The ``[out, in]`` float64 matrix of torch's bicubic resize along one axis (align_corners=False).

    Args:
      in_size: input length.
      size: output length (torch's ``size=``), or
      scale_factor: torch's ``scale_factor=`` (output length ``floor(in * s)``, sampling step ``1 / s``).
      antialias: torch's ``antialias`` flag.
    """
    out, step = _torch_resize_plan(in_size, size, scale_factor)
    if antialias:
        return _antialias_bicubic_matrix(in_size, out, step)
    return _plain_bicubic_matrix(in_size, out, step)


def bicubic_resize(
    x: jax.Array,
    size: tuple[int, int] | None = None,
    *,
    scale_factor: tuple[float, float] | None = None,
    antialias: bool = False,
) -> jax.Array:
    """Resize the two spatial axes of a channels-last grid as torch's bicubic ``interpolate`` does.

    Args:
      x: ``[..., H, W, C]`` floating array (the spatial axes are the two before the last).
      size: ``(H_out, W_out)``, or
      scale_factor: ``(s_h, s_w)`` (exactly one of the two).
      antialias: use torch's antialiased kernel.
    Returns:
      ``[..., H_out, W_out, C]`` in ``x``'s dtype; the arithmetic runs in float32 at full precision.
    """
    if np.ndim(x) < 3:
        raise ValueError(f"x: expected a grid [..., H, W, C], got shape {np.shape(x)}")
    h, w = np.shape(x)[-3], np.shape(x)[-2]
    sizes = (None, None) if size is None else tuple(size)
    scales = (None, None) if scale_factor is None else tuple(scale_factor)
    if len(sizes) != 2 or len(scales) != 2:
        raise ValueError(f"size/scale_factor: expected pairs, got size={size}, scale_factor={scale_factor}")
    mh = jnp.asarray(bicubic_matrix(h, sizes[0], scale_factor=scales[0], antialias=antialias), jnp.float32)
    mw = jnp.asarray(bicubic_matrix(w, sizes[1], scale_factor=scales[1], antialias=antialias), jnp.float32)
    y = x.astype(jnp.float32)
    y = jnp.einsum("oh,...hwc->...owc", mh, y, precision=_HIGHEST)
    y = jnp.einsum("pw,...owc->...opc", mw, y, precision=_HIGHEST)
    return y.astype(x.dtype)


def interpolate_grid(pos: jax.Array, grid: tuple[int, int], *, antialias: bool = False) -> jax.Array:
    """Resize a square table of position embeddings to another patch grid.

    Args:
      pos: ``[N, D]`` embeddings of an ``n x n`` grid, ``N = n * n``, row-major.
      grid: target ``(rows, cols)``.
      antialias: torch's antialias flag (DINOv2-with-registers uses it, plain DINOv2 and SigLIP do not).
    Returns:
      ``[rows * cols, D]``; ``pos`` itself when the grid is already ``(n, n)``. The resize runs in float32
      and the result is cast back to ``pos.dtype``.
    """
    n_pos, dim = np.shape(pos)
    n = math.isqrt(n_pos)
    if n * n != n_pos:
        raise ValueError(f"pos: expected a square number of positions, got {n_pos}")
    if tuple(grid) == (n, n):
        return pos
    resized = bicubic_resize(pos.reshape(n, n, dim), tuple(grid), antialias=antialias)
    return resized.reshape(grid[0] * grid[1], dim)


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
