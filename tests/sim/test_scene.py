"""The scene type: hand-made scenes, grid helpers, occupancy margins, config checks."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax.sim import prisms as P
from trackvla_jax.sim import scene as S


def test_occupancy_grid_margin_and_helpers():
    p = P.make_prisms(
        [P.BOX, P.CYLINDER],
        [[0.0, 0.0], [2.0, 0.0]],
        [[0.5, 0.2], [0.3, 0.3]],
        [0, 0],
        [1, 1],
        yaw=[math.pi / 2, 0.0],
    )
    sc = S.scene_from_prisms(p, bounds=(-1.0, -1.0, 3.0, 1.0), resolution=0.05, occ_margin=0.1)
    occ = np.asarray(sc.occ)
    assert occ.shape == (40, 80)
    cell = lambda x, y: tuple(np.asarray(sc.world_to_cell(jnp.array([x, y]))))
    assert occ[cell(0.0, 0.55)] and occ[cell(0.25, 0.0)] and not occ[cell(0.4, 0.0)]  # rotated box
    assert occ[cell(2.35, 0.0)] and not occ[cell(2.45, 0.0)]  # disc radius 0.3 + margin 0.1
    np.testing.assert_allclose(
        np.asarray(sc.cell_to_world(jnp.array(cell(2.0, 0.0)))), [2.025, 0.025], atol=1e-6
    )
    both = P.concat_prisms(p, P.empty_prisms(3))
    assert both.num == 5 and not np.asarray(both.active[2:]).any()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(min_size=5.0), "min_size"),
        (dict(max_rooms=5), "max_rooms"),
        (dict(door_width=(0.3, 1.0)), "door_width"),
        (dict(min_furniture=40, max_furniture=10), "min_furniture"),
        (dict(resolution=0.0), "resolution"),
        (dict(occ_margin=-1.0), "occ_margin"),
    ],
)
def test_config_errors_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        S.SceneConfig(**kwargs)
