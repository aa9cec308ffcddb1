"""The MJX world of MJX-EVT: one compiled model template, varied per world through model fields.

MJX fixes geom *types* at compile time, while procedural scenes differ in how many boxes and cylinders they
hold. The template therefore has, for every static prism slot g of the scene, one box geom ``box_g`` and one
cylinder geom ``cyl_g``; a world moves the one matching its prism's kind into place and parks the other far
below the floor (its bounding radius keeps it out of the broad phase). Humans are mocap bodies of 7 cylinder
geoms (no contacts), posed every step. The robot is a 0.2 m frictionless sphere (condim 1: it slides along
walls and turns freely against them) on three joints (slide x, slide y, hinge yaw) driven by velocity
actuators: a body-frame command (vx, vy, wz) is turned into world-frame joint velocity targets; walls and
furniture stop it through MJX contacts (`mjx.step`).

Time: `PhysicsConfig.control_dt` (0.1 s) = `substeps` x the MJCF timestep.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.sim._mjx import mjx, mujoco
from trackvla_jax.sim.humans import PARTS, Humans
from trackvla_jax.sim.prisms import BOX, CYLINDER, Prisms

__all__ = [
    "PhysicsConfig",
    "World",
    "build_template",
    "robot_pose",
    "set_humans",
    "step_robot",
    "world_model",
]

PARK_Z = -50.0  # parked (unused) geoms sit here


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    num_static: int = 45  # static prism slots (SceneConfig.num_prisms)
    max_humans: int = 8
    robot_radius: float = 0.2  # the planning grid keeps routes 0.25 m from obstacles
    robot_mass: float = 10.0
    control_dt: float = 0.1
    substeps: int = 5
    kv_lin: float = 400.0  # N s/m: velocity servo gain on the slides
    kv_yaw: float = 10.0  # N m s/rad on the hinge
    max_geom_pairs: int = 4  # contacts tested per geom-type group (nearest by bounding sphere)

    @property
    def timestep(self) -> float:
        return self.control_dt / self.substeps


def _template_xml(cfg: PhysicsConfig) -> str:
    r = cfg.robot_radius
    statics = []
    for g in range(cfg.num_static):
        statics.append(
            f'<geom name="box_{g}" type="box" pos="0 0 {PARK_Z}" size="0.1 0.1 0.1" '
            f'contype="1" conaffinity="1" condim="1" material="m"/>'
        )
        statics.append(
            f'<geom name="cyl_{g}" type="cylinder" pos="0 0 {PARK_Z}" size="0.1 0.1" '
            f'contype="1" conaffinity="1" condim="1" material="m"/>'
        )
    humans = []
    for k in range(cfg.max_humans):
        parts = "".join(
            f'<geom name="human_{k}_{p}" type="cylinder" size="0.05 0.05" pos="0 0 0.5" contype="0" '
            f'conaffinity="0" material="m"/>'
            for p in range(PARTS)
        )
        humans.append(f'<body name="human_{k}" mocap="true" pos="0 0 {PARK_Z}">{parts}</body>')
    return f"""
<mujoco model="mjx_evt_world">
  <compiler angle="radian"/>
  <option timestep="{cfg.timestep}" integrator="Euler" iterations="4" ls_iterations="6">
    <flag gravity="disable"/>
  </option>
  <custom><numeric name="max_geom_pairs" data="{cfg.max_geom_pairs}"/></custom>
  <asset><material name="m" rgba="0.7 0.7 0.7 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="60 60 0.1" contype="0" conaffinity="0" material="m"/>
    {"".join(statics)}
    <body name="robot" pos="0 0 {r + 0.05}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="robot" type="sphere" size="{r}" mass="{cfg.robot_mass}" contype="1" conaffinity="1"
            condim="1"
            material="m"/>
    </body>
    {"".join(humans)}
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="{cfg.kv_lin}"/>
    <velocity name="vy" joint="y" kv="{cfg.kv_lin}"/>
    <velocity name="wz" joint="yaw" kv="{cfg.kv_yaw}"/>
  </actuator>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class World:
    """The compiled template: host model, device model, and geom index ranges."""

    cfg: PhysicsConfig
    mj_model: mujoco.MjModel
    model: mjx.Model
    box_ids: np.ndarray  # [G]
    cyl_ids: np.ndarray  # [G]
    human_geom_ids: np.ndarray  # [H, PARTS]
    human_mocap_ids: np.ndarray  # [H]


def build_template(cfg: PhysicsConfig | None = None) -> World:
    cfg = cfg or PhysicsConfig()
    mj = mujoco.MjModel.from_xml_string(_template_xml(cfg))
    gid = lambda n: mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, n)
    box = np.array([gid(f"box_{g}") for g in range(cfg.num_static)], np.int32)
    cyl = np.array([gid(f"cyl_{g}") for g in range(cfg.num_static)], np.int32)
    hg = np.array([[gid(f"human_{k}_{p}") for p in range(PARTS)] for k in range(cfg.max_humans)], np.int32)
    bid = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, f"human_{k}") for k in range(cfg.max_humans)]
    mocap = np.array([mj.body_mocapid[b] for b in bid], np.int32)
    return World(cfg, mj, mjx.put_model(mj), box, cyl, hg, mocap)


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


def world_model(world: World, static: Prisms) -> mjx.Model:
    """The template with this world's static prisms in place (vmap over worlds' `static`).

    static: Prisms [G] with G == cfg.num_static.
    """
    g = world.cfg.num_static
    if static.kind.shape[-1] != g:
        raise ValueError(
            f"static: expected {g} prism slots (PhysicsConfig.num_static), got {static.kind.shape}"
        )
    m = world.model
    hz = (static.z1 - static.z0) / 2
    pos = jnp.concatenate([static.center, ((static.z0 + static.z1) / 2)[:, None]], -1)
    use_box = static.active & (static.kind == BOX)
    use_cyl = static.active & (static.kind == CYLINDER)
    park = jnp.array([0.0, 0.0, PARK_Z])
    box_pos = jnp.where(use_box[:, None], pos, park)
    cyl_pos = jnp.where(use_cyl[:, None], pos, park)
    box_size = jnp.stack([static.half[:, 0], static.half[:, 1], hz], -1)
    cyl_size = jnp.stack([static.half[:, 0], hz, jnp.zeros_like(hz)], -1)
    box_size = jnp.where(use_box[:, None], box_size, 0.05)
    cyl_size = jnp.where(use_cyl[:, None], cyl_size, 0.05)
    box_rb = jnp.where(use_box, jnp.linalg.norm(box_size, axis=-1), 0.1)
    cyl_rb = jnp.where(use_cyl, jnp.sqrt(cyl_size[:, 0] ** 2 + cyl_size[:, 1] ** 2), 0.1)
    quat = _yaw_quat(static.yaw)
    b, c = jnp.asarray(world.box_ids), jnp.asarray(world.cyl_ids)
    aabb_box = jnp.concatenate([jnp.zeros_like(box_size), box_size], -1)
    aabb_cyl = jnp.concatenate(
        [jnp.zeros_like(cyl_size), jnp.stack([cyl_size[:, 0]] * 2 + [cyl_size[:, 1]], -1)], -1
    )
    return m.replace(
        geom_pos=m.geom_pos.at[b].set(box_pos).at[c].set(cyl_pos),
        geom_quat=m.geom_quat.at[b]
        .set(quat)
        .at[c]
        .set(jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), quat.shape)),
        geom_size=m.geom_size.at[b].set(box_size).at[c].set(cyl_size),
        geom_rbound=m.geom_rbound.at[b].set(box_rb).at[c].set(cyl_rb),
        geom_aabb=m.geom_aabb.at[b].set(aabb_box).at[c].set(aabb_cyl),
    )


def init_data(world: World, model: mjx.Model, pose) -> mjx.Data:
    """MJX data with the robot at ``pose`` (x, y, yaw) and zero velocity."""
    d = mjx.make_data(model)
    return d.replace(qpos=jnp.asarray(pose, jnp.float32), qvel=jnp.zeros(3))


def robot_pose(data: mjx.Data) -> jax.Array:
    """float32 [3] (x, y, yaw) of the robot, yaw wrapped to [-pi, pi)."""
    yaw = jnp.mod(data.qpos[2] + math.pi, 2 * math.pi) - math.pi
    return jnp.stack([data.qpos[0], data.qpos[1], yaw])


def set_humans(world: World, model: mjx.Model, data: mjx.Data, humans: Humans, parts: Prisms):
    """Pose the mocap humans: bodies at the humans' (x, y, yaw), part geoms from `human_prisms`' layout.

    Returns (model, data): the part geometry (sizes, offsets) lives in the model, the body poses in data.
    """
    h = world.cfg.max_humans
    xy = humans.xy
    pos = jnp.concatenate([xy, jnp.zeros((h, 1))], -1)
    pos = jnp.where(humans.active[:, None], pos, jnp.array([0.0, 0.0, PARK_Z]))
    ids = jnp.asarray(world.human_mocap_ids)
    data = data.replace(
        mocap_pos=data.mocap_pos.at[ids].set(pos),
        mocap_quat=data.mocap_quat.at[ids].set(_yaw_quat(humans.yaw)),
    )
    # part offsets in the body frame (rotate world offsets by -yaw)
    cen = parts.center.reshape(h, PARTS, 2) - xy[:, None]
    c, s = jnp.cos(humans.yaw)[:, None], jnp.sin(humans.yaw)[:, None]
    local = jnp.stack([c * cen[..., 0] + s * cen[..., 1], -s * cen[..., 0] + c * cen[..., 1]], -1)
    z0, z1 = parts.z0.reshape(h, PARTS), parts.z1.reshape(h, PARTS)
    gpos = jnp.concatenate([local, ((z0 + z1) / 2)[..., None]], -1).reshape(-1, 3)
    r = parts.half[:, 0].reshape(h, PARTS)
    act = parts.active.reshape(h, PARTS)
    gsize = jnp.stack([r, (z1 - z0) / 2, jnp.zeros_like(r)], -1)
    gsize = jnp.where(act[..., None], gsize, 1e-3).reshape(-1, 3)
    gids = jnp.asarray(world.human_geom_ids).reshape(-1)
    model = model.replace(
        geom_pos=model.geom_pos.at[gids].set(gpos), geom_size=model.geom_size.at[gids].set(gsize)
    )
    return model, data


def step_robot(world: World, model: mjx.Model, data: mjx.Data, command) -> mjx.Data:
    """One control step: body-frame command (vx, vy, wz), already clipped, held for `substeps` MJX steps."""
    yaw = data.qpos[2]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    vx, vy, wz = command[0], command[1], command[2]
    ctrl = jnp.stack([c * vx - s * vy, s * vx + c * vy, wz])
    data = data.replace(ctrl=ctrl)

    def sub(d, _):
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(sub, data, None, length=world.cfg.substeps)
    return data
