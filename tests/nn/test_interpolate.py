"""torch-compatible bicubic resampling (nn.interpolate: bicubic_resize, bicubic_matrix, interpolate_grid)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax.nn import interpolate

torch = pytest.importorskip("torch", reason="the bicubic reference is torch.nn.functional.interpolate")

# Our float32 result vs torch's float32 CPU result on N(0, 1) grids (|x| <= ~4.5). Both round the source
# coordinate to float32 identically; what is left is float32 summation and coefficient rounding. Measured
# max: 2.4e-6 with size=, 3.4e-6 with scale_factor= (torch's own float32-vs-float64 gap is ~1e-5 there).
ATOL = 5e-6

GRIDS = [(4, 4), (5, 7), (16, 16), (37, 37), (3, 9)]
SIZES = [(8, 8), (3, 2), (16, 24), (37, 16), (64, 64), (2, 5)]
SCALES = [(1.7, 2.3), (0.5, 0.45), (2.0, 0.75), (1.0, 1.00625)]


def _ours(x: np.ndarray, size=None, scale_factor=None, antialias=False) -> np.ndarray:
    """Our weight matrices applied in numpy float32 (the sweep would otherwise compile one XLA program per
    shape; `test_jax_path_equals_matrices` ties the jitted path to this)."""
    sizes = size or (None, None)
    scales = scale_factor or (None, None)
    mh = interpolate.bicubic_matrix(x.shape[0], sizes[0], scale_factor=scales[0], antialias=antialias).astype(
        np.float32
    )
    mw = interpolate.bicubic_matrix(x.shape[1], sizes[1], scale_factor=scales[1], antialias=antialias).astype(
        np.float32
    )
    return np.einsum("pw,owc->opc", mw, np.einsum("oh,hwc->owc", mh, x))


def _torch(x: np.ndarray, antialias: bool, **kw) -> np.ndarray:
    t = torch.from_numpy(x).permute(2, 0, 1)[None]
    out = torch.nn.functional.interpolate(t, mode="bicubic", align_corners=False, antialias=antialias, **kw)
    return out[0].permute(1, 2, 0).numpy()


@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("grid", GRIDS)
def test_matches_torch_size(grid, antialias):
    rng = np.random.default_rng(hash(grid) % 2**32)
    x = rng.standard_normal((*grid, 5)).astype(np.float32)
    for size in [*SIZES, grid]:
        got = _ours(x, size, antialias=antialias)
        ref = _torch(x, antialias, size=size)
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, atol=ATOL, rtol=0, err_msg=f"{grid} -> {size}")


@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("grid", GRIDS)
def test_matches_torch_scale_factor(grid, antialias):
    rng = np.random.default_rng(1 + hash(grid) % 2**32)
    x = rng.standard_normal((*grid, 3)).astype(np.float32)
    for scale in SCALES:
        if int(grid[1] * scale[1]) == 1 and antialias:
            continue  # torch's antialiased kernel is not separable-consistent for a width-1 output
        got = _ours(x, scale_factor=scale, antialias=antialias)
        ref = _torch(x, antialias, scale_factor=scale)
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, atol=ATOL, rtol=0, err_msg=f"{grid} x {scale}")


@pytest.mark.parametrize("antialias", [False, True])
def test_jax_path_equals_matrices(antialias):
    x = np.random.default_rng(7).standard_normal((2, 7, 5, 3)).astype(np.float32)  # a leading batch axis too
    fn = jax.jit(lambda y: interpolate.bicubic_resize(y, (11, 3), antialias=antialias))
    got = np.asarray(fn(jnp.asarray(x)))
    assert got.shape == (2, 11, 3, 3)
    for b in range(2):
        np.testing.assert_allclose(got[b], _ours(x[b], (11, 3), antialias=antialias), atol=1e-6)
        np.testing.assert_allclose(got[b], _torch(x[b], antialias, size=(11, 3)), atol=ATOL)
    half = np.asarray(interpolate.bicubic_resize(jnp.asarray(x, jnp.bfloat16), (11, 3), antialias=antialias))
    assert half.dtype == jnp.bfloat16


def test_scale_factor_differs_from_size():
    """Same output length, different sampling step: torch (and we) give different values."""
    x = np.random.default_rng(0).standard_normal((16, 16, 2)).astype(np.float32)
    by_scale = np.asarray(interpolate.bicubic_resize(jnp.asarray(x), scale_factor=(37.1 / 16, 37.1 / 16)))
    by_size = np.asarray(interpolate.bicubic_resize(jnp.asarray(x), (37, 37)))
    assert by_scale.shape == by_size.shape == (37, 37, 2)
    assert np.abs(by_scale - by_size).max() > 1e-2
    np.testing.assert_allclose(by_scale, _torch(x, False, scale_factor=(37.1 / 16, 37.1 / 16)), atol=ATOL)


@pytest.mark.parametrize(("grid", "size"), [((4, 4), (9, 7)), ((16, 16), (37, 37)), ((37, 37), (16, 12))])
def test_jax_image_resize_is_a_different_function(grid, size):
    """jax.image.resize('bicubic') uses the Keys kernel with A = -0.5 (and antialiases when shrinking), so it
    is not torch's plain bicubic; ours is."""
    x = np.random.default_rng(3).standard_normal((*grid, 4)).astype(np.float32)
    ref = _torch(x, False, size=size)
    theirs = np.asarray(jax.image.resize(jnp.asarray(x), (*size, 4), method="bicubic"))
    ours = np.asarray(interpolate.bicubic_resize(jnp.asarray(x), size))
    assert np.abs(theirs - ref).max() > 1e-2
    np.testing.assert_allclose(ours, ref, atol=ATOL)


def test_identity_and_partition_of_unity():
    for n, m in [(5, 5), (4, 11), (13, 3)]:
        for aa in (False, True):
            w = interpolate.bicubic_matrix(n, m, antialias=aa)
            assert w.shape == (m, n)
            np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
            if n == m:
                np.testing.assert_array_equal(w, np.eye(n))


def test_interpolate_grid_native_is_identity_and_shapes():
    pos = jnp.arange(16 * 3, dtype=jnp.float32).reshape(16, 3)
    assert interpolate.interpolate_grid(pos, (4, 4)) is pos
    assert interpolate.interpolate_grid(pos, (2, 6)).shape == (12, 3)
    with pytest.raises(ValueError, match="pos"):
        interpolate.interpolate_grid(jnp.zeros((15, 3)), (4, 4))


def test_bad_arguments():
    x = jnp.zeros((4, 4, 1))
    with pytest.raises(ValueError, match="size/scale_factor"):
        interpolate.bicubic_resize(x)
    with pytest.raises(ValueError, match="size/scale_factor"):
        interpolate.bicubic_resize(x, (2, 2), scale_factor=(0.5, 0.5))
    with pytest.raises(ValueError, match="scale_factor"):
        interpolate.bicubic_resize(x, scale_factor=(0.1, 1.0))
    with pytest.raises(ValueError, match="x"):
        interpolate.bicubic_resize(jnp.zeros((4, 4)), (2, 2))
