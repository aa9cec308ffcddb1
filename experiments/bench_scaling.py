"""Train-step throughput and MFU across device counts (weak scaling), and evaluation world-steps/s.

For each device count n in --devices (default 1, 2, 4, ... up to all): a (data=1, fsdp=n) mesh over the
first n devices, a per-device batch fixed by --per-device-batch (weak scaling), synthetic batches of the
config's shapes, `sharding.sharded_train_step`; reports samples/s, scaling efficiency vs n=1 and MFU from
the analytic FLOP count (`trackvla_jax.flops.train_step`) against the card's dense bf16 peak and against
the bf16 matmul rate measured in the same run. XLA's own count is kept beside it: it sees each scanned
layer stack once, so it is far below the work done. Then the MJX-EVT evaluation driver with worlds sharded
over n devices.

    python experiments/bench_scaling.py --config small --out results           # on the multi-GPU machine
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python experiments/bench_scaling.py --config tiny \
        --set model.history=2 --per-device-batch 2 --steps 2 --out /tmp/x                 # a CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import flops, sharding
from trackvla_jax.configs import get_config, override
from trackvla_jax.train import step as step_lib
from trackvla_jax.train.data import random_batch

#: dense bf16 peak FLOP/s per device, by device kind substring
PEAKS = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def peak_flops() -> float | None:
    kind = jax.devices()[0].device_kind
    return next((v for k, v in PEAKS.items() if k in kind), None)


def bench_train(cfg, n: int, per_device: int, steps: int, matmul_tflops: float | None) -> dict:
    mesh = sharding.make_mesh(data=1, fsdp=n, devices=jax.devices()[:n])
    cfg = override(
        override(cfg, f"train.batch_size={per_device * n}"), f"train.qa_batch_size={per_device * n}"
    )
    batch = random_batch(cfg, np.random.default_rng(0), batch=per_device * n, qa=per_device * n)
    state = step_lib.init_sharded_train_state(cfg, mesh)
    step = step_lib.sharded_train_step(cfg, mesh, state)
    t0 = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    from trackvla_jax.train.step import step_fn

    lowered = jax.jit(step_fn(cfg)).lower(
        state, sharding.shard_tree(batch, sharding.batch_sharding(mesh, batch))
    )
    cost = lowered.compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    xla_flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    work = flops.train_step(cfg, batch["qa"]["tokens"].shape[1])
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t0) / steps
    peak = peak_flops()
    samples = 2 * per_device * n  # tracking + QA samples
    return {
        "devices": n,
        "global_batch": samples,
        "step_s": dt,
        "samples_per_s": samples / dt,
        "compile_s": compile_s,
        "flops_per_step": work["total"],
        "flops_by_part": work,
        "xla_flops_scan_bodies_once": xla_flops,
        "mfu": work["total"] / dt / (peak * n) if peak else None,
        "of_measured_matmul": work["total"] / dt / (matmul_tflops * 1e12 * n) if matmul_tflops else None,
        "loss": float(m["loss/total"]),
    }


def bench_eval(n: int, worlds_per_device: int, steps: int) -> dict:
    from trackvla_jax.sim import evaluate, policies
    from trackvla_jax.sim.env import EnvConfig, make_env

    mesh = sharding.make_mesh(data=n, fsdp=1, devices=jax.devices()[:n])
    env = make_env(EnvConfig(split="STT", num_views=4, image_size=64))
    w = worlds_per_device * n
    bank = evaluate.episode_bank(env, jax.random.PRNGKey(0), w, 1)
    bank = sharding.shard_tree(bank, sharding.worlds_sharding(mesh, bank))
    _, timing = evaluate.run_episodes(
        env, policies.expert(), jax.random.PRNGKey(1), w, num_worlds=w, bank=bank, progress=False
    )
    return {"devices": n, "worlds": w, "world_steps_per_s": timing["world_steps"] / timing["wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--devices", default=None, help="comma-separated device counts (default powers of 2)")
    ap.add_argument("--per-device-batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--eval-worlds-per-device", type=int, default=0, help="0 skips the evaluation rows")
    ap.add_argument("--out", default="results")
    args = ap.parse_args()
    cfg = get_config(args.config, args.set)
    total = jax.device_count()
    counts = (
        [int(x) for x in args.devices.split(",")]
        if args.devices
        else [2**i for i in range(8) if 2**i <= total]
    )
    kind = jax.devices()[0].device_kind
    print(
        f"{total} x {kind}; config {cfg.name}; per-device batch {args.per_device_batch} (+ as many QA)",
        flush=True,
    )
    ceilings = common.card_ceilings() if jax.devices()[0].platform == "gpu" else {}
    matmul = ceilings.get("matmul_tflops")
    train_rows, eval_rows = [], []
    for n in counts:
        row = bench_train(cfg, n, args.per_device_batch, args.steps, matmul)
        base = train_rows[0]["samples_per_s"] / train_rows[0]["devices"] if train_rows else None
        row["efficiency"] = row["samples_per_s"] / (n * base) if base else 1.0
        train_rows.append(row)
        print(json.dumps(row), flush=True)
        if args.eval_worlds_per_device:
            eval_rows.append(bench_eval(n, args.eval_worlds_per_device, 300))
            print(json.dumps(eval_rows[-1]), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = kind.replace(" ", "_")
    (out / f"scaling_{cfg.name}_{tag}.json").write_text(
        json.dumps(
            {
                "device": kind,
                "config": cfg.name,
                "ceilings": ceilings,
                "train": train_rows,
                "eval": eval_rows,
            },
            indent=1,
        )
    )
    lines = [
        f"# Scaling: `{cfg.name}` train step on {kind} ({os.cpu_count()} host cores)",
        "",
        "FLOPs per step from `trackvla_jax.flops` (analytic); MFU against the dense bf16 peak, and the "
        "share of the bf16 matmul rate measured in this run "
        f"({f'{matmul:.0f} TFLOP/s' if matmul else 'measured on GPUs only'}).",
        "",
        "| devices | global batch | step s | samples/s | weak-scaling eff. | TFLOP/step | MFU "
        "| of measured |",
        "|---|---|---|---|---|---|---|---|",
    ]
    pct = lambda x: f"{100 * x:.1f}%" if x is not None else "n/a"
    for r in train_rows:
        lines.append(
            f"| {r['devices']} | {r['global_batch']} | {r['step_s']:.3f} | {r['samples_per_s']:.1f} | "
            f"{100 * r['efficiency']:.0f}% | {r['flops_per_step'] / 1e12:.3g} | {pct(r['mfu'])} | "
            f"{pct(r['of_measured_matmul'])} |"
        )
    if eval_rows:
        lines += ["", "| devices | worlds | world-steps/s |", "|---|---|---|"]
        lines += [f"| {r['devices']} | {r['worlds']} | {r['world_steps_per_s']:,.0f} |" for r in eval_rows]
    (out / f"scaling_{cfg.name}_{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
