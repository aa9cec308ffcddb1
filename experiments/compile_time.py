"""Compile and run time on the CPU with and without `trackvla_jax.compile_flags` (the demo's XLA flags).

XLA reads its flags once per process, so each setting runs in a child process of its own (no compilation
cache), which times three of the demo's programs, each lowered and compiled explicitly, then run:
  * `reset`      the evaluation bank's batched reset, 32 worlds (`sim.evaluate.episode_bank`);
  * `eval chunk` 25 banked steps of 32 worlds with the stationary policy (the loop `sim.evaluate` runs);
  * `train step` one `tiny` training step at its batch (8 tracking + 8 QA samples, random content).

    python experiments/compile_time.py --out results

Writes ``compile_time_cpu.json`` / ``.md`` into ``--out``; prints the table last.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

PROGRAMS = ("reset", "eval chunk", "train step")


def _timed(jitted, args, copy, runs: int) -> dict:
    """Seconds to lower and to compile ``jitted`` at ``args``, and the fastest of ``runs`` calls (each on
    ``copy(args)``, as a program that donates its inputs needs)."""
    import jax

    t = time.perf_counter()
    lowered = jitted.lower(*args)
    lower_s = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    best = float("inf")
    for _ in range(runs):
        fresh = copy(args)
        t = time.perf_counter()
        jax.block_until_ready(compiled(*fresh))
        best = min(best, time.perf_counter() - t)
    return {"lower_s": lower_s, "compile_s": compile_s, "run_s": best}


def child() -> dict:
    import jax
    import numpy as np

    from trackvla_jax import agent
    from trackvla_jax.configs import get_config
    from trackvla_jax.sim import evaluate, policies
    from trackvla_jax.sim.env import make_env
    from trackvla_jax.sim.rollout import rollout
    from trackvla_jax.sim.wrappers import EpisodeBank, episodic
    from trackvla_jax.train import step as step_lib
    from trackvla_jax.train.data import random_batch

    cfg = get_config("tiny")
    env = make_env(agent.env_config(cfg, camera_jitter=False, appearances="all"))
    same = lambda args: args
    copy = lambda args: jax.tree.map(lambda x: x.copy() if isinstance(x, jax.Array) else x, args)
    keys = jax.random.split(jax.random.PRNGKey(0), 32)
    out = {"reset": _timed(jax.jit(jax.vmap(env.reset)), (keys,), same, 3)}
    bank = evaluate.episode_bank(env, jax.random.PRNGKey(1), 32, 1)
    banked, pol = EpisodeBank(env), episodic(policies.stationary())
    finished = lambda tr: tr.next_state.info["finished"]
    one = lambda s, c, k: rollout(banked, pol, s, c, k, 25, finished)
    state = jax.vmap(banked.reset)(bank)
    args = (state, jax.vmap(pol.init)(state), jax.random.split(jax.random.PRNGKey(2), 32))
    out["eval chunk"] = _timed(jax.jit(jax.vmap(one)), args, same, 3)
    train_state = step_lib.init_local_train_state(cfg)
    batch = random_batch(cfg, np.random.default_rng(0), cfg.train.batch_size, qa=cfg.train.qa_batch_size)
    out["train step"] = _timed(step_lib.make_train_step(cfg), (train_state, batch), copy, 5)
    return out


def _run_child(fast: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS="")
    if fast:
        from trackvla_jax import compile_flags

        assert compile_flags.use_fast_cpu_compiles(env)
    print(f"child process, XLA_FLAGS={env['XLA_FLAGS']!r}", flush=True)
    res = subprocess.run(
        [sys.executable, __file__, "--child"], env=env, check=True, capture_output=True, text=True
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child()))
        return
    import common

    rows = {"default": _run_child(False), "fast": _run_child(True)}
    cpu = f"{_cpu_name()}, {os.cpu_count()} cores"
    lines = [
        "# Compile and run time on the CPU: XLA's defaults vs `trackvla_jax.compile_flags`",
        "",
        f"{cpu}; each setting in a fresh process, no compilation cache (`experiments/compile_time.py`).",
        "Run: fastest of 3 calls (train step: of 5) after compiling.",
        "",
        "| program | compile default s | compile fast s | fast / default | run default s | run fast s | "
        "fast / default |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in PROGRAMS:
        d, f = rows["default"][p], rows["fast"][p]
        lines.append(
            f"| {p} | {d['compile_s']:.1f} | {f['compile_s']:.1f} | {f['compile_s'] / d['compile_s']:.2f} | "
            f"{d['run_s']:.3f} | {f['run_s']:.3f} | {f['run_s'] / d['run_s']:.2f} |"
        )
    out = Path(args.out)
    common.write_json(out / "compile_time_cpu.json", {"cpu": cpu, "rows": rows})
    text = common.write_table(out, "compile_time_cpu.md", lines)
    print(text)


if __name__ == "__main__":
    main()
