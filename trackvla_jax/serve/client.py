"""A light client for the policy server: numpy, msgpack and websockets only (no JAX).

client = PolicyClient("robot-server.local", 8000, api_key=None)
out = client.infer({"images": views_uint8_NHW3, "instruction": "follow the man in the red shirt"})
out["waypoints"]  # float32 [M, 3]: (x, y, theta) in the robot frame
client.reset()    # the next request starts a new episode (fresh memory on the server)
"""

from __future__ import annotations

import time
import urllib.request

from websockets.sync.client import connect

from trackvla_jax.serve import wire

__all__ = ["PolicyClient", "ServerError", "wait_healthy"]


class ServerError(RuntimeError):
    """The server answered a request with an error text instead of a result."""


class PolicyClient:
    """One connection to a policy server (one robot: the server keeps one memory per connection)."""

    def __init__(
        self, host: str = "127.0.0.1", port: int | None = 8000, api_key: str | None = None, timeout=30.0
    ):
        uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        self.uri = uri if port is None else f"{uri}:{port}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._timeout = timeout
        self._ws = connect(
            self.uri, additional_headers=headers, compression=None, max_size=None, open_timeout=timeout
        )
        self.metadata: dict = wire.unpackb(self._ws.recv(timeout))
        self._new_episode = True

    def infer(self, obs: dict) -> dict:
        """``obs`` {"images": uint8 [N, H, W, 3], "instruction": str} -> the server's response dict.

        Raises `ServerError` with the server's message when it refuses the request.
        """
        obs = dict(obs)
        if self._new_episode:
            obs.setdefault("episode_start", True)
        self._ws.send(wire.packb(obs))
        reply = self._ws.recv(self._timeout)
        if isinstance(reply, str):
            raise ServerError(reply)
        self._new_episode = False
        return wire.unpackb(reply)

    def reset(self) -> None:
        """Start a new episode with the next request (the server forgets this robot's memory)."""
        self._new_episode = True

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_healthy(host: str, port: int, timeout: float = 300.0, process=None) -> None:
    """Wait until ``GET /healthz`` on ``host:port`` answers 200 (a server still compiling does not yet);
    RuntimeError when ``timeout`` seconds pass or ``process`` (the server's `subprocess.Popen`) exits
    first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"server exited with {process.returncode} before it served")
        try:
            with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"server on {host}:{port} not healthy after {timeout:.0f} s")
