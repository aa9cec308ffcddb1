"""The image servos' law (`sim.policies.box_servo`, the IBVS row on the ground-truth target mask)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax.sim import policies
from trackvla_jax.sim.env import EnvConfig, make_env

SIZE = 40


@functools.cache
def _state():
    env = make_env(EnvConfig(image_size=16))
    return jax.jit(env.reset)(jax.random.PRNGKey(0))


def _seg(views, view, cols, rows):
    """seg int32 [views, SIZE, SIZE]: the target (1) on ``rows`` x ``cols`` of ``view``, 0 elsewhere."""
    seg = np.zeros((views, SIZE, SIZE), np.int32)
    seg[view, rows[0] : rows[1], cols[0] : cols[1]] = 1
    return jnp.asarray(seg)


def _act(seg, carry=None, **gains):
    pol = policies.box_servo(**gains)
    state = _state()
    state = state.replace(info={**state.info, "seg": seg})
    carry = pol.init(state) if carry is None else carry
    return jax.jit(pol.act)(carry, state, jax.random.PRNGKey(1))


def test_a_centred_target_at_two_metres_needs_no_command():
    h = round(0.425 * SIZE)  # the apparent height of a person at 2 m
    (bearing, unseen), cmd = _act(_seg(1, 0, (17, 23), (10, 10 + h)), hold_height=0.425)
    np.testing.assert_allclose(np.asarray(cmd), 0.0, atol=0.03)
    assert int(unseen) == 0 and abs(float(bearing)) < 1e-6


@pytest.mark.parametrize("cols, sign", [((2, 8), 1.0), ((32, 38), -1.0)], ids=["left", "right"])
def test_it_turns_towards_the_target_and_closes_the_distance(cols, sign):
    _, far = _act(_seg(1, 0, cols, (15, 23)))  # small: far away
    (bearing, _), near = _act(_seg(1, 0, cols, (0, 36)))  # tall: too close
    u = 1.0 - (np.mean(np.arange(*cols)) + 0.5) * 2.0 / SIZE  # the mean column, as the image plane's x
    np.testing.assert_allclose(float(bearing), math.atan(u), atol=1e-5)  # 90 deg camera: tan(hfov/2) = 1
    assert np.sign(float(far[2])) == sign and np.sign(float(near[2])) == sign
    assert float(far[0]) > 0.5 and float(near[0]) < -0.5 and float(far[1]) == 0.0


def test_with_four_views_it_turns_towards_the_view_that_shows_the_target():
    # view v looks v * 90 deg to the left: the target centred in view 1 is at +90 deg, in view 3 at -90 deg
    for view, want in ((1, math.pi / 2), (3, -math.pi / 2)):
        seg = _seg(4, view, (18, 22), (10, 27))
        seg = seg.at[(view + 1) % 4, 0, 0].set(1)  # a stray pixel elsewhere: the view with most pixels wins
        (bearing, _), cmd = _act(seg)
        np.testing.assert_allclose(float(bearing), want, atol=0.03)
        assert np.sign(float(cmd[2])) == np.sign(want)


def test_an_unseen_target_is_searched_on_the_side_it_was_last_seen():
    empty = _seg(1, 0, (0, 0), (0, 0))
    for last, sign in ((0.4, 1.0), (-0.4, -1.0)):
        (bearing, unseen), cmd = _act(empty, carry=(jnp.float32(last), jnp.int32(3)))
        assert float(bearing) == pytest.approx(last) and int(unseen) == 4
        assert float(cmd[0]) == 0.0 and np.sign(float(cmd[2])) == sign
    # fewer than min_pixels target pixels count as unseen
    (_, unseen), _ = _act(_seg(1, 0, (5, 6), (5, 8)), carry=(jnp.float32(0.1), jnp.int32(0)), min_pixels=4)
    assert int(unseen) == 1
