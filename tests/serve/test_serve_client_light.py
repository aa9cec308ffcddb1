"""The client imports and works without JAX: a fresh interpreter where importing jax (or flax) fails."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("jax", "jaxlib", "flax", "orbax"):
                raise ImportError(f"blocked: {name}")
            return None

    sys.meta_path.insert(0, Block())
    import numpy as np
    from trackvla_jax.serve import client, wire
    from trackvla_jax.serve.client import PolicyClient, ServerError

    back = wire.unpackb(wire.packb({"w": np.ones((2, 3), np.float32), "n": 3}))
    assert back["w"].shape == (2, 3) and back["n"] == 3
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax", "orbax"))
    assert not loaded, loaded
    try:  # the blocker itself works
        import jax  # noqa: F401
    except ImportError as e:
        assert "blocked" in str(e)
    else:
        raise AssertionError("jax imported despite the blocker")
    try:  # nothing listens on port 1: the client must fail with a connection error, not an import error
        PolicyClient("127.0.0.1", 1, timeout=2)
    except OSError:
        pass
    print("ok", sorted(m for m in sys.modules if m.startswith("trackvla_jax")))
    """
)


def test_client_imports_without_jax():
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, cwd=ROOT,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("ok")
    assert "trackvla_jax.serve.engine" not in run.stdout and "trackvla_jax.policy" not in run.stdout
