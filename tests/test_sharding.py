"""Sharded training on 8 host devices (a subprocess: the device count is fixed when jax starts)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from trackvla_jax import sharding


@pytest.mark.slow
def test_sharded_step_and_cross_mesh_checkpoint():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    script = Path(__file__).parent / "sharded_check.py"
    root = str(Path(__file__).parents[1])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    for line in (
        "OK sharded step 2x4",
        "OK sharded init == single-device init",
        "OK checkpoint 2x4 -> 8x1",
        "OK worlds sharding",
        "OK batch split inside the step",
    ):
        assert line in r.stdout


def test_logical_axes_and_mesh_errors():
    assert sharding.logical_axes("llm/layers/qkv_kernel", 3) == ("layers", "embed", "heads")
    assert sharding.logical_axes("llm/embed_tokens", 2) == ("vocab", "embed")
    assert sharding.logical_axes("dinov2/layers/attn/o/kernel", 3) == ("layers", "mlp", "embed")
    assert sharding.logical_axes("llm/norm", 1) == (None,)
    # an fp8 kernel's scale takes its kernel's layer and output axes
    for kernel in ("qkv", "o", "gate_up", "down"):
        k_axes = sharding.logical_axes(f"llm/layers/{kernel}_kernel", 3)
        assert sharding.logical_axes(f"llm/layers/{kernel}_scale", 2) == (k_axes[0], k_axes[2])
    with pytest.raises(ValueError, match="mesh"):
        sharding.make_mesh(data=3, fsdp=1)
    with pytest.raises(ValueError, match="at most one -1"):
        sharding.make_mesh(data=-1, fsdp=-1)
