"""The one rollout loop of MJX-EVT: a `Policy` and an `Env` scanned together, for one world (vmap for many).

    state, carry, recs = rollout(env, policy, state, carry, key, steps, record)
    recs = jax.vmap(lambda s, c, k: rollout(env, policy, s, c, k, 300, record)[2])(states, carries, keys)

Step t gives the policy the key ``fold_in(key, t)`` (so a world's draws depend only on its key and the step),
and ``record(Transition)`` keeps what a caller needs of each step: the state the action was chosen in, the
policy's carry there, the action, the state it led to and the carry after it. A finished episode is
frozen by the environment, so every step after ``done`` repeats it (`sim.wrappers.EpisodeBank` plays a bank
of episodes back to back instead). Data generation, DAgger collection, the expert's relabelling plan
(`plan_waypoints`), evaluation (`sim.evaluate`) and videos all run through this function.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from trackvla_jax.sim.robot import poses_to_waypoints

__all__ = ["Transition", "plan_waypoints", "rollout"]


class Transition(NamedTuple):
    """One step of a rollout, as ``record`` sees it (one world)."""

    state: Any  # `sim.env.State` the action was chosen in
    carry: Any  # the policy's carry there
    action: jax.Array  # float [3] the command, before the environment's clipping
    next_state: Any  # the state it led to
    next_carry: Any  # the policy's carry after acting


def rollout(env, policy, state, carry, key, steps: int, record=None, start=0):
    """``steps`` control steps of ``policy`` in ``env`` from ``(state, carry)`` (one world).

    Args:
      env: a `sim.env.Env` or a wrapper of one (`sim.wrappers`); policy: a `sim.policies.Policy`; state: a
        `sim.env.State` (one world); carry: the policy's carry for ``state``; key: PRNG key of this world's
        rollout; steps: int >= 1. record: ``record(Transition) -> pytree`` (None keeps nothing).
      start: index of the first step (int, may be traced): a rollout continued in chunks draws the keys
        ``fold_in(key, start + t)``, the ones it would have drawn in one piece.
    Returns:
      (final state, final carry, records with a leading axis [steps] (None without ``record``)).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps: expected an int >= 1, got {steps!r}")

    def body(c, t):
        s, pc = c
        pc_next, action = policy.act(pc, s, jax.random.fold_in(key, t))
        s_next = env.step(s, action)
        rec = None if record is None else record(Transition(s, pc, action, s_next, pc_next))
        return (s_next, pc_next), rec

    (state, carry), recs = jax.lax.scan(body, (state, carry), start + jnp.arange(steps))
    return state, carry, recs


def plan_waypoints(env, policy, state, carry, horizon: int) -> jax.Array:
    """float32 [horizon, 3]: where ``policy`` drives the robot from ``state``, in the robot's frame there.

    Waypoint j is the robot pose after j + 1 of the policy's commands (``robot.poses_to_waypoints``): the
    DAgger relabel of a visited state when ``policy`` is the privileged expert and ``carry`` its carry at
    ``state``. The environment is simulated forward (MJX contacts, walking humans, cameras) and the result
    thrown away; a horizon past the episode's end repeats its terminal pose (the environment freezes).
    """
    pose = lambda s: s.info["robot_pose"]
    _, _, poses = rollout(
        env, policy, state, carry, jax.random.key(0), horizon, lambda tr: pose(tr.next_state)
    )
    return poses_to_waypoints(pose(state), poses)
