"""Where an MJX-EVT step's time goes: each stage of `Env.step` compiled and timed alone, on one batch.

Stages, in the order `Env.step` runs them, all vmapped over the same worlds (DT split, random commands):
  * `physics`  MJX model from the scene, mocap humans posed, 5 substeps of `mjx.step` (contacts included);
  * `humans`   every human walks one control step;
  * `render`   the column ray caster alone (rgb, segmentation, depth of every view);
  * `observe`  render + labels (pixel counts, Polar-CoT label, contact flag) = what `observe` returns;
  * `freeze`   the select that keeps finished episodes as they were, over the whole state;
and the whole step, once as one jitted call and once per step of a 20-step ``lax.scan`` (as bench_sim).

    python experiments/profile_sim.py --out results --worlds 4096 --views 4 --size 64

Writes ``sim_profile_<device>.md`` / ``.json`` into ``--out``; prints the table last.
``python experiments/bench_sim.py --out results --summary-only`` then folds every ``sim_profile_*.json``
into ``sim.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.sim import humans as hu
from trackvla_jax.sim import physics, render_columns
from trackvla_jax.sim.env import EnvConfig, make_env


def profile(worlds: int, views: int, size: int) -> dict:
    env = make_env(EnvConfig(split="DT", num_views=views, image_size=size))
    states = jax.block_until_ready(
        jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), worlds))
    )
    lim = jnp.asarray(env.cfg.robot.limits)
    action = jax.random.uniform(jax.random.PRNGKey(1), (worlds, 3), minval=-lim, maxval=lim)
    world, cam = env.world, env.cfg.camera
    sim = states.sim

    def physics_stage(sim, a):
        def one(s, a):
            model = physics.world_model(world, s.scene.prisms)
            model, data = physics.set_humans(world, model, s.data, s.humans, hu.human_prisms(s.humans))
            return physics.step_robot(world, model, data, a).qpos

        return jax.vmap(one)(sim, a)

    def render_stage(sim):
        poses = jax.vmap(physics.robot_pose)(sim.data)
        parts = jax.vmap(hu.human_prisms)(sim.humans)
        return jax.vmap(lambda sc, p, q: render_columns.render(sc, p, q, cam)[:2])(sim.scene, parts, poses)

    def freeze_stage(old, new):  # as at the end of `Env.step`, one world at a time
        return jax.vmap(lambda o, n: jax.tree.map(lambda x, y: jnp.where(o.done, x, y), o, n))(old, new)

    step = jax.jit(jax.vmap(env.step))
    moved = jax.block_until_ready(step(states, action))
    stages = {
        "physics": (jax.jit(physics_stage), (sim, action), 5),
        "humans": (
            jax.jit(jax.vmap(lambda h: hu.step_humans(h, env.cfg.robot.control_dt))),
            (sim.humans,),
            5,
        ),
        "render": (jax.jit(render_stage), (sim,), 5),
        "observe": (jax.jit(jax.vmap(env.observe)), (sim,), 5),
        "freeze": (jax.jit(freeze_stage), (states, moved), 5),
        "step (one call)": (step, (states, action), 5),
        "step (in a 20-step scan)": (
            jax.jit(common.random_rollout(env, worlds)),
            (states, jax.random.PRNGKey(2)),
            3,
        ),
    }
    ms = {}
    for name, (fn, args, repeats) in stages.items():
        ms[name] = (
            1e3
            * common.best_time(fn, *args, repeats=repeats)[0]
            / (common.SIM_STEPS if "scan" in name else 1)
        )
        print(f"  {name}: {ms[name]:.2f} ms", flush=True)
    state_mb = sum(x.nbytes for x in jax.tree_util.tree_leaves(states)) / 2**20
    obs_mb = (states.obs.nbytes + states.info["seg"].nbytes) / 2**20
    return {
        "worlds": worlds,
        "views": views,
        "size": size,
        "ms": ms,
        "state_mib": state_mb,
        "obs_seg_mib": obs_mb,
    }


def table(kind: str, r: dict) -> str:
    whole = r["ms"]["step (one call)"]
    lines = [
        f"## {kind}: {r['worlds']} worlds x {r['views']} views x {r['size']} px"
        + (f" ({r['note']})" if r.get("note") else ""),
        "",
        f"State {r['state_mib']:,.0f} MiB for the batch, of which rgb + segmentation "
        f"{r['obs_seg_mib']:,.0f} MiB.",
        "",
        "| stage | ms | share of one step call |",
        "| --- | ---: | ---: |",
    ]
    for name, v in r["ms"].items():
        lines.append(f"| {name} | {v:.2f} | {v / whole:.0%} |")
    labels = r["ms"]["observe"] - r["ms"]["render"]
    parts = sum(r["ms"][k] for k in ("physics", "humans", "observe", "freeze"))
    lines += [
        "",
        f"Labels on top of rendering (observe - render): {labels:.2f} ms. Stages timed alone sum to "
        f"{parts:.2f} ms against {whole:.2f} ms for the fused step.",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--worlds", type=int, default=None, help="default 4096 on a GPU, 16 on a CPU")
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--size", type=int, default=64)
    args = ap.parse_args(argv)
    kind, tag = common.device_kind()
    worlds = args.worlds or (4096 if jax.devices()[0].platform == "gpu" else 16)
    print(f"device: {kind}; {worlds} worlds x {args.views} views x {args.size} px", flush=True)
    r = profile(worlds, args.views, args.size)
    print(json.dumps(r), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"sim_profile_{tag}.json").write_text(
        json.dumps({"device": kind, "jax": jax.__version__, **r}, indent=1)
    )
    text = table(kind, r)
    (out / f"sim_profile_{tag}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
