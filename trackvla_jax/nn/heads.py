"""The small heads around the LLM: the shared 2-layer projector P and the MLP action head.

Paper, "Architecture": E^V = P(V^track), E^M = P(M^TIM) (Eq. 1), with P a 2-layer MLP; W_T =
ActionHead(E^pred) (Eq. 6), an MLP that decodes the action token into M waypoints (x, y, theta).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from trackvla_jax.nn.vit import Dense

__all__ = ["ActionHead", "Projector"]

_lecun = nnx.initializers.lecun_normal()


def _dense(d_in: int, d_out: int, rngs: nnx.Rngs, gain: float = 1.0) -> Dense:
    """A `Dense` with LeCun-normal kernel times ``gain`` (these heads train from scratch)."""
    layer = Dense(d_in, d_out, rngs=rngs)
    layer.kernel.set_value(gain * _lecun(rngs.params(), (d_in, d_out), jnp.float32))
    return layer


class Projector(nnx.Module):
    """Linear -> GELU -> Linear: visual / TIM features [..., C] -> LLM embeddings [..., D]."""

    def __init__(self, d_in: int, d_model: int, *, rngs: nnx.Rngs):
        self.fc1 = _dense(d_in, d_model, rngs)
        self.fc2 = _dense(d_model, d_model, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.gelu(self.fc1(x), approximate=False))


class ActionHead(nnx.Module):
    """MLP on the hidden state at ``<act>``: [..., D] -> waypoints [..., M, 3] (robot frame, float32).

    The last layer starts at a tenth of the usual scale (the untrained head predicts small motions) and its
    output is multiplied by ``scale`` (metres / radians, the order of the waypoints) so the MLP works at unit
    scale.
    """

    def __init__(self, d_model: int, num_waypoints: int, *, hidden: int | None = None, scale: float = 0.5,
                 rngs: nnx.Rngs):  # fmt: skip
        hidden = hidden or d_model
        self.num_waypoints, self.scale = num_waypoints, float(scale)
        self.fc1 = _dense(d_model, hidden, rngs)
        self.fc2 = _dense(hidden, hidden, rngs)
        self.out = _dense(hidden, num_waypoints * 3, rngs, gain=0.1)

    def __call__(self, h: jax.Array) -> jax.Array:
        x = jax.nn.gelu(self.fc1(h), approximate=False)
        x = jax.nn.gelu(self.fc2(x), approximate=False)
        y = self.out(x).astype(jnp.float32) * self.scale
        return y.reshape(*h.shape[:-1], self.num_waypoints, 3)
