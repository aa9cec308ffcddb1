"""How far fp8 LLM kernels move a trained policy from itself in its compute dtype, on a development bank.

    python experiments/fp8_drift.py --workdir checkpoints/scratch64 --episodes 64 --out results

The trained parameters are loaded twice (`train.loop.load_policy_params`): as trained (the config's compute
dtype, bfloat16 for ``scratch64``) and with ``model.llm.weight_format=fp8`` (the LLM's decoder kernels in
E4M3, one scale per output channel: `trackvla_jax.nn.fp8`). On one bank of episodes drawn from
``common.DEV_KEY``:

1. shadow: the dense policy drives; at every step the fp8 policy, carried alongside on the same
   observations (its own TIM memory and previous token), chooses too. Reported over the steps before the
   episode ends: how often the two Polar-CoT tokens agree, how often each is the label, and how far apart
   the two commands are;
2. rows: each policy plays the bank on its own (SR / TR / CR, 95% intervals) and the paired SR difference.

Writes ``fp8_drift_<card>.json`` / ``.md``.
"""

from __future__ import annotations

import argparse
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

from trackvla_jax import agent
from trackvla_jax.configs import override
from trackvla_jax.demo import paired_difference
from trackvla_jax.sim import evaluate, metrics
from trackvla_jax.sim.env import make_env
from trackvla_jax.sim.policies import Policy
from trackvla_jax.train.loop import load_policy_params, trained_config

log = logging.getLogger("fp8_drift")
COMMAND = ("forward m/s", "lateral m/s", "turn rad/s")  # `sim.robot.waypoints_to_command`


def shadow(dense: Policy, other: Policy) -> Policy:
    """``dense`` drives; ``other`` acts on the same states with its own carry. Carry: (dense's, other's,
    other's last command)."""

    def init(state):
        return dense.init(state), other.init(state), jnp.zeros((3,), jnp.float32)

    def act(carry, state, key):
        c_dense, c_other, _ = carry
        c_dense, a_dense = dense.act(c_dense, state, key)
        c_other, a_other = other.act(c_other, state, key)
        return (c_dense, c_other, jnp.asarray(a_other, jnp.float32)), a_dense

    return Policy(f"{dense.name} shadowed by {other.name}", init, act)


def shadow_stats(env, pol: Policy, bank) -> dict:
    """Agreement of the two policies of `shadow` along the driver's trajectories (first episode of every
    world of ``bank``; steps before the episode ends)."""

    def record(tr):
        c_dense, c_other, a_other = tr.next_carry
        return {
            "dense": c_dense.prev_token, "other": c_other.prev_token, "label": tr.state.info["label"],
            "live": ~tr.state.done, "a_dense": jnp.asarray(tr.action, jnp.float32), "a_other": a_other,
        }  # fmt: skip

    r = common.first_episodes(env, pol, bank, record)
    live = r["live"]
    gap = np.abs(r["a_dense"] - r["a_other"])[live]  # [steps, 3]: |difference| of each command component
    q = lambda x: {f"p{k}": float(np.percentile(x, k)) for k in (50, 90, 99, 100)}
    return {
        "steps": int(live.sum()),
        "token_agreement": float((r["dense"] == r["other"])[live].mean()),
        "dense_token_is_label": float((r["dense"] == r["label"])[live].mean()),
        "fp8_token_is_label": float((r["other"] == r["label"])[live].mean()),
        "command_gap": [q(gap[:, i]) for i in range(gap.shape[1])],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default="checkpoints/scratch64", help="a training workdir or its params")
    p.add_argument("--split", default="STT", choices=["STT", "DT", "AT"])
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    common.setup_logging()
    if args.episodes < 1:
        raise SystemExit(f"--episodes: expected >= 1, got {args.episodes}")
    cfg = override(trained_config(args.workdir), f"data.split={args.split}")
    cfg8 = override(cfg, "model.llm.weight_format=fp8")
    dense = agent.sim_policy(load_policy_params(args.workdir, cfg), cfg.model, f"{cfg.model.compute_dtype}")
    quant = agent.sim_policy(load_policy_params(args.workdir, cfg8), cfg8.model, "fp8 LLM kernels")
    env = make_env(agent.env_config(cfg, camera_jitter=False, appearances="all"))
    n = args.episodes
    bank = evaluate.episode_bank(env, jax.random.PRNGKey(common.DEV_KEY), n, 1)

    t0 = time.perf_counter()
    stats = shadow_stats(env, shadow(dense, quant), bank)
    log.info("shadow (%.0f s): %s", time.perf_counter() - t0, stats)
    rows = {}
    for pol in (dense, quant):
        recs, timing = evaluate.run_episodes(env, pol, jax.random.PRNGKey(0), n, n, bank=bank)
        rows[pol.name] = {"summary": metrics.summarize(recs), "success": recs["success"].astype(int).tolist()}
        log.info("%-18s SR %s (%.0f s)", pol.name, common.rate_cell(recs, "success"), timing["wall_s"])
    diff = paired_difference(rows[quant.name]["success"], rows[dense.name]["success"])
    kind, tag = common.device_kind()
    res = {
        "params": str(args.workdir), "config": cfg.name, "machine": kind, "split": args.split, "episodes": n,
        "dev_key": common.DEV_KEY, "shadow": stats, "rows": rows, "sr_fp8_minus_dense": diff,
    }  # fmt: skip
    common.write_json(Path(args.out) / f"fp8_drift_{tag}.json", res)
    print(common.write_table(args.out, f"fp8_drift_{tag}.md", _table(res, dense.name, quant.name)))
    return 0


def _table(r: dict, dense: str, quant: str) -> list[str]:
    s, d = r["shadow"], r["sr_fp8_minus_dense"]
    cell = metrics.percent_cell
    lines = [
        f"# fp8 LLM kernels against {dense} (`{r['config']}`, {r['machine']}; {r['episodes']} {r['split']} "
        "episodes of the development bank)",
        "",
        f"Shadowed along the {dense} policy's own trajectories ({s['steps']:,} steps): the two Polar-CoT "
        f"tokens agree at {100 * s['token_agreement']:.1f}% of the steps; the token is the label at "
        f"{100 * s['dense_token_is_label']:.1f}% ({dense}) and {100 * s['fp8_token_is_label']:.1f}% (fp8).",
        "",
        "| command (robot frame) | abs. difference p50 | p90 | p99 | max |",
        "|---|---|---|---|---|",
        *(
            f"| {name} | {g['p50']:.4f} | {g['p90']:.4f} | {g['p99']:.4f} | {g['p100']:.4f} |"
            for name, g in zip(COMMAND, s["command_gap"], strict=True)
        ),
        "",
        "| policy | SR % | TR % | CR % |",
        "|---|---|---|---|",
        *(
            f"| {name} | {cell(row['summary']['success'])} | {cell(row['summary']['tracking_rate'])} | "
            f"{cell(row['summary']['collision'])} |"
            for name, row in r["rows"].items()
        ),
        "",
        f"SR, fp8 minus {dense}, paired over the episodes: {100 * d['mean']:+.1f} points "
        f"[{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}].",
    ]
    return lines


if __name__ == "__main__":
    sys.exit(main())
