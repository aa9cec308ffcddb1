"""MJX-EVT, the batched embodied-visual-tracking benchmark.

Modules, bottom up:
  `scene`     procedural apartments of vertical prisms, occupancy grids, MJCF export;
  `camera`    pure-JAX column ray casting of level multi-view cameras, plus a per-pixel reference;
  `humans`    appearance, collision-free routes (wavefront planner), walking and bodies;
  `tasks`     the STT / DT / AT splits: distractors, look-alikes, instructions, start poses;
  `physics`   the MJX world (one template, per-world model fields), the robot's contacts;
  `robot`     command limits and waypoint conversion;
  `metrics`   EVT-Bench and Gym-UnrealCV episode metrics;
  `env`       `make_env(EnvConfig)` with pure `reset` / `step`;
  `policies`  the privileged expert, an image-only colour servo, random and stationary references;
  `evaluate`  batched evaluation with banked auto-reset; `video` episode videos.
"""

from trackvla_jax.sim import camera, scene
from trackvla_jax.sim.camera import CameraConfig, render, render_reference
from trackvla_jax.sim.scene import Prisms, Scene, SceneConfig, generate_scene, scene_mjcf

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
