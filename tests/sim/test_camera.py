"""Camera rigs: config and jitter checks, sampled params, input checks and the blank frame."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from render_worlds import NO_HUMANS, SIZE, empty_scene, rig_params

from trackvla_jax.sim import camera as C
from trackvla_jax.sim import prisms as P
from trackvla_jax.sim import render_columns as RC
from trackvla_jax.sim import render_pixels as RP


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(num_views=0), "num_views"),
        (dict(image_size=8), "image_size"),
        (dict(hfov=3.5), "hfov"),
        (dict(k_nearest=0), "k_nearest"),
        (dict(height=-1.0), "height"),
        (dict(cull_budget=0), "cull_budget"),
    ],
)
def test_config_errors_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        C.CameraConfig(**kwargs)


def test_bad_pose_and_inputs_raise():
    scene = empty_scene()
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    for bad in (jnp.array([0.0, jnp.nan, 0.0]), jnp.array([jnp.inf, 0.0, 0.0])):
        for fn in (RC.render, RP.render_reference):
            with pytest.raises(ValueError, match="cam_pose"):
                fn(scene, None, bad, cfg)
    with pytest.raises(ValueError, match="cam_pose"):
        RC.render(scene, None, jnp.zeros((2, 3)), cfg)
    # under jit the check cannot raise: a blank frame, never NaN
    # (the jitted kernel itself, as reached from inside a user's jit; reuses an earlier compilation)
    nan_pose = jnp.array([0.0, jnp.nan, 0.0])
    out = RC._render_fast_jit(scene, P.concat_prisms(scene.prisms, NO_HUMANS), nan_pose, cfg)
    assert (np.asarray(out["seg"]) == -1).all() and (np.asarray(out["depth"]) == cfg.max_depth).all()
    assert not np.asarray(out["rgb"]).any()
    with pytest.raises(ValueError, match="cfg"):
        RC.render(scene, None, jnp.zeros(3), None)
    with pytest.raises(ValueError, match="prisms_dynamic"):
        RC.render(scene, "humans", jnp.zeros(3), cfg)
    with pytest.raises(ValueError, match="body"):
        RC.render(scene, P.stand_in_human(jnp.zeros(2), body=300), jnp.zeros(3), cfg)


@pytest.mark.parametrize(
    ("params", "name"),
    [
        (rig_params(hfov=0.0), "params.hfov"),
        (rig_params(hfov=math.pi), "params.hfov"),
        (rig_params(hfov=float("nan")), "params.hfov"),
        (rig_params(height=0.0), "params.height"),
        (rig_params(height=float("inf")), "params.height"),
        (rig_params(offset=(float("nan"), 0.0)), "params.offset"),
        (C.CameraParams(jnp.float32(0.7), jnp.float32(1.5), jnp.zeros(3)), "params.offset"),
        (C.CameraParams(jnp.ones(2), jnp.float32(1.5), jnp.zeros(2)), "params.height"),
        ((0.7, 1.5, 0.0, 0.0), "params"),
    ],
)
def test_bad_params_raise(params, name):
    scene = empty_scene()
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    for fn in (RC.render, RP.render_reference):
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            fn(scene, None, jnp.zeros(3), cfg, params)


def test_bad_params_under_jit_render_blank():
    scene = empty_scene()
    cfg = C.CameraConfig(num_views=1, image_size=SIZE)
    prisms = P.concat_prisms(scene.prisms, NO_HUMANS)
    for bad in (rig_params(hfov=4.0), rig_params(height=-0.5), rig_params(offset=(0.0, float("inf")))):
        out = RC._render_fast_jit(scene, prisms, jnp.zeros(3), cfg, bad)
        assert (np.asarray(out["seg"]) == -1).all() and (np.asarray(out["depth"]) == cfg.max_depth).all()
        assert not np.asarray(out["rgb"]).any()


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(height_range=(0.0, 0.8)), "height_range"),
        (dict(height_range=(0.9, 0.6)), "height_range"),
        (dict(height_range=0.7), "height_range"),
        (dict(hfov_range=(1.0, 3.5)), "hfov_range"),
        (dict(hfov_range=(1.0, float("nan"))), "hfov_range"),
        (dict(offset_max=-0.1), "offset_max"),
        (dict(offset_max=float("inf")), "offset_max"),
    ],
)
def test_jitter_errors_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        C.CameraJitter(**kwargs)


def test_sampled_params_lie_in_their_ranges():
    jit = C.CameraJitter(height_range=(0.5, 0.6), hfov_range=(1.2, 1.4), offset_max=0.05)
    p = jax.vmap(lambda k: C.sample_camera_params(k, jit))(jax.random.split(jax.random.key(3), 256))
    v = np.asarray(p.as_vector())
    assert v.shape == (256, 4) and v.dtype == np.float32
    for col, (lo, hi) in enumerate(((0.5, 0.6), (1.2, 1.4), (-0.05, 0.05), (-0.05, 0.05))):
        assert lo <= v[:, col].min() and v[:, col].max() <= hi
        assert v[:, col].max() - v[:, col].min() > 0.8 * (hi - lo)
    back = C.CameraParams.from_vector(v)  # the inverse, batch axes kept
    np.testing.assert_array_equal(np.asarray(back.as_vector()), v)
    assert back.hfov.shape == (256,) and back.offset.shape == (256, 2)
    with pytest.raises(ValueError, match="v: expected"):
        C.CameraParams.from_vector(v[:, :3])
    again = C.sample_camera_params(jax.random.key(3), jit)
    np.testing.assert_array_equal(
        np.asarray(again.as_vector()), np.asarray(C.sample_camera_params(jax.random.key(3), jit).as_vector())
    )
    with pytest.raises(ValueError, match="jitter"):
        C.sample_camera_params(jax.random.key(0), (0.5, 0.6))
