"""The device ring buffer of online training: batches drawn inside jit (`train.buffer`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax.configs import TrainConfig, get_config
from trackvla_jax.polar_cot import PolarCoTConfig
from trackvla_jax.sim import humans as hu
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, VOCAB
from trackvla_jax.train import buffer, qa

POLAR = PolarCoTConfig(num_angle_bins=37, num_dist_bins=27)  # <invalid> is 999, as the buffers below use
assert POLAR.invalid_id == 999


def _buffer(lengths, t=6, views=2, size=4, humans=3, pixels=None):
    e = len(lengths)
    rng = np.random.default_rng(2)
    shirt, pants = rng.integers(0, 11, (e, humans)), hu.PANTS_COLORS[rng.integers(0, 6, (e, humans))]
    hat, tall = rng.integers(-1, 5, (e, humans)), rng.integers(0, 2, (e, humans))
    obs = np.zeros((e, t, views, size, size, 3), np.uint8)
    obs[..., 0] = np.arange(e)[:, None, None, None, None] * 16 + np.arange(t)[None, :, None, None, None]
    obs[..., 1] = 1 + np.arange(views)[None, None, :, None, None]
    alive = np.arange(t)[None] < np.asarray(lengths)[:, None]
    return buffer.Buffer(
        obs=jnp.asarray(obs),
        label=jnp.asarray(np.arange(e * t, dtype=np.int32).reshape(e, t)),
        camera=jnp.asarray(np.random.default_rng(0).normal(size=(e, t, 4)), jnp.float32),
        waypoints=jnp.asarray(np.arange(e * t * 8 * 3, dtype=np.float32).reshape(e, t, 8, 3)),
        alive=jnp.asarray(alive),
        instruction=jnp.asarray(np.arange(e)[:, None] + np.zeros((1, 16), np.int32), jnp.int32),
        length=jnp.asarray(lengths, jnp.int32),
        token=jnp.asarray(np.arange(e * t, dtype=np.int32).reshape(e, t) + 500),
        confidence=jnp.asarray(np.random.default_rng(1).uniform(size=(e, t)), jnp.float32),
        visible=jnp.asarray(rng.uniform(size=(e, t, humans)) < 0.6),
        column=jnp.asarray(rng.uniform(0, size, (e, t, humans)), jnp.float32),
        appearance=jnp.asarray(np.stack([shirt, pants, hat, tall], -1), jnp.int32),
        target_pixels=jnp.asarray(np.full((e, t, views), 100), jnp.int32) if pixels is None else pixels,
    )


def test_sample_batch_draws_alive_frames_with_their_history():
    buf = _buffer([5, 0, 3])
    b = buffer.sample_batch(
        buf, jax.random.PRNGKey(0), 256, history=2, view_dropout=0.5, invalid_id=999, min_pixels=5
    )
    b = jax.tree.map(np.asarray, b)
    ep = b["instruction"][:, 0]
    t = b["frames"][:, -1, 0, 0, 0, 0] - 16 * ep
    assert set(np.unique(ep)) == {0, 2}  # the empty row is never drawn
    assert np.all(t < np.asarray(buf.length)[ep])
    assert 0.55 < np.mean(ep == 0) < 0.8  # rows in proportion to their alive frames (5 : 3)
    assert np.all(b["view_mask"][:, 0]) and 0.3 < b["view_mask"][:, 1].mean() < 0.7
    for i in range(len(ep)):
        for j, dt in enumerate((-2, -1, 0)):
            tt = t[i] + dt
            assert b["frame_mask"][i, j] == (tt >= 0)
            want = np.asarray(buf.obs)[ep[i], max(tt, 0)] * (tt >= 0)
            kept = b["view_mask"][i][:, None, None, None]
            np.testing.assert_array_equal(b["frames"][i, j], np.where(kept, want, 0))
            assert b["label"][i, j] == (np.asarray(buf.label)[ep[i], tt] if tt >= 0 else 999)
        np.testing.assert_array_equal(b["waypoints"][i], np.asarray(buf.waypoints)[ep[i], t[i]])
        np.testing.assert_array_equal(b["camera"][i], np.asarray(buf.camera)[ep[i], t[i]])


def test_sample_batch_labels_follow_the_views_it_keeps():
    """A frame whose target shows only in view 1 is labelled <invalid> in the samples that drop view 1, and
    keeps its label in those that keep it; a frame the front view shows keeps its label either way."""
    e, t = 2, 6
    pixels = np.zeros((e, t, 2), np.int32)
    pixels[:, ::2, 0] = 9  # even frames: the front view shows the target
    pixels[:, 1::2, 1] = 9  # odd frames: only view 1 does
    buf = _buffer([6, 6], t=t, pixels=jnp.asarray(pixels))
    b = buffer.sample_batch(
        buf, jax.random.PRNGKey(5), 256, history=1, view_dropout=0.5, invalid_id=999, min_pixels=5
    )
    b = jax.tree.map(np.asarray, b)
    ep = b["instruction"][:, 0]
    now = b["frames"][:, -1, 0, 0, 0, 0] - 16 * ep
    tt = np.stack([now - 1, now], 1)
    recorded = np.asarray(buf.label)[ep[:, None], np.maximum(tt, 0)]
    kept = (tt % 2 == 0) | b["view_mask"][:, 1:2]
    want = np.where(b["frame_mask"], np.where(kept, recorded, 999), 999)
    np.testing.assert_array_equal(b["label"], want)
    assert (~kept & b["frame_mask"]).any() and (kept & (tt % 2 == 1)).any()  # both cases drawn


def test_sample_batch_with_the_learners_reasoning():
    """``own``: the learner's recorded tokens and confidences of the same frames as the labels
    (``<invalid>`` and 0 before the episode); the rest of the batch is the one drawn without it."""
    buf = _buffer([5, 0, 3])
    key = jax.random.PRNGKey(3)
    plain = buffer.sample_batch(buf, key, 64, history=2, view_dropout=0.0, invalid_id=999, min_pixels=5)
    own = buffer.sample_batch(
        buf, key, 64, history=2, view_dropout=0.0, invalid_id=999, min_pixels=5, own=True
    )
    assert set(own) - set(plain) == {"tim_token", "tim_confidence"}
    for k in plain:
        np.testing.assert_array_equal(np.asarray(own[k]), np.asarray(plain[k]), err_msg=k)
    own = jax.tree.map(np.asarray, own)
    live = own["frame_mask"]
    assert not live.all()  # some windows start before their episode
    np.testing.assert_array_equal(own["tim_token"][live], own["label"][live] + 500)  # the same frames
    assert np.all(own["tim_token"][~live] == 999) and np.all(own["tim_confidence"][~live] == 0)
    ep, t = own["instruction"][:, 0], own["frames"][:, -1, 0, 0, 0, 0] - 16 * own["instruction"][:, 0]
    np.testing.assert_array_equal(own["tim_confidence"][:, -1], np.asarray(buf.confidence)[ep, t])


def test_sample_qa_batch_asks_about_the_facts_of_the_frames_it_draws():
    """Questions about the buffer's frames: each sample's frame is an alive one (of a row with frames),
    its answer is right for that frame's recorded facts, and every kind comes up."""
    buf = _buffer([5, 0, 3], size=16)
    b = jax.tree.map(np.asarray, buffer.sample_qa_batch(buf, jax.random.PRNGKey(4), 400, view_dropout=0.5))
    n = qa.MAX_QUESTION_WORDS + qa.MAX_ANSWER_WORDS
    assert b["frames"].shape == (400, 2, 16, 16, 3) and b["tokens"].shape == (400, n)
    assert np.all(b["view_mask"][:, 0]) and 0.3 < b["view_mask"][:, 1].mean() < 0.7
    assert set(b["kind"].tolist()) == set(range(len(qa.QA_KINDS)))
    vis, col, app = (np.asarray(x) for x in (buf.visible, buf.column, buf.appearance))
    for i in range(400):
        e, t = divmod(int(b["frames"][i, 0, 0, 0, 0]), 16)
        assert e in (0, 2) and t < np.asarray(buf.length)[e]
        kept = b["view_mask"][i][:, None, None, None]
        np.testing.assert_array_equal(b["frames"][i], np.where(kept, np.asarray(buf.obs)[e, t], 0))
        words = [VOCAB[x] for x in b["tokens"][i] if x != PAD_ID]
        answer = [VOCAB[x] for x in b["tokens"][i][b["answer_mask"][i]]]
        assert answer[-1] == "." and words[len(words) - 2 :] == answer
        seen = np.nonzero(vis[e, t])[0]
        kind = qa.QA_KINDS[b["kind"][i]]
        if kind == "count":
            assert answer[0] == ["zero", "one", "two", "three"][seen.size]
        elif kind in ("attribute", "yes_no"):
            front = seen[np.argmin(np.abs(col[e, t, seen] - 7.5))]
            garment = words[2] if kind == "attribute" else words[-4]
            value = app[e, front, ("shirt", "pants", "hat").index(garment)]
            if kind == "attribute":
                assert answer[0] == ("no" if value < 0 else COLOR_NAMES[value])
            else:
                assert answer[0] == ("yes" if words[-5] == COLOR_NAMES[value] else "no")
        else:
            assert seen.size == 2 and answer[0] in ("left", "right")


def test_the_ring_holds_the_rounds_a_run_fills():
    """``buffer_rounds`` slots, or one per round where the run has fewer; round r fills slot r % slots,
    replacing the oldest round there and nothing else."""
    base = ["dagger.worlds=2", "data.steps=3"]
    for rounds, kept, slots in ((3, 8, 3), (8, 3, 3), (4, 4, 4)):
        cfg = get_config("tiny", [*base, f"dagger.rounds={rounds}", f"dagger.buffer_rounds={kept}"])
        assert cfg.dagger.ring_rounds == slots
        shapes = jax.eval_shape(lambda cfg=cfg: buffer.init_buffer(cfg))
        assert shapes.obs.shape[0] == shapes.length.shape[0] == slots * 2
    cfg = get_config("tiny", [*base, "dagger.rounds=5", "dagger.buffer_rounds=2"])
    ring = buffer.init_buffer(cfg)
    for r in range(5):  # round r's two episodes of length r + 1
        rows = jax.tree.map(lambda x: x[:2], ring).replace(length=jnp.full((2,), r + 1, jnp.int32))
        ring = buffer.insert(cfg, ring, rows, r)
    np.testing.assert_array_equal(np.asarray(ring.length), [5, 5, 4, 4])  # rounds 4 and 3, in slots 0 and 1


def test_side_view_weight_draws_frames_only_a_side_camera_sees_more_often():
    pixels = np.full((3, 6, 2), 100, np.int32)
    for e, t in ((0, 1), (2, 2), (0, 5)):  # the front view misses the target, the side view has it
        pixels[e, t] = (2, 100)
    buf = _buffer([5, 0, 3], pixels=jnp.asarray(pixels))
    side = np.asarray(buffer.side_view_frames(buf, invalid_id=999, min_pixels=5))
    np.testing.assert_array_equal(np.argwhere(side), [[0, 1], [2, 2]])  # (0, 5) is past the episode's end
    assert not buffer.side_view_frames(buf.replace(label=jnp.full((3, 6), 999)), 999, 5).any()
    for weight, share in ((1.0, 2 / 8), (4.0, 8 / 14), (0.25, 0.5 / 6.5)):
        w = buffer.frame_weights(buf, POLAR, 5, side_weight=weight)
        assert (w is None) == (weight == 1.0)
        b = buffer.sample_batch(
            buf, jax.random.PRNGKey(3), 4000, history=1, view_dropout=0.0, invalid_id=999, min_pixels=5,
            weights=w,
        )  # fmt: skip
        ep = np.asarray(b["instruction"][:, 0])
        t = np.asarray(b["frames"][:, -1, 0, 0, 0, 0]) - 16 * ep
        assert np.all(t < np.asarray(buf.length)[ep])  # alive frames only, the empty row never
        drawn = np.unique(ep * 6 + t)
        assert len(drawn) == 8  # every alive frame is drawn at some point
        assert abs(side[ep, t].mean() - share) < 0.035, (weight, side[ep, t].mean())
    with pytest.raises(ValueError, match=r"train\.side_view_weight"):
        TrainConfig(side_view_weight=0.0)
    # the option as online training reads it: online_batch draws what sample_batch draws with that weight
    from trackvla_jax import agent
    from trackvla_jax.train import dagger

    cfg = get_config("tiny", ["train.side_view_weight=4.0", "train.view_dropout=0.0", "train.batch_size=64"])
    got = dagger.online_batch(cfg, buf, jax.random.PRNGKey(5))["track"]
    px = agent.env_config(cfg).label_pixels
    want = buffer.sample_batch(
        buf, jax.random.PRNGKey(5), 64, cfg.model.history, 0.0, cfg.model.polar.invalid_id, px,
        weights=buffer.frame_weights(buf, cfg.model.polar, px, side_weight=4.0),
    )  # fmt: skip
    jax.tree.map(np.testing.assert_array_equal, got, want)


def test_near_weight_draws_frames_labelled_near_more_often_and_multiplies_the_side_weight():
    pixels = np.full((3, 6, 2), 100, np.int32)
    pixels[0, 1] = pixels[2, 2] = (2, 100)  # only the side camera sees the target
    buf = _buffer([5, 0, 3], pixels=jnp.asarray(pixels))
    # label e * 6 + t: distance bin label % 27, centred at 0.6 + (bin + 0.5) * 4.4 / 27 m: bins 0-3 < 1.2 m
    near = np.asarray(buffer.near_frames(buf, POLAR, 1.2))
    np.testing.assert_array_equal(np.argwhere(near), [[0, 0], [0, 1], [0, 2], [0, 3]])
    assert not buffer.near_frames(buf, POLAR, 0.6).any()
    assert not buffer.near_frames(buf.replace(label=jnp.full((3, 6), 999)), POLAR, 5.0).any()
    w = np.asarray(buffer.frame_weights(buf, POLAR, 5, side_weight=2.0, near_weight=3.0))
    want = np.zeros((3, 6), np.float32)
    want[0, :5], want[2, :3] = 1.0, 1.0
    want[0, :4] *= 3.0
    want[0, 1] *= 2.0
    want[2, 2] *= 2.0
    np.testing.assert_array_equal(w, want)
    b = buffer.sample_batch(
        buf, jax.random.PRNGKey(4), 4000, history=1, view_dropout=0.0, invalid_id=999, min_pixels=5,
        weights=buffer.frame_weights(buf, POLAR, 5, near_weight=3.0),
    )  # fmt: skip
    ep = np.asarray(b["instruction"][:, 0])
    t = np.asarray(b["frames"][:, -1, 0, 0, 0, 0]) - 16 * ep
    assert abs(near[ep, t].mean() - 12 / 16) < 0.035  # 4 near frames x 3 against 4 others x 1
    with pytest.raises(ValueError, match=r"train\.near_weight"):
        TrainConfig(near_weight=-1.0)
    with pytest.raises(ValueError, match=r"train\.near_dist"):
        TrainConfig(near_dist=0.0)
    # online training reads both options
    from trackvla_jax import agent
    from trackvla_jax.train import dagger

    cfg = get_config("tiny", ["train.near_weight=3.0", "train.near_dist=1.5", "train.batch_size=32"])
    got = dagger.online_batch(cfg, buf, jax.random.PRNGKey(6))["track"]
    px = agent.env_config(cfg).label_pixels
    want = buffer.sample_batch(
        buf, jax.random.PRNGKey(6), 32, cfg.model.history, cfg.train.view_dropout, cfg.model.polar.invalid_id,
        px, weights=buffer.frame_weights(buf, cfg.model.polar, px, near_weight=3.0, near_dist=1.5),
    )  # fmt: skip
    jax.tree.map(np.testing.assert_array_equal, got, want)
