"""The one command-line entry point: ``trackvla-jax <command> [options]``."""

from __future__ import annotations

import argparse
import sys


def _example(args: argparse.Namespace) -> int:
    from trackvla_jax.examples import functional_pieces

    functional_pieces.main(steps=args.steps, robots=args.robots, seed=args.seed)
    return 0


def _env_config(args):
    from trackvla_jax.sim.env import EnvConfig

    return EnvConfig(
        split=args.split, num_views=args.views, image_size=args.image_size, protocol=args.protocol
    )


def _policy(name: str):
    from trackvla_jax.sim.policies import POLICIES

    if name not in POLICIES:
        raise SystemExit(f"--policy: expected one of {sorted(POLICIES)}, got {name!r}")
    return POLICIES[name]()


def _eval(args: argparse.Namespace) -> int:
    import json

    import jax

    from trackvla_jax.sim import evaluate, metrics
    from trackvla_jax.sim.env import make_env

    env = make_env(_env_config(args))
    policy = _policy(args.policy)
    print(
        f"evaluating {policy.name} on {args.split}: {args.episodes} episodes, {args.worlds} worlds, "
        f"{args.views} view(s) at {args.image_size} px, {jax.devices()[0].platform}",
        flush=True,
    )
    recs, timing = evaluate.run_episodes(
        env, policy, jax.random.PRNGKey(args.seed), args.episodes, args.worlds
    )
    summary = metrics.summarize(recs)
    print(f"\n{'metric':<15}{'mean':>9}{'95% CI':>20}")
    for k in ("success", "tracking_rate", "collision", "lost", "length"):
        m = summary[k]
        scale, unit = (100.0, "%") if k != "length" else (1.0, "")
        print(f"{k:<15}{m['mean'] * scale:>8.1f}{unit:1}   [{m['lo'] * scale:6.1f}, {m['hi'] * scale:6.1f}]")
    tail = f"lookalikes/episode {recs['lookalikes'].mean():.2f}, tailgating {recs['tailgater'].mean():.0%}"
    print(f"({timing['world_steps'] / timing['wall_s']:,.0f} world-steps/s incl. compile; {tail})")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(
                {"summary": summary, "timing": timing, "args": vars(args) | {"func": None}}, f, indent=1
            )
    return 0


def _video(args: argparse.Namespace) -> int:
    import jax

    from trackvla_jax.sim import video
    from trackvla_jax.sim.env import make_env

    env = make_env(_env_config(args))
    print(f"recording one {args.split} episode of {args.policy} ...", flush=True)
    traj = video.record_episode(env, _policy(args.policy), jax.random.PRNGKey(args.seed), steps=args.steps)
    path = video.write_video(env, traj, args.out, every=args.every)
    print(f"wrote {path} ({len(traj['done'])} steps)")
    return 0


def _add_env_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="STT", choices=["STT", "DT", "AT"])
    p.add_argument("--views", type=int, default=1, help="cameras (1 or 4; default 1)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--protocol", default="evt-bench", choices=["evt-bench", "unrealcv"])
    p.add_argument("--policy", default="expert", help="expert, color_servo, random or stationary")
    p.add_argument("--seed", type=int, default=0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trackvla-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("example", help="run Polar-CoT + TIM + grid pooling on a toy batch of episodes")
    ex.add_argument("--steps", type=int, default=200, help="steps per episode (default 200)")
    ex.add_argument("--robots", type=int, default=16, help="episodes run in parallel with vmap (default 16)")
    ex.add_argument("--seed", type=int, default=0)
    ex.set_defaults(func=_example)

    ev = sub.add_parser("eval", help="evaluate a policy on an MJX-EVT split and print the metrics table")
    _add_env_args(ev)
    ev.add_argument("--episodes", type=int, default=64)
    ev.add_argument("--worlds", type=int, default=32, help="parallel worlds (vmap)")
    ev.add_argument("--out", default=None, help="write the summary as JSON here")
    ev.set_defaults(func=_eval)

    vi = sub.add_parser("video", help="record one episode: camera views, top-down map and Polar-CoT sector")
    _add_env_args(vi)
    vi.add_argument("--steps", type=int, default=300)
    vi.add_argument("--every", type=int, default=1, help="draw every k-th step")
    vi.add_argument("--out", default="episode.mp4")
    vi.set_defaults(func=_video)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
