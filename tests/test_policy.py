"""The pure policy step: rollout under scan == step-by-step calls, carry semantics, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax import model as model_lib
from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import get_config
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.robot import waypoints_to_command


@pytest.fixture(scope="module")
def tiny():
    cfg = get_config("tiny", ("model.history=3",)).model
    return cfg, model_lib.init_params(cfg, 0)


def test_rollout_under_scan_equals_step_by_step(tiny):
    cfg, params = tiny
    env = make_env(EnvConfig(split="STT", num_views=1, image_size=64))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), 2))
    steps = 5
    run = jax.jit(policy_lib.rollout, static_argnums=(1, 2, 4))
    final, carries, outs, done = run(params, cfg, env, states, steps)

    step = jax.jit(jax.vmap(policy_lib.policy_step, in_axes=(None, 0, 0, 0)))
    env_step = jax.jit(jax.vmap(env.step))
    carry = jax.vmap(lambda _: policy_lib.init_carry(cfg))(jnp.arange(2))
    s = states
    for t in range(steps):
        carry, out = step(params, carry, s.obs, s.instruction)
        s = env_step(s, waypoints_to_command(env.cfg.robot, out.waypoints))
        np.testing.assert_allclose(outs.waypoints[t], out.waypoints, atol=1e-5)
        np.testing.assert_array_equal(outs.token[t], out.token)
        np.testing.assert_allclose(outs.confidence[t], out.confidence, atol=1e-6)
    np.testing.assert_allclose(final.info["robot_pose"], s.info["robot_pose"], atol=1e-4)
    np.testing.assert_allclose(carries.history, carry.history, atol=1e-5)
    assert done.shape == (steps, 2)
    assert int(carries.t[0]) == steps
    assert bool(jnp.all(carries.history_mask))  # 5 steps fill the 3 history slots


def test_carry_semantics(tiny):
    """History ring shifts oldest-out; the TIM stays null at T=0 and only confident tokens initialise it."""
    cfg, params = tiny
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (5, 1, 64, 64, 3), dtype=np.uint8)
    instr = np.arange(2, 12, dtype=np.int32)
    step = jax.jit(policy_lib.policy_step)
    c0 = policy_lib.init_carry(cfg)
    c1, _ = step(params, c0, obs[0], instr)
    assert int(c1.tim.count) == 0 and not bool(c1.tim.initialized)  # no T-1 at the first step
    assert c1.history_mask.tolist() == [False, False, True]
    c2, _ = step(params, c1, obs[1], instr)
    np.testing.assert_array_equal(c2.history[1], c1.history[2])  # shifted towards the old end
    assert int(c2.tim.count) == 1
    # a confident valid previous token initialises the memory with its candidate strip
    forced = c2.replace(prev_token=jnp.asarray(900, jnp.int32), prev_confidence=jnp.asarray(0.9))
    c3, _ = step(params, forced, obs[2], instr)
    assert bool(c3.tim.initialized)
    # an <invalid> previous token (confidence 0) freezes it
    frozen = c3.replace(
        prev_token=jnp.asarray(cfg.polar.invalid_id, jnp.int32), prev_confidence=jnp.asarray(0.0)
    )
    c4, _ = step(params, frozen, obs[3], instr)
    np.testing.assert_array_equal(c4.tim.memory, c3.tim.memory)


def test_policy_step_bad_input(tiny):
    cfg, params = tiny
    carry = policy_lib.init_carry(cfg)
    good = np.zeros((1, 64, 64, 3), np.uint8)
    instr = np.arange(2, 8, dtype=np.int32)
    with pytest.raises(ValueError, match="obs: expected shape"):
        policy_lib.policy_step(
            params, carry, np.zeros((4, 64, 64, 3), np.uint8), instr
        )  # 4 views, model has 1
    with pytest.raises(ValueError, match="obs: expected shape"):
        policy_lib.policy_step(params, carry, np.zeros((1, 32, 32, 3), np.uint8), instr)
    with pytest.raises(ValueError, match="obs: expected dtype uint8"):
        policy_lib.policy_step(params, carry, good.astype(np.float32), instr)
    with pytest.raises(ValueError, match="instruction: 17 tokens exceed"):
        policy_lib.policy_step(params, carry, good, np.ones(17, np.int32))
    with pytest.raises(ValueError, match="instruction: expected int"):
        policy_lib.policy_step(params, carry, good, np.ones(5, np.float32))
    with pytest.raises(ValueError, match="cfg: expected a ModelConfig"):
        policy_lib.init_carry("tiny")
    env = make_env(EnvConfig(num_views=1, image_size=32))
    with pytest.raises(ValueError, match="env: renders 1 view"):
        policy_lib.rollout(params, cfg, env, None, 3)


def test_waypoints_to_command():
    from trackvla_jax.sim.robot import RobotConfig

    robot = RobotConfig()
    w = np.zeros((8, 3), np.float32)
    w[:, 0] = 0.05 * np.arange(1, 9)  # 0.5 m/s straight ahead
    w[:, 2] = 0.02 * np.arange(1, 9)  # 0.2 rad/s to the left
    np.testing.assert_allclose(waypoints_to_command(robot, w), [0.5, 0.0, 0.2], atol=1e-6)
    np.testing.assert_allclose(waypoints_to_command(robot, w, horizon=8), [0.5, 0.0, 0.2], atol=1e-6)
    w[0] = [0.5, 0.0, 0.0]  # 5 m/s asked: clipped to the speed limit
    np.testing.assert_allclose(waypoints_to_command(robot, w), [1.2, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="horizon"):
        waypoints_to_command(robot, w, horizon=9)
