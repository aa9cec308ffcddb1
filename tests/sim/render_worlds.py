"""Worlds shared by the camera and renderer tests: generated scenes with humans, hand-made scenes, rigs;
and the check that frames of the same states from two compiled programs agree (`same_frames`)."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim import camera as C
from trackvla_jax.sim import prisms as P
from trackvla_jax.sim import scene as S
from trackvla_jax.sim.apartment import generate_scene

SIZE = 32
NUM_HUMANS = 6


def human_set(xys, yaws, heights, hats, start_body=1):
    parts = [
        P.stand_in_human(xy, yaw, body=start_body + i, height=h, hat=hat)
        for i, (xy, yaw, h, hat) in enumerate(zip(xys, yaws, heights, hats, strict=True))
    ]
    parts += [P.empty_prisms(7)] * (NUM_HUMANS - len(parts))
    return P.concat_prisms(*parts)


def world(seed):
    """A generated scene, NUM_HUMANS humans near a robot pose on a spawnable cell, and the pose."""
    sc = generate_scene(jax.random.key(seed), S.SceneConfig())
    rng = np.random.default_rng(seed)
    free = np.argwhere(np.asarray(sc.spawn))
    xy = lambda rc: (rc[::-1] + 0.5) * sc.resolution + np.asarray(sc.origin)
    robot = xy(free[rng.integers(len(free))])
    near = free[np.linalg.norm(np.array([xy(rc) for rc in free]) - robot, axis=1) < 4.0]
    spots = [xy(rc) for rc in near[rng.choice(len(near), NUM_HUMANS, replace=False)]]
    hum = human_set(
        spots,
        rng.uniform(-np.pi, np.pi, NUM_HUMANS),
        rng.uniform(1.5, 1.9, NUM_HUMANS),
        rng.random(NUM_HUMANS) < 0.5,
    )
    facing = math.atan2(spots[0][1] - robot[1], spots[0][0] - robot[0])  # look at the first human
    return sc, hum, jnp.array([robot[0], robot[1], facing], jnp.float32)


STATIC_SLOTS = 12  # hand-made scenes are padded to one static size so the jitted renderers are reused


def empty_scene(extra=None, ceiling=jnp.inf):
    base = (
        P.empty_prisms(STATIC_SLOTS)
        if extra is None
        else P.concat_prisms(extra, P.empty_prisms(STATIC_SLOTS - extra.num))
    )
    return S.scene_from_prisms(base, ceiling_height=ceiling, bounds=(-8.0, -8.0, 8.0, 8.0), resolution=0.25)


NO_HUMANS = human_set([], [], [], [])


def rig_params(height=0.7, hfov=math.pi / 2, offset=(0.0, 0.0)):
    """`CameraParams` of one world from Python numbers (float32)."""
    return C.CameraParams(
        height=jnp.float32(height), hfov=jnp.float32(hfov), offset=jnp.asarray(offset, jnp.float32)
    )


def same_frames(got, want):
    """uint8 frames of the same states rendered by two separately compiled programs: XLA may contract the
    shading's float arithmetic differently in each, which moves a pixel by one level where its value lies
    on a rounding boundary (seen on an AMD EPYC without AVX-512: 6 of 172,032 values). A wrong frame
    differs by far more; everything else in these tests is compared exactly."""
    got, want = np.asarray(got, np.int16), np.asarray(want, np.int16)
    assert got.shape == want.shape, (got.shape, want.shape)
    off = np.abs(got - want)
    assert off.max(initial=0) <= 1 and (off > 0).mean() <= 1e-3, (off.max(initial=0), (off > 0).sum())
