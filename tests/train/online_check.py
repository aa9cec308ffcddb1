"""Online training end to end, run in a fresh process by test_dagger.py: the expert relabel, a round
re-simulated from its commands, the ring insert, resume after a stop, and the CLI."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_dagger import CFG, OVERRIDES

from trackvla_jax import agent, cli
from trackvla_jax import model as model_lib
from trackvla_jax.configs import get_config
from trackvla_jax.sim import policies
from trackvla_jax.sim.env import make_env
from trackvla_jax.sim.robot import poses_to_waypoints
from trackvla_jax.sim.rollout import plan_waypoints, rollout
from trackvla_jax.train import buffer, dagger, qa, record
from trackvla_jax.train import step as step_lib
from trackvla_jax.train.export import load_export_meta
from trackvla_jax.train.loop import finished, load_policy_params


def test_relabel_equals_a_separate_expert_rollout():
    env = make_env(agent.env_config(CFG))
    expert = policies.expert(env.cfg.robot)
    key = jax.random.PRNGKey(5)
    s0 = jax.jit(env.reset)(key)
    # one expert rollout: the poses after commands 1..14, and the state and carry each command was chosen in
    keep = lambda tr: (tr.next_state.info["robot_pose"], tr.state, tr.carry)
    run = jax.jit(lambda s: rollout(env, expert, s, expert.init(s), key, 14, keep))
    _, _, (poses, states, carries) = run(s0)
    t = 5
    s_t, c_t = jax.tree.map(lambda x: x[t], (states, carries))  # the state and carry after t commands
    plan = jax.jit(lambda s, c: plan_waypoints(env, expert, s, c, 8))(s_t, c_t)
    want = poses_to_waypoints(poses[t - 1], poses[t : t + 8])
    np.testing.assert_allclose(np.asarray(plan), np.asarray(want), atol=1e-5)
    assert float(jnp.abs(plan[-1, :2]).max()) > 0.05  # the expert moved: the check compares something


@pytest.fixture(scope="module")
def collected():
    # committed to the device as fit_online's parameters are: the collection program compiled here is theirs
    params = jax.device_put(model_lib.init_params(CFG.model, 0), jax.local_devices()[0])
    return params, dagger.collect(CFG, params, 1)  # round 1: beta 0.5, learner and noisy expert mixed


def test_collected_round_is_reproduced_from_its_commands(collected):
    _, (rows, actions, episodes) = collected
    assert rows.obs.shape == (2, 12, 1, 64, 64, 3) and actions.shape == (2, 12, 3)
    assert set(episodes) >= {"success", "tracking_rate"}
    reasoning = (np.asarray(rows.token), np.asarray(rows.confidence))
    again, actions2, _ = dagger.collect(CFG, None, 1, actions=np.asarray(actions), reasoning=reasoning)
    for field in dataclasses.fields(buffer.Buffer):
        a, b = np.asarray(getattr(rows, field.name)), np.asarray(getattr(again, field.name))
        np.testing.assert_array_equal(a, b, err_msg=field.name)  # every frame byte for byte
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(actions2))
    with pytest.raises(ValueError, match="actions"):
        dagger.collect(CFG, None, 1, actions=np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="reasoning"):
        dagger.collect(
            CFG, None, 1, actions=np.asarray(actions), reasoning=(reasoning[0][:, :5], reasoning[1])
        )


def test_a_collection_in_chunks_plays_the_same_episodes(collected):
    """``dagger.collect_chunks=2`` plays the two worlds one after the other: the round comes back as the
    whole round at once does. Frames, labels and outcomes byte for byte; floats to rounding, since XLA may
    sum a batch of one world in another order than a batch of two (seen: the expert's waypoints, 2e-7 m)."""
    params, (rows, actions, episodes) = collected
    chunked = get_config("tiny", [*OVERRIDES, "dagger.collect_chunks=2"])
    got, got_actions, got_episodes = dagger.collect(chunked, params, 1)
    want = {f.name: getattr(rows, f.name) for f in dataclasses.fields(buffer.Buffer)}
    have = {f.name: getattr(got, f.name) for f in dataclasses.fields(buffer.Buffer)}
    want.update(actions=actions, **{f"episodes.{k}": v for k, v in episodes.items()})
    have.update(actions=got_actions, **{f"episodes.{k}": v for k, v in got_episodes.items()})
    for name, a in want.items():
        a, b = np.asarray(a), np.asarray(have[name])
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(b, a, err_msg=name)
    with pytest.raises(ValueError, match=r"dagger\.collect_chunks: expected a divisor of dagger\.worlds"):
        get_config("tiny", [*OVERRIDES, "dagger.collect_chunks=3"])


def test_collected_reasoning_is_the_learners_own(collected):
    """The recorded token and confidence of frame t are the ones the learner alone computes from the
    states of the episode (replayed here from its commands), step by step."""
    params, (rows, actions, _) = collected
    env = make_env(agent.env_config(CFG))
    reset_keys, act_keys = dagger.round_keys(CFG, 1)
    s0 = jax.jit(env.reset)(reset_keys[0])
    rep = policies.replay(np.asarray(actions[0]))
    keep = lambda tr: tr.state
    _, _, states = jax.jit(lambda s: rollout(env, rep, s, rep.init(s), act_keys[0], 12, keep))(s0)
    learner = agent.sim_policy(params, CFG.model)
    act, carry = jax.jit(learner.act), learner.init(s0)
    for t in range(12):
        state_t = jax.tree.map(lambda x, t=t: x[t], states)
        carry, _ = act(carry, state_t, jax.random.PRNGKey(t))
        assert int(carry.prev_token) == int(rows.token[0, t]), t
        np.testing.assert_allclose(float(carry.prev_confidence), float(rows.confidence[0, t]), rtol=1e-4)
        # the question facts of the frame: the front view's humans, as a recorded dataset keeps them
        px, col = record.human_pixels(state_t.info["seg"], env.cfg.max_humans, env.cfg.image_size)
        want = np.asarray(px[0] >= env.cfg.label_pixels) & np.asarray(s0.sim.humans.active)
        np.testing.assert_array_equal(np.asarray(rows.visible[0, t]), want)
        np.testing.assert_array_equal(np.asarray(rows.column[0, t]), np.asarray(col[0]))
        # the target's pixels per view, whose sum the label's rule reads (re-applied to the kept views)
        np.testing.assert_array_equal(np.asarray(rows.target_pixels[0, t]), np.asarray(px[:, 0]))
    assert np.asarray(rows.visible[:, :, 0]).any()  # the target is in view at some frames
    app = s0.sim.humans.appearance
    want = np.stack([np.asarray(x, np.int32) for x in (app.shirt, app.pants, app.hat, app.tall)], -1)
    np.testing.assert_array_equal(np.asarray(rows.appearance[0]), want)
    # a valid sector at a confidence that changes from frame to frame (an untrained model's is small)
    assert np.all(np.asarray(rows.token) != CFG.model.polar.invalid_id)
    assert 0 < float(rows.confidence.min()) < float(rows.confidence.max())


def test_online_step_places_the_memory_with_the_recorded_reasoning(collected):
    """``dagger.tim_own_tokens``: the batch's memory comes from the buffer's tokens and confidences. With the
    labels stored there at confidence 1 it trains exactly as without the option; with the learner's own
    reasoning, otherwise."""
    _, (rows, _, _) = collected
    own_cfg = get_config("tiny", [*OVERRIDES, "dagger.tim_own_tokens=true"])
    state = lambda: jax.device_put(step_lib.init_train_state(CFG), jax.local_devices()[0])
    fill = lambda r: buffer.insert(CFG, buffer.init_buffer(CFG), r, 0)
    key = jax.random.PRNGKey(2)
    valid = rows.label != CFG.model.polar.invalid_id
    as_labels = rows.replace(token=rows.label, confidence=valid.astype(jnp.float32))
    _, plain = dagger.online_step(CFG)(state(), fill(rows), key)
    _, own_labels = dagger.online_step(own_cfg)(state(), fill(as_labels), key)
    _, own = dagger.online_step(own_cfg)(state(), fill(rows), key)
    np.testing.assert_allclose(float(own_labels["loss/total"]), float(plain["loss/total"]), rtol=1e-6)
    assert abs(float(own["loss/total"]) - float(plain["loss/total"])) > 1e-6
    # tiny trains question-answer samples (train.qa_batch_size 8) from the same buffer; 0 trains none
    no_qa = get_config("tiny", [*OVERRIDES, "train.qa_batch_size=0"])
    _, without = dagger.online_step(no_qa)(state(), fill(rows), key)
    assert float(plain["loss/text"]) > 0 and "loss/text" not in without
    np.testing.assert_allclose(
        float(plain["loss/total"]) - CFG.train.beta_text * float(plain["loss/text"]),
        float(without["loss/total"]), rtol=1e-5,
    )  # fmt: skip
    asked = [float(plain[f"text/{k}_asked"]) for k in qa.QA_KINDS]  # every question counted under its kind
    assert sum(asked) == CFG.train.qa_batch_size and "text/match_asked" not in without
    assert all(0 <= float(plain[f"text/{k}_right"]) <= n for k, n in zip(qa.QA_KINDS, asked))


def test_insert_fills_the_ring_slot(collected):
    _, (rows, _, _) = collected
    buf = buffer.insert(CFG, buffer.init_buffer(CFG), rows, 3)  # round 3 -> slot 1 of 2
    length = np.asarray(buf.length)
    assert np.all(length[:2] == 0) and np.all(length[2:] == np.asarray(rows.length))
    np.testing.assert_array_equal(np.asarray(buf.obs)[2:], np.asarray(rows.obs))


def test_fit_online_resumes_to_the_same_parameters(tmp_path):
    whole = dagger.fit_online(CFG, tmp_path / "whole", progress=False)
    dagger.fit_online(CFG, tmp_path / "cut", progress=False, stop_at_round=1)  # "killed" after round 1
    assert not (tmp_path / "cut" / "params").exists() and not finished(tmp_path / "cut", CFG)
    # out of time before round 2: it stops on round 1's checkpoint and exports what it reached
    dagger.fit_online(CFG, tmp_path / "cut", progress=False, time_budget_s=0.0)
    meta = load_export_meta(tmp_path / "cut" / "params")
    assert (meta["step"], meta["round"]) == (CFG.train.steps // CFG.dagger.rounds, 0)
    assert cli._trained_label(tmp_path / "cut", CFG) == "tiny, step 2 of 4"  # what `eval` calls it
    assert not finished(tmp_path / "cut", CFG)  # what `ablation.py` reads: train it on, do not evaluate
    resumed = dagger.fit_online(CFG, tmp_path / "cut", progress=False)
    assert int(resumed.step) == int(whole.step) == CFG.train.steps
    for a, b in zip(jax.tree.leaves(whole.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert sorted(p.name for p in (tmp_path / "cut" / "rounds").iterdir()) == [
        "round-00000.npz", "round-00001.npz",
    ]  # fmt: skip
    assert cli._trained_label(tmp_path / "cut", CFG) == "tiny"  # the finished run's export replaced it
    assert finished(tmp_path / "cut", CFG) and finished(tmp_path / "cut" / "params", CFG)
    exported = load_policy_params(tmp_path / "whole", CFG)
    meta = load_export_meta(tmp_path / "whole" / "params")  # the export says where its run ended
    assert (meta["step"], meta["round"]) == (CFG.train.steps, CFG.dagger.rounds - 1)
    assert meta["device"] == jax.devices()[0].device_kind  # `ablation.py` records it as the training card
    np.testing.assert_array_equal(
        np.asarray(jax.tree.leaves(exported)[0]), np.asarray(jax.tree.leaves(whole.params)[0])
    )
    with pytest.raises(ValueError, match="different config"):
        dagger.fit_online(get_config("tiny", ["dagger.worlds=2"]), tmp_path / "whole", progress=False)


def test_cli_train_without_data_trains_online(tmp_path, capsys):
    from trackvla_jax.cli import main

    assert main(["train", "--config", "tiny", "--workdir", str(tmp_path), "--set", *OVERRIDES]) == 0
    assert "online to step 4 of 4" in capsys.readouterr().out
    assert (tmp_path / "params").is_dir() and len(list((tmp_path / "rounds").iterdir())) == 2
    # eval reads the config saved with the parameters: no --config, the workdir or its params folder
    for where in (tmp_path, tmp_path / "params"):
        argv = [
            "eval",
            "--policy",
            "trackvla",
            "--checkpoint",
            str(where),
            "--episodes",
            "1",
            "--worlds",
            "1",
        ]
        assert main(argv) == 0
        assert (
            "evaluating trackvla (tiny) on STT: 1 episodes, 1 worlds, 1 view(s) at 64 px"
            in capsys.readouterr().out
        )
    assert main(["eval", "--policy", "trackvla", "--checkpoint", str(tmp_path), "--config", "small"]) == 2
    assert "trained with 'tiny', not 'small'" in capsys.readouterr().err
