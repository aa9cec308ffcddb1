"""The zero-shot table on MJX-EVT: Gym-UnrealCV's rules on what training never draws, EL and SR.

Tasks (`sim.env.ZERO_SHOT_TASKS`, each `sim.env.zero_shot_config`): Single Target (STT), Distractor (DT) and
Unseen Objects (STT with mannequins, a furniture kind no training scene has). In every task the target
wears a held-out outfit at a held-out height (`sim.holdout`; training draws ``data.appearances="seen"``)
in an apartment larger than any training draws; 500 steps, lost after 50 steps out of the front view,
EL = steps lasted, SR = episodes that last all 500. Rows: trained policies (``--trackvla NAME=WORKDIR``,
marked when their run drew held-out appearances), the privileged expert, `box_servo` (perfect-detector
IBVS), the colour servo, random, stationary; one bank per task from ``common.EVAL_KEY + 10 + task index``
(nothing trains or tunes on it), every row on the same episodes; 95% intervals.

    python experiments/zero_shot.py eval --episodes 1024 --trackvla run6=runs/s64r6
    python experiments/zero_shot.py eval --tasks distractor    # re-measure one task, keep the others' rows
    python experiments/zero_shot.py eval --baselines --trackvla run6=runs/s64r6   # add a trained row
    python experiments/zero_shot.py report        # -> results/zero_shot.md from every zero_shot_*.json
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import jax
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

log = logging.getLogger("zero_shot")
INTRO = (
    "Gym-UnrealCV rules: 500 steps, lost after 50 steps with the target out of the front view; "
    "EL = steps lasted, SR = episodes lasting all 500. Every route has 4 goals (`sim.env.ROUTE_GOALS`), so "
    "the target, and the Distractor task's crosser after crossing, keep walking for the whole episode. "
    "Held out of training: the target's outfit "
    "and height (`sim.holdout`), apartments of 14-17 m (training: 8-14 m) and, in Unseen Objects, "
    "mannequins. One bank per task (`EVAL_KEY` + 10 + task), every row on it; 95% intervals."
)
RECORDS = ("success", "length", "tracking_rate", "collision", "lost")
TITLES = {"single_target": "Single Target", "distractor": "Distractor", "unseen_objects": "Unseen Objects"}
# the paper's Gym-UnrealCV table (EL / SR per task; another simulator, for reference only)
PAPER = {"TrackVLA++ (front view)": ("500", "100", "484", "92", "500", "100"),
         "TrackVLA": ("500", "100", "474", "91", "500", "100"),
         "EVT": ("490", "95", "459", "81", "480", "96")}  # fmt: skip


def evaluate_rows(args) -> dict:
    from trackvla_jax import agent
    from trackvla_jax.sim import evaluate, policies
    from trackvla_jax.sim.env import ZERO_SHOT_TASKS, make_env, zero_shot_config

    out = {"card": common.card(), **common.bank_of(args), "rows": {}}
    path = Path(args.out) / f"zero_shot_{common.slug(common.card())}.json"
    old = common.partial_table(path, args, ["--tasks", "--baselines"])  # the other rows stay as measured
    out["rows"], out["row_wall_s"] = old.get("rows", {}), old.get("row_wall_s", {})
    t0 = time.perf_counter()
    pols = []
    for name, cfg, params in common.trained_runs(args.trackvla):
        if cfg.model.num_views != 1:
            raise SystemExit(
                f"--trackvla {name}: the zero-shot table is single-view; {name} has {cfg.model.num_views}"
            )
        label = name if cfg.data.appearances == "seen" else f"{name} (saw held-out appearances)"
        pols.append(agent.sim_policy(params, cfg.model, name=label))
    pols += [policies.POLICIES[name]() for name in common.baselines(args)]
    if not pols:
        raise SystemExit("--baselines given bare and no --trackvla: no row to measure")
    pols = policies.menu(pols)  # one compile
    for i, task in enumerate(ZERO_SHOT_TASKS):  # i: the task's bank, whichever tasks are measured
        if args.tasks and task not in args.tasks:
            continue
        env = make_env(zero_shot_config(task, num_views=1, image_size=args.image_size))
        worlds = out["worlds"]
        key = jax.random.PRNGKey(common.EVAL_KEY + 10 + i)
        bank = evaluate.episode_bank(env, key, worlds, -(-args.episodes // worlds), reset_batch=256)
        for pol in pols:
            name = pol.name
            recs, timing = evaluate.run_episodes(
                env, pol, jax.random.PRNGKey(0), args.episodes, worlds, bank=bank, label=f"{name} on {task}"
            )
            row = f"{task}/{name}"
            out["rows"][row] = {k: np.asarray(recs[k], float).tolist() for k in RECORDS}
            out["row_wall_s"][row] = timing["wall_s"]
            log.info("%-14s %-12s EL %5.1f  SR %5.1f%%  (%.0f s)", task, name, np.mean(recs["length"]),
                     100 * np.mean(recs["success"]), timing["wall_s"])  # fmt: skip
        out["wall_s"] = time.perf_counter() - t0
        common.write_json(path, out)  # after every task: a run cut short keeps what it measured
    return out


def report(args) -> str:
    files = sorted(Path(args.out).glob("zero_shot_*.json"))
    if not files:
        raise SystemExit(f"--out: no zero_shot_*.json in {args.out}; run eval first")
    head = "| policy | " + " | ".join(f"{t} EL | {t} SR %" for t in TITLES.values()) + " |"
    lines = ["# Zero-shot table on MJX-EVT (`experiments/zero_shot.py`)", "", INTRO, ""]
    for f in files:
        r = json.loads(f.read_text())
        lines += [f"## {r['card']}: {r['episodes']} episodes per cell, 1 view, {r['image_size']} px", "",
                  head, "|---|" + "---|" * 6]  # fmt: skip
        for name in dict.fromkeys(k.split("/", 1)[1] for k in r["rows"]):
            cells = [r["rows"].get(f"{t}/{name}") for t in TITLES]
            cell = lambda c: (common.rate_cell(c, "length", False), common.rate_cell(c, "success"))
            pairs = [cell(c) if c else ("-", "-") for c in cells]
            txt = [x for pair in pairs for x in pair]
            lines.append(f"| {name} | " + " | ".join(txt) + " |")
        lines.append("")
    lines += ["The paper's Gym-UnrealCV rows (another simulator, for reference only):",
              "", head, "|---|" + "---|" * 6]  # fmt: skip
    for name, cells in PAPER.items():
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return common.write_table(args.out, "zero_shot.md", lines)


def main(argv=None) -> int:
    p = common.table_parser(__doc__, "trained 1-view policies", episodes_help="episodes per task")
    p.add_argument("--tasks", nargs="+", choices=list(TITLES), default=None,
                   help="eval: measure these tasks only; the JSON keeps the other tasks' rows")  # fmt: skip
    return common.run_modes(p.parse_args(argv), evaluate_rows, report)


if __name__ == "__main__":
    raise SystemExit(main())
