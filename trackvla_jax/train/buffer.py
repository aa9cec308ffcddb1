"""The device-resident ring buffer of online training (`train.dagger`): the newest rounds' episodes, and
the tracking and question-answer batches drawn from it inside the jitted step.

A round's ``dagger.worlds`` episodes fill one slot of ``dagger.ring_rounds`` (``buffer_rounds``, or every
round of a shorter run); round r goes to slot ``r % ring_rounds``, replacing the oldest. Nothing of a
batch is built on or copied from the host.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from trackvla_jax import agent, polar_cot
from trackvla_jax.configs import RunConfig
from trackvla_jax.polar_cot import PolarCoTConfig
from trackvla_jax.train import qa as qa_lib

__all__ = [
    "Buffer", "frame_weights", "init_buffer", "insert", "near_frames", "sample_batch", "sample_qa_batch",
    "side_view_frames",
]  # fmt: skip


@struct.dataclass
class Buffer:
    """Recorded episodes on the device (E = ``ring_rounds * worlds`` rows, T = ``data.steps`` frames).

    Frame t of a row is the state the command t was chosen in. obs uint8 [E, T, N, H, W, 3]; label int32
    [E, T] (Polar-CoT token); camera float32 [E, T, 4] (the rig); waypoints float32 [E, T, M, 3] (the
    expert's plan from that state); alive bool [E, T] (a prefix); instruction int32 [E, L]; length int32
    [E] alive frames (0 = an empty row, never sampled); token int32 [E, T] and confidence float32 [E, T]: the
    learner's own reasoning token at the frame (predicted from it) and its confidence (Eq. 5), recorded as
    it ran (``dagger.tim_own_tokens`` places the training memory with them); visible bool [E, T, Hm] and
    column float32 [E, T, Hm]: which human slots the front view shows (`train.qa.visible_humans`) and their
    mean columns; appearance int32 [E, Hm, 4]: shirt, pants, hat, tall (the facts questions ask about);
    target_pixels int32 [E, T, N]: the target's pixels in each view (the label's rule, re-applied to the
    views a sample keeps).
    """

    obs: jax.Array
    label: jax.Array
    camera: jax.Array
    waypoints: jax.Array
    alive: jax.Array
    instruction: jax.Array
    length: jax.Array
    token: jax.Array
    confidence: jax.Array
    visible: jax.Array
    column: jax.Array
    appearance: jax.Array
    target_pixels: jax.Array


def init_buffer(cfg: RunConfig) -> Buffer:
    """An empty buffer for ``cfg`` (zeros; every row's length 0)."""
    m, d = cfg.model, cfg.data
    e, t, s = cfg.dagger.ring_rounds * cfg.dagger.worlds, d.steps, m.image_size
    h = agent.env_config(cfg).max_humans
    return Buffer(
        obs=jnp.zeros((e, t, m.num_views, s, s, 3), jnp.uint8),
        label=jnp.zeros((e, t), jnp.int32),
        camera=jnp.zeros((e, t, 4), jnp.float32),
        waypoints=jnp.zeros((e, t, m.num_waypoints, 3), jnp.float32),
        alive=jnp.zeros((e, t), bool),
        instruction=jnp.zeros((e, m.instruction_len), jnp.int32),
        length=jnp.zeros((e,), jnp.int32),
        token=jnp.full((e, t), m.polar.invalid_id, jnp.int32),
        confidence=jnp.zeros((e, t), jnp.float32),
        visible=jnp.zeros((e, t, h), bool),
        column=jnp.full((e, t, h), -1.0, jnp.float32),
        appearance=jnp.zeros((e, h, 4), jnp.int32),
        target_pixels=jnp.zeros((e, t, m.num_views), jnp.int32),
    )


@functools.partial(jax.jit, donate_argnums=0, static_argnums=2)
def _insert(buffer: Buffer, rows: Buffer, worlds: int, slot):
    start = slot * worlds
    return jax.tree.map(
        lambda b, r: jax.lax.dynamic_update_slice_in_dim(b, r.astype(b.dtype), start, axis=0), buffer, rows
    )


def insert(cfg: RunConfig, buffer: Buffer, rows: Buffer, round_index: int) -> Buffer:
    """``buffer`` with round ``round_index``'s rows in its ring slot (the buffer is donated)."""
    slot = jnp.int32(round_index % cfg.dagger.ring_rounds)
    return _insert(buffer, rows, cfg.dagger.worlds, slot)


def _draw(buffer: Buffer, key, batch: int, view_dropout: float, weights=None):
    """(episode [B], frame [B], view mask [B, N]) of a batch, view 0 always kept. Without ``weights``:
    episodes in proportion to their alive frames, the frame uniformly among them (so every alive frame is
    equally likely); with ``weights`` float [E, T] (0 where not alive): each frame in proportion to its
    weight (inverse CDF over the E x T frames)."""
    k_ep, k_t, k_view = jax.random.split(key, 3)
    view_mask = jax.random.uniform(k_view, (batch, buffer.obs.shape[2])) >= view_dropout
    view_mask = view_mask.at[:, 0].set(True)
    if weights is not None:
        cdf = jnp.cumsum(weights.reshape(-1).astype(jnp.float32))
        # below the total, so the first frame whose cdf exceeds it has a weight > 0
        u = jnp.minimum(jax.random.uniform(k_ep, (batch,)) * cdf[-1], jnp.nextafter(cdf[-1], 0.0))
        flat = jnp.searchsorted(cdf, u, side="right").astype(jnp.int32)
        return flat // weights.shape[1], flat % weights.shape[1], view_mask
    length = buffer.length.astype(jnp.float32)
    ep = jax.random.categorical(k_ep, jnp.log(length), shape=(batch,))
    t = jnp.floor(jax.random.uniform(k_t, (batch,)) * length[ep]).astype(jnp.int32)
    t = jnp.clip(t, 0, buffer.length[ep] - 1)
    return ep, t, view_mask


def side_view_frames(buffer: Buffer, invalid_id: int, min_pixels: float) -> jax.Array:
    """bool [E, T]: alive frames whose label names the target although the front view (view 0) shows it in
    fewer than ``min_pixels`` pixels: only a side or rear camera sees it (the label rule of
    `polar_cot.label_of_kept_views` over all views)."""
    front = buffer.target_pixels[..., 0] < min_pixels
    return buffer.alive & (buffer.label != invalid_id) & front


def near_frames(buffer: Buffer, polar: PolarCoTConfig, near_dist: float) -> jax.Array:
    """bool [E, T]: alive frames whose label names a sector nearer than ``near_dist`` metres (the centre of
    its distance bin): the range the expert backs away from, so its data seldom holds it."""
    _, dist, valid = polar_cot.decode(polar, buffer.label)
    return buffer.alive & valid & (dist < near_dist)


def frame_weights(
    buffer: Buffer, polar: PolarCoTConfig, min_pixels: float, side_weight: float = 1.0,
    near_weight: float = 1.0, near_dist: float = 1.2,
) -> jax.Array | None:  # fmt: skip
    """float [E, T] draw weights for `sample_batch`, or None where both weights are 1 (every alive frame
    alike): an alive frame weighs 1, times ``side_weight`` if only a side or rear camera sees the target
    in it (`side_view_frames`), times ``near_weight`` if it is labelled nearer than ``near_dist``
    (`near_frames`); 0 where not alive."""
    if side_weight == 1.0 and near_weight == 1.0:
        return None
    w = buffer.alive.astype(jnp.float32)
    if side_weight != 1.0:
        w = w * jnp.where(side_view_frames(buffer, polar.invalid_id, min_pixels), side_weight, 1.0)
    if near_weight != 1.0:
        w = w * jnp.where(near_frames(buffer, polar, near_dist), near_weight, 1.0)
    return w


def sample_batch(
    buffer: Buffer, key, batch: int, history: int, view_dropout: float, invalid_id: int, min_pixels: float,
    own: bool = False, weights: jax.Array | None = None,
) -> dict:  # fmt: skip
    """A tracking batch drawn on the device (the layout of `train.data.Dataset.tracking_batch`).

    Episodes are drawn in proportion to their alive frames and the frame uniformly among them (so every
    alive frame is equally likely); with ``weights`` float [E, T] (`frame_weights`; 0 where not alive)
    each frame in proportion to its weight instead.
    Frames before the episode start are masked and zero, dropped views (view 0 always kept) zero, and the
    labels those of the kept views (`polar_cot.label_of_kept_views`, the target counted seen in
    ``min_pixels``). Returns frames uint8 [B, k + 1, N, H, W, 3], frame_mask, view_mask, label,
    instruction, waypoints [B, M, 3] and camera [B, 4]; with ``own`` also tim_token int32 and
    tim_confidence float32 [B, k + 1], the learner's recorded reasoning (``<invalid>`` and 0 before the
    episode).
    """
    ep, t, view_mask = _draw(buffer, key, batch, view_dropout, weights)
    tt = t[:, None] + jnp.arange(-history, 1)[None]
    frame_mask = tt >= 0
    tc = jnp.maximum(tt, 0)
    keep = (frame_mask[:, :, None] & view_mask[:, None, :]).astype(jnp.uint8)
    label, pixels = buffer.label[ep[:, None], tc], buffer.target_pixels[ep[:, None], tc]
    kept_label = polar_cot.label_of_kept_views(label, pixels, view_mask, min_pixels, invalid_id)
    batch = {
        "frames": buffer.obs[ep[:, None], tc] * keep[..., None, None, None],
        "frame_mask": frame_mask,
        "view_mask": view_mask,
        "label": jnp.where(frame_mask, kept_label, invalid_id).astype(jnp.int32),
        "instruction": buffer.instruction[ep],
        "waypoints": buffer.waypoints[ep, t],
        "camera": buffer.camera[ep, t],
    }
    if own:
        token = buffer.token[ep[:, None], tc]
        batch["tim_token"] = jnp.where(frame_mask, token, invalid_id).astype(jnp.int32)
        batch["tim_confidence"] = jnp.where(frame_mask, buffer.confidence[ep[:, None], tc], 0.0)
    return batch


def sample_qa_batch(buffer: Buffer, key, batch: int, view_dropout: float) -> dict:
    """A question-answer batch drawn on the device (the layout of `train.data.Dataset.qa_batch`): frames
    drawn as `sample_batch` draws them, a question of a kind valid for each (`train.qa.qa_tokens`). Returns
    frames uint8 [B, N, H, W, 3] (dropped views zero), view_mask bool [B, N], tokens int32 [B, L] and
    answer_mask bool [B, L] (L = MAX_QUESTION_WORDS + MAX_ANSWER_WORDS), kind int32 [B]."""
    k_draw, k_qa = jax.random.split(key)
    ep, t, view_mask = _draw(buffer, k_draw, batch, view_dropout)
    app = buffer.appearance[ep]  # [B, Hm, 4]
    tokens, answer_mask, kind = qa_lib.qa_tokens(
        k_qa, buffer.visible[ep, t], buffer.column[ep, t], app[..., 0], app[..., 1], app[..., 2],
        app[..., 3].astype(bool), width=buffer.obs.shape[4],
        length=qa_lib.MAX_QUESTION_WORDS + qa_lib.MAX_ANSWER_WORDS,
    )  # fmt: skip
    frames = buffer.obs[ep, t] * view_mask[:, :, None, None, None].astype(jnp.uint8)
    return {"frames": frames, "view_mask": view_mask, "tokens": tokens, "answer_mask": answer_mask,
            "kind": kind}  # fmt: skip
