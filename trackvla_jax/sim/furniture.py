"""Furniture of a procedural scene: object templates, candidate poses, rejection sampling (`sim.apartment`).

Candidates are drawn from a small table of object templates (sofas, shelves, low tables under the 0.7 m
camera height, hanging cabinets whose bottom faces are seen from below, plants, pillars, round tables...),
against a wall or free-standing inside a room. A candidate is accepted when it lies inside its room, clear
of the keep-clear *bands* that run through every active doorway across the whole apartment (so every room
stays reachable), and does not overlap the furniture accepted before it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim.layout import UniformPool
from trackvla_jax.sim.prisms import BOX, PLAIN, rect_axes, rects_overlap
from trackvla_jax.sim.scene import SceneConfig

__all__ = ["place_furniture"]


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
        # never in training scenes: its weight is SceneConfig.novel_objects (0 by default)
        [1, 0.17, 0.23, 0.17, 0.23, 1.50, 1.90, 0.00, 0.00, 0.2, 0.0, 0.0],  # mannequin
    ],
    np.float32,
)


_NOVEL = len(_TEMPLATES) - 1  # the template row of the objects training never sees
_NOVEL_COLORS = np.array(
    [[0.80, 0.12, 0.12], [0.12, 0.25, 0.80], [0.12, 0.62, 0.20], [0.92, 0.85, 0.12], [0.95, 0.50, 0.08]],
    np.float32,
)  # clothing-bright red, blue, green, yellow, orange


def _choice(uu, weights):
    """Index drawn with probability proportional to `weights` [K] from uniforms `uu` [...]."""
    cdf = jnp.cumsum(weights) / jnp.sum(weights)
    return jnp.sum(uu[..., None] > cdf[:-1], axis=-1).astype(jnp.int32)


def _furniture_candidates(d: UniformPool, cfg: SceneConfig, rooms, room_active, wall_top) -> dict:
    """``max_furniture * furniture_tries`` candidates: template, size, room, pose (against a wall or free)."""
    nc, f32 = cfg.max_furniture * cfg.furniture_tries, jnp.float32
    u, randint = d.u, d.randint
    tpl = jnp.asarray(_TEMPLATES).at[_NOVEL, 10].set(cfg.novel_objects)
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

    return dict(
        ttype=ttype, row=row, kind=kind, hx=hx, hy=hy, fz0=fz0, fz1=fz1, rb=rb, fc=fc, fyaw=fyaw, fhalf=fhalf
    )


def _inside_and_clear(cand: dict, bands, door_active):
    """bool [nc]: candidates whose corners lie inside their room and that miss the bands of active doors."""
    hx, hy, rb, fc, fyaw, fhalf = (cand[k] for k in ("hx", "hy", "rb", "fc", "fyaw", "fhalf"))
    f32 = jnp.float32
    gap = 0.03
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
    return inside & ~jnp.any(hits_band, axis=1)


def _accept(cfg: SceneConfig, cand: dict, ok, n_target):
    """(slot occupied bool [nf], candidate of each slot int32 [nf]): candidates taken in order (a scan)
    while valid, clear of the ones taken before (by `furniture_gap`) and fewer than `n_target`."""
    nc, nf, f32 = cfg.max_furniture * cfg.furniture_tries, cfg.max_furniture, jnp.float32
    fc, fyaw, fhalf = cand["fc"], cand["fyaw"], cand["fhalf"]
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
    return f_on, sel


def place_furniture(
    d: UniformPool, cfg: SceneConfig, rooms, room_active, bands, door_active, wall_top
) -> dict:
    """Furniture prism fields [max_furniture] (kind, center, yaw, half, z0, z1, color, pattern, scale,
    active): ``max_furniture * furniture_tries`` candidates in rooms [R, 4] (where room_active [R]),
    rejection-sampled against the door bands [D, 4] (where door_active [D]) and each other; ``wall_top``:
    the height of full-height pieces (pillars)."""
    nc = cfg.max_furniture * cfg.furniture_tries
    u, unif, randint = d.u, d.unif, d.randint
    cand = _furniture_candidates(d, cfg, rooms, room_active, wall_top)
    ok = _inside_and_clear(cand, bands, door_active)
    n_target = randint(cfg.min_furniture, cfg.max_furniture + 1)
    f_on, sel = _accept(cfg, cand, ok, n_target)
    row = cand["row"]
    f_color = jnp.clip(0.12 + 0.8 * u((nc, 3)), 0.0, 1.0)
    if cfg.novel_objects > 0:  # a bright colour picked by the colour's own draw: the pool draws stay the same
        pick = jnp.floor((f_color[:, 0] - 0.12) / 0.8 * len(_NOVEL_COLORS)).astype(jnp.int32)
        bright = jnp.asarray(_NOVEL_COLORS)[jnp.clip(pick, 0, len(_NOVEL_COLORS) - 1)]
        f_color = jnp.where((cand["ttype"] == _NOVEL)[:, None], bright, f_color)
    f_pattern = jnp.where(u((nc,)) < row[:, 11], randint(1, 4, (nc,)), PLAIN)
    f_scale = unif(0.08, 0.3, (nc,))
    return dict(
        kind=cand["kind"][sel],
        center=cand["fc"][sel],
        yaw=cand["fyaw"][sel],
        half=cand["fhalf"][sel],
        z0=cand["fz0"][sel],
        z1=cand["fz1"][sel],
        color=f_color[sel],
        pattern=f_pattern[sel],
        scale=f_scale[sel],
        active=f_on,
    )
