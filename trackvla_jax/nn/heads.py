"""The small heads around the LLM: the shared 2-layer projector P, the MLP action head, and the starting
values of the LLM's Polar-CoT rows.

Paper, "Architecture": E^V = P(V^track), E^M = P(M^TIM) (Eq. 1), with P a 2-layer MLP; W_T =
ActionHead(E^pred) (Eq. 6), an MLP that decodes the action token into M waypoints (x, y, theta).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from trackvla_jax.nn.vit import Dense
from trackvla_jax.polar_cot import PolarCoTConfig

__all__ = ["ActionHead", "Projector", "init_reasoning_rows", "reasoning_row_features"]

_EMBED_STD = 0.02  # the LLM embeddings' init std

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


def reasoning_row_features(p: PolarCoTConfig) -> np.ndarray:
    """float32 [K, F]: smooth features of each Polar-CoT sector (angle Fourier terms, distance bumps).

    Sector (a, d) gets cos/sin(j * theta_a) for j = 1..4 and Gaussian bumps over the distance bins
    (width 2 bins, every 3rd bin a centre); ``<invalid>`` gets its own indicator feature.
    """
    ids = np.arange(p.vocab_size - 1)
    a, d = ids // p.num_dist_bins, ids % p.num_dist_bins
    theta = -np.pi + (a + 0.5) * (2 * np.pi / p.num_angle_bins)
    ang = np.concatenate([f(j * theta)[:, None] for j in range(1, 5) for f in (np.cos, np.sin)], 1)
    centres = np.arange(0, p.num_dist_bins, 3)
    dist = np.exp(-0.5 * ((d[:, None] - centres[None, :]) / 2.0) ** 2)
    feats = np.concatenate([ang, dist, np.zeros((len(ids), 1))], 1)
    invalid = np.zeros((1, feats.shape[1]))
    invalid[0, -1] = 1.0
    return np.concatenate([feats, invalid], 0).astype(np.float32)


def init_reasoning_rows(llm, polar: PolarCoTConfig, offset: int, key) -> None:
    """Initialise the K reasoning rows (LLM ids ``offset`` .. ``offset + K - 1``) of a `nn.qwen2.Qwen2`'s
    embedding and LM head with sector structure (in place).

    Rows are a fixed random projection of `reasoning_row_features`, scaled to the usual init std, so that
    neighbouring sectors start with similar embeddings and logits (each of the 1,801 rows is seen rarely in a
    short run; independent random rows would have to be learnt one by one). Plain random rows otherwise: this
    only changes the starting point, not the model. Used at construction and after `Qwen2.resize_vocab`.
    """
    feats = jnp.asarray(reasoning_row_features(polar))
    lo, k = offset, polar.vocab_size
    d = llm.config.hidden_size
    for i, param in enumerate((llm.embed_tokens, llm.lm_head)):
        if param is None:
            continue
        proj = jax.random.normal(jax.random.fold_in(key, i), (feats.shape[1], d), jnp.float32)
        rows = feats @ proj
        rows = rows / jnp.sqrt(jnp.mean(jnp.square(rows), axis=1, keepdims=True)) * _EMBED_STD
        w = param.get_value()
        param.set_value(w.at[lo : lo + k].set(rows.astype(w.dtype)))
