"""Apartment layouts: the walls, doorways, lintels and rooms of a procedural scene (`sim.apartment`).

The layout is a fixed *template* whose parameters are random: one main interior wall splits the apartment
in two halves, each half may be split again by a perpendicular wall (2-4 rooms), and every interior wall
has one doorway with a lintel above it. Every draw comes from one `UniformPool` per scene, in a fixed order.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from trackvla_jax.sim.prisms import PLAIN
from trackvla_jax.sim.scene import NUM_STRUCTURE, SceneConfig

__all__ = ["UniformPool", "draw_layout", "rooms_and_bands", "structure_prisms"]


class UniformPool:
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


def _segments(lo, hi, door_c, door_w):
    """Two wall intervals [lo, door_c - w/2] and [door_c + w/2, hi] -> (centres [2], half lengths [2])."""
    a = jnp.stack([lo, door_c + door_w / 2])
    b = jnp.stack([door_c - door_w / 2, hi])
    return (a + b) / 2, jnp.maximum(b - a, 0.0) / 2


def draw_layout(d: UniformPool, cfg: SceneConfig) -> dict:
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


def structure_prisms(d: UniformPool, cfg: SceneConfig, lay: dict) -> dict:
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


def rooms_and_bands(cfg: SceneConfig, lay: dict):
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
