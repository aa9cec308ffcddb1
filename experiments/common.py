"""Helpers shared by the benchmark and experiment scripts: timing, the card's limits, names, bank keys,
atomic files, interval cells.

Every script imports from here and from `trackvla_jax`, never from another script's private helpers.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax.train.atomic import atomic_write

SIM_STEPS = 20  # control steps per timed `random_rollout`

# Episode banks. Evaluation rows: `split_key`; development work (tuning a baseline, choosing a recipe,
# diagnostics): banks drawn from DEV_KEY. No training round draws from either.
EVAL_KEY = 424_242
DEV_KEY = 515_151
SPLITS = ("STT", "DT", "AT")  # a split's bank follows its index here, whichever splits a run measures


def split_key(split: str, bank: str = "eval") -> jax.Array:
    """The reset key of ``split``'s bank: ``EVAL_KEY + index`` for evaluation rows, ``DEV_KEY + 10 + index``
    for development banks that choose between recipes (a choice never made on evaluation episodes)."""
    if split not in SPLITS or bank not in ("eval", "dev"):
        raise ValueError(
            f"split_key: expected a split of {SPLITS} and bank 'eval' or 'dev', got {split!r}, {bank!r}"
        )
    return jax.random.PRNGKey((EVAL_KEY if bank == "eval" else DEV_KEY + 10) + SPLITS.index(split))


DIST_BANDS = (0.6, 1.2, 2.0, 3.0, 5.0)  # band edges (m) of tables by the target's true distance
# the reference rows of the tables, in their order (`trackvla_jax.sim.policies.POLICIES`)
BASELINES = ("expert", "box_servo", "color_servo", "random", "stationary")


def median_time(fn, *args, iters: int = 10) -> float:
    """Median seconds of ``fn(*args)`` over ``iters`` calls, after one untimed call (compile, warm-up)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def best_time(fn, *args, repeats: int = 3):
    """(fastest seconds of ``repeats`` calls of ``fn(*args)``, its output), after one untimed call."""
    out = jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best, out


def card_ceilings(n: int = 8192, nbytes: int = 1 << 31) -> dict:
    """Measured bf16 matmul TFLOP/s, copy bandwidth (bytes read + written) and read-only bandwidth."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.bfloat16)
    t_mm = median_time(jax.jit(lambda x, y: x @ y), a, b)
    buf = jnp.ones((nbytes // 2,), jnp.bfloat16)
    # copy: the faster of an add over bf16 elements and over the same bytes as float32
    t_cp = min(
        median_time(jax.jit(lambda x: x + jnp.bfloat16(1)), buf),
        median_time(jax.jit(lambda x: x + 1.0), jnp.ones((nbytes // 4,), jnp.float32)),
    )
    # read-only: the faster of a sum to one scalar and a sum of every 8192-element row
    t_rd = min(
        median_time(jax.jit(lambda x: jnp.sum(x, dtype=jnp.float32)), buf),
        median_time(jax.jit(lambda x: jnp.sum(x.reshape(-1, 8192), axis=1, dtype=jnp.float32)), buf),
    )
    return {
        "matmul_tflops": 2 * n**3 / t_mm / 1e12,
        "copy_tbps": 2 * buf.nbytes / t_cp / 1e12,
        "read_tbps": buf.nbytes / t_rd / 1e12,
    }


def random_rollout(env, worlds: int):
    """(states [worlds], key) -> states after `SIM_STEPS` uniform random commands, in one ``lax.scan``."""
    lim = jnp.asarray(env.cfg.robot.limits)

    def rollout(s, key):
        def body(s, k):
            a = jax.random.uniform(k, (worlds, 3), minval=-lim, maxval=lim)
            return jax.vmap(env.step)(s, a), None

        return jax.lax.scan(body, s, jax.random.split(key, SIM_STEPS))[0]

    return rollout


def first_episodes(env, policy, bank, record) -> dict:
    """``record(Transition) -> dict`` (`sim.rollout.rollout`) at every step of the first episode of each
    world of ``bank`` (states [W, E]), played for the protocol's full length, as numpy arrays [W, T, ...];
    steps after an episode ended are included (mask them with ``~transition.state.done``)."""
    from trackvla_jax.sim.rollout import rollout

    first = jax.tree.map(lambda b: b[:, 0], bank)

    def one(state, key):
        steps = env.cfg.eval_protocol.max_steps
        return rollout(env, policy, state, policy.init(state), key, steps, record)[2]

    keys = jax.random.split(jax.random.PRNGKey(0), first.done.shape[0])
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(first, keys))


def card() -> str:
    """The name of JAX's first device (the GPU's model, or the platform)."""
    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform)


def device_kind() -> tuple[str, str]:
    """(kind, file tag) of JAX's first device: the card's name on a GPU, 'cpu, N cores' on a CPU."""
    dev = jax.devices()[0]
    kind = card() if dev.platform == "gpu" else f"cpu, {os.cpu_count()} cores"
    return kind, slug(kind.split(",")[0])


def slug(text: str) -> str:
    """``text`` as a file-name tag: lower case, every run of other characters one underscore at most."""
    return "".join(c if c.isalnum() else "_" for c in text.lower()).strip("_")


def write_text(path: Path, text: str) -> None:
    """Write ``text`` at ``path`` atomically (`trackvla_jax.train.atomic`), creating its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(text.encode()))


def write_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON at ``path`` atomically."""
    write_text(path, json.dumps(obj, indent=1))


def rate_cell(records: dict, key: str, percent: bool = True) -> str:
    """``"mean [lo, hi]"`` of one metric of per-episode ``records`` (lists [E] of success, tracking_rate,
    collision, ..., length), with `sim.metrics.summarize`'s 95% interval: in percent to one decimal, or
    (``percent=False``, e.g. the episode length) as it is, rounded."""
    from trackvla_jax.sim import metrics

    n = len(records[key])
    metrics_keys = ("success", "tracking_rate", "collision", "lost", "length")
    arrays = {k: np.zeros(n) for k in metrics_keys} | {k: np.asarray(v) for k, v in records.items()}
    s = metrics.summarize(arrays)[key]
    if not percent:
        return f"{s['mean']:.0f} [{s['lo']:.0f}, {s['hi']:.0f}]"
    return metrics.percent_cell(s)


def trained_runs(specs) -> list:
    """[(name, run config, parameters)] of the trained runs given as ``NAME=WORKDIR`` (a training workdir or
    its params folder), each with the config it was trained with."""
    from trackvla_jax.train.loop import load_policy_params, trained_config

    rows = []
    for spec in specs:
        name, sep, workdir = spec.partition("=")
        if not sep or not name or not workdir:
            raise SystemExit(f"--trackvla: expected NAME=WORKDIR, got {spec!r}")
        cfg = trained_config(workdir)
        rows.append((name, cfg, load_policy_params(workdir, cfg)))
    return rows


def table_parser(doc: str, trackvla_help="trained policies", episodes_help=None) -> argparse.ArgumentParser:
    """The command line of a table script: its modes (eval, report; run in the order given), ``--trackvla``
    (the trained runs, NAME=WORKDIR), ``--out`` and, with ``episodes_help``, ``--episodes`` (1,024),
    ``--worlds`` (1,024), ``--image-size`` (64) and ``--baselines`` (the reference rows; `baselines`);
    the script adds its own."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("modes", nargs="+", choices=["eval", "report"], help="run in this order")
    p.add_argument("--trackvla", nargs="*", default=[], metavar="NAME=WORKDIR", help=trackvla_help)
    p.add_argument("--out", default="results")
    if episodes_help:
        p.add_argument("--episodes", type=int, default=1024, help=episodes_help)
        p.add_argument("--worlds", type=int, default=1024)
        p.add_argument("--image-size", type=int, default=64)
        keeps = "; the JSON keeps the other rows"
        p.add_argument("--baselines", nargs="*", choices=BASELINES, default=None,
                       help="eval: these reference rows only (none when given bare)" + keeps)  # fmt: skip
    return p


def baselines(args) -> tuple[str, ...]:
    """The reference rows an ``eval`` measures: ``--baselines`` as given, all of `BASELINES` without it."""
    return BASELINES if args.baselines is None else tuple(args.baselines)


def setup_logging() -> None:
    """INFO logs with times on stderr. ``force``: importing orbax already gave the root logger absl's
    WARNING handler, which would make a plain ``basicConfig`` a no-op and silence every progress line."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S", force=True
    )
    logging.getLogger("absl").setLevel(logging.WARNING)


def run_modes(args, evaluate_rows, report, needs_trackvla: bool = False) -> int:
    """Run a table script's modes in order (eval prints its wall seconds, report its table), after logging
    is set up and the sizes checked; ``needs_trackvla``: an eval with no ``--trackvla`` run is refused."""
    if needs_trackvla and "eval" in args.modes and not args.trackvla:
        raise SystemExit("--trackvla: eval needs at least one NAME=WORKDIR")
    setup_logging()
    sizes = {k: getattr(args, k) for k in ("episodes", "worlds", "frames", "batch") if hasattr(args, k)}
    if any(v < 1 for v in sizes.values()):
        raise SystemExit(f"{'/'.join('--' + k for k in sizes)}: expected >= 1, got {sizes}")
    for mode in args.modes:
        print(evaluate_rows(args)["wall_s"] if mode == "eval" else report(args))
    return 0


def bank_of(args) -> dict:
    """What decides a table's episodes besides its keys: the episode count, the worlds they are dealt to
    (the bank is ``worlds x ceil(episodes / worlds)`` reset keys; policy keys go per world) and the image
    size. A table's JSON records it, so rows measured apart are known to be paired."""
    worlds = min(args.worlds, args.episodes)
    return {"episodes": args.episodes, "worlds": worlds, "image_size": args.image_size}


def held_table(path: Path, want: dict, flag: str) -> dict:
    """The JSON at ``path`` (or {} when there is none), checked to record ``want``'s fields as ``want``
    has them, so that rows kept from it pair with rows measured now; ``flag`` (what asked to keep it)
    names the refusal."""
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    have = {k: old.get(k, "unrecorded") for k in want}
    if have != want:
        held = ", ".join(f"{k} {v}" for k, v in have.items())
        asked = ", ".join(f"{k} {v}" for k, v in want.items())
        raise SystemExit(
            f"{flag}: {path} holds {held}, not {asked}; its rows would not be paired with new "
            f"ones: measure the whole table (leave out {flag}) or match it"
        )
    return old


def partial_table(path: Path, args, flags: list[str]) -> dict:
    """What an ``eval`` that measures part of a table keeps: the card's JSON at ``path``, when one of the
    ``flags`` (e.g. ``["--tasks"]``) was given, checked by `held_table` to hold the same `bank_of`
    ``args``; else {} (a full eval writes the file afresh). Rows measured now replace theirs."""
    given = [f for f in flags if getattr(args, f.lstrip("-").replace("-", "_")) is not None]
    return held_table(path, bank_of(args), "/".join(given)) if given else {}


def write_table(out_dir, name: str, lines: list[str]) -> str:
    """``lines`` joined into the markdown file ``out_dir/name`` (atomically); returns the text."""
    text = "\n".join(lines) + "\n"
    write_text(Path(out_dir) / name, text)
    return text


def free_port() -> int:
    """A TCP port free on the loopback interface now (for a server started next)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
