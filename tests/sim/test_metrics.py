import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax.sim import metrics
from trackvla_jax.sim.metrics import EVT_BENCH, UNREALCV


def run(protocol, dists, fracs, reference_len):
    def step(t, xs):
        t = metrics.update(protocol, t, *xs)
        return t, t.done

    tracker, done = jax.lax.scan(step, metrics.init(reference_len), (jnp.asarray(dists), jnp.asarray(fracs)))
    rec = {k: np.asarray(v) for k, v in metrics.record(protocol, tracker).items()}
    return tracker, np.asarray(done), rec


def test_perfect_following():
    _, done, rec = run(EVT_BENCH, np.full(120, 2.0), np.full(120, 0.1), 100)
    assert int(np.argmax(done)) == 99  # ends with the target's route
    assert rec["success"] and not rec["collision"] and not rec["lost"]
    assert rec["tracking_rate"] == pytest.approx(1.0)
    assert rec["length"] == 100


def test_collision_ends_the_episode():
    d = np.r_[np.full(9, 2.0), 0.4, np.full(50, 2.0)]
    tracker, done, rec = run(EVT_BENCH, d, np.full(60, 0.1), 100)
    assert int(np.argmax(done)) == 9
    assert rec["collision"] and not rec["success"] and rec["length"] == 10
    # the collision step itself is within 3 m and visible: 10 followed steps over max(100, 10)
    assert rec["tracking_rate"] == pytest.approx(10 / 100)
    assert float(tracker.distance) == pytest.approx(0.4)  # frozen at the terminal step


def test_lost_after_more_than_twenty_far_steps():
    d = np.r_[np.full(4, 2.0), np.full(30, 5.0), np.full(10, 2.0)]
    _, done, rec = run(EVT_BENCH, d, np.full(44, 0.1), 300)
    assert int(np.argmax(done)) == 4 + 21 - 1  # the 21st consecutive far step ends it
    assert rec["lost"] and not rec["collision"] and not rec["success"]
    assert rec["tracking_rate"] == pytest.approx(4 / 300)


def test_twenty_far_steps_are_not_yet_lost():
    d = np.r_[np.full(20, 5.0), np.full(30, 2.0)]
    _, _, rec = run(EVT_BENCH, d, np.full(50, 0.1), 50)
    assert not rec["lost"] and rec["success"]
    assert rec["tracking_rate"] == pytest.approx(30 / 50)


def test_visibility_band_and_success_band():
    n = 40
    _, _, rec = run(EVT_BENCH, np.full(n, 2.0), np.full(n, 0.005), n)  # too few pixels
    assert rec["tracking_rate"] == 0.0 and not rec["success"]
    _, _, rec = run(EVT_BENCH, np.full(n, 2.0), np.full(n, 0.35), n)  # fills the image
    assert rec["tracking_rate"] == 0.0 and not rec["success"]
    _, _, rec = run(EVT_BENCH, np.full(n, 0.8), np.full(n, 0.2), n)  # close but not a collision
    assert rec["tracking_rate"] == 1.0 and not rec["success"]
    _, _, rec = run(EVT_BENCH, np.full(n, 3.5), np.full(n, 0.05), n)  # visible but beyond 3 m
    assert rec["tracking_rate"] == 0.0 and not rec["success"] and not rec["lost"]


def test_reference_length_longer_than_execution():
    # the route lasts 300 steps but the episode is lost early: TR divides by the route
    d = np.r_[np.full(10, 2.0), np.full(25, 6.0)]
    _, _, rec = run(EVT_BENCH, d, np.full(35, 0.1), 300)
    assert rec["tracking_rate"] == pytest.approx(10 / 300)


def test_done_tracker_is_frozen():
    t = metrics.init(5)
    for _ in range(5):
        t = metrics.update(EVT_BENCH, t, 2.0, 0.1)
    assert bool(t.done)
    t2 = metrics.update(EVT_BENCH, t, 0.1, 0.9)
    for a, b in zip(jax.tree.leaves(t), jax.tree.leaves(t2)):
        np.testing.assert_array_equal(a, b)


def test_unrealcv_protocol():
    n = 500
    _, _, rec = run(UNREALCV, np.full(n, 2.0), np.full(n, 0.1), n)
    assert rec["success"] and rec["length"] == 500
    fr = np.r_[np.full(100, 0.1), np.full(60, 0.0), np.full(340, 0.1)]
    _, done, rec = run(UNREALCV, np.full(n, 2.0), fr, n)
    assert int(np.argmax(done)) == 100 + 51 - 1 and rec["lost"] and not rec["success"]
    assert rec["length"] == 151
    # far away but in view is not lost under this protocol
    _, _, rec = run(UNREALCV, np.full(n, 6.0), np.full(n, 0.02), n)
    assert not rec["lost"] and rec["success"]


def test_vmap_over_worlds():
    d = jnp.stack([jnp.full(30, 2.0), jnp.full(30, 0.2), jnp.full(30, 9.0)])
    f = jnp.full((3, 30), 0.1)
    trackers = jax.vmap(lambda _: metrics.init(30))(jnp.arange(3))

    def step(t, xs):
        return jax.vmap(lambda tt, a, b: metrics.update(EVT_BENCH, tt, a, b))(t, *xs), None

    final, _ = jax.lax.scan(step, trackers, (d.T, f.T))
    rec = jax.vmap(lambda t: metrics.record(EVT_BENCH, t))(final)
    assert rec["success"].tolist() == [True, False, False]
    assert rec["collision"].tolist() == [False, True, False]
    assert rec["lost"].tolist() == [False, False, True]


def test_summarize_intervals():
    recs = {
        "success": np.array([1] * 7 + [0] * 3, bool),
        "collision": np.zeros(10, bool),
        "lost": np.array([0] * 9 + [1], bool),
        "tracking_rate": np.linspace(0.5, 0.95, 10),
        "length": np.full(10, 300),
    }
    s = metrics.summarize(recs)
    assert s["success"]["mean"] == pytest.approx(0.7)
    # Wilson 95% interval for 7/10, as tabulated: [0.3968, 0.8922]
    assert s["success"]["lo"] == pytest.approx(0.3968, abs=1e-4)
    assert s["success"]["hi"] == pytest.approx(0.8922, abs=1e-4)
    assert s["collision"]["mean"] == 0.0 and s["collision"]["lo"] == pytest.approx(0.0, abs=1e-12)
    tr = recs["tracking_rate"]
    half = 1.959964 * tr.std(ddof=1) / np.sqrt(10)
    assert s["tracking_rate"]["lo"] == pytest.approx(tr.mean() - half)
    for n in (1, 10, 567, 2346, 10_000):  # none or all: the bound sits at 0 or 1, never past it
        none, every = (metrics.summarize({**recs, "success": np.full(n, v, bool)})["success"] for v in (0, 1))
        assert 0.0 <= none["lo"] < 1e-12 < none["hi"] and every["lo"] < 1.0 - 1e-12 < every["hi"] <= 1.0
        assert metrics.percent_cell(none).startswith("0.0 [0.0, ")


def test_protocol_rejects_bad_values():
    with pytest.raises(ValueError, match="lost_rule"):
        metrics.Protocol(lost_rule="sometimes")
    with pytest.raises(ValueError, match="max_steps"):
        metrics.Protocol(max_steps=0)


def test_percent_cell_writes_the_interval_in_percent_and_signs_a_difference():
    s = {"mean": 0.5, "lo": 0.25, "hi": 0.755}
    assert metrics.percent_cell(s) == "50.0 [25.0, 75.5]"
    d = {"mean": -0.016, "lo": -0.108, "hi": 0.077}
    assert metrics.percent_cell(d, signed=True) == "-1.6 [-10.8, +7.7]"
