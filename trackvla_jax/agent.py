"""The TrackVLA++ policy as an MJX-EVT agent: the one module that knows the model's step and the simulator.

    pol = agent.sim_policy(params, cfg.model)           # a `sim.policies.Policy`
    recs, _ = sim.evaluate.run_episodes(env, pol, key, 256)

`env_config` is the environment a run's model sees. `sim_policy` drives `policy.policy_step` from an
environment state (the views, the instruction and the camera calibration, nothing privileged) through the
waypoint controller, so the simulator's one rollout loop (`sim.rollout.rollout`) runs the model for
evaluation, DAgger collection and videos.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
from flax import nnx

from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import ModelConfig, RunConfig
from trackvla_jax.sim.camera import CameraJitter, CameraParams
from trackvla_jax.sim.env import EnvConfig
from trackvla_jax.sim.policies import Policy
from trackvla_jax.sim.robot import RobotConfig, waypoints_to_command

__all__ = ["env_config", "episode_rig", "sim_policy", "true_token"]


def env_config(
    cfg: RunConfig, camera_jitter: bool | None = None, appearances: str | None = None
) -> EnvConfig:
    """The MJX-EVT environment of a run: ``data.split``, the model's views and image size, and camera
    randomisation when ``camera_jitter`` (None: ``data.camera_jitter``, as for training data); the
    appearance partition ``appearances`` (None: ``data.appearances``, what training draws; evaluation
    passes "all", the benchmark's)."""
    m, d = cfg.model, cfg.data
    jitter = d.camera_jitter if camera_jitter is None else camera_jitter
    kw = {"camera_jitter": CameraJitter()} if jitter else {}
    apps = d.appearances if appearances is None else appearances
    return EnvConfig(split=d.split, num_views=m.num_views, image_size=m.image_size, appearances=apps, **kw)


def episode_rig(state) -> tuple[jax.Array, jax.Array]:
    """(hfov float32 [...], offset float32 [..., 2]): an MJX-EVT state's camera rig (``info["camera"]``).

    The rig is the cameras' calibration, as a real robot knows its own; it is the only entry of ``info``
    the model's policy reads (to place its TIM strips, Eq. 3). With camera jitter off it is the
    environment's static rig (its hfov, no offset).
    """
    rig = CameraParams.from_vector(state.info["camera"])
    return rig.hfov, rig.offset


def true_token(state, key) -> jax.Array:
    """The true Polar-CoT token of ``state`` (``info["label"]``, int32 []), for `sim_policy`'s ``reasoning``
    (privileged)."""
    del key
    return state.info["label"]


def sim_policy(
    params: nnx.State,
    cfg: ModelConfig,
    name: str = "trackvla",
    command_horizon: int = 1,
    reasoning=None,
):
    """The model as an MJX-EVT `Policy` (for `sim.evaluate.run_episodes`, `sim.video.record_episode`).

    It reads only ``state.obs``, ``state.instruction`` and the camera calibration (`episode_rig`), and
    drives towards its waypoint number ``command_horizon`` (`sim.robot.waypoints_to_command`). With
    ``reasoning``, ``(state, key) -> int32 []`` (e.g. `true_token`), it acts on that Polar-CoT token
    instead of its own: a privileged diagnostic of what the action head and the TIM do with given reasoning
    (``reasoning`` may also return a function of the model's own token, see `policy.policy_step`).
    """
    return dataclasses.replace(_binder(cfg, command_horizon, reasoning)(params), name=name)


@functools.lru_cache(maxsize=64)
def _binder(cfg: ModelConfig, command_horizon: int, reasoning):
    """``params -> Policy``, one function per (config, horizon, reasoning): the policy's ``bind``, so
    evaluations of equal policies at other parameters (or under other names) share one compiled program."""
    robot = RobotConfig()

    def bind(params):
        def init(state):
            return policy_lib.init_carry(cfg)

        def act(carry, state, key):
            token = None if reasoning is None else reasoning(state, key)
            carry, out = policy_lib.policy_step(
                params, carry, state.obs, state.instruction, *episode_rig(state), reasoning_token=token
            )
            return carry, waypoints_to_command(robot, out.waypoints, command_horizon)

        privileged = reasoning is not None
        return Policy(name="trackvla", init=init, act=act, privileged=privileged, params=params, bind=bind)

    return bind
