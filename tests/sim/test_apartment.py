"""Procedural apartments: determinism, static shapes, layout, furniture, occupancy grid, connectivity."""

import collections
import math

import jax
import numpy as np
import pytest

from trackvla_jax.sim import prisms as P
from trackvla_jax.sim import scene as S
from trackvla_jax.sim.apartment import generate_scene

CFG = S.SceneConfig()
KEYS = (0, 1, 2, 3, 4, 5)


def _generate(seed):
    return jax.tree_util.tree_map(np.asarray, generate_scene(jax.random.key(seed), CFG))


@pytest.fixture(scope="module")
def scenes():
    """Six worlds (numpy pytrees); `generate_scene` is jitted once per config for the whole session."""
    return [_generate(seed) for seed in KEYS]


def _cells(sc, xy):
    return np.floor((np.asarray(xy) - sc.origin) / sc.resolution).astype(int)[..., ::-1]


def test_deterministic_per_key_and_static_shapes(scenes):
    again = _generate(KEYS[2])
    for x, y in zip(jax.tree_util.tree_leaves(scenes[2]), jax.tree_util.tree_leaves(again), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(scenes[0].prisms.center, scenes[1].prisms.center)
    for x, y in zip(jax.tree_util.tree_leaves(scenes[0]), jax.tree_util.tree_leaves(scenes[1]), strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype
    assert scenes[0].prisms.num == CFG.num_prisms and scenes[0].occ.shape == CFG.grid_shape
    # vmappable over keys with the same static shapes (traced only, not compiled)
    batched = jax.eval_shape(
        jax.vmap(lambda k: generate_scene(k, CFG)), jax.random.split(jax.random.key(0), 3)
    )
    assert batched.prisms.center.shape == (3, CFG.num_prisms, 2) and batched.occ.shape == (3, *CFG.grid_shape)


def test_layout_statistics(scenes):
    for sc in scenes:
        p = sc.prisms
        lx, ly = sc.bounds[2], sc.bounds[3]
        assert CFG.min_size <= lx <= CFG.max_size and CFG.min_size <= ly <= CFG.max_size
        assert 2 <= sc.room_active.sum() <= 4 and sc.door_active.sum() == sc.room_active.sum() - 1
        assert np.all(p.z1[p.active] > p.z0[p.active])
        assert np.all(p.body == 0)
        assert 25 <= p.active.sum() <= CFG.num_prisms
        assert np.all(np.isfinite(p.center)) and np.all((p.color >= 0) & (p.color <= 1))
        w = sc.door_width[sc.door_active]
        assert np.all((w >= CFG.door_width[0]) & (w <= CFG.door_width[1]))
    allp = [sc.prisms for sc in scenes]
    furn = np.concatenate([p.active[S.NUM_STRUCTURE :] for p in allp])
    kinds = np.concatenate([p.kind[S.NUM_STRUCTURE :] for p in allp])[furn]
    z0 = np.concatenate([p.z0[S.NUM_STRUCTURE :] for p in allp])[furn]
    z1 = np.concatenate([p.z1[S.NUM_STRUCTURE :] for p in allp])[furn]
    assert (kinds == P.CYLINDER).any() and (kinds == P.BOX).any()
    assert (z1 < 0.7).any(), "some furniture lower than the camera (top faces seen)"
    assert (z1 > 1.5).any(), "some tall furniture"
    assert (z0 > 0.7).any(), "some hanging furniture (bottom faces seen)"


def _corners(c, h, yaw):
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    return np.array([c + sx * h[0] * u + sy * h[1] * v for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _separated(a, b):
    """Separating-axis test of two convex polygons given by corner arrays [4, 2]."""
    for poly in (a, b):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            n = np.array([-edge[1], edge[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return True
    return False


def test_furniture_inside_rooms_without_overlap(scenes):
    for sc in scenes:
        p = sc.prisms
        idx = [i for i in range(S.NUM_STRUCTURE, p.num) if p.active[i]]
        hull = {i: _corners(p.center[i], p.half[i], p.yaw[i]) for i in idx}  # discs: their bounding squares
        rooms = sc.rooms[sc.room_active]
        for n, i in enumerate(idx):
            c = hull[i]
            inside = [
                (c[:, 0] >= r[0] - 1e-4).all()
                and (c[:, 0] <= r[2] + 1e-4).all()
                and (c[:, 1] >= r[1] - 1e-4).all()
                and (c[:, 1] <= r[3] + 1e-4).all()
                for r in rooms
            ]
            assert any(inside), f"prism {i} outside every room"
            for j in idx[n + 1 :]:
                assert _separated(c, hull[j]), f"furniture {i} and {j} overlap"


def test_occupancy_marks_walls_and_furniture_and_frees_doors(scenes):
    for sc in scenes:
        p = sc.prisms
        # Every obstacle's footprint (sampled) is occupied.
        for i in np.flatnonzero(p.active & (p.z0 < CFG.obstacle_max_z0)):
            u = np.array([math.cos(p.yaw[i]), math.sin(p.yaw[i])])
            v = np.array([-u[1], u[0]])
            for a in np.linspace(-0.9, 0.9, 7):
                for b in (-0.9, 0.0, 0.9):
                    xy = p.center[i] + a * p.half[i, 0] * u + b * p.half[i, 1] * v
                    if p.kind[i] == P.CYLINDER and a * a + b * b > 1:
                        continue
                    r, c = _cells(sc, xy)
                    if 0 <= r < sc.occ.shape[0] and 0 <= c < sc.occ.shape[1]:
                        assert sc.occ[r, c], f"prism {i} not rasterised at {xy}"
        # Doorways: a line of cells through each active door is free and spawnable.
        for d in np.flatnonzero(sc.door_active):
            for s in np.linspace(-0.5, 0.5, 11):
                r, c = _cells(sc, sc.door_center[d] + s * sc.door_normal[d])
                assert not sc.occ[r, c] and sc.spawn[r, c], f"door {d} blocked"
        # Cells outside the apartment are occupied.
        assert sc.occ[0].all() and sc.occ[:, 0].all() and sc.occ[-1].all() and sc.occ[:, -1].all()


def _bfs(free, seed):
    seen = np.zeros_like(free)
    seen[seed] = True
    queue = collections.deque([seed])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < free.shape[0] and 0 <= cc < free.shape[1] and free[rr, cc] and not seen[rr, cc]:
                seen[rr, cc] = True
                queue.append((rr, cc))
    return seen


def test_apartment_connected_and_spawn_is_the_component(scenes):
    for sc in scenes:
        free = ~sc.occ
        seed = tuple(_cells(sc, sc.door_center[0]))
        reach = _bfs(free, seed)
        np.testing.assert_array_equal(reach, sc.spawn)
        for room in np.flatnonzero(sc.room_active):
            assert (reach & (sc.room_id == room)).sum() > 100, f"room {room} not reachable"
        assert reach.sum() * sc.resolution**2 > 0.3 * sc.bounds[2] * sc.bounds[3]


def test_generate_scene_checks_its_config():
    with pytest.raises(ValueError, match="cfg"):
        generate_scene(jax.random.key(0), "default")
