"""MJCF text for MJX-EVT geometry: prisms as MuJoCo geoms, mocap bodies, a whole scene (for MuJoCo/MJX)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import numpy as np

from trackvla_jax.sim.prisms import BOX

__all__ = ["mocap_prisms_xml", "prism_geom_xml", "scene_mjcf"]


def _fmt(x) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(x))


def prism_geom_xml(
    p, i: int, name: str, *, material: str | None = None, extra: str = "", alpha: float = 1.0
) -> str:
    """One `<geom>` element for prism i of numpy-convertible Prisms `p` (box with euler z, or cylinder).

    Position is the prism's centre at mid-height; for use in `<worldbody>` or inside a mocap `<body>`
    placed at the origin. `extra` is appended verbatim as attributes (e.g. ``contype="0"``).
    """
    kind = int(np.asarray(p.kind)[i])
    cx, cy = np.asarray(p.center, np.float64)[i]
    z0, z1 = float(np.asarray(p.z0)[i]), float(np.asarray(p.z1)[i])
    hx, hy = np.asarray(p.half, np.float64)[i]
    r, g, b = np.asarray(p.color, np.float64)[i]
    pos = _fmt([cx, cy, (z0 + z1) / 2])
    mat = f' material="{material}"' if material else ""
    rgba = f'rgba="{r:.4g} {g:.4g} {b:.4g} {alpha:.4g}"'
    if kind == BOX:
        yaw = float(np.asarray(p.yaw)[i])
        return (
            f'<geom name="{name}" type="box" pos="{pos}" size="{_fmt([hx, hy, (z1 - z0) / 2])}" '
            f'euler="0 0 {yaw:.9g}" {rgba}{mat} {extra}/>'
        )
    size = _fmt([hx, (z1 - z0) / 2])
    return f'<geom name="{name}" type="cylinder" pos="{pos}" size="{size}" {rgba}{mat} {extra}/>'


def mocap_prisms_xml(p, prefix: str = "dyn", *, extra: str = "") -> list[str]:
    """One mocap `<body>` per prism slot of `p`, named ``<prefix>_<i>``, holding the prism's geom
    (``<prefix>_<i>_geom``) at the body origin. Every slot gets a body so the model's shapes stay static;
    inactive slots are transparent (alpha 0: ignored by `mj_ray` / `mjx.ray`) and collide with nothing.

    Drive a body with ``mocap_pos = (x, y, (z0 + z1) / 2)`` and ``mocap_quat = (cos(yaw/2), 0, 0,
    sin(yaw/2))``; `extra` is appended to every geom (e.g. ``contype="0" conaffinity="0"``).
    """
    q = jax.tree_util.tree_map(np.asarray, p)
    bodies = []
    for i in range(len(q.kind)):
        zmid = (float(q.z0[i]) + float(q.z1[i])) / 2
        local = q.replace(
            center=np.zeros_like(q.center), yaw=np.zeros_like(q.yaw), z0=q.z0 - zmid, z1=q.z1 - zmid
        )
        on = bool(q.active[i])
        attrs = extra if on else f'contype="0" conaffinity="0" {extra}'
        geom = prism_geom_xml(local, i, f"{prefix}_{i}_geom", extra=attrs, alpha=1.0 if on else 0.0)
        pos = _fmt([q.center[i, 0], q.center[i, 1], zmid])
        euler = f"0 0 {float(q.yaw[i]):.9g}"
        bodies.append(f'<body name="{prefix}_{i}" mocap="true" pos="{pos}" euler="{euler}">{geom}</body>')
    return bodies


def scene_mjcf(
    scene,
    extra_bodies: Sequence[str] = (),
    *,
    extra_assets: Sequence[str] = (),
    extra_sections: Sequence[str] = (),
    timestep: float = 0.1,
    model_name: str = "mjx_evt_scene",
) -> tuple[str, np.ndarray]:
    """MJCF text for one (unbatched) `Scene`, plus the geom -> prism index map.

    Static geoms go to `<worldbody>` in this order: the floor plane (geom 0), the ceiling plane facing
    down (geom 1, only when ceiling_height is finite), then one geom per *active* static prism named
    ``prism_<i>``. `extra_bodies` (XML `<body>` strings: mocap humans, e.g. from `mocap_prisms_xml`, the
    robot) follow in `<worldbody>`,
    `extra_assets` go into `<asset>` and `extra_sections` (e.g. `<actuator>`) after `<worldbody>`. One
    `<material>` is always defined, which `mjx.ray` needs.

    Returns:
      (xml, geom_prism): geom_prism int32 [n_static_geoms] maps geom id -> prism index (-1 floor, -2
      ceiling). MuJoCo numbers the world body's geoms first, so these ids hold whatever bodies follow.
    """
    sc = jax.tree_util.tree_map(np.asarray, scene)
    if np.ndim(sc.prisms.kind) != 1:
        raise ValueError(
            f"scene: expected one unbatched Scene (prisms.kind [G]), got {np.shape(sc.prisms.kind)}"
        )
    p = sc.prisms
    fr, fg, fb = sc.floor_color
    assets = [
        f'<material name="floor_mat" rgba="{fr:.4g} {fg:.4g} {fb:.4g} 1"/>',
        '<material name="static_mat" rgba="1 1 1 1"/>',
        *extra_assets,
    ]
    geoms = ['<geom name="floor" type="plane" size="0 0 1" material="floor_mat"/>']
    geom_prism = [-1]
    ceil = float(sc.ceiling_height)
    if math.isfinite(ceil):
        cr, cg, cb = sc.ceiling_color
        geoms.append(
            f'<geom name="ceiling" type="plane" size="0 0 1" pos="0 0 {ceil:.9g}" '
            'euler="3.14159265358979 0 0" '
            f'rgba="{cr:.4g} {cg:.4g} {cb:.4g} 1" contype="0" conaffinity="0"/>'
        )
        geom_prism.append(-2)
    for i in np.flatnonzero(p.active):
        geoms.append(prism_geom_xml(p, int(i), f"prism_{int(i)}"))
        geom_prism.append(int(i))
    body = "\n    ".join([*geoms, *extra_bodies])
    xml = f"""<mujoco model="{model_name}">
  <compiler angle="radian"/>
  <option timestep="{timestep:.6g}"/>
  <asset>
    {chr(10).join("    " + a for a in assets).strip()}
  </asset>
  <worldbody>
    {body}
  </worldbody>
  {chr(10).join(extra_sections)}
</mujoco>
"""
    return xml, np.asarray(geom_prism, np.int32)
