"""The paper's ablation table on MJX-EVT: full TrackVLA++, w/o TIM, w/o Polar-CoT and TIM, TIM with 16 tokens;
and ``full_own`` / ``tim16_own``, those two with their training memory placed by their own reasoning, not the
labels; and ``full_own_4v``, full_own with four cameras (the paper's 4-view claim, on the same episodes).

    python experiments/ablation.py train  --config scratch64 --workdir runs/ablation --time-budget 540
    python experiments/ablation.py eval   --config scratch64 --workdir runs/ablation --episodes 2048
    python experiments/ablation.py report --out results

Every row is trained online (`train.dagger.fit_online`) with the same recipe and budget, only the
ablation switch differs (``ROWS``); ``train`` resumes the first unfinished row and may be run again until
all are done; ``--rows`` names a subset. ``eval`` plays the rows, the expert and the colour servo on one
bank of DT episodes (and the first row, the full model by default, on STT and AT), so
the rows are paired episode by episode; ``report`` writes ``ablation.md`` (from ``ablation_<card>.json``) with
SR / TR / CR, 95% intervals and the paired differences full minus each ablation. The banks come from
`common.EVAL_KEY`, which no training round draws from. ``--tag`` names a file of its own
(``ablation_<tag>_<card>``), e.g. for rows trained again with ``--set ... train.seed=1`` in another workdir;
``report`` shows each file.
"""

from __future__ import annotations

import argparse
import itertools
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

from trackvla_jax.configs import get_config
from trackvla_jax.demo import paired_difference
from trackvla_jax.sim import metrics
from trackvla_jax.train import dagger
from trackvla_jax.train.loop import finished

log = logging.getLogger("ablation")
ROWS = {
    "full": (),
    "no_tim": ("model.use_tim=false",),
    "no_cot_no_tim": ("model.use_tim=false", "model.use_cot=false"),
    "tim16": ("model.tim_tokens=16",),
    # ours, not the paper's: full, its training memory placed by its own recorded reasoning (design.md)
    "full_own": ("dagger.tim_own_tokens=true",),
    "tim16_own": ("model.tim_tokens=16", "dagger.tim_own_tokens=true"),
    # full_own with four cameras: the paper's 4-view claim (DT SR above one view's), paired on this bank;
    # its rounds collected in two halves (the same episodes), so a round fits one H100 80GB beside the ring
    "full_own_4v": ("dagger.tim_own_tokens=true", "model.num_views=4", "dagger.collect_chunks=2"),
    # full_own_4v drawing the frames only a side or rear camera sees the target in 3x as often
    "full_own_4v_side": (
        "dagger.tim_own_tokens=true",
        "model.num_views=4",
        "dagger.collect_chunks=2",
        "train.side_view_weight=3",
    ),
}
# the rows the report also pairs with full_own: those of the same training memory, or of none
OWN_PAIRS = ("no_tim", "no_cot_no_tim", "tim16_own", "full_own_4v", "full_own_4v_side")
SPLITS = common.SPLITS
RECORDS = ("success", "tracking_rate", "collision")


def row_config(name: str, base: str, overrides):
    return get_config(base, (*overrides, *ROWS[name]))


def train(args) -> None:
    t0 = time.perf_counter()
    for name in args.rows:
        left = None if args.time_budget is None else args.time_budget - (time.perf_counter() - t0)
        if left is not None and left <= 0:
            log.info("time budget spent before row %s; run again to continue", name)
            return
        cfg = row_config(name, args.config, args.set)
        if finished(Path(args.workdir) / name, cfg):
            continue
        log.info("training row %s", name)
        dagger.fit_online(cfg, Path(args.workdir) / name, time_budget_s=left)
        if not finished(Path(args.workdir) / name, cfg):
            return  # stopped on the budget


def kept_table(path: Path, out: dict, splits: list[str], keep: bool) -> dict:
    """What an ``eval`` of ``splits`` keeps of the table at ``path``: with ``keep``, the file (or {}),
    checked by `common.held_table` to hold ``out``'s recipe and bank (config, set, episodes, worlds);
    without, {}, and a file with rows of other splits is refused (they would be lost)."""
    if keep:
        return common.held_table(path, {k: out[k] for k in ("config", "set", "episodes", "worlds")}, "--keep")
    old = json.loads(path.read_text()) if path.exists() else {}
    lost = ", ".join(sorted({k.split("/")[0] for k in old.get("rows", {})} - set(splits)))
    if lost:
        raise SystemExit(f"--splits: {path} holds {lost} rows this eval would lose; add --keep")
    return {}


def _ordered(rows: dict) -> dict:
    order = [f"{s}/{n}" for s in SPLITS for n in (*ROWS, "expert", "color_servo")]
    return {k: rows[k] for k in sorted(rows, key=order.index)}


def rigs(names: list[str], args) -> dict[tuple[int, int], list[str]]:
    """``names`` grouped by their model's cameras, (num_views, image_size) -> rows, the full row's rig
    first (present even when empty: the expert and the colour servo play there). A split's episodes are
    the same for any rig (the reset draws them before the cameras), so the groups pair."""

    def rig(name: str) -> tuple[int, int]:
        model = row_config(name, args.config, args.set).model
        return model.num_views, model.image_size

    out: dict[tuple[int, int], list[str]] = {rig("full"): []}
    for name in names:
        out.setdefault(rig(name), []).append(name)
    return out


def _trained_policy(name: str, args, trained_on: dict):
    from trackvla_jax import agent
    from trackvla_jax.train.export import load_export_meta
    from trackvla_jax.train.loop import export_dir, load_policy_params

    cfg = row_config(name, args.config, args.set)
    if not finished(Path(args.workdir) / name, cfg):
        raise SystemExit(f"row {name}: its run has not finished; run `train` again to resume it")
    params = load_policy_params(Path(args.workdir) / name, cfg)
    trained_on[name] = load_export_meta(export_dir(Path(args.workdir) / name)).get("device", "unrecorded")
    return agent.sim_policy(params, cfg.model, name=name)


def _play(env, bank, pols, split: str, episodes: int, kept: dict, out: dict) -> None:
    """Plays each of ``pols`` on ``bank`` into ``out["rows"]``; a row ``kept`` holds (the expert replayed
    on a kept bank) stays as kept, and the episodes whose success differ go to ``out["bank_check"]``."""
    from trackvla_jax.sim import evaluate

    for pol in pols:
        recs, _ = evaluate.run_episodes(env, pol, jax.random.PRNGKey(0), episodes, out["worlds"], bank=bank)
        key, rec = f"{split}/{pol.name}", {k: np.asarray(recs[k], float).tolist() for k in RECORDS}
        if key in kept:
            out["bank_check"][split] = int(np.sum(np.asarray(rec["success"]) != kept[key]["success"]))
            log.log(logging.WARNING if out["bank_check"][split] else logging.INFO,
                    "%s: the expert's success differs from the kept file's in %d episodes",
                    split, out["bank_check"][split])  # fmt: skip
            rec = kept[key]
        out["rows"][key] = rec
        log.info("%s %-14s SR %.1f%% (%d views)", split, pol.name, 100 * np.mean(recs["success"]),
                 env.cfg.num_views)  # fmt: skip


def evaluate_rows(args) -> dict:
    """Plays the rows (module docstring) and writes ``ablation_<card>.json``. With ``--keep`` the rows the
    file already holds stay as measured and only the others are played, with the expert replayed on every
    split played as a check of the bank (``bank_check``: episodes whose success differs from the file's).
    A row of other cameras (``full_own_4v``) plays the same episodes in an environment of its rig."""
    from trackvla_jax.sim import evaluate, policies
    from trackvla_jax.sim.env import EnvConfig, make_env

    path = Path(args.out) / f"ablation_{args.tag + '_' if args.tag else ''}{common.slug(common.card())}.json"
    worlds = min(args.worlds, args.episodes)
    out = {"config": args.config, "set": list(args.set), "card": common.card(), "episodes": args.episodes}
    out["tag"] = args.tag
    out["worlds"] = worlds
    old = kept_table(path, out, args.splits, args.keep)
    kept, out["rows"], out["bank_check"] = old.get("rows", {}), {}, dict(old.get("bank_check", {}))
    out["trained_on"] = dict(old.get("trained_on", {}))  # row -> the card its training ran on
    for split in args.splits:
        asked = args.rows if split == "DT" else args.rows[:1]
        names = [n for n in asked if f"{split}/{n}" not in kept]
        servo = [] if f"{split}/color_servo" in kept else [policies.color_servo()]
        if not names and not servo and f"{split}/expert" in kept:
            log.info("%s: every row is kept; nothing to play", split)
            continue
        for i, ((views, size), group) in enumerate(rigs(names, args).items()):
            env = make_env(EnvConfig(split=split, num_views=views, image_size=size))
            bank = evaluate.episode_bank(env, common.split_key(split), worlds, -(-args.episodes // worlds))
            pols = [_trained_policy(name, args, out["trained_on"]) for name in group]
            refs = [policies.expert(), *servo] if i == 0 else []  # expert: the bank check
            if pols or refs:
                _play(env, bank, policies.menu((*pols, *refs)), split, args.episodes, kept, out)
    out["rows"] = _ordered({**kept, **out["rows"]})
    out["splits"] = [s for s in SPLITS if any(k.startswith(f"{s}/") for k in out["rows"])]
    common.write_json(path, out)
    return out


ORDER = ("full", "no_tim", "no_cot_no_tim")  # the paper's ordering on DT SR: full > w/o TIM > w/o both


def ordering_lines(rows: dict) -> list[str]:
    """The report's plain statement of whether the DT rows show the paper's ordering (``ORDER``), each
    step a paired SR difference: above 0 (its interval excludes 0), unresolved, or reversed; the first
    step again with ``full_own`` (the memory trained as it runs) in place of full; and the paper's 4-view
    claim, ``full_own_4v`` (and ``full_own_4v_side``) above ``full_own``."""

    def step(a, b):
        d = paired_difference(rows[f"DT/{a}"]["success"], rows[f"DT/{b}"]["success"])
        verdict = "holds" if d["lo"] > 0 else "reversed" if d["hi"] < 0 else "not resolved by the interval"
        return f"- {a} - {b}: {metrics.percent_cell(d, signed=True)} points: {verdict}"

    out, have = [], [n for n in ORDER if f"DT/{n}" in rows]
    if len(have) >= 2:
        head = "The paper's ordering on DT SR, full > w/o TIM > w/o Polar-CoT and TIM, step by step:"
        out += ["", head, "", *(step(a, b) for a, b in itertools.pairwise(have))]
        if "DT/full_own" in rows and "DT/no_tim" in rows:
            out.append(step("full_own", "no_tim"))
    views = [step(n, "full_own") for n in ("full_own_4v", "full_own_4v_side") if f"DT/{n}" in rows]
    if "DT/full_own" in rows and views:
        out += ["", "The paper's 4 views > 1 view on DT SR (its main table), the same episodes:", "", *views]
    return out


def _pct(x) -> str:
    return " | ".join(common.rate_cell(x, k) for k in RECORDS)


def difference_table(rows: dict, ref: str, names: list[str]) -> list[str]:
    """Markdown lines: the paired DT differences ``ref`` minus each of ``names`` that ``rows`` holds
    (SR, TR; 95% intervals); [] when ``ref`` or every one of ``names`` is missing."""
    names = [n for n in names if f"DT/{n}" in rows]
    if f"DT/{ref}" not in rows or not names:
        return []
    cell = lambda x: metrics.percent_cell(x, signed=True)
    out = ["", f"Paired differences on DT, {ref} minus each row (95% intervals, percentage points):", "",
           "| row | SR | TR |", "|---|---|---|"]  # fmt: skip
    for name in names:
        a, b = rows[f"DT/{ref}"], rows[f"DT/{name}"]
        d = {k: paired_difference(a[k], b[k]) for k in ("success", "tracking_rate")}
        out.append(f"| {ref} - {name} | {cell(d['success'])} | {cell(d['tracking_rate'])} |")
    return out


def card_lines(tables: list[dict]) -> list[str]:
    """Markdown lines: each trained row that two or more cards' files hold over the same episodes, with its
    SR on each and how many episodes end otherwise (the same parameters; only the card's rounding differs)."""
    out = []
    for key in dict.fromkeys(k for r in tables for k in r["rows"]):
        have = [r for r in tables if key in r["rows"]]
        if key.split("/", 1)[1] not in ROWS or len({r["card"] for r in have}) < 2:
            continue
        runs = [np.asarray(r["rows"][key]["success"]) for r in have]
        if len({x.size for x in runs}) > 1:
            continue
        srs = ", ".join(f"{100 * x.mean():.1f}% on {r['card']}" for r, x in zip(have, runs))
        differ = int(np.sum(np.any(np.stack(runs) != runs[0], axis=0)))
        out.append(f"- {key}: {srs}; {differ} of {runs[0].size} episodes end otherwise")
    return ["## One row on several cards", "", *out, ""] if out else []


def shared_lines(table: dict, tables: list[dict]) -> list[str]:
    """Markdown lines naming the rows of a tagged `table` that equal, episode by episode, the same card's
    untagged table's rows (carried over, not played again), so that a rerun's reference rows say so."""
    base = [r for r in tables if not r.get("tag") and r["card"] == table["card"]]
    if not table.get("tag") or not base:
        return []
    same = [k for k, v in table["rows"].items() if base[0]["rows"].get(k) == v]
    if not same:
        return []
    return ["", f"The same outcomes, episode by episode, as the untagged table's: {', '.join(same)}."]


def report(args) -> str:
    files = sorted(Path(args.out).glob("ablation_*.json"))
    if not files:
        raise SystemExit(f"--out: no ablation_*.json in {args.out}; run eval first")
    why = 'What was measured to explain the rows: `online.md`, section "The ablation rows".'
    lines = ["# Ablation on MJX-EVT (`experiments/ablation.py`)", "", why, ""]
    tables = [json.loads(f.read_text()) for f in files]
    tables.sort(key=lambda r: bool(r.get("tag")))  # the cards' own tables first, tagged reruns after
    for r in tables:
        rows = r["rows"]
        tag = f" (`{r['tag']}`)" if r.get("tag") else ""
        lines += [f"## {r['card']}{tag}, config `{r['config']}`, {r['episodes']} episodes per cell", "",
                  f"Every row trained with `--set {' '.join(r.get('set', []))}` and its switch (`ROWS`).", "",
                  "| split / policy | SR % | TR % | CR % |", "|---|---|---|---|"]  # fmt: skip
        lines += [f"| {k} | {_pct(v)} |" for k, v in rows.items()]
        lines += shared_lines(r, tables)
        if r.get("trained_on"):  # files from before the record have none
            cards = ", ".join(f"{n} on {c}" for n, c in r["trained_on"].items())
            lines += ["", f"Trained (the card of its last round, as its export records it): {cards}."]
        missing = [n for n in ROWS if f"DT/{n}" not in rows]
        if missing:
            lines += ["", f"Not trained and evaluated yet: {', '.join(missing)}."]
        # the paper's ablations of full; the 4-view row pairs with full_own (OWN_PAIRS)
        lines += difference_table(rows, "full", [n for n in ROWS if n != "full" and "4v" not in n])
        lines += difference_table(rows, "full_own", list(OWN_PAIRS))
        lines += [*ordering_lines(rows), ""]
    lines += card_lines([r for r in tables if not r.get("tag")])  # a tagged file is another training run
    text = "\n".join(lines)
    common.write_text(Path(args.out) / "ablation.md", text)
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("modes", nargs="+", choices=["train", "eval", "report"], help="run in this order")
    p.add_argument("--config", default="scratch64")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every row")
    p.add_argument("--workdir", default="runs/ablation")
    p.add_argument("--out", default="results")
    p.add_argument("--time-budget", type=float, default=None)
    p.add_argument("--episodes", type=int, default=2048)
    p.add_argument("--worlds", type=int, default=1024)
    p.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS), help="eval: these splits")
    p.add_argument("--keep", action="store_true", help="eval: keep the card's file's rows")
    p.add_argument("--tag", default=None, help="eval: the output file's name part, e.g. a second seed's")
    p.add_argument(
        "--rows", nargs="+", choices=list(ROWS), default=list(ROWS),
        help="train / eval these rows only (eval: the first one also on STT and AT)",
    )  # fmt: skip
    args = p.parse_args(argv)
    args.rows = list(dict.fromkeys(args.rows))
    common.setup_logging()
    for mode in args.modes:
        if mode == "train":
            train(args)
        elif mode == "eval":
            evaluate_rows(args)
        else:
            print(report(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
