"""The environment end to end: labels against rendered masks, terminations, determinism, long rollouts."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax.sim import camera, physics
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim.env import EnvConfig, make_env

WORLDS = 6


@functools.cache
def env_of(split, views, size):
    """One compiled env (and its jitted reset) per configuration, shared by the tests of this module."""
    env = make_env(EnvConfig(split=split, num_views=views, image_size=size))
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(env.reset)


def resets(split, views, size, n, seed):
    env, reset_many, _ = env_of(split, views, size)
    return env, reset_many(jax.random.split(jax.random.PRNGKey(seed), n))


@pytest.fixture(scope="module", params=[1, 4], ids=["1view", "4views"])
def env_and_states(request):
    return resets("STT", request.param, 64, WORLDS, 11)


def _column_bearing(col, n_views, view, size, hfov=math.pi / 2):
    u = 1.0 - (col + 0.5) * 2.0 / size
    return view * 2 * math.pi / n_views + math.atan(u * math.tan(hfov / 2))


def test_label_bearing_matches_mask_centroid(env_and_states):
    env, states = env_and_states
    n, size = env.cfg.num_views, env.cfg.image_size
    px_angle = env.cfg.hfov / size
    checked = 0
    for w in range(WORLDS):
        seg = np.asarray(states.info["seg"][w])
        counts = (seg == 1).sum(axis=(1, 2))
        if counts.max() < 40:  # mostly hidden targets say little about the centroid
            continue
        v = int(np.argmax(counts))
        cols = np.nonzero(seg[v] == 1)[1]
        # the target's own columns (no occluder in front of it): compare the middle of its extent
        centre = 0.5 * (cols.min() + cols.max())
        got = _column_bearing(centre, n, v, size)
        want = float(states.info["target_rel"][w, 0])
        diff = abs((got - want + math.pi) % (2 * math.pi) - math.pi)
        assert diff <= 1.0 * px_angle + 1e-3, (w, v, got, want)
        checked += 1
    assert checked >= 3


def test_label_rule_and_pixel_threshold(env_and_states):
    env, states = env_and_states
    px = np.asarray(states.info["target_pixels"]).sum(axis=1)
    thr = env.cfg.label_pixel_frac * env.cfg.image_size**2
    assert env.cfg.label_pixels == pytest.approx(thr)  # the one spelling the samplers and analyses use
    dist = np.asarray(states.info["target_rel"][:, 1])
    valid = np.asarray(states.info["label_valid"])
    np.testing.assert_array_equal(valid, (px >= thr) & (dist <= env.cfg.polar.max_dist))
    labels = np.asarray(states.info["label"])
    assert np.all((labels == env.cfg.polar.invalid_id) == ~valid)


def test_target_behind_a_wall_is_invalid(env_and_states):
    env, states = env_and_states
    sim = jax.tree.map(lambda x: x[0], states.sim)
    pose = np.asarray(states.info["robot_pose"][0])
    # put the target outside the apartment, behind an outer wall, 2-3 m from the robot
    b = np.asarray(sim.scene.bounds)
    candidates = [
        np.array([b[0] - 1.0, pose[1]]),
        np.array([b[2] + 1.0, pose[1]]),
        np.array([pose[0], b[1] - 1.0]),
        np.array([pose[0], b[3] + 1.0]),
    ]
    target = min(candidates, key=lambda c: np.linalg.norm(c - pose[:2]))
    humans = sim.humans.replace(xy=sim.humans.xy.at[0].set(jnp.asarray(target, jnp.float32)))
    _, info = jax.jit(env.observe)(sim.replace(humans=humans))
    assert int(np.asarray(info["target_pixels"]).sum()) == 0
    assert not bool(info["label_valid"]) and int(info["label"]) == env.cfg.polar.invalid_id


def test_pixel_counts_scale_with_resolution():
    counts = {}
    for size in (32, 64):  # the batch and configurations of the fixtures above: their compiles are reused
        px = [resets("STT", 1, size, WORLDS, seed)[1].info["target_pixels"][:, 0] for seed in (5, 6)]
        counts[size] = np.concatenate([np.asarray(p, np.float64) for p in px])
    big = counts[64] > 60
    assert big.sum() >= 2
    # a human is a few pixels wide at 32 px, so single counts are coarse; their total scales as the area
    total = counts[64][big].sum() / counts[32][big].sum()
    assert abs(total - 4.0) < 0.4, total
    ratio = counts[64][big] / counts[32][big]
    assert np.all((ratio > 2.4) & (ratio < 6.0)), ratio


def test_reset_is_deterministic_per_key():
    _, _, reset = env_of("DT", 1, 16)
    a, b = reset(jax.random.PRNGKey(3)), reset(jax.random.PRNGKey(3))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = reset(jax.random.PRNGKey(4))
    assert not np.array_equal(np.asarray(a.obs), np.asarray(c.obs))


def test_reset_draws_the_same_episode_for_any_number_of_views():
    """The main table pairs its 1- and 4-view rows over the same episodes: a key resets the same world,
    humans and robot whatever the rig, and the single camera is the rig's front view."""
    (_, one), (_, four) = resets("STT", 1, 64, WORLDS, 11), resets("STT", 4, 64, WORLDS, 11)
    per_view = {".obs", ".info['seg']", ".info['target_pixels']"}
    flat4 = dict(jax.tree_util.tree_leaves_with_path(four))
    for path, x in jax.tree_util.tree_leaves_with_path(one):
        y = np.asarray(flat4[path])
        if jax.tree_util.keystr(path) in per_view:
            y = y[:, :1]  # the front view
        np.testing.assert_array_equal(np.asarray(x), y, err_msg=jax.tree_util.keystr(path))


RAM, STILL, PUSH = 0, 1, 2


@pytest.fixture(scope="module")
def scripted():
    """One compiled 300-step rollout of six STT worlds under scripted commands:
    world 0 rams the target, worlds 1-4 stand still, world 5 starts 1 m from the west wall facing it and
    drives forward."""
    env, states = resets("STT", 1, 32, 6, 8)
    b = np.asarray(states.sim.scene.bounds[5])
    # a row of world 5's grid whose cells are free from the west wall out to 1.3 m (no furniture there)
    scene5 = jax.tree.map(lambda x: x[5], states.sim.scene)
    occ = np.asarray(scene5.occ)
    xs = b[0] + np.arange(0.3, 1.3, 0.05)
    rows = [
        y
        for y in np.arange(b[1] + 1.0, b[3] - 1.0, 0.1)
        if not occ[
            np.asarray(scene5.world_to_cell(np.stack([xs, np.full_like(xs, y)], -1)))[:, 0],
            np.asarray(scene5.world_to_cell(np.stack([xs, np.full_like(xs, y)], -1)))[:, 1],
        ].any()
    ]
    assert rows, "world 5 has no free stretch along its west wall"
    qpos = states.sim.data.qpos.at[5].set(jnp.array([b[0] + 1.0, rows[len(rows) // 2], math.pi]))
    states = states.replace(sim=states.sim.replace(data=states.sim.data.replace(qpos=qpos)))
    modes = jnp.array([RAM, STILL, STILL, STILL, STILL, PUSH])

    def command(s, mode):
        bearing = s.info["target_rel"][0]
        ram = jnp.stack([1.2 * jnp.cos(bearing), 1.2 * jnp.sin(bearing), 3.0 * bearing])
        push = jnp.array([1.2, 0.0, 0.0])
        return jnp.where(mode == RAM, ram, jnp.where(mode == PUSH, push, jnp.zeros(3)))

    def rollout(s, mode):
        def body(s, _):
            # world 5 tests contacts only: keep its episode running whatever the metrics say
            s = s.replace(
                done=s.done & (mode != PUSH), metrics=s.metrics.replace(done=s.metrics.done & (mode != PUSH))
            )
            s = env.step(s, command(s, mode))
            return s, (s.done, s.info["contact"])

        return jax.lax.scan(body, s, None, length=300)

    final, (done, contact) = jax.jit(jax.vmap(rollout))(states, modes)
    return env, final, np.asarray(done), np.asarray(contact)


def test_collision_with_the_target_ends_the_episode(scripted):
    _, final, done, _ = scripted
    assert bool(final.done[0]) and bool(final.metrics.collided[0]) and not bool(final.metrics.lost[0])
    t = int(np.argmax(done[0]))
    assert float(final.info["target_rel"][0, 1]) < 0.5
    # the episode froze at its terminal step
    assert int(final.metrics.steps[0]) == t + 1 == int(final.sim.t[0])


def test_stationary_robot_is_lost_when_the_target_walks_away(scripted):
    _, final, _, _ = scripted
    lost = np.asarray(final.metrics.lost[1:5])
    assert lost.any()
    for w in np.nonzero(lost)[0] + 1:
        assert float(final.info["target_rel"][w, 1]) > 4.0
        assert int(final.metrics.lost_run[w]) == 21


def test_robot_does_not_pass_through_a_wall(scripted):
    env, final, _, contact = scripted
    b = np.asarray(final.sim.scene.bounds[5])
    x = float(physics.robot_pose(jax.tree.map(lambda v: v[5], final.sim.data))[0])
    assert b[0] + env.cfg.physics.robot_radius - 0.03 <= x < b[0] + 0.5
    assert contact[5, -1] and contact[5].sum() > 200


def test_random_actions_many_worlds_stay_finite_and_inside():
    # 1000 steps: drift through a wall shows over long horizons; 16 worlds (16 apartments, 16,000 random
    # commands) rather than 64 keep the run a quarter as long
    worlds, steps = 16, 1000
    env, states = resets("DT", 1, 16, worlds, 9)
    lim = jnp.asarray(env.cfg.robot.limits)
    # the episode never ends: only the dynamics are under test here, so `done` is cleared every step
    step = jax.vmap(env.step)

    def body(s, k):
        a = jax.random.uniform(k, (worlds, 3), minval=-2 * lim, maxval=2 * lim)  # beyond the limits too
        s = step(
            s.replace(done=jnp.zeros_like(s.done), metrics=s.metrics.replace(done=jnp.zeros_like(s.done))), a
        )
        return s, (s.info["robot_pose"], s.sim.humans.xy, s.obs.mean())

    final, (pose, hxy, mean_px) = jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps)))(
        states, jax.random.PRNGKey(10)
    )
    pose, hxy = np.asarray(pose), np.asarray(hxy)
    assert np.all(np.isfinite(pose)) and np.all(np.isfinite(hxy)) and np.all(np.isfinite(np.asarray(mean_px)))
    assert np.all(np.isfinite(np.asarray(final.sim.data.qpos)))
    # nobody walks through walls: the robot's centre stays inside the apartment (radius 0.2 m, walls
    # 0.12 m thick outside the interior), humans stay on walkable cells
    bounds = np.asarray(final.sim.scene.bounds)  # [W, 4]
    r = env.cfg.physics.robot_radius
    assert np.all(pose[..., 0] >= bounds[None, :, 0] + r - 0.05)
    assert np.all(pose[..., 1] >= bounds[None, :, 1] + r - 0.05)
    assert np.all(pose[..., 0] <= bounds[None, :, 2] - r + 0.05)
    assert np.all(pose[..., 1] <= bounds[None, :, 3] - r + 0.05)
    for w in range(0, worlds, 2):
        grid = hu.plan_grid(jax.tree.map(lambda x, w=w: x[w], final.sim.scene))
        active = np.asarray(final.sim.humans.active[w])
        rc = np.asarray(grid.to_cell(jnp.asarray(hxy[::10, w][:, active])))
        assert np.asarray(grid.free)[rc[..., 0], rc[..., 1]].mean() > 0.98


def test_bad_input():
    with pytest.raises(ValueError, match="split"):
        EnvConfig(split="XX")
    with pytest.raises(ValueError, match="num_views"):
        EnvConfig(num_views=0)
    with pytest.raises(ValueError, match="image_size"):
        EnvConfig(image_size=8)
    env, _, reset = env_of("STT", 1, 32)
    s = reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="action"):
        env.step(s, jnp.zeros(2))
    with pytest.raises(ValueError, match="action"):
        env.step(s, jnp.array([jnp.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="cfg"):
        make_env("STT")


JITTER_WORLDS = 6  # the batch of the `scripted` fixture's jitter-off reset, so its compilation is reused


@functools.cache
def jitter_env():
    env = make_env(EnvConfig(split="STT", num_views=1, image_size=32, camera_jitter=camera.CameraJitter()))
    return env, jax.jit(jax.vmap(env.reset))


def test_camera_jitter_draws_a_rig_per_episode_and_nothing_else():
    env, reset_many = jitter_env()
    keys = jax.random.split(jax.random.PRNGKey(8), JITTER_WORLDS)
    on, again = reset_many(keys), reset_many(keys)
    for x, y in zip(jax.tree.leaves(on), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    _, off = resets("STT", 1, 32, JITTER_WORLDS, 8)
    rig = np.asarray(on.info["camera"])
    assert rig.shape == (JITTER_WORLDS, 4) and rig.dtype == np.float32
    np.testing.assert_array_equal(rig, np.asarray(on.sim.camera.as_vector()))
    jit = env.cfg.camera_jitter
    for col, (lo, hi) in enumerate((jit.height_range, jit.hfov_range, (-0.1, 0.1), (-0.1, 0.1))):
        assert np.all((rig[:, col] >= lo) & (rig[:, col] <= hi)), (col, rig[:, col])
        assert len(np.unique(rig[:, col])) == JITTER_WORLDS, "every key draws its own rig"
    np.testing.assert_allclose(np.asarray(off.info["camera"]), [[0.7, math.pi / 2, 0.0, 0.0]] * JITTER_WORLDS)
    # the episode itself is the jitter-off one: scene, humans, instruction, robot pose, base-relative label
    for x, y in zip(jax.tree.leaves(on.sim.scene), jax.tree.leaves(off.sim.scene)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for name in ("robot_pose", "target_pose", "target_rel"):
        np.testing.assert_array_equal(np.asarray(on.info[name]), np.asarray(off.info[name]))
    np.testing.assert_array_equal(np.asarray(on.instruction), np.asarray(off.instruction))
    np.testing.assert_array_equal(np.asarray(on.sim.humans.xy), np.asarray(off.sim.humans.xy))
    # ... seen through another camera
    assert all(
        not np.array_equal(np.asarray(on.obs[w]), np.asarray(off.obs[w])) for w in range(JITTER_WORLDS)
    )


def test_camera_jitter_config_errors():
    with pytest.raises(ValueError, match="camera_jitter"):
        EnvConfig(camera_jitter=(0.55, 0.85))
    with pytest.raises(ValueError, match="hfov_range"):
        EnvConfig(camera_jitter=camera.CameraJitter(hfov_range=(0.5, 3.2)))
