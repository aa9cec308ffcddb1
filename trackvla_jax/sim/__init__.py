"""MJX-EVT, the batched embodied-visual-tracking benchmark.

Modules, bottom up:
  `prisms`    vertical prisms (the one kind of geometry), footprints, occupancy grids;
  `scene`     the `Scene` of one world and its `SceneConfig`; `mjcf` its MuJoCo model text;
  `layout`    walls, doorways and rooms; `furniture` furniture placement;
  `apartment` `generate_scene`: procedural apartments of prisms;
  `camera`    level multi-view camera rigs: pixel conventions, static and per-world parameters;
  `shading`   the renderers' patterns, Lambert light and fog;
  `render_columns` pure-JAX column ray casting (`render`); `render_pixels` its per-pixel reference;
  `humans`    appearance, collision-free routes (wavefront planner), walking and bodies;
  `tasks`     the STT / DT / AT splits: distractors, look-alikes, instructions, start poses;
  `physics`   the MJX world (one template, per-world model fields), the robot's contacts;
  `robot`     command limits and waypoint conversion;
  `metrics`   EVT-Bench and Gym-UnrealCV episode metrics;
  `env`       `make_env(EnvConfig)` with pure `reset` / `step`;
  `policies`  the privileged expert, the image servos (colour mask; ground-truth mask), random, stationary;
  `rollout`   the one loop of a policy and the environment; `wrappers` banked episodes (auto-reset);
  `evaluate`  batched evaluation; `video` episode videos.
"""

from trackvla_jax.sim import apartment, camera, render_columns, render_pixels, scene
from trackvla_jax.sim.apartment import generate_scene
from trackvla_jax.sim.camera import CameraConfig
from trackvla_jax.sim.mjcf import scene_mjcf
from trackvla_jax.sim.prisms import Prisms
from trackvla_jax.sim.render_columns import render
from trackvla_jax.sim.render_pixels import render_reference
from trackvla_jax.sim.scene import Scene, SceneConfig

__all__ = [
    "CameraConfig",
    "Prisms",
    "Scene",
    "SceneConfig",
    "apartment",
    "camera",
    "generate_scene",
    "render",
    "render_columns",
    "render_pixels",
    "render_reference",
    "scene",
    "scene_mjcf",
]
