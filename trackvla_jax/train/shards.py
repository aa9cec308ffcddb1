"""The on-disk store of recorded episodes: ``shard-00000.npz`` files listed by ``manifest.json``.

    manifest, arrays = read_store("data/dt")      # every complete shard, concatenated over episodes

A shard is a zip of numpy arrays whose leading axis E is the shard's episodes (T = steps + 1 frames):
  per frame   obs uint8 [E, T, N, H, W, 3]; label int32 [E, T] (Polar-CoT token); label_valid bool [E, T];
              target_rel float32 [E, T, 2] (bearing rad, distance m); robot_pose float32 [E, T, 3] (world
              x, y, yaw); alive bool [E, T]; camera float32 [E, T, 4] (height, hfov, offset_x, offset_y),
              only when the environment reports it; human_pixels int32 [E, T, N, Hm]: pixels of human slot
              h (the target is slot 0) in each view; human_col float32 [E, T, N, Hm]: their mean column, -1
              when none; waypoints float32 [E, T, M=8, 3] (`record.future_waypoints`).
  per episode episode int64 (global index); instruction int32 [E, 16]; shirt, pants, hat int32 [E, Hm]
              (indices into `tokenizer.COLOR_NAMES`, hat -1 = none); tall, active bool [E, Hm]; length
              int32; split str; success, collision, lost, finished bool; tracking_rate float32 (the
              expert's `metrics.record`); lookalikes int32; tailgater bool.

Files are written atomically (`atomic.atomic_write`), shards first, then the manifest listing each with
its size and sha256; a shard counts only while both match.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from pathlib import Path

import numpy as np

from trackvla_jax.sim.env import EnvConfig
from trackvla_jax.train.atomic import atomic_write

__all__ = [
    "EPISODE_FIELDS",
    "FRAME_FIELDS",
    "MANIFEST",
    "NUM_WAYPOINTS",
    "Manifest",
    "new_manifest",
    "open_store",
    "read_store",
    "sha256",
    "write_shard",
]

logger = logging.getLogger(__name__)

FORMAT_VERSION = 2  # 2: the summary records label_pixels (the label rule's threshold)
MANIFEST = "manifest.json"
NUM_WAYPOINTS = 8

FRAME_FIELDS = (
    "obs", "label", "label_valid", "target_rel", "robot_pose", "alive", "human_pixels", "human_col",
    "waypoints",
)  # fmt: skip
OPTIONAL_FRAME_FIELDS = ("camera",)
EPISODE_FIELDS = (
    "episode", "instruction", "shirt", "pants", "hat", "tall", "active", "length", "split", "success",
    "tracking_rate", "collision", "lost", "finished", "lookalikes", "tailgater",
)  # fmt: skip

_REWRITE_HINT = "delete it and rerun generate() with the same arguments to rewrite it"


def sha256(path: Path) -> str:
    """Hex sha256 of the file at ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def _jsonable(cfg: EnvConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=repr))


@dataclasses.dataclass
class Manifest:
    """The contents of ``manifest.json``.

    ``env``: summary of the generating `EnvConfig` (split, num_views, image_size, max_humans, steps,
    frames T, label_pixel_frac and label_pixels, invalid label id, ...); ``env_config``: the whole config;
    ``key``: the generation key's uint32 data; ``shards``: one entry per complete shard (index, file,
    first_episode, episodes, bytes, sha256, and sums for the quality statistics); ``fields``: the array
    names of a shard; ``timing``: cumulative generation wall time and world-steps.
    """

    env: dict
    env_config: dict
    num_episodes: int
    shard_episodes: int
    steps: int
    key: list
    shards: list = dataclasses.field(default_factory=list)
    fields: list = dataclasses.field(default_factory=list)
    timing: dict = dataclasses.field(default_factory=lambda: {"wall_s": 0.0, "world_steps": 0})
    version: int = FORMAT_VERSION

    @property
    def num_shards(self) -> int:
        return math.ceil(self.num_episodes / self.shard_episodes)

    @property
    def complete(self) -> bool:
        return sorted(s["index"] for s in self.shards) == list(range(self.num_shards))

    @property
    def frames(self) -> int:
        return self.steps + 1

    def pending(self) -> list[int]:
        """Indices of the shards not listed yet, ascending."""
        have = {s["index"] for s in self.shards}
        return [j for j in range(self.num_shards) if j not in have]

    def episodes_of(self, index: int) -> range:
        """Global episode indices of shard ``index`` (the last shard may hold fewer)."""
        return range(index * self.shard_episodes, min((index + 1) * self.shard_episodes, self.num_episodes))

    def quality(self) -> dict:
        """{split: expert SR / TR / CR / lost / finished means, mean length, invalid-label fraction}."""
        tot = {}
        for s in self.shards:
            for k, v in s["sums"].items():
                tot[k] = tot.get(k, 0) + v
        n = max(tot.get("episodes", 0), 1)
        frames = max(tot.get("alive_frames", 0), 1)
        stats = {
            "episodes": tot.get("episodes", 0),
            "alive_frames": tot.get("alive_frames", 0),
            "success": tot.get("success", 0) / n,
            "tracking_rate": tot.get("tracking_rate", 0.0) / n,
            "collision": tot.get("collision", 0) / n,
            "lost": tot.get("lost", 0) / n,
            "finished": tot.get("finished", 0) / n,
            "mean_length": tot.get("alive_frames", 0) / n,
            "invalid_label_frac": tot.get("invalid_labels", 0) / frames,
        }
        return {self.env["split"]: stats}

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["shards"] = sorted(d["shards"], key=lambda s: s["index"])
        d["complete"] = self.complete
        d["quality"] = self.quality()
        return d

    def save(self, out_dir) -> None:
        text = json.dumps(self.to_dict(), indent=1).encode()
        atomic_write(Path(out_dir) / MANIFEST, lambda f: f.write(text))

    @classmethod
    def load(cls, out_dir) -> Manifest:
        path = Path(out_dir) / MANIFEST
        if not path.is_file():
            raise FileNotFoundError(f"out_dir: no {MANIFEST} in {out_dir} (not a generated dataset)")
        try:
            d = json.loads(path.read_text())
            names = {f.name for f in dataclasses.fields(cls)}
            manifest = cls(**{k: v for k, v in d.items() if k in names})
        except (ValueError, TypeError) as e:
            raise ValueError(f"out_dir: {path} is not a readable manifest ({e})") from e
        if manifest.version != FORMAT_VERSION:
            raise ValueError(
                f"out_dir: {path} is of format version {manifest.version}, this code reads version "
                f"{FORMAT_VERSION}; {_REWRITE_HINT}"
            )
        return manifest


def new_manifest(env_cfg: EnvConfig, num_episodes, shard_episodes, steps, key_data) -> Manifest:
    """The manifest of a dataset not recorded yet (no shards); ``key_data``: the key's uint32 data."""
    env = {
        "split": env_cfg.split,
        "num_views": env_cfg.num_views,
        "image_size": env_cfg.image_size,
        "max_humans": env_cfg.max_humans,
        "protocol": env_cfg.protocol,
        "hfov": env_cfg.hfov,
        "camera_height": env_cfg.camera_height,
        "camera_jitter": repr(getattr(env_cfg, "camera_jitter", None)),
        "label_pixel_frac": env_cfg.label_pixel_frac,
        "label_pixels": env_cfg.label_pixels,
        "invalid_id": env_cfg.polar.invalid_id,
        "steps": steps,
        "frames": steps + 1,
        "num_waypoints": NUM_WAYPOINTS,
    }
    return Manifest(
        env=env,
        env_config=_jsonable(env_cfg),
        num_episodes=num_episodes,
        shard_episodes=shard_episodes,
        steps=steps,
        key=[int(x) for x in key_data.ravel()],
    )


def _check_resume(old: Manifest, new: Manifest, out_dir) -> None:
    for name in ("version", "env_config", "num_episodes", "shard_episodes", "steps", "key"):
        a, b = getattr(old, name), getattr(new, name)
        if a != b:
            raise ValueError(
                f"out_dir: {out_dir} holds a dataset generated with a different {name} ({a!r}, now {b!r}); "
                "use the same arguments to resume it, or another directory"
            )


def _intact(out_dir: Path, entry: dict) -> bool:
    path = out_dir / entry["file"]
    return path.is_file() and path.stat().st_size == entry["bytes"] and sha256(path) == entry["sha256"]


def open_store(out: Path, manifest: Manifest) -> Manifest:
    """The manifest to continue in directory ``out``: ``manifest`` for a new store, else the stored one.

    A stored manifest must have been written with the same arguments (else ValueError naming the first
    that differs). Temporary files left by a crash are deleted, and shards whose file is missing or
    damaged (size or sha256) are dropped from the listing, so `Manifest.pending` includes them again.
    """
    if (out / MANIFEST).exists():
        old = Manifest.load(out)
        _check_resume(old, manifest, out)
        manifest = old
    for stale in out.glob(".*.tmp"):  # temporary files left by a crash mid-write
        stale.unlink()
    kept = [s for s in manifest.shards if _intact(out, s)]
    if len(kept) != len(manifest.shards):
        lost = sorted({s["file"] for s in manifest.shards} - {s["file"] for s in kept})
        logger.warning("rewriting %d missing or damaged shard(s): %s", len(lost), ", ".join(lost))
    manifest.shards = kept
    return manifest


def _shard_sums(arrays: dict) -> dict:
    alive = arrays["alive"]
    return {
        "episodes": len(arrays["episode"]),
        "alive_frames": int(alive.sum()),
        "invalid_labels": int((alive & ~arrays["label_valid"]).sum()),
        "success": int(arrays["success"].sum()),
        "tracking_rate": float(arrays["tracking_rate"].astype(np.float64).sum()),
        "collision": int(arrays["collision"].sum()),
        "lost": int(arrays["lost"].sum()),
        "finished": int(arrays["finished"].sum()),
    }


def write_shard(out: Path, manifest: Manifest, index: int, rows: dict[int, dict]) -> None:
    """Write shard ``index`` from ``rows`` ({episode: {field: array}}), list it and save the manifest."""
    order = sorted(rows)
    names = list(rows[order[0]])
    arrays = {k: np.stack([rows[i][k] for i in order]) for k in names}
    fields = sorted(arrays)
    if manifest.fields and manifest.fields != fields:
        raise ValueError(
            f"env_cfg: the environment now reports fields {fields}, the dataset's earlier shards "
            f"{manifest.fields}; regenerate into a new directory"
        )
    name = _shard_name(index)
    atomic_write(out / name, lambda f: np.savez_compressed(f, **arrays))
    path = out / name
    manifest.fields = fields
    manifest.shards.append(
        {
            "index": index,
            "file": name,
            "first_episode": order[0],
            "episodes": len(order),
            "bytes": path.stat().st_size,
            "sha256": sha256(path),
            "sums": _shard_sums(arrays),
        }
    )
    manifest.save(out)


def _read_shard(path: Path, entry: dict, manifest: Manifest) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"out_dir: shard {path} listed by the manifest is missing; {_REWRITE_HINT}")
    if path.stat().st_size != entry["bytes"] or sha256(path) != entry["sha256"]:
        raise ValueError(
            f"out_dir: shard {path} is corrupt (size or sha256 differ from the manifest); {_REWRITE_HINT}"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(
            f"out_dir: shard {path} could not be read ({type(e).__name__}: {e}); {_REWRITE_HINT}"
        ) from e
    missing = set(FRAME_FIELDS + EPISODE_FIELDS) - set(arrays)
    env = manifest.env
    want = (entry["episodes"], manifest.frames, env["num_views"], env["image_size"], env["image_size"], 3)
    if missing or arrays["obs"].shape != want:
        raise ValueError(
            f"out_dir: shard {path} does not match the manifest (missing fields {sorted(missing)}, "
            f"obs shape {arrays.get('obs', np.empty(0)).shape}, expected {want}); {_REWRITE_HINT}"
        )
    return arrays


def read_store(out_dir) -> tuple[Manifest, dict]:
    """(manifest, arrays): every complete shard listed in ``out_dir``, concatenated over episodes.

    ``arrays`` maps the shard fields (module docstring) to arrays with a leading axis over all E episodes,
    in shard order. A warning says when generation is unfinished; a missing or corrupt shard raises.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"out_dir: expected a generated dataset directory, {out} does not exist")
    manifest = Manifest.load(out)
    if not manifest.shards:
        raise ValueError(f"out_dir: {out} lists no complete shard yet (run generate first)")
    if not manifest.complete:
        logger.warning(
            "%s: generation unfinished, loading %d of %d shards",
            out, len(manifest.shards), manifest.num_shards,
        )  # fmt: skip
    parts = []
    for entry in sorted(manifest.shards, key=lambda s: s["index"]):
        parts.append(_read_shard(out / entry["file"], entry, manifest))
    return manifest, {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
