"""Batched evaluation: many worlds, several episodes each, the one rollout loop run in jitted chunks.

Episodes are drawn up front as a bank ``[worlds, episodes_per_world]`` (one vmapped `reset`); every world is
a `wrappers.EpisodeBank` that plays its row of the bank back to back (auto-reset by selection, the policy's
carry restarted by `wrappers.episodic`), and each finished episode's terminal `metrics.record` is read off
the step it ended on. Worlds that have played all their episodes freeze. The loop runs in chunks of steps
(`rollout.rollout` with ``start``, so the keys do not depend on the chunk size) so a progress bar can
follow, and stops as soon as every world is done.

    records, timing = run_episodes(env, policy, key, num_episodes=256, num_worlds=64)
    summary = metrics.summarize(records)
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim.env import Env, State
from trackvla_jax.sim.policies import Policy
from trackvla_jax.sim.rollout import rollout
from trackvla_jax.sim.wrappers import EpisodeBank, episodic

__all__ = ["episode_bank", "run_episodes"]

_RECORD_DTYPES = {
    "success": bool, "tracking_rate": np.float32, "collision": bool, "lost": bool, "length": np.int32,
    "lookalikes": np.int32, "tailgater": bool,
}  # fmt: skip


def episode_bank(
    env: Env, key, num_worlds: int, episodes_per_world: int, reset_batch: int | None = None
) -> State:
    """States [num_worlds, episodes_per_world] of freshly reset episodes (deterministic per key).

    ``reset_batch`` resets that many episodes per call (one compiled program, the last batch padded), so
    the memory a reset needs while it runs stays bounded (~1 MB an episode in 17 m apartments); None resets
    them all at once. The two agree up to float rounding (XLA vectorises a batch of another size otherwise).
    """
    n = num_worlds * episodes_per_world
    keys = jax.random.split(key, n)
    if reset_batch is None or n <= reset_batch:
        states = _reset_many(env)(keys)
    else:
        pad = -n % reset_batch
        keys = jnp.concatenate([keys, jnp.broadcast_to(keys[:1], (pad, *keys.shape[1:]))])
        parts = [_reset_many(env)(keys[i : i + reset_batch]) for i in range(0, n + pad, reset_batch)]
        states = jax.tree.map(lambda *xs: jnp.concatenate(xs)[:n], *parts)
    return jax.tree.map(lambda x: x.reshape(num_worlds, episodes_per_world, *x.shape[1:]), states)


@functools.lru_cache(maxsize=32)
def _reset_many(env: Env | EpisodeBank):
    """``jax.jit(jax.vmap(env.reset))``, one per environment: equal environments compare equal, so a second
    evaluation in the same config compiles no new reset."""
    return jax.jit(jax.vmap(env.reset))


def _chunk(env: Env, policy: Policy, chunk: int):
    """(run, params): the chunk program of ``policy`` and the parameters to pass it. A policy with ``bind``
    gets the one program of its (environment, bind, chunk), cached; any other a program of its own."""
    if policy.bind is None:
        return _make_chunk(env, lambda _: policy, chunk), None
    return _cached_chunk(env, policy.bind, chunk), policy.params


def _replicated(params, like):
    """``params`` copied to every device of the mesh of sharding ``like`` (a placed bank's), if it has one."""
    if params is None or not isinstance(like, jax.sharding.NamedSharding):
        return params
    return jax.device_put(params, jax.sharding.NamedSharding(like.mesh, jax.sharding.PartitionSpec()))


@functools.lru_cache(maxsize=16)
def _cached_chunk(env: Env, bind, chunk: int):
    return _make_chunk(env, bind, chunk)


def _make_chunk(env: Env, bind, chunk: int):
    """Jitted ``(params, states, carries, keys, start) -> (states, carries, events)``: ``chunk`` steps of
    every world (`rollout.rollout` over `wrappers.EpisodeBank`) with the policy ``bind(params)``, events
    [chunk, W] saying which episode ended where."""
    banked = EpisodeBank(env)

    def record(tr):
        return {
            "finished": tr.next_state.info["finished"],
            "slot": tr.state.info["episode"],
            "lookalikes": tr.state.sim.lookalikes,
            "tailgater": tr.state.sim.tailgater,
            **tr.next_state.info["terminal"],
        }

    def one(params, state, carry, key, start):
        pol = episodic(bind(params))
        state, carry, events = rollout(banked, pol, state, carry, key, chunk, record, start)
        return state, carry, events

    run = jax.vmap(one, in_axes=(None, 0, 0, 0, None), out_axes=(0, 0, 1))
    return jax.jit(run, donate_argnums=(1, 2))


def run_episodes(
    env: Env,
    policy: Policy,
    key,
    num_episodes: int,
    num_worlds: int = 64,
    chunk: int = 25,
    progress: bool = True,
    bank: State | None = None,
    place=None,
    label: str | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Play ``num_episodes`` episodes of ``policy`` in ``env`` on ``num_worlds`` parallel worlds.

    Returns (records, timing): per-episode records, numpy arrays [num_episodes] (success, tracking_rate,
    collision, lost, length, plus lookalikes and tailgater: what the episode contained), and timing
    (wall_s, world_steps, worlds). ``bank`` may be given to play the same episodes with several policies
    (as built by `episode_bank`; it is not consumed). ``place(bank) -> bank``, when given, puts the bank
    where it is to be played, e.g. its worlds sharded over devices (`trackvla_jax.sharding.worlds_sharding`;
    ``num_worlds`` must then be a multiple of the device count). ``label`` names the progress bar
    (default: "<policy> on <split>").
    """
    if num_episodes < 1 or num_worlds < 1:
        raise ValueError(f"num_episodes/num_worlds: expected >= 1, got {num_episodes}/{num_worlds}")
    num_worlds = min(num_worlds, num_episodes)
    per_world = math.ceil(num_episodes / num_worlds)
    k_bank, k_run = jax.random.split(jax.random.PRNGKey(0) if key is None else key)
    t0 = time.perf_counter()
    if bank is None:
        bank = episode_bank(env, k_bank, num_worlds, per_world)
    run, params = _chunk(env, policy, chunk)
    if place is not None:
        bank = place(bank)
        params = _replicated(params, jax.tree.leaves(bank)[0].sharding)
    state = _reset_many(EpisodeBank(env))(bank)  # fresh buffers: ``bank`` is not donated
    carry = jax.vmap(policy.init)(state)
    keys = jax.random.split(k_run, num_worlds)
    out = {k: np.zeros((num_worlds, per_world), dt) for k, dt in _RECORD_DTYPES.items()}
    max_steps = env.cfg.eval_protocol.max_steps * per_world + per_world
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_worlds * per_world, desc=label or f"{policy.name} on {env.cfg.split}", unit="ep")
    steps = 0
    while steps < max_steps:
        state, carry, events = run(params, state, carry, keys, jnp.int32(steps))
        steps += chunk
        events, done = jax.device_get((events, state.done))  # one transfer per chunk
        t, w = np.nonzero(events["finished"])
        for k in out:
            out[k][w, events["slot"][t, w]] = events[k][t, w]
        if bar is not None:
            bar.update(len(w))
        if bool(np.all(done)):
            break
    if bar is not None:
        bar.close()
    out = {k: v.reshape(-1)[:num_episodes] for k, v in out.items()}
    timing = {"wall_s": time.perf_counter() - t0, "world_steps": steps * num_worlds, "worlds": num_worlds}
    return out, timing
