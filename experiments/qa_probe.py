"""What a trained text head answers, question kind by question kind, on frames like its training data's.

Records expert episodes of a split on the development key (no evaluation bank), draws question-answer
samples about their frames with `Dataset.qa_batch` (the builder online training uses, `train.qa`), and
scores each trained run's text head: a sample counts as answered when every answer token is the argmax
of its logits (`train.losses.answers_right`). ``--appearances seen`` draws the people training draws,
``unseen`` the held-out ones (`sim.holdout`), so the two tell learning from generalising. Beside each kind
stands the share of its most frequent answer: what a head that ignores the frame can reach.

    python experiments/qa_probe.py eval report --trackvla qa1=runs/qa1 --episodes 64 --questions 8192
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.train.qa import QA_KINDS

log = logging.getLogger("qa_probe")
COLUMN_NAMES = {"match_central": "match, the described one nearer the centre",
                "match_off_centre": "match, the other one nearer"}  # fmt: skip


def record_questions(cfg, split: str, appearances: str, episodes: int, questions: int) -> dict:
    """QA samples (`Dataset.qa_batch`'s fields) about the frames of ``episodes`` expert episodes of
    ``split`` in run ``cfg``'s environment, with ``appearances`` drawn."""
    from trackvla_jax import agent
    from trackvla_jax.train.data import Dataset
    from trackvla_jax.train.record import generate

    env_cfg = dataclasses.replace(agent.env_config(cfg, appearances=appearances), split=split)
    with tempfile.TemporaryDirectory() as tmp:
        key = common.split_key(split, "dev")
        generate(env_cfg, tmp, episodes, key, num_worlds=episodes, shard_episodes=episodes, progress=False)
        data = Dataset(tmp)
        qa = data.qa_batch(np.random.default_rng(0), questions)
        vis, col = data.visible(qa["episode"], qa["t"])
    qa["central"] = described_central(qa, vis, col, data.image_size)
    return qa


def described_central(qa: dict, visible, col, width: int) -> np.ndarray:
    """bool [B]: for a match question, whether the described person is the one of the two whose mean
    column is nearer the image centre (False for other kinds). The answer says which of the two it is."""
    from trackvla_jax.tokenizer import WordTokenizer

    left = WordTokenizer().id("left")
    first = np.argmax(qa["answer_mask"], axis=1)  # the answer's first token: "left" or "right"
    said_left = qa["tokens"][np.arange(len(first)), first] == left
    lo, hi = np.where(visible, col, np.inf).min(1), np.where(visible, col, -np.inf).max(1)
    described = np.where(said_left, lo, hi)
    other = np.where(said_left, hi, lo)
    central = np.abs(described - width / 2) < np.abs(other - width / 2)
    return central & (qa["kind"] == QA_KINDS.index("match"))


def answered(params, mcfg, qa: dict, batch: int) -> np.ndarray:
    """bool [B]: the text head's argmax is every answer token of each sample."""

    from trackvla_jax import model as model_lib
    from trackvla_jax.train import losses

    @jax.jit
    def right(frames, view_mask, tokens, answer_mask):
        model = model_lib.bind(params, mcfg)
        return losses.answers_right(model.text_logits(frames, view_mask, tokens), tokens, answer_mask)

    out = []
    for s in range(0, len(qa["kind"]), batch):
        part = [jnp.asarray(qa[k][s : s + batch]) for k in ("frames", "view_mask", "tokens", "answer_mask")]
        out.append(np.asarray(right(*part)))
    return np.concatenate(out)


def majority_share(qa: dict) -> dict:
    """{kind: share of its samples whose answer is the kind's most frequent one}."""
    out = {}
    for i, name in enumerate(QA_KINDS):
        sel = qa["kind"] == i
        if sel.any():
            answers = [" ".join(map(str, t[m])) for t, m in zip(qa["tokens"][sel], qa["answer_mask"][sel])]
            out[name] = float(np.unique(answers, return_counts=True)[1].max() / sel.sum())
    return out


def evaluate_rows(args) -> dict:
    trained = common.trained_runs(args.trackvla)
    rigs = {(c.model.num_views, c.model.image_size) for _, c, _ in trained}
    if len(rigs) > 1:
        raise SystemExit(f"--trackvla: the runs must share views and image size, got {sorted(rigs)}")
    out = {"card": common.card(), "split": args.split, "episodes": args.episodes, "rows": {}, "majority": {}}
    t0 = time.perf_counter()
    for apps in args.appearances:
        qa = record_questions(trained[0][1], args.split, apps, args.episodes, args.questions)
        out["majority"][apps] = majority_share(qa)
        for name, cfg, params in trained:
            right = answered(params, cfg.model, qa, args.batch)
            row = out["rows"][f"{apps}/{name}"] = {
                k: right[qa["kind"] == i].tolist() for i, k in enumerate(QA_KINDS)
            }
            match = qa["kind"] == QA_KINDS.index("match")
            row["match_central"] = right[match & qa["central"]].tolist()
            row["match_off_centre"] = right[match & ~qa["central"]].tolist()
            said = [f"{k} {100 * np.mean(v):.1f}% of {len(v)}" for k, v in row.items() if v]
            log.info("%s %s: %s", apps, name, ", ".join(said))
    out["wall_s"] = time.perf_counter() - t0
    common.write_json(Path(args.out) / f"qa_probe_{common.slug(common.card())}.json", out)
    return out


def report(args) -> str:
    files = sorted(Path(args.out).glob("qa_probe_*.json"))
    if not files:
        raise SystemExit(f"--out: no qa_probe_*.json in {args.out}; run eval first")
    lines = ["# The text head, kind by kind (`experiments/qa_probe.py`)", "", __doc__.split("\n\n")[0], ""]
    columns = (*QA_KINDS, "match_central", "match_off_centre")
    head = "| appearances | model | " + " | ".join(f"{COLUMN_NAMES.get(k, k)} %" for k in columns) + " |"
    for f in files:
        r = json.loads(f.read_text())
        lines += [f"## {r['card']}: {r['split']}, {r['episodes']} development episodes", "", head,
                  "|---|---|" + "---|" * len(columns)]  # fmt: skip
        for key, row in r["rows"].items():
            apps, name = key.split("/", 1)
            cell = lambda v: f"{common.rate_cell({'success': v}, 'success')} (n {len(v)})" if v else "-"
            cells = [cell(row[k]) if k in row else "-" for k in columns]
            lines.append(f"| {apps} | {name} | " + " | ".join(cells) + " |")
        for apps, share in r["majority"].items():
            cells = [f"{100 * share[k]:.1f}" if k in share else "-" for k in columns]
            lines.append(f"| {apps} | the most frequent answer | " + " | ".join(cells) + " |")
        lines.append("")
    return common.write_table(args.out, "qa_probe.md", lines)


def main(argv=None) -> int:
    p = common.table_parser(__doc__)
    p.add_argument("--split", default="DT", choices=common.SPLITS)
    p.add_argument("--appearances", nargs="+", default=["seen", "unseen"], choices=["seen", "unseen"])
    p.add_argument("--episodes", type=int, default=64, help="expert episodes recorded per appearance set")
    p.add_argument("--questions", type=int, default=8192)
    p.add_argument("--batch", type=int, default=256)
    return common.run_modes(p.parse_args(argv), evaluate_rows, report, needs_trackvla=True)


if __name__ == "__main__":
    raise SystemExit(main())
