"""Procedural indoor scenes for MJX-EVT, built from vertical prisms (`sim.prisms`).

Every object of the world is a *vertical prism*: a 2-D footprint (a rectangle rotated about z, or a
disc) extruded between two heights ``z0 < z1``. Walls and most furniture are boxes, round furniture
and pillars are cylinders, humans are stacks of cylinders; the floor is the plane z = 0 and the ceiling
(optional) the plane z = ``ceiling_height``. Level cameras can then be ray cast one image *column* at a
time (see `trackvla_jax.sim.camera`), and the same prisms rasterise into a planning grid and compile to
MJCF for MuJoCo/MJX (`sim.mjcf`).

World frame: metres, z up, yaw counter-clockwise about +z from +x. The apartment interior is the
rectangle [0, Lx] x [0, Ly]; outer walls lie just outside it.

`Scene` (a pytree; one world; R = MAX_ROOMS, D = MAX_DOORS, [Hg, Wg] = the grid shape):
  prisms          Prisms [G_static]   static geometry, body 0, in fixed slots: 4 outer walls, 3 interior
                  walls x 2 segments (either side of the doorway), 3 lintels above the doorways (NUM_STRUCTURE
                  = 13 slots), then `max_furniture` furniture slots. Walls span floor to ceiling.
  floor_color     float32 [3];  floor_pattern int32 [];  floor_scale float32 [].
  ceiling_color   float32 [3];  ceiling_height float32 [] (+inf: no ceiling, rays above walls escape).
  bounds          float32 [4]   interior rectangle (xmin, ymin, xmax, ymax) = (0, 0, Lx, Ly).
  rooms           float32 [R,4] room interiors (xmin, ymin, xmax, ymax); room_active bool [R].
  door_center     float32 [D,2]; door_width float32 [D]; door_normal float32 [D,2] (unit, the
                  direction of passage); door_active bool [D].
  occ             bool [Hg,Wg]  occupied cells: outside the interior, or within `occ_margin` of a static
                  prism whose bottom is below `obstacle_max_z0` (lintels above doorways are not obstacles).
  spawn           bool [Hg,Wg]  free cells connected (4-neighbour) to the main doorway: where humans,
                  goals and the robot may be placed.
  room_id         int32 [Hg,Wg] index of the room whose rectangle holds the cell centre, -1 elsewhere.
  origin          float32 [2]   world (x, y) of the grid's corner: cell [i, j] (row i along y, column j
                  along x) has centre origin + ((j + 0.5) * resolution, (i + 0.5) * resolution).
  resolution      float (static, not a leaf) metres per cell.

Moving things (humans, other robots) are `Prisms` too, posed every step by their own modules and handed
to the renderer next to `Scene.prisms` (`camera.render(scene, prisms_dynamic, pose, cfg)`);
`prisms.occupancy_grid` rasterises any prism set (e.g. humans, for a planner), `mjcf.scene_mjcf`
compiles a scene to MJCF, and `scene_from_prisms` wraps hand-made prisms into a one-room `Scene`.

Generation
----------
`generate_scene(key, cfg)` is a pure, jittable JAX function of the key (vmap it over keys for many
worlds); every output has a shape fixed by `SceneConfig`. The layout is a fixed *template* whose
parameters are random: one main interior wall splits the apartment in two halves, each half may be split
again by a perpendicular wall (2-4 rooms), every interior wall has one doorway (1.0-1.4 m) with a lintel
above it, and a random transpose swaps x and y. Furniture is rejection-sampled inside rooms, never
overlapping other furniture nor the keep-clear *bands* that run through every doorway across the whole
apartment (so every room is reachable through the bands), from a small table of object templates
(sofas, shelves, low tables under the 0.7 m camera height, hanging cabinets whose bottom faces are seen
from below, plants, pillars, round tables...). All randomness comes from one uniform draw of the key
(a single threefry call keeps the XLA program, and its compile time, small).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax._checks import check_positive_int
from trackvla_jax.sim.prisms import BOX, PLAIN, Prisms, check_prisms, occupancy_grid, rect_axes, rects_overlap

__all__ = ["MAX_DOORS", "MAX_ROOMS", "Scene", "SceneConfig", "generate_scene", "scene_from_prisms"]

MAX_ROOMS, MAX_DOORS = 4, 3
NUM_OUTER_WALLS, NUM_WALL_SEGMENTS, NUM_LINTELS = 4, 2 * MAX_DOORS, MAX_DOORS
NUM_STRUCTURE = NUM_OUTER_WALLS + NUM_WALL_SEGMENTS + NUM_LINTELS  # 13 prisms before furniture
_occupancy_jit = jax.jit(occupancy_grid, static_argnums=(2, 3, 4, 5))


@struct.dataclass
class Scene:
    """One procedural world (see the module docstring for every field)."""

    prisms: Prisms
    floor_color: jax.Array
    floor_pattern: jax.Array
    floor_scale: jax.Array
    ceiling_color: jax.Array
    ceiling_height: jax.Array
    bounds: jax.Array
    rooms: jax.Array
    room_active: jax.Array
    door_center: jax.Array
    door_width: jax.Array
    door_normal: jax.Array
    door_active: jax.Array
    occ: jax.Array
    spawn: jax.Array
    room_id: jax.Array
    origin: jax.Array
    resolution: float = struct.field(pytree_node=False, default=0.1)

    def world_to_cell(self, xy):
        """(row, col) int32 [..., 2] of the cell holding world points xy [..., 2] (not clipped)."""
        ij = jnp.floor((jnp.asarray(xy, jnp.float32) - self.origin) / self.resolution).astype(jnp.int32)
        return ij[..., ::-1]

    def cell_to_world(self, rc):
        """World (x, y) float32 [..., 2] of the centres of cells rc = (row, col) [..., 2]."""
        rc = jnp.asarray(rc, jnp.float32)
        return self.origin + (rc[..., ::-1] + 0.5) * self.resolution


# ----------------------------------------------------------------------------------------------------
# Generation


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static parameters of `generate_scene` (hashable: usable as a static jit argument).

    Sizes in metres. The prism count is `num_prisms` = 13 structural slots (4 outer walls, 3 interior
    walls x 2 segments, 3 lintels) + `max_furniture`; the grid is `grid_shape` cells of `resolution`.
    """

    min_size: float = 8.0
    max_size: float = 14.0
    min_rooms: int = 2
    max_rooms: int = 4
    door_width: tuple[float, float] = (1.0, 1.4)
    door_height: float = 2.05
    wall_thickness: float = 0.12
    ceiling_height: tuple[float, float] = (2.5, 2.8)
    ceiling: bool = True
    min_furniture: int = 20
    max_furniture: int = 36
    furniture_tries: int = 4
    furniture_gap: float = 0.12
    band_margin: float = 0.15
    resolution: float = 0.1
    occ_margin: float = 0.25
    obstacle_max_z0: float = 2.0
    grid_pad: float = 0.5

    def __post_init__(self):
        for name in ("min_size", "max_size", "door_height", "wall_thickness", "resolution", "grid_pad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite number of metres, got {v!r}")
        if self.min_size > self.max_size or self.min_size < 6.0:
            raise ValueError(
                f"min_size/max_size: expected 6 <= min_size <= max_size, got {self.min_size}, {self.max_size}"
            )
        check_positive_int("min_rooms", self.min_rooms, minimum=2)
        check_positive_int("max_rooms", self.max_rooms, minimum=2)
        if not self.min_rooms <= self.max_rooms <= MAX_ROOMS:
            raise ValueError(
                f"min_rooms/max_rooms: expected 2 <= min_rooms <= max_rooms <= {MAX_ROOMS}, "
                f"got {self.min_rooms}, {self.max_rooms}"
            )
        lo, hi = self.door_width
        if not 0.6 <= lo <= hi <= 2.0:
            raise ValueError(f"door_width: expected 0.6 <= low <= high <= 2.0 metres, got {self.door_width}")
        lo, hi = self.ceiling_height
        if not self.door_height < lo <= hi:
            raise ValueError(
                f"ceiling_height: expected door_height < low <= high, got {self.ceiling_height} "
                f"with door_height {self.door_height}"
            )
        check_positive_int("max_furniture", self.max_furniture, minimum=0)
        check_positive_int("min_furniture", self.min_furniture, minimum=0)
        if self.min_furniture > self.max_furniture:
            raise ValueError(
                f"min_furniture: expected <= max_furniture ({self.max_furniture}), got {self.min_furniture}"
            )
        check_positive_int("furniture_tries", self.furniture_tries)
        for name in ("furniture_gap", "band_margin", "occ_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a non-negative finite number of metres, got {v!r}")

    @property
    def num_prisms(self) -> int:
        return NUM_STRUCTURE + self.max_furniture

    @property
    def grid_shape(self) -> tuple[int, int]:
        n = math.ceil((self.max_size + 2 * self.grid_pad) / self.resolution - 1e-6)
        return (n, n)


# Furniture templates: kind, half-x range, half-y range, height range (-1: up to the ceiling), bottom
# range, probability of standing against a wall, sampling weight, probability of a patterned surface.
_TEMPLATES = np.array(
    [
        # kind  hx0   hx1   hy0   hy1   h0    h1    zb0   zb1   wall  weight pat
        [0, 0.80, 1.10, 0.40, 0.48, 0.80, 0.95, 0.00, 0.00, 1.0, 1.0, 0.3],  # sofa
        [0, 0.90, 1.00, 0.95, 1.10, 0.45, 0.60, 0.00, 0.00, 1.0, 0.5, 0.5],  # bed
        [0, 0.40, 0.90, 0.18, 0.25, 1.60, 2.10, 0.00, 0.00, 1.0, 1.2, 0.2],  # shelf / wardrobe
        [0, 0.30, 0.60, 0.22, 0.30, 0.75, 1.00, 0.00, 0.00, 1.0, 1.0, 0.2],  # cabinet
        [0, 0.30, 0.60, 0.15, 0.20, 0.50, 0.70, 1.35, 1.60, 1.0, 0.6, 0.0],  # hanging cabinet
        [0, 0.50, 0.80, 0.40, 0.50, 0.72, 0.78, 0.00, 0.00, 0.0, 0.8, 0.3],  # dining table
        [0, 0.35, 0.60, 0.25, 0.40, 0.35, 0.50, 0.00, 0.00, 0.0, 0.8, 0.3],  # coffee table
        [0, 0.20, 0.35, 0.20, 0.35, 0.30, 0.60, 0.00, 0.00, 0.5, 0.7, 0.5],  # crate
        [1, 0.12, 0.28, 0.12, 0.28, 0.40, 1.40, 0.00, 0.00, 0.7, 1.0, 0.0],  # plant
        [1, 0.15, 0.25, 0.15, 0.25, -1.0, -1.0, 0.00, 0.00, 0.3, 0.3, 0.3],  # pillar
        [1, 0.30, 0.50, 0.30, 0.50, 0.45, 0.75, 0.00, 0.00, 0.0, 0.5, 0.0],  # round table
        [1, 0.10, 0.15, 0.10, 0.15, 1.40, 1.80, 0.00, 0.00, 0.8, 0.5, 0.0],  # floor lamp
    ],
    np.float32,
)


def _box(center, half, z0, z1, active, color, pattern, scale):
    return dict(
        kind=BOX,
        center=center,
        half=half,
        z0=z0,
        z1=z1,
        active=active,
        color=color,
        pattern=pattern,
        scale=scale,
    )


def _segments(lo, hi, door_c, door_w):
    """Two wall intervals [lo, door_c - w/2] and [door_c + w/2, hi] -> (centres [2], half lengths [2])."""
    a = jnp.stack([lo, door_c + door_w / 2])
    b = jnp.stack([door_c - door_w / 2, hi])
    return (a + b) / 2, jnp.maximum(b - a, 0.0) / 2


def _choice(uu, weights):
    """Index drawn with probability proportional to `weights` [K] from uniforms `uu` [...]."""
    cdf = jnp.cumsum(weights) / jnp.sum(weights)
    return jnp.sum(uu[..., None] > cdf[:-1], axis=-1).astype(jnp.int32)


class _Pool:
    """One uniform draw of the key, handed out in order: a single threefry call keeps the compile time low
    (each separate jax.random call adds its own loop nest to the XLA program)."""

    def __init__(self, key, size: int):
        self.pool, self.used = jax.random.uniform(key, (size,)), 0

    def u(self, shape=()):
        size = math.prod(shape)
        start, self.used = self.used, self.used + size
        if self.used > self.pool.shape[0]:
            raise AssertionError("scene generation: uniform pool exhausted")
        return self.pool[start : start + size].reshape(shape)

    def unif(self, lo, hi, shape=()):
        return lo + (hi - lo) * self.u(shape)

    def randint(self, lo, hi, shape=()):
        return jnp.minimum(lo + jnp.floor(self.u(shape) * (hi - lo)).astype(jnp.int32), hi - 1)


def _layout(d: _Pool, cfg: SceneConfig) -> dict:
    """The apartment's size, its walls' positions and its doorways (centres ``cm``, ``cl``, ``cr``)."""
    t = cfg.wall_thickness
    lx, ly = d.unif(cfg.min_size, cfg.max_size), d.unif(cfg.min_size, cfg.max_size)
    n_rooms = d.randint(cfg.min_rooms, cfg.max_rooms + 1)
    first_left = d.u() < 0.5
    split_l = (n_rooms == 4) | ((n_rooms == 3) & first_left)
    split_r = (n_rooms == 4) | ((n_rooms == 3) & ~first_left)
    ceil_h = d.unif(*cfg.ceiling_height)
    xm, ya, yb = d.unif(0.35, 0.65) * lx, d.unif(0.35, 0.65) * ly, d.unif(0.35, 0.65) * ly
    dw = d.unif(cfg.door_width[0], cfg.door_width[1], (3,))

    # Main door on the wall x = xm, away from the junctions of the secondary walls (clearance 0.3 m).
    clear, end = 0.3, 0.3
    big = 1e3
    fmin = jnp.minimum(jnp.where(split_l, ya, big), jnp.where(split_r, yb, big))
    fmax = jnp.maximum(jnp.where(split_l, ya, -big), jnp.where(split_r, yb, -big))
    a0, a1 = end + dw[0] / 2, ly - end - dw[0] / 2
    low_hi = jnp.minimum(fmin - t / 2 - clear - dw[0] / 2, a1)
    high_lo = jnp.maximum(fmax + t / 2 + clear + dw[0] / 2, a0)
    len_low, len_high = jnp.maximum(low_hi - a0, 0.0), jnp.maximum(a1 - high_lo, 0.0)
    pick_low = d.u() * (len_low + len_high) < len_low
    cm = jnp.where(pick_low, a0 + d.u() * len_low, high_lo + d.u() * len_high)
    cl = d.unif(end + dw[1] / 2, xm - t / 2 - end - dw[1] / 2)
    cr = d.unif(xm + t / 2 + end + dw[2] / 2, lx - end - dw[2] / 2)
    return dict(lx=lx, ly=ly, split_l=split_l, split_r=split_r, ceil_h=ceil_h, xm=xm, ya=ya, yb=yb, dw=dw,
                cm=cm, cl=cl, cr=cr)  # fmt: skip


def _structure(d: _Pool, cfg: SceneConfig, lay: dict) -> dict:
    """The 13 structure prisms (outer walls, interior wall segments, lintels) and the doors."""
    t, f32 = cfg.wall_thickness, jnp.float32
    lx, ly, xm, ya, yb, dw = (lay[k] for k in ("lx", "ly", "xm", "ya", "yb", "dw"))
    cm, cl, cr, split_l, split_r = (lay[k] for k in ("cm", "cl", "cr", "split_l", "split_r"))
    wall_color = jnp.clip(0.55 + 0.4 * d.u((4, 3)) ** 2, 0.0, 1.0)
    wall_color = wall_color * jnp.where(d.u((4, 1)) < 0.3, 0.75, 1.0)
    wall_pattern = jnp.where(d.u((4,)) < 0.5, PLAIN, d.randint(1, 4, (4,)))
    wall_scale = d.unif(0.15, 0.6, (4,))
    one = jnp.ones((), f32)
    centers, halves, actives, colors, pats, scales = [], [], [], [], [], []

    def add(center, half, active, color_idx):
        centers.append(jnp.asarray(center, f32))
        halves.append(jnp.asarray(half, f32))
        actives.append(jnp.asarray(active, bool))
        colors.append(wall_color[color_idx])
        pats.append(wall_pattern[color_idx])
        scales.append(wall_scale[color_idx])

    add(jnp.stack([lx / 2, -t / 2]), jnp.stack([lx / 2 + t, t / 2 * one]), True, 0)
    add(jnp.stack([lx / 2, ly + t / 2]), jnp.stack([lx / 2 + t, t / 2 * one]), True, 0)
    add(jnp.stack([-t / 2, ly / 2]), jnp.stack([t / 2 * one, ly / 2 + t]), True, 0)
    add(jnp.stack([lx + t / 2, ly / 2]), jnp.stack([t / 2 * one, ly / 2 + t]), True, 0)
    for (lo, hi, c, w), active, idx, vertical in (
        ((0.0 * one, ly, cm, dw[0]), True, 1, True),
        ((0.0 * one, xm - t / 2, cl, dw[1]), split_l, 2, False),
        ((xm + t / 2, lx, cr, dw[2]), split_r, 3, False),
    ):
        mid, hl = _segments(lo, hi, c, w)
        at = {1: xm, 2: ya, 3: yb}[idx]
        for i in range(2):
            if vertical:
                add(jnp.stack([at, mid[i]]), jnp.stack([t / 2 * one, hl[i]]), active, idx)
            else:
                add(jnp.stack([mid[i], at]), jnp.stack([hl[i], t / 2 * one]), active, idx)
    door_c = jnp.stack([jnp.stack([xm, cm]), jnp.stack([cl, ya]), jnp.stack([cr, yb])])
    door_active = jnp.stack([jnp.array(True), split_l, split_r])
    add(door_c[0], jnp.stack([t / 2 * one, dw[0] / 2]), True, 1)
    add(door_c[1], jnp.stack([dw[1] / 2, t / 2 * one]), split_l, 2)
    add(door_c[2], jnp.stack([dw[2] / 2, t / 2 * one]), split_r, 3)
    return dict(
        center=jnp.stack(centers), half=jnp.stack(halves),
        z0=jnp.concatenate([jnp.zeros(10, f32), jnp.full((3,), cfg.door_height, f32)]),
        z1=jnp.full((NUM_STRUCTURE,), lay["ceil_h"], f32), active=jnp.stack(actives),
        color=jnp.stack(colors), pattern=jnp.stack(pats).astype(jnp.int32), scale=jnp.stack(scales),
        door_c=door_c, door_active=door_active,
    )  # fmt: skip


def _rooms_and_bands(cfg: SceneConfig, lay: dict):
    """(rooms [4, 4], room_active [4], keep-clear bands through the doors [3, 4]), rows (x0, y0, x1, y1)."""
    t, one = cfg.wall_thickness, jnp.ones((), jnp.float32)
    lx, ly, xm, ya, yb, dw = (lay[k] for k in ("lx", "ly", "xm", "ya", "yb", "dw"))
    cm, cl, cr, split_l, split_r = (lay[k] for k in ("cm", "cl", "cr", "split_l", "split_r"))
    rooms = jnp.stack(
        [
            jnp.stack([0.0 * one, 0.0 * one, xm - t / 2, jnp.where(split_l, ya - t / 2, ly)]),
            jnp.stack([0.0 * one, ya + t / 2, xm - t / 2, ly]),
            jnp.stack([xm + t / 2, 0.0 * one, lx, jnp.where(split_r, yb - t / 2, ly)]),
            jnp.stack([xm + t / 2, yb + t / 2, lx, ly]),
        ]
    )
    room_active = jnp.stack([jnp.array(True), split_l, jnp.array(True), split_r])
    bm = cfg.band_margin
    bands = jnp.stack(
        [
            jnp.stack([0.0 * one, cm - dw[0] / 2 - bm, lx, cm + dw[0] / 2 + bm]),
            jnp.stack([cl - dw[1] / 2 - bm, 0.0 * one, cl + dw[1] / 2 + bm, ly]),
            jnp.stack([cr - dw[2] / 2 - bm, 0.0 * one, cr + dw[2] / 2 + bm, ly]),
        ]
    )
    return rooms, room_active, bands


def _furniture_candidates(d: _Pool, cfg: SceneConfig, rooms, room_active, wall_top) -> dict:
    """``max_furniture * furniture_tries`` candidates: template, size, room, pose (against a wall or free)."""
    nc, f32 = cfg.max_furniture * cfg.furniture_tries, jnp.float32
    u, randint = d.u, d.randint
    tpl = jnp.asarray(_TEMPLATES)
    ttype = _choice(u((nc,)), tpl[:, 10])
    row = tpl[ttype]  # [nc, 12]
    kind = row[:, 0].astype(jnp.int32)
    hx = row[:, 1] + (row[:, 2] - row[:, 1]) * u((nc,))
    hy = jnp.where(kind == BOX, row[:, 3] + (row[:, 4] - row[:, 3]) * u((nc,)), hx)
    height = row[:, 5] + (row[:, 6] - row[:, 5]) * u((nc,))
    fz0 = row[:, 7] + (row[:, 8] - row[:, 7]) * u((nc,))
    fz1 = jnp.where(row[:, 5] < 0, wall_top, fz0 + height)
    against = u((nc,)) < row[:, 9]
    probs = room_active.astype(f32)
    room_idx = _choice(u((nc,)), probs)
    rb = rooms[room_idx]  # [nc, 4]
    gap = 0.03
    side = randint(0, 4, (nc,))
    # Against a wall: local x along the wall, back face `gap` from it.
    # Sides: 0 south, 1 east, 2 north, 3 west.
    along = u((nc,))
    wall_yaw = side.astype(f32) * (math.pi / 2)
    span_x = rb[:, 2] - rb[:, 0]
    span_y = rb[:, 3] - rb[:, 1]
    length = jnp.where(side % 2 == 0, span_x, span_y)
    pos = hx + gap + along * jnp.maximum(length - 2 * (hx + gap), 0.0)
    depth = hy + gap
    wx = jnp.select(
        [side == 0, side == 1, side == 2],
        [rb[:, 0] + pos, rb[:, 2] - depth, rb[:, 2] - pos],
        rb[:, 0] + depth,
    )
    wy = jnp.select(
        [side == 0, side == 1, side == 2],
        [rb[:, 1] + depth, rb[:, 1] + pos, rb[:, 3] - depth],
        rb[:, 3] - pos,
    )
    radius = jnp.hypot(hx, hy)
    free_x = rb[:, 0] + radius + 0.2 + u((nc,)) * jnp.maximum(span_x - 2 * (radius + 0.2), 0.0)
    free_y = rb[:, 1] + radius + 0.2 + u((nc,)) * jnp.maximum(span_y - 2 * (radius + 0.2), 0.0)
    free_yaw = jnp.where(u((nc,)) < 0.5, u((nc,)) * math.pi, randint(0, 2, (nc,)) * 0.5 * math.pi)
    fc = jnp.where(against[:, None], jnp.stack([wx, wy], -1), jnp.stack([free_x, free_y], -1))
    fyaw = jnp.where(against, wall_yaw, free_yaw).astype(f32)
    fhalf = jnp.stack([hx, hy], -1)

    return dict(row=row, kind=kind, hx=hx, hy=hy, fz0=fz0, fz1=fz1, rb=rb, fc=fc, fyaw=fyaw, fhalf=fhalf)


def _furniture(d: _Pool, cfg: SceneConfig, rooms, room_active, bands, door_active, wall_top) -> dict:
    """Furniture prism fields [max_furniture]: candidates inside their room and clear of the door bands,
    accepted in order (rejection sampling in a scan) while they do not overlap the ones already placed."""
    nc, nf, f32 = cfg.max_furniture * cfg.furniture_tries, cfg.max_furniture, jnp.float32
    u, unif, randint = d.u, d.unif, d.randint
    cand = _furniture_candidates(d, cfg, rooms, room_active, wall_top)
    row, kind, hx, hy, fz0, fz1, rb, fc, fyaw, fhalf = (
        cand[k] for k in ("row", "kind", "hx", "hy", "fz0", "fz1", "rb", "fc", "fyaw", "fhalf")
    )
    gap = 0.03
    # Validity: corners inside the room, clear of the bands (of active doors).
    ua, va = rect_axes(fyaw)
    sx = jnp.array([1.0, 1.0, -1.0, -1.0], f32)
    sy = jnp.array([1.0, -1.0, 1.0, -1.0], f32)
    corners = (
        fc[:, None, :]
        + (sx[None, :, None] * hx[:, None, None]) * ua[:, None, :]
        + (sy[None, :, None] * hy[:, None, None]) * va[:, None, :]
    )
    inside = jnp.all(
        (corners[..., 0] >= rb[:, None, 0] + gap / 2)
        & (corners[..., 0] <= rb[:, None, 2] - gap / 2)
        & (corners[..., 1] >= rb[:, None, 1] + gap / 2)
        & (corners[..., 1] <= rb[:, None, 3] - gap / 2),
        axis=1,
    )
    band_c = (bands[:, :2] + bands[:, 2:]) / 2
    band_h = (bands[:, 2:] - bands[:, :2]) / 2
    hits_band = (
        rects_overlap(
            fc[:, None], fyaw[:, None], fhalf[:, None], band_c[None], jnp.zeros((1, 3)), band_h[None]
        )
        & door_active[None]
    )
    ok = inside & ~jnp.any(hits_band, axis=1)
    n_target = randint(cfg.min_furniture, cfg.max_furniture + 1)
    g2 = cfg.furniture_gap / 2

    def accept(carry, x):
        acc_c, acc_yaw, acc_half, acc_on, count = carry
        c, yw, hf, valid = x
        clash = rects_overlap(c[None], yw[None], (hf + g2)[None], acc_c, acc_yaw, acc_half + g2) & acc_on
        take = valid & ~jnp.any(clash) & (count < n_target)
        slot = (jnp.arange(nf) == count) & take
        acc_c = jnp.where(slot[:, None], c[None], acc_c)
        acc_yaw = jnp.where(slot, yw, acc_yaw)
        acc_half = jnp.where(slot[:, None], hf[None], acc_half)
        return (acc_c, acc_yaw, acc_half, acc_on | slot, count + take), take

    init = (
        jnp.zeros((nf, 2), f32),
        jnp.zeros((nf,), f32),
        jnp.full((nf, 2), 0.5, f32),
        jnp.zeros((nf,), bool),
        jnp.zeros((), jnp.int32),
    )
    (_, _, _, f_on, _), taken = jax.lax.scan(accept, init, (fc, fyaw, fhalf, ok))
    # The slot of candidate i is the number of candidates taken before it.
    slot_of = jnp.cumsum(taken) - 1
    sel = (
        jnp.zeros((nf,), jnp.int32)
        .at[jnp.where(taken, slot_of, nf)]
        .set(jnp.arange(nc, dtype=jnp.int32), mode="drop")
    )
    f_color = jnp.clip(0.12 + 0.8 * u((nc, 3)), 0.0, 1.0)
    f_pattern = jnp.where(u((nc,)) < row[:, 11], randint(1, 4, (nc,)), PLAIN)
    f_scale = unif(0.08, 0.3, (nc,))
    return dict(
        kind=kind[sel],
        center=fc[sel],
        yaw=fyaw[sel],
        half=fhalf[sel],
        z0=fz0[sel],
        z1=fz1[sel],
        color=f_color[sel],
        pattern=f_pattern[sel],
        scale=f_scale[sel],
        active=f_on,
    )


def _generate(key, cfg: SceneConfig) -> Scene:
    nc = cfg.max_furniture * cfg.furniture_tries
    d = _Pool(key, 256 + 24 * nc)
    u, unif, randint = d.u, d.unif, d.randint
    f32 = jnp.float32
    one = jnp.ones((), f32)
    lay = _layout(d, cfg)
    lx, ly, ceil_h, dw = lay["lx"], lay["ly"], lay["ceil_h"], lay["dw"]
    st = _structure(d, cfg, lay)
    door_c, door_active = st["door_c"], st["door_active"]
    rooms, room_active, bands = _rooms_and_bands(cfg, lay)
    furn = _furniture(d, cfg, rooms, room_active, bands, door_active, ceil_h)

    prisms = Prisms(
        kind=jnp.concatenate([jnp.zeros((NUM_STRUCTURE,), jnp.int32), furn["kind"]]),
        yaw=jnp.concatenate([jnp.zeros((NUM_STRUCTURE,), f32), furn["yaw"]]),
        body=jnp.zeros((cfg.num_prisms,), jnp.int32),
        **{
            k: jnp.concatenate([st[k], furn[k]])
            for k in ("center", "half", "z0", "z1", "color", "pattern", "scale", "active")
        },
    )
    door_normal = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]], f32)

    # --- random transpose (swap x and y): yaw -> pi/2 - yaw keeps every rectangle (it is symmetric)
    swap = u() < 0.5
    sw2 = lambda a: jnp.where(swap, a[..., ::-1], a)
    sw4 = lambda a: jnp.where(swap, a[..., jnp.array([1, 0, 3, 2])], a)
    prisms = prisms.replace(
        center=sw2(prisms.center), yaw=jnp.where(swap, 0.5 * math.pi - prisms.yaw, prisms.yaw)
    )
    # Boxes given as (half-x, half-y) with yaw 0 become yaw pi/2: equivalent to swapping halves at yaw 0.
    is_struct = jnp.arange(cfg.num_prisms) < NUM_STRUCTURE
    prisms = prisms.replace(
        yaw=jnp.where(is_struct, 0.0, prisms.yaw),
        half=jnp.where(is_struct[:, None] & swap, prisms.half[:, ::-1], prisms.half),
    )
    bounds = sw4(jnp.stack([0.0 * one, 0.0 * one, lx, ly]))
    rooms, door_c, door_normal = sw4(rooms), sw2(door_c), sw2(door_normal)

    # --- floor, ceiling
    floor_color = jnp.clip(jnp.array([0.45, 0.35, 0.25]) + 0.35 * (u((3,)) - 0.3), 0.05, 1.0)
    floor_pattern = randint(0, 3)
    floor_scale = unif(0.2, 0.7)
    ceiling_color = 0.8 + 0.15 * u((3,))
    ceiling_height = ceil_h if cfg.ceiling else jnp.asarray(jnp.inf, f32)

    # --- grids
    shape = cfg.grid_shape
    origin = jnp.full((2,), -cfg.grid_pad, f32)
    occ = occupancy_grid(prisms, origin, cfg.resolution, shape, cfg.occ_margin, cfg.obstacle_max_z0, bounds)
    free = ~occ
    ys = (jnp.arange(shape[0], dtype=f32) + 0.5) * cfg.resolution + origin[1]
    xs = (jnp.arange(shape[1], dtype=f32) + 0.5) * cfg.resolution + origin[0]
    px, py = xs[None, :], ys[:, None]
    in_room = (
        (px >= rooms[:, None, None, 0])
        & (px <= rooms[:, None, None, 2])
        & (py >= rooms[:, None, None, 1])
        & (py <= rooms[:, None, None, 3])
        & room_active[:, None, None]
    )
    room_id = jnp.where(jnp.any(in_room, 0), jnp.argmax(in_room, 0), -1).astype(jnp.int32)
    seed_rc = jnp.floor((door_c[0] - origin) / cfg.resolution).astype(jnp.int32)[::-1]
    seed = jnp.zeros(shape, bool).at[seed_rc[0], seed_rc[1]].set(True) & free
    spawn = _flood_fill(seed, free)

    return Scene(
        prisms=prisms,
        floor_color=floor_color.astype(f32),
        floor_pattern=floor_pattern.astype(jnp.int32),
        floor_scale=floor_scale.astype(f32),
        ceiling_color=ceiling_color.astype(f32),
        ceiling_height=jnp.asarray(ceiling_height, f32),
        bounds=bounds,
        rooms=rooms,
        room_active=room_active,
        door_center=door_c,
        door_width=dw,
        door_normal=door_normal,
        door_active=door_active,
        occ=occ,
        spawn=spawn,
        room_id=room_id,
        origin=origin,
        resolution=float(cfg.resolution),
    )


def _flood_fill(seed, free, steps_per_iter: int = 1):
    """Cells of `free` 4-connected to `seed` (bool [H, W]); a while_loop until nothing changes."""

    def grow(r):
        up = jnp.pad(r[1:], ((0, 1), (0, 0)))
        dn = jnp.pad(r[:-1], ((1, 0), (0, 0)))
        lf = jnp.pad(r[:, 1:], ((0, 0), (0, 1)))
        rt = jnp.pad(r[:, :-1], ((0, 0), (1, 0)))
        return (r | up | dn | lf | rt) & free

    def body(state):
        r, _ = state
        new = r
        for _ in range(steps_per_iter):
            new = grow(new)
        return new, jnp.any(new != r)

    out, _ = jax.lax.while_loop(lambda s: s[1], body, (seed, jnp.array(True)))
    return out


_generate_jit = jax.jit(_generate, static_argnums=1)


def generate_scene(key, cfg: SceneConfig | None = None) -> Scene:
    """A procedural apartment from a PRNG key (pure and deterministic per key; vmap over keys).

    Args:
      key: a jax PRNG key (typed or raw uint32 [2]).
      cfg: `SceneConfig` (static); default `SceneConfig()`.
    Returns:
      `Scene` with `cfg.num_prisms` static prisms (body 0) and `cfg.grid_shape` grids.
    """
    cfg = SceneConfig() if cfg is None else cfg
    if not isinstance(cfg, SceneConfig):
        raise ValueError(f"cfg: expected a SceneConfig, got {type(cfg).__name__}")
    return _generate_jit(key, cfg)


def scene_from_prisms(
    prisms: Prisms,
    *,
    ceiling_height=jnp.inf,
    floor_color=(0.5, 0.45, 0.4),
    floor_pattern: int = PLAIN,
    floor_scale: float = 0.5,
    ceiling_color=(0.9, 0.9, 0.9),
    bounds=(-5.0, -5.0, 5.0, 5.0),
    resolution: float = 0.1,
    occ_margin: float = 0.25,
) -> Scene:
    """A `Scene` around hand-made static prisms (tests, demos): one room spanning `bounds`.

    The grid covers `bounds` (xmin, ymin, xmax, ymax) at `resolution`; `spawn` is simply the free cells
    (no connectivity analysis); `ceiling_height` +inf means no ceiling.
    """
    check_prisms("prisms", prisms)
    b = np.asarray(bounds, np.float64)
    shape = (
        math.ceil((b[3] - b[1]) / resolution - 1e-6),
        math.ceil((b[2] - b[0]) / resolution - 1e-6),
    )
    origin = jnp.asarray(b[:2], jnp.float32)
    occ = _occupancy_jit(prisms, origin, resolution, shape, occ_margin, 2.0, jnp.asarray(b, jnp.float32))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Scene(
        prisms=prisms,
        floor_color=f32(floor_color),
        floor_pattern=jnp.asarray(floor_pattern, jnp.int32),
        floor_scale=f32(floor_scale),
        ceiling_color=f32(ceiling_color),
        ceiling_height=f32(ceiling_height),
        bounds=f32(b),
        rooms=jnp.zeros((MAX_ROOMS, 4), jnp.float32).at[0].set(f32(b)),
        room_active=jnp.arange(MAX_ROOMS) == 0,
        door_center=jnp.zeros((MAX_DOORS, 2), jnp.float32),
        door_width=jnp.zeros((MAX_DOORS,), jnp.float32),
        door_normal=jnp.zeros((MAX_DOORS, 2), jnp.float32),
        door_active=jnp.zeros((MAX_DOORS,), bool),
        occ=occ,
        spawn=~occ,
        room_id=jnp.where(occ, -1, 0).astype(jnp.int32),
        origin=origin,
        resolution=float(resolution),
    )
