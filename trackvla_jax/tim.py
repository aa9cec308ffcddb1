"""Target Identification Memory (paper, "Reasoning Feedback Memory Update").

A fixed-size memory of the target's appearance, carried as an explicit pytree:

    M_T = (1 - w_T) * M_{T-1} + w_T * f_{T-1}                          (TIM update)
    w_T = C_{T-1} / (mean(C_1 .. C_{T-2}) + C_{T-1})                   (confidence gate)

The memory starts null (M_1 = empty) and adopts the first candidate whose confidence is positive; an
``<invalid>`` reasoning token has confidence 0 (see `polar_cot.confidence`), which freezes the memory.
The candidate f is the strip of fine-grid features at the predicted sector (`candidate`).

Everything here is pure and shape-static: `init` / `update` / `candidate` run under ``jit``, ``vmap``
(many robots) and ``lax.scan`` (an episode); `step` is the one update both inference and training take
(`teacher_forced` scans it over a training window).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trackvla_jax._checks import (
    check_axis,
    check_finite,
    check_positive_int,
    check_rank,
    check_shape,
    is_concrete,
)
from trackvla_jax.polar_cot import PolarCoTConfig, decode, wrap_angle

__all__ = [
    "SUPPORTED_TOKENS",
    "TIMState",
    "camera_bearing",
    "candidate",
    "default_view_yaws",
    "gate_weight",
    "init",
    "mean_confidence",
    "step",
    "teacher_forced",
    "update",
]

SUPPORTED_TOKENS = (4, 16)


@struct.dataclass
class TIMState:
    """Carried memory state.

    Attributes:
      memory: [n_tokens, C] target features (zeros while not initialized).
      initialized: bool [] whether a candidate has been adopted.
      count: int32 [] number of confidences folded into the statistics so far.
      conf_sum: float32 [] compensated (Neumaier) sum of all confidences so far ...
      conf_comp: float32 [] ... and its running compensation term, so that the mean stays exact to
        float32 rounding over millions of steps.
    """

    memory: jax.Array
    initialized: jax.Array
    count: jax.Array
    conf_sum: jax.Array
    conf_comp: jax.Array

    @property
    def n_tokens(self) -> int:
        return self.memory.shape[-2]

    @property
    def dim(self) -> int:
        return self.memory.shape[-1]


def init(n_tokens: int, dim: int, dtype=jnp.float32) -> TIMState:
    """The null memory M_1: zeros [n_tokens, dim], not initialized, empty statistics."""
    if n_tokens not in SUPPORTED_TOKENS:
        raise ValueError(f"n_tokens: expected one of {SUPPORTED_TOKENS}, got {n_tokens!r}")
    check_positive_int("dim", dim)
    return TIMState(
        memory=jnp.zeros((n_tokens, dim), dtype),
        initialized=jnp.zeros((), jnp.bool_),
        count=jnp.zeros((), jnp.int32),
        conf_sum=jnp.zeros((), jnp.float32),
        conf_comp=jnp.zeros((), jnp.float32),
    )


def mean_confidence(state: TIMState) -> jax.Array:
    """float32 []: mean of every confidence folded in so far (0 before the first)."""
    total = state.conf_sum + state.conf_comp
    n = jnp.maximum(state.count, 1).astype(jnp.float32)
    return jnp.where(state.count > 0, total / n, 0.0)


def _clean_confidence(confidence) -> jax.Array:
    c = jnp.asarray(confidence, jnp.float32)
    return jnp.where(jnp.isfinite(c), jnp.clip(c, 0.0, 1.0), 0.0)


def gate_weight(state: TIMState, confidence: jax.Array) -> jax.Array:
    """float32 []: w_T = C_{T-1} / (mean(C_1..C_{T-2}) + C_{T-1}), 0 when both are 0 (paper Eq. 4).

    This is the blend weight `update` applies once the memory is initialized.
    """
    c = _clean_confidence(confidence)
    denom = mean_confidence(state) + c
    return jnp.where(denom > 0, c / jnp.where(denom > 0, denom, 1.0), 0.0)


def _neumaier_add(total: jax.Array, comp: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    new = total + x
    lost = jnp.where(jnp.abs(total) >= jnp.abs(x), (total - new) + x, (x - new) + total)
    return new, comp + lost


def update(state: TIMState, candidate: jax.Array, confidence: jax.Array) -> TIMState:
    """One memory step M_{T-1} -> M_T with candidate f_{T-1} and confidence C_{T-1} (paper Eqs. 3-4).

    Args:
      state: the memory before the step.
      candidate: [n_tokens, C] feature at the predicted target sector (see `candidate`).
      confidence: float [] in [0, 1] from `polar_cot.confidence` (0 for ``<invalid>``).
    Returns:
      The memory after the step:
        * not initialized: adopt ``candidate`` iff confidence > 0, else stay null;
        * initialized: w = C / (mean_prev + C) (w = 0 when both are 0), M = (1 - w) M + w f;
        * then C is folded into the running mean that the next step's gate uses.

    Confidences outside [0, 1] or non-finite, and a non-finite candidate, raise ValueError on concrete
    input; under ``jit`` confidences are clipped to [0, 1], and a non-finite confidence or candidate counts
    as confidence 0 with the candidate unused, so a bad step can freeze but never poison the memory.
    """
    check_rank("candidate", candidate, 2, "[n_tokens, C]")
    if tuple(np.shape(candidate)) != tuple(state.memory.shape):
        raise ValueError(
            f"candidate: expected shape {tuple(state.memory.shape)} (the memory's [n_tokens, C]), "
            f"got {tuple(np.shape(candidate))}"
        )
    check_rank("confidence", confidence, 0, "a scalar per step; vmap for batches")
    check_finite("confidence", confidence)
    check_finite("candidate", candidate)
    if is_concrete(confidence) and not 0.0 <= float(confidence) <= 1.0:
        raise ValueError(f"confidence: expected a value in [0, 1], got {float(confidence)}")

    mem = state.memory.astype(jnp.float32)
    cand = jnp.asarray(candidate).astype(jnp.float32)
    usable = jnp.all(jnp.isfinite(cand))
    cand = jnp.where(usable, cand, mem)
    c = jnp.where(usable, _clean_confidence(confidence), 0.0)
    w = gate_weight(state, c)
    blended = (1.0 - w) * mem + w * cand
    adopt = c > 0
    new_memory = jnp.where(state.initialized, blended, jnp.where(adopt, cand, mem))
    total, comp = _neumaier_add(state.conf_sum, state.conf_comp, c)
    return TIMState(
        memory=new_memory.astype(state.memory.dtype),
        initialized=state.initialized | adopt,
        count=state.count + 1,
        conf_sum=total,
        conf_comp=comp,
    )


def default_view_yaws(num_views: int) -> jax.Array:
    """float32 [N]: camera yaws v * 2pi / N, counter-clockwise (N=4: front, left, back, right)."""
    check_positive_int("num_views", num_views)
    return jnp.arange(num_views, dtype=jnp.float32) * (2.0 * math.pi / num_views)


def camera_bearing(angle: jax.Array, distance: jax.Array, offset: jax.Array) -> jax.Array:
    """The bearing at which a camera displaced from the robot centre sees a point given from the robot.

    Args:
      angle, distance: float [...] the point's polar position from the robot centre (radians CCW, metres),
        e.g. a Polar-CoT sector centre from `polar_cot.decode`.
      offset: float [..., 2] the camera centre in the robot frame, (forward, left) metres; the cameras' axes
        are parallel to the robot's (every view shares the centre, only its yaw differs).
    Returns:
      float32 [...]: atan2(d sin a - left, d cos a - forward), to be passed to `candidate` as its ``angle``.
      With a zero offset and d > 0 it equals ``angle`` (wrapped to [-pi, pi)).
    """
    angle = jnp.asarray(angle, jnp.float32)
    distance = jnp.asarray(distance, jnp.float32)
    offset = jnp.asarray(offset, jnp.float32)
    if np.shape(offset)[-1:] != (2,):
        raise ValueError(f"offset: expected [..., 2] (forward, left) metres, got shape {np.shape(offset)}")
    x = distance * jnp.cos(angle) - offset[..., 0]
    y = distance * jnp.sin(angle) - offset[..., 1]
    return wrap_angle(jnp.arctan2(y, x))


def candidate(
    fine: jax.Array,
    angle: jax.Array,
    n_tokens: int,
    view_yaws: jax.Array | None = None,
    hfov: float = math.pi / 2,
) -> jax.Array:
    """The candidate feature f: the fine-grid strip at the predicted bearing.

    Args:
      fine: [N_views, 8, 8, C] fine (8x8 pooled) features of the frame the reasoning token describes.
      angle: float [] predicted bearing (radians, robot frame, CCW positive), e.g. from `polar_cot.decode`;
        for cameras displaced from the robot centre, the bearing from the camera (`camera_bearing`).
      n_tokens: 16 keeps the 8 rows x 2 columns of the strip (row-major); 4 averages row pairs
        (0-1, 2-3, 4-5, 6-7) over both columns.
      view_yaws: [N_views] camera yaws; default `default_view_yaws(N_views)`.
      hfov: float [] horizontal field of view of every camera, radians, in (0, pi) (may be traced).
    Returns:
      [n_tokens, C] in the dtype of ``fine``; all NaN when ``angle`` or ``hfov`` is non-finite (under jit).

    The view is the camera whose yaw is nearest the bearing (ties go to the lower view index). Inside it,
    u = tan(angle - yaw) / tan(hfov / 2) clipped to [-1, 1] (+1 = the image's left edge); a bearing more
    than 90 deg off the chosen camera's axis (only possible with one view) clips to the edge on its side.
    Column x = (1 - u) / 2 * 8 - 0.5, strip = columns floor(x) clipped to [0, 6] and the one to its right.
    """
    if n_tokens not in SUPPORTED_TOKENS:
        raise ValueError(f"n_tokens: expected one of {SUPPORTED_TOKENS}, got {n_tokens!r}")
    check_rank("fine", fine, 4, "[N_views, 8, 8, C]")
    n_views, rows, cols, _ = np.shape(fine)
    if (rows, cols) != (8, 8):
        raise ValueError(
            f"fine: expected an 8x8 grid per view, [N_views, 8, 8, C], got shape {np.shape(fine)}"
        )
    check_rank("angle", angle, 0, "a scalar bearing in radians; vmap for batches")
    check_finite("angle", angle)
    check_rank("hfov", hfov, 0, "a scalar field of view in radians")
    if is_concrete(hfov) and not 0.0 < float(hfov) < math.pi:
        raise ValueError(f"hfov: expected radians in (0, pi), got {float(hfov)}")
    if view_yaws is None:
        view_yaws = default_view_yaws(n_views)
    check_rank("view_yaws", view_yaws, 1, "[N_views]")
    check_axis("view_yaws", view_yaws, 0, n_views, "one yaw per view of `fine`")

    angle = jnp.asarray(angle, jnp.float32)
    rel_all = wrap_angle(angle - jnp.asarray(view_yaws, jnp.float32))
    view = jnp.argmin(jnp.abs(rel_all))
    rel = rel_all[view]
    cos = jnp.cos(rel)
    ahead = cos > 1e-6
    u_ahead = jnp.sin(rel) / jnp.where(ahead, cos, 1.0) / jnp.tan(jnp.asarray(hfov, jnp.float32) / 2.0)
    u = jnp.clip(jnp.where(ahead, u_ahead, jnp.where(rel >= 0, 1.0, -1.0)), -1.0, 1.0)
    x = (1.0 - u) / 2.0 * cols - 0.5
    c0 = jnp.clip(jnp.floor(x), 0, cols - 2).astype(jnp.int32)

    # A non-finite bearing or field of view (possible only under jit) gives a NaN candidate, which
    # `update` refuses (the memory freezes for that step).
    finite = jnp.isfinite(angle) & jnp.isfinite(jnp.asarray(hfov, jnp.float32))
    view = jnp.where(finite, view, 0)
    c0 = jnp.where(finite, c0, cols // 2 - 1)

    grid = jax.lax.dynamic_index_in_dim(fine, view, axis=0, keepdims=False)  # [8, 8, C]
    strip = jax.lax.dynamic_slice_in_dim(grid, c0, 2, axis=1)  # [8, 2, C]
    if n_tokens == 16:
        out = strip.reshape(rows * 2, -1)
    else:
        pairs = strip.reshape(rows // 2, 2, 2, -1).astype(jnp.float32)  # [4, row pair, col, C]
        out = pairs.mean(axis=(1, 2)).astype(fine.dtype)
    if jnp.issubdtype(out.dtype, jnp.floating):
        out = jnp.where(finite, out, jnp.nan).astype(out.dtype)
    return out


def step(
    state: TIMState,
    fine: jax.Array,
    token: jax.Array,
    confidence: jax.Array,
    polar: PolarCoTConfig,
    view_yaws: jax.Array,
    hfov,
    offset: jax.Array | None = None,
    live=True,
) -> TIMState:
    """One TIM step (Eqs. 3-4) from the previous frame, the only one inference and training use.

    Args:
      state: M_{T-1}. fine: [N_views, 8, 8, C] the previous frame's fine features. token: int [] its
        Polar-CoT token r_{T-1}; confidence: float [] C_{T-1} (Eq. 5; 0 for ``<invalid>``).
      polar: the token discretisation; view_yaws [N_views], hfov []: the cameras (see `candidate`).
      offset: float [2] the cameras' centre in the robot frame (forward, left) metres, or None (at the
        centre): the token's sector is relative to the robot centre and is read at `camera_bearing`.
      live: bool []: False leaves ``state`` as it is (no previous frame, or a slot before the episode).
    Returns:
      M_T: `update` with the candidate strip read at the token's bearing; the memory's size is ``state``'s.
    """
    angle, dist, _ = decode(polar, token)
    if offset is not None:
        angle = camera_bearing(angle, dist, offset)
    new = update(state, candidate(fine, angle, state.memory.shape[0], view_yaws, hfov), confidence)
    return jax.tree.map(lambda n, o: jnp.where(live, n, o), new, state)


def teacher_forced(
    fine: jax.Array,
    labels: jax.Array,
    frame_mask: jax.Array,
    polar: PolarCoTConfig,
    n_tokens: int,
    hfov: jax.Array,
    offset: jax.Array | None = None,
    confidence: jax.Array | None = None,
) -> TIMState:
    """TIM after the frames of a training window, placed by given reasoning tokens (teacher forcing).

    Args:
      fine: [B, k, N, 8, 8, C] fine features of the window's frames, oldest first.
      labels: int [B, k] the frames' reasoning tokens: their Polar-CoT labels, or the tokens a policy
        predicted from them; frame_mask: bool [B, k] (False = before the episode).
      polar: the token discretisation; n_tokens: the memory's size (`SUPPORTED_TOKENS`).
      hfov: float [B] each sample's camera field of view in radians (an episode's rig is fixed, so one
        value per window); the N views face `default_view_yaws`.
      offset: float [B, 2] each sample's camera centre in the robot frame, (forward, left) metres, or None.
      confidence: float [B, k] the tokens' confidences C (Eq. 5), or None: 1 for a valid token and 0 for
        ``<invalid>`` (the confidence of a one-hot label).
    Returns:
      batched `TIMState` ([B, n_tokens, C] memory): `step` frame by frame, the step inference takes. Slots
      before the episode start are skipped, not folded in as zeros.
    """
    check_rank("fine", fine, 6, "[B, k, N, 8, 8, C]")
    b, k, n_views = np.shape(fine)[:3]
    check_shape("labels", labels, (b, k), "int [B, k]")
    check_shape("frame_mask", frame_mask, (b, k), "bool [B, k]")
    check_shape("hfov", hfov, (b,), "float [B] radians, one field of view per sample")
    if offset is not None:
        check_shape("offset", offset, (b, 2), "float [B, 2] (forward, left) metres, one per sample")
    yaws = default_view_yaws(n_views)
    live = jnp.asarray(frame_mask, bool)
    if confidence is None:
        conf = (decode(polar, labels)[2] & live).astype(jnp.float32)
    else:
        check_shape("confidence", confidence, (b, k), "float [B, k] in [0, 1]")
        conf = jnp.where(live, jnp.asarray(confidence, jnp.float32), 0.0)
    offset = None if offset is None else jnp.asarray(offset, jnp.float32)

    def one(fine_w, label_w, conf_w, live_w, hfov_w, offset_w):
        def body(state, xs):
            f, r, c, alive = xs
            return step(state, f, r, c, polar, yaws, hfov_w, offset_w, alive), None

        state0 = init(n_tokens, np.shape(fine)[-1])
        return jax.lax.scan(body, state0, (fine_w, label_w, conf_w, live_w))[0]

    return jax.vmap(one)(fine, labels, conf, live, jnp.asarray(hfov, jnp.float32), offset)
