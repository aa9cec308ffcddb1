"""Auto-reset from a bank (`sim.wrappers`) and the evaluation built on it, against episodes played alone."""

import functools

import jax
import numpy as np
import pytest
from render_worlds import same_frames

from trackvla_jax.sim import evaluate, metrics, policies
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.rollout import rollout
from trackvla_jax.sim.wrappers import EpisodeBank, episodic

ENV = make_env(EnvConfig(split="STT", num_views=1, image_size=32))
STEPS = ENV.cfg.eval_protocol.max_steps


@functools.cache
def _bank():
    """The module's one bank, 2 worlds x 2 episodes (one compiled reset); world 0's row serves one world."""
    return evaluate.episode_bank(ENV, jax.random.PRNGKey(5), 2, 2)


def _alone(policy, states):
    """Episodes [B], each played alone to its end: obs [B, T, ...], done [B, T], final metrics records."""
    keep = lambda tr: (tr.next_state.obs, tr.next_state.done)
    one = lambda s: rollout(ENV, policy, s, policy.init(s), jax.random.PRNGKey(0), STEPS, keep)
    final, _, (obs, done) = jax.jit(jax.vmap(one))(states)
    rec = jax.vmap(lambda m: metrics.record(ENV.cfg.eval_protocol, m))(final.metrics)
    return np.asarray(obs), np.asarray(done), jax.device_get(rec)


def _flat():
    """The bank's 4 episodes world-major ([4] leaves): world 0's two first."""
    return jax.tree.map(lambda x: x.reshape(4, *x.shape[2:]), _bank())


def test_auto_reset_keeps_the_terminal_observation_and_metrics():
    bank = jax.tree.map(lambda x: x[0], _bank())
    # a policy with a carry (a leak into the second episode would show); the 4 episodes alone are the
    # program the evaluation test below compiles too
    pol = policies.color_servo()
    second = jax.tree.map(lambda x: x[1], bank)
    obs, done, rec = _alone(pol, _flat())
    (obs1, obs2), (done1, done2) = obs[:2], done[:2]
    rec1, rec2 = ({k: v[i] for k, v in rec.items()} for i in (0, 1))
    end1, end2 = int(np.argmax(done1)), int(np.argmax(done2))  # the steps that ended each episode
    assert done1[end1] and done2[end2]  # each within STEPS, so both fit the 2 * STEPS below

    env, wpol = EpisodeBank(ENV), episodic(pol)
    keep = lambda tr: {
        "obs": tr.next_state.obs, "done": tr.next_state.done, "episode": tr.next_state.info["episode"],
        "first": tr.next_state.info["first"], "finished": tr.next_state.info["finished"],
        "terminal_obs": tr.next_state.info["terminal_obs"], "terminal": tr.next_state.info["terminal"],
    }  # fmt: skip
    start = jax.jit(env.reset)(bank)
    assert bool(start.info["first"]) and int(start.info["episode"]) == 0
    _, _, r = jax.jit(lambda s: rollout(env, wpol, s, wpol.init(s), jax.random.PRNGKey(0), 2 * STEPS, keep))(
        start
    )
    r = jax.device_get(r)
    # the first episode, then at its last step the terminal observation and metrics are kept ...
    same_frames(r["obs"][:end1], obs1[:end1])
    assert np.flatnonzero(r["finished"]).tolist() == [end1, end1 + 1 + end2]
    same_frames(r["terminal_obs"][end1], obs1[end1])
    for k, v in rec1.items():
        np.testing.assert_array_equal(r["terminal"][k][end1], v, err_msg=k)
    # ... while the world has moved on to the second banked episode, from its reset state
    same_frames(r["obs"][end1], second.obs)
    assert r["episode"][end1] == 1 and r["first"][end1] and not r["done"][end1]
    b = end1 + 1  # the second episode's steps, as played alone
    same_frames(r["obs"][b : b + end2 + 1], obs2[: end2 + 1])
    same_frames(r["terminal_obs"][b + end2], obs2[end2])
    for k, v in rec2.items():
        np.testing.assert_array_equal(r["terminal"][k][b + end2], v, err_msg=k)
    # after the last banked episode the world stays frozen and done
    assert r["done"][b + end2 :].all() and (r["episode"][b + end2 :] == 2).all()
    same_frames(r["obs"][-1], obs2[end2])


@functools.cache
def _evaluated(menu: bool):
    """`run_episodes` of the colour servo on the bank (a policy that carries state from step to step, so a
    leaked carry would show): alone, or as one row of a `policies.menu` after the random policy."""
    pol = policies.color_servo()
    if menu:
        pol = policies.menu((policies.random_policy(), pol))[1]
    return evaluate.run_episodes(ENV, pol, None, 4, 2, chunk=40, progress=False, bank=_bank())


def test_evaluation_equals_every_banked_episode_played_alone():
    """`run_episodes` (chunks of the banked rollout, carries restarted per episode) == each episode alone."""
    recs, timing = _evaluated(menu=False)
    pol = policies.color_servo()
    assert timing["worlds"] == 2
    flat = _flat()  # world-major, as the records are
    _, _, want = _alone(pol, flat)
    for k, v in want.items():
        np.testing.assert_allclose(recs[k], v, err_msg=k)
    np.testing.assert_array_equal(recs["lookalikes"], np.asarray(flat.sim.lookalikes))
    np.testing.assert_array_equal(recs["tailgater"], np.asarray(flat.sim.tailgater))


def test_a_menu_row_plays_as_its_policy_alone():
    # the colour servo as row 1 of a menu: the switch picks its branch, its carry restarts per episode
    # and its keys are its own, so its records equal its own evaluation's (same bank, same keys)
    got, _ = _evaluated(menu=True)
    want, _ = _evaluated(menu=False)
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, err_msg=k)
    rows = policies.menu((policies.stationary(), policies.color_servo()))
    assert [p.name for p in rows] == ["stationary", "color_servo"] and rows[0].bind is rows[1].bind
    with pytest.raises(ValueError, match="pols: expected a non-empty sequence of Policy"):
        policies.menu(())


def test_bank_arguments_are_checked():
    with pytest.raises(ValueError, match=r"env: expected a sim\.env\.Env"):
        EpisodeBank("STT")
    bank = jax.tree.map(lambda x: x[0], _bank())
    with pytest.raises(ValueError, match="bank: expected"):
        EpisodeBank(ENV).reset(bank.obs)
    banked = jax.eval_shape(EpisodeBank(ENV).reset, bank)
    with pytest.raises(ValueError, match="not EpisodeBank states"):
        EpisodeBank(ENV).reset(jax.tree.map(lambda x: jax.numpy.zeros((1, *x.shape), x.dtype), banked))


def test_equal_environments_are_interchangeable():
    # an Env (and its EpisodeBank) is a pure function of its config: equal configs compare and hash equal,
    # so evaluation's compiled reset is shared; a different config is a different environment
    a, b = make_env(EnvConfig(image_size=16)), make_env(EnvConfig(image_size=16))
    c = make_env(EnvConfig(image_size=16, split="DT"))
    assert a == b and hash(a) == hash(b) and a != c
    assert EpisodeBank(a) == EpisodeBank(b) and EpisodeBank(a) != EpisodeBank(c)
    assert evaluate._reset_many(a) is evaluate._reset_many(b)


def test_a_bank_reset_in_batches_keeps_every_episode_in_its_place():
    # 6 episodes in batches of 4 (the fixture's compiled size): keys 0-3, then 4, 5 and two of padding
    batched = evaluate.episode_bank(ENV, jax.random.PRNGKey(5), 3, 2, reset_batch=4)
    keys = jax.random.split(jax.random.PRNGKey(5), 6)  # key i does not depend on the count (threefry)
    tail = evaluate._reset_many(ENV)(keys[np.array([4, 5, 4, 5])])
    flat = lambda t: jax.tree.map(lambda x: np.asarray(x).reshape(x.shape[0] * x.shape[1], *x.shape[2:]), t)
    for a, head, rest in zip(
        *(jax.tree.leaves(t) for t in (flat(batched), flat(_bank()), tail)), strict=True
    ):
        assert a.shape[0] == 6
        np.testing.assert_array_equal(a[:4], head)  # the first batch is the one-shot bank of 4
        np.testing.assert_array_equal(a[4:], np.asarray(rest)[:2])  # the padded batch: its lanes are theirs
