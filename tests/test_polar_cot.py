import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackvla_jax import polar_cot
from trackvla_jax.polar_cot import PolarCoTConfig

CFG = PolarCoTConfig()
finite_angles = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False, width=32)
dists = st.floats(0.6, 5.0, allow_nan=False)


def circular_diff(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def test_config_defaults():
    assert CFG.vocab_size == 1801
    assert CFG.invalid_id == 1800
    assert math.isclose(CFG.angle_bin_width, math.radians(6.0))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(num_angle_bins=0),
        dict(num_dist_bins=-1),
        dict(min_dist=5.0, max_dist=1.0),
        dict(max_dist=float("nan")),
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises((ValueError, TypeError)):
        PolarCoTConfig(**kwargs)


@given(finite_angles, dists)
def test_roundtrip_within_half_bin(angle, dist):
    ids = polar_cot.encode(CFG, angle, dist)
    a, d, valid = polar_cot.decode(CFG, ids)
    assert bool(valid)
    assert circular_diff(float(a), angle) <= CFG.angle_bin_width / 2 + 1e-5
    assert abs(float(d) - dist) <= CFG.dist_bin_width / 2 + 1e-5


@given(st.floats(-3.0, 10.0, allow_nan=False, width=32))
def test_distance_clamped_to_end_bins(dist):
    ids = polar_cot.encode(CFG, 0.1, dist)
    d_bin = int(ids) % CFG.num_dist_bins
    if dist <= CFG.min_dist:
        assert d_bin == 0
    if dist >= CFG.max_dist:
        assert d_bin == CFG.num_dist_bins - 1


def test_bin_edges_and_wrap():
    w = CFG.angle_bin_width
    a_bin = lambda x: int(polar_cot.encode(CFG, x, 1.0)) // CFG.num_dist_bins
    assert a_bin(-math.pi) == 0
    assert a_bin(math.pi) == 0  # +pi wraps to -pi
    assert a_bin(math.pi - 1e-4) == 59
    assert a_bin(np.nextafter(np.float32(np.pi), np.float32(0))) == 59
    assert a_bin(0.0) == 30  # straight ahead starts bin 30: [0, 6 deg)
    assert a_bin(-1e-6) == 29
    assert a_bin(-math.pi + w + 1e-5) == 1
    assert a_bin(-math.pi + w - 1e-5) == 0
    assert a_bin(3 * math.pi) == a_bin(math.pi) == a_bin(-math.pi)
    assert a_bin(0.05 + 2 * math.pi) == a_bin(0.05)
    # distance bin edges
    d_bin = lambda x: int(polar_cot.encode(CFG, 0.0, x)) % CFG.num_dist_bins
    edge = CFG.min_dist + 3 * CFG.dist_bin_width
    assert d_bin(edge + 1e-4) == 3 and d_bin(edge - 1e-4) == 2
    assert d_bin(CFG.max_dist) == 29


def test_decode_known_ids():
    a, d, v = polar_cot.decode(CFG, jnp.array([0, 29, 30 * 30 + 0, CFG.invalid_id]))
    np.testing.assert_allclose(
        a[:3], [-math.pi + CFG.angle_bin_width / 2] * 2 + [CFG.angle_bin_width / 2], atol=1e-6
    )
    np.testing.assert_allclose(
        d[:3],
        [0.6 + CFG.dist_bin_width / 2, 5.0 - CFG.dist_bin_width / 2, 0.6 + CFG.dist_bin_width / 2],
        atol=1e-6,
    )
    assert v.tolist() == [True, True, True, False]
    assert float(a[3]) == 0.0 and float(d[3]) == 0.0


def test_invalid_flag_and_ids():
    ids = polar_cot.encode(CFG, jnp.array([0.3, 0.3]), jnp.array([2.0, 2.0]), jnp.array([True, False]))
    assert int(ids[1]) == CFG.invalid_id and int(ids[0]) != CFG.invalid_id
    for bad in ([-1], [CFG.vocab_size], [0, 5000]):
        with pytest.raises(ValueError, match="ids"):
            polar_cot.decode(CFG, jnp.array(bad))
    with pytest.raises(TypeError, match="ids"):
        polar_cot.decode(CFG, jnp.array([1.5]))
    # under jit, out-of-range ids decode as invalid instead of raising
    _, _, valid = jax.jit(lambda i: polar_cot.decode(CFG, i))(jnp.array([-3, 9999, 7]))
    assert valid.tolist() == [False, False, True]


def test_non_finite_angles_rejected_eagerly_and_invalid_under_jit():
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="angle"):
            polar_cot.encode(CFG, bad, 1.0)
    with pytest.raises(ValueError, match="dist"):
        polar_cot.encode(CFG, 0.0, float("nan"))
    ids = jax.jit(lambda a: polar_cot.encode(CFG, a, 1.0))(jnp.array([jnp.nan, 0.2]))
    assert int(ids[0]) == CFG.invalid_id and int(ids[1]) != CFG.invalid_id


def _one_hot_logits(idx, scale=50.0):
    return jnp.zeros(CFG.vocab_size).at[idx].set(scale)


def test_confidence_extremes():
    assert float(polar_cot.confidence(CFG, _one_hot_logits(17))) > 0.99
    assert float(polar_cot.confidence(CFG, jnp.zeros(CFG.vocab_size))) == pytest.approx(0.0, abs=1e-6)
    # all-equal logits: argmax is index 0, a sector; entropy is maximal
    assert float(polar_cot.confidence(CFG, jnp.full(CFG.vocab_size, 3.0))) == pytest.approx(0.0, abs=1e-6)
    # argmax on <invalid> forces 0 however peaked
    assert float(polar_cot.confidence(CFG, _one_hot_logits(CFG.invalid_id, 100.0))) == 0.0


def test_confidence_finite_for_extreme_logits():
    rng = np.random.default_rng(0)
    cases = [
        jnp.full(CFG.vocab_size, 1e30),
        jnp.full(CFG.vocab_size, -1e30),
        _one_hot_logits(5, 1e30),
        jnp.asarray(rng.choice([-3e38, 3e38], CFG.vocab_size).astype(np.float32)),
        jnp.asarray((rng.standard_normal(CFG.vocab_size) * 1e30).astype(np.float32)),
        jnp.asarray(rng.standard_normal(CFG.vocab_size).astype(np.float32)),
    ]
    for logits in cases:
        c = float(polar_cot.confidence(CFG, logits))
        assert math.isfinite(c) and 0.0 <= c <= 1.0
    assert float(polar_cot.confidence(CFG, _one_hot_logits(5, 1e30))) == pytest.approx(1.0, abs=1e-6)
    bf16 = polar_cot.confidence(CFG, _one_hot_logits(9, 40.0).astype(jnp.bfloat16))
    assert bf16.dtype == jnp.float32 and float(bf16) > 0.99


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_confidence_of_non_finite_logits(bad):
    """Eagerly refused; under jit the row's confidence is 0 (one-hot rows beside it keep theirs)."""
    logits = _one_hot_logits(5, 30.0).at[7].set(bad)
    with pytest.raises(ValueError, match="logits"):
        polar_cot.confidence(CFG, logits)
    rows = jnp.stack([logits, _one_hot_logits(5, 30.0)])
    c = jax.jit(lambda x: polar_cot.confidence(CFG, x))(rows)
    assert float(c[0]) == 0.0 and float(c[1]) > 0.99


@given(
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 40.0),
    st.integers(0, CFG.vocab_size - 1),
    st.floats(0.0, 60.0),
)
def test_confidence_matches_numpy_float64(seed, scale, spike, height):
    rng = np.random.default_rng(seed)
    logits = (rng.standard_normal(CFG.vocab_size) * scale).astype(np.float32).astype(np.float64)
    logits[spike] += np.float32(height)
    p = np.exp(logits - logits.max())
    p /= p.sum()
    h = -np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0))
    want = 0.0 if np.argmax(logits) == CFG.invalid_id else 1.0 - h / np.log(CFG.vocab_size)
    got = float(polar_cot.confidence(CFG, jnp.asarray(logits, jnp.float32)))
    assert got == pytest.approx(want, abs=2e-5)


def test_confidence_monotone_in_peakedness():
    cs = [float(polar_cot.confidence(CFG, _one_hot_logits(3, s))) for s in (0.0, 2.0, 5.0, 10.0, 20.0)]
    assert cs == sorted(cs) and cs[0] < 1e-6 and cs[-1] > 0.95


def test_confidence_rejects_wrong_axis_and_dtype():
    with pytest.raises(ValueError, match="logits"):
        polar_cot.confidence(CFG, jnp.zeros(1800))
    with pytest.raises(ValueError, match="logits"):
        polar_cot.confidence(CFG, jnp.zeros(()))
    with pytest.raises(TypeError, match="logits"):
        polar_cot.confidence(CFG, jnp.zeros(CFG.vocab_size, jnp.int32))


def test_jit_and_vmap():
    key = jax.random.PRNGKey(0)
    angles = jax.random.uniform(key, (4, 7), minval=-10, maxval=10)
    dist = jax.random.uniform(key, (4, 7), minval=0, maxval=6)
    eager = polar_cot.encode(CFG, angles, dist)
    jitted = jax.jit(lambda a, d: polar_cot.encode(CFG, a, d))(angles, dist)
    vmapped = jax.vmap(lambda a, d: polar_cot.encode(CFG, a, d))(angles, dist)
    np.testing.assert_array_equal(eager, jitted)
    np.testing.assert_array_equal(eager, vmapped)
    logits = jax.random.normal(key, (3, 5, CFG.vocab_size)) * 4
    c_eager = polar_cot.confidence(CFG, logits)
    c_vmap = jax.vmap(jax.jit(lambda x: polar_cot.confidence(CFG, x)))(logits)
    np.testing.assert_allclose(c_eager, c_vmap, atol=1e-6)
    assert c_eager.shape == (3, 5)
    a, d, v = jax.vmap(lambda i: polar_cot.decode(CFG, i))(eager)
    assert a.shape == d.shape == v.shape == (4, 7)


def test_other_grids():
    cfg = PolarCoTConfig(num_angle_bins=12, num_dist_bins=4, min_dist=1.0, max_dist=3.0)
    assert cfg.vocab_size == 49 and cfg.invalid_id == 48
    ids = polar_cot.encode(cfg, jnp.linspace(-3, 3, 50), jnp.linspace(0, 4, 50))
    assert int(ids.max()) < 48 and int(ids.min()) >= 0


def test_sector_bounds_contain_the_label():
    lo, hi, dlo, dhi, valid = polar_cot.sector_bounds(CFG, polar_cot.encode(CFG, 1.0, 2.0))
    assert float(lo) <= 1.0 < float(hi) and float(dlo) <= 2.0 < float(dhi) and bool(valid)


@given(
    st.integers(0, PolarCoTConfig().vocab_size - 1),
    st.floats(0.0, 4.0, width=32),
    st.floats(0.0, 4.0, width=32),
)
def test_soft_label_is_a_distribution_peaked_at_the_label(token, sa, sd):
    cfg = PolarCoTConfig()
    q = np.asarray(polar_cot.soft_label(cfg, jnp.asarray(token), sa, sd))
    assert q.shape == (cfg.vocab_size,) and (q >= 0).all()
    np.testing.assert_allclose(q.sum(), 1.0, rtol=1e-5)
    assert q.argmax() == token and q[token] == q.max()
    if token == cfg.invalid_id:
        np.testing.assert_array_equal(q, np.eye(cfg.vocab_size)[token])
    else:
        assert q[cfg.invalid_id] == 0.0


def test_soft_label_shape_wrap_and_one_hot_limit():
    cfg = PolarCoTConfig(num_angle_bins=12, num_dist_bins=5)
    ids = jnp.asarray([polar_cot.encode(cfg, 0.0, 2.0), cfg.invalid_id, 11 * 5 + 4])  # last: top corner
    np.testing.assert_array_equal(polar_cot.soft_label(cfg, ids, 0, 0), jax.nn.one_hot(ids, cfg.vocab_size))
    q = np.asarray(polar_cot.soft_label(cfg, ids, 1.0, 1.0))
    grid = q[2, :-1].reshape(12, 5)
    # the angle axis wraps: bin 0 is the neighbour of bin 11 and weighs what bin 10 does
    np.testing.assert_allclose(grid[0, 4], grid[10, 4], rtol=1e-6)
    # the distance axis does not: the far end's neighbour is only the bin below it
    np.testing.assert_allclose(grid[11, 3] / grid[11, 4], math.exp(-0.5), rtol=1e-5)
    assert grid[11, 0] < grid[11, 3]
    only_angle = np.asarray(polar_cot.soft_label(cfg, ids[:1], 1.0, 0.0))[0, :-1].reshape(12, 5)
    d = int(ids[0]) % 5
    assert (only_angle[:, [i for i in range(5) if i != d]] == 0).all() and only_angle[:, d].sum() > 0.99
    with pytest.raises(ValueError, match="sigma_angle"):
        polar_cot.soft_label(cfg, ids, -1.0, 0.0)
    with pytest.raises(ValueError, match="sigma_dist"):
        polar_cot.soft_label(cfg, ids, 0.0, float("nan"))


@given(st.integers(0, 2**31 - 1))
def test_label_of_kept_views_is_the_labelling_rule_over_the_kept_views(seed):
    """With every view kept, labels drawn by the rule are unchanged; with some dropped, a label stays a
    sector exactly where the kept views hold enough target pixels (and <invalid> stays <invalid>)."""
    rng = np.random.default_rng(seed)
    px = rng.integers(0, 12, (5, 3, 4))  # [B, K, N]
    ids = rng.integers(0, CFG.invalid_id + 1, (5, 3))
    ids = np.where(px.sum(-1) >= 10, ids, CFG.invalid_id)  # the rule: 10 pixels over the views
    everything = polar_cot.label_of_kept_views(ids, px, np.ones((5, 4), bool), 10, CFG.invalid_id)
    np.testing.assert_array_equal(everything, ids)
    mask = rng.uniform(size=(5, 4)) < 0.5
    got = np.asarray(polar_cot.label_of_kept_views(ids, px, mask, 10, CFG.invalid_id))
    seen = (px * mask[:, None, :]).sum(-1) >= 10
    np.testing.assert_array_equal(got, np.where(seen, ids, CFG.invalid_id))
    assert got.dtype == np.int32 and np.all((got == ids) | (got == CFG.invalid_id))
