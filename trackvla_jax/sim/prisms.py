"""Vertical prisms, the one kind of geometry of MJX-EVT: the pytree, its constructors, footprint geometry.

Every object of the world is a *vertical prism*: a 2-D footprint (a rectangle rotated about z, or a disc)
extruded between two heights ``z0 < z1``. Walls and most furniture are boxes, round furniture and pillars are
cylinders, humans are stacks of cylinders. World frame: metres, z up, yaw counter-clockwise about +z from +x.

`Prisms` (a pytree; G prisms, every field has leading axis G):
  kind    int32 [G]     BOX = 0 (rotated rectangle), CYLINDER = 1 (disc).
  center  float32 [G,2] footprint centre (x, y), metres.
  yaw     float32 [G]   footprint rotation about +z, radians (boxes; ignored by cylinders).
  half    float32 [G,2] box half-extents along its local x / y axes; cylinders use half[0] as radius
                        (half[1] is kept equal to it).
  z0, z1  float32 [G]   bottom and top heights, metres, z0 < z1 for active prisms.
  color   float32 [G,3] base RGB in [0, 1].
  pattern int32 [G]     procedural texture: PLAIN = 0, STRIPES = 1 (vertical on sides), CHECKER = 2,
                        BANDS = 3 (horizontal on sides); top faces use world x/y.
  scale   float32 [G]   texture period, metres (> 0).
  body    int32 [G]     segmentation id in [0, 255]: 0 = static world, 1 = the target human, 2.. = other
                        humans. A robot never passes its own prism to its own cameras.
  active  bool [G]      padding slots are inactive: they are never hit, never rasterised, and let
                        scenes with different object counts share shapes (and vmap).

`occupancy_grid` rasterises any prism set (static geometry for the planner, humans) into a grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax._checks import check_positive_int

__all__ = [
    "BANDS", "BOX", "CHECKER", "CYLINDER", "PLAIN", "STRIPES", "Prisms", "check_prisms", "concat_prisms",
    "empty_prisms", "footprint_contains", "make_prisms", "occupancy_grid", "rect_axes", "rects_overlap",
    "stand_in_human",
]  # fmt: skip

BOX, CYLINDER = 0, 1
PLAIN, STRIPES, CHECKER, BANDS = 0, 1, 2, 3


@struct.dataclass
class Prisms:
    """G vertical prisms (see the module docstring for the meaning and shape of each field)."""

    kind: jax.Array
    center: jax.Array
    yaw: jax.Array
    half: jax.Array
    z0: jax.Array
    z1: jax.Array
    color: jax.Array
    pattern: jax.Array
    scale: jax.Array
    body: jax.Array
    active: jax.Array

    @property
    def num(self) -> int:
        """G, the number of slots (active or not)."""
        return int(np.shape(self.kind)[-1])


# ----------------------------------------------------------------------------------------------------
# Prism helpers


_FIELDS_1D = ("kind", "yaw", "z0", "z1", "pattern", "scale", "body", "active")
_FIELDS_2D = (("center", 2), ("half", 2), ("color", 3))


def make_prisms(
    kind,
    center,
    half,
    z0,
    z1,
    *,
    yaw=None,
    color=None,
    pattern=None,
    scale=None,
    body=None,
    active=None,
) -> Prisms:
    """Build `Prisms` from arrays with a leading axis G, filling defaults and casting dtypes.

    Args:
      kind: int [G] (BOX / CYLINDER); center: [G, 2]; half: [G, 2] (cylinder radius in half[..., 0]; a
      [G] array is taken as radii/half-sizes for both axes); z0, z1: [G] metres.
      yaw: [G] radians (default 0); color: [G, 3] in [0, 1] (default grey); pattern: [G] (default PLAIN);
      scale: [G] texture period in metres (default 0.5); body: [G] (default 0); active: [G] (default True).
    """
    kind = jnp.asarray(kind, jnp.int32)
    g = kind.shape[0]
    half = jnp.asarray(half, jnp.float32)
    if half.ndim == 1:
        half = jnp.stack([half, half], axis=-1)
    half = jnp.where((kind == CYLINDER)[:, None], half[:, :1], half)

    def fill(x, default, dtype, shape=()):
        if x is None:
            return jnp.full((g, *shape), default, dtype)
        return jnp.broadcast_to(jnp.asarray(x, dtype), (g, *shape))

    return Prisms(
        kind=kind,
        center=jnp.asarray(center, jnp.float32).reshape(g, 2),
        yaw=fill(yaw, 0.0, jnp.float32),
        half=half,
        z0=fill(z0, 0.0, jnp.float32),
        z1=fill(z1, 1.0, jnp.float32),
        color=fill(color, 0.6, jnp.float32, (3,)),
        pattern=fill(pattern, PLAIN, jnp.int32),
        scale=fill(scale, 0.5, jnp.float32),
        body=fill(body, 0, jnp.int32),
        active=fill(active, True, jnp.bool_),
    )


def empty_prisms(n: int) -> Prisms:
    """n inactive padding prisms (unit boxes at the origin, never hit or rasterised)."""
    n = check_positive_int("n", n, minimum=0)
    return make_prisms(
        jnp.zeros((n,), jnp.int32),
        jnp.zeros((n, 2)),
        jnp.full((n, 2), 0.5),
        jnp.zeros((n,)),
        jnp.ones((n,)),
        active=jnp.zeros((n,), bool),
    )


def concat_prisms(*parts: Prisms | None) -> Prisms:
    """Concatenate prism sets along their last leading axis (G); `None` parts are skipped."""
    parts = [p for p in parts if p is not None]
    if not parts:
        raise ValueError("concat_prisms: expected at least one Prisms, got none")
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)


def check_prisms(name: str, p) -> int:
    """Raise ValueError unless `p` is a `Prisms` with consistent [G] / [G, k] field shapes; returns G."""
    if not isinstance(p, Prisms):
        raise ValueError(f"{name}: expected a Prisms, got {type(p).__name__}")
    g = np.shape(p.kind)
    if len(g) != 1:
        raise ValueError(f"{name}.kind: expected shape [G], got {g}")
    for f in _FIELDS_1D:
        if np.shape(getattr(p, f)) != g:
            raise ValueError(f"{name}.{f}: expected shape {g} like kind, got {np.shape(getattr(p, f))}")
    for f, k in _FIELDS_2D:
        if np.shape(getattr(p, f)) != (*g, k):
            raise ValueError(f"{name}.{f}: expected shape {(*g, k)}, got {np.shape(getattr(p, f))}")
    return g[0]


def stand_in_human(
    xy,
    yaw=0.0,
    body: int = 1,
    height=1.75,
    shirt=(0.8, 0.15, 0.15),
    pants=(0.15, 0.15, 0.2),
    skin=(0.85, 0.65, 0.5),
    hat=False,
    hat_color=(0.1, 0.1, 0.1),
) -> Prisms:
    """A standing human as 7 vertical cylinders: 2 legs, torso, 2 arms, head, hat (inactive if no hat).

    A minimal appearance model for tests and benchmarks (the walking humans of the benchmark pose their own
    prisms). `xy` [2] metres, `yaw` radians (facing direction), `height` metres (top of the head).
    Returns Prisms [7] with `body` on every part; traceable in every argument except `body`'s dtype.
    """
    xy = jnp.asarray(xy, jnp.float32)
    yaw = jnp.asarray(yaw, jnp.float32)
    h = jnp.asarray(height, jnp.float32)
    side = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])  # unit vector to the human's left
    lat = jnp.array([0.09, -0.09, 0.0, 0.235, -0.235, 0.0, 0.0], jnp.float32)
    center = xy[None, :] + lat[:, None] * side[None, :]
    radius = jnp.array([0.075, 0.075, 0.17, 0.05, 0.05, 0.1, 0.14], jnp.float32)
    z0 = jnp.stack([0.0 * h, 0.0 * h, 0.47 * h, 0.47 * h, 0.47 * h, 0.85 * h, h - 0.02])
    z1 = jnp.stack([0.47 * h, 0.47 * h, 0.82 * h, 0.8 * h, 0.8 * h, h, h + 0.07])
    shirt, pants = jnp.asarray(shirt, jnp.float32), jnp.asarray(pants, jnp.float32)
    skin, hat_color = jnp.asarray(skin, jnp.float32), jnp.asarray(hat_color, jnp.float32)
    color = jnp.stack([pants, pants, shirt, shirt, shirt, skin, hat_color])
    active = jnp.array([True] * 6 + [False]) | (jnp.arange(7) == 6) & jnp.asarray(hat, bool)
    return make_prisms(
        jnp.full((7,), CYLINDER),
        center,
        radius,
        z0,
        z1,
        color=color,
        body=jnp.full((7,), body),
        active=active,
        yaw=jnp.full((7,), yaw),
    )


# ----------------------------------------------------------------------------------------------------
# Footprint geometry


def _to_local(p: Prisms, xy):
    """Points xy [..., 2] in every prism's local frame -> [G, ..., 2]."""
    c, s = jnp.cos(p.yaw), jnp.sin(p.yaw)
    extra = (1,) * (jnp.ndim(xy) - 1)
    d = jnp.asarray(xy, jnp.float32)[None] - p.center.reshape(p.num, *extra, 2)
    c, s = c.reshape(p.num, *extra), s.reshape(p.num, *extra)
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def footprint_contains(p: Prisms, xy, margin=0.0):
    """bool [G, ...]: point xy [..., 2] lies within `margin` metres of prism g's footprint.

    Boxes are inflated as rectangles (half-extents + margin: corners are over-covered by at most
    margin * (sqrt 2 - 1)), discs as discs (radius + margin). Inactive prisms contain nothing.
    """
    loc = _to_local(p, xy)
    extra = (1,) * (loc.ndim - 2)
    half = p.half.reshape(p.num, *extra, 2) + margin
    in_box = jnp.all(jnp.abs(loc) <= half, axis=-1)
    in_cyl = jnp.sum(loc * loc, axis=-1) <= jnp.square(half[..., 0])
    inside = jnp.where(p.kind.reshape(p.num, *extra) == BOX, in_box, in_cyl)
    return inside & p.active.reshape(p.num, *extra)


def occupancy_grid(
    p: Prisms, origin, resolution: float, shape: tuple[int, int], margin=0.0, max_z0=2.0, bounds=None
):
    """Rasterise prisms into bool [Hg, Wg] (row i along y, column j along x; cell centres as in `Scene`).

    A cell is occupied when its centre is within `margin` of an active prism whose bottom z0 < `max_z0`,
    or when `bounds` (xmin, ymin, xmax, ymax) is given and the centre lies outside it. Usable on static
    prisms (the planning grid) and on humans' prisms alike; jittable with static `shape`/`resolution`.
    """
    hg, wg = shape
    ys = (jnp.arange(hg, dtype=jnp.float32) + 0.5) * resolution + origin[1]
    xs = (jnp.arange(wg, dtype=jnp.float32) + 0.5) * resolution + origin[0]
    pts = jnp.stack(jnp.meshgrid(xs, ys, indexing="xy"), axis=-1)  # [Hg, Wg, 2]
    obstacle = p.active & (p.z0 < max_z0)
    occ = jnp.any(footprint_contains(p.replace(active=obstacle), pts, margin), axis=0)
    if bounds is not None:
        b = jnp.asarray(bounds, jnp.float32)
        outside = (pts[..., 0] < b[0]) | (pts[..., 1] < b[1]) | (pts[..., 0] > b[2]) | (pts[..., 1] > b[3])
        occ = occ | outside
    return occ


def rect_axes(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c, s], -1), jnp.stack([-s, c], -1)


def rects_overlap(ca, yawa, ha, cb, yawb, hb):
    """Separating-axis test of rotated rectangles (broadcasting); touching counts as overlap."""
    ua, va = rect_axes(yawa)
    ub, vb = rect_axes(yawb)
    d = cb - ca
    sep = jnp.zeros(jnp.broadcast_shapes(d.shape[:-1], ha.shape[:-1], hb.shape[:-1]), bool)
    for n in (ua, va, ub, vb):
        ra = ha[..., 0] * jnp.abs(jnp.sum(ua * n, -1)) + ha[..., 1] * jnp.abs(jnp.sum(va * n, -1))
        rb = hb[..., 0] * jnp.abs(jnp.sum(ub * n, -1)) + hb[..., 1] * jnp.abs(jnp.sum(vb * n, -1))
        sep = sep | (jnp.abs(jnp.sum(d * n, -1)) > ra + rb)
    return ~sep
