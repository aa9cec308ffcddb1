"""The pure policy step: rollout under scan == step-by-step calls, carry semantics, bad input."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax import agent
from trackvla_jax import model as model_lib
from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import get_config
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.robot import waypoints_to_command
from trackvla_jax.sim.rollout import rollout
from trackvla_jax.tokenizer import UNK_ID


@pytest.fixture(scope="module")
def tiny():
    cfg = get_config("tiny", ("model.history=3",)).model
    return cfg, model_lib.init_params(cfg, 0)


def _in_view_reasoning(cfg, params, max_angle: float, sharpen: float = 1.0):
    """A copy of ``params`` whose reasoning logits can only pick sectors within +-max_angle of the front.

    The LM-head rows of every other reasoning token (and <invalid>) are zeroed, so their logits are 0 and
    the argmax falls on an in-view sector (a random model otherwise favours bearings behind a 1-view rig,
    whose TIM strips clip to the image edge whatever the field of view). The kept rows are scaled by
    ``sharpen``: a confident head, whose confidence C = 1 - H / log K is not a difference of two numbers
    near 1 (an untrained head's is, and two compiled graphs' orders of summing H then show in TIM's gate).
    """
    from trackvla_jax import polar_cot

    k = cfg.polar.vocab_size
    angle, _, valid = polar_cot.decode(cfg.polar, jnp.arange(k))
    keep = sharpen * (valid & (jnp.abs(angle) < max_angle)).astype(jnp.float32)[:, None]
    out = jax.tree.map(lambda x: x, params)
    head = out["llm"]["lm_head"]
    lo = cfg.reason_offset
    head.set_value(head.get_value().at[lo : lo + k].multiply(keep))
    return out


def test_rollout_under_scan_equals_step_by_step(tiny):
    """The model in the one rollout loop == policy_step + env.step in a Python loop, each episode's rig."""
    from trackvla_jax.sim.camera import CameraJitter

    cfg, params = tiny
    params = _in_view_reasoning(cfg, params, np.deg2rad(40.0), sharpen=64.0)  # C ~0.7, not ~4e-4
    # fields of view far enough from the model's 90 deg that the TIM strips land in other columns
    jitter = CameraJitter(hfov_range=(np.deg2rad(55.0), np.deg2rad(65.0)))
    env = make_env(EnvConfig(split="STT", num_views=1, image_size=64, camera_jitter=jitter))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), 2))
    hfov, offset = agent.episode_rig(states)
    np.testing.assert_allclose(hfov, states.info["camera"][:, 1])
    np.testing.assert_allclose(offset, states.info["camera"][:, 2:])
    assert float(jnp.abs(hfov[0] - hfov[1])) > 0 and offset.shape == (2, 2)  # drawn per episode
    steps = 5
    pol = agent.sim_policy(params, cfg)
    keep = lambda tr: (tr.action, tr.next_state.done)
    one = lambda s: rollout(env, pol, s, pol.init(s), jax.random.PRNGKey(0), steps, keep)
    final, carries, (actions, done) = jax.jit(jax.vmap(one))(states)

    step = jax.jit(jax.vmap(policy_lib.policy_step, in_axes=(None, 0, 0, 0, 0, 0)))
    env_step = jax.jit(jax.vmap(env.step))
    carry = jax.vmap(lambda _: policy_lib.init_carry(cfg))(jnp.arange(2))
    s = states
    for t in range(steps):
        carry, out = step(params, carry, s.obs, s.instruction, *agent.episode_rig(s))
        s = env_step(s, waypoints_to_command(env.cfg.robot, out.waypoints))
        want = waypoints_to_command(env.cfg.robot, out.waypoints)
        np.testing.assert_allclose(actions[:, t], want, atol=1e-5)
        assert bool(jnp.all(jnp.abs(out.angle) < np.deg2rad(40.0)))
    np.testing.assert_allclose(final.info["robot_pose"], s.info["robot_pose"], atol=1e-4)
    np.testing.assert_allclose(carries.history, carry.history, atol=1e-5)
    np.testing.assert_allclose(carries.tim.memory, carry.tim.memory, atol=1e-5)
    assert float(jnp.max(jnp.abs(carries.tim.memory))) > 0.1  # the memory did take candidates
    assert done.shape == (2, steps)
    assert int(carries.t[0]) == steps
    assert bool(jnp.all(carries.history_mask))  # 5 steps fill the 3 history slots


def _frames(n: int, seed: int):
    """n random 1-view 64 px observations (uint8 [n, 1, 64, 64, 3]) and a 10-word instruction."""
    obs = np.random.default_rng(seed).integers(0, 256, (n, 1, 64, 64, 3), dtype=np.uint8)
    return obs, np.arange(2, 12, dtype=np.int32)


def test_carry_semantics(tiny):
    """History ring shifts oldest-out; the TIM stays null at T=0 and only confident tokens initialise it."""
    cfg, params = tiny
    obs, instr = _frames(5, seed=0)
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


def test_tim_strip_follows_the_camera_rig(tiny):
    """policy_step places the TIM strip with the given rig (hfov, offset), else cfg.hfov at the centre."""
    from trackvla_jax import polar_cot, tim

    cfg, params = tiny
    obs, instr = _frames(2, seed=1)
    step = jax.jit(policy_lib.policy_step)
    c1, _ = step(params, policy_lib.init_carry(cfg), obs[0], instr)
    yaws = tim.default_view_yaws(cfg.num_views)
    narrow = np.deg2rad(75.0)

    def strip(token, hfov, offset=None):
        angle, dist, _ = polar_cot.decode(cfg.polar, jnp.asarray(token, jnp.int32))
        if offset is not None:
            angle = tim.camera_bearing(angle, dist, offset)
        return np.asarray(tim.candidate(c1.prev_fine, angle, cfg.tim_tokens, yaws, hfov))

    # a valid token whose strip moves to another column when the field of view narrows
    token = next(
        t for t in range(cfg.polar.invalid_id) if not np.allclose(strip(t, cfg.hfov), strip(t, narrow))
    )
    forced = c1.replace(prev_token=jnp.asarray(token, jnp.int32), prev_confidence=jnp.asarray(0.9))
    for hfov in (None, cfg.hfov, narrow):
        c2, _ = step(params, forced, obs[1], instr, hfov)
        want = tim.update(c1.tim, strip(token, cfg.hfov if hfov is None else hfov), jnp.asarray(0.9))
        np.testing.assert_allclose(c2.tim.memory, want.memory, atol=1e-6)
    offset = np.float32([0.1, -0.1])
    c2, _ = step(params, forced, obs[1], instr, narrow, offset)
    want = tim.update(c1.tim, strip(token, narrow, offset), jnp.asarray(0.9))
    np.testing.assert_allclose(c2.tim.memory, want.memory, atol=1e-6)
    with pytest.raises(ValueError, match="hfov: expected a scalar"):
        policy_lib.policy_step(params, forced, obs[1], instr, np.full(2, narrow))
    with pytest.raises(ValueError, match=r"offset: expected \[2\]"):
        policy_lib.policy_step(params, forced, obs[1], instr, narrow, np.zeros(3))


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


def test_out_of_vocabulary_ids_and_mismatched_params(tiny):
    """Word ids outside the text vocabulary are refused eagerly and read as <unk> under jit; parameters of
    another model config are refused at the first call, naming the entry."""
    cfg, params = tiny
    carry = policy_lib.init_carry(cfg)
    obs, instr = _frames(1, 3)
    bad = instr.copy()
    bad[2] = cfg.llm.vocab_size + 5
    with pytest.raises(ValueError, match="instruction: expected word ids"):
        policy_lib.policy_step(params, carry, obs[0], bad)
    step = jax.jit(policy_lib.policy_step)
    unk = instr.copy()
    unk[2] = UNK_ID
    _, out_bad = step(params, carry, obs[0], bad)
    _, out_unk = step(params, carry, obs[0], unk)
    assert bool(jnp.all(jnp.isfinite(out_bad.waypoints)))
    np.testing.assert_array_equal(np.asarray(out_bad.waypoints), np.asarray(out_unk.waypoints))
    other = model_lib.init_params(dataclasses.replace(cfg, history=2), 0)
    with pytest.raises(ValueError, match=r"params: .* has shape"):
        policy_lib.policy_step(other, carry, obs[0], instr)
    with pytest.raises(ValueError, match=r"params: .* has shape"):
        step(other, carry, obs[0], instr)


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


@pytest.mark.parametrize("impl", ["xla", "cudnn"])
def test_vmapped_policy_step_with_each_attention_impl(tiny, impl):
    """The batched policy step (jit of vmap over robots) with each attention kernel the platform offers
    (cuDNN's fused one needs an NVIDIA GPU) gives what the XLA kernel gives robot by robot, in bfloat16."""
    if impl == "cudnn" and jax.default_backend() != "gpu":
        pytest.skip("cuDNN attention needs an NVIDIA GPU; this platform is " + jax.default_backend())
    _, params = tiny
    sets = ("model.history=3", "model.compute_dtype=bfloat16")
    ref_cfg = get_config("tiny", sets).model
    impls = (
        f"model.llm.attn_impl={impl}",
        f"model.siglip.attn_impl={impl}",
        f"model.dinov2.attn_impl={impl}",
    )
    cfg = get_config("tiny", (*sets, *impls)).model
    obs, instruction = _frames(4, seed=3)
    obs = obs.reshape(2, 2, *obs.shape[1:])  # 2 steps x 2 robots
    batched = jax.jit(jax.vmap(policy_lib.policy_step, in_axes=(None, 0, 0, None)))
    single = jax.jit(policy_lib.policy_step)
    carry = jax.vmap(lambda _: policy_lib.init_carry(cfg))(jnp.arange(2))
    refs = [policy_lib.init_carry(ref_cfg) for _ in range(2)]
    for t in range(2):
        carry, out = batched(params, carry, obs[t], instruction)
        for r in range(2):
            refs[r], want = single(params, refs[r], obs[t, r], instruction)
            np.testing.assert_allclose(np.asarray(out.waypoints[r]), np.asarray(want.waypoints), atol=5e-2)
            if impl == "xla":
                np.testing.assert_array_equal(np.asarray(out.token[r]), np.asarray(want.token))


def test_a_given_reasoning_token_is_acted_on_and_remembered(tiny):
    """reasoning_token = the argmax reproduces the policy; another token changes the plan and is carried."""
    cfg, params = tiny
    obs, instr = _frames(1, 5)
    carry = policy_lib.init_carry(cfg)
    step = jax.jit(policy_lib.policy_step)
    _, out = step(params, carry, obs[0], instr)
    _, same = step(params, carry, obs[0], instr, reasoning_token=out.token)
    np.testing.assert_array_equal(np.asarray(same.waypoints), np.asarray(out.waypoints))
    other = (int(out.token) + 37) % (cfg.polar.vocab_size - 1)
    new_carry, forced = step(params, carry, obs[0], instr, reasoning_token=jnp.int32(other))
    assert int(forced.token) == other and int(new_carry.prev_token) == other
    assert not np.allclose(np.asarray(forced.waypoints), np.asarray(out.waypoints))
    _, invalid = step(params, carry, obs[0], instr, reasoning_token=jnp.int32(cfg.polar.invalid_id))
    assert float(invalid.confidence) == 0.0 and not bool(invalid.valid)
    # a function of the model's own token: the identity is the policy, a shift is that shifted token
    step_fn = lambda fn: jax.jit(lambda c, o: policy_lib.policy_step(params, c, o, instr, reasoning_token=fn))
    _, ident = step_fn(lambda own: own)(carry, obs[0])
    assert int(ident.token) == int(out.token)
    np.testing.assert_allclose(np.asarray(ident.waypoints), np.asarray(out.waypoints), atol=1e-6)
    _, shifted = step_fn(lambda own: (own + 37) % (cfg.polar.vocab_size - 1))(carry, obs[0])
    assert int(shifted.token) == other
    np.testing.assert_allclose(np.asarray(shifted.waypoints), np.asarray(forced.waypoints), atol=1e-6)
