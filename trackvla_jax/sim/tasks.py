"""Episode sampling for the three splits of MJX-EVT (EVT-Bench's STT / DT / AT).

* ``STT`` (single-target tracking): 1-7 other humans whose shirt AND pants both differ from the target's.
* ``DT`` (distracted tracking): 1-2 look-alikes that differ from the target in exactly one attribute
  (shirt, pants, hat or height), the rest random. Look-alikes are timed to be where the memory matters:
  a *crosser* waits beside the target's route and walks across it just ahead of the target, and a
  *tailgater* steps onto the route right behind the target and walks it for several metres, between the
  robot and the target, hiding the target for many steps (longer than the 32-frame history window)
  before it turns off to its own goal.
* ``AT`` (ambiguity tracking): the same crowd as DT, but the instruction only says "follow the person in
  front of you": the target is the one in front of the robot at the start, nobody else starts there.

The instruction is generated from the target's attributes (`trackvla_jax.sim.instructions`), inside jit.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from trackvla_jax.sim import holdout
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim.instructions import instruction_ids
from trackvla_jax.sim.scene import Scene

__all__ = ["SPLITS", "Episode", "TaskConfig", "sample_episode"]

SPLITS = ("STT", "DT", "AT")
MAX_GOALS = 8  # goals per route at most (each leg a planned path of `TaskConfig.points_per_leg` cells)


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Static parameters of episode sampling (metres, seconds, steps)."""

    split: str = "STT"
    max_humans: int = 8  # target + up to 7 others
    min_others: int = 1
    min_goals: int = 1  # goals of a route drawn in min_goals..max_goals
    max_goals: int = 3
    human_speed: float = 0.7  # v: per-step speed drawn in [v/3, 1.2 v]
    wait_steps: tuple[int, int] = (5, 15)
    start_dist: tuple[float, float] = (1.5, 3.0)
    max_steps: int = 300
    dt: float = 0.1
    points_per_leg: int = 96
    tailgate_prob: float = 0.7  # DT/AT: chance of a tailgating look-alike
    tailgate_len: float = 6.0  # metres walked right behind the target
    appearances: str = "all"  # or "seen" / "unseen": the zero-shot partition (`sim.holdout`)

    def __post_init__(self):
        if self.split not in SPLITS:
            raise ValueError(f"split: expected one of {SPLITS}, got {self.split!r}")
        if not 2 <= self.max_humans <= 8:
            raise ValueError(f"max_humans: expected 2..8 (target + 1-7 others), got {self.max_humans}")
        if not 1 <= self.min_others <= self.max_humans - 1:
            raise ValueError(f"min_others: expected 1..{self.max_humans - 1}, got {self.min_others}")
        if not 1 <= self.max_goals <= MAX_GOALS:
            raise ValueError(f"max_goals: expected 1..{MAX_GOALS}, got {self.max_goals}")
        if not 1 <= self.min_goals <= self.max_goals:
            raise ValueError(f"min_goals: expected 1..max_goals ({self.max_goals}), got {self.min_goals}")
        if self.appearances not in holdout.APPEARANCE_MODES:
            raise ValueError(
                f"appearances: expected one of {holdout.APPEARANCE_MODES}, got {self.appearances!r}"
            )
        lo, hi = self.start_dist
        if not 0.6 < lo <= hi:
            raise ValueError(f"start_dist: expected 0.6 < low <= high metres, got {self.start_dist}")


@struct.dataclass
class Episode:
    """What `sample_episode` draws for one world."""

    humans: hu.Humans
    robot_pose: jax.Array  # float32 [3] (x, y, yaw): behind the target, facing it
    instruction: jax.Array  # int32 [instructions.INSTRUCTION_LEN] word ids, right-padded with <pad>
    reference_len: jax.Array  # int32 []: steps of the target's route (walk + wait), capped at max_steps
    lookalikes: jax.Array  # int32 []: humans differing from the target in one attribute
    tailgater: jax.Array  # bool []: a look-alike walks right behind the target for a while


# ----------------------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------------------
# Appearance


def _randints(keys, low, high, shape=()):
    """``jax.random.randint(k, shape, lo, hi)`` for every key [K] and bounds (ints or [K]), drawn at once:
    int32 [K, *shape].

    The values of K separate calls (each key's bits are computed elementwise), but one random-bits
    computation to compile instead of K: XLA:CPU takes ~0.4 s for each vmapped draw, and a reset has dozens.
    """
    lo, hi = (jnp.broadcast_to(jnp.asarray(b, jnp.int32), keys.shape[:1]) for b in (low, high))
    return jax.vmap(lambda k, a, b: jax.random.randint(k, shape, a, b))(keys, lo, hi)


def _uniforms(keys, shape=()):
    """``jax.random.uniform(k, shape)`` for every key [K] at once: float32 [K, *shape] (see `_randints`)."""
    return jax.vmap(lambda k: jax.random.uniform(k, shape))(keys)


_PALETTES = (hu.SHIRT_COLORS, hu.PANTS_COLORS, hu.HAT_COLORS)


def _heights(u, tall, tall_band, short_band):
    """float32 [H]: heights at ``u`` [H] in [0, 1) of the class's band (lo, hi) metres."""
    return jnp.where(
        tall,
        tall_band[0] + u * (tall_band[1] - tall_band[0]),
        short_band[0] + u * (short_band[1] - short_band[0]),
    )


def _random_appearance(key, n: int, mode: str = "all") -> hu.Appearance:
    """``n`` independent appearances; ``mode`` (`sim.holdout`) keeps them seen, or the first one held out."""
    ks = jax.random.split(key, 6)
    # what jax.random.choice(ks[i], palette, (n,)) draws: palette[randint(ks[i], (n,), 0, len(palette))]
    idx = _randints(ks[:3], 0, [len(p) for p in _PALETTES], (n,))
    shirt, pants, hat_color = (jnp.asarray(p)[i] for p, i in zip(_PALETTES, idx))
    hat_u, tall_u = _uniforms(ks[3:5], (n,))
    hat = jnp.where(hat_u < 0.35, hat_color, -1)
    tall = tall_u < 0.5
    u = jax.random.uniform(ks[5], (n, 2))
    height = _heights(u[:, 0], tall, hu.TALL_HEIGHT, hu.SHORT_HEIGHT)
    if mode == "seen":
        height = _heights(u[:, 0], tall, holdout.SEEN_TALL, holdout.SEEN_SHORT)
        pants = holdout.allowed_pants(shirt, pants, jnp.full((n,), -1))
    elif mode == "unseen":
        first = jnp.arange(n) == 0
        held = _heights(u[:, 0], tall, holdout.HELD_OUT_TALL, holdout.HELD_OUT_SHORT)
        height = jnp.where(first, held, height)
        pants = jnp.where(first, holdout.held_out_pants(shirt), pants)
    tone = u[:, 1:2]
    skin = (1 - tone) * jnp.array([0.93, 0.76, 0.62]) + tone * jnp.array([0.42, 0.28, 0.18])
    return hu.Appearance(shirt=shirt, pants=pants, hat=hat, tall=tall, height=height, skin=skin)


def _resample(value, bad, draws):
    """Replace entries of ``value`` where ``bad(value)`` by the next of ``draws`` [tries, *value.shape]."""
    for draw in draws:
        value = jnp.where(bad(value), draw, value)
    return value


def _split_appearance(key, cfg: TaskConfig, lookalike: jax.Array) -> hu.Appearance:
    """Target in slot 0; ``lookalike`` bool [H] marks humans that differ in exactly one attribute."""
    n = cfg.max_humans
    k_base, k_attr, k_fix, k_fix2, k_one = jax.random.split(key, 5)
    app = _random_appearance(k_base, n, cfg.appearances)
    t_shirt, t_pants, t_hat, t_tall = app.shirt[0], app.pants[0], app.hat[0], app.tall[0]
    others = jnp.arange(n) > 0
    # everybody who is not a look-alike differs clearly: both shirt and pants differ from the target's
    clear = others & ~lookalike
    # drawn at once: which attribute a look-alike changes (0..3), then 8 tries each (8 keys split from
    # each key) for the others' shirts and pants and for a look-alike's other shirt and pants
    shirts, pants_ = jnp.asarray(hu.SHIRT_COLORS), jnp.asarray(hu.PANTS_COLORS)
    keys = jnp.concatenate([k_attr[None]] + [jax.random.split(k, 8) for k in (k_fix, k_fix2, k_one, k_one)])
    sizes = [4] + [len(shirts)] * 8 + [len(pants_)] * 8 + [len(shirts)] * 8 + [len(pants_)] * 8
    idx = _randints(keys, 0, sizes, (n,))
    which, fix_s, fix_p, alt_s, alt_p = idx[0], idx[1:9], idx[9:17], idx[17:25], idx[25:]
    shirt = _resample(app.shirt, lambda s: clear & (s == t_shirt), shirts[fix_s])
    pants = _resample(app.pants, lambda p: clear & (p == t_pants), pants_[fix_p])
    # look-alikes copy the target and change one attribute
    alt_shirt = _resample(jnp.full((n,), t_shirt), lambda s: s == t_shirt, shirts[alt_s])
    alt_pants = _resample(jnp.full((n,), t_pants), lambda p: p == t_pants, pants_[alt_p])
    alt_hat = jnp.where(t_hat >= 0, -1, jnp.asarray(hu.HAT_COLORS)[jnp.arange(n) % len(hu.HAT_COLORS)])
    if cfg.appearances == "seen":  # keep every outfit seen, each rule kept (module `sim.holdout`)
        pants = holdout.allowed_pants(shirt, pants, jnp.where(clear, t_pants, -1))
        alt_shirt = holdout.allowed_shirt(alt_shirt, jnp.full((n,), t_pants), jnp.full((n,), t_shirt))
        alt_pants = holdout.allowed_pants(jnp.full((n,), t_shirt), alt_pants, jnp.full((n,), t_pants))
    la = lookalike & others
    shirt = jnp.where(la, jnp.where(which == 0, alt_shirt, t_shirt), shirt)
    pants = jnp.where(la, jnp.where(which == 1, alt_pants, t_pants), pants)
    hat = jnp.where(la, jnp.where(which == 2, alt_hat, t_hat), app.hat)
    tall = jnp.where(la, jnp.where(which == 3, ~t_tall, t_tall), app.tall)
    u = jax.random.uniform(k_one, (n,))
    flipped = jnp.where(tall, hu.TALL_HEIGHT[0] + u * 0.14, hu.SHORT_HEIGHT[0] + u * 0.12)  # full class range
    near = app.height[0] + 0.02 * (u - 0.5)
    if cfg.appearances == "seen":
        flipped = _heights(u, tall, holdout.SEEN_TALL, holdout.SEEN_SHORT)
        lo = jnp.where(tall, holdout.SEEN_TALL[0], holdout.SEEN_SHORT[0])
        near = jnp.clip(near, lo, jnp.where(tall, holdout.SEEN_TALL[1], holdout.SEEN_SHORT[1]))
    height = jnp.where(la & (which == 3), flipped, jnp.where(la, near, app.height))
    return app.replace(shirt=shirt, pants=pants, hat=hat, tall=tall, height=height)


# ----------------------------------------------------------------------------------------------------
# Placement


def _nearest_spawn(grid: hu.PlanGrid, xy, avoid=None):
    """World centre of the spawn cell nearest to ``xy`` [2] (optionally excluding cells where avoid)."""
    centres = grid.centres()
    d = jnp.sum(jnp.square(centres - xy), -1)
    ok = grid.spawn if avoid is None else grid.spawn & ~avoid
    flat = jnp.argmin(jnp.where(ok, d, jnp.inf))
    return centres.reshape(-1, 2)[flat]


def _robot_start(key, grid: hu.PlanGrid, route, cum, heading, cfg: TaskConfig):
    """The robot's start pose: a spawn cell 1.5-3 m from the target with a clear line of sight, preferably
    within 60 deg of straight behind it, facing the target. Every spawn cell is scored, so a pose on the
    walkable grid is always found (the nearest spawn cell with a line of sight if none is in range)."""
    target_xy = route[0]
    h, w = grid.spawn.shape
    centres = grid.centres()
    rel = centres - target_xy
    dist = jnp.linalg.norm(rel, axis=-1)
    off = jnp.mod(jnp.arctan2(rel[..., 1], rel[..., 0]) - heading - math.pi + math.pi, 2 * math.pi) - math.pi
    in_ring = (dist >= cfg.start_dist[0]) & (dist <= cfg.start_dist[1])
    behind = jnp.abs(off) <= math.pi / 3
    clear = jax.vmap(jax.vmap(lambda c: hu.segment_clear(grid, c, target_xy)))(centres)
    u = jax.random.uniform(key, (h, w))
    # not in the target's way: away from where its route runs in the first metres
    way = jax.vmap(lambda sv: hu.route_position(route, cum, sv))(jnp.linspace(0.6, 5.0, 12))
    in_way = jnp.min(jnp.linalg.norm(centres[:, :, None] - way[None, None], axis=-1), axis=-1) < 0.9
    score = 8.0 * in_ring + 4.0 * clear + 3.0 * ~in_way + 2.0 * behind + u - 0.05 * jnp.abs(dist - 2.0)
    score = jnp.where(grid.spawn & (dist >= 0.8), score, -jnp.inf)
    flat = jnp.argmax(score)
    xy = centres.reshape(-1, 2)[flat]
    d = target_xy - xy
    return jnp.stack([xy[0], xy[1], jnp.arctan2(d[1], d[0])])


def _route_heading(route, cum):
    p = hu.route_position(route, cum, 0.6)
    d = p - route[0]
    return jnp.arctan2(d[1], d[0])


def _target_route(keys, grid: hu.PlanGrid, cfg: TaskConfig):
    """(start [2], route [P, 2], cum [P]) of the target: a spawn cell, then min_goals..max_goals goals, each
    at least 3 m from the previous point where possible. Draws 2 + max_goals keys from ``keys``."""
    g = cfg.max_goals
    k_start, k_n = next(keys), next(keys)
    u = _uniforms(jnp.stack([k_start] + [next(keys) for _ in range(g)]), grid.spawn.shape)
    start = grid.to_world(hu.free_cell(u[0], grid.spawn))
    n_goals = jax.random.randint(k_n, (), cfg.min_goals, g + 1)
    centres = grid.centres()
    goal_list, prev = [], start
    for i in range(g):
        far = jnp.linalg.norm(centres - prev, axis=-1) > 3.0
        mask = jnp.where(jnp.any(grid.spawn & far), grid.spawn & far, grid.spawn)
        prev = grid.to_world(hu.free_cell(u[1 + i], mask))
        goal_list.append(prev)
    route0, cum0 = hu.plan_route(grid, start, jnp.stack(goal_list), n_goals, cfg.points_per_leg)
    return start, route0, cum0


def _cast(keys, cfg: TaskConfig):
    """(active, lookalike, tailgater): bool [H] humans in the episode (slot 0 the target), bool [H]
    look-alikes, bool [] whether slot 2 tailgates. Draws 3 keys from ``keys``."""
    n = cfg.max_humans
    distracted = cfg.split in ("DT", "AT")
    n_others, n_look = _randints(jnp.stack([next(keys), next(keys)]), [cfg.min_others, 1], [n, 3])
    active = jnp.arange(n) <= n_others
    n_look = jnp.where(distracted, n_look, 0)
    lookalike = (jnp.arange(n) >= 1) & (jnp.arange(n) <= n_look) & active
    tailgater = distracted & (n_others >= 2) & (jax.random.uniform(next(keys)) < cfg.tailgate_prob)
    # slot 1 crosses the target's path, slot 2 (when tailgating) walks right behind it
    lookalike = lookalike | ((jnp.arange(n) == 2) & tailgater)
    return active, lookalike, tailgater


def _other_spawn(grid: hu.PlanGrid, start, robot, split: str):
    """(avoid, spawn) bool [Hg, Wg]: cells where nobody else starts (on top of the target or, in AT, in
    front of the robot) and the spawn cells left for the others (all of them if none is left)."""
    centres = grid.centres()
    rel = centres - robot[:2]
    bearing = jnp.arctan2(rel[..., 1], rel[..., 0]) - robot[2]
    bearing = jnp.mod(bearing + math.pi, 2 * math.pi) - math.pi
    dist_r = jnp.linalg.norm(rel, axis=-1)
    near_target = jnp.linalg.norm(centres - start, axis=-1) < 1.2
    in_front = (jnp.abs(bearing) < math.radians(60)) & (dist_r < 6.0)
    avoid = near_target | (in_front if split == "AT" else jnp.zeros_like(near_target))
    return avoid, jnp.where(jnp.any(grid.spawn & ~avoid), grid.spawn & ~avoid, grid.spawn)


def _other_plan(k, slot, grid: hu.PlanGrid, spawn, avoid, route0, cum0, tailgater, cfg: TaskConfig):
    """(start [2], goals [g, 2], num_goals, trigger) of the human in ``slot`` (vmapped over slots)."""
    g = cfg.max_goals
    k1, k2, k3, k4 = jax.random.split(k, 4)
    u = _uniforms(jnp.concatenate([k1[None], jax.random.split(k2, g)]), grid.spawn.shape)
    o_start = grid.to_world(hu.free_cell(u[0], spawn))
    o_goals = jax.vmap(lambda uu: grid.to_world(hu.free_cell(uu, grid.spawn)))(u[1:])
    o_n = jax.random.randint(k3, (), cfg.min_goals, g + 1)
    trigger = jnp.float32(0.0)
    if cfg.split not in ("DT", "AT"):
        return o_start, o_goals, o_n, trigger
    length0 = cum0[-1]
    # slot 1: crosser -- waits 2.5 m to the side of a point 35-75% along the target's route and walks
    # across to the other side once the target is 2 m before that point; with routes of min_goals > 1
    # (Gym-UnrealCV's), it then walks on through the others' goals, so it does not stand for the rest
    frac = jax.random.uniform(k4, (), minval=0.35, maxval=0.75)
    sk = frac * length0
    p = hu.route_position(route0, cum0, sk)
    d = hu.route_position(route0, cum0, sk + 0.5) - p
    nrm = jnp.stack([-d[1], d[0]]) / (jnp.linalg.norm(d) + 1e-6)
    c_start = _nearest_spawn(grid, p + 2.5 * nrm, avoid)
    c_goals = jnp.concatenate([_nearest_spawn(grid, p - 2.5 * nrm)[None], o_goals[: g - 1]])
    # slot 2: tailgater -- steps onto the route at 25% of it, ~1 m behind the target (it starts when
    # the target is 0.5 m before that point, 1.5 m away, at the target's own speeds), walks 6 m of it
    s0 = 0.25 * length0
    q0 = hu.route_position(route0, cum0, s0)
    q1 = hu.route_position(route0, cum0, s0 + cfg.tailgate_len)
    t_start = _nearest_spawn(grid, q0 + 1.5 * nrm, avoid)
    t_goals = jnp.stack([q1] if g == 1 else [q0, q1, *o_goals[: g - 2]])  # then on, as the others do
    cross, tail = slot == 1, (slot == 2) & tailgater
    pick = lambda a, b, c: jnp.where(cross, a, jnp.where(tail, b, c))
    return (
        pick(c_start, t_start, o_start),
        pick(c_goals, t_goals, o_goals),
        pick(cfg.min_goals, g, o_n),
        pick(jnp.maximum(sk - 2.0, 0.0), jnp.maximum(s0 - 0.5, 0.0), trigger),
    )


def _walk(keys, cfg: TaskConfig, tailgater):
    """(speed float32 [H, max_steps] m/s, wait int32 [H] steps); the tailgater keeps the target's pace
    (DT / AT), so it stays right behind it. Draws 2 keys from ``keys``."""
    n, v = cfg.max_humans, cfg.human_speed
    speed = jax.random.uniform(next(keys), (n, cfg.max_steps), minval=v / 3, maxval=1.2 * v)
    if cfg.split in ("DT", "AT"):
        speed = speed.at[2].set(jnp.where(tailgater, speed[0], speed[2]))
    wait = jax.random.randint(next(keys), (n,), cfg.wait_steps[0], cfg.wait_steps[1] + 1)
    return speed, wait


def sample_episode(key, scene: Scene, cfg: TaskConfig) -> Episode:
    """Draw one episode of split ``cfg.split`` in ``scene`` (pure; vmap over worlds with their scenes)."""
    grid = hu.plan_grid(scene)
    n = cfg.max_humans
    keys = iter(jax.random.split(key, 32))  # drawn in order by the helpers below
    start, route0, cum0 = _target_route(keys, grid, cfg)
    heading0 = _route_heading(route0, cum0)
    robot = _robot_start(next(keys), grid, route0, cum0, heading0, cfg)
    active, lookalike, tailgater = _cast(keys, cfg)
    app = _split_appearance(next(keys), cfg, lookalike)

    avoid, other_spawn = _other_spawn(grid, start, robot, cfg.split)
    plan = lambda k, slot: _other_plan(k, slot, grid, other_spawn, avoid, route0, cum0, tailgater, cfg)
    o_start, o_goals, o_n, o_trig = jax.vmap(plan)(jax.random.split(next(keys), n - 1), jnp.arange(1, n))
    o_route, o_cum = jax.vmap(lambda a, b, c: hu.plan_route(grid, a, b, c, cfg.points_per_leg))(
        o_start, o_goals, o_n
    )
    route = jnp.concatenate([route0[None], o_route])
    cum = jnp.concatenate([cum0[None], o_cum])
    trigger = jnp.concatenate([jnp.zeros((1,)), o_trig])

    speed, wait = _walk(keys, cfg, tailgater)
    xy = route[:, 0]
    heading = jax.vmap(_route_heading)(route, cum)
    humans = hu.Humans(
        appearance=app, active=active, route=route, cum=cum, speed=speed, wait=wait, trigger=trigger,
        s=jnp.zeros((n,)), waited=jnp.zeros((n,), jnp.int32), xy=xy, yaw=heading,
        phase=jax.random.uniform(next(keys), (n,), maxval=2 * math.pi), t=jnp.zeros((), jnp.int32),
    )  # fmt: skip
    ref = jnp.minimum(hu.reference_steps(cum0, speed[0], wait[0], cfg.dt), cfg.max_steps)
    return Episode(
        humans=humans,
        robot_pose=robot,
        instruction=instruction_ids(app, 0, ambiguous=cfg.split == "AT"),
        reference_len=ref.astype(jnp.int32),
        lookalikes=jnp.sum(lookalike).astype(jnp.int32),
        tailgater=jnp.asarray(tailgater),
    )
