"""The command line's grammar: every command of ``trackvla-jax``, its flags, and the argument types that
check each flag's text before any work (an ``ArgumentTypeError`` saying what was expected; argparse prefixes
the flag's name). `trackvla_jax.cli` runs the commands."""

from __future__ import annotations

import argparse
from pathlib import Path


def _int_in(text: str, lo: int, hi: int | None, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < lo or (hi is not None and value > hi):
        raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
    return value


def positive_int(text: str) -> int:
    return _int_in(text, 1, None, "an int >= 1")


def port(text: str) -> int:
    return _int_in(text, 0, 65535, "a port 0..65535")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def out_file(text: str) -> str:
    """An output file path whose folder is created now, before any work (so no result is lost at the end)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"expected a file path, got the folder {text!r}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise argparse.ArgumentTypeError(f"cannot create the folder of {text!r} ({e.strerror})") from None
    return text


def out_dir(text: str) -> str:
    """A folder the command writes into, created now (a path through a file is refused before any work)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"expected a folder, got the file {text!r}")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise argparse.ArgumentTypeError(f"cannot create the folder {text!r} ({e.strerror})") from None
    return text


def batch_sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(sorted({int(x) for x in text.split(",")}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints >= 1, got {text!r}") from None
    if not sizes or sizes[0] < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints >= 1, got {text!r}")
    return sizes


def _add_mesh_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("devices and hosts")
    g.add_argument("--mesh-data", type=int, default=-1, help="data-parallel axis size (-1: what is left)")
    g.add_argument("--mesh-fsdp", type=int, default=1, help="FSDP axis size (parameters sharded over it)")
    g.add_argument("--coordinator-address", default=None, help="host:port of process 0 (multi-host)")
    g.add_argument("--num-processes", type=int, default=None, help="processes in the job (multi-host)")
    g.add_argument("--process-id", type=int, default=None, help="this process's index (multi-host)")
    g.add_argument(
        "--auto-distributed",
        action="store_true",
        help="jax.distributed.initialize() from the cluster environment (SLURM, Kubernetes, MPI)",
    )


def _add_env_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="STT", choices=["STT", "DT", "AT"], help="MJX-EVT split (default STT)")
    p.add_argument(
        "--views",
        type=int,
        choices=(1, 4),
        default=None,
        help="cameras: 1 or 4 (default: the model's, else 1)",
    )
    p.add_argument(
        "--image-size", type=positive_int, default=None, help="pixels (default: the model's, else 64)"
    )
    p.add_argument(
        "--protocol",
        default="evt-bench",
        choices=["evt-bench", "unrealcv"],
        help="success rule (default EVT-Bench)",
    )
    p.add_argument(
        "--policy", default="expert", help="expert, box_servo, color_servo, random, stationary or trackvla"
    )
    p.add_argument("--seed", type=int, default=0, help="episode keys (default 0)")
    p.add_argument(
        "--checkpoint",
        default=None,
        help="trackvla: a training workdir or its params folder (its config is used)",
    )
    _add_config_args(p, default=None)


def _add_config_args(
    p: argparse.ArgumentParser, default: str | None = "tiny", what: str | None = None
) -> None:
    what = what or ("default tiny" if default else "default: the checkpoint's")
    p.add_argument(
        "--config", default=default, help=f"named config: tiny, scratch64, small or paper-7b ({what})"
    )
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="overrides, e.g. train.steps=400 model.use_tim=false")  # fmt: skip


def _add_serve_parser(sub) -> None:
    se = sub.add_parser("serve", help="serve the policy over a websocket (openpi-compatible msgpack frames)")
    _add_config_args(se, default=None)
    se.add_argument(
        "--checkpoint", default=None, help="a training workdir or its params folder (default: random weights)"
    )
    se.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    se.add_argument("--port", type=port, default=8000, help="port (default 8000; 0 picks a free one)")
    se.add_argument("--api-key", default=None, help="require the header Authorization: Api-Key KEY")
    se.add_argument(
        "--batch-sizes", type=batch_sizes, default=(1, 2, 4, 8, 16),
        help="batch buckets compiled at start-up (default 1,2,4,8,16)",
    )  # fmt: skip
    se.add_argument(
        "--max-clients", type=positive_int, default=64, help="connections served at once (default 64)"
    )


def build_parser(description: str) -> argparse.ArgumentParser:
    """The parser of every command; ``args.command`` names the one given."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show the traceback of an error")
    parser = argparse.ArgumentParser(
        prog="trackvla-jax", description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add = sub.add_parser
    sub.add_parser = lambda *a, **k: _add(*a, parents=[common], **k)
    de = sub.add_parser(
        "demo", help="the main job: generate data, train tiny, evaluate on STT, write results/demo.md"
    )
    _add_config_args(de, default=None, what="default tiny; with --checkpoint, the checkpoint's")
    de.add_argument(
        "--checkpoint", default=None,
        help="evaluate this trained export (a training workdir or its params folder) instead of training",
    )  # fmt: skip
    de.add_argument("--workdir", type=out_dir, default="runs/demo", help="data and checkpoints (resumable)")
    de.add_argument("--results", type=out_dir, default="results", help="where demo.md/json and the video go")
    de.add_argument(
        "--episodes", type=positive_int, default=None,
        help="evaluation episodes per policy (default 32; 64 with --checkpoint)",
    )  # fmt: skip
    de.add_argument("--seed", type=int, default=0, help="data, training and evaluation seed")
    de.add_argument("--no-video", action="store_true", help="skip the episode video")

    gd = sub.add_parser("gen-data", help="write expert episodes (sharded, resumable) for training")
    _add_config_args(gd)
    gd.add_argument("--out", type=out_dir, required=True, help="the dataset folder (resumable)")

    tr = sub.add_parser(
        "train",
        help="train a config: online DAgger in MJX-EVT, or on generated data with --data (both resume)",
    )
    _add_config_args(tr)
    tr.add_argument(
        "--data", default=None, help="a gen-data folder (behaviour cloning); omit to train online"
    )
    tr.add_argument("--workdir", type=out_dir, required=True, help="checkpoints, logs and params (resumable)")
    tr.add_argument(
        "--time-budget",
        type=positive_float,
        default=None,
        help="online: end on a round checkpoint within SECONDS",
    )
    _add_mesh_args(tr)

    ex = sub.add_parser("example", help="run Polar-CoT + TIM + grid pooling on a toy batch of episodes")
    ex.add_argument("--steps", type=positive_int, default=200, help="steps per episode (default 200)")
    ex.add_argument(
        "--robots",
        type=positive_int,
        default=16,
        help="episodes run in parallel with vmap (default 16)",
    )
    ex.add_argument("--seed", type=int, default=0, help="toy batch seed")

    ev = sub.add_parser("eval", help="evaluate a policy on an MJX-EVT split and print the metrics table")
    _add_env_args(ev)
    ev.add_argument("--episodes", type=positive_int, default=64, help="episodes (default 64)")
    ev.add_argument("--worlds", type=positive_int, default=32, help="parallel worlds (vmap)")
    ev.add_argument("--out", type=out_file, default=None, help="write the summary as JSON here")
    _add_mesh_args(ev)

    vi = sub.add_parser("video", help="record one episode: camera views, top-down map and Polar-CoT sector")
    _add_env_args(vi)
    vi.add_argument("--steps", type=positive_int, default=300, help="steps to record (default 300)")
    vi.add_argument("--every", type=positive_int, default=1, help="draw every k-th step")
    vi.add_argument("--out", type=out_file, default="episode.mp4", help="the video file (.mp4 or .gif)")

    _add_serve_parser(sub)
    return parser
