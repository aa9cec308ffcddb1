"""The one command-line entry point: ``trackvla-jax <command> [options]``.

Expected errors (a bad flag, ``--set`` value, path or checkpoint) print one line naming what was wrong and
exit with status 2; ``--debug`` (or ``TRACKVLA_DEBUG=1``) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys

from trackvla_jax import cli_types as ty


class UsageError(Exception):
    """A command-line input that cannot work; its message names the flag and what is allowed."""


def _example(args: argparse.Namespace) -> int:
    from trackvla_jax.examples import functional_pieces

    functional_pieces.main(steps=args.steps, robots=args.robots, seed=args.seed)
    return 0


def _eval_env_config(args):
    from trackvla_jax.sim.env import EnvConfig

    views = 1 if args.views is None else args.views
    size = 64 if args.image_size is None else args.image_size
    return EnvConfig(split=args.split, num_views=views, image_size=size, protocol=args.protocol)


def _policy(name: str, args=None):
    from trackvla_jax.sim.policies import POLICIES

    if name == "trackvla":
        return _trained_policy(args)
    if name not in POLICIES:
        raise UsageError(f"--policy: expected one of {sorted(POLICIES)} or trackvla, got {name!r}")
    return POLICIES[name]()


def _trained_policy(args):
    """The trained policy of ``--checkpoint`` with the config it was trained with (``--set`` on top)."""
    from trackvla_jax import agent

    if not getattr(args, "checkpoint", None):
        raise UsageError("--policy trackvla needs --checkpoint (a training workdir or its params folder)")
    cfg, params = _checkpoint(args)
    m = cfg.model
    args.views = m.num_views if args.views is None else args.views
    args.image_size = m.image_size if args.image_size is None else args.image_size
    if (m.num_views, m.image_size) != (args.views, args.image_size):
        raise UsageError(
            f"--views/--image-size: the model expects {m.num_views} view(s) at {m.image_size} px"
        )
    return agent.sim_policy(params, m, name=f"trackvla ({cfg.name})")


def _checkpoint(args):
    """(run config, parameters) of ``--checkpoint`` (`_checkpoint_config`)."""
    from trackvla_jax.train.loop import load_policy_params

    cfg = _checkpoint_config(args)
    return cfg, load_policy_params(args.checkpoint, cfg)


def _checkpoint_config(args):
    """The run config of ``--checkpoint``: the config it was trained with, ``--set`` on top
    (`train.loop.override_trained`), checked against ``--config`` when given."""
    from pathlib import Path

    from trackvla_jax.train.loop import override_trained, trained_config

    path = Path(args.checkpoint)
    try:
        cfg = trained_config(path)
    except (OSError, ValueError) as e:
        raise UsageError(
            f"--checkpoint: {path} holds no exported parameters with their config ({e})"
        ) from None
    if args.config is not None and args.config != cfg.name:
        raise UsageError(f"--config: the checkpoint was trained with {cfg.name!r}, not {args.config!r}")
    try:
        return override_trained(cfg, args.set)
    except ValueError as e:
        raise UsageError(f"--set {e}") from None


def _mesh(args):
    """Join a multi-host job when asked, then build the (data, fsdp) mesh (None on one device)."""
    import jax

    from trackvla_jax import sharding

    if args.coordinator_address or args.num_processes or args.auto_distributed:
        sharding.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
    if jax.device_count() == 1 and args.mesh_fsdp in (1, -1) and args.mesh_data in (1, -1):
        return None
    return sharding.make_mesh(data=args.mesh_data, fsdp=args.mesh_fsdp)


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


def _setup_logging() -> None:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def _demo(args: argparse.Namespace) -> int:
    from trackvla_jax import compile_flags

    compile_flags.use_fast_cpu_compiles()  # a short CPU job: compiling outweighs running
    from trackvla_jax.demo import run_demo

    if args.checkpoint:
        _checkpoint_config(args)  # a bad checkpoint, --config or --set is one line here, before any work
    _setup_logging()
    episodes = args.episodes or (64 if args.checkpoint else 32)
    report = run_demo(
        config=args.config or "tiny", overrides=tuple(args.set), workdir=args.workdir, results=args.results,
        eval_episodes=episodes, seed=args.seed, video=not args.no_video, checkpoint=args.checkpoint,
    )  # fmt: skip
    print(open(report["report"], encoding="utf-8").read())
    return 0


def _gen_data(args: argparse.Namespace) -> int:
    from trackvla_jax.configs import get_config
    from trackvla_jax.train.record import generate_run

    _setup_logging()
    cfg = get_config(args.config, args.set)
    manifest = generate_run(cfg, args.out)
    print(f"{args.out}: {manifest.to_dict().get('num_episodes', cfg.data.episodes)} episodes")
    return 0


def _train(args: argparse.Namespace) -> int:
    from trackvla_jax.configs import get_config
    from trackvla_jax.train.data import Dataset
    from trackvla_jax.train.loop import fit

    _setup_logging()
    cfg = get_config(args.config, args.set)
    if args.data is None:  # online: DAgger rounds in MJX-EVT on this device
        from trackvla_jax.train.dagger import fit_online

        state = fit_online(cfg, args.workdir, time_budget_s=args.time_budget)
        print(f"trained {cfg.name} online to step {int(state.step)} of {cfg.train.steps} in {args.workdir}")
        return 0
    try:
        dataset = Dataset(args.data)
    except (OSError, ValueError) as e:
        detail = str(e).split(": ", 1)[-1]  # the reader names its own argument; the user typed --data
        raise UsageError(f"--data: {detail} (expected a folder written by gen-data)") from e
    mesh = _mesh(args)
    state = fit(cfg, dataset, args.workdir, mesh=mesh)
    print(f"trained {cfg.name} to step {int(state.step)}; parameters in {args.workdir}/params")
    return 0


def _eval(args: argparse.Namespace) -> int:
    import json

    import jax

    from trackvla_jax import sharding
    from trackvla_jax.sim import evaluate, metrics
    from trackvla_jax.sim.env import make_env

    policy = _policy(args.policy, args)
    env = make_env(_eval_env_config(args))
    print(
        f"evaluating {policy.name} on {args.split}: {args.episodes} episodes, {args.worlds} worlds, "
        f"{env.cfg.num_views} view(s) at {env.cfg.image_size} px, {jax.devices()[0].platform}",
        flush=True,
    )
    mesh = _mesh(args)
    place = None if mesh is None else (lambda b: sharding.shard_tree(b, sharding.worlds_sharding(mesh, b)))
    recs, timing = evaluate.run_episodes(
        env, policy, jax.random.PRNGKey(args.seed), args.episodes, args.worlds, place=place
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

    policy = _policy(args.policy, args)
    env = make_env(_eval_env_config(args))
    print(f"recording one {args.split} episode of {args.policy} ...", flush=True)
    token_fn = (lambda carry: carry.prev_token) if args.policy == "trackvla" else None
    traj = video.record_episode(
        env, policy, jax.random.PRNGKey(args.seed), steps=args.steps, token_fn=token_fn
    )
    path = video.write_video(env, traj, args.out, every=args.every)
    print(f"wrote {path} ({len(traj['done'])} steps)")
    return 0


def _serve(args: argparse.Namespace) -> int:
    import logging

    from trackvla_jax import model as model_lib
    from trackvla_jax.configs import get_config
    from trackvla_jax.serve.engine import Engine
    from trackvla_jax.serve.server import PolicyServer, ServerConfig, run_forever

    _setup_logging()
    log = logging.getLogger("trackvla_jax.serve")
    if args.api_key is not None and not args.api_key.strip():
        raise UsageError("--api-key: expected a non-empty key")
    server_cfg = ServerConfig(host=args.host, port=args.port, api_key=args.api_key)
    if args.checkpoint:
        cfg, params = _checkpoint(args)
    elif args.config is None:
        raise UsageError(
            "--config: expected a named config (tiny, scratch64, small, paper-7b) or --checkpoint"
        )
    else:
        cfg = get_config(args.config, args.set)
        log.warning(
            "no --checkpoint: serving %s with RANDOM weights (for testing the connection only)", cfg.name
        )
        params = model_lib.init_params(cfg.model, 0)
    engine = Engine(params, cfg.model, slots=args.max_clients, buckets=args.batch_sizes)
    log.info("compiled batch sizes %s in %.1f s", list(engine.buckets), sum(engine.compile_s.values()))
    run_forever(PolicyServer(engine, server_cfg, cfg.name))
    return 0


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
        "--image-size", type=ty.positive_int, default=None, help="pixels (default: the model's, else 64)"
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
    se.add_argument("--port", type=ty.port, default=8000, help="port (default 8000; 0 picks a free one)")
    se.add_argument("--api-key", default=None, help="require the header Authorization: Api-Key KEY")
    se.add_argument(
        "--batch-sizes", type=ty.batch_sizes, default=(1, 2, 4, 8, 16),
        help="batch buckets compiled at start-up (default 1,2,4,8,16)",
    )  # fmt: skip
    se.add_argument(
        "--max-clients", type=ty.positive_int, default=64, help="connections served at once (default 64)"
    )
    se.set_defaults(func=_serve)


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show the traceback of an error")
    parser = argparse.ArgumentParser(
        prog="trackvla-jax", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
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
    de.add_argument(
        "--workdir", type=ty.out_dir, default="runs/demo", help="data and checkpoints (resumable)"
    )
    de.add_argument(
        "--results", type=ty.out_dir, default="results", help="where demo.md/json and the video go"
    )
    de.add_argument(
        "--episodes", type=ty.positive_int, default=None,
        help="evaluation episodes per policy (default 32; 64 with --checkpoint)",
    )  # fmt: skip
    de.add_argument("--seed", type=int, default=0, help="data, training and evaluation seed")
    de.add_argument("--no-video", action="store_true", help="skip the episode video")
    de.set_defaults(func=_demo)

    gd = sub.add_parser("gen-data", help="write expert episodes (sharded, resumable) for training")
    _add_config_args(gd)
    gd.add_argument("--out", type=ty.out_dir, required=True, help="the dataset folder (resumable)")
    gd.set_defaults(func=_gen_data)

    tr = sub.add_parser(
        "train",
        help="train a config: online DAgger in MJX-EVT, or on generated data with --data (both resume)",
    )
    _add_config_args(tr)
    tr.add_argument(
        "--data", default=None, help="a gen-data folder (behaviour cloning); omit to train online"
    )
    tr.add_argument(
        "--workdir", type=ty.out_dir, required=True, help="checkpoints, logs and params (resumable)"
    )
    tr.add_argument(
        "--time-budget",
        type=ty.positive_float,
        default=None,
        help="online: end on a round checkpoint within SECONDS",
    )
    _add_mesh_args(tr)
    tr.set_defaults(func=_train)

    ex = sub.add_parser("example", help="run Polar-CoT + TIM + grid pooling on a toy batch of episodes")
    ex.add_argument("--steps", type=ty.positive_int, default=200, help="steps per episode (default 200)")
    ex.add_argument(
        "--robots",
        type=ty.positive_int,
        default=16,
        help="episodes run in parallel with vmap (default 16)",
    )
    ex.add_argument("--seed", type=int, default=0, help="toy batch seed")
    ex.set_defaults(func=_example)

    ev = sub.add_parser("eval", help="evaluate a policy on an MJX-EVT split and print the metrics table")
    _add_env_args(ev)
    ev.add_argument("--episodes", type=ty.positive_int, default=64, help="episodes (default 64)")
    ev.add_argument("--worlds", type=ty.positive_int, default=32, help="parallel worlds (vmap)")
    ev.add_argument("--out", type=ty.out_file, default=None, help="write the summary as JSON here")
    _add_mesh_args(ev)
    ev.set_defaults(func=_eval)

    vi = sub.add_parser("video", help="record one episode: camera views, top-down map and Polar-CoT sector")
    _add_env_args(vi)
    vi.add_argument("--steps", type=ty.positive_int, default=300, help="steps to record (default 300)")
    vi.add_argument("--every", type=ty.positive_int, default=1, help="draw every k-th step")
    vi.add_argument("--out", type=ty.out_file, default="episode.mp4", help="the video file (.mp4 or .gif)")
    vi.set_defaults(func=_video)

    _add_serve_parser(sub)
    return parser


def _expected(error: Exception) -> bool:
    """Errors that describe the user's input or a run that cannot go on (one line, not a traceback)."""
    step = sys.modules.get("trackvla_jax.train.step")
    diverged = step is not None and isinstance(error, step.TrainingDiverged)
    return diverged or isinstance(error, UsageError | ValueError | TypeError | OSError)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("TRACKVLA_DEBUG", "") not in ("", "0")
    try:
        return args.func(args)
    except Exception as e:
        if debug or not _expected(e):
            raise
        print(f"trackvla-jax {args.command}: error: {e}", file=sys.stderr)
        print("(--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
