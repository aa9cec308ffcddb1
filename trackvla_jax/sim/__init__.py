"""MJX-EVT, the batched embodied-visual-tracking benchmark.

Modules, bottom up:
  `prisms`    vertical prisms (the one kind of geometry), footprints, occupancy grids;
  `scene`     procedural apartments of prisms; `mjcf` their MuJoCo model text;
  `camera`    pure-JAX column ray casting of level multi-view cameras, plus a per-pixel reference;
  `humans`    appearance, collision-free routes (wavefront planner), walking and bodies;
  `tasks`     the STT / DT / AT splits: distractors, look-alikes, instructions, start poses;
  `physics`   the MJX world (one template, per-world model fields), the robot's contacts;
  `robot`     command limits and waypoint conversion;
  `metrics`   EVT-Bench and Gym-UnrealCV episode metrics;
  `env`       `make_env(EnvConfig)` with pure `reset` / `step`;
  `policies`  the privileged expert, an image-only colour servo, random and stationary references;
  `rollout`   the one loop of a policy and the environment; `wrappers` banked episodes (auto-reset);
  `evaluate`  batched evaluation; `video` episode videos.
"""

from trackvla_jax.sim import camera, scene
from trackvla_jax.sim.camera import CameraConfig, render, render_reference
from trackvla_jax.sim.mjcf import scene_mjcf
from trackvla_jax.sim.prisms import Prisms
from trackvla_jax.sim.scene import Scene, SceneConfig, generate_scene

__all__ = [
    "CameraConfig",
    "Prisms",
    "Scene",
    "SceneConfig",
    "camera",
    "generate_scene",
    "render",
    "render_reference",
    "scene",
    "scene_mjcf",
]
