"""Walking humans of MJX-EVT: appearance, collision-free routes on the planning grid, and per-step motion.

Each world holds ``H`` human slots (the target in slot 0, then up to H - 1 others; unused slots are
inactive). A human is
  * an `Appearance` (shirt / pants / hat colours, height), drawn as 7 vertical cylinders (legs, torso,
    arms, head, hat) so the column ray caster of `trackvla_jax.sim.camera` renders it exactly;
  * a route: a polyline through 1-3 goal points, found on the scene's inflated occupancy grid with a
    wavefront distance field (8-connected, no corner cutting) and greedy descent, so it keeps
    ``occ_margin`` metres from every static obstacle;
  * a motion state: distance travelled along the route; per-step speeds drawn at reset in [v/3, 1.2 v]
    (EVT-Bench's resampling, fixed per key so the reference length of the route is known in advance);
    a wait of 5-15 steps at the end; an optional start trigger (a human may wait until the target has
    walked a given distance: this is how look-alikes are timed to cross the target's path).

Humans avoid static geometry, not each other or the robot (the robot colliding with the target ends the
episode, as in EVT-Bench). Everything is pure and shape-static: vmap over worlds.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax.sim.prisms import CYLINDER, Prisms, make_prisms
from trackvla_jax.sim.scene import Scene
from trackvla_jax.tokenizer import COLOR_NAMES

__all__ = [
    "COLORS_RGB",
    "HAT_COLORS",
    "PANTS_COLORS",
    "PARTS",
    "SHIRT_COLORS",
    "Appearance",
    "Humans",
    "PlanGrid",
    "distance_field",
    "free_cell",
    "human_prisms",
    "plan_grid",
    "plan_route",
    "reference_steps",
    "route_position",
    "segment_clear",
    "step_humans",
]

COLORS_RGB = np.array(
    [
        [0.80, 0.12, 0.12],  # red
        [0.12, 0.25, 0.80],  # blue
        [0.12, 0.62, 0.20],  # green
        [0.92, 0.85, 0.12],  # yellow
        [0.93, 0.93, 0.93],  # white
        [0.07, 0.07, 0.08],  # black
        [0.95, 0.50, 0.08],  # orange
        [0.50, 0.15, 0.65],  # purple
        [0.50, 0.50, 0.52],  # gray
        [0.95, 0.55, 0.70],  # pink
        [0.45, 0.28, 0.12],  # brown
    ],
    np.float32,
)
assert len(COLORS_RGB) == len(COLOR_NAMES)
_C = {n: i for i, n in enumerate(COLOR_NAMES)}
SHIRT_COLORS = np.arange(len(COLOR_NAMES), dtype=np.int32)
PANTS_COLORS = np.array([_C[c] for c in ("black", "blue", "gray", "brown", "white", "green")], np.int32)
HAT_COLORS = np.array([_C[c] for c in ("black", "white", "red", "blue", "yellow")], np.int32)
PARTS = 7  # prisms per human
_END_TOL = 1e-4  # metres: a route counts as walked this close to its end
TALL_HEIGHT, SHORT_HEIGHT = (1.78, 1.92), (1.52, 1.64)


@struct.dataclass
class Appearance:
    """Per-human attributes, each with leading axis [H]."""

    shirt: jax.Array  # int32 index into COLOR_NAMES
    pants: jax.Array  # int32 index into COLOR_NAMES
    hat: jax.Array  # int32 index into COLOR_NAMES, -1 = no hat
    tall: jax.Array  # bool
    height: jax.Array  # float32 metres, top of the head
    skin: jax.Array  # float32 [H, 3]


@struct.dataclass
class Humans:
    """Motion state of the H humans of one world (leading axis H unless noted)."""

    appearance: Appearance
    active: jax.Array  # bool
    route: jax.Array  # float32 [H, K, 2] polyline (world metres)
    cum: jax.Array  # float32 [H, K] arc length at each vertex
    speed: jax.Array  # float32 [H, S] speed (m/s) used at step t (t < S)
    wait: jax.Array  # int32 steps to stand at the end of the route
    trigger: jax.Array  # float32: start walking once the target has walked this far (0 = at once)
    s: jax.Array  # float32 distance travelled along the route
    waited: jax.Array  # int32 steps stood at the end so far
    xy: jax.Array  # float32 [H, 2]
    yaw: jax.Array  # float32 heading
    phase: jax.Array  # float32 gait phase, radians
    t: jax.Array  # int32 [] steps taken

    @property
    def length(self) -> jax.Array:
        return self.cum[:, -1]

    @property
    def finished(self) -> jax.Array:
        """bool [H]: reached the end of the route and waited there."""
        return (self.s >= self.length) & (self.waited >= self.wait)


# ----------------------------------------------------------------------------------------------------
# Planning grid


@struct.dataclass
class PlanGrid:
    """The coarse planning grid derived from a `Scene` (cells `factor` x the scene's resolution)."""

    free: jax.Array  # bool [h, w] walkable (the scene's inflated occupancy, max-pooled)
    spawn: jax.Array  # bool [h, w] walkable and connected to the apartment's main area
    origin: jax.Array  # float32 [2]
    resolution: float = struct.field(pytree_node=False, default=0.2)

    def to_cell(self, xy):
        ij = jnp.floor((jnp.asarray(xy, jnp.float32) - self.origin) / self.resolution).astype(jnp.int32)
        return jnp.clip(ij[..., ::-1], 0, jnp.array(self.free.shape) - 1)

    def to_world(self, rc):
        return self.origin + (jnp.asarray(rc, jnp.float32)[..., ::-1] + 0.5) * self.resolution

    def centres(self) -> jax.Array:
        """float32 [h, w, 2]: world (x, y) of every cell centre."""
        h, w = self.free.shape
        return self.to_world(jnp.stack(jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij"), -1))


def plan_grid(scene: Scene, factor: int = 2) -> PlanGrid:
    """Coarsen the scene's grid by ``factor``: a coarse cell is free only if all its fine cells are."""
    hg, wg = scene.occ.shape
    h, w = hg // factor, wg // factor
    occ = scene.occ[: h * factor, : w * factor].reshape(h, factor, w, factor).any(axis=(1, 3))
    spawn = scene.spawn[: h * factor, : w * factor].reshape(h, factor, w, factor).all(axis=(1, 3))
    return PlanGrid(free=~occ, spawn=spawn & ~occ, origin=scene.origin, resolution=scene.resolution * factor)


_DIRS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)], np.int32)
_COST = np.array([1, 1, 1, 1, math.sqrt(2), math.sqrt(2), math.sqrt(2), math.sqrt(2)], np.float32)


def _shift(x, dr, dc, fill):
    """y[i, j] = x[i + dr, j + dc] (fill outside)."""
    h, w = x.shape
    p = jnp.pad(x, 1, constant_values=fill)
    return jax.lax.dynamic_slice(p, (1 + dr, 1 + dc), (h, w))


def _moves(free):
    """bool [8, h, w]: moving in direction k from cell (i, j) stays on free cells, cutting no corner."""
    out = []
    for dr, dc in _DIRS:
        ok = free & _shift(free, int(dr), int(dc), False)
        if dr and dc:
            ok = ok & _shift(free, int(dr), 0, False) & _shift(free, 0, int(dc), False)
        out.append(ok)
    return jnp.stack(out)


def distance_field(free: jax.Array, goal_rc: jax.Array, max_iters: int | None = None) -> jax.Array:
    """Path length (in cells) from every cell to ``goal_rc`` over free cells; +inf where unreachable.

    Args:
      free: bool [h, w]. goal_rc: int32 [2] (row, col).
      max_iters: cap on wavefront sweeps (default h + w, twice the grid's diameter in most layouts; the
        loop stops as soon as nothing changes).
    """
    h, w = free.shape
    max_iters = 2 * (h + w) if max_iters is None else max_iters
    moves = _moves(free)
    inf = jnp.float32(jnp.inf)
    d0 = jnp.full((h, w), inf).at[goal_rc[0], goal_rc[1]].set(0.0)
    d0 = jnp.where(free, d0, inf)

    def relax(d):
        best = d
        for k, (dr, dc) in enumerate(_DIRS):
            cand = _shift(d, int(dr), int(dc), inf) + _COST[k]
            best = jnp.minimum(best, jnp.where(moves[k], cand, inf))
        return best

    def cond(c):
        _, prev_changed, i = c
        return prev_changed & (i < max_iters)

    def body(c):
        d, _, i = c
        nd = relax(d)
        return nd, jnp.any(nd != d), i + 1

    d, _, _ = jax.lax.while_loop(cond, body, (d0, jnp.bool_(True), jnp.int32(0)))
    return d


def _descend(field, moves, start_rc, steps: int):
    """Greedy descent of a distance field from ``start_rc``: cells int32 [steps, 2] (stays at the goal)."""
    h, w = field.shape

    def step(rc, _):
        nbr = rc[None, :] + _DIRS
        inside = (nbr[:, 0] >= 0) & (nbr[:, 0] < h) & (nbr[:, 1] >= 0) & (nbr[:, 1] < w)
        nbr_c = jnp.clip(nbr, 0, jnp.array([h - 1, w - 1]))
        ok = inside & moves[:, rc[0], rc[1]]
        vals = jnp.where(ok, field[nbr_c[:, 0], nbr_c[:, 1]], jnp.inf)
        k = jnp.argmin(vals)
        better = vals[k] < field[rc[0], rc[1]]
        nxt = jnp.where(better, nbr_c[k], rc)
        return nxt, nxt

    _, cells = jax.lax.scan(step, start_rc, None, length=steps)
    return cells


def plan_route(grid: PlanGrid, start_xy, goals_xy, num_goals, points_per_leg: int = 96):
    """A collision-free polyline from ``start_xy`` through the first ``num_goals`` of ``goals_xy``.

    Args:
      grid: planning grid. start_xy: [2]. goals_xy: [G, 2] (G static). num_goals: int [] in 1..G.
      points_per_leg: cells descended per leg (static); a leg longer than this stops short.
    Returns:
      (route [1 + G * points_per_leg, 2], cum [same K] arc lengths). Unused legs repeat the last goal, so
      the polyline simply ends there; the first vertex is ``start_xy`` itself.
    """
    moves = _moves(grid.free)
    n_goals = goals_xy.shape[0]

    def leg(prev_rc, inp):
        goal_xy, used = inp
        goal_rc = grid.to_cell(goal_xy)
        field = distance_field(grid.free, goal_rc)
        cells = _descend(field, moves, prev_rc, points_per_leg)
        cells = jnp.where(used, cells, prev_rc[None, :])
        return cells[-1], cells

    start_rc = grid.to_cell(start_xy)
    used = jnp.arange(n_goals) < num_goals
    _, cells = jax.lax.scan(leg, start_rc, (goals_xy, used))
    pts = grid.to_world(cells.reshape(-1, 2))
    # light smoothing of the staircase (3-tap average of interior vertices), start kept exact
    smooth = jnp.concatenate([pts[:1], (pts[:-2] + pts[1:-1] + pts[2:]) / 3.0, pts[-1:]], axis=0)
    route = jnp.concatenate([jnp.asarray(start_xy, jnp.float32)[None], smooth], axis=0)
    seg = jnp.linalg.norm(jnp.diff(route, axis=0), axis=-1)
    cum = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(seg)])
    return route, cum


def route_position(route, cum, s):
    """Point at arc length ``s`` along a polyline (clamped to its ends): route [K, 2], cum [K] -> [2]."""
    s = jnp.clip(s, 0.0, cum[-1])
    i = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, cum.shape[0] - 2)
    seg = cum[i + 1] - cum[i]
    a = jnp.where(seg > 1e-9, (s - cum[i]) / jnp.where(seg > 1e-9, seg, 1.0), 0.0)
    return route[i] + a * (route[i + 1] - route[i])


def segment_clear(grid: PlanGrid, a, b, samples: int = 24, skip: float = 0.0):
    """bool []: the straight segment a-b (world [2] each) stays on free cells of ``grid`` (sampled).

    ``skip`` metres at the start are not checked (a robot grazing a wall sits on an inflated cell).
    """
    length = jnp.linalg.norm(b - a)
    t0 = jnp.minimum(skip / jnp.maximum(length, 1e-6), 1.0)
    t = (t0 + (1.0 - t0) * jnp.linspace(0.0, 1.0, samples))[:, None]
    rc = grid.to_cell(a[None] + t * (b - a)[None])
    return jnp.all(grid.free[rc[:, 0], rc[:, 1]])


def free_cell(u, mask):
    """The cell index (row, col) int32 [2] where ``u`` [h, w] is largest among True cells of ``mask``: a
    uniformly random such cell when ``u`` is uniform noise."""
    flat = jnp.argmax(jnp.where(mask, u + 1e-6, -1.0))
    return jnp.stack([flat // mask.shape[1], flat % mask.shape[1]]).astype(jnp.int32)


# ----------------------------------------------------------------------------------------------------
# Motion


def reference_steps(cum, speeds, wait, dt: float = 0.1):
    """Steps a human needs to walk its route (cum [K]) at ``speeds`` [S] and then wait: int32 [].

    This is the episode's reference length of EVT-Bench's tracking rate; S + 1 + wait if the speeds run
    out before the end of the route.
    """
    walked = jnp.cumsum(speeds * dt)
    reach = jnp.argmax(walked >= cum[-1] - _END_TOL)
    reach = jnp.where(walked[-1] >= cum[-1] - _END_TOL, reach + 1, speeds.shape[0] + 1)
    return (reach + wait).astype(jnp.int32)


def step_humans(humans: Humans, dt: float = 0.1) -> Humans:
    """Advance every human by one control step (pure)."""
    t = humans.t
    speed = humans.speed[:, jnp.minimum(t, humans.speed.shape[1] - 1)]
    target_s = humans.s[0]
    go = humans.active & (target_s >= humans.trigger)
    length = humans.length
    s = jnp.minimum(humans.s + jnp.where(go, speed * dt, 0.0), length)
    s = jnp.where(s >= length - _END_TOL, length, s)  # the same tolerance as `reference_steps`
    at_end = s >= length
    waited = humans.waited + (at_end & (humans.s >= length)).astype(jnp.int32)
    xy = jax.vmap(route_position)(humans.route, humans.cum, s)
    ahead = jax.vmap(route_position)(humans.route, humans.cum, s + 0.3)
    d = ahead - xy
    moving = jnp.linalg.norm(d, axis=-1) > 1e-3
    yaw = jnp.where(moving, jnp.arctan2(d[:, 1], d[:, 0]), humans.yaw)
    stride = jnp.where(go & ~at_end, speed * dt, 0.0)
    phase = humans.phase + stride * (2 * math.pi / 1.1)
    return humans.replace(s=s, waited=waited, xy=xy, yaw=yaw, phase=phase, t=t + 1)


# ----------------------------------------------------------------------------------------------------
# Bodies


def human_prisms(humans: Humans) -> Prisms:
    """The H humans as Prisms [H * 7]: per human legs (2), torso, arms (2), head, hat.

    Segmentation ids: the target (slot 0) is body 1, slot k is body k + 1; inactive humans are inactive
    prisms. Legs and arms swing with the gait phase.
    """
    app = humans.appearance

    def one(xy, yaw, phase, h, shirt, pants, hat, skin, active):
        fwd = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        left = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])
        swing = 0.11 * jnp.sin(phase)
        lat = jnp.array([0.09, -0.09, 0.0, 0.235, -0.235, 0.0, 0.0], jnp.float32)
        fore = jnp.stack([swing, -swing, 0.0, -0.6 * swing, 0.6 * swing, 0.0, 0.0])
        center = xy[None] + lat[:, None] * left[None] + fore[:, None] * fwd[None]
        radius = jnp.array([0.075, 0.075, 0.17, 0.05, 0.05, 0.1, 0.13], jnp.float32)
        z0 = jnp.stack([0.0 * h, 0.0 * h, 0.47 * h, 0.47 * h, 0.47 * h, 0.85 * h, h - 0.01])
        z1 = jnp.stack([0.47 * h, 0.47 * h, 0.82 * h, 0.8 * h, 0.8 * h, h, h + 0.08])
        rgb = jnp.asarray(COLORS_RGB)
        color = jnp.stack(
            [rgb[pants], rgb[pants], rgb[shirt], rgb[shirt], rgb[shirt], skin, rgb[jnp.maximum(hat, 0)]]
        )
        act = jnp.array([True] * 6 + [False]) | ((jnp.arange(PARTS) == 6) & (hat >= 0))
        return center, radius, z0, z1, color, act & active

    center, radius, z0, z1, color, active = jax.vmap(one)(
        humans.xy,
        humans.yaw,
        humans.phase,
        app.height,
        app.shirt,
        app.pants,
        app.hat,
        app.skin,
        humans.active,
    )
    n = humans.xy.shape[0] * PARTS
    body = jnp.repeat(jnp.arange(1, humans.xy.shape[0] + 1, dtype=jnp.int32), PARTS)
    return make_prisms(
        jnp.full((n,), CYLINDER),
        center.reshape(n, 2),
        radius.reshape(n),
        z0.reshape(n),
        z1.reshape(n),
        color=color.reshape(n, 3),
        body=body,
        active=active.reshape(n),
    )
