"""Recorded episodes in RAM (`Dataset`) and the training batches drawn from them.

    ds = Dataset("data/dt")                     # a directory written by `record.generate`
    batch = ds.tracking_batch(np.random.default_rng(0), batch=16, history=31, view_dropout=0.5)
    qa = ds.qa_batch(np.random.default_rng(1), batch=16)

Both samplers draw (episode, t) uniformly among alive frames. `Dataset.tracking_batch` gives a frame
history with masks, labels and waypoints; `Dataset.qa_batch` gives question-answer token sequences about
one frame (`train.qa`). `random_batch` makes a batch of the same layout from random numbers.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from trackvla_jax._checks import check_positive_int
from trackvla_jax.polar_cot import label_of_kept_views
from trackvla_jax.tokenizer import PAD_ID
from trackvla_jax.train.qa import (
    MAX_ANSWER_WORDS,
    MAX_QUESTION_WORDS,
    QA_KINDS,
    appearance_code,
    qa_tokens,
    qa_validity,
    visible_humans,
)
from trackvla_jax.train.shards import read_store

__all__ = ["RANDOM_QA_LEN", "Dataset", "random_batch", "sample_view_mask"]

RANDOM_QA_LEN = MAX_QUESTION_WORDS + MAX_ANSWER_WORDS + 2  # tokens of a `random_batch` QA sample


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator (np.random.default_rng(seed)), got {rng!r}")


def _check_prob(name: str, p) -> float:
    if isinstance(p, bool) or not isinstance(p, int | float | np.floating) or not 0.0 <= p <= 1.0:
        raise ValueError(f"{name}: expected a probability in [0, 1], got {p!r}")
    return float(p)


def sample_view_mask(rng: np.random.Generator, batch: int, num_views: int, dropout: float) -> np.ndarray:
    """bool [batch, num_views]: view 0 (front) always kept, each other view dropped with prob ``dropout``."""
    _check_rng(rng)
    batch = check_positive_int("batch", batch)
    num_views = check_positive_int("num_views", num_views)
    dropout = _check_prob("view_dropout", dropout)
    keep = rng.random((batch, num_views)) >= dropout
    keep[:, 0] = True
    return keep


class Dataset:
    """All shards of a generated directory in RAM (numpy), with the training samplers.

    ``arrays`` maps the shard field names (`train.shards`) to arrays with a leading axis over all E
    episodes; ``manifest`` is the `shards.Manifest`. Only complete shards listed by the manifest are loaded
    (a warning says when generation is unfinished).
    """

    def __init__(self, out_dir):
        self.manifest, self.arrays = read_store(out_dir)
        env = self.manifest.env
        self.num_views = env["num_views"]
        self.image_size = env["image_size"]
        self.invalid_id = env["invalid_id"]
        self.label_pixels = env["label_pixels"]  # `EnvConfig.label_pixels` of the generating config
        ep, t = np.nonzero(self.arrays["alive"])
        if ep.size == 0:
            raise ValueError(f"out_dir: {Path(out_dir)} holds no alive frame to sample")
        self._alive_ep, self._alive_t = ep.astype(np.int64), t.astype(np.int64)
        a = self.arrays
        self._code = np.asarray(appearance_code(a["shirt"], a["pants"], a["hat"], a["tall"]))  # [E, Hm]

    # -- properties ---------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return int(self.arrays["obs"].shape[0])

    @property
    def num_frames(self) -> int:
        """Alive frames (the sampling population)."""
        return int(self._alive_ep.size)

    def _sample(self, rng, batch):
        pick = rng.integers(0, self._alive_ep.size, batch)
        return self._alive_ep[pick].astype(np.int32), self._alive_t[pick].astype(np.int32)

    def visible(self, ep, t):
        """visible bool [F, Hm], col float32 [F, Hm] of the front view of frames (ep, t)."""
        a = self.arrays
        vis = visible_humans(a["human_pixels"][ep, t, 0], a["active"][ep], self.label_pixels)
        return np.asarray(vis), a["human_col"][ep, t, 0]

    # -- samplers -----------------------------------------------------------------------------------
    def tracking_batch(
        self, rng: np.random.Generator, batch: int, history: int, view_dropout: float = 0.0
    ) -> dict:
        """A batch for the tracking (waypoint + Polar-CoT) loss, frames (episode, t) uniform over alive ones.

        Returns numpy arrays (K = history + 1 slots, oldest first, the last one is frame t):
          frames uint8 [B, K, N, H, W, 3]: frames t - history .. t; empty slots (t - i < 0) and dropped
            views are zeros.
          frame_mask bool [B, K]: False for empty slots (the last is always True).
          view_mask bool [B, N]: view 0 always True, the others dropped with prob ``view_dropout``.
          label int32 [B, K]: Polar-CoT tokens of the slots (the invalid id for empty slots), those of the
            kept views (`polar_cot.label_of_kept_views` over the target's recorded pixels per view).
          instruction int32 [B, 16]; waypoints float32 [B, 8, 3] at t; episode int32 [B]; t int32 [B];
          camera float32 [B, 4] at t when the dataset recorded it.
        """
        _check_rng(rng)
        batch = check_positive_int("batch", batch)
        history = check_positive_int("history", history, minimum=0)
        view_dropout = _check_prob("view_dropout", view_dropout)
        a = self.arrays
        ep, t = self._sample(rng, batch)
        tt = t[:, None] + np.arange(-history, 1)[None]  # [B, K]
        frame_mask = tt >= 0
        tc = np.maximum(tt, 0)
        view_mask = sample_view_mask(rng, batch, self.num_views, view_dropout)
        keep = (frame_mask[:, :, None] & view_mask[:, None, :]).astype(np.uint8)
        frames = a["obs"][ep[:, None], tc] * keep[..., None, None, None]
        pixels = a["human_pixels"][ep[:, None], tc, :, 0]  # slot 0 is the target
        label = label_of_kept_views(
            a["label"][ep[:, None], tc], pixels, view_mask, self.label_pixels, self.invalid_id
        )
        label = np.where(frame_mask, label, self.invalid_id).astype(np.int32)
        out = {
            "frames": frames,
            "frame_mask": frame_mask,
            "view_mask": view_mask,
            "label": label,
            "instruction": a["instruction"][ep],
            "waypoints": a["waypoints"][ep, t],
            "episode": ep,
            "t": t,
        }
        if "camera" in a:
            out["camera"] = a["camera"][ep, t]
        return out

    def qa_batch(
        self,
        rng: np.random.Generator,
        batch: int,
        question_len: int = 24,
        answer_len: int = 4,
        view_dropout: float = 0.0,
    ) -> dict:
        """A batch of question-answer samples about single recorded frames (kinds: `train.qa`).

        Returns numpy arrays (L = question_len + answer_len):
          frames uint8 [B, N, H, W, 3] (dropped views zeroed); view_mask bool [B, N];
          tokens int32 [B, L]: question word ids, then answer word ids, then <pad> (0);
          answer_mask bool [B, L]: True exactly at the answer tokens (token j is predicted from j - 1);
          kind int32 [B] index into `QA_KINDS`; episode int32 [B]; t int32 [B].
        """
        _check_rng(rng)
        batch = check_positive_int("batch", batch)
        question_len = check_positive_int("question_len", question_len, minimum=MAX_QUESTION_WORDS)
        answer_len = check_positive_int("answer_len", answer_len, minimum=MAX_ANSWER_WORDS)
        view_dropout = _check_prob("view_dropout", view_dropout)
        a = self.arrays
        ep, t = self._sample(rng, batch)
        vis, col = self.visible(ep, t)
        key = jax.random.PRNGKey(int(rng.integers(2**31 - 1)))
        apps = (a["shirt"][ep], a["pants"][ep], a["hat"][ep], a["tall"][ep])
        out = qa_tokens(key, vis, col, *apps, width=self.image_size, length=question_len + answer_len)
        tokens, answer_mask, kind = (np.asarray(x) for x in out)
        view_mask = sample_view_mask(rng, batch, self.num_views, view_dropout)
        frames = a["obs"][ep, t] * view_mask[:, :, None, None, None].astype(np.uint8)
        return {
            "frames": frames,
            "view_mask": view_mask,
            "tokens": tokens,
            "answer_mask": answer_mask,
            "kind": kind,
            "episode": ep,
            "t": t,
        }

    def stats(self) -> dict:
        """Counts over the loaded data: episodes, frames (all / alive), invalid-label fraction of alive
        frames, alive frames for which each question kind is valid (``qa_kinds``), the expert's quality."""
        ep, t = self._alive_ep, self._alive_t
        vis, col = self.visible(ep, t)
        valid = np.asarray(qa_validity(vis, col, self._code[ep], self.image_size))
        a = self.arrays
        return {
            "episodes": self.num_episodes,
            "frames": int(a["alive"].size),
            "alive_frames": self.num_frames,
            "invalid_label_frac": float(np.mean(~a["label_valid"][ep, t])),
            "qa_kinds": {k: int(valid[:, i].sum()) for i, k in enumerate(QA_KINDS)},
            "expert": {
                "success": float(np.mean(a["success"])),
                "tracking_rate": float(np.mean(a["tracking_rate"])),
                "finished": float(np.mean(a["finished"])),
            },
        }


def random_batch(cfg, rng: np.random.Generator, batch: int = 4, qa: int = 4) -> dict:
    """A training batch of random content shaped for ``cfg`` (a `RunConfig`), for tests and benchmarks.

    It holds the cases a real batch has: in row 0 the episode starts inside the window (masked history
    slots), in row 1 the target is ``<invalid>`` throughout the history. ``qa=0`` leaves out the QA part.
    """
    _check_rng(rng)
    m = cfg.model
    k, n, s = m.history, m.num_views, m.image_size
    frame_mask = np.ones((batch, k + 1), bool)
    frame_mask[0, : k // 2 + 1] = False
    labels = rng.integers(0, m.polar.vocab_size, (batch, k + 1)).astype(np.int32)
    if batch > 1:
        labels[1, :-1] = m.polar.invalid_id
    instr = np.zeros((batch, m.instruction_len), np.int32)
    instr[:, : min(10, m.instruction_len)] = rng.integers(
        2, m.text_vocab, (batch, min(10, m.instruction_len))
    )
    out = {
        "track": {
            "frames": rng.integers(0, 256, (batch, k + 1, n, s, s, 3), dtype=np.uint8),
            "frame_mask": frame_mask,
            "view_mask": np.ones((batch, n), bool),
            "label": labels,
            "instruction": instr,
            "waypoints": (0.3 * rng.normal(size=(batch, m.num_waypoints, 3))).astype(np.float32),
        }
    }
    if qa:
        length = RANDOM_QA_LEN
        tokens = rng.integers(2, m.text_vocab, (qa, length)).astype(np.int32)
        tokens[:, -1] = PAD_ID
        answer = np.zeros((qa, length), bool)
        answer[:, -3:-1] = True
        out["qa"] = {
            "frames": rng.integers(0, 256, (qa, n, s, s, 3), dtype=np.uint8),
            "view_mask": np.ones((qa, n), bool),
            "tokens": tokens,
            "answer_mask": answer,
        }
    return out
