"""Dataset samplers: tracking batches (history, masks, view dropout), argument checks, statistics."""

import numpy as np
import pytest
from recorded import EPISODES, STEPS

from trackvla_jax.train import data, qa


def test_tracking_batch_shapes_and_current_frame(generated):
    _, _, ds = generated
    b = ds.tracking_batch(np.random.default_rng(1), batch=6, history=4)
    assert b["frames"].shape == (6, 5, 1, 32, 32, 3) and b["frames"].dtype == np.uint8
    assert b["frame_mask"].shape == (6, 5) and b["frame_mask"].dtype == bool
    assert b["view_mask"].shape == (6, 1) and b["view_mask"].all()
    assert b["label"].shape == (6, 5) and b["label"].dtype == np.int32
    assert b["instruction"].shape == (6, 16) and b["instruction"].dtype == np.int32
    assert b["waypoints"].shape == (6, 8, 3) and b["waypoints"].dtype == np.float32
    a = ds.arrays
    ep, t = b["episode"], b["t"]
    assert a["alive"][ep, t].all()
    np.testing.assert_array_equal(b["frames"][:, -1], a["obs"][ep, t])
    np.testing.assert_array_equal(b["label"][:, -1], a["label"][ep, t])
    np.testing.assert_array_equal(b["waypoints"], a["waypoints"][ep, t])
    np.testing.assert_array_equal(b["instruction"], a["instruction"][ep])


def test_tracking_batch_history_before_the_start(fake):
    _, ds = fake
    b = ds.tracking_batch(np.random.default_rng(2), batch=64, history=6)
    a = ds.arrays
    assert set(b["episode"].tolist()) == {0, 1, 2}  # episode 2 has a single alive frame
    for i in range(64):
        e, t = b["episode"][i], b["t"][i]
        assert t < a["length"][e]
        for k in range(7):
            src = t - 6 + k
            assert b["frame_mask"][i, k] == (src >= 0)
            if src < 0:
                assert not b["frames"][i, k].any() and b["label"][i, k] == ds.invalid_id
            else:
                np.testing.assert_array_equal(b["frames"][i, k], a["obs"][e, src])
                assert b["label"][i, k] == a["label"][e, src]
    assert b["frame_mask"][:, -1].all() and not b["frame_mask"].all()
    h0 = ds.tracking_batch(np.random.default_rng(2), batch=3, history=0)
    assert h0["frames"].shape[1] == 1 and h0["frame_mask"].all()


def test_view_dropout_keeps_the_front_camera(fake):
    _, ds = fake
    b = ds.tracking_batch(np.random.default_rng(3), batch=32, history=2, view_dropout=1.0)
    assert b["view_mask"][:, 0].all() and not b["view_mask"][:, 1:].any()
    assert not b["frames"][:, :, 1:].any()  # dropped views are zeroed
    assert b["frames"][:, -1, 0].all()  # the front view is kept (synthetic pixels are never 0)
    # the labels are those of the front view alone: <invalid> where it shows the target too little
    a, live = ds.arrays, b["frame_mask"]
    ep, tc = b["episode"][:, None], np.maximum(b["t"][:, None] + np.arange(-2, 1), 0)
    recorded = a["label"][ep, tc]  # the rule over all three views
    want = np.where(a["human_pixels"][ep, tc, 0, 0] >= ds.label_pixels, recorded, ds.invalid_id)
    np.testing.assert_array_equal(b["label"][live], want[live])
    assert (b["label"][live] != recorded[live]).any()  # some frames showed the target in dropped views only
    m = data.sample_view_mask(np.random.default_rng(4), 4000, 4, 0.25)
    assert m[:, 0].all()
    assert m[:, 1:].mean() == pytest.approx(0.75, abs=0.02)
    assert data.sample_view_mask(np.random.default_rng(4), 5, 3, 0.0).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"batch": 0, "history": 1}, "batch"),
        ({"batch": 2, "history": -1}, "history"),
        ({"batch": 2, "history": 1.5}, "history"),
        ({"batch": 2, "history": 1, "view_dropout": 1.5}, "view_dropout"),
    ],
)
def test_tracking_batch_rejects_bad_input(fake, kwargs, match):
    _, ds = fake
    with pytest.raises((ValueError, TypeError), match=match):
        ds.tracking_batch(np.random.default_rng(0), **kwargs)


def test_samplers_need_a_numpy_generator(fake):
    _, ds = fake
    with pytest.raises(ValueError, match="rng"):
        ds.tracking_batch(0, 2, 1)
    with pytest.raises(ValueError, match="rng"):
        ds.qa_batch(np.random.RandomState(0), 2)


def test_qa_batch_rejects_bad_input(fake):
    _, ds = fake
    with pytest.raises(ValueError, match="batch"):
        ds.qa_batch(np.random.default_rng(0), 0)
    with pytest.raises(ValueError, match="question_len"):
        ds.qa_batch(np.random.default_rng(0), 2, question_len=10)
    with pytest.raises(ValueError, match="answer_len"):
        ds.qa_batch(np.random.default_rng(0), 2, answer_len=1)


def test_stats(generated):
    _, _, ds = generated
    s = ds.stats()
    assert s["episodes"] == EPISODES and s["alive_frames"] == int(ds.arrays["alive"].sum())
    assert s["frames"] == EPISODES * (STEPS + 1)
    assert set(s["qa_kinds"]) == set(qa.QA_KINDS)
    assert s["qa_kinds"]["count"] == s["alive_frames"]
    assert 0 < s["qa_kinds"]["match"] <= s["alive_frames"]
    assert 0.0 <= s["invalid_label_frac"] <= 1.0
