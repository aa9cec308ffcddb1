"""Run by tests/test_sharding.py in a fresh process with 8 host devices (XLA_FLAGS set before jax loads).

Checks: (1) one sharded train step on a 2 x 4 (data x fsdp) mesh equals the single-device step;
(2) a checkpoint written from a 2 x 4 mesh restores onto an 8 x 1 mesh with the new shardings and the same
values; (3) worlds of a simulator batch shard over all devices; (4) on the 2 x 4 mesh each device works
on its share of the batch: the compiled step's temporaries shrink with the per-device batch (a
partitioner that follows the sharded kernels gathers the batch over fsdp and keeps them larger).
Prints OK lines; any failure raises.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent / "train"))

from synthetic import write_synthetic

from trackvla_jax import sharding
from trackvla_jax.configs import get_config
from trackvla_jax.train import step as step_lib
from trackvla_jax.train.checkpoint import Checkpointer
from trackvla_jax.train.loop import batch_for_step
from trackvla_jax.train.step import init_train_state, make_train_step


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def main() -> None:
    assert jax.device_count() == 8, jax.devices()
    cfg = get_config("tiny", ("model.history=2", "train.batch_size=8", "train.qa_batch_size=8"))
    tmp = Path(tempfile.mkdtemp())
    ds = write_synthetic(tmp / "data", episodes=3, frames=10, views=1, size=64)
    batch = batch_for_step(cfg, ds, 0)

    ref_state, ref_metrics = make_train_step(cfg)(init_train_state(cfg), batch)
    ref = leaves(ref_state.params)
    stepped = {}
    for data, fsdp in ((2, 4),):  # both axes in use: batch over data x fsdp, parameters over fsdp
        mesh = sharding.make_mesh(data=data, fsdp=fsdp)
        state = step_lib.init_sharded_train_state(cfg, mesh)  # created in place, already sharded
        spec = state.params["llm"]["embed_tokens"].get_value().sharding.spec
        assert "fsdp" in str(spec), spec
        step = step_lib.sharded_train_step(cfg, mesh, state)
        new, metrics = step(state, batch)
        for k in ref_metrics:
            np.testing.assert_allclose(
                float(metrics[k]), float(ref_metrics[k]), rtol=2e-5, atol=1e-6, err_msg=k
            )
        for a, b in zip(ref, leaves(new.params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-6)
        print(f"OK sharded step {data}x{fsdp} == single device (loss {float(metrics['loss/total']):.6f})")
        stepped[data, fsdp] = new
        # (4) lowered again for the shapes and shardings it ran with: the compiled programs are reused
        temps = [
            step_lib.make_train_step(cfg).lower(ref_state, batch),
            step.lower(new, batch),
        ]
        temps = [lowered.compile().memory_analysis().temp_size_in_bytes for lowered in temps]

    # the sharded initialisation is the same state as the single-device one (up to float32 rounding of the
    # partitioned matmul that builds the reasoning rows)
    for a, b in zip(
        leaves(init_train_state(cfg)), leaves(step_lib.init_sharded_train_state(cfg, mesh)), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    print("OK sharded init == single-device init")

    # checkpoint written on a 2 x 4 mesh (the state stepped there above), restored onto 8 x 1
    state = stepped[2, 4]
    saved = leaves(state)
    with Checkpointer(tmp / "ckpt", save_every=1) as ck:
        ck.save(1, state)
    mesh81 = sharding.make_mesh(data=8, fsdp=1)
    target_sh = sharding.train_state_shardings(state, mesh81)
    target = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state, target_sh)
    with Checkpointer(tmp / "ckpt", save_every=1) as ck:
        restored, _ = ck.restore(1, target=target)
    for a, b in zip(saved, leaves(restored), strict=True):
        np.testing.assert_array_equal(a, b)
    got = restored.params["llm"]["embed_tokens"].get_value().sharding
    assert got.mesh.shape == {"data": 8, "fsdp": 1}, got
    print("OK checkpoint 2x4 -> 8x1")

    # evaluation worlds over all devices
    worlds = {"obs": np.zeros((16, 1, 8, 8, 3), np.uint8), "t": np.zeros((16,), np.int32)}
    placed = sharding.shard_tree(worlds, sharding.worlds_sharding(mesh81, worlds))
    assert len(placed["obs"].sharding.device_set) == 8
    try:
        sharding.worlds_sharding(mesh81, {"t": np.zeros((12,))})
    except ValueError as e:
        assert "multiple of 8" in str(e)
    else:
        raise AssertionError("12 worlds on 8 devices should be refused")
    print("OK worlds sharding")

    # (4) the batch stays split inside the step: temporaries per device on 2 x 4 vs one device (measured
    # 0.15; 0.34 when the partitioner gathered the batch over fsdp)
    ratio = temps[1] / temps[0]
    assert ratio < 0.25, f"temporaries per device 2x4 / 1 = {ratio:.2f} ({temps})"
    print(f"OK batch split inside the step: temporaries 2x4 / 1 = {ratio:.2f}")


if __name__ == "__main__":
    main()
