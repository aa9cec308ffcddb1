"""openpi's own client, from PyPI, drives our server unchanged (in a virtual environment of its own).

``openpi-client==0.1.2`` pins numpy<2, so it cannot share this project's environment: the check builds
``.venv-openpi/`` (or ``--venv``), starts ``trackvla-jax serve --config tiny`` (random weights) on a free
loopback port, runs a probe with that venv's Python and `WebsocketClientPolicy`, then stops the server
with SIGTERM and expects a clean exit.

    python experiments/openpi_client_check.py            # builds the venv when missing
    python -m pytest tests/serve -k openpi               # the test runs the probe where the venv exists
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.serve.client import wait_healthy

ROOT = Path(__file__).resolve().parents[1]
VENV = Path(os.environ.get("TRACKVLA_OPENPI_VENV", ROOT / ".venv-openpi"))
# 0.1.2 imports typing_extensions without declaring it
PACKAGES = ("openpi-client==0.1.2", "typing_extensions")

PROBE = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from openpi_client import websocket_client_policy as wcp

    host, port, key = sys.argv[1], int(sys.argv[2]), sys.argv[3] or None
    views, size = int(sys.argv[4]), int(sys.argv[5])
    policy = wcp.WebsocketClientPolicy(host, port, api_key=key)
    meta = policy.get_server_metadata()
    assert (meta["num_views"], meta["image_size"]) == (views, size), meta
    rng = np.random.default_rng(0)
    steps = []
    for t in range(3):
        obs = {"images": rng.integers(0, 256, (views, size, size, 3), dtype=np.uint8),
               "instruction": "follow the man in the red shirt", "episode_start": np.bool_(t == 0)}
        out = policy.infer(obs)
        w = out["waypoints"]
        assert isinstance(w, np.ndarray) and w.dtype == np.float32 and w.shape == (meta["num_waypoints"], 3)
        assert isinstance(out["token"], int) and isinstance(out["valid"], bool)
        assert isinstance(out["confidence"], float) and out["server_timing"]["infer_ms"] > 0
        steps.append(out["step"])
    assert steps == [1, 2, 3], steps
    out = policy.infer({"images": obs["images"], "instruction": "follow him", "episode_start": True})
    assert out["step"] == 1
    try:
        policy.infer({"images": obs["images"][..., :1], "instruction": "x"})
    except RuntimeError as e:
        error = str(e)
    else:
        raise AssertionError("a bad request did not raise")
    assert "images" in error, error
    assert policy.infer({"images": obs["images"], "instruction": "follow him"})["step"] == 2
    print(json.dumps({"metadata": meta, "steps": steps, "error": error.splitlines()[-1],
                      "numpy": np.__version__}))
    """
)


def venv_python(venv: Path = VENV) -> Path:
    return venv / "bin" / "python"


def build_venv(venv: Path = VENV) -> Path:
    """Create ``venv`` with openpi-client installed (from the configured package index)."""
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv_python(venv)), "-m", "pip", "install", "-q", *PACKAGES], check=True)
    return venv_python(venv)


def run_probe(python: Path, port: int, api_key: str = "", views: int = 1, size: int = 64) -> dict:
    """Run the openpi probe against a server on 127.0.0.1:``port``; its summary, or RuntimeError."""
    run = subprocess.run(
        [str(python), "-c", PROBE, "127.0.0.1", str(port), api_key, str(views), str(size)],
        capture_output=True, text=True, timeout=120, env={"PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    if run.returncode != 0:
        raise RuntimeError(f"openpi probe failed (exit {run.returncode}):\n{run.stderr[-3000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def check(python: Path, config: str = "tiny") -> dict:
    """Start ``trackvla-jax serve`` (random weights) with an API key, probe it, SIGTERM it; the summary."""
    port, key = common.free_port(), "openpi-check"
    cmd = [sys.executable, "-m", "trackvla_jax.cli", "serve", "--config", config, "--port", str(port)]
    cmd += ["--api-key", key, "--batch-sizes", "1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    server = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_healthy("127.0.0.1", port, process=server)
        summary = run_probe(python, port, key)
        m = summary["metadata"]
        if m["config"] != config:
            raise RuntimeError(f"metadata: expected config {config!r}, got {m['config']!r}")
    finally:
        server.send_signal(signal.SIGTERM)
        log = server.communicate(timeout=60)[0].decode(errors="replace")
    if server.returncode != 0:
        raise RuntimeError(f"server: expected exit 0 on SIGTERM, got {server.returncode}:\n{log[-3000:]}")
    if "shutting down" not in log:
        raise RuntimeError(f"server: no graceful shutdown in its log:\n{log[-3000:]}")
    return summary | {"server_exit": server.returncode}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--venv", type=Path, default=VENV, help="the openpi-client venv (default .venv-openpi)")
    ap.add_argument("--config", default="tiny", help="named config served with random weights")
    ap.add_argument("--no-build", action="store_true", help="fail instead of building a missing venv")
    args = ap.parse_args(argv)
    python = venv_python(args.venv)
    if not python.exists():
        if args.no_build:
            print(f"no venv at {args.venv} (run without --no-build to create it)", file=sys.stderr)
            return 2
        print(f"building {args.venv} with {' '.join(PACKAGES)} ...", flush=True)
        build_venv(args.venv)
    print(json.dumps(check(python, args.config), indent=1))
    print("openpi-client drives the server: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
