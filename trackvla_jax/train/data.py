"""Expert demonstrations recorded in MJX-EVT: sharded generation to disk, tracking and QA batches.

    cfg = EnvConfig(split="DT", num_views=4)
    manifest = generate(cfg, "data/dt", num_episodes=1024, key=jax.random.key(0))
    ds = Dataset("data/dt")
    batch = ds.tracking_batch(np.random.default_rng(0), batch=16, history=31, view_dropout=0.5)
    qa = ds.qa_batch(np.random.default_rng(1), batch=16)

Generation (`generate`)
-----------------------
The privileged expert (`trackvla_jax.sim.policies.expert`) plays whole episodes. A batch of ``num_worlds``
episodes is one jitted function: ``vmap(env.reset)`` and `sim.rollout.rollout` over ``steps`` control
steps, vmapped over worlds. Episode i is reset from `episode_keys` (key, i), a ``fold_in`` of the
generation key, so its contents do not depend on ``num_worlds``, the shard size or on resuming. Only one
batch is in flight; it is pulled to numpy and shards are written as they fill.

Frames: T = steps + 1. Frame t is the state after t commands: frame 0 is the reset observation, and frame
t < steps is what the expert saw when it chose command t. ``alive[t]`` = the episode was not over at frame t
and t < steps (a command was recorded from it); it is a prefix of ``length`` frames. Frame ``length`` is
the terminal state (the one the last command led to); the environment freezes a finished world, so every
later frame repeats it (padding).

A shard ``shard-00000.npz`` (zip of numpy arrays, leading axis E = the shard's episodes) holds
  per frame   obs uint8 [E, T, N, H, W, 3]; label int32 [E, T] (Polar-CoT token, ``info["label"]``);
              label_valid bool [E, T]; target_rel float32 [E, T, 2] (bearing rad, distance m);
              robot_pose float32 [E, T, 3] (world x, y, yaw); alive bool [E, T];
              camera float32 [E, T, 4] (height, hfov, offset_x, offset_y), only when the environment
              reports ``info["camera"]``;
              human_pixels int32 [E, T, N, Hm]: pixels of human slot h (segmentation body h + 1, the
              target is slot 0) in each view; human_col float32 [E, T, N, Hm]: their mean column, -1 when
              none; waypoints float32 [E, T, M=8, 3] (below).
  per episode episode int64 (global index); instruction int32 [E, 16]; shirt, pants, hat int32 [E, Hm]
              (indices into `tokenizer.COLOR_NAMES`, hat -1 = none); tall, active bool [E, Hm];
              length int32; split str; success, collision, lost, finished bool; tracking_rate float32
              (`metrics.record` of the final tracker: the expert's quality; ``finished`` is False for an
              episode cut by ``steps`` before it ended, whose record is then provisional); lookalikes
              int32; tailgater bool.

Waypoints: ``waypoints[t, j] = robot.poses_to_waypoints(pose[t], pose[min(t + 1 + j, length)])``, j < 8,
the robot's next 8 poses in its frame at t. ``pose[length]`` is the terminal pose (reached by the last
command): a horizon that runs past the episode's end repeats it, i.e. the robot stays where the episode
left it (exact for episodes that ended; for episodes cut by ``steps`` it stands in for the unrecorded
future). Waypoints of frames that are not alive are zeros.

Files are written atomically (temporary name in the same directory, fsync, ``os.replace``), shards first,
then ``manifest.json`` listing them with their size and sha256. A rerun skips every listed shard whose file
is intact (size and sha256 are checked), so a crash loses at most the shard being written; a finished
directory is a no-op. One `generate` per directory at a time.

Batches (`Dataset`)
-------------------
Both samplers draw (episode, t) uniformly among alive frames. `Dataset.tracking_batch` gives a frame
history with masks, labels and waypoints. `Dataset.qa_batch` gives question-answer token sequences about
one frame, built only from `tokenizer.VOCAB` words. A human is *visible* when its front-view pixel count is
at least the environment's Polar-CoT threshold ``label_pixel_frac * H * W``; *the person in front of you*
is the visible human whose mean column is nearest to the image centre. Kinds (`QA_KINDS`), drawn evenly
among those valid for the frame:

  attribute  (>= 1 visible) "what color shirt|pants|hat does the person in front of you wear ?"
             -> "<color> ." ("no ." for a hat when there is none).
  count      (always) "how many people are there ?" -> "<zero..eight> ." (visible humans, front view).
  match      (exactly 2 visible, their descriptions differ and their mean columns are at least
             `MATCH_MIN_SEPARATION` of the width apart) "which one matches the description of the tall
             person in the red shirt and black pants without a hat ?" -> "left ." | "right ." (the
             described one has the smaller | larger mean column). The target is described when it is one
             of the two, otherwise one of them at random. (``:`` is not a vocabulary word, hence "of".)
  yes_no     (>= 1 visible) "does the person in front of you wear a <color> shirt ?" or "... wear <color>
             pants ?" -> "yes ." | "no ." (true colour or a different one of that garment's palette, 50/50).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax._checks import check_positive_int
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim import metrics
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.policies import expert
from trackvla_jax.sim.robot import poses_to_waypoints
from trackvla_jax.sim.rollout import rollout
from trackvla_jax.tokenizer import COLOR_NAMES, PAD_ID, WordTokenizer

__all__ = [
    "MANIFEST",
    "MATCH_MIN_SEPARATION",
    "NUM_WAYPOINTS",
    "QA_KINDS",
    "Dataset",
    "Manifest",
    "describe",
    "episode_keys",
    "future_waypoints",
    "generate",
    "qa_validity",
    "random_batch",
    "sample_view_mask",
]

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
NUM_WAYPOINTS = 8
QA_KINDS = ("attribute", "count", "match", "yes_no")
MATCH_MIN_SEPARATION = 0.1  # fraction of the image width between the two mean columns of a match question
MAX_QUESTION_WORDS = 20  # the longest question (match, with a hat colour)
MAX_ANSWER_WORDS = 2

FRAME_FIELDS = (
    "obs", "label", "label_valid", "target_rel", "robot_pose", "alive", "human_pixels", "human_col",
    "waypoints",
)  # fmt: skip
OPTIONAL_FRAME_FIELDS = ("camera",)
EPISODE_FIELDS = (
    "episode", "instruction", "shirt", "pants", "hat", "tall", "active", "length", "split", "success",
    "tracking_rate", "collision", "lost", "finished", "lookalikes", "tailgater",
)  # fmt: skip

_TOK = WordTokenizer()
_SHARD_LOG = "shard %d/%d written (%d episodes, %.1f s, %.0f world-steps/s), expert SR %.2f, TR %.2f"
_NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight")


# ----------------------------------------------------------------------------------------------------
# Keys and waypoints


def _check_key(key) -> np.ndarray:
    """The raw uint32 data of a jax PRNG key (typed or legacy), for the manifest."""
    try:
        arr = jnp.asarray(key)
    except TypeError:
        arr = None
    if arr is not None and jnp.issubdtype(arr.dtype, jax.dtypes.prng_key) and arr.ndim == 0:
        return np.asarray(jax.random.key_data(arr)).astype(np.uint32)
    if arr is not None and arr.dtype == jnp.uint32 and arr.ndim == 1:
        return np.asarray(arr)
    raise ValueError(
        "key: expected one jax PRNG key (jax.random.key(seed) or jax.random.PRNGKey(seed)), got "
        f"{getattr(arr, 'dtype', type(key).__name__)} of shape {getattr(arr, 'shape', None)}"
    )


def episode_keys(key, index):
    """(reset key, act key) of episode ``index`` of a dataset generated from ``key``.

    ``index`` is an int or an int array [E] (then both keys have a leading axis [E]). ``env.reset`` of the
    reset key gives the episode's frame 0; the expert's key at step t is ``fold_in(act key, t)``.
    """
    index = np.asarray(index)
    if not np.issubdtype(index.dtype, np.integer):
        raise ValueError(
            f"index: expected an int or an int array of episode indices, got dtype {index.dtype}"
        )
    flat = jnp.asarray(index.reshape(-1), jnp.int32)
    ks = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(key, i)))(flat)  # [F, 2, ...]
    reset, act = ks[:, 0], ks[:, 1]
    return reset.reshape(*index.shape, *reset.shape[1:]), act.reshape(*index.shape, *act.shape[1:])


@functools.cache
def _waypoints_fn():
    return jax.jit(jax.vmap(jax.vmap(poses_to_waypoints)))


def future_waypoints(robot_pose, length, horizon: int = NUM_WAYPOINTS) -> np.ndarray:
    """Expert waypoints of recorded episodes (see the module docstring for the end-of-episode rule).

    Args:
      robot_pose: float [E, T, 3] world poses (x, y, yaw) of every frame.
      length: int [E] alive frames of each episode (0 <= length <= T - 1).
      horizon: M, waypoints per frame.
    Returns:
      float32 [E, T, M, 3]: ``poses_to_waypoints(pose[t], pose[min(t + 1 + j, length)])``; zeros where
      t >= length.
    """
    pose = np.asarray(robot_pose, np.float32)
    horizon = check_positive_int("horizon", horizon)
    if pose.ndim != 3 or pose.shape[-1] != 3:
        raise ValueError(f"robot_pose: expected shape [E, T, 3], got {pose.shape}")
    e, t_len = pose.shape[:2]
    length = np.asarray(length, np.int64)
    if length.shape != (e,) or np.any(length < 0) or np.any(length > t_len - 1):
        raise ValueError(
            f"length: expected int [E={e}] in [0, T - 1 = {t_len - 1}], got shape {length.shape}, "
            f"values {length.tolist()[:8]}"
        )
    idx = np.arange(t_len)[:, None] + 1 + np.arange(horizon)[None]  # [T, M]
    idx = np.minimum(idx[None], length[:, None, None])  # [E, T, M]
    future = pose[np.arange(e)[:, None, None], idx]  # [E, T, M, 3]
    out = np.asarray(_waypoints_fn()(pose, future), np.float32)
    alive = np.arange(t_len)[None] < length[:, None]
    return np.where(alive[:, :, None, None], out, 0.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# The jitted batch of episodes


@functools.cache
def _env(env_cfg: EnvConfig):
    return make_env(env_cfg)


@functools.cache
def _batch_runner(env_cfg: EnvConfig, num_worlds: int, steps: int):
    """jit((reset keys [W], act keys [W]) -> (frame records [W, T, ...], episode records [W, ...]))."""
    env = _env(env_cfg)
    policy = expert(env_cfg.robot)
    protocol = env_cfg.eval_protocol
    hm, width = env_cfg.max_humans, env_cfg.image_size
    del num_worlds  # part of the cache key: one compiled function per batch size

    def frame_record(state):
        info = state.info
        seg = info["seg"]  # [N, H, W]
        onehot = seg[..., None] == jnp.arange(1, hm + 1, dtype=seg.dtype)  # [N, H, W, Hm]
        px = jnp.sum(onehot, axis=(1, 2), dtype=jnp.int32)  # [N, Hm]
        cols = jnp.arange(width, dtype=jnp.float32)[None, None, :, None]
        col_sum = jnp.sum(jnp.where(onehot, cols, 0.0), axis=(1, 2))
        rec = {
            "obs": state.obs,
            "label": info["label"].astype(jnp.int32),
            "label_valid": info["label_valid"],
            "target_rel": info["target_rel"].astype(jnp.float32),
            "robot_pose": info["robot_pose"].astype(jnp.float32),
            "done": state.done,
            "human_pixels": px,
            "human_col": jnp.where(px > 0, col_sum / jnp.maximum(px, 1), -1.0).astype(jnp.float32),
        }
        if "camera" in info:
            rec["camera"] = jnp.asarray(info["camera"], jnp.float32)
        return rec

    def one(state, key):
        record = lambda tr: frame_record(tr.state)
        final, _, recs = rollout(env, policy, state, policy.init(state), key, steps, record)
        return final, recs

    def run(reset_keys, act_keys):
        states = jax.vmap(env.reset)(reset_keys)
        final, recs = jax.vmap(one)(states, act_keys)  # recs [W, steps, ...]
        last = jax.vmap(frame_record)(final)
        recs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[:, None]], axis=1), recs, last)
        done = recs.pop("done")  # [W, T]
        recs["alive"] = ~done & (jnp.arange(steps + 1) < steps)[None]
        record = jax.vmap(lambda m: metrics.record(protocol, m))(final.metrics)
        app = states.sim.humans.appearance
        episode = {
            "instruction": states.instruction.astype(jnp.int32),
            "shirt": app.shirt.astype(jnp.int32),
            "pants": app.pants.astype(jnp.int32),
            "hat": app.hat.astype(jnp.int32),
            "tall": app.tall,
            "active": states.sim.humans.active,
            "length": jnp.sum(recs["alive"], axis=1, dtype=jnp.int32),
            "success": record["success"],
            "tracking_rate": record["tracking_rate"].astype(jnp.float32),
            "collision": record["collision"],
            "lost": record["lost"],
            "finished": final.done,
            "lookalikes": states.sim.lookalikes.astype(jnp.int32),
            "tailgater": states.sim.tailgater,
        }
        return recs, episode

    return jax.jit(run)


# ----------------------------------------------------------------------------------------------------
# Files


def _atomic_write(path: Path, write) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file of its directory, fsync, rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - directories cannot be fsynced on some platforms
        pass


def _sha256(path: Path) -> str:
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
    frames T, label_pixel_frac, invalid label id, ...); ``env_config``: the whole config as JSON;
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
        _atomic_write(Path(out_dir) / MANIFEST, lambda f: f.write(text))

    @classmethod
    def load(cls, out_dir) -> Manifest:
        path = Path(out_dir) / MANIFEST
        if not path.is_file():
            raise FileNotFoundError(f"out_dir: no {MANIFEST} in {out_dir} (not a generated dataset)")
        try:
            d = json.loads(path.read_text())
            names = {f.name for f in dataclasses.fields(cls)}
            return cls(**{k: v for k, v in d.items() if k in names})
        except (ValueError, TypeError) as e:
            raise ValueError(f"out_dir: {path} is not a readable manifest ({e})") from e


def _new_manifest(env_cfg: EnvConfig, num_episodes, shard_episodes, steps, key_data) -> Manifest:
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
    return path.is_file() and path.stat().st_size == entry["bytes"] and _sha256(path) == entry["sha256"]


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


# ----------------------------------------------------------------------------------------------------
# Generation


def generate(
    env_cfg: EnvConfig,
    out_dir,
    num_episodes: int,
    key,
    num_worlds: int = 16,
    shard_episodes: int = 16,
    steps: int | None = None,
    progress: bool = True,
) -> Manifest:
    """Record ``num_episodes`` expert episodes of ``make_env(env_cfg)`` into shards under ``out_dir``.

    Args:
      env_cfg: the environment (split, views, image size, ...).
      out_dir: directory (created if missing); resumed if it already holds a manifest of the same
        env_cfg / num_episodes / shard_episodes / steps / key (else ValueError).
      num_episodes: E >= 1. key: jax PRNG key; episode i depends only on (key, i) (`episode_keys`).
      num_worlds: episodes simulated in parallel (one batch in flight; does not change the contents).
      shard_episodes: episodes per shard file (the last shard may hold fewer).
      steps: control steps simulated per episode (default ``env_cfg.eval_protocol.max_steps``); frames
        per episode T = steps + 1.
      progress: show a tqdm bar over episodes.
    Returns:
      The `Manifest` (also in ``out_dir/manifest.json``). Shard layout: see the module docstring.
    """
    if not isinstance(env_cfg, EnvConfig):
        raise ValueError(f"env_cfg: expected an EnvConfig, got {type(env_cfg).__name__}")
    num_episodes = check_positive_int("num_episodes", num_episodes)
    num_worlds = check_positive_int("num_worlds", num_worlds)
    shard_episodes = check_positive_int("shard_episodes", shard_episodes)
    steps = env_cfg.eval_protocol.max_steps if steps is None else check_positive_int("steps", steps)
    key_data = _check_key(key)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir: expected a directory, got the file {out}")
    out.mkdir(parents=True, exist_ok=True)

    manifest = _new_manifest(env_cfg, num_episodes, shard_episodes, steps, key_data)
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
    have = {s["index"] for s in kept}
    pending = [j for j in range(manifest.num_shards) if j not in have]
    if not pending:
        return manifest

    def shard_range(j):
        return range(j * shard_episodes, min((j + 1) * shard_episodes, num_episodes))

    todo = [i for j in pending for i in shard_range(j)]
    run = _batch_runner(env_cfg, num_worlds, steps)
    buffers: dict[int, dict[int, dict]] = {j: {} for j in pending}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc=f"expert episodes ({env_cfg.split})", unit="ep")
    t_shard = time.perf_counter()
    shard_steps = 0
    try:
        for b0 in range(0, len(todo), num_worlds):
            idx = todo[b0 : b0 + num_worlds]
            padded = np.array(idx + [idx[-1]] * (num_worlds - len(idx)), np.int32)
            t0 = time.perf_counter()
            reset_keys, act_keys = episode_keys(key, padded)
            frames, episode = jax.device_get(run(reset_keys, act_keys))
            frames["waypoints"] = future_waypoints(frames["robot_pose"], episode["length"])
            wall = time.perf_counter() - t0
            manifest.timing["wall_s"] += wall
            manifest.timing["world_steps"] += num_worlds * steps
            shard_steps += num_worlds * steps
            for w, i in enumerate(idx):
                row = {k: v[w] for k, v in {**frames, **episode}.items()}
                row["episode"] = np.int64(i)
                row["split"] = np.str_(env_cfg.split)
                buffers[i // shard_episodes][i] = row
            if bar is not None:
                bar.update(len(idx))
            for j in sorted(buffers):
                if len(buffers[j]) == len(shard_range(j)):
                    _write_shard(out, manifest, j, buffers.pop(j))
                    dt = time.perf_counter() - t_shard
                    q = manifest.shards[-1]["sums"]
                    logger.info(
                        _SHARD_LOG,
                        j + 1, manifest.num_shards, q["episodes"], dt, shard_steps / max(dt, 1e-9),
                        q["success"] / q["episodes"], q["tracking_rate"] / q["episodes"],
                    )  # fmt: skip
                    t_shard, shard_steps = time.perf_counter(), 0
    finally:
        if bar is not None:
            bar.close()
    return manifest


def _write_shard(out: Path, manifest: Manifest, index: int, rows: dict[int, dict]) -> None:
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
    _atomic_write(out / name, lambda f: np.savez_compressed(f, **arrays))
    path = out / name
    manifest.fields = fields
    manifest.shards.append(
        {
            "index": index,
            "file": name,
            "first_episode": order[0],
            "episodes": len(order),
            "bytes": path.stat().st_size,
            "sha256": _sha256(path),
            "sums": _shard_sums(arrays),
        }
    )
    manifest.save(out)


# ----------------------------------------------------------------------------------------------------
# Question answering (pure numpy)


def _color(i) -> str:
    return COLOR_NAMES[int(i)]


def describe(shirt: int, pants: int, hat: int, tall: bool) -> list[str]:
    """Words describing one human: "the tall person in the red shirt and black pants with a red hat"."""
    words = ["the", "tall" if tall else "short", "person", "in", "the", _color(shirt), "shirt", "and"]
    words += [_color(pants), "pants"]
    words += ["with", "a", _color(hat), "hat"] if hat >= 0 else ["without", "a", "hat"]
    return words


def _visible(pixels, active, threshold) -> np.ndarray:
    return (np.asarray(pixels) >= threshold) & np.asarray(active, bool)


def _front_person(visible, col, width) -> int:
    """Slot of the visible human whose mean column is nearest to the image centre (-1 if none)."""
    idx = np.nonzero(visible)[0]
    if idx.size == 0:
        return -1
    return int(idx[np.argmin(np.abs(col[idx] - (width - 1) / 2))])


def _appearance_code(shirt, pants, hat, tall):
    return ((np.asarray(shirt) * 16 + np.asarray(pants)) * 16 + np.asarray(hat) + 1) * 2 + np.asarray(tall)


def qa_validity(visible, col, code, width: int) -> np.ndarray:
    """Which question kinds (`QA_KINDS` order) are valid for each frame.

    Args:
      visible: bool [F, Hm] visible humans in the front view. col: float [F, Hm] their mean columns.
      code: int [F, Hm] appearance codes (equal iff the descriptions are equal). width: image width.
    Returns:
      bool [F, 4].
    """
    visible = np.asarray(visible, bool)
    n = visible.sum(-1)
    hm = visible.shape[-1]
    first = np.argmax(visible, -1)
    last = hm - 1 - np.argmax(visible[:, ::-1], -1)
    rows = np.arange(len(visible))
    sep = np.abs(col[rows, first] - col[rows, last]) >= MATCH_MIN_SEPARATION * width
    match = (n == 2) & (code[rows, first] != code[rows, last]) & sep
    anyone = n >= 1
    return np.stack([anyone, np.ones_like(anyone), match, anyone], -1)


def _q_attribute(rng, f) -> tuple[list[str], list[str]]:
    h = _front_person(f["visible"], f["col"], f["width"])
    garment = ("shirt", "pants", "hat")[rng.integers(3)]
    question = ["what", "color", garment, "does", "the", "person", "in", "front", "of", "you", "wear", "?"]
    value = int(f[garment][h])
    answer = "no" if value < 0 else _color(value)
    return question, [answer, "."]


def _q_count(rng, f) -> tuple[list[str], list[str]]:
    del rng
    return ["how", "many", "people", "are", "there", "?"], [_NUMBER_WORDS[int(f["visible"].sum())], "."]


def _q_match(rng, f) -> tuple[list[str], list[str]]:
    a, b = np.nonzero(f["visible"])[0][:2]
    if a == 0:
        described, other = a, b
    else:
        described, other = (a, b) if rng.integers(2) == 0 else (b, a)
    words = describe(f["shirt"][described], f["pants"][described], f["hat"][described], f["tall"][described])
    question = ["which", "one", "matches", "the", "description", "of", *words, "?"]
    side = "left" if f["col"][described] < f["col"][other] else "right"
    return question, [side, "."]


def _q_yes_no(rng, f) -> tuple[list[str], list[str]]:
    h = _front_person(f["visible"], f["col"], f["width"])
    garment = ("shirt", "pants")[rng.integers(2)]
    true = int(f[garment][h])
    yes = bool(rng.integers(2))
    if yes:
        color = true
    else:
        palette = hu.SHIRT_COLORS if garment == "shirt" else hu.PANTS_COLORS
        color = int(rng.choice(palette[palette != true]))
    lead = ["does", "the", "person", "in", "front", "of", "you", "wear"]
    tail = ["a", _color(color), "shirt", "?"] if garment == "shirt" else [_color(color), "pants", "?"]
    return lead + tail, ["yes" if yes else "no", "."]


_QA_MAKERS = (_q_attribute, _q_count, _q_match, _q_yes_no)


# ----------------------------------------------------------------------------------------------------
# Loading and sampling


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

    ``arrays`` maps the shard field names (module docstring) to arrays with a leading axis over all E
    episodes; ``manifest`` is the `Manifest`. Only complete shards listed by the manifest are loaded (a
    warning says when generation is unfinished).
    """

    def __init__(self, out_dir):
        out = Path(out_dir)
        if not out.is_dir():
            raise FileNotFoundError(f"out_dir: expected a generated dataset directory, {out} does not exist")
        self.manifest = manifest = Manifest.load(out)
        if not manifest.shards:
            raise ValueError(f"out_dir: {out} lists no complete shard yet (run generate first)")
        if not manifest.complete:
            logger.warning(
                "%s: generation unfinished, loading %d of %d shards",
                out, len(manifest.shards), manifest.num_shards,
            )  # fmt: skip
        parts = []
        for entry in sorted(manifest.shards, key=lambda s: s["index"]):
            parts.append(self._load_shard(out / entry["file"], entry, manifest))
        self.arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        env = manifest.env
        self.num_views = env["num_views"]
        self.image_size = env["image_size"]
        self.invalid_id = env["invalid_id"]
        self.visible_pixels = env["label_pixel_frac"] * self.image_size * self.image_size
        ep, t = np.nonzero(self.arrays["alive"])
        if ep.size == 0:
            raise ValueError(f"out_dir: {out} holds no alive frame to sample")
        self._alive_ep, self._alive_t = ep.astype(np.int64), t.astype(np.int64)
        a = self.arrays
        self._code = _appearance_code(a["shirt"], a["pants"], a["hat"], a["tall"])  # [E, Hm]

    @staticmethod
    def _load_shard(path: Path, entry: dict, manifest: Manifest) -> dict:
        hint = "delete it and rerun generate() with the same arguments to rewrite it"
        if not path.is_file():
            raise FileNotFoundError(f"out_dir: shard {path} listed by the manifest is missing; {hint}")
        if path.stat().st_size != entry["bytes"] or _sha256(path) != entry["sha256"]:
            raise ValueError(
                f"out_dir: shard {path} is corrupt (size or sha256 differ from the manifest); {hint}"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:
            raise ValueError(
                f"out_dir: shard {path} could not be read ({type(e).__name__}: {e}); {hint}"
            ) from e
        missing = set(FRAME_FIELDS + EPISODE_FIELDS) - set(arrays)
        env = manifest.env
        want = (entry["episodes"], manifest.frames, env["num_views"], env["image_size"], env["image_size"], 3)
        if missing or arrays["obs"].shape != want:
            raise ValueError(
                f"out_dir: shard {path} does not match the manifest (missing fields {sorted(missing)}, "
                f"obs shape {arrays.get('obs', np.empty(0)).shape}, expected {want}); {hint}"
            )
        return arrays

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

    def _visible(self, ep, t):
        """visible bool [F, Hm], col float32 [F, Hm] of the front view of frames (ep, t)."""
        a = self.arrays
        vis = _visible(a["human_pixels"][ep, t, 0], a["active"][ep], self.visible_pixels)
        return vis, a["human_col"][ep, t, 0]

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
          label int32 [B, K]: Polar-CoT tokens of the slots (the invalid id for empty slots).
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
        label = np.where(frame_mask, a["label"][ep[:, None], tc], self.invalid_id).astype(np.int32)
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
        """A batch of question-answer samples about single recorded frames (kinds: module docstring).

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
        vis, col = self._visible(ep, t)
        valid = qa_validity(vis, col, self._code[ep], self.image_size)
        kind = np.argmax(np.where(valid, rng.random(valid.shape), -1.0), -1).astype(np.int32)
        total = question_len + answer_len
        tokens = np.full((batch, total), PAD_ID, np.int32)
        answer_mask = np.zeros((batch, total), bool)
        for b in range(batch):
            e = ep[b]
            facts = {
                "visible": vis[b],
                "col": col[b],
                "width": self.image_size,
                "shirt": a["shirt"][e],
                "pants": a["pants"][e],
                "hat": a["hat"][e],
                "tall": a["tall"][e],
            }
            q, ans = _QA_MAKERS[kind[b]](rng, facts)
            ids = [_TOK.id(w) for w in q + ans]
            tokens[b, : len(ids)] = ids
            answer_mask[b, len(q) : len(ids)] = True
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
        vis, col = self._visible(ep, t)
        valid = qa_validity(vis, col, self._code[ep], self.image_size)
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
        length = MAX_QUESTION_WORDS + MAX_ANSWER_WORDS + 2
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
