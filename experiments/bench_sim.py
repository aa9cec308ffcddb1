"""MJX-EVT throughput: world-steps/s and camera frames/s over worlds x views x resolution.

Each configuration times, on whatever device JAX has:
  * `step`    the whole environment step (MJX physics with contacts, walking humans, all cameras, labels and
              metrics) under random commands, as a jitted ``lax.scan`` of 20 steps vmapped over worlds;
  * `render`  the column ray caster alone on the same worlds (frames/s);
  * `physics` MJX alone (5 substeps of `mjx.step` per control step);
and, as the baseline in the same run, the brute-force per-pixel reference renderer on a smaller batch.

    python experiments/bench_sim.py --out results [--quick]

Writes ``sim_<device>.json`` and ``sim_<device>.md`` into ``--out`` and rebuilds ``sim.md`` there from every
``sim_*.json`` it holds (so CPU and GPU rows sit together); prints the table last.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.sim import humans, physics, render_columns, render_pixels
from trackvla_jax.sim.env import EnvConfig, make_env

# Candidates read off the profile tables; none of them is measured yet.
SPEEDUPS = """
## What would speed it up (candidates, not yet measured)

- Rendering is now most of a step. These rows test every prism in every view (`CameraConfig.cull_budget`
  None, the default, exact for any scene); the caster's per-view frustum culling (`cull_budget=n`) cuts
  the per-column candidate work by about the number of views wherever n prisms per view suffice.
- The select that freezes finished episodes reads and writes the whole state every step (a fifth of a
  step at 4096 worlds x 4 views): an auto-reset wrapper that replaces finished worlds in place, or a
  select over only the leaves a step changes, would remove most of it.
- The int32 segmentation is over half of the rgb + segmentation bytes of the state; its ids (-1 .. 8)
  fit in int8, which would shrink the state and that select with it.
- MJX physics runs 5 substeps with contacts for a planar base; fewer substeps, or contacts only against
  the geoms near the robot, would shorten it.
"""


def bench_config(worlds: int, views: int, size: int, split: str = "DT", reference_worlds: int = 0) -> dict:
    env = make_env(EnvConfig(split=split, num_views=views, image_size=size))
    t0 = time.perf_counter()
    states = jax.block_until_ready(
        jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), worlds))
    )
    reset_first_s = time.perf_counter() - t0
    rollout = jax.jit(common.random_rollout(env, worlds))
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(states, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t0
    step_s, _ = common.best_time(rollout, states, jax.random.PRNGKey(2))

    cam = env.cfg.camera
    parts = jax.vmap(humans.human_prisms)(states.sim.humans)
    poses = states.info["robot_pose"]
    render = jax.jit(jax.vmap(lambda sc, p, q: render_columns.render(sc, p, q, cam)))
    render_s, _ = common.best_time(render, states.sim.scene, parts, poses)

    def phys(s):
        m = jax.vmap(lambda p: physics.world_model(env.world, p))(s.sim.scene.prisms)
        d = jax.vmap(lambda mm, dd: physics.step_robot(env.world, mm, dd, jnp.array([0.5, 0.1, 0.3])))(
            m, s.sim.data
        )
        return d.qpos

    phys_s, _ = common.best_time(jax.jit(phys), states)

    row = {
        "worlds": worlds, "views": views, "size": size, "split": split,
        "reset_first_s": reset_first_s, "step_compile_s": compile_s,
        "world_steps_per_s": worlds * common.SIM_STEPS / step_s,
        "frames_per_s": worlds * common.SIM_STEPS * views / step_s,
        "render_frames_per_s": worlds * views / render_s,
        "physics_world_steps_per_s": worlds / phys_s,
        "step_ms": 1e3 * step_s / common.SIM_STEPS, "render_ms": 1e3 * render_s, "physics_ms": 1e3 * phys_s,
    }  # fmt: skip
    if reference_worlds:
        r = reference_worlds
        ref = jax.jit(jax.vmap(lambda sc, p, q: render_pixels.render_reference(sc, p, q, cam)))
        sl = lambda x: x[:r]
        ref_s, _ = common.best_time(
            ref, jax.tree.map(sl, states.sim.scene), jax.tree.map(sl, parts), poses[:r], repeats=2
        )
        fast_s, _ = common.best_time(
            render, jax.tree.map(sl, states.sim.scene), jax.tree.map(sl, parts), poses[:r]
        )
        row["reference_worlds"] = r
        row["reference_frames_per_s"] = r * views / ref_s
        row["fast_frames_per_s_same_batch"] = r * views / fast_s
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--configs", default=None, help="worlds:views:size,... (default depends on the device)")
    ap.add_argument("--summary-only", action="store_true", help="only rebuild sim.md from sim_*.json")
    args = ap.parse_args(argv)
    if args.summary_only:
        print(f"wrote {write_summary(Path(args.out))}")
        return
    dev = jax.devices()[0]
    gpu = dev.platform == "gpu"
    kind, tag = common.device_kind()
    if args.configs:
        configs = [tuple(int(v) for v in c.split(":")) for c in args.configs.split(",")]
    elif gpu:
        configs = [(1024, 4, 64), (4096, 4, 64), (2048, 1, 64), (1024, 4, 128)]
    else:
        configs = [(16, 1, 64), (64, 4, 64)] if not args.quick else [(8, 1, 32)]
    print(f"device: {kind} ({dev.platform}); configs {configs}", flush=True)
    rows = []
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, (w, v, s) in enumerate(configs):
        ref = (64 if gpu else 4) if i == 0 else 0
        row = bench_config(w, v, s, reference_worlds=ref)
        print(json.dumps(row), flush=True)
        rows.append(row)
        (out / f"sim_{tag}.json").write_text(
            json.dumps({"device": kind, "jax": jax.__version__, "rows": rows}, indent=1)
        )
    section = device_section(kind, dev.platform, jax.__version__, rows)
    (out / f"sim_{tag}.md").write_text(section)
    summary = write_summary(out)
    print(section)
    print(f"wrote {out / f'sim_{tag}.md'} and {summary}")


def device_section(kind: str, platform: str, jax_version: str, rows: list[dict]) -> str:
    """The markdown table of one device's rows, with where a step's time goes."""
    lines = [
        f"## {kind} ({platform}), jax {jax_version}",
        "",
        "| worlds | views | px | world-steps/s | camera frames/s (full step) | render-only frames/s | "
        "physics-only world-steps/s | step ms | render ms | physics ms | compile s |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    notes = sorted({r["note"] for r in rows if r.get("note")})
    mark = lambda r: " " + "*" * (notes.index(r["note"]) + 1) if r.get("note") else ""
    for r in rows:
        lines.append(
            f"| {r['worlds']}{mark(r)} | {r['views']} | {r['size']} | {r['world_steps_per_s']:,.0f} | "
            f"{r['frames_per_s']:,.0f} | "
            f"{r['render_frames_per_s']:,.0f} | {r['physics_world_steps_per_s']:,.0f} | {r['step_ms']:.1f} | "
            f"{r['render_ms']:.1f} | {r['physics_ms']:.1f} | {r['step_compile_s']:.0f} |"
        )
    if notes:
        lines += [""] + [f"{'*' * (i + 1)} {n}." for i, n in enumerate(notes)]
    lines += ["", "Where a step's time goes (each part timed alone, as a share of the whole step):", ""]
    for r in rows:
        ren, phy = r["render_ms"] / r["step_ms"], r["physics_ms"] / r["step_ms"]
        rest = (
            f"the rest (humans, labels, metrics, glue) {1 - ren - phy:.0%}"
            if ren + phy <= 1
            else "timed alone the two add up to more than the fused step"
        )
        lines.append(
            f"- {r['worlds']}{mark(r)} worlds x {r['views']} views x {r['size']} px: rendering {ren:.0%}, "
            f"MJX physics {phy:.0%}, {rest}"
        )
    r0 = rows[0]
    if "reference_frames_per_s" in r0:
        lines += [
            "",
            f"Baseline (same run, {r0['reference_worlds']} worlds, {r0['views']} views, {r0['size']} px): "
            f"brute-force per-pixel reference renderer {r0['reference_frames_per_s']:,.0f} frames/s vs "
            f"column caster {r0['fast_frames_per_s_same_batch']:,.0f} frames/s "
            f"({r0['fast_frames_per_s_same_batch'] / r0['reference_frames_per_s']:.1f}x).",
        ]
    return "\n".join(lines) + "\n"


def write_summary(out: Path) -> Path:
    """``sim.md``: every device's section from the ``sim_*.json`` files in ``out``, CPU first."""
    files = [f for f in out.glob("sim_*.json") if not f.stem.startswith("sim_profile_")]
    files = sorted(files, key=lambda f: (not f.stem.startswith("sim_cpu"), f.stem))
    sections = []
    for f in files:
        d = json.loads(f.read_text())
        platform = "cpu" if f.stem.startswith("sim_cpu") else "gpu"
        sections.append(device_section(d["device"], platform, d["jax"], d["rows"]))
    profiles = []
    for f in sorted(out.glob("sim_profile_*.json")):
        from profile_sim import table as profile_table

        d = json.loads(f.read_text())
        profiles.append(profile_table(d["device"], d))
    text = (
        "# MJX-EVT throughput\n\n"
        "`experiments/bench_sim.py`: the whole environment step (MJX physics with contacts, walking humans, "
        "every camera, labels, metrics) under random commands, jitted, 20 steps scanned, vmapped over "
        "worlds; DT split. Each device's rows come from its own run (`sim_<device>.json`).\n\n"
        + "\n".join(sections)
    )
    if profiles:
        text += (
            "\n# Where the time goes\n\n"
            "`experiments/profile_sim.py`: every stage of `Env.step` compiled and timed alone on the same "
            "batch (`sim_profile_<device>.json`).\n\n" + "\n".join(profiles) + SPEEDUPS
        )
    path = out / "sim.md"
    path.write_text(text)
    return path


if __name__ == "__main__":
    main()
