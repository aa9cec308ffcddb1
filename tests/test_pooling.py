import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackvla_jax.pooling import adaptive_bins, grid_pool, tokens_to_grid


def reference_adaptive_avg_pool(x, out_h, out_w):
    """Independent numpy transcription of adaptive_avg_pool2d's bins.

    Output cell i of an axis of length L averages inputs floor(i * L / o) .. ceil((i + 1) * L / o) - 1.
    """
    h, w = x.shape[-3], x.shape[-2]
    y = np.zeros((*x.shape[:-3], out_h, out_w, x.shape[-1]), np.float64)
    for i in range(out_h):
        hs, he = int(np.floor(i * h / out_h)), int(np.ceil((i + 1) * h / out_h))
        for j in range(out_w):
            ws, we = int(np.floor(j * w / out_w)), int(np.ceil((j + 1) * w / out_w))
            y[..., i, j, :] = x[..., hs:he, ws:we, :].astype(np.float64).mean(axis=(-3, -2))
    return y


SIZES = [
    ((27, 27), (8, 8)),
    ((24, 24), (8, 8)),
    ((16, 16), (2, 2)),
    ((7, 5), (2, 2)),
    ((16, 16), (8, 8)),
    ((5, 3), (4, 4)),
]


@pytest.mark.parametrize("size, out", SIZES)
def test_matches_numpy_reference(size, out):
    x = np.random.default_rng(0).standard_normal((2, *size, 6)).astype(np.float32)
    got = grid_pool(jnp.asarray(x), out)
    np.testing.assert_allclose(got, reference_adaptive_avg_pool(x, *out), atol=1e-6)


@pytest.mark.parametrize("size, out", SIZES)
def test_matches_torch(size, out):
    torch = pytest.importorskip("torch", reason="torch is the reference for adaptive_avg_pool2d bins")
    x = np.random.default_rng(1).standard_normal((3, *size, 4)).astype(np.float32)
    want = torch.nn.functional.adaptive_avg_pool2d(torch.from_numpy(x).permute(0, 3, 1, 2), out)
    np.testing.assert_allclose(grid_pool(jnp.asarray(x), out), want.permute(0, 2, 3, 1).numpy(), atol=1e-6)


@given(st.integers(1, 40), st.integers(1, 40), st.integers(1, 9), st.integers(1, 9))
def test_bins_cover_the_axis(h, w, oh, ow):
    for length, out in ((h, oh), (w, ow)):
        bins = adaptive_bins(length, out)
        assert bins[0][0] == 0 and bins[-1][1] == length
        assert all(s < e for s, e in bins)
        assert all(b[0] <= a[1] for a, b in itertools.pairwise(bins))  # contiguous or overlapping


def test_constant_grid_stays_constant_and_rect_out():
    x = jnp.full((9, 13, 3), 2.5)
    np.testing.assert_allclose(grid_pool(x, (2, 3)), np.full((2, 3, 3), 2.5), rtol=1e-6)


def test_batch_axes_jit_vmap_dtype():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 27, 27, 8))
    eager = grid_pool(x, 8)
    assert eager.shape == (2, 4, 8, 8, 8)
    np.testing.assert_allclose(jax.jit(lambda a: grid_pool(a, 8))(x), eager, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(lambda a: grid_pool(a, 8))(x), eager, atol=1e-6)
    assert grid_pool(x.astype(jnp.bfloat16), 2).dtype == jnp.bfloat16


def test_tokens_to_grid_roundtrip():
    tokens = jnp.arange(2 * 12 * 3).reshape(2, 12, 3)
    grid = tokens_to_grid(tokens, 3, 4)
    assert grid.shape == (2, 3, 4, 3)
    np.testing.assert_array_equal(grid[1, 2, 1], tokens[1, 2 * 4 + 1])


def test_bad_input():
    with pytest.raises(ValueError, match="patch_grid"):
        grid_pool(jnp.zeros((8, 8)), 2)
    with pytest.raises(ValueError, match="out"):
        grid_pool(jnp.zeros((8, 8, 3)), 0)
    with pytest.raises(TypeError, match="out"):
        grid_pool(jnp.zeros((8, 8, 3)), 2.0)
    with pytest.raises(ValueError, match="tokens"):
        tokens_to_grid(jnp.zeros((2, 10, 3)), 3, 4)
