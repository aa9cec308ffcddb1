"""The EVT-Bench main table on MJX-EVT: STT / DT / AT x {SR, TR, CR}, one and four views.

Rows: trained TrackVLA++ policies (``--trackvla NAME=WORKDIR``, each on the views it was trained with), the
privileged expert, the IBVS row with a perfect detector (`box_servo`, tuned by `tune_box_servo.py` on
development banks), the colour-mask servo (the same law on colour-matched pixels: an image-only detector),
random and stationary. Every row of a split plays the same episodes, drawn from ``common.EVAL_KEY``, which
no training round and no tuning draws from (so rows are paired, across views too: a key resets the same
episode for any rig, and the report gives 4 views minus 1 view for a name played with both); 95%
intervals. An eval with ``--splits`` or ``--baselines`` adds its rows to the card's JSON only where that
file records the same bank (episodes, worlds, image size).

    python experiments/main_table.py eval --episodes 1024 --views 1 4 --trackvla full=runs/s64r3
    python experiments/main_table.py eval --trackvla full=runs/s64r3 --splits STT --baselines   # one cell
    python experiments/main_table.py report        # -> results/main_table.md from every main_table_*.json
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

from trackvla_jax.demo import paired_difference
from trackvla_jax.sim import metrics

log = logging.getLogger("main_table")
SPLITS = common.SPLITS
RECORDS = ("success", "tracking_rate", "collision")
# the paper's Table (EVT-Bench, Habitat): SR / TR / CR on STT, DT, AT; for reference, not comparable
PAPER = {  # as printed
    "IBVS (GroundingDINO boxes)": ("42.9", "56.2", "3.75", "10.6", "28.4", "6.14", "15.2", "39.5", "4.90"),
    "TrackVLA++ single view": ("86.0", "81.0", "2.10", "66.5", "68.8", "4.71", "51.2", "63.4", "15.9"),
    "TrackVLA++ four views": ("90.9", "82.7", "1.50", "74.0", "73.7", "3.51", "55.9", "63.8", "15.1"),
}


WHY_WORSE = '`results/online.md`, section "Four views, trained"'


def evaluate_rows(args) -> dict:
    from trackvla_jax import agent
    from trackvla_jax.sim import evaluate, policies
    from trackvla_jax.sim.env import EnvConfig, make_env

    out = {"card": common.card(), **common.bank_of(args), "rows": {}}
    path = Path(args.out) / f"main_table_{common.slug(common.card())}.json"
    old = common.partial_table(path, args, ["--splits", "--baselines"])  # the other rows stay as measured
    out["rows"], out["row_wall_s"] = old.get("rows", {}), old.get("row_wall_s", {})
    t0 = time.perf_counter()
    trained = common.trained_runs(args.trackvla)
    baselines = common.baselines(args)
    for views in args.views:
        pols = [agent.sim_policy(p, c.model, name=n) for n, c, p in trained if c.model.num_views == views]
        pols += [policies.POLICIES[name]() for name in baselines]
        if not pols:
            continue
        pols = policies.menu(pols)  # one compile
        for split in SPLITS:
            if args.splits and split not in args.splits:
                continue
            env = make_env(EnvConfig(split=split, num_views=views, image_size=args.image_size))
            worlds = out["worlds"]
            bank = evaluate.episode_bank(env, common.split_key(split), worlds, -(-args.episodes // worlds))
            for pol in pols:
                name = pol.name
                recs, timing = evaluate.run_episodes(
                    env, pol, jax.random.PRNGKey(0), args.episodes, worlds, bank=bank
                )
                row = f"{views}/{split}/{name}"
                out["rows"][row] = {k: np.asarray(recs[k], float).tolist() for k in RECORDS}
                out["row_wall_s"][row] = timing["wall_s"]
                sr, tr = (100 * np.mean(recs[k]) for k in ("success", "tracking_rate"))
                log.info("%d view(s) %s %-12s SR %5.1f%%  TR %5.1f%%  (%.0f s)", views, split, name, sr, tr,
                         timing["wall_s"])  # fmt: skip
            out["wall_s"] = time.perf_counter() - t0  # this invocation's
            common.write_json(path, out)  # after every split: a run cut short keeps what it measured
    return out


def views_lines(rows: dict) -> list[str]:
    """The paired difference 4 views minus 1 view in SR, for each policy name with rows on both, a line a
    split. The reset draws the same episodes for any number of views (only the cameras differ), so the
    rows pair; the expert, which sees no image, must then succeed on the same episodes: a line says so."""
    out, worse = [], []
    for split in SPLITS:
        names = [k.split("/", 2)[2] for k in rows if k.startswith(f"4/{split}/")]
        for name in [n for n in names if f"1/{split}/{n}" in rows]:
            one, four = rows[f"1/{split}/{name}"]["success"], rows[f"4/{split}/{name}"]["success"]
            if name == "expert":
                n = int(np.sum(np.asarray(one) != np.asarray(four)))
                same = "succeeds on the same episodes with 1 and 4 views"
                differ = f"**{n} episodes differ** between 1 and 4 views, so these rows are not paired"
                out.append(f"- {split} expert: {differ if n else same}")
                continue
            d = paired_difference(four, one)
            verdict = "4 views better" if d["lo"] > 0 else "4 views worse" if d["hi"] < 0 else "not resolved"
            worse += [f"{split} ({name})"] if d["hi"] < 0 else []
            out.append(f"- {split} {name}: 4 views - 1 view {metrics.percent_cell(d, signed=True)} points "
                       f"SR ({verdict})")  # fmt: skip
    if worse:  # the paper's ordering reversed: say why, where
        where = ", ".join(worse)
        out.append(f"- Four views track worse than one on {where}; the measured reason: {WHY_WORSE}.")
    return ["", "Paired over the same episodes, SR with 4 views minus 1 view:", "", *out] if out else []


def report(args) -> str:
    files = sorted(Path(args.out).glob("main_table_*.json"))
    if not files:
        raise SystemExit(f"--out: no main_table_*.json in {args.out}; run eval first")
    head = (
        "| views | policy | "
        + " | ".join(f"{s} {k}" for s in SPLITS for k in ("SR %", "TR %", "CR %"))
        + " |"
    )
    lines = ["# EVT-Bench main table on MJX-EVT (`experiments/main_table.py`)", ""]
    for f in files:
        r = json.loads(f.read_text())
        lines += [f"## {r['card']}: {r['episodes']} episodes per cell, {r['image_size']} px", "", head,
                  "|---|---|" + "---|" * 9]  # fmt: skip
        names = dict.fromkeys(k.split("/", 2)[2] for k in r["rows"])
        for views in sorted({int(k.split("/")[0]) for k in r["rows"]}):
            for name in names:
                cells = [r["rows"].get(f"{views}/{s}/{name}") for s in SPLITS]
                if all(c is None for c in cells):
                    continue
                txt = [common.rate_cell(c, k) if c else "-" for c in cells for k in RECORDS]
                lines.append(f"| {views} | {name} | " + " | ".join(txt) + " |")
        lines += [*views_lines(r["rows"]), ""]
    lines += ["The paper's rows (EVT-Bench in Habitat; another simulator, for reference only):", "", head,
              "|---|---|" + "---|" * 9]  # fmt: skip
    for name, cells in PAPER.items():
        lines.append(f"| - | {name} | " + " | ".join(cells) + " |")
    return common.write_table(args.out, "main_table.md", lines)


def main(argv=None) -> int:
    p = common.table_parser(
        __doc__, "trained policies", episodes_help="episodes per split (>= 1,000 for the table)"
    )
    p.add_argument("--views", type=int, nargs="+", default=[1, 4], choices=[1, 4])
    p.add_argument("--splits", nargs="+", choices=SPLITS, default=None,
                   help="eval: only these; the JSON keeps the other rows")  # fmt: skip
    return common.run_modes(p.parse_args(argv), evaluate_rows, report)


if __name__ == "__main__":
    raise SystemExit(main())
