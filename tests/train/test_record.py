"""Recording expert episodes: the recorded facts against the environment, waypoints, keys, argument checks."""

import json
import math

import jax
import numpy as np
import pytest
from recorded import CFG, EPISODES, KEY, STEPS, generate_small

from trackvla_jax import polar_cot
from trackvla_jax.train import data, record, shards


def test_layout_and_manifest(generated):
    out, manifest, ds = generated
    a = ds.arrays
    t_len = STEPS + 1
    assert a["obs"].shape == (EPISODES, t_len, 1, 32, 32, 3) and a["obs"].dtype == np.uint8
    assert a["waypoints"].shape == (EPISODES, t_len, shards.NUM_WAYPOINTS, 3)
    assert a["human_pixels"].shape == (EPISODES, t_len, 1, CFG.max_humans)
    assert a["instruction"].shape == (EPISODES, 16) and a["instruction"].dtype == np.int32
    np.testing.assert_array_equal(a["episode"], np.arange(EPISODES))
    # alive is a prefix of `length` frames; the last frame is never alive (no command recorded from it)
    np.testing.assert_array_equal(a["alive"], np.arange(t_len)[None] < a["length"][:, None])
    assert not a["alive"][:, -1].any()
    on_disk = json.loads((out / shards.MANIFEST).read_text())
    assert on_disk["complete"] and on_disk["num_episodes"] == EPISODES
    assert [s["episodes"] for s in on_disk["shards"]] == [2, 2]
    assert on_disk["env"]["split"] == "STT" and on_disk["env"]["steps"] == STEPS
    assert on_disk["env"]["label_pixels"] == CFG.label_pixel_frac * CFG.image_size**2
    q = on_disk["quality"]["STT"]
    assert q["episodes"] == EPISODES
    assert q["tracking_rate"] == pytest.approx(float(np.mean(a["tracking_rate"])), abs=1e-6)
    assert q["invalid_label_frac"] == pytest.approx(float(np.mean(~a["label_valid"][a["alive"]])))
    assert manifest.complete


def test_labels_are_polar_cot_of_the_recorded_target(generated):
    _, _, ds = generated
    a = ds.arrays
    want = polar_cot.encode(CFG.polar, a["target_rel"][..., 0], a["target_rel"][..., 1], a["label_valid"])
    np.testing.assert_array_equal(a["label"], np.asarray(want))
    # the validity rule of the environment: enough target pixels and within range
    px = a["human_pixels"][..., 0].sum(-1)
    thr = CFG.label_pixel_frac * CFG.image_size**2
    np.testing.assert_array_equal(a["label_valid"], (px >= thr) & (a["target_rel"][..., 1] <= 5.0))


def _numpy_waypoints(pose, length, m):
    """Independent reimplementation of the documented rule, one (episode, t) at a time."""
    e, t_len = pose.shape[:2]
    out = np.zeros((e, t_len, m, 3))
    for i in range(e):
        for t in range(int(length[i])):
            x0, y0, th0 = (float(v) for v in pose[i, t])
            for j in range(m):
                x, y, th = (float(v) for v in pose[i, min(t + 1 + j, int(length[i]))])
                dx, dy = x - x0, y - y0
                dth = (th - th0 + math.pi) % (2 * math.pi) - math.pi
                out[i, t, j] = (
                    math.cos(th0) * dx + math.sin(th0) * dy,
                    -math.sin(th0) * dx + math.cos(th0) * dy,
                    dth,
                )
    return out


def test_waypoints_follow_the_recorded_poses(generated):
    _, _, ds = generated
    a = ds.arrays
    want = _numpy_waypoints(a["robot_pose"], a["length"], shards.NUM_WAYPOINTS)
    np.testing.assert_allclose(a["waypoints"], want, atol=2e-5)
    # the frozen world after the end: the recorded poses past `length` repeat the terminal pose
    for i in range(EPISODES):
        n = int(a["length"][i])
        tail = a["robot_pose"][i, n:]
        np.testing.assert_array_equal(tail, np.broadcast_to(tail[0], tail.shape))
    # the expert moved: waypoints are not trivially zero
    assert np.abs(a["waypoints"][a["alive"]][:, 0, :2]).max() > 0.01


def test_future_waypoints_end_rule_and_checks():
    pose = np.zeros((1, 5, 3), np.float32)
    pose[0, :, 0] = [0.0, 1.0, 2.0, 3.0, 9.0]  # frame 4 is past length 3: never used
    w = record.future_waypoints(pose, np.array([3]), horizon=3)
    np.testing.assert_allclose(w[0, 0, :, 0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(w[0, 2, :, 0], [1.0, 1.0, 1.0])  # the terminal pose, repeated
    assert np.all(w[0, 3:] == 0)
    with pytest.raises(ValueError, match="length"):
        record.future_waypoints(pose, np.array([5]))
    with pytest.raises(ValueError, match="robot_pose"):
        record.future_waypoints(pose[0], np.array([3]))


def test_frame_zero_is_a_fresh_reset(generated):
    """Determinism, and the in-jit QA facts against the reset's own segmentation."""
    _, _, ds = generated
    a = ds.arrays
    env = record._env(CFG)
    reset = jax.jit(env.reset)
    for i in (1, 3):
        reset_key, _ = record.episode_keys(KEY, i)
        state = jax.device_get(reset(reset_key))
        np.testing.assert_array_equal(a["obs"][i, 0], state.obs)
        np.testing.assert_array_equal(a["instruction"][i], state.instruction)
        np.testing.assert_array_equal(a["robot_pose"][i, 0], state.info["robot_pose"])
        assert a["label"][i, 0] == state.info["label"]
        app = state.sim.humans.appearance
        np.testing.assert_array_equal(a["shirt"][i], app.shirt)
        np.testing.assert_array_equal(a["hat"][i], app.hat)
        seg = state.info["seg"]  # [N, H, W]
        for h in range(CFG.max_humans):
            mask = seg[0] == h + 1
            assert a["human_pixels"][i, 0, 0, h] == mask.sum()
            col = np.nonzero(mask)[1].mean() if mask.any() else -1.0
            assert a["human_col"][i, 0, 0, h] == pytest.approx(col, abs=1e-4)


def test_episode_does_not_depend_on_num_worlds(generated, tmp_path):
    _, _, ds = generated
    one = generate_small(tmp_path / "one", num_worlds=1, shard_episodes=3, num_episodes=3)
    assert [s["episodes"] for s in one.shards] == [3]
    got = data.Dataset(tmp_path / "one").arrays
    for k, v in got.items():
        np.testing.assert_array_equal(v, ds.arrays[k][:3], err_msg=k)


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_episodes"):
        record.generate(CFG, tmp_path / "x", 0, KEY, progress=False)
    with pytest.raises(ValueError, match="num_worlds"):
        record.generate(CFG, tmp_path / "x", 2, KEY, num_worlds=0, progress=False)
    with pytest.raises(ValueError, match="key"):
        record.generate(CFG, tmp_path / "x", 2, np.arange(3.0), progress=False)
    with pytest.raises(ValueError, match="env_cfg"):
        record.generate({"split": "STT"}, tmp_path / "x", 2, KEY, progress=False)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="out_dir"):
        record.generate(CFG, tmp_path / "file", 2, KEY, progress=False)


def test_episode_keys_batched_equals_single():
    reset, act = record.episode_keys(KEY, np.arange(3))
    for i in range(3):
        r, a = record.episode_keys(KEY, i)
        np.testing.assert_array_equal(reset[i], r)
        np.testing.assert_array_equal(act[i], a)
    assert not np.array_equal(reset[0], reset[1])
