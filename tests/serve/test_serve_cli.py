"""``trackvla-jax serve`` as a process: it serves, answers /healthz, and exits 0 on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

from trackvla_jax.serve.client import PolicyClient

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
    try:
        deadline = time.monotonic() + 240
        while True:
            assert proc.poll() is None, proc.communicate()[0].decode()
            assert time.monotonic() < deadline, "server did not come up"
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                    assert r.status == 200
                    break
            except OSError:
                time.sleep(0.3)
        with PolicyClient("127.0.0.1", port) as c:
            images = np.zeros((1, 64, 64, 3), np.uint8)
            assert c.infer({"images": images, "instruction": "follow the man"})["step"] == 1
    finally:
        proc.send_signal(signal.SIGTERM)
        log = proc.communicate(timeout=60)[0].decode(errors="replace")
    assert proc.returncode == 0, log[-3000:]
    assert "RANDOM weights" in log and "connected" in log and "latency p50" in log and "shutting down" in log
