"""Fast column renderer: vs the per-pixel reference, conventions, edge cases, traced camera rigs."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from render_worlds import NO_HUMANS, SIZE, STATIC_SLOTS, empty_scene, human_set, rig_params

from trackvla_jax.sim import camera as C
from trackvla_jax.sim import prisms as P
from trackvla_jax.sim import render_columns as RC
from trackvla_jax.sim import render_pixels as RP


@pytest.mark.parametrize("num_views", [1, 4])
def test_fast_path_matches_reference(worlds, num_views):
    """Identical prism ids on > 99.9% of pixels (in practice all) and depth within 1e-4 m (+ 1e-5 relative,
    for grazing hits on far walls, where float32 positions limit any implementation) of the float64
    reference, which the float32 reference also meets."""
    cfg = C.CameraConfig(num_views=num_views, image_size=SIZE)
    agree_index = agree_seg = total = human_px = 0
    for sc, hum, pose in worlds:
        for dyaw in (0.0, 2.1):  # several poses per world
            p = pose.at[2].add(dyaw)
            fast = RC.render_full(sc, hum, p, cfg)
            ref = RP.render_reference_full(sc, hum, p, cfg)
            if num_views == 4:
                with jax.enable_x64(True):
                    ref64 = jax.tree_util.tree_map(
                        np.asarray, RP.render_reference_full(sc, hum, p, cfg, jnp.float64)
                    )
            else:
                ref64 = jax.tree_util.tree_map(np.asarray, ref)
            fi, ri = np.asarray(fast["index"]), np.asarray(ref["index"])
            same = (fi == ri) & (ri == ref64["index"])
            agree_index += (fi == ri).sum()
            agree_seg += (np.asarray(fast["seg"]) == np.asarray(ref["seg"])).sum()
            total += fi.size
            for out in (fast, ref):
                np.testing.assert_allclose(
                    np.asarray(out["depth"])[same], ref64["depth"][same], atol=1e-4, rtol=1e-5
                )
            drgb = np.abs(np.asarray(fast["rgb"], int) - np.asarray(ref["rgb"], int))[same]
            assert drgb.max() <= 2 and (drgb > 0).mean() < 0.01
            human_px += (np.asarray(fast["seg"]) >= 1).sum()
    assert human_px > 100, "humans should be in view"
    assert agree_index / total > 0.999, (agree_index, total)
    assert agree_seg / total > 0.999, (agree_seg, total)


def _target_columns(seg, view):
    _, xs = np.nonzero(np.asarray(seg[view]) == 1)
    return xs


@pytest.mark.parametrize(
    ("num_views", "bearing", "view"),
    [
        (1, 0.4, 0),
        (1, -0.15, 0),
        (4, 0.3, 0),
        (4, math.pi / 2 + 0.2, 1),
        (4, math.pi - 0.3, 2),
        (4, -math.pi / 2 - 0.25, 3),
    ],
)
def test_target_appears_at_its_bearing(num_views, bearing, view):
    cfg = C.CameraConfig(num_views=num_views, image_size=SIZE)
    robot_yaw, dist = 0.7, 2.2
    a = robot_yaw + bearing
    hum = human_set([np.array([1.0 + dist * math.cos(a), -2.0 + dist * math.sin(a)])], [0.3], [1.75], [False])
    _, seg, _ = RC.render(empty_scene(), hum, jnp.array([1.0, -2.0, robot_yaw]), cfg)
    seg = np.asarray(seg)
    xs = _target_columns(seg, view)
    assert len(xs) > 15
    u = math.tan(bearing - view * 2 * math.pi / num_views) / math.tan(cfg.hfov / 2)
    expected = (1 - u) / 2 * SIZE - 0.5
    assert abs(xs.mean() - expected) < 1.0, (xs.mean(), expected)
    others = [v for v in range(num_views) if v != view]
    assert all((seg[v] == 1).sum() == 0 for v in others)


def test_pixel_count_scales_with_resolution():
    """Six targets at different bearings and distances (summed, to average out aliasing)."""
    spots = [
        np.array([d * math.cos(b), d * math.sin(b)])
        for d, b in ((1.6, 0.0), (2.0, 0.35), (2.4, -0.3), (1.8, 0.6), (2.8, -0.6), (2.2, 0.15))
    ]
    hum = P.concat_prisms(*[P.stand_in_human(xy, 0.4 * i, body=1) for i, xy in enumerate(spots)])
    counts = {}
    for size in (SIZE, 2 * SIZE):
        _, seg, _ = RC.render(empty_scene(), hum, jnp.zeros(3), C.CameraConfig(num_views=1, image_size=size))
        counts[size] = int((np.asarray(seg) == 1).sum())
    assert counts[SIZE] > 150
    assert 3.7 < counts[2 * SIZE] / counts[SIZE] < 4.3, counts


def test_human_behind_wall_is_invisible():
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    wall = P.make_prisms([P.BOX], [[1.5, 0.0]], [[0.06, 1.5]], [0.0], [2.6])
    hum = human_set([np.array([2.5, 0.2])], [0.0], [1.75], [False])
    for scene in (empty_scene(wall), empty_scene(wall, ceiling=2.6)):
        for fn in (RC.render, RP.render_reference):
            _, seg, _ = fn(scene, hum, jnp.array([0.0, 0.0, 0.1]), cfg)
            assert (np.asarray(seg) == 1).sum() == 0
    _, seg, _ = RC.render(
        empty_scene(wall.replace(active=jnp.array([False]))), hum, jnp.array([0.0, 0.0, 0.1]), cfg
    )
    assert (np.asarray(seg) == 1).sum() > 15


def test_sky_without_ceiling_and_top_and_bottom_faces():
    """No ceiling: rows above every object see nothing (seg -1, depth max_depth) in both paths; a low table
    shows its top face and a hanging cabinet its bottom face."""
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    props = P.make_prisms(
        [P.BOX, P.BOX],
        [[2.0, 0.5], [2.0, -0.6]],
        [[0.4, 0.3], [0.4, 0.2]],
        [0.0, 1.2],
        [0.45, 1.6],
        yaw=[0.3, -0.2],
    )
    scene = empty_scene(props)
    hum = human_set([np.array([3.5, 0.0])], [0.0], [1.7], [True])
    fast = RC.render_full(scene, hum, jnp.zeros(3), cfg)
    ref = RP.render_reference_full(scene, hum, jnp.zeros(3), cfg)
    np.testing.assert_array_equal(np.asarray(fast["index"]), np.asarray(ref["index"]))
    np.testing.assert_allclose(np.asarray(fast["depth"]), np.asarray(ref["depth"]), atol=1e-4)
    seg = np.asarray(fast["seg"])
    assert (seg[0, 0] == -1).all() and (np.asarray(fast["depth"])[seg == -1] == cfg.max_depth).all()
    idx = np.asarray(fast["index"])[0]
    assert (idx[SIZE // 2 :] == C.FLOOR).any() and (idx == 0).any() and (idx == 1).any()
    # top face of the table (below the camera) and bottom face of the cabinet (above it) are drawn
    depth = np.asarray(fast["depth"])[0]
    rows_table = np.nonzero((idx == 0).any(axis=1))[0]
    rows_cab = np.nonzero((idx == 1).any(axis=1))[0]
    assert rows_table.min() > SIZE // 2 and rows_cab.max() < SIZE // 2
    assert np.ptp(depth[idx == 0]) > 0.1 and np.ptp(depth[idx == 1]) > 0.1


def test_k_nearest_overflow_drops_only_far_prisms():
    """12 posts in a line along the view axis, each taller than the previous (so all are visible in
    the reference): with k = 4 only the 4 nearest survive; everything else shows what lies behind."""
    n = STATIC_SLOTS
    xs = 1.0 + 0.5 * np.arange(n)
    posts = P.make_prisms(
        [P.CYLINDER] * n,
        np.stack([xs, np.zeros(n)], -1),
        np.full(n, 0.12),
        np.zeros(n),
        0.2 + 0.15 * np.arange(n),
    )
    scene = empty_scene(posts, ceiling=3.0)
    cfg = C.CameraConfig(num_views=1, image_size=SIZE, k_nearest=4)
    fast = RC.render_full(scene, NO_HUMANS, jnp.zeros(3), cfg)
    ref = RP.render_reference_full(scene, NO_HUMANS, jnp.zeros(3), cfg)
    fi, ri = np.asarray(fast["index"]), np.asarray(ref["index"])
    fd, rd = np.asarray(fast["depth"]), np.asarray(ref["depth"])
    assert set(np.unique(ri[ri >= 0])) > set(range(4)), "reference sees more than k posts"
    assert set(np.unique(fi[fi >= 0])) <= set(range(4)), "fast path keeps only the 4 nearest"
    bad = fi != ri
    assert bad.any() and (ri[bad] >= 4).all(), "only pixels of dropped (far) prisms differ"
    assert (fd[bad] >= rd[bad] - 1e-4).all() and np.isfinite(fd).all()
    good = ~bad
    np.testing.assert_allclose(fd[good], rd[good], atol=1e-4)


def test_jit_vmap_over_worlds_and_frustum_culling(worlds):
    """jit(vmap(render)) over worlds, with per-view culling on (a budget that suffices here): identical
    to rendering each world alone without culling."""
    cfg = C.CameraConfig(num_views=4, image_size=SIZE)
    culled = C.CameraConfig(num_views=4, image_size=SIZE, cull_budget=48)
    scenes = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[w[0] for w in worlds[:2]])
    hums = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[w[1] for w in worlds[:2]])
    poses = jnp.stack([w[2] for w in worlds[:2]])
    rgb, seg, depth = jax.jit(jax.vmap(lambda s, h, p: RC.render(s, h, p, culled)))(scenes, hums, poses)
    assert rgb.shape == (2, 4, SIZE, SIZE, 3) and rgb.dtype == jnp.uint8
    assert seg.shape == (2, 4, SIZE, SIZE) and seg.dtype == jnp.int32 and depth.dtype == jnp.float32
    for b in range(2):
        one = RC.render(*worlds[b], cfg)
        for x, y in zip(one, (rgb[b], seg[b], depth[b]), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


JITTER = C.CameraJitter()


@pytest.mark.parametrize("num_views", [1, 4])
def test_traced_params_fast_path_matches_reference(worlds, num_views):
    """Random rigs (height, hfov, offset) on two generated worlds: the fast path gives the reference's
    segmentation on every pixel and its depth wherever both hit the same prism (1e-3 m: the offset camera
    centre is not on the float32 grid of the pose, so grazing silhouette hits move slightly), with and
    without per-view culling (whose wedge must follow the traced hfov)."""
    cfg = C.CameraConfig(num_views=num_views, image_size=SIZE)
    culled = C.CameraConfig(num_views=num_views, image_size=SIZE, cull_budget=48)
    human_px = 0
    for w, (sc, hum, pose) in enumerate(worlds[:2]):
        for i in range(2):
            params = C.sample_camera_params(jax.random.key(10 * w + i), JITTER)
            fast = RC.render_full(sc, hum, pose, cfg, params)
            ref = RP.render_reference_full(sc, hum, pose, cfg, params=params)
            np.testing.assert_array_equal(np.asarray(fast["seg"]), np.asarray(ref["seg"]))
            fi, ri = np.asarray(fast["index"]), np.asarray(ref["index"])
            assert (fi == ri).mean() > 0.999
            same = fi == ri
            np.testing.assert_allclose(
                np.asarray(fast["depth"])[same], np.asarray(ref["depth"])[same], atol=1e-3
            )
            drgb = np.abs(np.asarray(fast["rgb"], int) - np.asarray(ref["rgb"], int))[same]
            assert drgb.max() <= 2 and (drgb > 0).mean() < 0.01
            cull = RC.render_full(sc, hum, pose, culled, params)
            for key in fast:
                np.testing.assert_array_equal(np.asarray(cull[key]), np.asarray(fast[key]))
            human_px += (np.asarray(fast["seg"]) >= 1).sum()
    assert human_px > 100, "humans should be in view"


def test_default_params_reproduce_the_static_rig(worlds):
    """params = the rig of cfg gives the params=None images (up to float32 rounding of the per-pixel
    tables: same prisms, depth to 2e-4 m, colours within one level), in both renderers.

    The depth bound is float32 rounding, not the rig: the column renderer differs by up to 3.8e-5 m with
    XLA's MLIR CPU fusion emitters and 1.65e-4 m (at 3.5 m, 4.7e-5 relative) with the classic ones that
    tests/conftest.py selects; a wrong rig moves prisms (seg, index) and depth by centimetres."""
    sc, hum, pose = worlds[0]
    cfg = C.CameraConfig(num_views=4, image_size=SIZE)
    params = C.CameraParams.from_config(cfg)
    np.testing.assert_allclose(np.asarray(params.as_vector()), [0.7, math.pi / 2, 0.0, 0.0], rtol=1e-7)
    pairs = [
        (RC.render_full(sc, hum, pose, cfg), RC.render_full(sc, hum, pose, cfg, params)),
        (
            RP.render_reference_full(sc, hum, pose, cfg),
            RP.render_reference_full(sc, hum, pose, cfg, params=params),
        ),
    ]
    for static, traced in pairs:
        for key in ("seg", "index"):
            np.testing.assert_array_equal(np.asarray(traced[key]), np.asarray(static[key]))
        np.testing.assert_allclose(
            np.asarray(traced["depth"]), np.asarray(static["depth"]), atol=2e-4, rtol=1e-5
        )
        assert np.abs(np.asarray(traced["rgb"], int) - np.asarray(static["rgb"], int)).max() <= 1


def test_wider_fov_shrinks_the_target_by_the_tangent_ratio():
    """A pinhole image scales by T_narrow / T_wide about its centre when only the fov changes, so target
    areas scale by (T_narrow / T_wide)^2 (= 2.88 for 105 vs 75 degrees); summed over six targets near the
    optical axis to average out aliasing."""
    spots = [
        np.array([d * math.cos(b), d * math.sin(b)])
        for d, b in ((1.8, 0.0), (2.2, 0.25), (2.6, -0.2), (2.0, 0.35), (3.0, -0.3), (2.4, 0.1))
    ]
    hum = P.concat_prisms(*[P.stand_in_human(xy, 0.4 * i, body=1) for i, xy in enumerate(spots)])
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    counts = {}
    for deg in (75.0, 105.0):
        _, seg, _ = RC.render(empty_scene(), hum, jnp.zeros(3), cfg, rig_params(hfov=math.radians(deg)))
        counts[deg] = int((np.asarray(seg) == 1).sum())
    want = (math.tan(math.radians(52.5)) / math.tan(math.radians(37.5))) ** 2
    assert counts[105.0] > 50
    assert abs(counts[75.0] / counts[105.0] / want - 1.0) < 0.15, (counts, want)


def test_offset_and_height_move_the_camera():
    """Robot at (1, -2) facing yaw 0.7, a wall 3 m ahead perpendicular to its heading: moving the camera
    0.25 m forward (robot frame) scales every wall depth by (D - 0.25) / D; 0.3 m to the left leaves them
    unchanged and moves a person 2 m straight ahead by 0.15 tangent units (2.4 columns) to the right; on
    an empty floor, depth scales with the camera height."""
    yaw, dist = 0.7, 3.0
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    robot = np.array([1.0, -2.0])
    wall = P.make_prisms([P.BOX], [robot + (dist + 0.06) * fwd], [[0.06, 4.0]], [0.0], [3.0], yaw=[yaw])
    scene = empty_scene(wall, ceiling=3.0)
    pose = jnp.array([robot[0], robot[1], yaw], jnp.float32)
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    full = lambda sc, hum, params: RC.render_full(sc, hum, pose, cfg, params)
    base = full(scene, NO_HUMANS, rig_params())
    for offset, factor in (((0.25, 0.0), (dist - 0.25) / dist), ((0.0, 0.3), 1.0)):
        out = full(scene, NO_HUMANS, rig_params(offset=offset))
        on_wall = (np.asarray(out["index"]) == 0) & (np.asarray(base["index"]) == 0)
        assert on_wall.mean() > 0.3
        np.testing.assert_allclose(
            np.asarray(out["depth"])[on_wall], factor * np.asarray(base["depth"])[on_wall], rtol=2e-5
        )
    hum = human_set([robot + 2.0 * fwd], [0.0], [1.75], [False])
    cols = [
        _target_columns(full(scene, hum, rig_params(offset=o))["seg"], 0).mean() for o in ((0, 0), (0, 0.3))
    ]
    assert abs(cols[0] - (SIZE - 1) / 2) < 1.0
    assert abs(cols[1] - cols[0] - 0.15 / 2 * SIZE) < 0.75, cols
    floor = empty_scene()
    lo, hi = full(floor, NO_HUMANS, rig_params(height=0.5)), full(floor, NO_HUMANS, rig_params(height=0.8))
    is_floor = np.asarray(lo["index"]) == C.FLOOR
    np.testing.assert_array_equal(is_floor, np.asarray(hi["index"]) == C.FLOOR)
    assert is_floor[0, SIZE // 2 :].all() and not is_floor[0, : SIZE // 2].any()
    np.testing.assert_allclose(
        np.asarray(hi["depth"])[is_floor], 1.6 * np.asarray(lo["depth"])[is_floor], rtol=1e-5
    )


def test_vmap_over_worlds_with_different_rigs(worlds):
    """jit(vmap(render)) over worlds, each with its own params (and culling on): the images and
    segmentation of rendering each world alone with its params, depth to float32 rounding (batched
    transcendentals may round differently); the rigs really differ in the output."""
    cfg = C.CameraConfig(num_views=4, image_size=SIZE, cull_budget=48)
    stack = lambda xs: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *xs)
    params = [
        rig_params(0.6, math.radians(80.0), (0.05, -0.08)),
        rig_params(0.85, math.radians(104.0), (-0.1, 0.1)),
    ]
    batch = jax.jit(jax.vmap(lambda s, h, p, q: RC.render(s, h, p, cfg, q)))(
        stack([w[0] for w in worlds[:2]]),
        stack([w[1] for w in worlds[:2]]),
        jnp.stack([w[2] for w in worlds[:2]]),
        stack(params),
    )
    for b in range(2):
        one = RC.render(*worlds[b], cfg, params[b])
        np.testing.assert_array_equal(np.asarray(one[0]), np.asarray(batch[0][b]))
        np.testing.assert_array_equal(np.asarray(one[1]), np.asarray(batch[1][b]))
        np.testing.assert_allclose(np.asarray(one[2]), np.asarray(batch[2][b]), rtol=1e-6)
        swapped = RC.render(*worlds[b], cfg, params[1 - b])
        assert not np.array_equal(np.asarray(swapped[1]), np.asarray(one[1]))
