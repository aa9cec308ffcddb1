"""Polar-CoT: the single reasoning token of TrackVLA++ (paper, "Polar-CoT Reasoning Forwarding").

The robot's annular field of view is cut into sectors, one per (angle bin, distance bin) pair, and each
sector is one token of a K-sized reasoning vocabulary, plus one ``<invalid>`` token for "target occluded
or out of view". The model predicts one such token per step; its normalized entropy is the confidence
that gates the Target Identification Memory (paper Eq. for C_{T-1}).

Conventions:
  * angle: bearing of the target in the robot frame, radians, 0 = straight ahead (+x), counter-clockwise
    (+y, to the left) positive, wrapped to [-pi, pi). Bin a covers [-pi + a*w, -pi + (a+1)*w), w = 2pi/A.
  * distance: metres, A linear bins over [min_dist, max_dist]; values outside are clamped to the end bins.
  * token id = a * num_dist_bins + d; ``invalid_id = num_angle_bins * num_dist_bins`` (the last id).

All functions broadcast over leading axes and are pure: usable under ``jit``, ``vmap`` and ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax._checks import check_finite, check_positive_int, is_concrete

__all__ = [
    "PolarCoTConfig", "confidence", "decode", "encode", "label_of_kept_views", "sector_bounds", "soft_label",
    "wrap_angle",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PolarCoTConfig:
    """Discretisation of the polar field of view into reasoning tokens."""

    num_angle_bins: int = 60
    num_dist_bins: int = 30
    min_dist: float = 0.6
    max_dist: float = 5.0

    def __post_init__(self):
        check_positive_int("num_angle_bins", self.num_angle_bins)
        check_positive_int("num_dist_bins", self.num_dist_bins)
        if not (math.isfinite(self.min_dist) and math.isfinite(self.max_dist)):
            raise ValueError(
                f"min_dist/max_dist: expected finite metres, got {self.min_dist}, {self.max_dist}"
            )
        if not 0.0 <= self.min_dist < self.max_dist:
            raise ValueError(
                f"min_dist/max_dist: expected 0 <= min_dist < max_dist, got {self.min_dist}, {self.max_dist}"
            )

    @property
    def num_sectors(self) -> int:
        return self.num_angle_bins * self.num_dist_bins

    @property
    def vocab_size(self) -> int:
        """K: every sector plus ``<invalid>`` (1801 for the default 60 x 30 grid)."""
        return self.num_sectors + 1

    @property
    def invalid_id(self) -> int:
        return self.num_sectors

    @property
    def angle_bin_width(self) -> float:
        return 2.0 * math.pi / self.num_angle_bins

    @property
    def dist_bin_width(self) -> float:
        return (self.max_dist - self.min_dist) / self.num_dist_bins


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Wrap radians to [-pi, pi). Shape-preserving."""
    angle = jnp.asarray(angle, jnp.float32)
    wrapped = jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    # mod can round up to exactly 2pi for inputs just below pi; fold that back into range.
    return jnp.where(wrapped >= jnp.pi, wrapped - 2.0 * jnp.pi, wrapped)


def _angle_bin(cfg: PolarCoTConfig, angle: jax.Array) -> jax.Array:
    t = jnp.mod(jnp.asarray(angle, jnp.float32) + jnp.pi, 2.0 * jnp.pi)  # [0, 2pi]
    idx = jnp.floor(t * (cfg.num_angle_bins / (2.0 * math.pi))).astype(jnp.int32)
    # t == 2pi (rounding) belongs to the last bin, never to a 61st one.
    return jnp.clip(idx, 0, cfg.num_angle_bins - 1)


def _dist_bin(cfg: PolarCoTConfig, dist: jax.Array) -> jax.Array:
    d = jnp.clip(jnp.asarray(dist, jnp.float32), cfg.min_dist, cfg.max_dist)
    idx = jnp.floor((d - cfg.min_dist) / cfg.dist_bin_width).astype(jnp.int32)
    return jnp.clip(idx, 0, cfg.num_dist_bins - 1)


def encode(cfg: PolarCoTConfig, angle, dist, valid=True) -> jax.Array:
    """Polar label -> reasoning token id.

    Args:
      cfg: the sector grid.
      angle: [...] bearing in radians (any real value; wrapped to [-pi, pi)).
      dist: [...] distance in metres (clamped to [min_dist, max_dist]).
      valid: [...] bool; False gives ``cfg.invalid_id``.
    Returns:
      int32 [...] (the broadcast shape of the three inputs), ids in [0, cfg.vocab_size).

    Non-finite angles or distances raise ValueError on concrete inputs; under ``jit`` a non-finite entry
    is encoded as ``<invalid>`` rather than as an arbitrary sector.
    """
    check_finite("angle", angle)
    check_finite("dist", dist)
    angle = jnp.asarray(angle, jnp.float32)
    dist = jnp.asarray(dist, jnp.float32)
    valid = jnp.asarray(valid, jnp.bool_) & jnp.isfinite(angle) & jnp.isfinite(dist)
    ids = _angle_bin(cfg, angle) * cfg.num_dist_bins + _dist_bin(cfg, dist)
    return jnp.where(valid, ids, cfg.invalid_id).astype(jnp.int32)


def label_of_kept_views(ids, target_pixels, view_mask, min_pixels: float, invalid_id: int) -> jax.Array:
    """The label of a sample that keeps only some of its views: ``<invalid>`` where the kept views show
    fewer than ``min_pixels`` target pixels in all (the paper's annotation rule, "Dataset Construction":
    below the threshold the target counts as unseen), else ``ids`` unchanged. With every view kept it is
    the identity on labels drawn by that rule; without it, a sample whose only view of the target is
    dropped would be taught a sector it cannot see (``docs/design.md``, section 6).

    Args: ids int [..., K]; target_pixels int [..., K, N] per view; view_mask bool [..., N] (the same for
    the K frames); min_pixels: the rule's threshold (`sim.env.EnvConfig.label_pixels`); invalid_id: the
    grid's ``<invalid>`` (`PolarCoTConfig.invalid_id`).
    Returns: int32 [..., K].
    """
    kept = jnp.where(jnp.asarray(view_mask)[..., None, :], jnp.asarray(target_pixels), 0)
    seen = jnp.sum(kept, axis=-1) >= min_pixels
    return jnp.where(seen, jnp.asarray(ids), invalid_id).astype(jnp.int32)


def _check_ids(cfg: PolarCoTConfig, ids) -> jax.Array:
    ids = jnp.asarray(ids)
    if not jnp.issubdtype(ids.dtype, jnp.integer):
        raise TypeError(f"ids: expected an integer array of token ids, got dtype {ids.dtype}")
    if is_concrete(ids):
        arr = np.asarray(ids)
        if arr.size and (arr.min() < 0 or arr.max() >= cfg.vocab_size):
            raise ValueError(
                f"ids: expected token ids in [0, {cfg.vocab_size}), got values in [{arr.min()}, {arr.max()}]"
            )
    return ids.astype(jnp.int32)


def decode(cfg: PolarCoTConfig, ids) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Reasoning token id -> (angle_center, dist_center, valid), each [...] like ``ids``.

    Centres of the sector's angle and distance bins, in radians and metres. For ``<invalid>`` (and, under
    ``jit``, for ids outside [0, vocab_size), which raise ValueError on concrete input) ``valid`` is False
    and both centres are 0.
    """
    ids = _check_ids(cfg, ids)
    valid = (ids >= 0) & (ids < cfg.num_sectors)
    safe = jnp.where(valid, ids, 0)
    a = safe // cfg.num_dist_bins
    d = safe % cfg.num_dist_bins
    angle = -jnp.pi + (a.astype(jnp.float32) + 0.5) * cfg.angle_bin_width
    dist = cfg.min_dist + (d.astype(jnp.float32) + 0.5) * cfg.dist_bin_width
    zero = jnp.zeros_like(angle)
    return jnp.where(valid, angle, zero), jnp.where(valid, dist, zero), valid


def sector_bounds(cfg: PolarCoTConfig, ids) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Token id -> (angle_lo, angle_hi, dist_lo, dist_hi, valid): the sector's extent, for drawing it."""
    angle, dist, valid = decode(cfg, ids)
    ha, hd = 0.5 * cfg.angle_bin_width, 0.5 * cfg.dist_bin_width
    return angle - ha, angle + ha, dist - hd, dist + hd, valid


def soft_label(cfg: PolarCoTConfig, ids, sigma_angle: float, sigma_dist: float) -> jax.Array:
    """Token ids [...] -> a distribution [..., K] over the reasoning vocabulary centred on each label.

    A valid label spreads over the valid sectors as a Gaussian in bin units, ``sigma_angle`` angle bins
    (the distance between angle bins is taken around the circle) by ``sigma_dist`` distance bins; the
    ``<invalid>`` label is one-hot. A sigma of 0 keeps that axis one-hot, so both 0 give the one-hot label.
    Used as a training target: the cross-entropy then charges a prediction one sector off less than one
    across the field of view (docs/design.md, "Polar-CoT targets").
    """
    for name, v in (("sigma_angle", sigma_angle), ("sigma_dist", sigma_dist)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a finite number of bins >= 0, got {v!r}")
    ids = _check_ids(cfg, ids)
    valid = ids < cfg.num_sectors
    safe = jnp.where(valid, ids, 0)
    a, d = safe // cfg.num_dist_bins, safe % cfg.num_dist_bins

    def kernel(centre, n, sigma, circular):  # [...] -> [..., n] unnormalised weights
        delta = jnp.arange(n) - centre[..., None]
        if circular:
            delta = jnp.mod(delta + n // 2, n) - n // 2
        if sigma == 0:
            return (delta == 0).astype(jnp.float32)
        return jnp.exp(-0.5 * jnp.square(delta.astype(jnp.float32) / sigma))

    wa = kernel(a, cfg.num_angle_bins, sigma_angle, True)
    wd = kernel(d, cfg.num_dist_bins, sigma_dist, False)
    grid = (wa[..., :, None] * wd[..., None, :]).reshape(*ids.shape, cfg.num_sectors)
    grid = grid / jnp.sum(grid, axis=-1, keepdims=True)
    soft = jnp.concatenate([grid, jnp.zeros((*ids.shape, 1), jnp.float32)], axis=-1)
    return jnp.where(valid[..., None], soft, jax.nn.one_hot(ids, cfg.vocab_size, dtype=jnp.float32))


def confidence(cfg: PolarCoTConfig, logits) -> jax.Array:
    """Normalized-entropy confidence of the reasoning token (paper: C = 1 - H(softmax(P)) / log K).

    Args:
      cfg: the sector grid; K = ``cfg.vocab_size``.
      logits: [..., K] reasoning logits (only the K reasoning rows of the LM head).
    Returns:
      float32 [...] in [0, 1]: ~1 for a one-hot-like distribution, 0 for uniform, and exactly 0 wherever
      argmax(logits) is ``<invalid>`` (the paper forces the memory to freeze on ``<invalid>``).

    Computed in float32 from ``log_softmax`` so it stays finite for all-equal logits and for logits of
    any finite magnitude (terms with p == 0 contribute 0, not 0 * -inf). Non-finite logits (NaN, +-inf)
    raise ValueError on concrete input; under ``jit`` a row holding any gets confidence 0, so the TIM
    does not take that step's candidate.
    """
    logits = jnp.asarray(logits)
    k = cfg.vocab_size
    if logits.ndim == 0 or logits.shape[-1] != k:
        raise ValueError(
            f"logits: expected a last axis of size vocab_size={k} (the reasoning vocabulary), "
            f"got shape {tuple(logits.shape)}"
        )
    if not jnp.issubdtype(logits.dtype, jnp.floating):
        raise TypeError(f"logits: expected a floating dtype, got {logits.dtype}")
    check_finite("logits", logits)
    finite = jnp.all(jnp.isfinite(logits), axis=-1)
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    p = jnp.exp(logp)
    safe_logp = jnp.where(p > 0, logp, 0.0)
    entropy = -jnp.sum(jnp.where(p > 0, p * safe_logp, 0.0), axis=-1)
    c = jnp.clip(1.0 - entropy / math.log(k), 0.0, 1.0)
    is_invalid = jnp.argmax(logits, axis=-1) == cfg.invalid_id
    return jnp.where(is_invalid | ~finite, 0.0, c)
