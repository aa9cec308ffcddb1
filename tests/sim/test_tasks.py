"""Splits, instructions, routes and walking humans; the benchmark's draws pinned (`pins.py`)."""

import dataclasses
import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pins import check_pinned, differing, fingerprint

from trackvla_jax.sim import humans as hu
from trackvla_jax.sim import instructions, tasks
from trackvla_jax.sim.env import ROUTE_GOALS, EnvConfig, make_env, zero_shot_config
from trackvla_jax.tokenizer import COLOR_NAMES

WORLDS = 8


def _draw(env_cfg: EnvConfig):
    """(scenes, episodes) [WORLDS] of ``env_cfg`` as its environment's reset draws them."""
    env = make_env(env_cfg)
    return jax.jit(jax.vmap(env.draw))(jax.random.split(jax.random.PRNGKey(21), WORLDS))


@pytest.fixture(scope="module", params=tasks.SPLITS)
def episodes(request):
    env_cfg = EnvConfig(split=request.param)
    scenes, ep = _draw(env_cfg)
    return env_cfg.task, scenes, ep


def test_evt_bench_draws_are_pinned(episodes):
    cfg, scenes, ep = episodes
    check_pinned(f"evt-bench/{cfg.split}", {"scene": scenes, "episode": ep})


def test_pins_tolerate_rounding_and_catch_a_moved_point(episodes):
    _, _, ep = episodes
    route = np.asarray(ep.humans.route)
    want = fingerprint({"route": route})
    ulp = np.spacing(np.abs(route)) * np.sign(np.sin(np.arange(route.size))).reshape(route.shape)
    assert differing(fingerprint({"route": route + 2 * ulp}), want) == []  # another build's rounding
    moved = route.copy()
    moved[0, 1, 40, 0] += 0.1  # one point of one route, 10 cm
    assert differing(fingerprint({"route": moved}), want) == ["['route']"]
    assert differing(fingerprint({"route": route.astype(np.int32)}), want) == ["['route']"]


def _attrs(app, w):
    return np.stack(
        [
            np.asarray(app.shirt[w]),
            np.asarray(app.pants[w]),
            np.asarray(app.hat[w]),
            np.asarray(app.tall[w]).astype(int),
        ],
        -1,
    )  # [H, 4]


def test_distractors_follow_the_split_rules(episodes):
    cfg, _, ep = episodes
    for w in range(WORLDS):
        a = _attrs(ep.humans.appearance, w)
        active = np.asarray(ep.humans.active[w])
        assert active[0] and active[1:].sum() >= 1
        diff = (a[1:] != a[0]).sum(-1)[active[1:]]
        if cfg.split == "STT":
            shirt_pants = (a[1:, :2] != a[0, :2]).all(-1)[active[1:]]
            assert shirt_pants.all()
            assert int(ep.lookalikes[w]) == 0
        else:
            # look-alikes differ in exactly one attribute, and there are 1-3 of them
            n_look = int((diff == 1).sum())
            assert n_look == int(ep.lookalikes[w]) and 1 <= n_look <= 3


def test_instruction_describes_the_target(episodes):
    cfg, _, ep = episodes
    for w in range(WORLDS):
        text = instructions.instruction_text(ep.instruction[w])
        if cfg.split == "AT":
            assert text == "follow the person in front of you"
            continue
        app = ep.humans.appearance
        shirt, pants = COLOR_NAMES[int(app.shirt[w, 0])], COLOR_NAMES[int(app.pants[w, 0])]
        assert f"in the {shirt} shirt and {pants} pants" in text
        assert ("tall" if bool(app.tall[w, 0]) else "short") in text
        hat = int(app.hat[w, 0])
        assert (f"with a {COLOR_NAMES[hat]} hat" in text) if hat >= 0 else text.endswith("without a hat")


def test_robot_starts_near_and_facing_the_target(episodes):
    cfg, scenes, ep = episodes
    for w in range(WORLDS):
        pose = np.asarray(ep.robot_pose[w])
        t = np.asarray(ep.humans.xy[w, 0])
        d = np.linalg.norm(t - pose[:2])
        assert cfg.start_dist[0] - 0.2 <= d <= cfg.start_dist[1] + 0.2
        bearing = math.atan2(t[1] - pose[1], t[0] - pose[0]) - pose[2]
        assert abs((bearing + math.pi) % (2 * math.pi) - math.pi) < 1e-4
        grid = hu.plan_grid(jax.tree.map(lambda x, w=w: x[w], scenes))
        rc = np.asarray(grid.to_cell(jnp.asarray(pose[:2])))
        assert bool(grid.spawn[rc[0], rc[1]])
        if cfg.split == "AT":  # nobody else starts in front of the robot
            others = np.asarray(ep.humans.xy[w, 1:])[np.asarray(ep.humans.active[w, 1:])]
            rel = others - pose[:2]
            b = np.arctan2(rel[:, 1], rel[:, 0]) - pose[2]
            b = (b + np.pi) % (2 * np.pi) - np.pi
            assert not np.any((np.abs(b) < math.radians(55)) & (np.linalg.norm(rel, axis=1) < 5.8))


def test_routes_stay_on_walkable_cells(episodes):
    _, scenes, ep = episodes
    for w in range(WORLDS):
        grid = hu.plan_grid(jax.tree.map(lambda x, w=w: x[w], scenes))
        for k in np.nonzero(np.asarray(ep.humans.active[w]))[0]:
            pts = np.asarray(ep.humans.route[w, k])
            # dense samples along the polyline, not only its vertices
            cum = np.asarray(ep.humans.cum[w, k])
            s = np.linspace(0, cum[-1], 200)
            xy = np.asarray(
                jax.vmap(
                    lambda v, w=w, k=k: hu.route_position(ep.humans.route[w, k], ep.humans.cum[w, k], v)
                )(s)
            )
            rc = np.asarray(grid.to_cell(jnp.asarray(xy)))
            assert np.asarray(grid.free)[rc[:, 0], rc[:, 1]].mean() >= 0.97, (w, k)
            assert np.all(np.isfinite(pts))


def test_lookalikes_cross_and_tailgate_the_target(episodes):
    cfg, _, ep = episodes
    if cfg.split == "STT":
        pytest.skip("STT has no look-alikes")
    # the crosser (slot 1) starts walking once the target has covered part of its route
    trig = np.asarray(ep.humans.trigger[:, 1])
    assert np.all(trig >= 0) and np.any(trig > 0)
    tail = np.asarray(ep.tailgater)
    for w in np.nonzero(tail)[0]:
        np.testing.assert_array_equal(np.asarray(ep.humans.speed[w, 2]), np.asarray(ep.humans.speed[w, 0]))


def _dijkstra(free, goal):
    h, w = free.shape
    dist = np.full((h, w), np.inf)
    dist[goal] = 0.0
    pq = [(0.0, goal)]
    moves = [(-1, 0, 1), (1, 0, 1), (0, -1, 1), (0, 1, 1)] + [
        (a, b, math.sqrt(2)) for a in (-1, 1) for b in (-1, 1)
    ]
    while pq:
        d, (i, j) = heapq.heappop(pq)
        if d > dist[i, j]:
            continue
        for di, dj, c in moves:
            a, b = i + di, j + dj
            if not (0 <= a < h and 0 <= b < w) or not free[a, b]:
                continue
            if di and dj and not (free[i + di, j] and free[i, j + dj]):
                continue
            if d + c < dist[a, b]:
                dist[a, b] = d + c
                heapq.heappush(pq, (d + c, (a, b)))
    return dist


def test_distance_field_matches_dijkstra():
    rng = np.random.default_rng(0)
    free = rng.uniform(size=(17, 23)) > 0.25
    free[8, 11] = True
    got = np.asarray(jax.jit(hu.distance_field)(jnp.asarray(free), jnp.array([8, 11])))
    want = _dijkstra(free, (8, 11))
    np.testing.assert_allclose(
        np.where(np.isinf(want), -1, got), np.where(np.isinf(want), -1, want), rtol=1e-5
    )
    assert np.all(np.isinf(got[np.isinf(want)]))


def test_walking_reaches_the_end_then_waits():
    route = jnp.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]])
    cum = jnp.array([0.0, 2.0, 3.0])
    speeds = jnp.full((100,), 0.5)
    assert int(hu.reference_steps(cum, speeds, jnp.int32(7), 0.1)) == 60 + 7
    app = hu.Appearance(
        shirt=jnp.zeros(1, jnp.int32),
        pants=jnp.zeros(1, jnp.int32),
        hat=-jnp.ones(1, jnp.int32),
        tall=jnp.ones(1, bool),
        height=jnp.full((1,), 1.8),
        skin=jnp.full((1, 3), 0.7),
    )
    h = hu.Humans(
        appearance=app,
        active=jnp.ones(1, bool),
        route=route[None],
        cum=cum[None],
        speed=speeds[None],
        wait=jnp.array([7]),
        trigger=jnp.zeros(1),
        s=jnp.zeros(1),
        waited=jnp.zeros(1, jnp.int32),
        xy=route[:1],
        yaw=jnp.zeros(1),
        phase=jnp.zeros(1),
        t=jnp.int32(0),
    )
    step = jax.jit(hu.step_humans)
    finished_at = None
    for t in range(80):
        h = step(h)
        if finished_at is None and bool(h.finished[0]):
            finished_at = t + 1
    assert finished_at == 60 + 7
    np.testing.assert_allclose(np.asarray(h.xy[0]), [2.0, 1.0], atol=1e-5)
    parts = hu.human_prisms(h)
    assert parts.kind.shape == (hu.PARTS,) and int(parts.active.sum()) == 6  # no hat
    assert set(np.asarray(parts.body).tolist()) == {1}


def test_min_goals_lengthen_every_route():
    """Gym-UnrealCV's 500-step episodes draw 4 goals per route (`sim.env.ROUTE_GOALS`): each route then
    runs through 4 goals, longer than EVT-Bench's 1-3, so the target and the crosser keep walking."""
    zero_shot = zero_shot_config("distractor")
    assert (zero_shot.task.min_goals, zero_shot.task.max_goals) == ROUTE_GOALS["unrealcv"]
    lengths = {}
    for protocol in ("evt-bench", "unrealcv"):  # the same zero-shot scenes, either protocol's routes
        env_cfg = dataclasses.replace(zero_shot, protocol=protocol)
        scenes, ep = _draw(env_cfg)
        if protocol == "unrealcv":
            check_pinned("zero-shot/distractor", {"scene": scenes, "episode": ep})
        lengths[protocol] = np.asarray(ep.humans.cum[:, :2, -1])  # the target's and the crosser's routes, m
        legs = np.asarray(ep.humans.route).shape[2] - 1
        assert legs == ROUTE_GOALS[protocol][1] * env_cfg.task.points_per_leg
    # the same keys draw the same first goals, so the 4-goal route extends the 1-3-goal one; the crosser
    # (slot 1) crosses the target's route, then walks on through 3 more goals instead of standing
    assert np.all(lengths["unrealcv"] >= lengths["evt-bench"] - 1e-3), lengths
    assert np.all(np.median(lengths["unrealcv"], 0) > 1.5 * np.median(lengths["evt-bench"], 0)), lengths


def test_task_config_errors():
    with pytest.raises(ValueError, match="split"):
        tasks.TaskConfig(split="easy")
    with pytest.raises(ValueError, match="max_humans"):
        tasks.TaskConfig(max_humans=12)
    with pytest.raises(ValueError, match="start_dist"):
        tasks.TaskConfig(start_dist=(0.2, 3.0))
    with pytest.raises(ValueError, match=r"max_goals: expected 1\.\.8,"):
        tasks.TaskConfig(max_goals=9)
    with pytest.raises(ValueError, match="min_goals"):
        tasks.TaskConfig(min_goals=4, max_goals=3)
