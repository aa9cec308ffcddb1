"""Tune `sim.policies.box_servo` (IBVS on the ground-truth target mask) on development banks.

The paper's IBVS row is a classical servo on a detector's boxes; ours is given the true target mask (a
perfect detector). To make it a fair baseline, its three gains are chosen by a grid search on STT and DT
episodes drawn from ``common.DEV_KEY`` (never the evaluation banks of ``common.EVAL_KEY``). Every
configuration plays the same episodes (one compiled program: the gains are traced arguments). The best
mean SR over the two splits (then TR) wins.

    python experiments/tune_box_servo.py --episodes 128 --out results
"""

from __future__ import annotations

import argparse
import itertools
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

from trackvla_jax.sim import evaluate, metrics, policies
from trackvla_jax.sim.env import EnvConfig, make_env
from trackvla_jax.sim.rollout import rollout

log = logging.getLogger("tune_box_servo")
SPLITS = ("STT", "DT")
# a first grid, k_yaw (1.5, 2.5, 4.0) x k_dist (0.8, 1.5, 2.5) x hold_height (0.425, 0.5), put its best at
# the largest k_dist and height (results/box_servo_tuning_grid1_cpu.json): this one extends both
GRID = {
    "k_yaw": (1.0, 1.5, 2.5),
    "k_dist": (1.5, 2.5, 4.0),
    "hold_height": (0.5, 0.6),  # the apparent height of a 1.7 m person at 1.7 m / 1.4 m
}


def scorer(env, hfov: float):
    """jit((gains [3], states [W], keys [W]) -> per-episode records): one episode per world, to its end."""
    protocol, steps = env.cfg.eval_protocol, env.cfg.eval_protocol.max_steps

    def run(gains, states, keys):
        pol = policies.box_servo(hfov, k_yaw=gains[0], k_dist=gains[1], hold_height=gains[2])

        def one(s, k):
            final, _, _ = rollout(env, pol, s, pol.init(s), k, steps)
            return metrics.record(protocol, final.metrics)

        return jax.vmap(one)(states, keys)

    return jax.jit(run)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=128, help="development episodes per split")
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--out", type=Path, default=Path("results"))
    args = ap.parse_args(argv)
    common.setup_logging()
    if args.episodes < 1:
        raise SystemExit(f"--episodes: expected >= 1, got {args.episodes}")
    combos = list(itertools.product(*GRID.values()))
    table = {c: {} for c in combos}
    t0 = time.perf_counter()
    for i, split in enumerate(SPLITS):
        env = make_env(EnvConfig(split=split, num_views=args.views, image_size=args.image_size))
        bank = evaluate.episode_bank(env, jax.random.PRNGKey(common.DEV_KEY + i), args.episodes, 1)
        states = jax.tree.map(lambda x: x[:, 0], bank)
        keys = jax.random.split(jax.random.PRNGKey(common.DEV_KEY), args.episodes)
        score = scorer(env, env.cfg.hfov)
        for c in combos:
            recs = jax.device_get(score(jnp.asarray(c, jnp.float32), states, keys))
            table[c][split] = metrics.summarize(recs)
            s = table[c][split]
            log.info("%s %s: SR %.1f TR %.1f CR %.1f", split, dict(zip(GRID, c)), *(
                100 * s[k]["mean"] for k in ("success", "tracking_rate", "collision")))  # fmt: skip
    rank = lambda c: tuple(
        np.mean([table[c][s][k]["mean"] for s in SPLITS]) for k in ("success", "tracking_rate")
    )
    best = max(combos, key=rank)
    res = {
        "card": common.card(), "episodes_per_split": args.episodes, "views": args.views,
        "image_size": args.image_size, "dev_key": common.DEV_KEY, "grid": GRID, "best": dict(zip(GRID, best)),
        "wall_s": time.perf_counter() - t0,
        "rows": [{"gains": dict(zip(GRID, c)), **table[c]} for c in sorted(combos, key=rank, reverse=True)],
    }  # fmt: skip
    path = args.out / f"box_servo_tuning_{common.slug(common.card())}.json"
    common.write_json(path, res)
    log.info("best %s (SR %.1f / TR %.1f mean over %s) -> %s", res["best"], *(100 * x for x in rank(best)),
             "/".join(SPLITS), path)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
