"""Which target distances the online training frames cover, with and without ``dagger.teacher_gap``.

    python experiments/teacher_gap_coverage.py --worlds 32 --gaps 2.0,2.0 1.0,3.5 --out results

Plays round 0 of the online collection (`train.dagger.collect`, beta = 1: the expert drives with DART
noise, as the first round of a run does) once per teacher-gap range, on the same episodes, and counts the
frames by the band of the target distance their Polar-CoT label names, with the share of frames whose
label is ``<invalid>`` and the driving expert's episode success. The learner's parameters only fill its
slot of the mixture (``--workdir``); at beta = 1 they do not act.

Writes ``teacher_gap_coverage_<card>.json``.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import polar_cot
from trackvla_jax.configs import get_config
from trackvla_jax.train import dagger
from trackvla_jax.train.loop import load_policy_params

log = logging.getLogger("teacher_gap_coverage")


def coverage(cfg, params) -> dict:
    """Round 0 of ``cfg``'s collection: frames per distance band (shares of the in-view frames)."""
    rows, _, episodes = dagger.collect(cfg, params, 0)
    alive = np.asarray(rows.alive)
    _, dist, valid = (np.asarray(x) for x in polar_cot.decode(cfg.model.polar, jnp.asarray(rows.label)))
    seen = alive & valid
    bands = {
        f"{lo:g}-{hi:g} m": float(((dist >= lo) & (dist < hi) & seen).sum() / max(seen.sum(), 1))
        for lo, hi in itertools.pairwise(common.DIST_BANDS)
    }
    return {
        "frames": int(alive.sum()),
        "invalid_share": float((alive & ~valid).sum() / max(alive.sum(), 1)),
        "in_view_by_distance": bands,
        "expert_success": float(np.mean(np.asarray(episodes["success"]))),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="scratch64")
    p.add_argument("--workdir", default="checkpoints/scratch64", help="parameters for the learner's slot")
    p.add_argument("--worlds", type=int, default=32)
    p.add_argument("--gaps", nargs="+", default=["2.0,2.0", "1.0,3.5"], metavar="LO,HI")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    common.setup_logging()
    params = load_policy_params(args.workdir, get_config(args.config))
    rows = {}
    for gap in args.gaps:
        cfg = get_config(args.config, [f"dagger.worlds={args.worlds}", f"dagger.teacher_gap=({gap})"])
        t0 = time.perf_counter()
        rows[gap] = coverage(cfg, params)
        log.info("teacher_gap (%s): %s (%.0f s)", gap, rows[gap], time.perf_counter() - t0)
    res = {"config": args.config, "card": common.card(), "worlds": args.worlds, "round": 0, "rows": rows}
    common.write_json(Path(args.out) / f"teacher_gap_coverage_{common.slug(common.card())}.json", res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
