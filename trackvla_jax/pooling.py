"""Grid pooling of patch features (paper, "Observation Encoding"; NaVid's grid pooling).

The current frame keeps a fine 8x8 grid (64 tokens per view), history frames a coarse 2x2 grid (4 tokens).
Bins follow ``torch.nn.functional.adaptive_avg_pool2d``: output cell i along an axis of length L averages
input rows floor(i * L / out) .. ceil((i + 1) * L / out) - 1, so bins overlap when L is not a multiple of
out. The pooling is a pair of static averaging matrices, one per axis, applied with one einsum.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax._checks import check_min_rank, check_positive_int

__all__ = ["COARSE", "FINE", "adaptive_bins", "grid_pool", "tokens_to_grid"]

FINE = 8
COARSE = 2


def adaptive_bins(length: int, out: int) -> list[tuple[int, int]]:
    """[(start, end)] half-open input ranges of each of the ``out`` adaptive-average bins."""
    return [((i * length) // out, -((-(i + 1) * length) // out)) for i in range(out)]


@functools.lru_cache(maxsize=64)
def _pool_matrix(length: int, out: int) -> np.ndarray:
    m = np.zeros((out, length), np.float32)
    for i, (s, e) in enumerate(adaptive_bins(length, out)):
        m[i, s:e] = 1.0 / (e - s)
    return m


def grid_pool(patch_grid: jax.Array, out: int | tuple[int, int]) -> jax.Array:
    """Adaptive average pooling of a patch grid.

    Args:
      patch_grid: [..., Hp, Wp, C] features laid out on the patch grid (any leading batch/view axes).
      out: output grid size, an int (square) or (out_h, out_w); e.g. 8 for fine, 2 for coarse tokens.
    Returns:
      [..., out_h, out_w, C] in the dtype of ``patch_grid`` (accumulated in float32).
    """
    check_min_rank("patch_grid", patch_grid, 3, "[..., Hp, Wp, C]")
    out_h, out_w = (out, out) if not isinstance(out, tuple | list) else tuple(out)
    check_positive_int("out", out_h)
    check_positive_int("out", out_w)
    h, w = patch_grid.shape[-3], patch_grid.shape[-2]
    if h == 0 or w == 0:
        raise ValueError(
            f"patch_grid: expected a non-empty Hp x Wp grid, got shape {tuple(patch_grid.shape)}"
        )
    ph = jnp.asarray(_pool_matrix(h, out_h))
    pw = jnp.asarray(_pool_matrix(w, out_w))
    x = jnp.asarray(patch_grid)
    y = jnp.einsum("oh,...hwc,pw->...opc", ph, x.astype(jnp.float32), pw, precision=jax.lax.Precision.HIGHEST)
    return y.astype(x.dtype)


def tokens_to_grid(tokens: jax.Array, height: int, width: int) -> jax.Array:
    """[..., height * width, C] row-major patch tokens (no CLS) -> [..., height, width, C]."""
    check_min_rank("tokens", tokens, 2, "[..., P, C]")
    if tokens.shape[-2] != height * width:
        raise ValueError(
            f"tokens: expected {height} x {width} = {height * width} patch tokens on axis -2, "
            f"got shape {tuple(tokens.shape)}"
        )
    return tokens.reshape(*tokens.shape[:-2], height, width, tokens.shape[-1])
