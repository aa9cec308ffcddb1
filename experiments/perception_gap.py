"""How much of a trained policy's gap to the expert is its Polar-CoT perception, on a development bank.

    python experiments/perception_gap.py --workdir checkpoints/scratch64 --episodes 32 --out results

Rows on one bank of episodes drawn from ``DEV_KEY`` (not `train_online.EVAL_KEY`, so what this says may
steer the recipe without touching the evaluation episodes): the policy on its own Polar-CoT token; the
policy acting on the true token (`agent.sim_policy(reasoning=agent.true_token)`); and the policy acting on the
true token with Gaussian errors of known size added to its angle and distance (drawn afresh each step and
re-encoded), which maps the size of a token error to the success rate it costs.

Writes ``perception_gap_<card>.json`` and logs each row as it ends.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import agent, polar_cot
from trackvla_jax.configs import get_config
from trackvla_jax.sim import evaluate, metrics
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.train.loop import load_policy_params

log = logging.getLogger("perception_gap")
DEV_KEY = 515_151
NOISE = ((6.0, 0.3), (12.0, 0.6), (24.0, 1.2))  # (angle sd in degrees, distance sd in m)


def noisy_true_token(cfg, angle_sd_deg: float, dist_sd_m: float):
    """`agent.sim_policy`'s ``reasoning``: the true token with N(0, sd) errors on its angle and distance,
    drawn from the step's key and re-encoded into a sector (privileged)."""

    def reasoning(state, key):
        angle, dist, valid = polar_cot.decode(cfg.polar, state.info["label"])
        ka, kd = jax.random.split(key)
        angle = angle + jnp.deg2rad(angle_sd_deg) * jax.random.normal(ka)
        dist = dist + dist_sd_m * jax.random.normal(kd)
        return polar_cot.encode(cfg.polar, angle, dist, valid)

    return reasoning


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="scratch64")
    p.add_argument("--workdir", default="checkpoints/scratch64", help="a training workdir or its params")
    p.add_argument("--split", default="STT", choices=["STT", "DT", "AT"])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S", force=True
    )
    cfg = get_config(args.config)
    params = load_policy_params(args.workdir, cfg)
    env = make_env(
        EnvConfig(split=args.split, num_views=cfg.model.num_views, image_size=cfg.model.image_size)
    )
    n = args.episodes
    bank = evaluate.episode_bank(env, jax.random.PRNGKey(DEV_KEY), n, 1)
    pols = [
        agent.sim_policy(params, cfg.model, "policy"),
        agent.sim_policy(params, cfg.model, "true token", reasoning=agent.true_token),
        *(
            agent.sim_policy(
                params,
                cfg.model,
                f"true token + N(0, {a:g} deg, {d:g} m)",
                reasoning=noisy_true_token(cfg.model, a, d),
            )
            for a, d in NOISE
        ),
    ]
    rows = {}
    for pol in pols:
        t0 = time.perf_counter()
        recs, _ = evaluate.run_episodes(env, pol, jax.random.PRNGKey(0), n, n, bank=bank, progress=False)
        s = metrics.summarize(recs)
        rows[pol.name] = {"summary": s, "success": recs["success"].astype(int).tolist()}
        log.info(
            "%-40s SR %5.1f%% [%.1f, %.1f]  TR %5.1f%%  CR %5.1f%%  (%.0f s)", pol.name,
            100 * s["success"]["mean"], 100 * s["success"]["lo"], 100 * s["success"]["hi"],
            100 * s["tracking_rate"]["mean"], 100 * s["collision"]["mean"], time.perf_counter() - t0,
        )  # fmt: skip
    res = {
        "config": cfg.name, "card": common.card(), "split": args.split, "episodes": n, "dev_key": DEV_KEY,
        "params": str(args.workdir), "noise": NOISE, "rows": rows,
    }  # fmt: skip
    common.write_json(Path(args.out) / f"perception_gap_{common.slug(common.card())}.json", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
