"""Expert-demonstration datasets: recorded facts against the environment, resuming, and the two samplers."""

import json
import math
import shutil

import jax
import numpy as np
import pytest
from synthetic import write_synthetic

from trackvla_jax import polar_cot
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim.env import EnvConfig
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, VOCAB, WordTokenizer
from trackvla_jax.train import data

CFG = EnvConfig(split="STT", num_views=1, image_size=32)
KEY = jax.random.PRNGKey(3)
EPISODES, STEPS = 4, 40
TOK = WordTokenizer()


def _generate(out, num_worlds=2, shard_episodes=2, num_episodes=EPISODES, steps=STEPS):
    return data.generate(
        CFG, out, num_episodes, KEY, num_worlds=num_worlds, shard_episodes=shard_episodes, steps=steps,
        progress=False,
    )  # fmt: skip


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """(directory, manifest, Dataset) of the one small generated dataset shared by this module."""
    out = tmp_path_factory.mktemp("expert") / "stt"
    manifest = _generate(out)
    return out, manifest, data.Dataset(out)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    """A synthetic 3-view dataset written through the shard writer (no simulation): for sampler logic."""
    out = tmp_path_factory.mktemp("fake")
    return out, write_synthetic(out, episodes=3, frames=12, views=3, size=16, humans=4, lengths=[11, 5, 1])


# ----------------------------------------------------------------------------------------------------
# Generation


def test_layout_and_manifest(generated):
    out, manifest, ds = generated
    a = ds.arrays
    t_len = STEPS + 1
    assert a["obs"].shape == (EPISODES, t_len, 1, 32, 32, 3) and a["obs"].dtype == np.uint8
    assert a["waypoints"].shape == (EPISODES, t_len, data.NUM_WAYPOINTS, 3)
    assert a["human_pixels"].shape == (EPISODES, t_len, 1, CFG.max_humans)
    assert a["instruction"].shape == (EPISODES, 16) and a["instruction"].dtype == np.int32
    np.testing.assert_array_equal(a["episode"], np.arange(EPISODES))
    # alive is a prefix of `length` frames; the last frame is never alive (no command recorded from it)
    np.testing.assert_array_equal(a["alive"], np.arange(t_len)[None] < a["length"][:, None])
    assert not a["alive"][:, -1].any()
    on_disk = json.loads((out / data.MANIFEST).read_text())
    assert on_disk["complete"] and on_disk["num_episodes"] == EPISODES
    assert [s["episodes"] for s in on_disk["shards"]] == [2, 2]
    assert on_disk["env"]["split"] == "STT" and on_disk["env"]["steps"] == STEPS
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
    want = _numpy_waypoints(a["robot_pose"], a["length"], data.NUM_WAYPOINTS)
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
    w = data.future_waypoints(pose, np.array([3]), horizon=3)
    np.testing.assert_allclose(w[0, 0, :, 0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(w[0, 2, :, 0], [1.0, 1.0, 1.0])  # the terminal pose, repeated
    assert np.all(w[0, 3:] == 0)
    with pytest.raises(ValueError, match="length"):
        data.future_waypoints(pose, np.array([5]))
    with pytest.raises(ValueError, match="robot_pose"):
        data.future_waypoints(pose[0], np.array([3]))


def test_frame_zero_is_a_fresh_reset(generated):
    """Determinism, and the in-jit QA facts against the reset's own segmentation."""
    _, _, ds = generated
    a = ds.arrays
    env = data._env(CFG)
    reset = jax.jit(env.reset)
    for i in (1, 3):
        reset_key, _ = data.episode_keys(KEY, i)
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


def test_resume_rewrites_only_the_missing_shard(generated, tmp_path):
    out, _, ds = generated
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    first, last = copy / "shard-00000.npz", copy / "shard-00001.npz"
    first_stat = first.stat()
    last.unlink()
    (copy / ".shard-00001.npz.x1y2.tmp").write_bytes(b"PK\x03\x04 half a zip")  # a crash mid-write
    again = _generate(copy)
    assert again.complete and (copy / "shard-00001.npz").is_file()
    assert first.stat().st_mtime_ns == first_stat.st_mtime_ns and first.stat().st_ino == first_stat.st_ino
    assert not list(copy.glob(".*.tmp"))
    np.testing.assert_equal(data.Dataset(copy).arrays, ds.arrays)
    # a finished directory is a no-op returning the same manifest
    before = (copy / data.MANIFEST).read_text()
    assert _generate(copy).shards == again.shards
    assert (copy / data.MANIFEST).read_text() == before
    # a shard damaged in place (same size) fails its checksum and is rewritten too
    raw = bytearray(first.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    first.write_bytes(bytes(raw))
    _generate(copy)
    np.testing.assert_equal(data.Dataset(copy).arrays, ds.arrays)
    # other arguments in the same directory: refused, naming what differs
    with pytest.raises(ValueError, match="num_episodes"):
        _generate(copy, num_episodes=EPISODES + 1)


def test_episode_does_not_depend_on_num_worlds(generated, tmp_path):
    _, _, ds = generated
    one = _generate(tmp_path / "one", num_worlds=1, shard_episodes=3, num_episodes=3)
    assert [s["episodes"] for s in one.shards] == [3]
    got = data.Dataset(tmp_path / "one").arrays
    for k, v in got.items():
        np.testing.assert_array_equal(v, ds.arrays[k][:3], err_msg=k)


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_episodes"):
        data.generate(CFG, tmp_path / "x", 0, KEY, progress=False)
    with pytest.raises(ValueError, match="num_worlds"):
        data.generate(CFG, tmp_path / "x", 2, KEY, num_worlds=0, progress=False)
    with pytest.raises(ValueError, match="key"):
        data.generate(CFG, tmp_path / "x", 2, np.arange(3.0), progress=False)
    with pytest.raises(ValueError, match="env_cfg"):
        data.generate({"split": "STT"}, tmp_path / "x", 2, KEY, progress=False)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="out_dir"):
        data.generate(CFG, tmp_path / "file", 2, KEY, progress=False)


def test_episode_keys_batched_equals_single():
    reset, act = data.episode_keys(KEY, np.arange(3))
    for i in range(3):
        r, a = data.episode_keys(KEY, i)
        np.testing.assert_array_equal(reset[i], r)
        np.testing.assert_array_equal(act[i], a)
    assert not np.array_equal(reset[0], reset[1])


# ----------------------------------------------------------------------------------------------------
# Loading


def test_missing_and_corrupt_directories_raise(generated, tmp_path):
    with pytest.raises(FileNotFoundError, match="out_dir"):
        data.Dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="manifest"):
        data.Dataset(tmp_path / "empty")
    out, _, _ = generated
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    shard = bad / "shard-00001.npz"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"shard .*shard-00001\.npz is corrupt"):
        data.Dataset(bad)
    shard.write_bytes(bytes(raw[: len(raw) // 3]))  # truncated
    with pytest.raises(ValueError, match="corrupt"):
        data.Dataset(bad)
    shard.unlink()
    with pytest.raises(FileNotFoundError, match="missing"):
        data.Dataset(bad)
    (bad / data.MANIFEST).write_text("{not json")
    with pytest.raises(ValueError, match="manifest"):
        data.Dataset(bad)


# ----------------------------------------------------------------------------------------------------
# Tracking batches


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


# ----------------------------------------------------------------------------------------------------
# Question answering


def _recount(ds, e, t):
    """Independent facts of a frame: visible slots, the front person, from the recorded pixels."""
    a = ds.arrays
    thr = CFG.label_pixel_frac * ds.image_size**2
    px, col = a["human_pixels"][e, t, 0], a["human_col"][e, t, 0]
    vis = [h for h in range(px.size) if px[h] >= thr and a["active"][e, h]]
    front = min(vis, key=lambda h: abs(col[h] - (ds.image_size - 1) / 2)) if vis else None
    return vis, front, col


def test_qa_batch_answers_are_right(generated):
    _, _, ds = generated
    a = ds.arrays
    n = 300
    b = ds.qa_batch(np.random.default_rng(5), batch=n)
    assert b["frames"].shape == (n, 1, 32, 32, 3) and b["view_mask"].all()
    assert b["tokens"].shape == (n, 28) and b["tokens"].dtype == np.int32
    assert b["answer_mask"].shape == (n, 28) and b["answer_mask"].dtype == bool
    assert b["tokens"].min() >= 0 and b["tokens"].max() < len(VOCAB)
    assert not (b["tokens"] == 1).any()  # no <unk>
    assert set(b["kind"].tolist()) == set(range(len(data.QA_KINDS)))
    for i in range(n):
        e, t = b["episode"][i], b["t"][i]
        np.testing.assert_array_equal(b["frames"][i], a["obs"][e, t])
        toks, mask = b["tokens"][i], b["answer_mask"][i]
        used = np.nonzero(toks != PAD_ID)[0]
        assert np.array_equal(used, np.arange(used.size))  # question, answer, then only padding
        ans_pos = np.nonzero(mask)[0]
        assert ans_pos.size == 2 and ans_pos[-1] == used[-1] and np.all(np.diff(ans_pos) == 1)
        question = [VOCAB[x] for x in toks[: ans_pos[0]]]
        answer = [VOCAB[x] for x in toks[ans_pos]]
        assert answer[-1] == "." and question[-1] == "?"
        vis, front, col = _recount(ds, e, t)
        kind = data.QA_KINDS[b["kind"][i]]
        if kind == "count":
            assert question == TOK.words("how many people are there ?")
            assert (
                answer[0]
                == ["zero", "one", "two", "three", "four", "five", "six", "seven", "eight"][len(vis)]
            )
        elif kind == "attribute":
            garment = question[2]
            value = int(a[garment][e, front])
            assert answer[0] == ("no" if value < 0 else COLOR_NAMES[value])
        elif kind == "yes_no":
            garment = "shirt" if question[-2] == "shirt" else "pants"
            said = question[-3]  # "... wear a <c> shirt ?" or "... wear <c> pants ?"
            truth = COLOR_NAMES[int(a[garment][e, front])]
            assert answer[0] == ("yes" if said == truth else "no")
        else:
            assert len(vis) == 2
            desc = question[6:-1]
            owners = [
                h for h in vis
                if desc == data.describe(a["shirt"][e, h], a["pants"][e, h], a["hat"][e, h], a["tall"][e, h])
            ]  # fmt: skip
            assert len(owners) == 1
            if 0 in vis:
                assert owners == [0]  # the target is described when it is one of the two
            other = next(h for h in vis if h != owners[0])
            assert answer[0] == ("left" if col[owners[0]] < col[other] else "right")


def test_qa_kinds_are_balanced_and_yes_no_too(generated):
    _, _, ds = generated
    b = ds.qa_batch(np.random.default_rng(6), batch=2000)
    kinds = np.bincount(b["kind"], minlength=4) / 2000
    # count is always valid; attribute and yes_no whenever anybody is visible (every frame here)
    assert kinds[0] == pytest.approx(kinds[3], abs=0.05) and kinds[1] > 0.2
    yn = b["kind"] == data.QA_KINDS.index("yes_no")
    first = b["tokens"][yn][np.arange(yn.sum()), b["answer_mask"][yn].argmax(-1)]
    assert np.mean(first == TOK.id("yes")) == pytest.approx(0.5, abs=0.08)


def test_qa_batch_rejects_bad_input(fake):
    _, ds = fake
    with pytest.raises(ValueError, match="batch"):
        ds.qa_batch(np.random.default_rng(0), 0)
    with pytest.raises(ValueError, match="question_len"):
        ds.qa_batch(np.random.default_rng(0), 2, question_len=10)
    with pytest.raises(ValueError, match="answer_len"):
        ds.qa_batch(np.random.default_rng(0), 2, answer_len=1)


def test_qa_generators_on_hand_made_facts():
    rng = np.random.default_rng(0)
    facts = {
        "visible": np.array([True, True, False]),
        "col": np.array([20.0, 5.0, -1.0]),
        "width": 32,
        "shirt": np.array([0, 1, 2]),
        "pants": np.array([5, 5, 5]),
        "hat": np.array([-1, 3, -1]),
        "tall": np.array([True, False, True]),
    }
    q, a = data._q_match(rng, facts)
    assert " ".join(q) == (
        "which one matches the description of the tall person in the red shirt and black pants "
        "without a hat ?"
    )
    assert a == ["right", "."]
    assert data._q_count(rng, facts)[1] == ["two", "."]
    code = data._appearance_code(facts["shirt"], facts["pants"], facts["hat"], facts["tall"])
    valid = data.qa_validity(facts["visible"][None], facts["col"][None], code[None], 32)
    np.testing.assert_array_equal(valid, [[True, True, True, True]])
    # too close together, or nobody visible
    valid = data.qa_validity(
        np.array([[True, True, False], [False] * 3]),
        np.array([[10.0, 11.0, -1], [-1] * 3]),
        np.stack([code, code]),
        32,
    )
    np.testing.assert_array_equal(valid, [[True, True, False, True], [False, True, False, False]])
    for _ in range(20):  # the front person (nearest the centre, column 20 vs 5) is slot 0
        q, a = data._q_attribute(rng, facts)
        assert a[0] == {"shirt": "red", "pants": "black", "hat": "no"}[q[2]]
    palette = set(hu.PANTS_COLORS.tolist())
    for _ in range(20):
        q, a = data._q_yes_no(rng, facts)
        if q[-2] == "pants":
            assert COLOR_NAMES.index(q[-3]) in palette


def test_stats(generated):
    _, _, ds = generated
    s = ds.stats()
    assert s["episodes"] == EPISODES and s["alive_frames"] == int(ds.arrays["alive"].sum())
    assert s["frames"] == EPISODES * (STEPS + 1)
    assert set(s["qa_kinds"]) == set(data.QA_KINDS)
    assert s["qa_kinds"]["count"] == s["alive_frames"]
    assert 0 < s["qa_kinds"]["match"] <= s["alive_frames"]
    assert 0.0 <= s["invalid_label_frac"] <= 1.0
