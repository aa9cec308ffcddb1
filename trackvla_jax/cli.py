"""The one command-line entry point: ``trackvla-jax <command> [options]``."""

from __future__ import annotations

import argparse
import sys


def _example(args: argparse.Namespace) -> int:
    from trackvla_jax.examples import functional_pieces

    functional_pieces.main(steps=args.steps, robots=args.robots, seed=args.seed)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trackvla-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("example", help="run Polar-CoT + TIM + grid pooling on a toy batch of episodes")
    ex.add_argument("--steps", type=int, default=200, help="steps per episode (default 200)")
    ex.add_argument("--robots", type=int, default=16, help="episodes run in parallel with vmap (default 16)")
    ex.add_argument("--seed", type=int, default=0)
    ex.set_defaults(func=_example)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
