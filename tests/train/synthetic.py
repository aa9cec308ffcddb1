"""A synthetic dataset written through the real shard writer (no simulation), for sampler and loop tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from trackvla_jax.sim.env import EnvConfig
from trackvla_jax.train.data import Dataset
from trackvla_jax.train.record import future_waypoints
from trackvla_jax.train.shards import new_manifest, write_shard


def write_synthetic(out, *, episodes=3, frames=12, views=3, size=16, humans=4, lengths=None, seed=0):
    """A dataset of random frames and labels (no simulation) in ``out``; returns its `Dataset`.

    Frames are never 0 (zeros mark padding in batches); episode i has ``lengths[i]`` alive frames. A label
    is ``<invalid>`` where the views show the target (slot 0) in fewer pixels than the label's rule asks.
    """
    rng = np.random.default_rng(seed)
    Path(out).mkdir(parents=True, exist_ok=True)
    cfg = EnvConfig(num_views=views, image_size=size, max_humans=humans)
    manifest = new_manifest(cfg, episodes, episodes, frames - 1, np.zeros(2, np.uint32))
    lengths = np.asarray(lengths if lengths is not None else [frames - 1] * episodes, np.int32)
    pose = rng.normal(size=(episodes, frames, 3)).astype(np.float32)
    rows = {}
    for i in range(episodes):
        px = rng.integers(0, 20, (frames, views, humans)).astype(np.int32)
        seen = px[:, :, 0].sum(-1) >= cfg.label_pixels
        rows[i] = {
            "obs": rng.integers(1, 256, (frames, views, size, size, 3), dtype=np.uint8),
            "label": np.where(seen, rng.integers(0, 1800, frames), 1800).astype(np.int32),
            "label_valid": seen,
            "target_rel": np.zeros((frames, 2), np.float32),
            "robot_pose": pose[i],
            "alive": np.arange(frames) < lengths[i],
            "human_pixels": px,
            "human_col": rng.uniform(0, size - 1, (frames, views, humans)).astype(np.float32),
            "waypoints": future_waypoints(pose[i : i + 1], lengths[i : i + 1])[0],
            "episode": np.int64(i),
            "instruction": np.full(16, i + 2, np.int32),
            "shirt": (np.arange(humans) % 11).astype(np.int32),
            "pants": ((np.arange(humans) + 5) % 11).astype(np.int32),
            "hat": np.where(np.arange(humans) % 2 == 0, -1, 1).astype(np.int32),
            "tall": np.arange(humans) % 2 == 0,
            "active": np.ones(humans, bool),
            "length": lengths[i],
            "split": np.str_("STT"),
            "success": np.bool_(True),
            "tracking_rate": np.float32(1.0),
            "collision": np.bool_(False),
            "lost": np.bool_(False),
            "finished": np.bool_(True),
            "lookalikes": np.int32(0),
            "tailgater": np.bool_(False),
        }
    write_shard(out, manifest, 0, rows)
    return Dataset(out)
