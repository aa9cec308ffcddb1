"""How long the target walks in a zero-shot (Gym-UnrealCV, 500-step) episode: routes of EVT-Bench's 1-3 goals
against the protocol's own (`sim.env.ROUTE_GOALS`).

A target that reaches its last goal waits there, then stands. An EVT-Bench episode ends with the route, so
that never shows; a Gym-UnrealCV episode runs 500 steps whatever the route. For each zero-shot task this
draws ``--episodes`` episodes from `common.DEV_KEY` (`sim.env.draw_episode`, as `Env.reset` draws them) under
both goal settings and reports the share whose target is still walking or waiting at step 500 (its
reference length, `sim.humans.reference_steps`, reaches 500) and the share of all steps it stands; in the
Distractor task also the share of the steps its crosser stands at the end of its own route.

    python experiments/route_coverage.py --episodes 512   # -> results/route_coverage.md / _<card>.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.sim import humans as hu
from trackvla_jax.sim.env import ROUTE_GOALS, ZERO_SHOT_TASKS, draw_episode, zero_shot_config


def coverage(task: str, goals: tuple[int, int], episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(int [episodes] steps each target walks and waits, capped at 500; float [episodes] share of the 500
    steps the crosser, slot 1 of a DT episode, spends at the end of its route) with ``goals`` = (min, max)."""
    cfg = zero_shot_config(task)
    task_cfg = dataclasses.replace(cfg.task, min_goals=goals[0], max_goals=goals[1])
    keys = jax.random.split(jax.random.PRNGKey(common.DEV_KEY + 30), episodes)
    steps = cfg.eval_protocol.max_steps

    def draw(key):
        _, ep = draw_episode(key, cfg.scene, task_cfg)

        def walk(h, _):  # the people walk on their own (they do not react to the robot)
            h = hu.step_humans(h, cfg.robot.control_dt)
            return h, h.s[1] >= h.length[1]

        _, crosser_done = jax.lax.scan(walk, ep.humans, None, length=steps)
        return ep.reference_len, crosser_done.mean()

    ref, crosser = jax.jit(jax.vmap(draw))(keys)
    return np.asarray(ref), np.asarray(crosser)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=512, help="episodes per task and setting (default 512)")
    p.add_argument("--out", default="results", help="folder of route_coverage.md and the JSON")
    args = p.parse_args(argv)
    steps = zero_shot_config("single_target").eval_protocol.max_steps
    settings = {"EVT-Bench routes": ROUTE_GOALS["evt-bench"], "zero-shot routes": ROUTE_GOALS["unrealcv"]}
    t0, rows = time.perf_counter(), {}
    for task in ZERO_SHOT_TASKS:
        for name, goals in settings.items():
            ref, crosser = coverage(task, goals, args.episodes)
            rows[f"{task}/{name}"] = {
                "goals": list(goals),
                "walks_to_the_end": float(np.mean(ref >= steps)),
                "standing_steps": float(np.mean(np.maximum(steps - ref, 0)) / steps),
                "median_reference_len": float(np.median(ref)),
            }
            if ZERO_SHOT_TASKS[task][0] == "DT":
                rows[f"{task}/{name}"]["crosser_at_route_end"] = float(np.mean(crosser))
            print(task, name, rows[f"{task}/{name}"], flush=True)
    out = {"card": common.card(), "episodes": args.episodes, "steps": steps, "rows": rows,
           "wall_s": time.perf_counter() - t0}  # fmt: skip
    common.write_json(Path(args.out) / f"route_coverage_{common.slug(common.card())}.json", out)
    lines = ["# How long the zero-shot target walks (`experiments/route_coverage.py`)", "",
             f"{args.episodes} episodes per row from `DEV_KEY` + 30 ({out['card']}); {steps}-step episodes; "
             "'walks to the end': the target is still on its route (or waiting at its end) at the last step.",
             "'crosser at its route's end': the share of the steps the Distractor task's crosser (the "
             "look-alike that walks across the target's route) has finished its own route and stands.",
             "", "| task | routes (goals) | walks to the end % | steps standing % | median route steps | "
             "crosser at its route's end % |", "|---|---|---|---|---|---|"]  # fmt: skip
    for key, r in rows.items():
        task, name = key.split("/")
        crosser = f"{100 * r['crosser_at_route_end']:.1f}" if "crosser_at_route_end" in r else "-"
        lines.append(
            f"| {task} | {name} ({r['goals'][0]}-{r['goals'][1]}) | {100 * r['walks_to_the_end']:.1f} | "
            f"{100 * r['standing_steps']:.1f} | {r['median_reference_len']:.0f} | {crosser} |"
        )
    print(common.write_table(args.out, "route_coverage.md", lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
