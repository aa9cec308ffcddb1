"""``trackvla-jax serve`` as a process: it serves, answers /healthz, and exits 0 on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from trackvla_jax.serve.client import PolicyClient, wait_healthy

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_process_serves_and_stops_gracefully_on_sigterm():
    # the same model, bucket and slots as conftest's server, so the compile can come from the session's cache
    port = _free_port()
    cmd = [sys.executable, "-m", "trackvla_jax.cli", "serve", "--config", "tiny", "--set", "model.history=3"]
    cmd += ["--port", str(port), "--batch-sizes", "16", "--max-clients", "20"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    failure = None
    try:
        wait_healthy("127.0.0.1", port, timeout=240, process=proc)
        with PolicyClient("127.0.0.1", port) as c:
            images = np.zeros((1, 64, 64, 3), np.uint8)
            assert c.infer({"images": images, "instruction": "follow the man"})["step"] == 1
    except RuntimeError as e:  # it exited or never came up: say so with its log
        failure = e
    finally:
        proc.send_signal(signal.SIGTERM)
        log = proc.communicate(timeout=60)[0].decode(errors="replace")
    assert failure is None, f"{failure}\n{log[-3000:]}"
    assert proc.returncode == 0, log[-3000:]
    assert "RANDOM weights" in log and "connected" in log and "latency p50" in log and "shutting down" in log
