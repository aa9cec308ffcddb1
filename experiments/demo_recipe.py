"""Which training recipe the CPU demo should use: variants of the `tiny` recipe on the demo's own data,
each scored on a development bank.

    python experiments/demo_recipe.py --variant base= --variant hg="model.history_grad=false" --out results

Generates the demo's expert data once (``trackvla-jax demo``'s config and seed, in ``--workdir``), trains
every ``NAME=OVERRIDES`` variant on it (resumable: a finished variant is not trained again) and plays each,
with the colour servo and the expert beside them, on one bank of STT episodes drawn from
``common.DEV_KEY``, never the demo's evaluation bank, so the choice made from it does not tune the demo's
reported rows. Training wall time is part of each row: the demo has to fit 10 minutes on 2 cores.

Writes ``demo_recipe_<card>.json`` / ``.md`` and logs each row as it ends.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common
import jax

from trackvla_jax import agent
from trackvla_jax.compile_flags import use_fast_cpu_compiles
from trackvla_jax.configs import get_config
from trackvla_jax.sim import evaluate, metrics, policies
from trackvla_jax.sim.env import make_env
from trackvla_jax.train.dagger import fit_online
from trackvla_jax.train.data import Dataset
from trackvla_jax.train.logs import read_jsonl
from trackvla_jax.train.loop import fit, load_policy_params
from trackvla_jax.train.record import generate_run

log = logging.getLogger("demo_recipe")
REFERENCE = ("expert", "color_servo")


def _variant(spec: str) -> tuple[str, tuple[str, ...]]:
    name, sep, sets = spec.partition("=")
    if not sep or not name:
        raise SystemExit(f"--variant: expected NAME=KEY=VALUE[ KEY=VALUE...] (or NAME=), got {spec!r}")
    return name, tuple(sets.split())


def _train(base, name: str, sets: tuple[str, ...], dataset, workdir: Path, online: bool) -> dict:
    """Train variant ``name`` (resumable): on the demo data, or ``online`` (`train.dagger.fit_online`, its
    own data); its config, wall seconds and last logged training metrics."""
    cfg = get_config("tiny", (*base, *sets))
    run = workdir / name
    done = run / "done.json"
    if done.exists():
        log.info("variant %s: already trained", name)
        return json.loads(done.read_text()) | _late_reasoning(run) | {"cfg": cfg}
    log.info("variant %s: training %d steps (%s)", name, cfg.train.steps, " ".join(sets) or "as configured")
    t0 = time.perf_counter()
    fit_online(cfg, run / "train") if online else fit(cfg, dataset, run / "train")
    info = {
        "sets": list(sets),
        "online": online,
        "train_s": time.perf_counter() - t0,
        "steps": cfg.train.steps,
    }
    common.write_json(done, info)
    return info | _late_reasoning(run) | {"cfg": cfg}


def _late_reasoning(run: Path) -> dict:
    """Polar-CoT CE and exact-sector accuracy on the training batches, each averaged over the last quarter
    of the logged steps (one batch is too few to read)."""
    logs = [r["values"] for r in read_jsonl(run / "train" / "logs")]
    late = [v for v in logs[-max(1, len(logs) // 4) :] if "loss/reason" in v]
    mean = lambda k: sum(v[k] for v in late) / len(late) if late else None
    return {
        "late_reason_ce": mean("loss/reason"),
        "late_reason_acc": mean("acc/reason"),
        "late_logs": len(late),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--variant", action="append", default=[], metavar="NAME=OVERRIDES", help="on the demo data"
    )
    p.add_argument("--online", action="append", default=[], metavar="NAME=OVERRIDES", help="DAgger, online")
    p.add_argument("--episodes", type=int, default=64, help="development STT episodes per row (default 64)")
    p.add_argument("--seed", type=int, default=0, help="the demo's seed (data and training)")
    p.add_argument("--workdir", default="runs/demo_recipe")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    use_fast_cpu_compiles()  # the demo's own XLA:CPU flags (before the backend starts)
    common.setup_logging()
    if args.episodes < 1:
        raise SystemExit(f"--episodes: expected >= 1, got {args.episodes}")
    variants = [(*_variant(s), False) for s in args.variant] + [(*_variant(s), True) for s in args.online]
    if not variants:
        raise SystemExit("--variant / --online: expected at least one variant")
    base = (f"train.seed={args.seed}", f"data.seed={args.seed}")
    cfg0 = get_config("tiny", base)
    workdir = Path(args.workdir)

    t0 = time.perf_counter()
    generate_run(cfg0, workdir / "data")
    dataset = Dataset(workdir / "data")
    log.info("demo data: %d episodes (%.0f s)", dataset.num_episodes, time.perf_counter() - t0)
    trained = {n: _train(base, n, sets, dataset, workdir, on) for n, sets, on in variants}

    env = make_env(agent.env_config(cfg0, camera_jitter=False, appearances="all"))
    bank = evaluate.episode_bank(env, jax.random.PRNGKey(common.DEV_KEY), args.episodes, 1)
    learned = [
        agent.sim_policy(load_policy_params(workdir / n / "train", t["cfg"]), t["cfg"].model, name=n)
        for n, t in trained.items()
    ]
    pols = policies.menu((*learned, *(policies.POLICIES[b]() for b in REFERENCE)))
    rows = {}
    for pol in pols:
        recs, timing = evaluate.run_episodes(
            env, pol, jax.random.PRNGKey(args.seed), args.episodes, num_worlds=args.episodes, bank=bank
        )
        rows[pol.name] = {"summary": metrics.summarize(recs), "success": [float(x) for x in recs["success"]]}
        log.info("   %-14s SR %s  (%.0f s)", pol.name, common.rate_cell(recs, "success"), timing["wall_s"])

    kind, tag = common.device_kind()
    report = {
        "machine": kind, "episodes": args.episodes, "bank_key": common.DEV_KEY, "seed": args.seed,
        "variants": {n: {k: v for k, v in t.items() if k != "cfg"} for n, t in trained.items()},
        "rows": rows,
    }  # fmt: skip
    common.write_json(Path(args.out) / f"demo_recipe_{tag}.json", report)
    print(common.write_table(args.out, f"demo_recipe_{tag}.md", _table(report)))
    return 0


def _table(r: dict) -> list[str]:
    lines = [
        f"# Demo recipe variants ({r['machine']}; {r['episodes']} STT episodes of the development bank)",
        "",
        "Rows without `online` train on the demo's expert data (its config and seed); `online` rows run "
        "`train.dagger.fit_online` on the same config. Polar-CoT CE and exact-sector accuracy are means over "
        "the last quarter of the logged training batches; SR / TR / CR (95% intervals) are on one bank of "
        f"STT episodes drawn from `DEV_KEY` ({r['bank_key']}), not the demo's evaluation bank.",
        "",
        "| row | overrides of `tiny` | steps | training s | Polar-CoT CE / acc. (late training) | SR % "
        "| TR % | CR % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in r["rows"].items():
        v = r["variants"].get(name)
        s = row["summary"]
        if v:
            how = ("online: " if v.get("online") else "") + f"`{' '.join(v['sets']) or '-'}`"
            ce, acc = v.get("late_reason_ce"), v.get("late_reason_acc")
            late = "-" if ce is None else f"{ce:.2f} / {100 * acc:.0f}%"
            head = f"| {name} | {how} | {v['steps']} | {v['train_s']:.0f} | {late} |"
        else:
            head = f"| {name} | (reference) | | | |"
        cells = " | ".join(metrics.percent_cell(s[k]) for k in ("success", "tracking_rate", "collision"))
        lines.append(f"{head} {cells} |")
    return lines


if __name__ == "__main__":
    sys.exit(main())
