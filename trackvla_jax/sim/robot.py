"""The robot's command interface: velocity limits, clipping, and predicted waypoints -> command.

The robot is a holonomic planar base. Its command is a body-frame velocity (vx, vy, wz): metres per second
forward and to the left, radians per second counter-clockwise, held for one 0.1 s control step.

Clipping (documented behaviour for out-of-range commands): each component is clipped independently to its
symmetric limit, (vx, vy) is then scaled down uniformly if its norm exceeds `max_speed` (direction kept),
and a non-finite command is rejected with ValueError (eagerly) or replaced by zeros (under jit).

Waypoints are the policy's output (paper: W_T = {w_1, ...}, w_i = (x, y, theta) in the robot's egocentric
frame at the current step), one per future control step. `waypoints_to_command` drives towards the first
one: the displacement and heading change it asks for in one step, divided by the step.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from trackvla_jax._checks import check_axis, check_finite, check_min_rank

__all__ = ["RobotConfig", "clip_command", "poses_to_waypoints", "waypoints_to_command"]


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    max_vx: float = 1.2  # m/s forward and backward
    max_vy: float = 0.6  # m/s sideways
    max_speed: float = 1.2  # m/s norm of (vx, vy)
    max_wz: float = 1.8  # rad/s
    control_dt: float = 0.1

    def __post_init__(self):
        for f in ("max_vx", "max_vy", "max_speed", "max_wz", "control_dt"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{f}: expected a positive finite number, got {v!r}")

    @property
    def limits(self) -> tuple[float, float, float]:
        return (self.max_vx, self.max_vy, self.max_wz)


def clip_command(cfg: RobotConfig, command) -> jax.Array:
    """Clip a body-frame command [..., 3] = (vx, vy, wz) to the robot's limits (see the module docstring)."""
    command = jnp.asarray(command)
    check_axis("action", command, -1, 3, "a body-frame command (vx, vy, wz)")
    check_finite("action", command)
    command = command.astype(jnp.float32)
    command = jnp.where(jnp.all(jnp.isfinite(command), axis=-1, keepdims=True), command, 0.0)
    lim = jnp.asarray(cfg.limits, jnp.float32)
    c = jnp.clip(command, -lim, lim)
    speed = jnp.linalg.norm(c[..., :2], axis=-1, keepdims=True)
    scale = jnp.minimum(1.0, cfg.max_speed / jnp.maximum(speed, 1e-9))
    return jnp.concatenate([c[..., :2] * scale, c[..., 2:]], axis=-1)


def waypoints_to_command(cfg: RobotConfig, waypoints, horizon: int = 1) -> jax.Array:
    """Predicted waypoints [..., M, 3] (x, y, theta; robot frame, one per control step) -> command [..., 3].

    Waypoint ``horizon`` (1-based) is where the robot should be after that many steps: the command is its
    displacement and heading change divided by ``horizon * control_dt``, clipped. ``horizon=1`` follows the
    first waypoint exactly; a longer horizon averages the plan's velocity over more steps (less sensitive to
    noise in the first, smallest waypoint).
    """
    waypoints = jnp.asarray(waypoints, jnp.float32)
    check_min_rank("waypoints", waypoints, 2, "[..., M, 3]")
    check_axis("waypoints", waypoints, -1, 3, "(x, y, theta) per waypoint")
    m = waypoints.shape[-2]
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= m:
        raise ValueError(f"horizon: expected an int in [1, {m}] (the number of waypoints), got {horizon!r}")
    w = waypoints[..., horizon - 1, :]
    return clip_command(cfg, w / (horizon * cfg.control_dt))


def poses_to_waypoints(pose, future) -> jax.Array:
    """World poses -> egocentric waypoints: pose [3] (x, y, yaw) now, future [M, 3] -> [M, 3].

    x, y are the future positions in the current robot frame, theta the wrapped heading change.
    """
    pose = jnp.asarray(pose, jnp.float32)
    future = jnp.asarray(future, jnp.float32)
    d = future[..., :2] - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = c * d[..., 0] + s * d[..., 1]
    y = -s * d[..., 0] + c * d[..., 1]
    th = jnp.mod(future[..., 2] - pose[2] + math.pi, 2 * math.pi) - math.pi
    return jnp.stack([x, y, th], -1)
