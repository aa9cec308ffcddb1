"""The main job, end to end on a laptop CPU: data -> training -> evaluation -> report and video.

    trackvla-jax demo                 # defaults: the `tiny` config on STT, a few minutes on 2 CPU cores

1. generate expert episodes in MJX-EVT (camera randomisation on), with Polar-CoT labels and QA facts;
2. train the `tiny` TrackVLA++ (Polar-CoT + TIM) on them, tracking and question-answer samples 1:1;
3. evaluate the trained policy on fresh STT episodes next to the expert, the image-only colour servo, a
   random and a stationary robot (all on the same banked episodes, so the rows are paired);
4. write ``results/demo.md`` / ``.json`` and a video of one episode with the predicted Polar-CoT sector.

Everything is seeded: the same seed gives the same data, parameters and metrics on the same machine.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from trackvla_jax.configs import get_config

__all__ = ["paired_difference", "run_demo"]

log = logging.getLogger(__name__)

_BASELINES = ("expert", "color_servo", "random", "stationary")


def _row(name: str, summary: dict) -> str:
    def pct(k):
        s = summary[k]
        return f"{100 * s['mean']:.1f} [{100 * s['lo']:.1f}, {100 * s['hi']:.1f}]"

    length = summary["length"]["mean"]
    return f"| {name} | {pct('success')} | {pct('tracking_rate')} | {pct('collision')} | {length:.0f} |"


def _video(env, policy, cfg, seed: int, results: Path, start) -> Path:
    """Episode ``start`` of ``policy`` with its Polar-CoT sector drawn, as ``results/demo_episode.mp4``."""
    from trackvla_jax.sim import video as video_lib

    log.info("4/4 recording an episode video")
    traj = video_lib.record_episode(
        env, policy, jax.random.PRNGKey(20_000 + seed), steps=min(cfg.data.steps, 200),
        token_fn=lambda carry: carry.prev_token, state=start,
    )  # fmt: skip
    return video_lib.write_video(env, traj, results / "demo_episode.mp4", every=3)


def _evaluate(env, pols, n: int, seed: int) -> tuple[dict, object]:
    """({policy name: summary, per-episode tracking rates, wall time}, the bank [n, 1]) on one bank of ``n``
    fresh episodes."""
    from trackvla_jax.sim import evaluate, metrics

    bank = evaluate.episode_bank(env, jax.random.PRNGKey(10_000 + seed), n, 1)
    rows = {}
    for pol in pols:
        recs, timing = evaluate.run_episodes(env, pol, jax.random.PRNGKey(seed), n, num_worlds=n, bank=bank)
        summary = metrics.summarize(recs)
        rows[pol.name] = {
            "summary": summary,
            "tracking_rate": [float(x) for x in recs["tracking_rate"]],
            "wall_s": timing["wall_s"],
        }
        tr, sr = summary["tracking_rate"]["mean"], summary["success"]["mean"]
        log.info("   %-16s TR %.1f%%  SR %.1f%%", pol.name, 100 * tr, 100 * sr)
    return rows, bank


def run_demo(
    config: str = "tiny",
    overrides: tuple[str, ...] = (),
    workdir: str | os.PathLike = "runs/demo",
    results: str | os.PathLike = "results",
    eval_episodes: int = 32,
    seed: int = 0,
    video: bool = True,
) -> dict:
    """Run the whole demo; returns the report dict (also written to ``results/demo.json``)."""
    from trackvla_jax import agent
    from trackvla_jax.sim import policies
    from trackvla_jax.sim.env import make_env
    from trackvla_jax.train.data import Dataset
    from trackvla_jax.train.logs import read_jsonl
    from trackvla_jax.train.loop import fit
    from trackvla_jax.train.record import generate_run

    cfg = get_config(config, (*overrides, f"train.seed={seed}", f"data.seed={seed}"))
    workdir, results = Path(workdir), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    # 1. data
    t0 = time.perf_counter()
    log.info(
        "1/4 generating %d expert episodes of %s (%s)", cfg.data.episodes, cfg.data.split, workdir / "data"
    )
    manifest = generate_run(cfg, workdir / "data")
    dataset = Dataset(workdir / "data")
    timings["data_s"] = time.perf_counter() - t0

    # 2. training
    t0 = time.perf_counter()
    log.info("2/4 training %s for %d steps (%s)", cfg.name, cfg.train.steps, workdir / "train")
    state = fit(cfg, dataset, workdir / "train")
    timings["train_s"] = time.perf_counter() - t0
    logs = read_jsonl(workdir / "train" / "logs")

    # 3. evaluation on fresh episodes (a different key from the training data), same bank for every row
    t0 = time.perf_counter()
    env = make_env(agent.env_config(cfg, camera_jitter=False, appearances="all"))
    n = eval_episodes
    log.info("3/4 evaluating on %d fresh %s episodes", n, cfg.data.split)
    model_policy = agent.sim_policy(state.params, cfg.model, name="trackvla (tiny)")
    pols = policies.menu((model_policy, *(policies.POLICIES[b]() for b in _BASELINES)))  # one compile
    rows, bank = _evaluate(env, pols, n, seed)
    timings["eval_s"] = time.perf_counter() - t0

    # 4. video + report
    t0 = time.perf_counter()
    first = jax.tree.map(lambda x: x[0, 0], bank)  # the first evaluation episode (its reset is compiled)
    video_path = _video(env, model_policy, cfg, seed, results, first) if video else None
    timings["video_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all

    report = {
        "config": cfg.name,
        "overrides": list(overrides),
        "seed": seed,
        "machine": {
            "platform": jax.devices()[0].platform, "cpus": os.cpu_count(), "python": platform.python_version()
        },
        "data": {"episodes": dataset.num_episodes, "quality": manifest.quality(), "stats": dataset.stats()},
        "train": {"steps": cfg.train.steps, "first": logs[0], "last": logs[-1]},
        "eval": {"episodes": n, "split": cfg.data.split, "rows": rows},
        "timings": timings,
        "video": str(video_path) if video_path else None,
    }  # fmt: skip
    (results / "demo.json").write_text(json.dumps(report, indent=1, default=float))
    (results / "demo.md").write_text(_markdown(report))
    log.info(
        "wrote %s and %s (%.0f s in all)", results / "demo.md", results / "demo.json", timings["total_s"]
    )
    return report


def paired_difference(a, b) -> dict:
    """Mean of a - b over paired episodes with a 95% normal interval (1.96 standard errors)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    half = 1.959964 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    return {"mean": float(d.mean()), "lo": float(d.mean() - half), "hi": float(d.mean() + half), "n": len(d)}


def _markdown(r: dict) -> str:
    rows = r["eval"]["rows"]
    m = r["machine"]
    first, last = r["train"]["first"], r["train"]["last"]
    model_name = next(iter(rows))

    def gain(other):
        g = paired_difference(rows[model_name]["tracking_rate"], rows[other]["tracking_rate"])
        return f"{100 * g['mean']:+.1f} points [{100 * g['lo']:+.1f}, {100 * g['hi']:+.1f}]"

    lines = [
        "# Demo: train the tiny TrackVLA++ on MJX-EVT expert data and evaluate it on STT",
        "",
        f"`trackvla-jax demo` (config `{r['config']}`, seed {r['seed']}) on {m['cpus']} CPU core(s) "
        f"({m['platform']}, Python {m['python']}): {r['timings']['total_s']:.0f} s in all "
        f"(data {r['timings']['data_s']:.0f} s, training {r['timings']['train_s']:.0f} s, "
        f"evaluation {r['timings']['eval_s']:.0f} s, video {r['timings']['video_s']:.0f} s).",
        "",
        f"Evaluation: {r['eval']['episodes']} fresh {r['eval']['split']} episodes (not in the training "
        "data), the same banked episodes for every row, EVT-Bench protocol (300 steps), means with 95% "
        "intervals.",
        "",
        "| policy | SR % | TR % | CR % | mean length |",
        "|---|---|---|---|---|",
        *(_row(k, v["summary"]) for k, v in rows.items()),
        "",
        f"Tracking rate of the trained policy minus the stationary robot, paired over the same episodes: "
        f"{gain('stationary')}; minus random: {gain('random')} (95% intervals).",
        "",
        f"Training: {r['train']['steps']} steps; total loss {first['values']['loss/total']:.3f} -> "
        f"{last['values']['loss/total']:.3f}; trajectory {first['values']['loss/traj']:.4f} -> "
        f"{last['values']['loss/traj']:.4f}"
        + (
            f"; reasoning CE {first['values']['loss/reason']:.2f} -> {last['values']['loss/reason']:.2f} "
            f"(accuracy {100 * last['values']['acc/reason']:.0f}% on the last batch)"
            if "loss/reason" in last["values"]
            else ""
        )
        + (
            f"; text CE {first['values']['loss/text']:.2f} -> {last['values']['loss/text']:.2f}"
            if "loss/text" in last["values"]
            else ""
        )
        + ".",
        "",
        f"Data: {json.dumps(r['data']['stats'])}",
        "",
    ]  # fmt: skip
    if r.get("video"):
        lines += [
            f"Video of the first evaluation episode with the predicted Polar-CoT sector: "
            f"`{Path(r['video']).name}`.",
            "",
        ]
    return "\n".join(lines)
