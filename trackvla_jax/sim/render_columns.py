"""The fast renderer (`render`, `render_full`): one 2-D ray per image column, exact for vertical prisms.

Pixel conventions, outputs and per-world `CameraParams` are those of `sim.camera`; `sim.render_pixels` is
the per-pixel reference this renderer is tested against.

The 3-D ray of pixel (r, c) is the 2-D ray of column c climbing at a per-row slope, so a prism's hit is a
slope interval at a horizontal distance: exact, not an approximation (docs/design.md, MJX-EVT).

Per world: (0) optionally (`cull_budget`), each view keeps only the prisms whose bounding circle overlaps
its wedge of azimuths, at most `cull_budget` of them, nearest first (exact while the budget suffices);
(1) every prism is intersected with every column's 2-D ray; (2) the `k_nearest` prisms with the smallest
t_in are kept per column (`lax.top_k`); (3) every pixel takes the nearest of those k candidates and of the
floor / ceiling plane.

Failure mode of (2): if more than k prisms' footprints cross one column, the farthest (by t_in) are
dropped. Pixels whose true first hit is a dropped prism show what lies behind it (the floor, the ceiling,
or nothing). Nearer objects are never dropped, so a human in front is always drawn; a wall dropped this
way has k nearer objects in the same column in front of it. At k = 8 this needs e.g. two humans in line
plus furniture in one column (about 7 human parts can share a column). The reference
(`render_pixels.render_reference`) has no limit. Failure mode of (0): when more than `cull_budget` prisms are
in a view's wedge, the farthest (by distance to the bounding circle) are dropped from that view, with the
same consequence.

Exactness: up to float32 rounding at exact silhouette edges, the fast path equals the reference, with one
documented tie rule: the per-pixel depth comparison uses t rounded to 2^(b - 24) relative (b = bits of
the candidate number + 1, i.e. 5 for k = 8: about 2e-6), so two surfaces closer than that along one ray
go to the candidate with the smaller t_in, and a prism wins ties with the floor / ceiling. Depth itself is
recomputed exactly from the winner.

Implementation notes (XLA:CPU): intermediate tables are materialised with an identity dot (see
`_materialize`), the per-pixel winner is one packed float key, and RGB is computed as one packed uint32 per
pixel, because XLA otherwise re-evaluates shared per-column work for every pixel and the pixel pipeline
for every channel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim.camera import (
    CEILING,
    FLOOR,
    NOTHING,
    CameraConfig,
    CameraParams,
    blank_if_bad,
    camera_origin,
    pixel_tangents,
    prepare_render_inputs,
    view_yaws,
)
from trackvla_jax.sim.prisms import BOX, Prisms
from trackvla_jax.sim.scene import Scene
from trackvla_jax.sim.shading import light_direction, pattern_factor

__all__ = ["render", "render_full"]

_BIG = 3.0e38  # stands in for +inf inside materialised tables (0 * inf would be NaN in the identity dot)

# Columns of the per-prism table [G, 17] (`_prism_table`).
(P_COS, P_SIN, P_OLX, P_OLY, P_HX, P_HY, P_Z0, P_Z1, P_BOX, P_R, P_G, P_B, P_PAT, P_SCALE, P_BODY, P_INDEX,
 P_LIVE) = range(17)  # fmt: skip
# Rows of the candidate table [12, V, k, W] (`_candidates`): the slope interval hit, t_in, the heights of the
# top / bottom face above / below the camera, colour, side-face light, pattern scale, side texture
# coordinate, and the packed ids (index + 1024 body + 262144 pattern).
C_LO, C_HI, C_TIN, C_ZDN, C_ZUP, C_R, C_G, C_B, C_LIGHT, C_SCALE, C_TEX, C_IDS = range(12)


def _materialize(x):
    """Identity on the last axis that XLA:CPU does not fuse through: a dot with the identity matrix.

    XLA duplicates cheap elementwise producers into every consumer fusion (and into broadcasts): without
    this, the per-candidate table below, with its gather, divisions and atan2, is recomputed for every
    one of the H rows of a column. `lax.optimization_barrier` is dropped before fusion on CPU and a
    scatter-based copy is slow under vmap. Values must be finite (0 * inf is NaN); the product with
    exact zeros and ones is exact in float32.
    """
    eye = jnp.eye(x.shape[-1], dtype=x.dtype)
    return jnp.matmul(x, eye, precision=jax.lax.Precision.HIGHEST)


def _slab(o_, d_, h_):
    tiny = 1e-12
    d_ = jnp.where(jnp.abs(d_) < tiny, jnp.where(d_ < 0, -tiny, tiny), d_)
    inv = 1.0 / d_
    a, b = (-h_ - o_) * inv, (h_ - o_) * inv
    return jnp.minimum(a, b), jnp.maximum(a, b)


def _footprint_interval(olx, oly, hx, hy, is_box, dlx, dly):
    """Entry/exit distances (t_near, t_far) of unit 2-D rays (local frame) with box / disc footprints."""
    nx, fx = _slab(olx, dlx, hx)
    ny, fy = _slab(oly, dly, hy)
    b = olx * dlx + oly * dly
    disc = b * b - (olx * olx + oly * oly - hx * hx)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    tn = jnp.where(is_box, jnp.maximum(nx, ny), -b - sq)
    tf = jnp.where(is_box, jnp.minimum(fx, fy), jnp.where(disc >= 0, -b + sq, -jnp.inf))
    return tn, tf


def _u32_to_rgb(packed):
    """uint32 [...] holding r | g << 8 | b << 16 -> uint8 [..., 3] (byte order independent)."""
    if np.little_endian:
        return jax.lax.bitcast_convert_type(packed, jnp.uint8)[..., :3]
    return jnp.stack([(packed >> (8 * i)).astype(jnp.uint8) for i in range(3)], -1)


def _ray_tables(cfg: CameraConfig, params):
    """Per-pixel slope, 1 / slope (0 where level), distance factor sqrt(1 + slope^2) [H, W], the
    downward mask [H, W], the camera height, the cos / sin of every column's azimuth offset [V, W] and
    the half field of view. params None: compile-time constants from cfg (float64, rounded once);
    otherwise float32 arrays computed from the (possibly traced) params."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    u, v, tt = pixel_tangents(cfg)
    if params is None:
        hnorm = np.sqrt(1.0 + (u * tt) ** 2)  # [W]
        slope_np = (v[:, None] * tt) / hnorm[None, :]  # [H, W]
        with np.errstate(divide="ignore"):
            inv_np = np.where(slope_np != 0, 1.0 / np.where(slope_np != 0, slope_np, 1.0), 0.0)
        az = view_yaws(cfg)[:, None].astype(np.float64) + np.arctan(u * tt)[None, :]  # [V, W] offsets
        return dict(
            slope=f32(slope_np),
            inv_s=f32(inv_np),
            dist_factor=f32(np.sqrt(1.0 + slope_np**2)),
            down=jnp.asarray(slope_np < 0),
            zc=jnp.float32(cfg.height),
            ca=f32(np.cos(az)),
            sa=f32(np.sin(az)),
            half_fov=cfg.hfov / 2,
        )
    t = jnp.tan(params.hfov / 2)
    ut = f32(u) * t  # [W]
    slope = f32(v)[:, None] * (t / jnp.sqrt(1.0 + ut * ut))[None, :]  # [H, W]
    level = v[:, None] == 0  # exact zero slopes, static (odd sizes only)
    az = f32(view_yaws(cfg))[:, None] + jnp.arctan(ut)[None, :]
    return dict(
        slope=slope,
        inv_s=jnp.where(level, 0.0, 1.0 / jnp.where(level, 1.0, slope)),
        dist_factor=jnp.sqrt(1.0 + slope * slope),
        down=jnp.asarray(np.broadcast_to(v[:, None] < 0, (len(v), len(u)))),
        zc=params.height,
        ca=jnp.cos(az),
        sa=jnp.sin(az),
        half_fov=params.hfov / 2,
    )


# ----------------------------------------------------------------------------------------------------
# Column stage: every prism against the 2-D ray of every column


def _column_directions(pose, tab):
    """(dx, dy) float32 [V, W]: unit world direction of every column's 2-D ray."""
    ca, sa = tab["ca"], tab["sa"]
    cyaw, syaw = jnp.cos(pose[2]), jnp.sin(pose[2])
    dirs = _materialize(jnp.stack([cyaw * ca - syaw * sa, syaw * ca + cyaw * sa], -1))  # [V, W, 2] unit
    return dirs[..., 0], dirs[..., 1]


def _prism_table(p: Prisms, pose):
    """(table float32 [G, 17], columns P_*; live bool [G]): every prism's fields, with the camera centre
    in its local frame (P_OLX, P_OLY); live prisms are active and of positive height."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    c, s = jnp.cos(p.yaw), jnp.sin(p.yaw)
    rx, ry = pose[0] - p.center[:, 0], pose[1] - p.center[:, 1]
    live = p.active & (p.z1 > p.z0)
    cols = [c, s, c * rx + s * ry, -s * rx + c * ry, p.half[:, 0], p.half[:, 1], p.z0, p.z1,
            f32(p.kind == BOX), p.color[:, 0], p.color[:, 1], p.color[:, 2], f32(p.pattern), p.scale,
            f32(p.body), f32(jnp.arange(p.num)), f32(live)]  # fmt: skip
    table = _materialize(jnp.stack(cols, -1))  # [G, 17]
    return table, live


def _view_tables(p: Prisms, pose, table, live, cfg: CameraConfig, half_fov):
    """float32 [V, gv, 17]: the prisms each view tests; every prism (gv = G) unless `cfg.cull_budget`.

    Frustum culling keeps, per view, the `gv` live prisms nearest to the camera whose bounding circle
    overlaps the view's wedge of azimuths (exact: a culled prism cannot meet any column ray); slots left
    over are marked not live.
    """
    nv = cfg.num_views
    gv = p.num if cfg.cull_budget is None else min(cfg.cull_budget, p.num)
    if gv == p.num:
        return jnp.broadcast_to(table, (nv, *table.shape))
    q = p.center - pose[:2]
    dist = jnp.hypot(q[:, 0], q[:, 1])
    rho = jnp.where(p.kind == BOX, jnp.hypot(p.half[:, 0], p.half[:, 1]), p.half[:, 0])
    alpha = jnp.where(dist > rho, jnp.arcsin(jnp.clip(rho / jnp.maximum(dist, 1e-9), 0.0, 1.0)), jnp.pi)
    psi = pose[2] + jnp.asarray(view_yaws(cfg))
    delta = jnp.mod(jnp.arctan2(q[:, 1], q[:, 0])[None, :] - psi[:, None] + jnp.pi, 2 * jnp.pi) - jnp.pi
    vis = live & (jnp.abs(delta) <= half_fov + alpha + 1e-3)  # [V, G]
    score, sel = jax.lax.top_k(-jnp.where(vis, dist - rho, jnp.inf), gv)  # [V, gv]
    vtable = table[sel]  # [V, gv, 17]
    return vtable.at[..., P_LIVE].set(jnp.where(jnp.isfinite(score), vtable[..., P_LIVE], 0.0))


def _nearest_per_column(vtable, dx, dy, k: int):
    """(idx int32 [V, k, W] into each view's table, t_in float32 [V, k, W]): the k prisms each column's
    ray enters first, nearest first (t_in = +inf in slots no prism fills), laid out W minor."""
    col = lambda i: vtable[:, None, :, i]  # [V, 1, gv]
    dlx = col(P_COS) * dx[..., None] + col(P_SIN) * dy[..., None]  # [V, W, gv]
    dly = -col(P_SIN) * dx[..., None] + col(P_COS) * dy[..., None]
    tn, tf = _footprint_interval(col(P_OLX), col(P_OLY), col(P_HX), col(P_HY), col(P_BOX) > 0, dlx, dly)
    t_in = jnp.where((col(P_LIVE) > 0) & (tn <= tf) & (tf > 0), jnp.maximum(tn, 0.0), jnp.inf)
    # Nearest k by t_in. (Dropping prisms behind the first full-height one first would not change this set.)
    neg, idx = jax.lax.top_k(-t_in, k)  # [V, W, k]
    return jnp.swapaxes(idx, 1, 2), -jnp.swapaxes(neg, 1, 2)


def _candidates(vtable, idx_t, tin, dx, dy, zc, cfg: CameraConfig):
    """float32 [12, V, k, W] (rows C_*): each column's k candidates, re-intersected (cheap) for t_out, the
    side-face light and texture coordinate, and the slope interval in which the candidate is hit (empty
    for unfilled slots); materialised by an identity dot."""
    light = light_direction(cfg)
    valid = jnp.isfinite(tin)
    rows = jax.vmap(lambda t, i: t[i])(vtable, idx_t)  # [V, k, W, 17]
    r = lambda i: rows[..., i]
    dxk, dyk = dx[:, None, :], dy[:, None, :]
    cdlx = r(P_COS) * dxk + r(P_SIN) * dyk
    cdly = -r(P_SIN) * dxk + r(P_COS) * dyk
    is_box = r(P_BOX) > 0
    _, tout = _footprint_interval(r(P_OLX), r(P_OLY), r(P_HX), r(P_HY), is_box, cdlx, cdly)
    tin0 = jnp.where(valid, tin, 0.0)
    lx, ly = r(P_OLX) + tin0 * cdlx, r(P_OLY) + tin0 * cdly  # side hit point, local frame
    # Box face: the local axis the hit point is extreme along; discs use the same rule (hx = hy) for
    # their texture coordinate and the radial normal.
    on_x = jnp.abs(lx) * r(P_HY) >= jnp.abs(ly) * r(P_HX)
    rad = jnp.maximum(r(P_HX), 1e-6)
    nlx = jnp.where(is_box, jnp.where(on_x, jnp.sign(lx), 0.0), lx / rad)
    nly = jnp.where(is_box, jnp.where(on_x, 0.0, jnp.sign(ly)), ly / rad)
    nwx = r(P_COS) * nlx - r(P_SIN) * nly
    nwy = r(P_SIN) * nlx + r(P_COS) * nly
    side_light = cfg.ambient + (1.0 - cfg.ambient) * jnp.maximum(nwx * light[0] + nwy * light[1], 0.0)
    tex_a = jnp.where(on_x, ly, lx)
    z0k, z1k = r(P_Z0), r(P_Z1)
    tin_safe = jnp.maximum(tin0, 1e-9)
    # Slope interval [lo, hi] in which the candidate is hit; empty for invalid slots.
    lo = jnp.where(z0k <= zc, (z0k - zc) / tin_safe, (z0k - zc) / jnp.maximum(tout, tin_safe))
    hi = jnp.where(z1k >= zc, (z1k - zc) / tin_safe, (z1k - zc) / jnp.maximum(tout, tin_safe))
    lo = jnp.clip(jnp.where(valid, lo, _BIG), -_BIG, _BIG)
    hi = jnp.clip(jnp.where(valid, hi, -_BIG), -_BIG, _BIG)
    ids = r(P_INDEX) + 1024.0 * r(P_BODY) + 262144.0 * r(P_PAT)  # exact integers < 2^24
    fields = [lo, hi, tin0, z1k - zc, z0k - zc, r(P_R), r(P_G), r(P_B), side_light, r(P_SCALE), tex_a, ids]
    eye = jnp.eye(len(fields), dtype=jnp.float32)
    return jnp.einsum("fg,vkwg->fvkw", eye, jnp.stack(fields, -1), precision=jax.lax.Precision.HIGHEST)


# ----------------------------------------------------------------------------------------------------
# Pixel stage, per pixel [V, H, W]: nearest of the k candidates and the floor / ceiling plane
#
# Each candidate's hit distance t is packed with (candidate number, side-face flag) into the low mantissa
# bits of a positive float, so one elementwise min chain finds the winner (nearer t first, then the lower
# number = the nearer t_in; the plane has the highest number so prisms win its ties). The packed key is
# materialised once and every output decodes it; the exact t is recomputed from the winner's fields, the
# quantised t (relative error < 2^(bits - 24)) only feeds shading.


_as_int = lambda x: jax.lax.bitcast_convert_type(x, jnp.int32)  # the float's bits
_as_float = lambda x: jax.lax.bitcast_convert_type(x, jnp.float32)


def _key_bits(k: int) -> int:
    """How many low mantissa bits the packed key uses: candidate number (0..k, k = the plane) + side flag."""
    return (k + 1).bit_length() + 1


def _pixel_keys(cand, tab, ceil, k: int):
    """(key bits int32 [V, H, W] of every pixel's nearest surface, plane distance t float32 [H, W])."""
    slope, inv_s, down, zc = (tab[f] for f in ("slope", "inv_s", "down", "zc"))
    cj = lambda f, j: cand[f, :, j, None, :]  # [V, 1, W]
    shape = (cand.shape[1], *slope.shape)
    low = (1 << _key_bits(k)) - 1
    pack = lambda t, j, side: _as_float((_as_int(jnp.clip(t, 1e-30, _BIG)) & ~low) | (j << 1) | side)
    t_plane = jnp.where(down, -zc * inv_s, jnp.where(slope > 0, (ceil - zc) * inv_s, _BIG))
    key = jnp.broadcast_to(pack(t_plane, k, 0), shape)
    for j in range(k):
        tface = jnp.where(down, cj(C_ZDN, j), cj(C_ZUP, j)) * inv_s
        tin_j = cj(C_TIN, j)
        inside = (slope >= cj(C_LO, j)) & (slope <= cj(C_HI, j))
        kj = pack(jnp.maximum(tin_j, tface), j, (tin_j >= tface).astype(jnp.int32))
        key = jnp.minimum(key, jnp.where(inside, kj, _BIG))
    return _as_int(_materialize(key)), t_plane


def _pixel_outputs(scene: Scene, cand, kbits, t_plane, tab, dx, dy, pose, cfg: CameraConfig) -> dict:
    """rgb [V, H, W, 3], seg, depth and index [V, H, W] of the winners encoded in `kbits` (`_pixel_keys`)."""
    k = cand.shape[2]
    slope, inv_s, dist_factor, down, zc = (tab[f] for f in ("slope", "inv_s", "dist_factor", "down", "zc"))
    light = light_direction(cfg)
    nbits = _key_bits(k)
    bj = (kbits >> 1) & ((1 << (nbits - 1)) - 1)
    plane = bj == k
    side = (kbits & 1) > 0
    t_quant = _as_float(kbits & ~((1 << nbits) - 1))
    hit = t_quant < 0.5 * _BIG

    def winner(f, plane_value):
        acc = jnp.broadcast_to(jnp.asarray(plane_value, jnp.float32), kbits.shape)
        for j in range(k):
            acc = jnp.where(bj == j, cand[f, :, j, None, :], acc)
        return acc

    fcol, ccol = scene.floor_color, scene.ceiling_color
    tface_b = jnp.where(down, winner(C_ZDN, 0.0), winner(C_ZUP, 0.0)) * inv_s
    best = jnp.where(plane, t_plane, jnp.maximum(winner(C_TIN, 0.0), tface_b))
    depth = jnp.where(hit, best * dist_factor, cfg.max_depth)
    tb_ = jnp.where(hit, t_quant, 0.0)
    cap_light = jnp.where(
        down,
        cfg.ambient + (1.0 - cfg.ambient) * max(light[2], 0.0),
        cfg.ambient + (1.0 - cfg.ambient) * max(-light[2], 0.0),
    )
    lit = jnp.where(side, winner(C_LIGHT, 0.0), cap_light)
    wx = pose[0] + tb_ * dx[:, None, :]
    wy = pose[1] + tb_ * dy[:, None, :]
    ta = jnp.where(side, winner(C_TEX, 0.0), wx)
    tb = jnp.where(side, zc + tb_ * slope, wy)
    ids = winner(C_IDS, 0.0).astype(jnp.int32)
    pattern = jnp.where(plane, jnp.where(down, scene.floor_pattern, 0), ids >> 18)
    scale = winner(C_SCALE, jnp.where(down, scene.floor_scale, 1.0))
    factor = pattern_factor(pattern, scale, ta, tb) * lit
    fog = jnp.where(hit, jnp.exp(-tb_ * dist_factor / cfg.fog_distance), 0.0)
    # Channels packed into one uint32 per pixel, then viewed as bytes: a channel-minor stack would make
    # XLA evaluate the whole pixel pipeline once per channel.
    packed = jnp.zeros(kbits.shape, jnp.uint32)
    for i, f in enumerate((C_R, C_G, C_B)):
        base = winner(f, jnp.where(down, fcol[i], ccol[i]))
        val = base * factor * fog + cfg.fog_color[i] * (1.0 - fog)
        packed = packed | (jnp.round(jnp.clip(val, 0.0, 1.0) * 255.0).astype(jnp.uint32) << (8 * i))
    # Materialise the 24-bit value once (exact in float32): the byte view below is per output byte.
    packed = _materialize(packed.astype(jnp.float32)).astype(jnp.uint32)
    rgb = _u32_to_rgb(packed)
    seg = jnp.where(hit, jnp.where(plane, 0, (ids >> 10) & 255), -1)
    index = jnp.where(hit, jnp.where(plane, jnp.where(down, FLOOR, CEILING), ids & 1023), NOTHING)
    return {"rgb": rgb, "seg": seg, "depth": depth, "index": index}


# ----------------------------------------------------------------------------------------------------
# Entry points


def _render_fast(scene: Scene, p: Prisms, pose, cfg: CameraConfig, params=None):
    """Outputs (rgb, seg, depth, index) of one world from inputs checked by `prepare_render_inputs`."""
    robot_pose = pose
    if params is not None:
        pose = camera_origin(pose, params)  # from here on pose[:2] is the camera centre
    tab = _ray_tables(cfg, params)
    dx, dy = _column_directions(pose, tab)
    table, live = _prism_table(p, pose)
    vtable = _view_tables(p, pose, table, live, cfg, tab["half_fov"])
    idx, tin = _nearest_per_column(vtable, dx, dy, min(cfg.k_nearest, p.num))
    cand = _candidates(vtable, idx, tin, dx, dy, tab["zc"], cfg)
    kbits, t_plane = _pixel_keys(cand, tab, scene.ceiling_height, cand.shape[2])
    out = _pixel_outputs(scene, cand, kbits, t_plane, tab, dx, dy, pose, cfg)
    return blank_if_bad(robot_pose, out, cfg, params)


_render_fast_jit = jax.jit(_render_fast, static_argnums=3)


def render_full(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    params: CameraParams | None = None,
) -> dict:
    """Fast column renderer; dict with rgb, seg, depth and index (see `sim.camera`)."""
    scene, p, pose, cfg, params = prepare_render_inputs(scene, prisms_dynamic, cam_pose, cfg, params)
    return _render_fast_jit(scene, p, pose, cfg, params)


def render(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    params: CameraParams | None = None,
):
    """Render N views of one world from the robot pose (fast column ray casting).

    Args:
      scene: `Scene` (unbatched; vmap this function over worlds).
      prisms_dynamic: `Prisms` [G_dyn] posed this step (humans; never the robot itself), or None. They are
        appended after the static prisms (their indices start at scene.prisms.num).
      cam_pose: float [3] robot (x, y, yaw), metres / radians; must be finite (a ValueError when concrete;
        under jit a non-finite pose renders a blank frame: rgb 0, seg -1, depth max_depth).
      cfg: `CameraConfig` (static).
      params: None (the static rig of `cfg`, camera at the robot's (x, y)), or `CameraParams` of this world
        (arrays, may be traced): its height, hfov and robot-frame offset replace cfg.height / cfg.hfov
        (see `sim.camera`).
    Returns:
      (rgb uint8 [N, H, W, 3], seg int32 [N, H, W], depth float32 [N, H, W]).
    """
    out = render_full(scene, prisms_dynamic, cam_pose, cfg, params)
    return out["rgb"], out["seg"], out["depth"]
