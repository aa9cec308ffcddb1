"""Policy-server latency and throughput over loopback, beside the bare in-process `policy_step`.

Starts ``trackvla-jax serve`` in a subprocess (every batch bucket compiled before it listens), then for
each number of concurrent clients (threads of this process, one `PolicyClient` each, sending as fast as
answers come) times every request from send to answer. Beside it, in this process, the jitted, vmapped
`policy.policy_step` alone at the batch the server pads those clients to; the difference of the medians is
what the websocket, msgpack, queueing and the carry table cost.

    python experiments/bench_serve.py --out results [--config tiny] [--checkpoint DIR] [--requests 100]

Writes ``serve_<device>.json`` into ``--out`` and rebuilds ``serve.md`` there from every ``serve_*.json``
(``--summary-only``: that alone).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import cli
from trackvla_jax import model as model_lib
from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import get_config
from trackvla_jax.serve.client import PolicyClient, wait_healthy
from trackvla_jax.serve.engine import DEFAULT_BUCKETS, pick_bucket

ROOT = Path(__file__).resolve().parents[1]
INSTRUCTION = "follow the man in the red shirt"


def bare_step(cfg, params, batch: int):
    """A timer of the jitted vmapped `policy_step` on ``batch`` robots (compiled now): median ms when
    called, outputs left on the device."""
    step = jax.jit(jax.vmap(policy_lib.policy_step, in_axes=(None, 0, 0, 0)))
    carry = jax.vmap(lambda _: policy_lib.init_carry(cfg))(jnp.arange(batch))
    obs = jnp.zeros((batch, cfg.num_views, cfg.image_size, cfg.image_size, 3), jnp.uint8)
    ids = jnp.ones((batch, cfg.instruction_len), jnp.int32)
    carry, _ = jax.block_until_ready(step(params, carry, obs, ids))  # a carry one step in, as a served one
    return lambda iters=50: 1e3 * common.median_time(step, params, carry, obs, ids, iters=iters)


def drive(port: int, clients: int, requests: int, cfg, warmup: int = 3) -> dict:
    """``clients`` concurrent robots, ``requests`` timed steps each (after ``warmup``): latency and rate."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (8, cfg.num_views, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
    barrier = threading.Barrier(clients + 1)
    lat: list[list[float]] = [[] for _ in range(clients)]
    infer: list[list[float]] = [[] for _ in range(clients)]
    errors: list[BaseException] = []

    def robot(i: int) -> None:
        try:
            with PolicyClient("127.0.0.1", port) as c:
                for k in range(warmup):
                    c.infer({"images": frames[k % 8], "instruction": INSTRUCTION})
                barrier.wait(120)
                for k in range(requests):
                    t = time.perf_counter()
                    out = c.infer({"images": frames[k % 8], "instruction": INSTRUCTION})
                    lat[i].append(1e3 * (time.perf_counter() - t))
                    infer[i].append(out["server_timing"]["infer_ms"])
        except BaseException as e:
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(clients)]
    for th in threads:
        th.start()
    barrier.wait(300)
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"a client failed: {errors[0]!r}")
    all_lat, all_infer = sorted(x for ls in lat for x in ls), [x for ls in infer for x in ls]
    return {
        "clients": clients,
        "requests": len(all_lat),
        "p50_ms": float(np.percentile(all_lat, 50)),
        "p99_ms": float(np.percentile(all_lat, 99)),
        "mean_ms": statistics.fmean(all_lat),
        "throughput_rps": len(all_lat) / wall,
        "server_infer_p50_ms": float(np.percentile(all_infer, 50)),
    }


def start_server(args, port: int, log_path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "trackvla_jax.cli", "serve", "--port", str(port)]
    cmd += ["--checkpoint", args.checkpoint] if args.checkpoint else ["--config", args.config]
    cmd += ["--batch-sizes", ",".join(map(str, args.batch_sizes))]
    log = open(log_path, "w")  # the server writes to it until it is stopped
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny", help="named config served with random weights (default tiny)")
    ap.add_argument("--checkpoint", default=None, help="serve this checkpoint instead (its own config)")
    ap.add_argument("--clients", default="1,4,16", help="concurrent clients per row (default 1,4,16)")
    ap.add_argument("--requests", type=int, default=100, help="timed requests per client (default 100)")
    ap.add_argument("--out", type=Path, default=Path("results"), help="where serve_<device>.json goes")
    ap.add_argument("--summary-only", action="store_true", help="only rebuild serve.md from serve_*.json")
    args = ap.parse_args(argv)
    if args.summary_only:
        print(write_summary(args.out).read_text())
        return 0
    clients = [int(c) for c in args.clients.split(",")]
    args.batch_sizes = DEFAULT_BUCKETS
    if args.checkpoint:  # the config the checkpoint was trained with, as `serve --checkpoint` reads it
        cfg, params = cli._checkpoint(argparse.Namespace(checkpoint=args.checkpoint, config=None, set=[]))
    else:
        cfg = get_config(args.config)
        params = model_lib.init_params(cfg.model, 0)
    kind, tag = common.device_kind()
    print(f"bare policy_step on {kind} ...", flush=True)
    bare = {
        b: bare_step(cfg.model, params, b) for b in sorted({pick_bucket(DEFAULT_BUCKETS, c) for c in clients})
    }
    port, log_path = common.free_port(), Path(f"/tmp/bench_serve_{os.getpid()}.log")
    t0 = time.perf_counter()
    server = start_server(args, port, log_path)
    try:
        wait_healthy("127.0.0.1", port, timeout=600, process=server)
        startup_s = time.perf_counter() - t0
        rows = []
        for c in clients:
            b = pick_bucket(DEFAULT_BUCKETS, c)
            bare_ms = bare[b]()  # timed just before the row, the server idle, to share the row's load
            row = drive(port, c, args.requests, cfg.model) | {"bucket": b, "bare_step_ms": bare_ms}
            row["overhead_p50_ms"] = row["p50_ms"] - bare_ms
            row["over_server_infer_p50_ms"] = row["p50_ms"] - row["server_infer_p50_ms"]
            rows.append(row)
            print(json.dumps(row), flush=True)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(60)
    result = {
        "device": kind, "platform": jax.devices()[0].platform, "jax": jax.__version__, "config": cfg.name,
        "checkpoint": args.checkpoint, "cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0],
        "server_startup_s": startup_s, "batch_buckets": list(DEFAULT_BUCKETS),
        "requests_per_client": args.requests, "rows": rows,
        "command": " ".join(["python experiments/bench_serve.py", *(sys.argv[1:] if argv is None else argv)]),
    }  # fmt: skip
    common.write_json(args.out / f"serve_{tag}.json", result)
    print(write_summary(args.out).read_text())
    return 0


def write_summary(out: Path) -> Path:
    """``serve.md``: one table per ``serve_*.json`` in ``out`` (CPU first)."""
    runs = [json.loads(p.read_text()) for p in sorted(out.glob("serve_*.json"))]
    runs.sort(key=lambda r: r["platform"] != "cpu")
    lines = [
        "# Policy server: latency and throughput over loopback",
        "",
        "Each row: N concurrent clients (threads, one websocket each, sending the next request as soon as "
        "the answer comes) against `trackvla-jax serve` in another process on the same machine. Latency is "
        "send to answer at the client. `bare step` is the jitted, vmapped `policy_step` alone in-process at "
        "the batch bucket the server pads N requests to, timed just before the row; `p50 - bare` is what "
        "serving adds (websocket, msgpack, queueing behind the batch in flight, the carry table's gather "
        "and scatter, copying out). `server infer` is the batch's step as the server times it (the "
        "response's `server_timing`, measured in the same run as the latency), so `p50 - server infer` is "
        "the same cost less sensitive to the load of other jobs. With N > 1 a request may wait for the "
        "batch in flight and run in a smaller one, so the bucket is the largest, not the only, batch.",
    ]
    for r in runs:
        head = "| clients | bucket | p50 ms | p99 ms | throughput req/s | bare step ms | p50 - bare ms "
        weights = f"checkpoint {r['checkpoint']}" if r["checkpoint"] else "random weights"
        lines += [
            "",
            f"## {r['device']} (`{r['config']}`, {weights})",
            "",
            f"JAX {r['jax']}, {r['cpu_count']} CPU cores, 1-minute load average {r['load_avg_1m']:.1f} at "
            "the end (other jobs shared the machine); server start-up with buckets "
            f"{r['batch_buckets']} compiled: {r['server_startup_s']:.0f} s; "
            f"{r['requests_per_client']} timed requests per client.",
            "",
            "```bash",
            r["command"],
            "```",
            "",
            head + "| server infer p50 ms | p50 - server infer ms |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for row in r["rows"]:
            lines.append(
                f"| {row['clients']} | {row['bucket']} | {row['p50_ms']:.1f} | {row['p99_ms']:.1f} | "
                f"{row['throughput_rps']:.1f} | {row['bare_step_ms']:.1f} | {row['overhead_p50_ms']:.1f} | "
                f"{row['server_infer_p50_ms']:.1f} | {row['over_server_infer_p50_ms']:.1f} |"
            )
    path = out / "serve.md"
    path.write_text("\n".join(lines) + "\n")
    return path


if __name__ == "__main__":
    sys.exit(main())
