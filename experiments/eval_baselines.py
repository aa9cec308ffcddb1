"""Reference rows of MJX-EVT: expert, image-only colour servo, random and stationary on STT / DT / AT.

Every policy plays the same banked episodes of a split (so rows are paired), EVT-Bench protocol, 95%
confidence intervals. Also reports what the splits contain: look-alikes per episode, how often a look-alike
tailgates the target, and how often the expert's view of the target is lost for more than the 32-step history
window (runs of <invalid> labels along the expert's own trajectory).

    python experiments/eval_baselines.py --episodes 128 --worlds 64 --views 1 --out results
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

from trackvla_jax.sim import evaluate, metrics, policies
from trackvla_jax.sim.env import EnvConfig, make_env


def occlusion_runs(env, bank, steps: int, window: int = 32) -> dict:
    """Expert rollouts of the banked first episodes: fraction of episodes with an <invalid> run > window."""
    pol = policies.expert()
    states = jax.tree.map(lambda b: b[:, 0], bank)
    carry = jax.vmap(pol.init)(states)

    def body(c, k):
        s, cr = c
        cr, a = jax.vmap(pol.act)(cr, s, jax.random.split(k, s.done.shape[0]))
        s = jax.vmap(env.step)(s, a)
        return (s, cr), (s.info["label_valid"], s.done)

    _, (valid, done) = jax.jit(lambda c, ks: jax.lax.scan(body, c, ks))(
        (states, carry), jax.random.split(jax.random.PRNGKey(0), steps)
    )
    valid, done = np.asarray(valid), np.asarray(done)
    longest = []
    for w in range(valid.shape[1]):
        end = int(np.argmax(done[:, w])) if done[:, w].any() else steps
        run = best = 0
        for v in valid[:end, w]:
            run = 0 if v else run + 1
            best = max(best, run)
        longest.append(best)
    longest = np.asarray(longest)
    return {
        "episodes": len(longest),
        "frac_longer_than_window": float((longest > window).mean()),
        "mean_longest_invalid_run": float(longest.mean()),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--splits", default="STT,DT,AT")
    ap.add_argument("--policies", default="expert,color_servo,random,stationary")
    ap.add_argument("--out", default="results")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    gpu = dev.platform == "gpu"
    kind = getattr(dev, "device_kind", dev.platform) if gpu else f"cpu ({os.cpu_count()} cores)"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table, content = {}, {}
    names = args.policies.split(",")
    rows = dict(zip(names, policies.menu([policies.POLICIES[n]() for n in names])))  # one compile a split
    for split in args.splits.split(","):
        env = make_env(EnvConfig(split=split, num_views=args.views, image_size=args.image_size))
        per_world = -(-args.episodes // args.worlds)
        bank = evaluate.episode_bank(env, jax.random.PRNGKey(2026), args.worlds, per_world)
        for name, pol in rows.items():
            t0 = time.perf_counter()
            recs, _ = evaluate.run_episodes(
                env, pol, jax.random.PRNGKey(7), args.episodes, args.worlds, bank=bank
            )
            s = metrics.summarize(recs)
            table[(split, name)] = s
            print(
                f"{split} {name}: SR {100 * s['success']['mean']:.1f}  "
                f"TR {100 * s['tracking_rate']['mean']:.1f}  "
                f"CR {100 * s['collision']['mean']:.1f}  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
            if name == "expert":
                content[split] = {
                    "lookalikes_per_episode": float(recs["lookalikes"].mean()),
                    "tailgating_frac": float(recs["tailgater"].mean()),
                    **occlusion_runs(env, bank, env.cfg.eval_protocol.max_steps),
                }
    rows = ["| split | policy | SR % | TR % | CR % | lost % |", "| --- | --- | --- | --- | --- | --- |"]
    fmt = metrics.percent_cell
    for (split, name), s in table.items():
        rows.append(
            f"| {split} | {name} | {fmt(s['success'])} | {fmt(s['tracking_rate'])} | "
            f"{fmt(s['collision'])} | {fmt(s['lost'])} |"
        )
    crow = [
        "| split | look-alikes / episode | tailgating look-alike | expert's longest <invalid> run > 32 steps "
        "| mean longest run |",
        "| --- | --- | --- | --- | --- |",
    ]
    for split, c in content.items():
        crow.append(
            f"| {split} | {c['lookalikes_per_episode']:.2f} | {100 * c['tailgating_frac']:.0f}% | "
            f"{100 * c['frac_longer_than_window']:.0f}% | {c['mean_longest_invalid_run']:.1f} |"
        )
    md = [
        f"# MJX-EVT reference rows ({args.episodes} episodes per split, {args.views} view(s), "
        f"{args.image_size} px, EVT-Bench protocol)",
        "",
        f"Device: {kind}. `experiments/eval_baselines.py`; means with 95% intervals (Wilson for rates).",
        "",
        *rows,
        "",
        "What the splits contain (expert rollouts of the same banked episodes):",
        "",
        *crow,
    ]
    tag = f"eval_{args.views}view"
    (out / f"{tag}.md").write_text("\n".join(md) + "\n")
    (out / f"{tag}.json").write_text(
        json.dumps(
            {
                "device": kind,
                "args": vars(args),
                "table": {f"{a}/{b}": v for (a, b), v in table.items()},
                "content": content,
            },
            indent=1,
        )
    )
    print("\n".join(md))


if __name__ == "__main__":
    main()
