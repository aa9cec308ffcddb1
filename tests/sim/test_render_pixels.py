"""Per-pixel reference renderer vs MuJoCo ray casting (`mjx.ray` and the C `mj_ray`)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from trackvla_jax.sim import camera as C
from trackvla_jax.sim import mjcf
from trackvla_jax.sim import prisms as P
from trackvla_jax.sim import render_pixels as RP


def test_reference_matches_mujoco_ray_casting(worlds):
    """Reference vs `mjx.ray` (boxes only: mjx.ray does not intersect cylinders) and vs MuJoCo's C
    `mj_ray` (every geom, humans included), on every pixel of 4 views of 16 px."""
    from mujoco import mjx

    sc, hum, pose = worlds[0]
    cfg = C.CameraConfig(num_views=4, image_size=16)
    yaws = float(pose[2]) + C.view_yaws(cfg)
    rays = C.pixel_rays(cfg)
    cy, sy = np.cos(yaws)[:, None, None], np.sin(yaws)[:, None, None]
    d = (
        np.stack(
            [
                cy * rays[..., 0] - sy * rays[..., 1],
                sy * rays[..., 0] + cy * rays[..., 1],
                np.broadcast_to(rays[..., 2], (4, 16, 16)),
            ],
            -1,
        )
        .reshape(-1, 3)
        .astype(np.float64)
    )
    pnt = np.array([float(pose[0]), float(pose[1]), cfg.height])
    sc_np = jax.tree_util.tree_map(np.asarray, sc)

    # (1) mjx.ray on the boxes.
    boxes = sc_np.replace(
        prisms=sc_np.prisms.replace(active=sc_np.prisms.active & (sc_np.prisms.kind == P.BOX))
    )
    xml, geom_prism = mjcf.scene_mjcf(boxes)
    m = mujoco.MjModel.from_xml_string(xml)
    md = mujoco.MjData(m)
    mujoco.mj_forward(m, md)
    mx, dx = mjx.put_model(m), mjx.put_data(m, md)
    dist, gid = jax.jit(jax.vmap(lambda v: mjx.ray(mx, dx, jnp.asarray(pnt, jnp.float32), v)))(jnp.asarray(d))
    gid = np.asarray(gid)
    got = np.where(gid >= 0, geom_prism[np.maximum(gid, 0)], C.NOTHING)
    ref = RP.render_reference_full(jax.tree_util.tree_map(jnp.asarray, boxes), None, pose, cfg)
    np.testing.assert_array_equal(got, np.asarray(ref["index"]).reshape(-1))
    np.testing.assert_allclose(np.asarray(dist), np.asarray(ref["depth"]).reshape(-1), atol=1e-4)

    # (2) C mj_ray on everything, the humans as mocap bodies after the scene's geoms (inactive slots
    # transparent).
    hp = jax.tree_util.tree_map(np.asarray, hum)
    xml, geom_prism = mjcf.scene_mjcf(sc_np, extra_bodies=mjcf.mocap_prisms_xml(hp, "human"))
    m = mujoco.MjModel.from_xml_string(xml)
    md = mujoco.MjData(m)
    mujoco.mj_forward(m, md)
    assert m.nmocap == hp.kind.shape[0]
    table = np.concatenate([geom_prism, sc_np.prisms.num + np.arange(m.nmocap)])
    got, dist = [], []
    for v in d:
        g = np.zeros(1, np.int32)
        t = mujoco.mj_ray(m, md, pnt, v, None, 1, -1, g)
        got.append(table[g[0]] if g[0] >= 0 else C.NOTHING)
        dist.append(t if g[0] >= 0 else cfg.max_depth)
    ref = RP.render_reference_full(sc, hum, pose, cfg)
    np.testing.assert_array_equal(np.array(got), np.asarray(ref["index"]).reshape(-1))
    np.testing.assert_allclose(np.array(dist), np.asarray(ref["depth"]).reshape(-1), atol=1e-4)
