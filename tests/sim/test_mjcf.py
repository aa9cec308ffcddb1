"""MJCF export of a generated scene: one geom per active prism, names, types and poses."""

import jax
import mujoco
import numpy as np

from trackvla_jax.sim import mjcf
from trackvla_jax.sim import prisms as P
from trackvla_jax.sim.apartment import generate_scene
from trackvla_jax.sim.scene import SceneConfig


def test_scene_mjcf_compiles_with_geom_map():
    sc = jax.tree_util.tree_map(np.asarray, generate_scene(jax.random.key(0), SceneConfig()))
    extra = '<body name="robot" pos="1 1 0.3"><freejoint/><geom type="box" size="0.2 0.2 0.1"/></body>'
    xml, geom_prism = mjcf.scene_mjcf(sc, extra_bodies=[extra])
    assert "<material" in xml
    m = mujoco.MjModel.from_xml_string(xml)
    n_static = len(geom_prism)
    assert m.ngeom == n_static + 1 and m.nbody == 2
    assert n_static == 2 + sc.prisms.active.sum()  # floor, ceiling, active prisms
    for g in range(2, n_static):
        i = geom_prism[g]
        assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) == f"prism_{i}"
        want = mujoco.mjtGeom.mjGEOM_BOX if sc.prisms.kind[i] == P.BOX else mujoco.mjtGeom.mjGEOM_CYLINDER
        assert m.geom_type[g] == want
        np.testing.assert_allclose(m.geom_pos[g][:2], sc.prisms.center[i], atol=1e-5)
        np.testing.assert_allclose(m.geom_pos[g][2], (sc.prisms.z0[i] + sc.prisms.z1[i]) / 2, atol=1e-5)
