"""The one command-line entry point: ``trackvla-jax <command> [options]``.

Expected errors (a bad flag, ``--set`` value, path or checkpoint) print one line naming what was wrong and
exit with status 2; ``--debug`` (or ``TRACKVLA_DEBUG=1``) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys

from trackvla_jax import cli_parser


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
    return agent.sim_policy(params, m, name=f"trackvla ({_trained_label(args.checkpoint, cfg)})")


def _trained_label(checkpoint, cfg) -> str:
    """The config's name, and the step reached when the export holds an unfinished run (a time budget)."""
    from trackvla_jax.train.loop import finished, trained_step

    if finished(checkpoint, cfg):
        return cfg.name
    return f"{cfg.name}, step {trained_step(checkpoint)} of {cfg.train.steps}"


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


def _setup_logging() -> None:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    # importing orbax (a --checkpoint read first) gives the root logger absl's handler, which makes the line
    # above a no-op and leaves the level at WARNING: let INFO through whichever handler it has
    logging.getLogger().setLevel(logging.INFO)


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
            json.dump({"summary": summary, "timing": timing, "args": vars(args)}, f, indent=1)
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


def _expected(error: Exception) -> bool:
    """Errors that describe the user's input or a run that cannot go on (one line, not a traceback)."""
    step = sys.modules.get("trackvla_jax.train.step")
    diverged = step is not None and isinstance(error, step.TrainingDiverged)
    return diverged or isinstance(error, UsageError | ValueError | TypeError | OSError)


COMMANDS = {
    "demo": _demo, "gen-data": _gen_data, "train": _train, "example": _example, "eval": _eval,
    "video": _video, "serve": _serve,
}  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    return cli_parser.build_parser(__doc__)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("TRACKVLA_DEBUG", "") not in ("", "0")
    try:
        return COMMANDS[args.command](args)
    except Exception as e:
        if debug or not _expected(e):
            raise
        print(f"trackvla-jax {args.command}: error: {e}", file=sys.stderr)
        print("(--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
