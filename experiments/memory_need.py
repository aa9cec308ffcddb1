"""How often MJX-EVT asks for memory beyond the history window: target-unseen gaps along good trajectories.

    python experiments/memory_need.py eval --episodes 1024 --out results     # then: report --out results

A policy whose history holds the last H frames has no frame of the target when it reappears after being
unseen for >= H steps: only TIM (or its absence) can tell the target from anyone else then. This counts
such gaps along the trajectories of the privileged expert, of the box servo (IBVS on the target's true
mask) and of any ``--trackvla NAME=WORKDIR`` policy, on STT / DT / AT episodes of development banks
(``common.DEV_KEY``, so the finding may steer the ablation's design without touching its evaluation banks).
"Unseen" is the Polar-CoT label's rule (`sim.env`: too few target pixels in every view, or beyond the polar
grid's range). Per episode (alive steps only): the longest gap that ends with the target seen again, and
whether a gap of >= H steps ends with another person in view at that step. H = 8 (`tiny`), 16
(`scratch64`) and 32 (`small`, `paper-7b`).

Writes ``memory_need_<card>.json`` (per-episode values) and ``memory_need.md``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

log = logging.getLogger("memory_need")
SPLITS = ("STT", "DT", "AT")
POLICIES = ("expert", "box_servo")
WINDOWS = (8, 16, 32)
ABOUT = (
    "A gap: a run of steps with the target unseen (the Polar-CoT label's rule: too few of its pixels in "
    "every view, or beyond the polar grid's 5 m) after it was seen, ended by seeing it again. After a gap of "
    ">= H steps the last H frames hold no view of the target, so a model with an H-frame history can only "
    "tell it apart through TIM. Columns H: the episodes (%, 95% Wilson interval) with at least one such gap "
    "re-acquired, and in brackets those where another person was in view at that moment. H = 8 is `tiny`'s "
    "history, 16 `scratch64`'s, 32 `small`'s and `paper-7b`'s. Development banks (`DEV_KEY`), 1 view."
)


def gaps(seen: np.ndarray, others: np.ndarray, alive: np.ndarray) -> list[tuple[int, bool]]:
    """(length, another person in view at the end) of every unseen run of one episode that follows a seen
    step and ends with the target seen again, over its alive steps (bool [T] each)."""
    out, run, seen_once = [], 0, False
    for s, o, a in zip(seen, others, alive):
        if not a:
            break
        if s:
            if seen_once and run > 0:
                out.append((run, bool(o)))
            run, seen_once = 0, True
        elif seen_once:
            run += 1
    return out


def episode_stats(seen, others, alive) -> dict[str, list]:
    """Per episode of [E, T] arrays: the longest re-acquired gap (0 if none), and for each window H whether a
    gap >= H ended with the target back in view, and whether another person was in view then too."""
    rows = {
        "longest": [],
        **{f"reacquired_{h}": [] for h in WINDOWS},
        **{f"crowded_{h}": [] for h in WINDOWS},
    }
    for s, o, a in zip(seen, others, alive):
        g = gaps(s, o, a)
        rows["longest"].append(max((n for n, _ in g), default=0))
        for h in WINDOWS:
            rows[f"reacquired_{h}"].append(any(n >= h for n, _ in g))
            rows[f"crowded_{h}"].append(any(n >= h and o for n, o in g))
    return rows


def _record(tr):
    info, s = tr.state.info, tr.state
    return {
        "seen": info["label_valid"],
        "others": jnp.any(info["seg"] >= 2),  # any other person's pixels, in any view
        "alive": ~s.done,
    }


def evaluate_rows(args) -> dict:
    from trackvla_jax import agent
    from trackvla_jax.sim import evaluate, policies
    from trackvla_jax.sim.env import EnvConfig, make_env

    pols = [policies.POLICIES[name]() for name in POLICIES]
    for name, cfg, params in common.trained_runs(args.trackvla):
        if (cfg.model.num_views, cfg.model.image_size) != (1, args.image_size):
            raise SystemExit(f"--trackvla {name}: expected a 1-view model at {args.image_size} px")
        pols.append(agent.sim_policy(params, cfg.model, name=name))

    out = {"card": common.card(), "episodes": args.episodes, "image_size": args.image_size, "rows": {}}
    path = Path(args.out) / f"memory_need_{common.slug(common.card())}.json"
    t0 = time.perf_counter()
    for i, split in enumerate(SPLITS):
        env = make_env(EnvConfig(split=split, num_views=1, image_size=args.image_size))
        bank = evaluate.episode_bank(env, jax.random.PRNGKey(common.DEV_KEY + 20 + i), args.episodes, 1)
        for pol in pols:
            name = pol.name
            rec = common.first_episodes(env, pol, bank, _record)
            rows = episode_stats(rec["seen"], rec["others"], rec["alive"])
            rows["unseen_frac"] = (~rec["seen"] & rec["alive"]).sum(1) / np.maximum(rec["alive"].sum(1), 1)
            out["rows"][f"{split}/{name}"] = {k: np.asarray(v, float).tolist() for k, v in rows.items()}
            log.info("%s %-9s episodes with a gap >= 16 steps re-acquired: %.1f%%  (%.0f s)", split, name,
                     100 * np.mean(rows["reacquired_16"]), time.perf_counter() - t0)  # fmt: skip
        out["wall_s"] = time.perf_counter() - t0
        common.write_json(path, out)  # after every split: a run cut short keeps what it measured
    return out


def _wilson_cell(flags) -> str:
    """``"mean [lo, hi]"`` in percent of per-episode booleans, with the Wilson interval of an SR cell."""
    return common.rate_cell({"success": flags}, "success")


def report(args) -> str:
    files = sorted(Path(args.out).glob("memory_need_*.json"))
    if not files:
        raise SystemExit(f"--out: no memory_need_*.json in {args.out}; run eval first")
    head = "| split | trajectories of | unseen steps % | longest gap p50 / p90 / max | " + " | ".join(
        f"gap >= {h} re-acquired % (another person in view)" for h in WINDOWS
    )
    lines = ["# Memory beyond the history window on MJX-EVT (`experiments/memory_need.py`)", "", ABOUT, ""]
    for f in files:
        r = json.loads(f.read_text())
        title = (
            f"## {r['card']}: {r['episodes']} development episodes per split, 1 view, {r['image_size']} px"
        )
        lines += [title, "", head + " |", "|---|---|---|---|" + "---|" * len(WINDOWS)]
        for key, row in r["rows"].items():
            split, name = key.split("/")
            longest = np.asarray(row["longest"])
            q = "{:.0f} / {:.0f} / {:.0f}".format(*np.percentile(longest, [50, 90, 100]))
            cells = [
                f"{_wilson_cell(row[f'reacquired_{h}'])} ({_wilson_cell(row[f'crowded_{h}'])})"
                for h in WINDOWS
            ]
            unseen = 100 * np.mean(row["unseen_frac"])
            lines.append(f"| {split} | {name} | {unseen:.1f} | {q} | " + " | ".join(cells) + " |")
        lines.append("")
    return common.write_table(args.out, "memory_need.md", lines)


def main(argv=None) -> int:
    p = common.table_parser(
        __doc__,
        "trained 1-view policies whose own trajectories are counted too",
        episodes_help="episodes per split",
    )
    return common.run_modes(p.parse_args(argv), evaluate_rows, report)


if __name__ == "__main__":
    raise SystemExit(main())
