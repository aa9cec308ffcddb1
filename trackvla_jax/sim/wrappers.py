"""Wrappers around `sim.env.Env`: a world that plays a bank of episodes one after another (auto-reset).

    env = EpisodeBank(make_env(cfg))
    state = env.reset(bank)               # bank: a `State` with a leading axis [E], one world's episodes
    state = env.step(state, action)       # same API as `Env.step`
    policy = episodic(policy)             # re-initialises the policy's carry at each episode's first step

When an episode ends the world switches to its next banked episode (auto-reset by selection: no `reset` runs
inside a rollout) and keeps what the finished episode ended with in ``state.info``; after the last one it
stays frozen with ``done`` set, so ``done`` of the wrapped world means "every banked episode played". The
bookkeeping lives in ``state.info`` (privileged: policies must not read it), under these keys:

  bank            the world's banked episodes ([E] `State`s), passed through unchanged.
  episode         int32 [] index of the episode being played (E once all are played).
  first           bool [] this state starts an episode (the policy must start from a fresh carry).
  finished        bool [] an episode ended at the step that led here.
  terminal_obs    uint8 [N, H, W, 3] the last observation of the most recently finished episode.
  terminal        dict of its `metrics.record` (success, tracking_rate, collision, lost, length).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from trackvla_jax.sim import metrics
from trackvla_jax.sim.env import Env, State
from trackvla_jax.sim.policies import Policy

__all__ = ["BANK_KEYS", "EpisodeBank", "episodic"]

BANK_KEYS = ("bank", "episode", "first", "finished", "terminal_obs", "terminal")


class EpisodeBank:
    """``env`` playing banked episodes back to back (module docstring)."""

    def __init__(self, env: Env):
        if not isinstance(env, Env):
            raise ValueError(f"env: expected a sim.env.Env, got {type(env).__name__}")
        self.env = env
        self.cfg = env.cfg
        self._protocol = env.cfg.eval_protocol

    def __eq__(self, other) -> bool:  # as `Env`: equal environments, interchangeable wrappers
        return isinstance(other, EpisodeBank) and other.env == self.env

    def __hash__(self) -> int:
        return hash(self.env)

    @staticmethod
    def inner(state: State) -> State:
        """The wrapped environment's own state (``state`` without the bookkeeping keys)."""
        return state.replace(info={k: v for k, v in state.info.items() if k not in BANK_KEYS})

    def _wrap(self, state: State, bank: State, episode, first, finished, terminal_obs, terminal) -> State:
        book = {
            "bank": bank, "episode": jnp.asarray(episode, jnp.int32), "first": jnp.asarray(first, bool),
            "finished": jnp.asarray(finished, bool), "terminal_obs": terminal_obs, "terminal": terminal,
        }  # fmt: skip
        return state.replace(info={**state.info, **book})

    def reset(self, bank: State) -> State:
        """The world at the start of its first banked episode. ``bank``: `State` leaves [E, ...] (E >= 1)."""
        if not isinstance(bank, State) or jnp.ndim(bank.done) != 1 or bank.done.shape[0] < 1:
            raise ValueError("bank: expected a sim.env.State with a leading episode axis of size >= 1")
        if any(k in bank.info for k in BANK_KEYS):
            raise ValueError("bank: expected the wrapped environment's states, not EpisodeBank states")
        first = jax.tree.map(lambda b: b[0], bank)
        empty = jax.tree.map(jnp.zeros_like, metrics.record(self._protocol, first.metrics))
        return self._wrap(first, bank, 0, True, False, jnp.zeros_like(first.obs), empty)

    def step(self, state: State, action) -> State:
        """`Env.step`; when the episode ends, the next banked one starts (its reset state is returned)."""
        bank, episode = state.info["bank"], state.info["episode"]
        n = jax.tree.leaves(bank)[0].shape[0]
        before = self.inner(state)
        after = self.env.step(before, action)
        finished = after.done & ~before.done
        ended = metrics.record(self._protocol, after.metrics)
        terminal = jax.tree.map(lambda e, old: jnp.where(finished, e, old), ended, state.info["terminal"])
        terminal_obs = jnp.where(finished, after.obs, state.info["terminal_obs"])
        nxt = episode + finished.astype(jnp.int32)
        switch = finished & (nxt < n)
        fresh = jax.tree.map(lambda b: b[jnp.minimum(nxt, n - 1)], bank)
        new = jax.tree.map(lambda f, a: jnp.where(switch, f, a), fresh, after)
        return self._wrap(new, bank, nxt, switch, finished, terminal_obs, terminal)


def episodic(policy: Policy) -> Policy:
    """``policy`` restarted from ``policy.init`` at the first step of every episode (``info['first']``), as
    an `EpisodeBank` world needs: its carry does not leak from one banked episode into the next."""

    def act(carry, state, key):
        carry = jax.tree.map(
            lambda fresh, c: jnp.where(state.info["first"], fresh, c), policy.init(state), carry
        )
        return policy.act(carry, state, key)

    return Policy(policy.name, policy.init, act, policy.privileged)
