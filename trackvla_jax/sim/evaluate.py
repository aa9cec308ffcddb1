"""Batched evaluation: many worlds, several episodes each, one jitted ``lax.scan`` per chunk of steps.

Episodes are drawn up front as a bank ``[worlds, episodes_per_world]`` (one vmapped `reset`); every world
steps its current episode, and when it ends the terminal `metrics.record` is written into its slot and the
world switches to its next banked episode (auto-reset by selection, so no reset runs inside the loop), the
policy's carry re-initialised. Worlds that have played all their episodes freeze. The scan runs in chunks
so a progress bar can follow, and stops as soon as every world is done.

    records, timing = run_episodes(env, policy, key, num_episodes=256, num_worlds=64)
    summary = metrics.summarize(records)
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim import metrics
from trackvla_jax.sim.env import Env, State
from trackvla_jax.sim.policies import Policy

__all__ = ["episode_bank", "run_episodes"]

RECORD_KEYS = ("success", "tracking_rate", "collision", "lost", "length")


def episode_bank(env: Env, key, num_worlds: int, episodes_per_world: int) -> State:
    """States [num_worlds, episodes_per_world] of freshly reset episodes (deterministic per key)."""
    keys = jax.random.split(key, num_worlds * episodes_per_world)
    states = jax.jit(jax.vmap(env.reset))(keys)
    return jax.tree.map(lambda x: x.reshape(num_worlds, episodes_per_world, *x.shape[1:]), states)


def _make_chunk(env: Env, policy: Policy, chunk: int):
    protocol = env.cfg.eval_protocol

    def world_step(c, bank, key):
        state, carry, ep, recs, extras = c
        n_ep = recs["length"].shape[0]
        k_act, _ = jax.random.split(key)
        carry, action = policy.act(carry, state, k_act)
        nxt = env.step(state, action)
        finished = nxt.done & ~state.done
        rec = metrics.record(protocol, nxt.metrics)
        slot = jnp.minimum(ep, n_ep - 1)
        recs = {k: recs[k].at[slot].set(jnp.where(finished, rec[k], recs[k][slot])) for k in recs}
        extras = {
            "lookalikes": extras["lookalikes"].at[slot].set(state.sim.lookalikes),
            "tailgater": extras["tailgater"].at[slot].set(state.sim.tailgater),
        }
        ep_next = ep + finished.astype(jnp.int32)
        has_more = ep_next < n_ep
        fresh = jax.tree.map(lambda b: b[jnp.minimum(ep_next, n_ep - 1)], bank)
        switch = finished & has_more
        state = jax.tree.map(lambda f, s: jnp.where(switch, f, s), fresh, nxt)
        carry = jax.tree.map(lambda a, b: jnp.where(switch, a, b), policy.init(fresh), carry)
        return (state, carry, ep_next, recs, extras), None

    def run(c, bank, key):
        keys = jax.random.split(key, chunk * c[2].shape[0]).reshape(chunk, c[2].shape[0], -1)
        c, _ = jax.lax.scan(lambda cc, ks: (jax.vmap(world_step)(cc, bank, ks)[0], None), c, keys)
        return c

    return jax.jit(run, donate_argnums=0)


def run_episodes(
    env: Env,
    policy: Policy,
    key,
    num_episodes: int,
    num_worlds: int = 64,
    chunk: int = 25,
    progress: bool = True,
    bank: State | None = None,
    mesh=None,
) -> dict[str, np.ndarray]:
    """Play ``num_episodes`` episodes of ``policy`` in ``env`` on ``num_worlds`` parallel worlds.

    Returns (records, timing): per-episode records, numpy arrays [num_episodes] (success, tracking_rate,
    collision, lost, length, plus lookalikes and tailgater: what the episode contained), and timing
    (wall_s, world_steps, worlds). ``bank`` may be given to play the same episodes with several policies
    (as built by `episode_bank`; it is not consumed). With a ``mesh`` (`trackvla_jax.sharding.make_mesh`)
    the worlds are split over its devices (``num_worlds`` must be a multiple of the device count).
    """
    if num_episodes < 1 or num_worlds < 1:
        raise ValueError(f"num_episodes/num_worlds: expected >= 1, got {num_episodes}/{num_worlds}")
    num_worlds = min(num_worlds, num_episodes)
    per_world = math.ceil(num_episodes / num_worlds)
    k_bank, k_run = jax.random.split(jax.random.PRNGKey(0) if key is None else key)
    t0 = time.perf_counter()
    if bank is None:
        bank = episode_bank(env, k_bank, num_worlds, per_world)
    if mesh is not None:
        from trackvla_jax import sharding

        bank = sharding.shard_tree(bank, sharding.worlds_sharding(mesh, bank))
    state = jax.tree.map(lambda b: b[:, 0], bank)
    carry = jax.vmap(policy.init)(state)
    recs = {
        "success": jnp.zeros((num_worlds, per_world), bool),
        "tracking_rate": jnp.zeros((num_worlds, per_world), jnp.float32),
        "collision": jnp.zeros((num_worlds, per_world), bool),
        "lost": jnp.zeros((num_worlds, per_world), bool),
        "length": jnp.zeros((num_worlds, per_world), jnp.int32),
    }
    extras = {
        "lookalikes": jnp.zeros((num_worlds, per_world), jnp.int32),
        "tailgater": jnp.zeros((num_worlds, per_world), bool),
    }
    ep = jnp.zeros((num_worlds,), jnp.int32)
    c = (state, carry, ep, recs, extras)
    run = _make_chunk(env, policy, chunk)
    max_steps = env.cfg.eval_protocol.max_steps * per_world + per_world
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_worlds * per_world, desc=f"{policy.name} on {env.cfg.split}", unit="ep")
    steps, done_before = 0, 0
    while steps < max_steps:
        key_chunk = jax.random.fold_in(k_run, steps)
        c = run(c, bank, key_chunk)
        steps += chunk
        ep_now = np.asarray(c[2])
        finished = int(np.minimum(ep_now, per_world).sum())
        if bar is not None:
            bar.update(finished - done_before)
        done_before = finished
        if finished >= num_worlds * per_world:
            break
    if bar is not None:
        bar.close()
    recs, extras = c[3], c[4]
    out = {k: np.asarray(v).reshape(-1)[:num_episodes] for k, v in {**recs, **extras}.items()}
    timing = {"wall_s": time.perf_counter() - t0, "world_steps": steps * num_worlds, "worlds": num_worlds}
    return out, timing
