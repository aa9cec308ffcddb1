"""Episode metrics of the tracking benchmark MJX-EVT, as pure per-step updates.

EVT-Bench protocol (mirrored from its public release; paper Table "Performance on EVT-Bench"):
  * following at a step: distance to the target <= 3 m and the target visible in the front camera, i.e.
    its mask covers more than 1% and less than 30% of the front image;
  * collision: distance < 0.5 m; ends the episode (CR = fraction of episodes that end so);
  * lost: distance > 4 m for more than 20 consecutive steps; ends the episode;
  * success (SR): the episode ends, not by collision or loss, while following at a distance in [1, 3] m;
  * tracking rate (TR): followed steps / max(reference length, executed steps), where the reference length is
    the number of steps the target's own route takes (walking plus the final wait), capped at the limit.
  * an episode also ends when the target's route is over or at `max_steps` (300).

Gym-UnrealCV protocol (`UNREALCV`): 500 steps; lost after 50 consecutive steps with the target out of the
front camera's view; EL = executed steps, SR = fraction of episodes that last all 500 steps.

`init` / `update` are pure and shape-static (vmap over worlds, scan over steps); `record` turns a final
`Tracker` into the per-episode numbers and `summarize` reduces a batch of records to split-level means with
95% confidence intervals.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = [
    "EVT_BENCH", "UNREALCV", "Protocol", "Tracker", "init", "percent_cell", "record", "summarize", "update",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Protocol:
    """Thresholds of one evaluation protocol (metres, steps, image fractions)."""

    name: str = "evt-bench"
    max_steps: int = 300
    follow_dist: float = 3.0
    min_visible_frac: float = 0.01
    max_visible_frac: float = 0.30
    success_min_dist: float = 1.0
    success_max_dist: float = 3.0
    collision_dist: float = 0.5
    lost_dist: float = 4.0
    lost_steps: int = 20
    # "distance": lost counts steps farther than lost_dist; "view": steps with the target out of view
    lost_rule: str = "distance"
    end_with_route: bool = True

    def __post_init__(self):
        if self.lost_rule not in ("distance", "view"):
            raise ValueError(f"lost_rule: expected 'distance' or 'view', got {self.lost_rule!r}")
        if self.max_steps < 1 or self.lost_steps < 0:
            raise ValueError(
                f"max_steps/lost_steps: expected >= 1 / >= 0, got {self.max_steps}/{self.lost_steps}"
            )


EVT_BENCH = Protocol()
UNREALCV = Protocol(name="unrealcv", max_steps=500, lost_steps=50, lost_rule="view", end_with_route=False)


@struct.dataclass
class Tracker:
    """Running statistics of one episode (all scalars)."""

    steps: jax.Array  # int32: executed steps
    followed: jax.Array  # int32: steps counted as following
    lost_run: jax.Array  # int32: current run of lost steps
    following: jax.Array  # bool: following at the last step
    distance: jax.Array  # float32: distance at the last step
    collided: jax.Array  # bool: ended by collision
    lost: jax.Array  # bool: ended by loss
    done: jax.Array  # bool: the episode is over (no further step changes anything)
    reference_len: jax.Array  # int32: steps of the target's route, capped at max_steps


def init(reference_len) -> Tracker:
    """A fresh tracker for an episode whose target route lasts ``reference_len`` steps."""
    z = jnp.zeros((), jnp.int32)
    f = jnp.zeros((), jnp.bool_)
    return Tracker(z, z, z, f, jnp.zeros((), jnp.float32), f, f, f, jnp.asarray(reference_len, jnp.int32))


def is_following(protocol: Protocol, distance, front_frac) -> jax.Array:
    """bool [...]: distance within follow_dist and the target's front-camera mask fraction in range."""
    visible = (front_frac > protocol.min_visible_frac) & (front_frac < protocol.max_visible_frac)
    return (distance <= protocol.follow_dist) & visible


def update(protocol: Protocol, tracker: Tracker, distance, front_frac) -> Tracker:
    """Fold one executed step into the tracker.

    Args:
      protocol: thresholds.
      tracker: the state before the step (a finished tracker is returned unchanged).
      distance: float [] robot-target distance after the step, metres.
      front_frac: float [] fraction of the front image covered by the target's mask after the step.
    """
    distance = jnp.asarray(distance, jnp.float32)
    front_frac = jnp.asarray(front_frac, jnp.float32)
    following = is_following(protocol, distance, front_frac)
    steps = tracker.steps + 1
    if protocol.lost_rule == "distance":
        lost_step = distance > protocol.lost_dist
    else:
        lost_step = front_frac <= protocol.min_visible_frac
    lost_run = jnp.where(lost_step, tracker.lost_run + 1, 0)
    collided = distance < protocol.collision_dist
    lost = lost_run > protocol.lost_steps
    out_of_time = steps >= protocol.max_steps
    if protocol.end_with_route:
        out_of_time = out_of_time | (steps >= tracker.reference_len)
    new = Tracker(
        steps=steps,
        followed=tracker.followed + following.astype(jnp.int32),
        lost_run=lost_run,
        following=following,
        distance=distance,
        collided=collided,
        lost=lost & ~collided,
        done=collided | lost | out_of_time,
        reference_len=tracker.reference_len,
    )
    return jax.tree.map(lambda old, n: jnp.where(tracker.done, old, n), tracker, new)


def record(protocol: Protocol, tracker: Tracker) -> dict[str, jax.Array]:
    """Per-episode numbers of a (finished) tracker: success, tracking_rate, collision, lost, length."""
    in_band = (tracker.distance >= protocol.success_min_dist) & (
        tracker.distance <= protocol.success_max_dist
    )
    ended_well = ~tracker.collided & ~tracker.lost
    if protocol.lost_rule == "view":  # Gym-UnrealCV: success = lasting the whole episode
        success = ended_well & (tracker.steps >= protocol.max_steps)
    else:
        success = ended_well & tracker.following & in_band
    ref = jnp.minimum(tracker.reference_len, protocol.max_steps)
    denom = jnp.maximum(jnp.maximum(ref, tracker.steps), 1)
    return {
        "success": success,
        "tracking_rate": tracker.followed.astype(jnp.float32) / denom.astype(jnp.float32),
        "collision": tracker.collided,
        "lost": tracker.lost,
        "length": tracker.steps,
    }


def _wilson(k: float, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(centre - half, 0.0), min(centre + half, 1.0)  # within [0, 1]; rounding left -4e-19 at k = 0


def summarize(records: dict) -> dict[str, dict[str, float]]:
    """Split-level means with 95% confidence intervals.

    Args:
      records: dict of arrays [E] as returned by `record` (batched), one entry per finished episode.
    Returns:
      {metric: {"mean", "lo", "hi", "n"}}: Wilson intervals for the rates (success, collision, lost), normal
      intervals (1.96 standard errors) for tracking_rate and length.
    """
    out = {}
    n = int(np.size(records["success"]))
    for key in ("success", "collision", "lost"):
        k = float(np.sum(np.asarray(records[key], np.float64)))
        lo, hi = _wilson(k, n)
        out[key] = {"mean": k / n if n else float("nan"), "lo": lo, "hi": hi, "n": n}
    for key in ("tracking_rate", "length"):
        x = np.asarray(records[key], np.float64).ravel()
        mean = float(x.mean()) if n else float("nan")
        half = 1.959964 * float(x.std(ddof=1)) / math.sqrt(n) if n > 1 else float("nan")
        out[key] = {"mean": mean, "lo": mean - half, "hi": mean + half, "n": n}
    return out


def percent_cell(s: dict, signed: bool = False) -> str:
    """``"mean [lo, hi]"`` in percent to one decimal of one `summarize` entry (or any dict with mean, lo and
    hi as fractions); ``signed`` writes the signs, for a difference."""
    f = "+.1f" if signed else ".1f"
    return f"{100 * s['mean']:{f}} [{100 * s['lo']:{f}}, {100 * s['hi']:{f}}]"
