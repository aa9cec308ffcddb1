"""The scene of one MJX-EVT world (`Scene`, `SceneConfig`), built from vertical prisms (`sim.prisms`).

Every object of the world is a *vertical prism*: a 2-D footprint (a rectangle rotated about z, or a
disc) extruded between two heights ``z0 < z1``. Walls and most furniture are boxes, round furniture
and pillars are cylinders, humans are stacks of cylinders; the floor is the plane z = 0 and the ceiling
(optional) the plane z = ``ceiling_height``. Level cameras can then be ray cast one image *column* at a
time (see `sim.render_columns`), and the same prisms rasterise into a planning grid and compile to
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
to the renderer next to `Scene.prisms` (`render_columns.render(scene, prisms_dynamic, pose, cfg)`);
`prisms.occupancy_grid` rasterises any prism set (e.g. humans, for a planner), `mjcf.scene_mjcf`
compiles a scene to MJCF, and `scene_from_prisms` wraps hand-made prisms into a one-room `Scene`.

`sim.apartment.generate_scene(key, SceneConfig)` generates scenes: the walls, doorways and rooms come from
`sim.layout`, the furniture from `sim.furniture`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax._checks import check_positive_int
from trackvla_jax.sim.prisms import PLAIN, Prisms, check_prisms, occupancy_grid

__all__ = [
    "MAX_DOORS",
    "MAX_ROOMS",
    "NUM_LINTELS",
    "NUM_OUTER_WALLS",
    "NUM_STRUCTURE",
    "NUM_WALL_SEGMENTS",
    "Scene",
    "SceneConfig",
    "scene_from_prisms",
]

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


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static parameters of `apartment.generate_scene` (hashable: usable as a static jit argument).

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
    # sampling weight of a furniture template training scenes never have (mannequins: the zero-shot
    # protocol's unseen objects); 0 keeps them out
    novel_objects: float = 0.0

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
        v = self.novel_objects
        if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise ValueError(f"novel_objects: expected a finite sampling weight >= 0, got {v!r}")

    @property
    def num_prisms(self) -> int:
        return NUM_STRUCTURE + self.max_furniture

    @property
    def grid_shape(self) -> tuple[int, int]:
        n = math.ceil((self.max_size + 2 * self.grid_pad) / self.resolution - 1e-6)
        return (n, n)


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
