"""Reference policies of MJX-EVT: the privileged expert, two image servos, random and stationary.

A policy is a pair of pure functions over one world (vmap them for batches):

    carry = policy.init(state)                      # at the start of every episode
    carry, action = policy.act(carry, state, key)   # action: body-frame (vx, vy, wz)

Only `expert` reads privileged data (`state.sim`, `state.info`), and `box_servo` the target's mask;
`color_servo` sees what a learned policy sees: `state.obs` and `state.instruction`.

* `expert`: follows the target's own (collision-free) route and keeps `gap` metres of it behind the target,
  facing the target, sidestepping other humans. It is the upper-bound row and the data generator.
* `color_servo`: the analogue of the paper's IBVS row. It masks front-camera pixels whose chromaticity matches
  the instruction's shirt colour (pants colour when the shirt is white, black or gray), servos the mask
  centroid's bearing to 0 and its apparent height to the height of a person at 2 m, and turns towards the
  side it last saw the target when the mask is empty.
* `box_servo`: the paper's IBVS row with a perfect detector: the same servo law on the target's own
  pixels (its rendered mask, any view), so it reads that one privileged field.
* `random`: uniform commands within the limits. `stationary`: zeros.
* `mixture`: the DAgger / DART data policy: per step the expert's command (with noise) with probability
  beta, else the learner's; both carries advance every step, so the expert can relabel any visited state.
* `replay`: recorded commands played open loop (re-simulates an episode from its reset key).
* `menu`: several policies as one program, so an evaluation of them all on one bank compiles once.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.polar_cot import wrap_angle
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim.robot import RobotConfig
from trackvla_jax.tokenizer import COLOR_NAMES, WordTokenizer

__all__ = [
    "POLICIES", "Policy", "box_servo", "color_servo", "expert", "menu", "mixture", "random_policy",
    "replay", "stationary",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Policy:
    """``init(state) -> carry`` and ``act(carry, state, key) -> (carry, command [3])``, pure and vmap-able.

    A learned policy may also give its ``params`` and ``bind(params) -> Policy``, the same policy at other
    parameters: `sim.evaluate` then compiles one program per (environment, ``bind``) and passes the
    parameters as its argument, so equal policies at other parameters reuse it.
    """

    name: str
    init: Callable
    act: Callable
    privileged: bool = False
    params: Any = None
    bind: Callable | None = None


def _world_to_body(yaw, v):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1]])


def expert(
    robot: RobotConfig | None = None,
    gap: float = 2.0,
    lookahead: float = 0.45,
    k_pos: float = 1.6,
    k_yaw: float = 2.5,
    avoid_radius: float = 0.9,
) -> Policy:
    """The privileged route-following expert (carry: the robot's progress along the target's route, m)."""
    robot = robot or RobotConfig()

    def init(state):
        return jnp.zeros((), jnp.float32)

    def act(progress, state, key):
        del key
        h = state.sim.humans
        route, cum = h.route[0], h.cum[0]
        pose = state.info["robot_pose"]
        xy, yaw = pose[:2], pose[2]
        s_t = h.s[0]
        to_t = h.xy[0] - xy
        dist_t = jnp.linalg.norm(to_t)
        walking = s_t < cum[-1]
        seen = state.info["target_pixels"][0] > 0
        well_seen = state.info["front_frac"] > 0.015
        # keep `gap` of route behind a walking target; close in to 1.5 m when it stops or hides round a corner
        # and to 1.15 m when it has stopped where the robot cannot see it well (an occluder in between)
        want_gap = jnp.where(walking & seen, gap, jnp.where(walking | well_seen, 1.5, 1.15))
        s_goal = jnp.maximum(s_t - want_gap, 0.0)
        # the robot's progress: nearest route vertex not behind the last progress and not past the target
        d2 = jnp.sum(jnp.square(route - xy), -1)
        ok = (cum >= progress - 0.5) & (cum <= s_t)
        nearest = jnp.argmin(jnp.where(ok, d2, jnp.inf))
        progress = jnp.maximum(progress, jnp.minimum(cum[nearest], s_goal))
        # the farthest of a few lookaheads that the robot can drive to in a straight line (no corner cutting)
        grid = hu.plan_grid(state.sim.scene)
        # (first: straight to the goal point itself when nothing is in between: shortcuts after sidesteps)
        looks = jnp.array([jnp.inf, lookahead, 0.6 * lookahead, 0.3 * lookahead])
        cands = jnp.minimum(progress + looks, s_goal)
        pts = jax.vmap(lambda c: hu.route_position(route, cum, c))(cands)
        clear = jax.vmap(lambda p: hu.segment_clear(grid, xy, p, skip=0.3))(pts)
        pick = jnp.argmax(clear)  # the first clear one; else creep along the route with the shortest
        carrot_s = jnp.where(jnp.any(clear), cands[pick], cands[-1])
        carrot = hu.route_position(route, cum, carrot_s)
        ahead = hu.route_position(route, cum, carrot_s + 0.3) - carrot
        speed_ff = h.speed[0, jnp.minimum(h.t, h.speed.shape[1] - 1)]
        ff = jnp.where(walking & (s_t > want_gap), speed_ff, 0.0) * ahead / (jnp.linalg.norm(ahead) + 1e-6)
        # advance only while farther than the wanted distance (the robot may start off the route, near it)
        advance = jnp.clip((dist_t - (want_gap - 0.4)) / 0.4, 0.0, 1.0)
        v = advance * (k_pos * (carrot - xy) + ff)
        # the target walks towards the robot: step off its path, sideways, and back off
        t_vel = hu.route_position(route, cum, s_t + 0.4) - h.xy[0]
        t_dir = t_vel / (jnp.linalg.norm(t_vel) + 1e-6)
        coming = (jnp.dot(-to_t, t_dir) > 0) & walking & (dist_t < 2.0)
        lateral = -to_t - jnp.dot(-to_t, t_dir) * t_dir
        side = jnp.where(
            jnp.linalg.norm(lateral) > 1e-3,
            lateral / (jnp.linalg.norm(lateral) + 1e-6),
            jnp.stack([-t_dir[1], t_dir[0]]),
        )
        v = v + jnp.where(coming, 1.0, 0.0) * side
        too_close = jnp.where(walking | well_seen, 1.3, 1.05)
        v = v - jnp.where(dist_t < too_close, (too_close - dist_t) * 2.5, 0.0) * to_t / (dist_t + 1e-6)
        # stopped target still hidden from up close: look round the occluder by circling it slowly
        circle = ~walking & ~well_seen & (dist_t < 1.6)
        v = v + jnp.where(circle, 0.35, 0.0) * jnp.stack([-to_t[1], to_t[0]]) / (dist_t + 1e-6)
        # sidestep other humans
        rel = xy[None] - h.xy[1:]
        dist = jnp.linalg.norm(rel, axis=-1)
        push = jnp.where(h.active[1:] & (dist < avoid_radius), (avoid_radius - dist) / (dist + 1e-6), 0.0)
        push = 1.5 * jnp.sum(push[:, None] * rel, 0)
        # mostly sideways to the way the robot wants to go, so it slips past instead of stopping
        heading = v / (jnp.linalg.norm(v) + 1e-6)
        v = v + push - 0.7 * jnp.minimum(jnp.dot(push, heading), 0.0) * heading
        bearing = wrap_angle(jnp.arctan2(to_t[1], to_t[0]) - yaw)
        # a target almost straight behind: always turn counter-clockwise (no flip-flop across +-pi)
        wz = jnp.where(jnp.abs(bearing) > 2.6, robot.max_wz, k_yaw * bearing)
        cmd = jnp.concatenate([_world_to_body(yaw, v), wz[None]])
        return progress, cmd

    return Policy("expert", init, act, privileged=True)


_TOK = WordTokenizer()
_COLOR_WORD_IDS = np.array([_TOK.id(c) for c in COLOR_NAMES], np.int32)
_ACHROMATIC = np.array([c in ("white", "black", "gray") for c in COLOR_NAMES])


def color_servo(
    hfov: float = math.pi / 2,
    height_2m_frac: float = 0.42,
    k_yaw: float = 2.0,
    k_dist: float = 1.2,
    tol: float = 0.06,
) -> Policy:
    """Image-only colour-mask servoing (carry: (last seen bearing, frames since seen)).

    Its commands go through the environment's clipping like any other policy's, so it needs no limits.
    """
    palette = jnp.asarray(hu.COLORS_RGB)
    chroma = palette / jnp.sum(palette, -1, keepdims=True)

    def act(carry, state, key):
        del key
        ins = state.instruction
        # colour words in order of appearance: shirt first, then pants
        is_color = jnp.any(ins[:, None] == jnp.asarray(_COLOR_WORD_IDS)[None], -1)
        color_idx = jnp.argmax(ins[:, None] == jnp.asarray(_COLOR_WORD_IDS)[None], -1)
        order = jnp.cumsum(is_color) * is_color
        shirt = jnp.sum(jnp.where(order == 1, color_idx, 0))
        pants = jnp.sum(jnp.where(order == 2, color_idx, 0))
        has_colors = jnp.sum(is_color) >= 2
        pick = jnp.where(jnp.asarray(_ACHROMATIC)[shirt] & ~jnp.asarray(_ACHROMATIC)[pants], pants, shirt)
        img = state.obs[0].astype(jnp.float32) / 255.0  # front view [H, W, 3]
        bright = jnp.sum(img, -1, keepdims=True)
        c = img / jnp.maximum(bright, 1e-3)
        want = chroma[pick]
        lum = jnp.sum(palette[pick])
        achrom = jnp.asarray(_ACHROMATIC)[pick]
        # chromatic colours: match chromaticity; achromatic ones: match brightness of a grey-ish pixel
        match_c = jnp.linalg.norm(c - want, axis=-1) < tol
        greyish = jnp.linalg.norm(c - 1.0 / 3.0, axis=-1) < 0.03
        match_a = greyish & (jnp.abs(bright[..., 0] - lum) < 0.25)
        mask = jnp.where(achrom, match_a, match_c) & has_colors
        n, bearing, span = _measure(mask[None], hfov)
        # the mask covers the shirt (~35% of a person) or the pants (~47%): scale to the person's height
        person = span / jnp.where(pick == pants, 0.47, 0.35) * 0.9
        return _servo(carry, n >= 4, bearing, person, height_2m_frac, k_yaw, k_dist)

    return Policy("color_servo", _servo_init, act)


def box_servo(
    hfov: float = math.pi / 2,
    hold_height: float = 0.6,
    k_yaw: float = 1.5,
    k_dist: float = 4.0,
    min_pixels: int = 4,
) -> Policy:
    """IBVS on a ground-truth detector: the target's own pixels (`state.info["seg"] == 1`, every view).

    The paper's IBVS row servos on the box of a detector (GroundingDINO); this one is given the truth, so it
    is that row with a perfect detector (no miss, no look-alike taken for the target). It reads one
    privileged field, the target's mask, and nothing else: it turns to the bearing of the view that shows
    most of the target and drives so that the mask is ``hold_height`` of the image high (a 1.7 m person in
    the 90 deg camera: 0.425 at 2 m, 0.6 at 1.4 m); target unseen: as `color_servo`. The defaults are the
    best of a grid search on development banks (`experiments/tune_box_servo.py`,
    ``results/box_servo_tuning_cpu.json``: SR 70% mean over STT and DT there).
    """

    def act(carry, state, key):
        del key
        n, bearing, span = _measure(state.info["seg"] == 1, hfov)
        return _servo(carry, n >= min_pixels, bearing, span, hold_height, k_yaw, k_dist)

    return Policy("box_servo", _servo_init, act, privileged=True)


def _measure(mask, hfov: float):
    """(pixels, bearing, height) of the target in the view of ``mask`` bool [N, H, W] with most pixels.

    View v looks v * 2 pi / N to the left of the robot's heading (the camera rig); bearing (rad) of the
    mask's mean column, height = rows from its top to its bottom pixel / H.
    """
    views, hgt, wid = mask.shape
    counts = jnp.sum(mask, axis=(1, 2))
    v = jnp.argmax(counts)
    m = mask[v]
    n = counts[v]
    cols = jnp.arange(wid, dtype=jnp.float32)
    cx = jnp.sum(m * cols[None]) / jnp.maximum(n, 1)
    u = 1.0 - (cx + 0.5) * 2.0 / wid
    bearing = jnp.arctan(u * math.tan(hfov / 2))
    if views > 1:
        bearing = wrap_angle(bearing + v * (2 * math.pi / views))
    row_any = jnp.any(m, axis=1)
    top = jnp.argmax(row_any)
    bottom = hgt - 1 - jnp.argmax(row_any[::-1])
    return n, bearing, (bottom - top + 1).astype(jnp.float32) / hgt


def _servo_init(state):
    """The image servos' carry at an episode's start: (last seen bearing 0, steps since seen 0)."""
    del state
    return (jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))


def _servo(carry, seen, bearing, person, hold_height: float, k_yaw: float, k_dist: float):
    """The servo law of both image baselines: (new carry, command [3]) from what was measured.

    Seen: turn the bearing to 0 (``k_yaw``) and drive the apparent person height ``person`` (image
    fraction) to ``hold_height``; unseen: stand and turn towards the side the target was last seen.
    carry: (last seen bearing, steps since seen).
    """
    last_bearing, unseen = carry
    dist_err = jnp.clip(hold_height / jnp.maximum(person, 1e-3) - 1.0, -1.0, 1.0)
    vx = jnp.where(seen, k_dist * dist_err * 2.0, 0.0)
    wz = jnp.where(seen, k_yaw * bearing, jnp.where(last_bearing >= 0, 1.0, -1.0) * 0.9)
    new_carry = (jnp.where(seen, bearing, last_bearing), jnp.where(seen, 0, unseen + 1))
    return new_carry, jnp.stack([vx, jnp.zeros(()), wz])


def random_policy(robot: RobotConfig | None = None) -> Policy:
    robot = robot or RobotConfig()
    lim = jnp.asarray(robot.limits)

    def init(state):
        return jnp.zeros(())

    def act(carry, state, key):
        return carry, jax.random.uniform(key, (3,), minval=-lim, maxval=lim)

    return Policy("random", init, act)


def stationary() -> Policy:
    def init(state):
        return jnp.zeros(())

    def act(carry, state, key):
        return carry, jnp.zeros((3,))

    return Policy("stationary", init, act)


def mixture(learner: Policy, teacher: Policy, beta, noise=0.0, robot: RobotConfig | None = None) -> Policy:
    """DAgger's mixture policy (carry: (learner carry, teacher carry)).

    Each step both policies act on the state (so the teacher's carry, e.g. the expert's route progress,
    follows the visited states); the teacher's command is executed with probability ``beta`` and then
    perturbed by Gaussian noise of std ``noise`` times the robot's limits (DART), else the learner's is.
    ``beta`` and ``noise`` may be traced (one compiled collection serves every round of a schedule).
    """
    robot = robot or RobotConfig()
    lim = jnp.asarray(robot.limits, jnp.float32)

    def init(state):
        return (learner.init(state), teacher.init(state))

    def act(carry, state, key):
        k_learner, k_teacher, k_pick, k_noise = jax.random.split(key, 4)
        c_learner, a_learner = learner.act(carry[0], state, k_learner)
        c_teacher, a_teacher = teacher.act(carry[1], state, k_teacher)
        a_teacher = a_teacher + noise * lim * jax.random.normal(k_noise, (3,))
        pick = jax.random.uniform(k_pick) < beta
        action = jnp.where(pick, a_teacher, jnp.asarray(a_learner, jnp.float32))
        return (c_learner, c_teacher), action

    return Policy(f"mixture({learner.name}, {teacher.name})", init, act)


def replay(actions) -> Policy:
    """Recorded commands ``actions`` float [T, 3] played open loop (carry: the step index).

    Replaying an episode's executed commands from its reset key reproduces the episode (the simulator is
    deterministic), so (reset key, commands) is all an episode needs to be re-simulated and re-rendered.
    """
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim != 2 or actions.shape[-1] != 3:
        raise ValueError(f"actions: expected float [T, 3] commands (vx, vy, wz), got {actions.shape}")

    def init(state):
        return jnp.zeros((), jnp.int32)

    def act(t, state, key):
        del state, key
        return t + 1, actions[jnp.minimum(t, actions.shape[0] - 1)]

    return Policy("replay", init, act)


def menu(pols: Sequence[Policy]) -> tuple[Policy, ...]:
    """``pols`` as policies of one shared ``bind``: `sim.evaluate` then compiles a single rollout for all.

    Returned policy i acts as ``pols[i]`` (same name, commands and keys) with parameters (i, every policy's
    ``params``); its step is a `lax.switch` on i, which stays a branch (not a select of all) under a vmap
    over worlds because i is not batched. carry: the tuple of every policy's carry (the others stay as
    ``init`` left them). A policy with ``bind`` is rebound to its parameters, so they are an argument of
    the program, not constants in it. Compiling the environment once instead of once a policy is what
    saves: on CPU it is most of a short evaluation's time.
    """
    pols = tuple(pols)
    if not pols or not all(isinstance(p, Policy) for p in pols):
        raise ValueError(f"pols: expected a non-empty sequence of Policy, got {pols!r}")
    privileged = any(p.privileged for p in pols)

    def bind(params):
        index, each = params
        bound = [p if p.bind is None else p.bind(q) for p, q in zip(pols, each, strict=True)]

        def init(state):
            return tuple(b.init(state) for b in bound)

        def branch(j):
            def run(carry, state, key):
                c, action = bound[j].act(carry[j], state, key)
                return (*carry[:j], c, *carry[j + 1 :]), jnp.asarray(action, jnp.float32)

            return run

        def act(carry, state, key):
            return jax.lax.switch(index, [branch(j) for j in range(len(bound))], carry, state, key)

        return Policy("menu", init, act, privileged)

    each = tuple(p.params for p in pols)
    return tuple(
        dataclasses.replace(
            bind((jnp.int32(i), each)), name=p.name, privileged=p.privileged,
            params=(jnp.int32(i), each), bind=bind,
        )
        for i, p in enumerate(pols)
    )  # fmt: skip


POLICIES = {
    "expert": expert, "box_servo": box_servo, "color_servo": color_servo, "random": random_policy,
    "stationary": stationary,
}  # fmt: skip
