"""Recognition on MJX-EVT: which of two people matches a description, answered two ways; accuracy and FPS.

A frame shows two people side by side 2-3 m in front of the robot (0.9-1.5 m apart, facing it), the described
one wearing a held-out appearance (`sim.holdout`: an outfit and a height no training run draws); the other is
a look-alike (differs in exactly one attribute: the DT rule) or a distinct person (shirt and pants differ: the
STT rule). Frames whose two people do not both show in the front view (furniture, walls) are dropped before
any model sees them. Answers:
  * Polar-CoT: the policy's first step (`policy.policy_step`, empty history) on the frame and the target's
    instruction; the answer is the person whose bearing is nearer the reasoning token's angle
    (``<invalid>`` counts as wrong);
  * text head: "which one matches the description of ... ?" (`train.qa`'s match question) through
    `model.TrackVLA.text_logits`, "left" against "right" at the answer position (chance for a run that never
    trained on questions: online runs do not).
A model trained without Polar-CoT (``model.use_cot=false``) has no token to answer with: its Polar-CoT cells
read "-".
FPS: one frame at a time (batch 1, jitted, median of repeated calls) on this machine's first device, of three
programs: the Polar-CoT answer (the step up to the reasoning token: XLA drops what the token does not need),
the whole policy step (`policy.policy_step` to its waypoints: the paper's FPS; without Polar-CoT one forward
pass to the action head) and the text head.

    python experiments/recognition.py eval report --frames 1024 --trackvla run3=checkpoints/scratch64
"""

from __future__ import annotations

import json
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

log = logging.getLogger("recognition")
INTRO = (
    "Two people side by side 2-3 m in front of the robot; the described one wears a held-out appearance "
    "(`sim.holdout`), the other is a look-alike (one attribute differs) or distinct (shirt and pants "
    'differ). Polar-CoT: the person nearer the first step\'s reasoning token; text head: "left" against '
    '"right" for the match question (a model without Polar-CoT answers through the text head only). FPS: one '
    "frame at a time, of the step up to the reasoning token, of the whole policy step to its waypoints "
    '(without Polar-CoT one forward pass; "-": not measured in that file) and of the text head; 95% '
    "intervals. Questions: the question-answer samples each training batch held beside its tracking "
    "samples (`train.qa_batch_size`; none where the column names none)."
)
KINDS = {"look-alike": "DT", "distinct": "STT"}
PAPER = {"TrackVLA++ (front view)": ("87.5", "4.8"), "TrackVLA++ w/o Polar-CoT": ("83.0", "5.2")}


def _stage(env, key):
    """One frame: (obs [N, H, W, 3], instruction [L], target on the left bool [], bearings [2], pixels [2],
    appearance of the two (shirt, pants, hat, tall) int [2, 4], the true Polar-CoT token [])."""
    k_reset, k_d, k_sep, k_side = jax.random.split(key, 4)
    state = env.reset(k_reset)
    sim = state.sim
    pose = state.info["robot_pose"]
    d = jax.random.uniform(k_d, (), minval=2.0, maxval=3.0)
    sep = jax.random.uniform(k_sep, (), minval=0.9, maxval=1.5)
    left = jax.random.bernoulli(k_side)
    lateral = jnp.where(left, 1.0, -1.0) * sep / 2 * jnp.array([1.0, -1.0])  # target, other (+ = left)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    xy = pose[:2] + d * jnp.stack([c, s]) + lateral[:, None] * jnp.stack([-s, c])
    h = sim.humans
    n = h.xy.shape[0]
    face = jnp.arctan2(pose[1] - xy[:, 1], pose[0] - xy[:, 0])
    humans = h.replace(xy=h.xy.at[:2].set(xy), yaw=h.yaw.at[:2].set(face), active=jnp.arange(n) < 2)
    obs, info = env.observe(sim.replace(humans=humans))
    seg = info["seg"][0]
    pixels = jnp.stack([jnp.sum(seg == 1), jnp.sum(seg == 2)])
    bearing = jnp.arctan2(lateral, d)
    a = humans.appearance
    app = jnp.stack([a.shirt[:2], a.pants[:2], a.hat[:2], a.tall[:2].astype(jnp.int32)], -1)
    return obs, state.instruction, left, bearing, pixels, app, info["label"]


def make_frames(env, key, count: int, batch: int = 256) -> dict:
    """``count`` frames where both people show (numpy arrays, see `_stage`), drawn in batches from ``key``."""
    stage = jax.jit(jax.vmap(lambda k: _stage(env, k)))
    threshold = env.cfg.label_pixels
    kept, i = [], 0
    while sum(len(k["left"]) for k in kept) < count:
        obs, ins, left, bearing, pixels, app, label = jax.device_get(
            stage(jax.random.split(jax.random.fold_in(key, i), batch))
        )
        ok = (pixels >= threshold).all(1)
        kept.append(
            dict(
                obs=obs[ok],
                instruction=ins[ok],
                left=left[ok],
                bearing=bearing[ok],
                app=app[ok],
                label=label[ok],
            )
        )
        i += 1
        if i > 64 * count // batch + 8:
            raise RuntimeError("recognition: too few frames show both people; check the staging")
    return {k: np.concatenate([b[k] for b in kept])[:count] for k in kept[0]}


def _true_token_right(env, frames: dict) -> np.ndarray:
    """(right, valid) bool [F]: the Polar-CoT rule on each frame's true token (a check of the staging)."""
    from trackvla_jax.polar_cot import decode

    angle, _, valid = (np.asarray(x) for x in decode(env.cfg.polar, jnp.asarray(frames["label"])))
    b = frames["bearing"]
    return valid & (np.abs(angle - b[:, 0]) < np.abs(angle - b[:, 1])), valid


def _question(app_row) -> np.ndarray:
    from trackvla_jax.tokenizer import PAD_ID, WordTokenizer
    from trackvla_jax.train.qa import MAX_QUESTION_WORDS, match_question

    words = match_question(*app_row)
    ids = np.full(MAX_QUESTION_WORDS, PAD_ID, np.int32)
    ids[: len(words)] = [WordTokenizer().id(w) for w in words]
    return ids


def answer_fns(params, cfg):
    """(Polar-CoT, policy step, text head) of the model ``cfg`` (a `ModelConfig`): jitted functions of a
    frame batch.

    Polar-CoT: (obs, instructions, bearings [B, 2] target first) -> (the token points nearer the target,
    token valid) bool [B] (XLA computes only what the token needs: the step up to the reasoning token);
    policy step: (obs, instructions) -> waypoints [B, M, 3]; text head: (obs, questions) -> answered "left"
    bool [B]."""

    from trackvla_jax import model as model_lib
    from trackvla_jax import policy
    from trackvla_jax.tokenizer import WordTokenizer

    carry0 = policy.init_carry(cfg)
    left_id, right_id = WordTokenizer().id("left"), WordTokenizer().id("right")

    def outputs(obs, instruction):  # the first policy step of each frame
        return jax.vmap(lambda o, i: policy.policy_step(params, carry0, o, i)[1])(obs, instruction)

    def by_cot(obs, instruction, bearing):
        out = outputs(obs, instruction)
        near_target = jnp.abs(out.angle - bearing[:, 0]) < jnp.abs(out.angle - bearing[:, 1])
        return near_target, out.valid

    def step(obs, instruction):  # the whole control step, to its waypoints
        return outputs(obs, instruction).waypoints

    def by_text(obs, questions):
        model = model_lib.bind(params, cfg)
        logits = model.text_logits(obs, jnp.ones(obs.shape[:2], bool), questions)
        last = jnp.sum(questions != 0, axis=1) - 1  # the "?": its logit predicts the answer
        at = jnp.take_along_axis(logits, last[:, None, None], axis=1)[:, 0]
        return at[:, left_id] > at[:, right_id]

    return jax.jit(by_cot), jax.jit(step), jax.jit(by_text)


def evaluate(name, params, cfg, frames: dict, batch: int) -> dict:
    cot, step, text = answer_fns(params, cfg.model)
    questions = np.stack([_question(a[0]) for a in frames["app"]])
    right_cot, valid, right_text = [], [], []
    for s in range(0, len(frames["left"]), batch):
        sl = slice(s, s + batch)
        near_target, ok = jax.device_get(
            cot(frames["obs"][sl], frames["instruction"][sl], frames["bearing"][sl])
        )
        said_left = jax.device_get(text(frames["obs"][sl], questions[sl]))
        right_cot.append(near_target & ok)
        valid.append(ok)
        right_text.append(said_left == frames["left"][sl])
    one = {k: v[:1] for k, v in frames.items()}
    fps_cot = (
        1.0 / common.median_time(cot, one["obs"], one["instruction"], one["bearing"])
        if cfg.model.use_cot
        else None
    )
    fps_step = 1.0 / common.median_time(step, one["obs"], one["instruction"])
    fps_text = 1.0 / common.median_time(text, one["obs"], questions[:1])
    row = {"polar_cot": np.concatenate(right_cot), "valid": np.concatenate(valid),
           "text": np.concatenate(right_text), "fps_polar_cot": fps_cot, "fps_step": fps_step,
           "fps_text": fps_text}  # fmt: skip
    acc = {k: 100 * np.mean(row[k]) for k in ("polar_cot", "valid", "text")}
    log.info(
        "%s: Polar-CoT %.1f%% (valid %.1f%%), text %.1f%%, FPS to the token %s, step %.1f, text %.1f",
        name,
        acc["polar_cot"],
        acc["valid"],
        acc["text"],
        _fps(fps_cot),
        fps_step,
        fps_text,
    )
    return row


def _fps(x) -> str:
    return "-" if x is None else f"{x:.1f}"  # None: not measured (a file from before the field) or no token


def _cell(right) -> str:
    return common.rate_cell({"success": right}, "success")


def evaluate_rows(args) -> dict:
    from trackvla_jax.sim.env import EnvConfig, make_env

    kind, tag = common.device_kind()
    out = {"card": kind, "tag": args.tag, "frames": args.frames, "rows": {}, "true_token": {}}
    t0 = time.perf_counter()
    trained = common.trained_runs(args.trackvla)
    for views in sorted({cfg.model.num_views for _, cfg, _ in trained}):
        runs = [r for r in trained if r[1].model.num_views == views]
        size = runs[0][1].model.image_size
        for i, (label, split) in enumerate(KINDS.items()):
            env = make_env(EnvConfig(split=split, num_views=views, image_size=size, appearances="unseen"))
            frames = make_frames(env, jax.random.PRNGKey(common.EVAL_KEY + 20 + i), args.frames)
            right, valid = _true_token_right(env, frames)
            out["true_token"][f"{views}/{label}"] = {"right": right.tolist(), "valid": valid.tolist()}
            for name, cfg, params in runs:
                row = evaluate(f"{views} view(s) {label} {name}", params, cfg, frames, args.batch)
                row["alpha_reason"], row["use_cot"] = cfg.train.alpha_reason, cfg.model.use_cot
                row["qa_batch_size"] = cfg.train.qa_batch_size  # > 0: it trained on questions
                out["rows"][f"{views}/{label}/{name}"] = {k: np.asarray(v).tolist() for k, v in row.items()}
            out["wall_s"] = time.perf_counter() - t0
            common.write_json(
                Path(args.out) / f"recognition_{args.tag + '_' if args.tag else ''}{tag}.json", out
            )
    return out


def report(args) -> str:
    files = sorted(Path(args.out).glob("recognition_*.json"))
    if not files:
        raise SystemExit(f"--out: no recognition_*.json in {args.out}; run eval first")
    head = (
        "| views | other person | model (Polar-CoT loss weight; questions) | Polar-CoT ACC % | valid token % "
        "| text ACC % | FPS to the token | FPS policy step | FPS text |"
    )
    lines = ["# Recognition on MJX-EVT (`experiments/recognition.py`)", "", INTRO, ""]
    for f in files:
        r = json.loads(f.read_text())
        tag = f" (`{r['tag']}`)" if r.get("tag") else ""
        lines += [f"## {r['card']}{tag}: {r['frames']} frames per kind, held-out descriptions", "", head,
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for key, t in r["true_token"].items():
            views, kind = key.split("/")
            valid = 100 * np.mean(t["valid"])
            lines.append(
                f"| {views} | {kind} | the true token (privileged) | {_cell(t['right'])} | {valid:.1f} "
                "| - | - | - | - |"
            )
        for key, row in r["rows"].items():
            views, kind, name = key.split("/", 2)
            cot = row.get("use_cot", True)  # without Polar-CoT there is no token to answer with
            acc, valid = (
                (_cell(row["polar_cot"]), f"{100 * np.mean(row['valid']):.1f}") if cot else ("-", "-")
            )
            weight = row["alpha_reason"] if cot else "no Polar-CoT"
            weight = f"{weight}; {row['qa_batch_size']} a batch" if row.get("qa_batch_size") else weight
            lines.append(
                f"| {views} | {kind} | {name} ({weight}) | {acc} | {valid} | {_cell(row['text'])} | "
                f"{_fps(row['fps_polar_cot'])} | {_fps(row.get('fps_step'))} | "
                f"{row['fps_text']:.1f} |"
            )
        lines.append("")
    lines += ["The paper's rows (SYNTH-PEDES pairs, another task and machine; for reference only):", "",
              "| model | ACC % | FPS |", "|---|---|---|"]  # fmt: skip
    lines += [f"| {name} | {acc} | {fps} |" for name, (acc, fps) in PAPER.items()]
    return common.write_table(args.out, "recognition.md", lines)


def main(argv=None) -> int:
    p = common.table_parser(__doc__)
    p.add_argument("--frames", type=int, default=1024, help="frames per kind of other person")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--tag", default=None, help="eval: recognition_<tag>_<card>.json, beside the card's file")
    return common.run_modes(p.parse_args(argv), evaluate_rows, report, needs_trackvla=True)


if __name__ == "__main__":
    raise SystemExit(main())
