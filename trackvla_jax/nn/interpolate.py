"""Bicubic resampling with torch's semantics, for position-embedding grids of the vision towers.

``interpolate(mode="bicubic", align_corners=False)`` with and without ``antialias``, reproduced as two static
``[out, in]`` weight matrices (built in numpy) applied by einsum: pure and traceable. The towers resize their
learned position embeddings this way when an image's patch grid is not the native one, as transformers'
``interpolate_pos_encoding`` does.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["bicubic_matrix", "bicubic_resize", "interpolate_grid"]

_HIGHEST = jax.lax.Precision.HIGHEST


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
