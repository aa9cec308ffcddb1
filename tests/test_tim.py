import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackvla_jax import tim
from trackvla_jax.polar_cot import PolarCoTConfig, decode, encode


def reference_tim(candidates, confidences):
    """The paper's update, transcribed literally in float64 Python (M_1 = null; w_T = C / (mean + C))."""
    memory, history, out = None, [], []
    for f, c in zip(candidates, confidences):
        mean_prev = sum(history) / len(history) if history else 0.0
        if memory is None:
            if c > 0:
                memory = np.array(f, np.float64)
        else:
            denom = mean_prev + c
            w = c / denom if denom > 0 else 0.0
            memory = (1.0 - w) * memory + w * np.asarray(f, np.float64)
        history.append(c)
        out.append((np.zeros_like(f, np.float64) if memory is None else memory.copy(), memory is not None))
    return out


@jax.jit
def _scan(candidates, confidences):
    state = tim.init(candidates.shape[1], candidates.shape[2])

    def step(s, xs):
        s = tim.update(s, *xs)
        return s, (s.memory, s.initialized)

    return jax.lax.scan(step, state, (candidates, confidences))


SCAN_LEN = 60  # sequences are zero-padded to this length: one compiled scan per token count


def run_scan(candidates, confidences):
    """The TIM scanned over ``candidates`` [T, N, C] (T <= SCAN_LEN): (final state, memories, initialised).

    The scan runs over the sequence padded to SCAN_LEN steps; a scan is causal, so the outputs of the first
    T steps are those of the unpadded sequence (the final state is that of the padded one)."""
    n = len(confidences)
    pad = SCAN_LEN - n
    c = np.pad(np.asarray(candidates, np.float32), ((0, pad), (0, 0), (0, 0)))
    f = np.pad(np.asarray(confidences, np.float32), (0, pad))
    final, (mems, inits) = _scan(jnp.asarray(c), jnp.asarray(f))
    return final, np.asarray(mems)[:n], np.asarray(inits)[:n]


def confidence_sequence(rng, length, leading_invalid=0, invalid_runs=()):
    c = rng.uniform(0.05, 1.0, length)
    c[rng.uniform(size=length) < 0.2] = 0.0
    c[:leading_invalid] = 0.0
    for start, n in invalid_runs:
        c[start : start + n] = 0.0
    return c.astype(np.float32)


@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, SCAN_LEN),
    st.integers(0, 20),
    st.sampled_from([4, 16]),
)
def test_matches_plain_transcription(seed, length, leading, n_tokens):
    rng = np.random.default_rng(seed)
    leading = min(leading, length)
    runs = [(int(rng.integers(0, length)), int(rng.integers(1, 40)))]
    conf = confidence_sequence(rng, length, leading, runs)
    cands = rng.standard_normal((length, n_tokens, 3)).astype(np.float32)
    _, mems, inits = run_scan(cands, conf)
    ref = reference_tim(cands, conf.astype(np.float64))
    for t, (m, init) in enumerate(ref):
        assert bool(inits[t]) == init
        np.testing.assert_allclose(mems[t], m, atol=2e-5, rtol=1e-5)


def test_null_until_first_confident_step_then_adopts_it():
    n, c = 4, 2
    s = tim.init(n, c)
    f0, f1, f2 = (np.full((n, c), v, np.float32) for v in (1.0, 2.0, 3.0))
    s = tim.update(s, f0, 0.0)
    s = tim.update(s, f0, 0.0)
    assert not bool(s.initialized) and np.all(np.asarray(s.memory) == 0)
    s = tim.update(s, f1, 0.5)  # first valid candidate is adopted verbatim
    assert bool(s.initialized)
    np.testing.assert_array_equal(s.memory, f1)
    # mean of earlier confidences = (0 + 0 + 0.5) / 3; w = 0.25 / (1/6 + 0.25) = 0.6
    s = tim.update(s, f2, 0.25)
    np.testing.assert_allclose(s.memory, 0.4 * f1 + 0.6 * f2, rtol=1e-6)
    assert float(tim.mean_confidence(s)) == pytest.approx(0.75 / 4)


def test_invalid_run_freezes_and_redetection_updates():
    s = tim.init(4, 3)
    rng = np.random.default_rng(1)
    s = tim.update(s, rng.standard_normal((4, 3)).astype(np.float32), 0.9)
    frozen = np.asarray(s.memory)
    for _ in range(100):  # a long occlusion: <invalid> every step
        s = tim.update(s, rng.standard_normal((4, 3)).astype(np.float32), 0.0)
    np.testing.assert_array_equal(s.memory, frozen)
    new = rng.standard_normal((4, 3)).astype(np.float32)
    s = tim.update(s, new, 0.9)
    # the mean has decayed to 0.9/101, so a confident re-detection dominates the blend
    w = 0.9 / (0.9 / 101 + 0.9)
    np.testing.assert_allclose(s.memory, (1 - w) * frozen + w * new, rtol=1e-5, atol=1e-6)


def test_million_updates_stable_and_match_float64():
    steps, n, c = 1_000_000, 4, 2
    rng = np.random.default_rng(7)
    conf = confidence_sequence(rng, steps, leading_invalid=50, invalid_runs=[(1000, 5000), (400_000, 20_000)])
    cands = (rng.standard_normal((steps, n, c)) * 3).astype(np.float32)

    @jax.jit
    def run(cands, conf):
        def step(s, xs):
            return tim.update(s, *xs), None

        return jax.lax.scan(step, tim.init(n, c), (cands, conf))[0]

    final = run(jnp.asarray(cands), jnp.asarray(conf))
    # float64 numpy transcription of the same recurrence (vectorised running mean, looped blend)
    c64 = conf.astype(np.float64)
    prev_mean = np.concatenate([[0.0], np.cumsum(c64)[:-1] / np.arange(1, steps)])
    denom = prev_mean + c64
    w = np.divide(c64, denom, out=np.zeros_like(c64), where=denom > 0)
    first = int(np.argmax(c64 > 0))
    mem = cands[first].astype(np.float64).ravel()
    flat = cands.reshape(steps, -1)
    for t in range(first + 1, steps):
        wt = w[t]
        if wt:
            mem = mem + wt * (flat[t] - mem)
    assert bool(jnp.all(jnp.isfinite(final.memory)))
    assert int(final.count) == steps
    assert float(tim.mean_confidence(final)) == pytest.approx(c64.mean(), abs=1e-6)
    np.testing.assert_allclose(np.asarray(final.memory).ravel(), mem, atol=1e-4)


def test_vmap_over_robots_and_jit():
    b, n, c = 5, 16, 8
    rng = np.random.default_rng(3)
    states = jax.vmap(lambda _: tim.init(n, c))(jnp.arange(b))
    cands = jnp.asarray(rng.standard_normal((b, n, c)), jnp.float32)
    conf = jnp.asarray([0.0, 0.3, 0.9, 0.0, 1.0], jnp.float32)
    out = jax.jit(jax.vmap(tim.update))(states, cands, conf)
    assert out.memory.shape == (b, n, c)
    assert out.initialized.tolist() == [False, True, True, False, True]
    for i in range(b):
        single = tim.update(tim.init(n, c), cands[i], conf[i])
        np.testing.assert_allclose(out.memory[i], single.memory)


def test_bfloat16_memory_keeps_dtype():
    s = tim.init(4, 8, jnp.bfloat16)
    s = tim.update(s, jnp.ones((4, 8), jnp.bfloat16), 0.7)
    assert s.memory.dtype == jnp.bfloat16 and s.conf_sum.dtype == jnp.float32


def test_update_bad_input():
    s = tim.init(4, 3)
    with pytest.raises(ValueError, match="candidate"):
        tim.update(s, jnp.zeros((16, 3)), 0.5)
    with pytest.raises(ValueError, match="candidate"):
        tim.update(s, jnp.zeros((4,)), 0.5)
    with pytest.raises(ValueError, match="confidence"):
        tim.update(s, jnp.zeros((4, 3)), 1.5)
    with pytest.raises(ValueError, match="confidence"):
        tim.update(s, jnp.zeros((4, 3)), float("nan"))
    with pytest.raises(ValueError, match="confidence"):
        tim.update(s, jnp.zeros((4, 3)), jnp.zeros(2))
    with pytest.raises(ValueError, match="n_tokens"):
        tim.init(8, 3)
    # under jit a bad confidence cannot poison the memory
    out = jax.jit(tim.update)(s, jnp.ones((4, 3)), jnp.float32(jnp.nan))
    assert not bool(out.initialized) and bool(jnp.all(jnp.isfinite(out.memory)))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_candidate_freezes_the_memory(bad):
    """A non-finite candidate is refused eagerly; under jit the memory stays as it was, even at confidence 1,
    and the step counts as confidence 0."""
    s = tim.update(tim.init(4, 3), jnp.ones((4, 3)), 0.8)
    cand = jnp.full((4, 3), 2.0).at[1, 2].set(bad)
    with pytest.raises(ValueError, match="candidate"):
        tim.update(s, cand, 1.0)
    out = jax.jit(tim.update)(s, cand, jnp.float32(1.0))
    np.testing.assert_array_equal(np.asarray(out.memory), np.asarray(s.memory))
    assert int(out.count) == 2 and float(tim.mean_confidence(out)) == pytest.approx(0.4)
    fresh = jax.jit(tim.update)(tim.init(4, 3), cand, jnp.float32(1.0))
    assert not bool(fresh.initialized) and bool(jnp.all(fresh.memory == 0))


def test_non_finite_bearing_or_fov_freezes_the_step():
    """Under jit a NaN bearing or field of view gives a NaN candidate, and `tim.step` leaves the memory."""
    fine = jnp.arange(2 * 8 * 8 * 3, dtype=jnp.float32).reshape(2, 8, 8, 3)
    for angle, hfov in ((jnp.nan, 1.2), (0.3, jnp.nan), (0.3, jnp.inf)):
        c = jax.jit(lambda a, h: tim.candidate(fine, a, 16, None, h))(jnp.float32(angle), jnp.float32(hfov))
        assert bool(jnp.all(jnp.isnan(c)))
    with pytest.raises(ValueError, match="hfov"):
        tim.candidate(fine, 0.3, 16, None, float("nan"))
    s = tim.update(tim.init(4, 3), jnp.ones((4, 3)), 0.8)
    yaws = tim.default_view_yaws(2)
    from trackvla_jax.polar_cot import PolarCoTConfig

    polar = PolarCoTConfig()
    run = jax.jit(lambda h: tim.step(s, fine, jnp.int32(3), jnp.float32(0.9), polar, yaws, h))
    np.testing.assert_array_equal(np.asarray(run(jnp.float32(jnp.nan)).memory), np.asarray(s.memory))
    assert not np.array_equal(np.asarray(run(jnp.float32(1.2)).memory), np.asarray(s.memory))


# ---- candidate ---------------------------------------------------------------------------------


def labelled_fine(n_views, channels=3):
    """fine[v, r, c] = (v, r, c): every cell says where it came from."""
    v, r, c = np.meshgrid(np.arange(n_views), np.arange(8), np.arange(8), indexing="ij")
    return jnp.asarray(np.stack([v, r, c], -1)[..., :channels], jnp.float32)


def strip_of(out16):
    """(view, first column) of a 16-token candidate, asserting it is one two-column strip."""
    out = np.asarray(out16)
    views, rows, cols = out[:, 0], out[:, 1], out[:, 2]
    assert np.all(views == views[0])
    np.testing.assert_array_equal(rows, np.repeat(np.arange(8), 2))
    c0 = int(cols[0])
    np.testing.assert_array_equal(cols, np.tile([c0, c0 + 1], 8))
    return int(views[0]), c0


def expected_c0(rel):
    u = np.clip(math.tan(rel), -1, 1)
    return int(np.clip(math.floor((1 - u) / 2 * 8 - 0.5), 0, 6))


@pytest.mark.parametrize(
    "bearing_deg, view, c0",
    [
        (0.0, 0, 3),
        (30.0, 0, expected_c0(math.radians(30))),
        (-30.0, 0, expected_c0(math.radians(-30))),
        (44.0, 0, 0),
        (46.0, 1, 6),
        (90.0, 1, 3),
        (120.0, 1, expected_c0(math.radians(30))),
        (180.0, 2, 3),
        (-179.0, 2, expected_c0(math.radians(1))),
        (-90.0, 3, 3),
        (-100.0, 3, expected_c0(math.radians(-10))),
        (-134.0, 3, 6),
        (-136.0, 2, 0),
    ],
)
def test_candidate_four_views(bearing_deg, view, c0):
    out = tim.candidate(labelled_fine(4), jnp.float32(math.radians(bearing_deg)), 16)
    assert strip_of(out) == (view, c0)


def test_candidate_view_boundaries_pick_an_adjacent_edge_strip():
    fine = labelled_fine(4)
    for boundary, views in ((45.0, (0, 1)), (135.0, (1, 2)), (-135.0, (2, 3)), (-45.0, (3, 0))):
        view, c0 = strip_of(tim.candidate(fine, jnp.float32(math.radians(boundary)), 16))
        assert view in views
        # the bearing sits exactly on the edge of whichever view was chosen
        assert c0 in (0, 6)
    # exact ties go to the lower view index
    assert strip_of(tim.candidate(fine, jnp.float32(math.pi / 4), 16))[0] == 0


@pytest.mark.parametrize(
    "bearing_deg, c0",
    [
        (0.0, 3),
        (20.0, expected_c0(math.radians(20))),
        (45.0, 0),
        (-45.0, 6),
        (100.0, 0),
        (170.0, 0),
        (-170.0, 6),
        (-95.0, 6),
    ],
)
def test_candidate_single_view_including_behind(bearing_deg, c0):
    out = tim.candidate(labelled_fine(1), jnp.float32(math.radians(bearing_deg)), 16)
    assert strip_of(out) == (0, c0)


def test_candidate_four_tokens_average_row_pairs():
    rng = np.random.default_rng(0)
    fine = jnp.asarray(rng.standard_normal((4, 8, 8, 5)), jnp.float32)
    out = tim.candidate(fine, jnp.float32(math.radians(90.0)), 4)  # view 1, columns 3-4
    want = np.asarray(fine)[1][:, 3:5].reshape(4, 2, 2, 5).mean(axis=(1, 2))
    np.testing.assert_allclose(out, want, rtol=1e-6)
    out16 = tim.candidate(fine, jnp.float32(math.radians(90.0)), 16)
    np.testing.assert_allclose(out16, np.asarray(fine)[1][:, 3:5].reshape(16, 5))


def test_candidate_custom_yaws_and_hfov_vmap_jit():
    fine = labelled_fine(2)
    yaws = jnp.asarray([0.0, math.pi])
    # narrower field of view pushes the same bearing further out
    wide = strip_of(tim.candidate(fine, jnp.float32(0.3), 16, yaws, math.radians(120)))
    narrow = strip_of(tim.candidate(fine, jnp.float32(0.3), 16, yaws, math.radians(40)))
    assert wide[0] == narrow[0] == 0 and narrow[1] < wide[1]
    angles = jnp.asarray([0.0, 3.0, -3.0])
    batched = jax.jit(jax.vmap(lambda a: tim.candidate(fine, a, 16, yaws)))(angles)
    assert batched.shape == (3, 16, 3)
    assert [int(b[0, 0]) for b in batched] == [0, 1, 1]
    traced_hfov = jax.jit(lambda h: tim.candidate(fine, jnp.float32(0.3), 16, yaws, h))(
        jnp.float32(math.radians(40))
    )
    np.testing.assert_array_equal(
        traced_hfov, tim.candidate(fine, jnp.float32(0.3), 16, yaws, math.radians(40))
    )


def test_candidate_bad_input():
    fine = labelled_fine(4)
    with pytest.raises(ValueError, match="n_tokens"):
        tim.candidate(fine, 0.0, 8)
    with pytest.raises(ValueError, match="fine"):
        tim.candidate(fine[0], 0.0, 16)
    with pytest.raises(ValueError, match="fine"):
        tim.candidate(fine[:, :7], 0.0, 16)
    with pytest.raises(ValueError, match="angle"):
        tim.candidate(fine, float("nan"), 16)
    with pytest.raises(ValueError, match="angle"):
        tim.candidate(fine, jnp.zeros(3), 16)
    with pytest.raises(ValueError, match="view_yaws"):
        tim.candidate(fine, 0.0, 16, jnp.zeros(3))
    with pytest.raises(ValueError, match="hfov"):
        tim.candidate(fine, 0.0, 16, None, 4.0)


_angles = st.floats(-math.pi, math.pi, allow_nan=False)
_offsets = st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))


@given(angle=_angles, dist=st.floats(0.05, 8.0))
def test_camera_bearing_without_offset_is_the_robot_bearing(angle, dist):
    got = float(tim.camera_bearing(angle, dist, jnp.zeros(2)))
    assert abs(math.remainder(got - angle, 2 * math.pi)) < 1e-5


@given(angle=_angles, dist=st.floats(0.5, 8.0), offset=_offsets)
def test_camera_bearing_points_from_the_camera_at_the_point(angle, dist, offset):
    """The ray from the camera centre along the bearing passes through the point; parallax shrinks with d."""
    b = float(tim.camera_bearing(angle, dist, jnp.asarray(offset)))
    p = np.array([dist * math.cos(angle), dist * math.sin(angle)])
    rel = p - np.asarray(offset)
    r = float(np.hypot(*rel))
    np.testing.assert_allclose(np.asarray(offset) + r * np.array([math.cos(b), math.sin(b)]), p, atol=1e-4)
    parallax = math.asin(min(1.0, float(np.hypot(*offset)) / dist))
    assert abs(math.remainder(b - angle, 2 * math.pi)) <= parallax + 1e-4


def test_camera_bearing_batches_and_rejects_a_bad_offset():
    angles = jnp.array([0.0, 0.5, -1.0])
    got = tim.camera_bearing(angles, jnp.full(3, 2.0), jnp.zeros((3, 2)).at[:, 0].set(0.1))
    assert got.shape == (3,) and float(got[0]) == 0.0  # straight ahead stays straight ahead
    assert float(got[1]) > 0.5 and float(got[2]) < -1.0  # a camera forward of the centre sees wider angles
    with pytest.raises(ValueError, match=r"offset: expected \[\.\.\., 2\]"):
        tim.camera_bearing(0.3, 2.0, jnp.zeros(3))


def test_step_reads_the_tokens_sector_and_respects_live():
    """`tim.step` == update(candidate at the token's bearing from the cameras); live=False is a no-op."""
    from trackvla_jax.polar_cot import PolarCoTConfig, decode, encode

    polar, rng = PolarCoTConfig(), np.random.default_rng(7)
    fine = jnp.asarray(rng.normal(size=(2, 8, 8, 6)), jnp.float32)
    yaws = tim.default_view_yaws(2)
    state = tim.update(tim.init(4, 6), jnp.ones((4, 6)), 0.5)
    token = encode(polar, jnp.float32(0.6), jnp.float32(2.0), True)
    offset = jnp.asarray([0.3, -0.2])
    got = tim.step(state, fine, token, 0.8, polar, yaws, 1.2, offset)
    angle, dist, _ = decode(polar, token)
    want = tim.update(state, tim.candidate(fine, tim.camera_bearing(angle, dist, offset), 4, yaws, 1.2), 0.8)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    assert not np.allclose(np.asarray(got.memory), np.asarray(state.memory))
    frozen = tim.step(state, fine, token, 0.8, polar, yaws, 1.2, offset, live=False)
    for a, b in zip(jax.tree.leaves(frozen), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _window(batch: int, seed: int, k: int = 3, c: int = 16):
    """Fine features [B, k, 1 view, 8, 8, c] of a window, and the config pieces `teacher_forced` takes."""
    rng = np.random.default_rng(seed)
    fine = jnp.asarray(rng.normal(size=(batch, k, 1, 8, 8, c)).astype(np.float32))
    return fine, PolarCoTConfig(), 16


def test_teacher_forced_is_step_frame_by_frame():
    """Training-time TIM (teacher-forced over the window) is `tim.update` applied as the policy step does."""
    fine, polar, n = _window(1, 3)
    labels = np.array([[polar.invalid_id, 400, 1000]], np.int32)
    hfov = np.full((1,), math.pi / 2, np.float32)
    got = tim.teacher_forced(fine, labels, np.ones((1, 3), bool), polar, n, hfov)
    state = tim.init(n, fine.shape[-1])
    for j in range(3):
        angle, _, valid = decode(polar, labels[0, j])
        state = tim.update(state, tim.candidate(fine[0, j], angle, n), float(valid))
    np.testing.assert_allclose(got.memory[0], state.memory, atol=1e-6)
    assert int(got.count[0]) == 3 and bool(got.initialized[0])
    # a slot before the episode start is skipped, not counted as a zero confidence
    got2 = tim.teacher_forced(fine, labels, np.array([[False, True, True]]), polar, n, hfov)
    assert int(got2.count[0]) == 2


def test_teacher_forced_takes_a_policys_confidences():
    """Given confidences (a policy's own, Eq. 5) gate the memory as the policy step's do; masked slots are
    skipped whatever confidence they carry; a wrong shape is refused by name."""
    fine, polar, n = _window(1, 5)
    labels = np.array([[400, 1000, 700]], np.int32)
    conf = np.float32([[0.3, 0.9, 0.05]])
    hfov = np.full((1,), math.pi / 2, np.float32)
    got = tim.teacher_forced(fine, labels, np.ones((1, 3), bool), polar, n, hfov, confidence=conf)
    state = tim.init(n, fine.shape[-1])
    for j in range(3):
        angle = decode(polar, labels[0, j])[0]
        state = tim.update(state, tim.candidate(fine[0, j], angle, n), float(conf[0, j]))
    np.testing.assert_allclose(got.memory[0], state.memory, atol=1e-6)
    np.testing.assert_allclose(tim.mean_confidence(jax.tree.map(lambda a: a[0], got)), conf.mean(), rtol=1e-6)
    ones = tim.teacher_forced(fine, labels, np.ones((1, 3), bool), polar, n, hfov)
    assert float(jnp.max(jnp.abs(ones.memory - got.memory))) > 1e-3  # the gate changed the blend
    masked = tim.teacher_forced(
        fine, labels, np.array([[False, True, True]]), polar, n, hfov, confidence=conf
    )
    assert int(masked.count[0]) == 2
    np.testing.assert_allclose(float(masked.conf_sum[0]), 0.95, rtol=1e-6)
    with pytest.raises(ValueError, match="confidence"):
        tim.teacher_forced(fine, labels, np.ones((1, 3), bool), polar, n, hfov, confidence=conf[:, :2])


def test_teacher_forced_places_strips_by_each_samples_rig():
    """With a recorded camera rig, each sample's hfov and offset place its TIM strips (`tim.candidate`)."""
    fine, polar, n = _window(2, 4)
    mask = np.ones((2, 3), bool)
    # bearings well off the axis, where a 75 deg and a 105 deg camera put the target in different columns
    labels = np.array([[int(encode(polar, math.radians(d), 2.0)) for d in (30.0, -35.0, 20.0)]] * 2, np.int32)
    hfov = np.radians([75.0, 105.0]).astype(np.float32)

    def by_hand(offset):
        out = []
        for i in range(2):
            state = tim.init(n, fine.shape[-1])
            for j in range(3):
                angle, dist, _ = decode(polar, labels[i, j])
                seen = angle if offset is None else tim.camera_bearing(angle, dist, offset[i])
                state = tim.update(state, tim.candidate(fine[i, j], seen, n, None, hfov[i]), 1.0)
            out.append(state.memory)
        return np.stack(out)

    got = tim.teacher_forced(fine, labels, mask, polar, n, hfov)
    np.testing.assert_allclose(got.memory, by_hand(None), atol=1e-6)
    nominal = tim.teacher_forced(fine, labels, mask, polar, n, np.full(2, math.pi / 2, np.float32))
    assert float(jnp.max(jnp.abs(nominal.memory - got.memory))) > 1e-3  # the rig changes the strips
    # a camera displaced from the robot centre sees the labelled sector at `tim.camera_bearing`
    offset = np.float32([[0.3, 0.0], [0.0, -0.3]])
    shifted = tim.teacher_forced(fine, labels, mask, polar, n, hfov, offset)
    np.testing.assert_allclose(shifted.memory, by_hand(offset), atol=1e-6)
    assert float(jnp.max(jnp.abs(shifted.memory - got.memory))) > 1e-3
    zero = tim.teacher_forced(fine, labels, mask, polar, n, hfov, 0 * offset)
    np.testing.assert_allclose(zero.memory, got.memory)
    with pytest.raises(ValueError, match="hfov"):
        tim.teacher_forced(fine, labels, mask, polar, n, hfov[:1])
    with pytest.raises(ValueError, match="offset"):
        tim.teacher_forced(fine, labels, mask, polar, n, hfov, offset[:, :1])
    with pytest.raises(ValueError, match="labels"):
        tim.teacher_forced(fine, labels[:, :2], mask, polar, n, hfov)
