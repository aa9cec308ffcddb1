"""Expert demonstrations recorded in MJX-EVT and written to a shard store (`train.shards`).

    cfg = EnvConfig(split="DT", num_views=4)
    manifest = generate(cfg, "data/dt", num_episodes=1024, key=jax.random.key(0))

The privileged expert (`sim.policies.expert`) plays ``num_worlds`` episodes at a time in one jitted
function (``vmap(env.reset)``, then `sim.rollout.rollout` over ``steps`` control steps). Episode i is reset
from `episode_keys` (key, i), so its contents depend neither on ``num_worlds``, nor on the shard size, nor
on resuming. Frame t (T = steps + 1) is the state after t commands; ``alive[t]``: the episode was not over
at frame t and t < steps, a prefix of ``length`` frames. Frame ``length`` is the terminal state, and the
frozen world repeats it in every later frame. A rerun skips the intact shards; one `generate` per
directory at a time.
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax._checks import check_positive_int
from trackvla_jax.sim import metrics
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.policies import expert
from trackvla_jax.sim.robot import poses_to_waypoints
from trackvla_jax.sim.rollout import rollout
from trackvla_jax.train.shards import NUM_WAYPOINTS, Manifest, new_manifest, open_store, write_shard

__all__ = ["episode_keys", "future_waypoints", "generate", "generate_run", "human_pixels"]

logger = logging.getLogger(__name__)

_SHARD_LOG = "shard %d/%d written (%d episodes, %.1f s, %.0f world-steps/s), expert SR %.2f, TR %.2f"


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
    """Expert waypoints of recorded episodes: the robot's next ``horizon`` poses in its frame at t.

    ``pose[length]`` is the terminal pose (reached by the last command): a horizon that runs past the
    episode's end repeats it, i.e. the robot stays where the episode left it (exact for episodes that
    ended; for episodes cut by ``steps`` it stands in for the unrecorded future).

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


def human_pixels(seg, num_humans: int, width: int):
    """(pixels int32 [N, Hm], mean column float32 [N, Hm], -1 where none) of each human slot in each view
    of a segmentation ``seg`` [N, H, W] (human h is label h + 1): the facts a question is asked about."""
    onehot = seg[..., None] == jnp.arange(1, num_humans + 1, dtype=seg.dtype)  # [N, H, W, Hm]
    px = jnp.sum(onehot, axis=(1, 2), dtype=jnp.int32)
    cols = jnp.arange(width, dtype=jnp.float32)[None, None, :, None]
    col_sum = jnp.sum(jnp.where(onehot, cols, 0.0), axis=(1, 2))
    return px, jnp.where(px > 0, col_sum / jnp.maximum(px, 1), -1.0).astype(jnp.float32)


def _frame_record(state, num_humans: int, width: int) -> dict:
    """The per-frame fields of one environment state (``done`` in place of ``alive``)."""
    info = state.info
    px, col = human_pixels(info["seg"], num_humans, width)
    rec = {
        "obs": state.obs,
        "label": info["label"].astype(jnp.int32),
        "label_valid": info["label_valid"],
        "target_rel": info["target_rel"].astype(jnp.float32),
        "robot_pose": info["robot_pose"].astype(jnp.float32),
        "done": state.done,
        "human_pixels": px,
        "human_col": col,
    }
    if "camera" in info:
        rec["camera"] = jnp.asarray(info["camera"], jnp.float32)
    return rec


def _episode_record(protocol, states, final, alive) -> dict:
    """The per-episode fields of worlds reset to ``states`` and ended in ``final`` ([W] leading axes)."""
    record = jax.vmap(lambda m: metrics.record(protocol, m))(final.metrics)
    app = states.sim.humans.appearance
    return {
        "instruction": states.instruction.astype(jnp.int32),
        "shirt": app.shirt.astype(jnp.int32),
        "pants": app.pants.astype(jnp.int32),
        "hat": app.hat.astype(jnp.int32),
        "tall": app.tall,
        "active": states.sim.humans.active,
        "length": jnp.sum(alive, axis=1, dtype=jnp.int32),
        "success": record["success"],
        "tracking_rate": record["tracking_rate"].astype(jnp.float32),
        "collision": record["collision"],
        "lost": record["lost"],
        "finished": final.done,
        "lookalikes": states.sim.lookalikes.astype(jnp.int32),
        "tailgater": states.sim.tailgater,
    }


@functools.cache
def _batch_runner(env_cfg: EnvConfig, num_worlds: int, steps: int):
    """jit((reset keys [W], act keys [W]) -> (frame records [W, T, ...], episode records [W, ...]))."""
    env = _env(env_cfg)
    policy = expert(env_cfg.robot)
    frame_record = functools.partial(_frame_record, num_humans=env_cfg.max_humans, width=env_cfg.image_size)
    del num_worlds  # part of the cache key: one compiled function per batch size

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
        return recs, _episode_record(env_cfg.eval_protocol, states, final, recs["alive"])

    return jax.jit(run)


# ----------------------------------------------------------------------------------------------------
# Generation


def generate_run(cfg, out_dir, progress: bool = True) -> Manifest:
    """`generate` for run config ``cfg`` (a `configs.RunConfig`): ``cfg.data``'s episodes, seed, worlds, shard
    size and steps in the run's environment (`agent.env_config`, camera randomisation as configured)."""
    from trackvla_jax import agent

    d = cfg.data
    return generate(
        agent.env_config(cfg), out_dir, d.episodes, jax.random.PRNGKey(d.seed), num_worlds=d.worlds,
        shard_episodes=d.shard_episodes, steps=d.steps, progress=progress,
    )  # fmt: skip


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
      The `Manifest` (also in ``out_dir/manifest.json``). Shard layout: `trackvla_jax.train.shards`.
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
    manifest = open_store(out, new_manifest(env_cfg, num_episodes, shard_episodes, steps, key_data))
    pending = manifest.pending()
    if pending:
        _record_shards(env_cfg, out, manifest, pending, key, num_worlds, progress)
    return manifest


def _record_batch(run, key, idx: list[int], num_worlds: int, manifest: Manifest, split: str) -> dict:
    """{episode: row} of the episodes ``idx`` (at most ``num_worlds``), simulated as one batch."""
    padded = np.array(idx + [idx[-1]] * (num_worlds - len(idx)), np.int32)
    t0 = time.perf_counter()
    reset_keys, act_keys = episode_keys(key, padded)
    frames, episode = jax.device_get(run(reset_keys, act_keys))
    frames["waypoints"] = future_waypoints(frames["robot_pose"], episode["length"])
    manifest.timing["wall_s"] += time.perf_counter() - t0
    manifest.timing["world_steps"] += num_worlds * manifest.steps
    rows = {}
    for w, i in enumerate(idx):
        row = {k: v[w] for k, v in {**frames, **episode}.items()}
        row["episode"] = np.int64(i)
        row["split"] = np.str_(split)
        rows[i] = row
    return rows


def _log_shard(manifest: Manifest, index: int, seconds: float, world_steps: int) -> None:
    q = manifest.shards[-1]["sums"]
    logger.info(
        _SHARD_LOG,
        index + 1, manifest.num_shards, q["episodes"], seconds, world_steps / max(seconds, 1e-9),
        q["success"] / q["episodes"], q["tracking_rate"] / q["episodes"],
    )  # fmt: skip


def _record_shards(
    env_cfg: EnvConfig, out: Path, manifest: Manifest, pending: list[int], key, num_worlds: int, progress
) -> None:
    """Simulate the episodes of shards ``pending`` batch by batch; write each shard as soon as it fills."""
    todo = [i for j in pending for i in manifest.episodes_of(j)]
    run = _batch_runner(env_cfg, num_worlds, manifest.steps)
    buffers: dict[int, dict[int, dict]] = {j: {} for j in pending}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc=f"expert episodes ({env_cfg.split})", unit="ep")
    t_shard, shard_steps = time.perf_counter(), 0
    try:
        for b0 in range(0, len(todo), num_worlds):
            idx = todo[b0 : b0 + num_worlds]
            for i, row in _record_batch(run, key, idx, num_worlds, manifest, env_cfg.split).items():
                buffers[i // manifest.shard_episodes][i] = row
            shard_steps += num_worlds * manifest.steps
            if bar is not None:
                bar.update(len(idx))
            for j in sorted(buffers):
                if len(buffers[j]) == len(manifest.episodes_of(j)):
                    write_shard(out, manifest, j, buffers.pop(j))
                    _log_shard(manifest, j, time.perf_counter() - t_shard, shard_steps)
                    t_shard, shard_steps = time.perf_counter(), 0
    finally:
        if bar is not None:
            bar.close()
