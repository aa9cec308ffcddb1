"""The training objective (paper Eqs. 7-9): L = L_traj + alpha L_reason + beta L_text.

* L_traj: MSE between predicted and expert waypoints, summed over the M waypoints (mean over (x, y, theta)
  and over the batch);
* L_reason: cross-entropy of the Polar-CoT label under the K reasoning logits (Eq. 9);
* L_text: next-token cross-entropy over the text vocabulary on the answer tokens of question-answer samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

__all__ = ["answers_right", "reasoning_accuracy", "reasoning_loss", "text_loss", "trajectory_loss"]


def trajectory_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """pred, target [B, M, 3] -> [] (sum over waypoints of the per-waypoint MSE, mean over the batch)."""
    if pred.shape != target.shape:
        raise ValueError(f"target: expected the shape of pred {pred.shape} ([B, M, 3]), got {target.shape}")
    se = jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return jnp.mean(jnp.sum(jnp.mean(se, axis=-1), axis=-1))


def reasoning_loss(logits: jax.Array, label: jax.Array, target: jax.Array | None = None) -> jax.Array:
    """logits [B, K], label int [B] -> [] mean negative log-likelihood of the label (Eq. 9); with
    ``target`` [B, K] (a distribution per sample, `polar_cot.soft_label`) the cross-entropy against it."""
    logits = logits.astype(jnp.float32)
    if target is None:
        return jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits, label.astype(jnp.int32)))
    if target.shape != logits.shape:
        raise ValueError(f"target: expected the shape of logits {logits.shape} ([B, K]), got {target.shape}")
    return jnp.mean(optax.softmax_cross_entropy(logits, target))


def reasoning_accuracy(logits: jax.Array, label: jax.Array) -> jax.Array:
    """Fraction of samples whose argmax reasoning token is the label."""
    return jnp.mean((jnp.argmax(logits, -1) == label).astype(jnp.float32))


def text_loss(logits: jax.Array, tokens: jax.Array, answer_mask: jax.Array) -> jax.Array:
    """Next-token CE on answer tokens.

    Args:
      logits: [B, T, V] (logit j predicts token j + 1); tokens: int [B, T]; answer_mask: bool [B, T], True at
        the answer tokens (the targets).
    Returns:
      [] mean over all answer tokens of the batch (0 when there are none).
    """
    logp = jax.nn.log_softmax(logits[:, :-1].astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, tokens[:, 1:, None].astype(jnp.int32), axis=-1)[..., 0]
    m = answer_mask[:, 1:].astype(jnp.float32)
    return jnp.sum(nll * m) / jnp.maximum(jnp.sum(m), 1.0)


def answers_right(logits: jax.Array, tokens: jax.Array, answer_mask: jax.Array) -> jax.Array:
    """bool [B]: whether every answer token of a sample is the argmax of its logits (shapes as `text_loss`;
    a sample without answer tokens counts as right)."""
    hit = jnp.argmax(logits[:, :-1], axis=-1) == tokens[:, 1:]
    return jnp.all(hit | ~answer_mask[:, 1:], axis=-1)
