"""Online DAgger training on one GPU, its input-pipeline figure, and the evaluation of the trained policy.

    python experiments/train_online.py bench --config scratch64 --out results          # timings only
    python experiments/train_online.py train --config scratch64 --workdir runs/s64 --time-budget 500
    python experiments/train_online.py eval --config scratch64 --workdir runs/s64 --episodes 2048

    python experiments/train_online.py collectmem --config scratch64 --set model.num_views=4 \
        dagger.worlds=512 --variant "" --variant dagger.collect_chunks=4

``train`` resumes from the workdir (run it again after a time-limited job ends). ``bench`` times one
collection round (the learner, the expert relabel and MJX-EVT, vmapped over worlds) and the training step
with its batch drawn on the device against the same step on a batch already there (the input pipeline's
cost, as a ratio). ``collectmem`` compiles the collection program of each variant for shapes alone and
reads XLA's memory analysis of it (on this machine's backend), beside the ring buffer's size. ``eval``
plays the trained policy, the expert and the colour servo on the same banked episodes of each split
(EVT-Bench protocol, nominal camera rig, a bank no training round drew from).
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import sys
import time
from pathlib import Path

import jax

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.configs import get_config
from trackvla_jax.train import buffer as buffer_lib
from trackvla_jax.train import dagger

log = logging.getLogger("train_online")


def _time_steps(fn, state, repeats: int = 3, steps: int = 20):
    """(state, fastest seconds per step over ``repeats`` runs of ``steps`` calls, seconds of the first call)
    of a donating training step ``fn(state) -> (state, metrics)``; the first call compiles it."""
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(fn(state))
    first_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            state, metrics = fn(state)
        jax.block_until_ready(metrics)
        ts.append((time.perf_counter() - t0) / steps)
    return state, min(ts), first_s


def bench(cfg, out_dir: Path) -> dict:
    """Collection-round time and the training step with the device sampler vs a resident batch."""
    from trackvla_jax.train.step import init_train_state, step_fn

    state = init_train_state(cfg)
    t0 = time.perf_counter()
    rows, _, _ = jax.block_until_ready(dagger.collect(cfg, state.params, 1))
    t_round = time.perf_counter() - t0  # includes compiling, unless this process already collected
    buffer = buffer_lib.insert(cfg, buffer_lib.init_buffer(cfg), rows, 0)
    t = cfg.train
    online = dagger.online_step(cfg)
    key = jax.random.PRNGKey(0)
    fixed = jax.jit(functools.partial(dagger.online_batch, cfg))(buffer, key)  # the sampler's batch, resident
    resident = jax.jit(step_fn(cfg), donate_argnums=0)
    times = {}
    for name, fn in (
        ("device_sampler", lambda s: online(s, buffer, key)),
        ("resident", lambda s: resident(s, fixed)),
    ):
        state, times[name], _ = _time_steps(fn, state)
    res = {
        "config": cfg.name,
        "card": common.card(),
        "worlds": cfg.dagger.worlds,
        "steps": cfg.data.steps,
        "collect_round_s": t_round,
        "step_device_sampler_ms": 1e3 * times["device_sampler"],
        "step_resident_batch_ms": 1e3 * times["resident"],
        "pipeline_ratio": times["device_sampler"] / times["resident"],
        "batch": t.batch_size,
    }
    common.write_json(out_dir / f"online_bench_{cfg.name}_{common.slug(common.card())}.json", res)
    return res


def steptime(cfg, variants: list[list[str]], out_dir: Path, repeats: int = 3, steps: int = 20) -> dict:
    """Training-step time of ``cfg`` with each list of overrides in ``variants`` (the first is the baseline),
    on a resident batch of random content of the variant's shapes; the figures are ratios to the baseline."""
    import numpy as np

    from trackvla_jax.configs import override
    from trackvla_jax.train.data import random_batch
    from trackvla_jax.train.step import init_train_state, step_fn

    rows = []
    for sets in variants:
        c = functools.reduce(override, sets, cfg)
        state = init_train_state(c)
        batch = jax.device_put(random_batch(c, np.random.default_rng(0), c.train.batch_size, qa=0))
        fn = jax.jit(step_fn(c), donate_argnums=0)
        state, per_step, compile_s = _time_steps(lambda st, f=fn, x=batch: f(st, x), state, repeats, steps)
        ms, b = 1e3 * per_step, c.train.batch_size
        rows.append({"set": sets, "batch": b, "ms_per_step": ms, "samples_per_s": b / per_step,
                     "compile_s": compile_s})  # fmt: skip
        log.info(
            "%-60s batch %4d  %8.2f ms/step  %8.0f samples/s",
            " ".join(sets) or "(baseline)",
            b,
            ms,
            b / per_step,
        )
        del state, batch
        for r in rows:  # written after every variant: a run cut by its time limit keeps the rows it timed
            r["throughput_vs_baseline"] = r["samples_per_s"] / rows[0]["samples_per_s"]
        res = {"config": cfg.name, "card": common.card(), "rows": rows}
        common.write_json(out_dir / f"online_steptime_{cfg.name}_{common.slug(common.card())}.json", res)
    return res


def collect_memory(cfg, base: list[str], variants: list[list[str]], out_dir: Path, tag: str | None) -> dict:
    """Device bytes of one collection round for each list of overrides in ``variants``, from XLA's memory
    analysis of the compiled program (arguments + outputs + temporaries - aliased; nothing is allocated),
    beside the bytes of the ring buffer that stays resident while it runs (`train.buffer.init_buffer`).
    ``base``: the overrides ``cfg`` was made with, for the record; ``tag``: the file name's part."""
    import numpy as np

    from trackvla_jax import model as model_lib
    from trackvla_jax.configs import override

    rows = []
    for sets in variants:
        c = functools.reduce(override, sets, cfg)
        w, t = c.dagger.worlds, c.data.steps
        reset_keys, act_keys = dagger.round_keys(c, 0)
        scalar = jax.ShapeDtypeStruct((), np.float32)
        args = (model_lib.abstract_params(c.model), reset_keys, act_keys, scalar, scalar,
                jax.ShapeDtypeStruct((w, t, 3), np.float32), jax.ShapeDtypeStruct((), np.bool_))  # fmt: skip
        t0 = time.perf_counter()
        mem = dagger.collector(c).lower(*args).compile().memory_analysis()
        compile_s = time.perf_counter() - t0
        buf = jax.eval_shape(lambda c=c: buffer_lib.init_buffer(c))
        buffer_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(buf))
        parts = {k: int(getattr(mem, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp", "alias")}
        collect = parts["argument"] + parts["output"] + parts["temp"] - parts["alias"]
        rows.append({"set": sets, **{f"{k}_bytes": v for k, v in parts.items()}, "collect_bytes": collect,
                     "buffer_bytes": buffer_bytes, "compile_s": compile_s})  # fmt: skip
        log.info(
            "%-50s collection %6.2f GB (temporaries %6.2f GB) + buffer %6.2f GB = %6.2f GB",
            " ".join(sets) or "(baseline)", collect / 1e9, parts["temp"] / 1e9, buffer_bytes / 1e9,
            (collect + buffer_bytes) / 1e9,
        )  # fmt: skip
        res = {"config": cfg.name, "set": base, "backend": jax.default_backend(), "card": common.card(),
               "rows": rows}  # fmt: skip
        name = f"online_collectmem_{tag or cfg.name}_{common.slug(common.card())}.json"
        common.write_json(out_dir / name, res)  # after every variant, as steptime's
    return res


def oracle(horizon: int):
    """The expert's relabel plan (`sim.rollout.plan_waypoints`) driven through the waypoint controller: the
    best a policy that predicts the labels exactly can do with ``command_horizon = horizon``."""
    from trackvla_jax.sim import policies
    from trackvla_jax.sim.robot import RobotConfig, waypoints_to_command
    from trackvla_jax.sim.rollout import plan_waypoints

    expert, robot = policies.expert(), RobotConfig()

    def make(env):
        def act(carry, state, key):
            wp = plan_waypoints(env, expert, state, carry, 8)
            carry, _ = expert.act(carry, state, key)
            return carry, waypoints_to_command(robot, wp, horizon)

        return policies.Policy(f"oracle_h{horizon}", expert.init, act, privileged=True)

    return make


def evaluate_policy(
    cfg, workdir: Path | None, episodes: int, worlds: int, splits, out_dir: Path, horizons=(1,),
    oracles=False, oracle_reasoning=False, tag=None, reference=True, bank="eval",
) -> dict:  # fmt: skip
    """The trained policy of ``workdir`` (None: the reference rows only) beside the expert and the colour
    servo on each split's bank; with ``oracles`` also the expert's plan through the waypoint controller,
    with ``oracle_reasoning`` also the trained policy acting on the true Polar-CoT token (perception
    vs action). ``tag`` names the output file (default: the config's name); ``reference=False`` leaves out
    the expert and colour-servo rows (a bank's are the same for every run). ``bank="dev"`` draws the
    episodes from `common.DEV_KEY` instead of `common.EVAL_KEY`: comparing recipes is a choice, made on
    development episodes, and the chosen one is then measured once on the evaluation bank."""
    from trackvla_jax import agent
    from trackvla_jax.sim import evaluate, metrics, policies
    from trackvla_jax.sim.env import EnvConfig, make_env
    from trackvla_jax.train.loop import load_policy_params, trained_step

    if workdir is None:
        params, source = None, "reference rows only"
    else:  # a run stopped on its time budget exported the step it reached
        params = load_policy_params(workdir, cfg)
        source = f"params at step {trained_step(workdir)} of {cfg.train.steps}"
    log.info("evaluating %s (%s)", cfg.name, source)
    rows = {}
    for split in splits:
        env = make_env(EnvConfig(split=split, num_views=cfg.model.num_views, image_size=cfg.model.image_size))
        w = min(worlds, episodes)
        per = -(-episodes // w)
        bank_eps = evaluate.episode_bank(env, common.split_key(split, bank), w, per)
        pols = [
            agent.sim_policy(params, cfg.model, name=f"{cfg.name}_h{h}", command_horizon=h)
            for h in (horizons if params is not None else ())
        ]
        if params is not None and oracle_reasoning:
            pols += [
                agent.sim_policy(params, cfg.model, f"{cfg.name}_h{h}_true_token", h, agent.true_token)
                for h in horizons
            ]
        if reference or params is None:
            pols += [policies.expert(), policies.color_servo()]
        if oracles:
            pols += [oracle(h)(env) for h in horizons]
        for pol in pols:
            t0 = time.perf_counter()
            recs, _ = evaluate.run_episodes(
                env, pol, jax.random.PRNGKey(0), episodes, w, bank=bank_eps, progress=False
            )
            s = metrics.summarize(recs)
            rows[f"{split}/{pol.name}"] = {
                "summary": s,
                "success": recs["success"].astype(int).tolist(),
                "wall_s": time.perf_counter() - t0,
            }
            log.info(
                "%s %-12s SR %.1f%% [%.1f, %.1f]  TR %.1f%%  CR %.1f%%  (%d episodes, %.0f s)",
                split, pol.name, 100 * s["success"]["mean"], 100 * s["success"]["lo"],
                100 * s["success"]["hi"], 100 * s["tracking_rate"]["mean"], 100 * s["collision"]["mean"],
                s["success"]["n"], time.perf_counter() - t0,
            )  # fmt: skip
    res = {"config": cfg.name, "card": common.card(), "episodes": episodes, "bank": bank, "params": source}
    res["rows"] = rows
    tag = ("reference" if params is None else (tag or cfg.name)) + ("_dev" if bank == "dev" else "")
    common.write_json(out_dir / f"online_eval_{tag}_{common.slug(common.card())}.json", res)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    modes = ["train", "eval", "bench", "steptime", "collectmem"]
    p.add_argument("modes", nargs="+", choices=modes, help="run in this order")
    p.add_argument("--config", default="scratch64")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--workdir", default="runs/scratch64")
    p.add_argument("--out", default="results")
    p.add_argument("--time-budget", type=float, default=None, help="train: stop on a checkpoint before this")
    p.add_argument("--episodes", type=int, default=2048)
    p.add_argument("--worlds", type=int, default=1024)
    p.add_argument("--splits", nargs="*", default=["STT", "DT"], choices=common.SPLITS)
    p.add_argument("--horizons", nargs="*", type=int, default=[1], help="eval: command horizons")
    p.add_argument("--oracles", action="store_true", help="eval: also the expert plan through the controller")
    p.add_argument(
        "--oracle-reasoning", action="store_true", help="eval: also the policy on the true Polar-CoT token"
    )
    p.add_argument(
        "--tag", default=None, help="eval, collectmem: the output file's name part (default: the config's)"
    )
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="KEY=VALUE,...",
        help="steptime, collectmem: a variant's overrides, comma-separated (repeat; the first: baseline)",
    )
    p.add_argument(
        "--bank", choices=["eval", "dev"], default="eval",
        help="eval: the evaluation banks, or development banks (to choose between recipes)",
    )  # fmt: skip
    p.add_argument("--reference-only", action="store_true", help="eval: no trained policy, reference rows")
    p.add_argument(
        "--no-reference", action="store_true", help="eval: leave out the expert and colour-servo rows"
    )
    args = p.parse_args(argv)
    common.setup_logging()
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    cfg = get_config(args.config, args.set)
    out = Path(args.out)
    for mode in args.modes:
        if mode == "train":
            state = dagger.fit_online(cfg, args.workdir, time_budget_s=args.time_budget)
            print(f"{cfg.name}: step {int(state.step)} of {cfg.train.steps}")
        elif mode == "eval":
            evaluate_policy(
                cfg, None if args.reference_only else Path(args.workdir), args.episodes, args.worlds,
                args.splits, out, args.horizons, args.oracles, args.oracle_reasoning, args.tag,
                not args.no_reference, args.bank,
            )  # fmt: skip
        elif mode in ("steptime", "collectmem"):
            variants = [[x for x in v.split(",") if x] for v in (args.variant or [""])]
            if mode == "steptime":
                steptime(cfg, variants, out)
            else:
                collect_memory(cfg, args.set, variants, out, args.tag)
        else:
            print(json.dumps(bench(cfg, out), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
