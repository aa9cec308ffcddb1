"""The main job, end to end on a laptop CPU: data -> training -> evaluation -> report and video.

    trackvla-jax demo                 # defaults: the `tiny` config on STT, a few minutes on 2 CPU cores
    trackvla-jax demo --checkpoint checkpoints/scratch64   # steps 1-2 replaced by a trained export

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
from trackvla_jax.train.atomic import atomic_write

__all__ = ["paired_difference", "run_demo"]

log = logging.getLogger(__name__)

_BASELINES = ("expert", "color_servo", "random", "stationary")


def _row(name: str, summary: dict) -> str:
    from trackvla_jax.sim.metrics import percent_cell

    cells = " | ".join(percent_cell(summary[k]) for k in ("success", "tracking_rate", "collision"))
    return f"| {name} | {cells} | {summary['length']['mean']:.0f} |"


def _video(env, policy, cfg, seed: int, path: Path, start) -> Path:
    """Episode ``start`` of ``policy`` with its Polar-CoT sector drawn, written to ``path`` (.mp4 or .gif)."""
    from trackvla_jax.sim import video as video_lib

    log.info("4/4 recording an episode video")
    traj = video_lib.record_episode(
        env, policy, jax.random.PRNGKey(20_000 + seed), steps=min(cfg.data.steps, 200),
        token_fn=lambda carry: carry.prev_token, state=start,
    )  # fmt: skip
    return video_lib.write_video(env, traj, path, every=3)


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


def _train(cfg, workdir: Path, timings: dict) -> tuple[object, dict]:
    """Steps 1-2: expert data, then `fit`; (trained parameters, the report's data/train entries)."""
    from trackvla_jax.train.data import Dataset
    from trackvla_jax.train.logs import read_jsonl
    from trackvla_jax.train.loop import fit
    from trackvla_jax.train.record import generate_run

    t0 = time.perf_counter()
    log.info(
        "1/4 generating %d expert episodes of %s (%s)", cfg.data.episodes, cfg.data.split, workdir / "data"
    )
    manifest = generate_run(cfg, workdir / "data")
    dataset = Dataset(workdir / "data")
    timings["data_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    log.info("2/4 training %s for %d steps (%s)", cfg.name, cfg.train.steps, workdir / "train")
    state = fit(cfg, dataset, workdir / "train")
    timings["train_s"] = time.perf_counter() - t0
    logs = read_jsonl(workdir / "train" / "logs")
    return state.params, {
        "data": {"episodes": dataset.num_episodes, "quality": manifest.quality(), "stats": dataset.stats()},
        "train": {"steps": cfg.train.steps, "first": logs[0], "last": logs[-1]},
    }


def _shipped(checkpoint, overrides: tuple[str, ...]) -> tuple[object, object, dict]:
    """(run config, inference parameters, the report's checkpoint entry) of a trained parameter export;
    ``overrides`` go on top of the config it was trained with (`train.loop.override_trained`)."""
    from trackvla_jax.train.loop import load_policy_params, override_trained, trained_config, trained_step

    log.info("1/4 loading the trained parameters of %s (no data, no training)", checkpoint)
    cfg = override_trained(trained_config(checkpoint), overrides)
    t = cfg.train
    record = {"path": str(checkpoint), "steps": t.steps, "batch_size": t.batch_size, "lr": t.lr}
    trained_steps = trained_step(checkpoint)  # absent in older exports
    if trained_steps is not None:
        record["trained_steps"] = trained_steps
    return cfg, load_policy_params(checkpoint, cfg), record


def run_demo(
    config: str = "tiny",
    overrides: tuple[str, ...] = (),
    workdir: str | os.PathLike = "runs/demo",
    results: str | os.PathLike = "results",
    eval_episodes: int = 32,
    seed: int = 0,
    video: bool = True,
    checkpoint: str | os.PathLike | None = None,
) -> dict:
    """Run the whole demo; returns the report dict (also written to ``results/demo.json``).

    With ``checkpoint`` (a training workdir or its params folder) steps 1-2 give way to loading that
    trained policy, evaluated beside the same baselines; the report is ``results/demo_<name>.md``/``.json``
    and the video ``demo_<name>_episode``, ``<name>`` the run's folder name (the workdir of a params folder).
    """
    from trackvla_jax import agent
    from trackvla_jax.sim import policies
    from trackvla_jax.sim.env import make_env

    workdir, results = Path(workdir), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    if checkpoint is None:
        cfg = get_config(config, (*overrides, f"train.seed={seed}", f"data.seed={seed}"))
        params, trained = _train(cfg, workdir, timings)
        stem = "demo"
    else:
        t0 = time.perf_counter()
        cfg, params, record = _shipped(checkpoint, overrides)
        where = Path(checkpoint).resolve()
        trained, stem = (
            {"checkpoint": record},
            f"demo_{(where.parent if where.name == 'params' else where).name}",
        )
        timings["load_s"] = time.perf_counter() - t0

    # 3. evaluation on fresh episodes (a different key from the training data), same bank for every row
    t0 = time.perf_counter()
    env = make_env(agent.env_config(cfg, camera_jitter=False, appearances="all"))
    n = eval_episodes
    log.info("3/4 evaluating on %d fresh %s episodes", n, cfg.data.split)
    model_policy = agent.sim_policy(params, cfg.model, name=f"trackvla ({cfg.name})")
    pols = policies.menu((model_policy, *(policies.POLICIES[b]() for b in _BASELINES)))  # one compile
    rows, bank = _evaluate(env, pols, n, seed)
    timings["eval_s"] = time.perf_counter() - t0

    # 4. video + report
    t0 = time.perf_counter()
    first = jax.tree.map(lambda x: x[0, 0], bank)  # the first evaluation episode (its reset is compiled)
    video_path = (
        _video(env, model_policy, cfg, seed, results / f"{stem}_episode.mp4", first) if video else None
    )
    timings["video_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all

    report = {
        "config": cfg.name,
        "overrides": list(overrides),
        "seed": seed,
        "machine": {
            "platform": jax.devices()[0].platform, "cpus": os.cpu_count(), "python": platform.python_version()
        },
        **trained,
        "eval": {"episodes": n, "split": cfg.data.split, "rows": rows},
        "timings": timings,
        "video": str(video_path) if video_path else None,
        "report": str(results / f"{stem}.md"),
    }  # fmt: skip
    out_json, out_md = results / f"{stem}.json", results / f"{stem}.md"
    text = json.dumps(report, indent=1, default=float)
    atomic_write(out_json, lambda f: f.write(text.encode()))
    atomic_write(out_md, lambda f: f.write(_markdown(report).encode()))
    log.info("wrote %s and %s (%.0f s in all)", out_md, out_json, timings["total_s"])
    return report


def paired_difference(a, b) -> dict:
    """Mean of a - b over paired episodes with a 95% normal interval (1.96 standard errors)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    half = 1.959964 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    return {"mean": float(d.mean()), "lo": float(d.mean() - half), "hi": float(d.mean() + half), "n": len(d)}


def _training_lines(r: dict) -> list[str]:
    """The report's lines on where the evaluated parameters came from: this run's training or a checkpoint."""
    if "checkpoint" in r:
        c = r["checkpoint"]
        if "trained_steps" in c:
            done = f"trained for {c['trained_steps']} of its schedule's {c['steps']} steps"
        else:  # an export that does not record its step: a time budget may have ended its run sooner
            done = f"whose schedule is {c['steps']} steps; the export does not record where its run stopped"
        return [
            f"Parameters: the trained export `{c['path']}` (config `{r['config']}`, {done}, at batch "
            f"{c['batch_size']}, learning rate {c['lr']:g}); this run generated no data and trained nothing.",
            "",
        ]
    first, last = r["train"]["first"]["values"], r["train"]["last"]["values"]
    text = (
        f"Training: {r['train']['steps']} steps; total loss {first['loss/total']:.3f} -> "
        f"{last['loss/total']:.3f}; trajectory {first['loss/traj']:.4f} -> {last['loss/traj']:.4f}"
    )
    if "loss/reason" in last:
        text += (
            f"; reasoning CE {first['loss/reason']:.2f} -> {last['loss/reason']:.2f} "
            f"(accuracy {100 * last['acc/reason']:.0f}% on the last batch)"
        )
    if "loss/text" in last:
        text += f"; text CE {first['loss/text']:.2f} -> {last['loss/text']:.2f}"
    return [text + ".", "", f"Data: {json.dumps(r['data']['stats'])}", ""]


def _markdown(r: dict) -> str:
    rows, m, t = r["eval"]["rows"], r["machine"], r["timings"]
    model_name = next(iter(rows))
    sr = {k: v["summary"]["success"] for k, v in rows.items()}

    def gain(other):
        from trackvla_jax.sim.metrics import percent_cell

        g = paired_difference(rows[model_name]["tracking_rate"], rows[other]["tracking_rate"])
        return percent_cell(g, signed=True).replace(" [", " points [", 1)

    above = [b for b in _BASELINES[1:] if sr[model_name]["lo"] > sr[b]["hi"]]
    parts = {"data_s": "data", "train_s": "training", "load_s": "loading", "eval_s": "evaluation"}
    spent = ", ".join(f"{what} {t[k]:.0f} s" for k, what in {**parts, "video_s": "video"}.items() if k in t)
    title = "a trained checkpoint" if "checkpoint" in r else f"`{r['config']}` trained on expert data"
    lines = [
        f"# Demo: {title}, evaluated on MJX-EVT {r['eval']['split']}",
        "",
        f"`trackvla-jax demo` (config `{r['config']}`, seed {r['seed']}) on {m['cpus']} CPU core(s) "
        f"({m['platform']}, Python {m['python']}): {t['total_s']:.0f} s in all ({spent}).",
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
        f"Its SR interval lies wholly above that of: {', '.join(above) or 'none of the baselines'} "
        f"(of {', '.join(_BASELINES[1:])}).",
        "",
        *_training_lines(r),
    ]
    if r.get("video"):
        lines += [
            f"Video of the first evaluation episode with the predicted Polar-CoT sector: "
            f"`{Path(r['video']).name}`.",
            "",
        ]
    return "\n".join(lines)
