"""The device ring buffer of online training: batches drawn inside jit (`train.buffer`)."""

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.train import buffer


def _buffer(lengths, t=6, views=2, size=4):
    e = len(lengths)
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
    )


def test_sample_batch_draws_alive_frames_with_their_history():
    buf = _buffer([5, 0, 3])
    b = buffer.sample_batch(buf, jax.random.PRNGKey(0), 256, history=2, view_dropout=0.5, invalid_id=999)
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


def test_sample_batch_with_the_learners_reasoning():
    """``own``: the learner's recorded tokens and confidences of the same frames as the labels
    (``<invalid>`` and 0 before the episode); the rest of the batch is the one drawn without it."""
    buf = _buffer([5, 0, 3])
    key = jax.random.PRNGKey(3)
    plain = buffer.sample_batch(buf, key, 64, history=2, view_dropout=0.0, invalid_id=999)
    own = buffer.sample_batch(buf, key, 64, history=2, view_dropout=0.0, invalid_id=999, own=True)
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
