"""Procedural apartments: `generate_scene(key, cfg)`, a pure, jittable JAX function of the key.

vmap it over keys for many worlds; every output has a shape fixed by `SceneConfig`. The walls, doorways
(1.0-1.4 m, each with a lintel) and 2-4 rooms come from `sim.layout`, the furniture from `sim.furniture`;
a random transpose then swaps x and y, and the floor, the ceiling and the planning grids (`Scene.occ`,
`Scene.spawn`, `Scene.room_id`) complete the scene. All randomness comes from one uniform draw of the key
(`layout.UniformPool`: a single threefry call keeps the XLA program, and its compile time, small).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from trackvla_jax.sim.furniture import place_furniture
from trackvla_jax.sim.layout import UniformPool, draw_layout, rooms_and_bands, structure_prisms
from trackvla_jax.sim.prisms import Prisms, occupancy_grid
from trackvla_jax.sim.scene import NUM_STRUCTURE, Scene, SceneConfig

__all__ = ["generate_scene"]


def _transpose(swap, cfg: SceneConfig, prisms: Prisms, bounds, rooms, door_c, door_normal):
    """Swap x and y where ``swap``: yaw -> pi/2 - yaw keeps every rectangle (it is symmetric); the
    structure's boxes, given as (half-x, half-y) at yaw 0, swap their halves instead."""
    sw2 = lambda a: jnp.where(swap, a[..., ::-1], a)
    sw4 = lambda a: jnp.where(swap, a[..., jnp.array([1, 0, 3, 2])], a)
    prisms = prisms.replace(
        center=sw2(prisms.center), yaw=jnp.where(swap, 0.5 * math.pi - prisms.yaw, prisms.yaw)
    )
    is_struct = jnp.arange(cfg.num_prisms) < NUM_STRUCTURE
    prisms = prisms.replace(
        yaw=jnp.where(is_struct, 0.0, prisms.yaw),
        half=jnp.where(is_struct[:, None] & swap, prisms.half[:, ::-1], prisms.half),
    )
    return prisms, sw4(bounds), sw4(rooms), sw2(door_c), sw2(door_normal)


def _grids(cfg: SceneConfig, prisms: Prisms, bounds, rooms, room_active, main_door):
    """(occ, spawn, room_id, origin): the planning grids of `Scene`; spawn is the free component of the
    main door's cell ``main_door`` [2]."""
    f32 = jnp.float32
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
    seed_rc = jnp.floor((main_door - origin) / cfg.resolution).astype(jnp.int32)[::-1]
    seed = jnp.zeros(shape, bool).at[seed_rc[0], seed_rc[1]].set(True) & free
    return occ, _flood_fill(seed, free), room_id, origin


def _generate(key, cfg: SceneConfig) -> Scene:
    nc = cfg.max_furniture * cfg.furniture_tries
    d = UniformPool(key, 256 + 24 * nc)
    u, unif, randint = d.u, d.unif, d.randint
    f32 = jnp.float32
    one = jnp.ones((), f32)
    lay = draw_layout(d, cfg)
    lx, ly, ceil_h, dw = lay["lx"], lay["ly"], lay["ceil_h"], lay["dw"]
    st = structure_prisms(d, cfg, lay)
    door_c, door_active = st["door_c"], st["door_active"]
    rooms, room_active, bands = rooms_and_bands(cfg, lay)
    furn = place_furniture(d, cfg, rooms, room_active, bands, door_active, ceil_h)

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
    bounds = jnp.stack([0.0 * one, 0.0 * one, lx, ly])
    prisms, bounds, rooms, door_c, door_normal = _transpose(
        u() < 0.5, cfg, prisms, bounds, rooms, door_c, door_normal
    )

    # --- floor, ceiling
    floor_color = jnp.clip(jnp.array([0.45, 0.35, 0.25]) + 0.35 * (u((3,)) - 0.3), 0.05, 1.0)
    floor_pattern = randint(0, 3)
    floor_scale = unif(0.2, 0.7)
    ceiling_color = 0.8 + 0.15 * u((3,))
    ceiling_height = ceil_h if cfg.ceiling else jnp.asarray(jnp.inf, f32)

    occ, spawn, room_id, origin = _grids(cfg, prisms, bounds, rooms, room_active, door_c[0])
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
