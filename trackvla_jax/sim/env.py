"""MJX-EVT environment: pure ``reset(key) -> State`` and ``step(State, action) -> State``.

    env = make_env(EnvConfig(split="DT", num_views=4, image_size=64))
    state = jax.jit(env.reset)(key)
    state = jax.jit(env.step)(state, action)        # action: body-frame (vx, vy, wz), clipped
    jax.vmap(env.step)(states, actions)             # many worlds

A world is a procedural apartment (`scene`), walking humans (`humans`, the target in slot 0), and the
robot in MJX (`physics`). Each step: the command is clipped (`robot.clip_command`), the robot moves for 0.1 s
under MJX contacts, the humans walk, the cameras render (`render_columns.render`), and the Polar-CoT label
and the EVT-Bench metrics are updated.

`State` fields:
  obs          uint8 [N, H, W, 3] the camera views (what a policy may look at, with `instruction`).
  instruction  int32 [16] word ids of the instruction (`trackvla_jax.tokenizer.WordTokenizer`).
  done         bool [] the episode is over (collision, lost, route finished or time limit).
  metrics      `metrics.Tracker`: running episode statistics; `metrics.record` gives SR/TR/CR.
  info         dict of PRIVILEGED data that policies must not read (the expert and the data generator do):
               robot_pose [3], target_pose [3] (world), target_rel [2] (bearing rad, distance m, robot
               frame), target_pixels int32 [N] per view, front_frac [], label int32 [] (Polar-CoT token),
               label_valid bool [], contact bool [] (robot touching static geometry), seg int32 [N, H, W],
               camera float32 [4] this episode's camera rig (height m, hfov rad, offset forward m, offset
               left m; the static `EnvConfig` rig when `camera_jitter` is None).
  sim          the simulator's own state (scene, humans, MJX data, episode facts, camera params).

Camera randomisation: with `EnvConfig.camera_jitter` set (a `camera.CameraJitter`), every reset draws the
episode's camera height, field of view and robot-frame offset (`camera.sample_camera_params`) from
``fold_in(key, 7)``, so the scene, humans and instruction of a key are the same with jitter on or off; the
cameras then render through the traced-params path. The Polar-CoT label and `target_rel` stay relative to
the robot base (not the camera centre).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from trackvla_jax.polar_cot import PolarCoTConfig, encode, wrap_angle
from trackvla_jax.sim import camera, metrics, physics, render_columns, tasks
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim._mjx import mjx
from trackvla_jax.sim.apartment import generate_scene
from trackvla_jax.sim.robot import RobotConfig, clip_command
from trackvla_jax.sim.scene import Scene, SceneConfig

__all__ = [
    "LABEL_PIXEL_FRAC",
    "ROUTE_GOALS",
    "ZERO_SHOT_TASKS",
    "Env",
    "EnvConfig",
    "SimState",
    "State",
    "draw_episode",
    "make_env",
    "zero_shot_config",
]

# Paper: a target with fewer than 2,500 mask pixels over all views at 640x480 is <invalid>.
LABEL_PIXEL_FRAC = 2500.0 / (640 * 480)
# (min, max) goals of every route, by protocol: an EVT-Bench episode ends with its target's route of 1-3
# goals; a Gym-UnrealCV one runs 500 steps, and with 4 goals its target walks to the end in ~95% of the
# episodes (docs/design.md section 7; experiments/route_coverage.py)
ROUTE_GOALS = {"evt-bench": (1, 3), "unrealcv": (4, 4)}


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Everything static about a batch of worlds (hashable)."""

    split: str = "STT"
    num_views: int = 1
    image_size: int = 64
    hfov: float = math.pi / 2
    camera_height: float = 0.7
    protocol: str = "evt-bench"  # or "unrealcv"
    appearances: str = "all"  # "seen" (training) / "unseen" (zero-shot): `sim.holdout`
    max_humans: int = 8
    min_others: int = 1
    k_nearest: int = 8
    label_pixel_frac: float = LABEL_PIXEL_FRAC
    scene: SceneConfig = SceneConfig()
    robot: RobotConfig = RobotConfig()
    polar: PolarCoTConfig = PolarCoTConfig()
    # per-episode camera randomisation; None keeps the static rig (hfov, camera_height, no offset)
    camera_jitter: camera.CameraJitter | None = None

    def __post_init__(self):
        if self.camera_jitter is not None and not isinstance(self.camera_jitter, camera.CameraJitter):
            got = type(self.camera_jitter).__name__
            raise ValueError(f"camera_jitter: expected a camera.CameraJitter or None, got {got}")
        if self.split not in tasks.SPLITS:
            raise ValueError(f"split: expected one of {tasks.SPLITS}, got {self.split!r}")
        if self.protocol not in ("evt-bench", "unrealcv"):
            raise ValueError(f"protocol: expected 'evt-bench' or 'unrealcv', got {self.protocol!r}")
        self.camera  # validates num_views / image_size / hfov / height  # noqa: B018

    @property
    def label_pixels(self) -> float:
        """The fewest pixels in which a person counts as seen in a view (``label_pixel_frac`` of an image):
        the Polar-CoT label's rule, also the front-view rule of the questions and the analyses."""
        return self.label_pixel_frac * self.image_size * self.image_size

    @property
    def eval_protocol(self) -> metrics.Protocol:
        return metrics.EVT_BENCH if self.protocol == "evt-bench" else metrics.UNREALCV

    @property
    def camera(self) -> camera.CameraConfig:
        return camera.CameraConfig(
            num_views=self.num_views,
            image_size=self.image_size,
            hfov=self.hfov,
            height=self.camera_height,
            k_nearest=self.k_nearest,
        )

    @property
    def task(self) -> tasks.TaskConfig:
        return tasks.TaskConfig(
            split=self.split,
            max_humans=self.max_humans,
            min_others=self.min_others,
            max_steps=self.eval_protocol.max_steps,
            min_goals=ROUTE_GOALS[self.protocol][0],
            max_goals=ROUTE_GOALS[self.protocol][1],
            dt=self.robot.control_dt,
            appearances=self.appearances,
        )

    @property
    def physics(self) -> physics.PhysicsConfig:
        return physics.PhysicsConfig(
            num_static=self.scene.num_prisms, max_humans=self.max_humans, control_dt=self.robot.control_dt
        )


@struct.dataclass
class SimState:
    scene: Scene
    humans: hu.Humans
    data: mjx.Data
    reference_len: jax.Array
    lookalikes: jax.Array
    tailgater: jax.Array
    t: jax.Array
    # the episode's camera rig; `Env.reset` always fills it (the static rig when jitter is off)
    camera: camera.CameraParams | None = None


@struct.dataclass
class State:
    obs: jax.Array
    instruction: jax.Array
    done: jax.Array
    metrics: metrics.Tracker
    info: dict
    sim: SimState


class Env:
    """A pure environment over one static `EnvConfig` (build with `make_env`)."""

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg
        self.world = physics.build_template(cfg.physics)
        self._cam = cfg.camera
        self._task = cfg.task
        self._protocol = cfg.eval_protocol

    # an environment is a pure function of its config: equal configs, interchangeable environments (so a
    # compiled program cached for one serves the other)
    def __eq__(self, other) -> bool:
        return isinstance(other, Env) and other.cfg == self.cfg

    def __hash__(self) -> int:
        return hash(self.cfg)

    # -- observation --------------------------------------------------------------------------------
    def observe(self, sim: SimState):
        """(rgb [N, H, W, 3], info) of a simulator state: render the cameras and compute the labels."""
        cfg = self.cfg
        pose = physics.robot_pose(sim.data)
        parts = hu.human_prisms(sim.humans)
        rig = camera.CameraParams.from_config(self._cam) if sim.camera is None else sim.camera
        # Jitter off: the static (constant-table) renderer, whatever the state holds.
        params = None if cfg.camera_jitter is None else rig
        rgb, seg, _ = render_columns.render(sim.scene, parts, pose, self._cam, params)
        # Keep XLA from re-running the per-pixel row resolution inside the label reductions below (it
        # duplicates cheap producers into every consumer fusion): on a GPU that more than doubled the cost
        # of a 4-view observation. An identity; XLA:CPU drops it (no such duplication measured there).
        rgb, seg = jax.lax.optimization_barrier((rgb, seg))
        n_px = cfg.image_size * cfg.image_size
        target_px = jnp.sum(seg == 1, axis=(1, 2)).astype(jnp.int32)
        txy = sim.humans.xy[0]
        d = txy - pose[:2]
        dist = jnp.linalg.norm(d)
        bearing = wrap_angle(jnp.arctan2(d[1], d[0]) - pose[2])
        visible = jnp.sum(target_px) >= cfg.label_pixels
        valid = visible & (dist <= cfg.polar.max_dist)
        contact = jnp.any(sim.data._impl.contact.dist < 0)
        info = {
            "robot_pose": pose,
            "target_pose": jnp.stack([txy[0], txy[1], sim.humans.yaw[0]]),
            "target_rel": jnp.stack([bearing, dist]),
            "target_pixels": target_px,
            "front_frac": target_px[0].astype(jnp.float32) / n_px,
            "label": encode(cfg.polar, bearing, dist, valid),
            "label_valid": valid,
            "contact": contact,
            "seg": seg,
            "camera": rig.as_vector(),
        }
        return rgb, info

    # -- API ----------------------------------------------------------------------------------------
    def draw(self, key) -> tuple[Scene, tasks.Episode]:
        """The (scene, episode) of ``key``, as `reset` draws them: the benchmark's episodes, before any
        physics or rendering (deterministic)."""
        return draw_episode(key, self.cfg.scene, self._task)

    def reset(self, key) -> State:
        """A new episode: scene, humans, robot pose, instruction and (with `camera_jitter`) camera rig
        drawn from ``key`` (deterministic)."""
        if self.cfg.camera_jitter is None:
            rig = camera.CameraParams.from_config(self._cam)
        else:
            # a key of its own: the scene and task draws are those of the jitter-off reset
            rig = camera.sample_camera_params(jax.random.fold_in(key, 7), self.cfg.camera_jitter)
        scene, ep = self.draw(key)
        model = physics.world_model(self.world, scene.prisms)
        data = physics.init_data(self.world, model, ep.robot_pose)
        sim = SimState(
            scene=scene,
            humans=ep.humans,
            data=data,
            reference_len=ep.reference_len,
            lookalikes=ep.lookalikes,
            tailgater=ep.tailgater,
            t=jnp.zeros((), jnp.int32),
            camera=rig,
        )
        obs, info = self.observe(sim)
        return State(
            obs=obs,
            instruction=ep.instruction,
            done=jnp.zeros((), bool),
            metrics=metrics.init(ep.reference_len),
            info=info,
            sim=sim,
        )

    def step(self, state: State, action) -> State:
        """Advance one 0.1 s control step with body-frame ``action`` (vx, vy, wz) [3].

        Out-of-range commands are clipped (`robot.clip_command`); a finished episode stays as it is.
        """
        if tuple(jnp.shape(action)) != (3,):
            raise ValueError(
                f"action: expected shape (3,) = (vx, vy, wz) for one world (vmap for batches), "
                f"got {tuple(jnp.shape(action))}"
            )
        command = clip_command(self.cfg.robot, action)
        sim = state.sim
        model = physics.world_model(self.world, sim.scene.prisms)
        parts = hu.human_prisms(sim.humans)
        model, data = physics.set_humans(self.world, model, sim.data, sim.humans, parts)
        data = physics.step_robot(self.world, model, data, command)
        humans = hu.step_humans(sim.humans, self.cfg.robot.control_dt)
        new_sim = sim.replace(humans=humans, data=data, t=sim.t + 1)
        obs, info = self.observe(new_sim)
        tracker = metrics.update(self._protocol, state.metrics, info["target_rel"][1], info["front_frac"])
        new = State(
            obs=obs, instruction=state.instruction, done=tracker.done, metrics=tracker, info=info, sim=new_sim
        )
        # a finished episode is frozen
        return jax.tree.map(lambda old, n: jnp.where(state.done, old, n), state, new)


def draw_episode(key, scene_cfg: SceneConfig, task_cfg: tasks.TaskConfig) -> tuple[Scene, tasks.Episode]:
    """The (scene, episode) ``key`` draws from a scene config and a task config (`Env.draw`, whose task
    config follows its protocol; an analysis may pair a scene with another task config)."""
    k_scene, k_task = jax.random.split(key)
    scene = generate_scene(k_scene, scene_cfg)
    return scene, tasks.sample_episode(k_task, scene, task_cfg)


def make_env(cfg: EnvConfig | None = None) -> Env:
    """Build the environment for ``cfg`` (compiles the MJX template once)."""
    cfg = EnvConfig() if cfg is None else cfg
    if not isinstance(cfg, EnvConfig):
        raise ValueError(f"cfg: expected an EnvConfig, got {type(cfg).__name__}")
    return Env(cfg)


# The zero-shot protocol's tasks (Gym-UnrealCV's Single Target / Distractor / Unseen Objects): split and
# the sampling weight of the objects training scenes never have (docs/design.md section 7).
ZERO_SHOT_TASKS = {"single_target": ("STT", 0.0), "distractor": ("DT", 0.0), "unseen_objects": ("STT", 2.0)}
ZERO_SHOT_SIZE = (14.0, 17.0)  # metres per side: larger apartments than any training draws (8-14 m)


def zero_shot_config(task: str, num_views: int = 1, image_size: int = 64) -> EnvConfig:
    """The `EnvConfig` of a zero-shot task (`ZERO_SHOT_TASKS`): the Gym-UnrealCV rules (500 steps, lost after
    50 steps out of view), a held-out target appearance (`sim.holdout`), apartments of `ZERO_SHOT_SIZE`."""
    if task not in ZERO_SHOT_TASKS:
        raise ValueError(f"task: expected one of {sorted(ZERO_SHOT_TASKS)}, got {task!r}")
    split, novel = ZERO_SHOT_TASKS[task]
    scene = SceneConfig(min_size=ZERO_SHOT_SIZE[0], max_size=ZERO_SHOT_SIZE[1], novel_objects=novel)
    return EnvConfig(
        split=split, num_views=num_views, image_size=image_size, protocol="unrealcv", appearances="unseen",
        scene=scene,
    )  # fmt: skip
