"""The one rollout loop: step keys, what `record` sees, replay, and the episode video built on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from render_worlds import same_frames

from trackvla_jax.sim import policies, video
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.rollout import rollout

ENV = make_env(EnvConfig(split="STT", num_views=1, image_size=32))


def test_record_sees_each_transition_and_replay_reproduces_it():
    state = jax.jit(ENV.reset)(jax.random.PRNGKey(2))
    rand = policies.random_policy()
    keep = lambda tr: {
        "pose": tr.state.info["robot_pose"], "next_pose": tr.next_state.info["robot_pose"],
        "action": tr.action, "t": tr.next_state.sim.t,
    }  # fmt: skip
    run = jax.jit(lambda s, k: rollout(ENV, rand, s, rand.init(s), k, 8, keep))
    final, _, recs = run(state, jax.random.PRNGKey(4))
    np.testing.assert_array_equal(np.asarray(recs["t"]), np.arange(1, 9))
    np.testing.assert_array_equal(np.asarray(recs["pose"][1:]), np.asarray(recs["next_pose"][:-1]))
    # step t's key is fold_in(key, t): the actions are the policy's draws for those keys
    want = [rand.act(None, state, jax.random.fold_in(jax.random.PRNGKey(4), t))[1] for t in range(8)]
    np.testing.assert_allclose(np.asarray(recs["action"]), np.stack(want), rtol=1e-6)
    rep = policies.replay(recs["action"])
    final2, _, recs2 = jax.jit(lambda s: rollout(ENV, rep, s, rep.init(s), jax.random.PRNGKey(0), 8, keep))(
        state
    )
    np.testing.assert_array_equal(np.asarray(recs2["next_pose"]), np.asarray(recs["next_pose"]))
    np.testing.assert_array_equal(np.asarray(final2.obs), np.asarray(final.obs))


def test_rollout_and_replay_check_their_arguments():
    state = jax.jit(ENV.reset)(jax.random.PRNGKey(2))
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="steps: expected an int >= 1"):
            rollout(ENV, policies.stationary(), state, jnp.zeros(()), jax.random.PRNGKey(0), bad)
    with pytest.raises(ValueError, match=r"actions: expected float \[T, 3\]"):
        policies.replay(np.zeros((4, 2)))


def test_video_records_the_carry_after_each_step():
    rep = policies.replay(np.tile([[0.3, 0.0, 0.2]], (6, 1)))
    traj = video.record_episode(ENV, rep, jax.random.PRNGKey(1), steps=6, token_fn=lambda carry: carry)
    np.testing.assert_array_equal(traj["token"], np.arange(1, 7))  # the replay's step count after acting
    assert traj["obs"].shape == (6, 1, 32, 32, 3) and traj["robot"].shape == (6, 3)
    # entry t is the state step t acted in: the reset observation first, then the one step 1 led to
    state = jax.jit(ENV.reset)(jax.random.split(jax.random.PRNGKey(1))[0])
    np.testing.assert_array_equal(traj["obs"][0], np.asarray(state.obs))
    # started from that reset state instead of its key: the same episode (the same program)
    again = video.record_episode(ENV, rep, jax.random.PRNGKey(1), 6, lambda carry: carry, state=state)
    for k in ("obs", "robot", "token", "done"):
        np.testing.assert_array_equal(again[k], traj[k], err_msg=k)
    with pytest.raises(ValueError, match="state: expected the State of one world"):
        video.record_episode(ENV, rep, jax.random.PRNGKey(1), 6, state=jax.tree.map(lambda x: x[None], state))
    state = jax.jit(ENV.step)(state, jnp.asarray([0.3, 0.0, 0.2]))
    np.testing.assert_allclose(traj["robot"][1], np.asarray(state.info["robot_pose"]), atol=1e-6)
    same_frames(traj["obs"][1], state.obs)  # another compiled program: a pixel may move one level


def test_expert_keeps_the_route_gap_it_is_given():
    """`policies.expert(gap=...)` with a traced gap (the online teacher draws one per episode): a larger
    gap follows farther behind on the same episode."""
    state = jax.jit(ENV.reset)(jax.random.PRNGKey(3))

    def mean_dist(gap):
        pol = policies.expert(gap=gap)
        keep = lambda tr: tr.next_state.info["target_rel"][1]
        d = rollout(ENV, pol, state, pol.init(state), jax.random.PRNGKey(0), 90, keep)[2]
        return jnp.mean(d[45:])

    near, far = jax.jit(jax.vmap(mean_dist))(jnp.asarray([1.2, 3.2]))
    assert float(far) > float(near) + 0.5, (float(near), float(far))
