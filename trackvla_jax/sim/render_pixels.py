"""The reference renderer (`render_reference`, `render_reference_full`): one 3-D ray per pixel.

Every pixel's ray is tested against every prism (exact slab test for boxes, quadratic + caps for
cylinders), the floor and the ceiling, in float32 or float64. Pixel conventions, outputs and per-world
`CameraParams` are those of `sim.camera`; the fast renderer `sim.render_columns` is tested against this
one. Memory grows as N * H * W * G: keep it to tests and small batches.
"""

from __future__ import annotations

import dataclasses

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
    pixel_rays,
    pixel_tangents,
    prepare_render_inputs,
)
from trackvla_jax.sim.prisms import BOX, Prisms
from trackvla_jax.sim.scene import Scene
from trackvla_jax.sim.shading import light_direction, shade

__all__ = ["render_reference", "render_reference_full"]


def _reference_rays(cfg: CameraConfig, params, dt):
    """[H, W, 3] unit camera-frame pixel rays: constants from cfg, or computed from params.hfov."""
    if params is None:
        return jnp.asarray(pixel_rays(cfg, np.float64), dt)
    u, v, _ = pixel_tangents(cfg)
    t = jnp.tan(params.hfov / 2)
    one = jnp.ones((len(v), len(u)), dt)
    d = jnp.stack([one, one * (jnp.asarray(u, dt) * t)[None, :], one * (jnp.asarray(v, dt) * t)[:, None]], -1)
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def _world_rays(pose, cfg: CameraConfig, params, dt):
    """(unit world rays [V, H, W, 3], camera centre [3]) of every pixel of every view; `pose` is the
    camera's (x, y, yaw)."""
    cam = _reference_rays(cfg, params, dt)  # [H, W, 3] (forward, left, up)
    yaw = pose[2] + jnp.asarray(np.arange(cfg.num_views) * (2.0 * np.pi / cfg.num_views), dt)  # [V]
    cy, sy = jnp.cos(yaw)[:, None, None], jnp.sin(yaw)[:, None, None]
    d = jnp.stack(
        [
            cy * cam[..., 0] - sy * cam[..., 1],
            sy * cam[..., 0] + cy * cam[..., 1],
            jnp.broadcast_to(cam[..., 2], (cfg.num_views, *cam.shape[:2])),
        ],
        -1,
    )  # [V, H, W, 3]
    origin = jnp.stack([pose[0], pose[1], jnp.asarray(cfg.height if params is None else params.height, dt)])
    return d, origin


def _prism_hits(p: Prisms, origin, d) -> dict:
    """Every ray against every prism, in the prism's local frame [V, H, W, G]: the rays there (``dl``
    [..., 3]), the slab entry distances (``near3`` [..., 3]), the cylinder side entry and the hit distance
    ``t_hit`` (+inf on a miss)."""
    gc, gs = jnp.cos(p.yaw), jnp.sin(p.yaw)
    zmid, hz = (p.z0 + p.z1) / 2, (p.z1 - p.z0) / 2
    rel = jnp.stack([origin[0] - p.center[:, 0], origin[1] - p.center[:, 1], origin[2] - zmid], -1)  # [G, 3]
    o = jnp.stack([gc * rel[:, 0] + gs * rel[:, 1], -gs * rel[:, 0] + gc * rel[:, 1], rel[:, 2]], -1)
    dd = d[..., None, :]
    dl = jnp.stack(
        [
            gc * dd[..., 0] + gs * dd[..., 1],
            -gs * dd[..., 0] + gc * dd[..., 1],
            jnp.broadcast_to(dd[..., 2], (*d.shape[:-1], p.num)),
        ],
        -1,
    )  # [V, H, W, G, 3]
    size = jnp.stack([p.half[:, 0], p.half[:, 1], hz], -1)  # [G, 3]

    safe = jnp.where(jnp.abs(dl) < 1e-12, jnp.where(dl < 0, -1e-12, 1e-12), dl)
    ta, tb = (-size - o) / safe, (size - o) / safe
    near3, far3 = jnp.minimum(ta, tb), jnp.maximum(ta, tb)  # [V, H, W, G, 3]
    box_near = jnp.max(near3, -1)
    box_far = jnp.min(far3, -1)

    a = dl[..., 0] ** 2 + dl[..., 1] ** 2
    b = o[:, 0] * dl[..., 0] + o[:, 1] * dl[..., 1]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - p.half[:, 0] ** 2
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.maximum(a, 1e-12)
    side_near, side_far = (-b - sq) / a_safe, (-b + sq) / a_safe
    side_far = jnp.where(disc >= 0, side_far, -jnp.inf)
    cyl_near = jnp.maximum(side_near, near3[..., 2])
    cyl_far = jnp.minimum(side_far, far3[..., 2])

    is_box = p.kind == BOX
    t_near = jnp.where(is_box, box_near, cyl_near)
    t_far = jnp.where(is_box, box_far, cyl_far)
    hit = p.active & (t_near <= t_far) & (t_far > 0)
    t_hit = jnp.where(hit, jnp.maximum(t_near, 0.0), jnp.inf)
    return dict(dl=dl, near3=near3, side_near=side_near, t_hit=t_hit)


def _first_hits(scene: Scene, hits: dict, origin, d):
    """(index int32 [V, H, W] as in `render_full`, distance t [V, H, W], +inf where nothing is hit): the
    nearest of the prisms, the floor and the ceiling along every ray."""
    t_hit = hits["t_hit"]
    g_best = jnp.argmin(t_hit, axis=-1)  # [V, H, W]
    t_best = jnp.take_along_axis(t_hit, g_best[..., None], -1)[..., 0]
    dz = d[..., 2]
    with np.errstate(divide="ignore"):
        t_floor = jnp.where(dz < 0, -origin[2] / jnp.where(dz < 0, dz, -1.0), jnp.inf)
        t_ceil = jnp.where(dz > 0, (scene.ceiling_height - origin[2]) / jnp.where(dz > 0, dz, 1.0), jnp.inf)
    t_plane = jnp.minimum(t_floor, t_ceil)
    on_prism = t_best <= t_plane
    t_all = jnp.where(on_prism, t_best, t_plane)
    hit_any = jnp.isfinite(t_all)
    index = jnp.where(on_prism & jnp.isfinite(t_best), g_best, jnp.where(t_floor < t_ceil, FLOOR, CEILING))
    index = jnp.where(hit_any, index, NOTHING).astype(jnp.int32)
    return index, t_all


def _surface(p: Prisms, hits: dict, index, t_all, origin, d, cfg: CameraConfig):
    """(normal . light, texture coordinates ta, tb) [V, H, W] of the face every ray hits first."""
    dl, near3, side_near = hits["dl"], hits["near3"], hits["side_near"]
    hit_any = jnp.isfinite(t_all)
    dz = d[..., 2]
    g = jnp.maximum(index, 0)
    pick = lambda arr: jnp.take_along_axis(arr, g[..., None], -1)[..., 0]
    pick3 = lambda arr: jnp.take_along_axis(arr, g[..., None, None], -2)[..., 0, :]
    nearv = pick3(near3)  # [V, H, W, 3]
    tsel = jnp.where(hit_any, t_all, 0.0)
    pw = origin + tsel[..., None] * d  # world hit point
    gyaw, gcen = p.yaw[g], p.center[g]
    cgy, sgy = jnp.cos(gyaw), jnp.sin(gyaw)
    qx, qy = pw[..., 0] - gcen[..., 0], pw[..., 1] - gcen[..., 1]
    lx, ly = cgy * qx + sgy * qy, -sgy * qx + cgy * qy
    g_box = p.kind[g] == BOX
    via = jnp.argmax(nearv, -1)  # slab that gave the entry
    cyl_cap = nearv[..., 2] >= pick(side_near)
    vertical = jnp.where(g_box, via == 2, cyl_cap) | (index < 0)
    rad = jnp.maximum(p.half[g, 0], 1e-6)
    nwx = jnp.where(
        g_box,
        jnp.where(via == 0, cgy * -jnp.sign(pick(dl[..., 0])), -sgy * -jnp.sign(pick(dl[..., 1]))),
        qx / rad,
    )
    nwy = jnp.where(
        g_box,
        jnp.where(via == 0, sgy * -jnp.sign(pick(dl[..., 0])), cgy * -jnp.sign(pick(dl[..., 1]))),
        qy / rad,
    )
    light = light_direction(cfg)
    ndl = jnp.where(vertical, jnp.where(dz < 0, light[2], -light[2]), nwx * light[0] + nwy * light[1])
    tex_side = jnp.where(g_box, jnp.where(via == 0, ly, lx), jnp.where(jnp.abs(lx) >= jnp.abs(ly), ly, lx))
    tex_a = jnp.where(vertical, pw[..., 0], tex_side)
    tex_b = jnp.where(vertical, pw[..., 1], pw[..., 2])
    return ndl, tex_a, tex_b


def _render_reference(scene: Scene, p: Prisms, pose, cfg: CameraConfig, params=None):
    """Outputs (rgb, seg, depth, index) of one world from inputs checked by `prepare_render_inputs`."""
    dt = pose.dtype  # float32, or float64 for precision checks
    robot_pose = pose
    if params is not None:
        pose = camera_origin(pose, params)  # from here on pose[:2] is the camera centre
    d, origin = _world_rays(pose, cfg, params, dt)
    hits = _prism_hits(p, origin, d)
    index, t_all = _first_hits(scene, hits, origin, d)
    hit_any = jnp.isfinite(t_all)
    ndl, tex_a, tex_b = _surface(p, hits, index, t_all, origin, d, cfg)
    g = jnp.maximum(index, 0)
    is_floor, is_ceil = index == FLOOR, index == CEILING
    color = jnp.where(
        is_floor[..., None], scene.floor_color, jnp.where(is_ceil[..., None], scene.ceiling_color, p.color[g])
    )
    color = jnp.where((index == NOTHING)[..., None], jnp.asarray(cfg.fog_color, jnp.float32), color)
    pattern = jnp.where(is_floor, scene.floor_pattern, jnp.where(index >= 0, p.pattern[g], 0))
    scale = jnp.where(is_floor, scene.floor_scale, jnp.where(index >= 0, p.scale[g], 1.0))
    depth = jnp.where(hit_any, t_all, cfg.max_depth)
    rgb = shade(cfg, color, pattern, scale, ndl, tex_a, tex_b, jnp.where(hit_any, t_all, jnp.inf))
    seg = jnp.where(index >= 0, p.body[g], jnp.where(hit_any, 0, -1)).astype(jnp.int32)
    out = {"rgb": rgb, "seg": seg, "depth": depth.astype(dt), "index": index}
    return blank_if_bad(robot_pose, out, cfg, params)


_render_reference_jit = jax.jit(_render_reference, static_argnums=3)


def render_reference_full(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    dtype=jnp.float32,
    *,
    params: CameraParams | None = None,
) -> dict:
    """Brute-force reference; same outputs as `render_columns.render_full`. `dtype=jnp.float64` (inside
    ``jax.enable_x64(True)``) casts every input (params too) to float64 for precision checks (depth then
    float64). `params` as for `render`."""
    scene, p, pose, cfg, params = prepare_render_inputs(scene, prisms_dynamic, cam_pose, cfg, params, dtype)
    # The fast-path knobs do not affect the reference: normalise them so its compilations are shared.
    cfg = dataclasses.replace(cfg, k_nearest=8, cull_budget=None)
    return _render_reference_jit(scene, p, pose, cfg, params)


def render_reference(
    scene: Scene,
    prisms_dynamic: Prisms | None,
    cam_pose,
    cfg: CameraConfig,
    params: CameraParams | None = None,
):
    """Brute-force reference renderer: every pixel's 3-D ray against every prism (exact slab test for
    boxes, quadratic + caps for cylinders), the floor and the ceiling. Same arguments and outputs as
    `render`; memory grows as N * H * W * G, so keep it to tests and small batches."""
    out = render_reference_full(scene, prisms_dynamic, cam_pose, cfg, params=params)
    return out["rgb"], out["seg"], out["depth"]
