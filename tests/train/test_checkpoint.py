"""Checkpointer and parameter exports: exact round trips, cadence, retention, crash leftovers, errors."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from trackvla_jax.train.checkpoint import Checkpointer
from trackvla_jax.train.export import export_params, load_export_meta, load_params


def make_params(seed: int = 0) -> dict:
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    return {
        "encoder": {
            "w": jax.random.normal(k1, (3, 4), jnp.float32),
            "b": jax.random.normal(k2, (4,), jnp.float32).astype(jnp.bfloat16),
        },
        "table": jax.random.randint(k3, (5,), 0, 100, jnp.int32),
    }


def make_state(seed: int = 0) -> dict:
    """A training state with an adamw state that has seen one update (non-zero moments)."""
    params = make_params(seed)
    float_params = {"encoder": params["encoder"]}
    opt = optax.adamw(1e-3)
    opt_state = opt.init(float_params)
    grads = jax.tree.map(jnp.ones_like, float_params)
    _, opt_state = opt.update(grads, opt_state, float_params)
    return {
        "params": params,
        "opt_state": opt_state,
        "step": jnp.asarray(7, jnp.int32),
        "rng": jax.random.key_data(jax.random.key(seed + 1)),
    }


def assert_identical(restored, expected) -> None:
    """Same pytree structure, and every leaf with the same type, dtype, shape and bytes."""
    assert jax.tree.structure(restored) == jax.tree.structure(expected)
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(expected), strict=True):
        assert type(got) is type(want) or (isinstance(got, jax.Array) and isinstance(want, jax.Array))
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.asarray(got).tobytes() == np.asarray(want).tobytes()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """One checkpoint at step 3 with meta, shared by the read-only tests."""
    directory = tmp_path_factory.mktemp("ckpt")
    state = make_state()
    meta = {"config": {"lr": 1e-3, "layers": [2, 2], "name": "tiny"}, "cursor": {"epoch": 1, "index": 40}}
    with Checkpointer(directory, save_every=1) as ckpt:
        ckpt.save(3, state, meta)
    return directory, state, meta


def test_round_trip_concrete_target_is_exact(saved):
    directory, state, meta = saved
    with Checkpointer(directory, save_every=1) as ckpt:
        assert ckpt.latest_step() == 3
        restored, restored_meta = ckpt.restore(target=state)
    assert_identical(restored, state)
    assert isinstance(restored["opt_state"][0], optax.ScaleByAdamState)
    assert restored["params"]["encoder"]["b"].dtype == jnp.bfloat16
    assert restored["rng"].dtype == jnp.uint32
    assert restored_meta == meta
    key = jax.random.wrap_key_data(restored["rng"])
    np.testing.assert_array_equal(jax.random.key_data(key), jax.random.key_data(jax.random.key(1)))


def test_restore_onto_abstract_target_from_eval_shape(saved):
    directory, state, _ = saved
    abstract = jax.eval_shape(make_state)
    with Checkpointer(directory, save_every=1) as ckpt:
        restored, _ = ckpt.restore(3, target=abstract)
    assert_identical(restored, state)
    device = jax.local_devices()[0]
    for leaf in jax.tree.leaves(restored):
        assert isinstance(leaf, jax.Array) and leaf.sharding == jax.sharding.SingleDeviceSharding(device)


def test_restore_casts_to_the_target_dtype(saved):
    directory, state, _ = saved
    target = jax.eval_shape(make_state)
    target["params"]["encoder"]["w"] = jax.ShapeDtypeStruct((3, 4), jnp.bfloat16)
    with Checkpointer(directory, save_every=1) as ckpt:
        restored, _ = ckpt.restore(target=target)
    w = restored["params"]["encoder"]["w"]
    assert w.dtype == jnp.bfloat16
    np.testing.assert_array_equal(w, state["params"]["encoder"]["w"].astype(jnp.bfloat16))


def test_restore_without_target_returns_the_stored_tree(saved):
    directory, state, _ = saved
    with Checkpointer(directory, save_every=1) as ckpt:
        restored, _ = ckpt.restore()
    np.testing.assert_array_equal(restored["params"]["table"], state["params"]["table"])
    adam = restored["opt_state"][0]  # named tuples come back as dicts
    np.testing.assert_array_equal(adam["mu"]["encoder"]["w"], state["opt_state"][0].mu["encoder"]["w"])
    assert int(restored["step"]) == 7


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (
            lambda t: t["params"]["encoder"].update(w=jnp.zeros((4, 4))),
            r"leaf at \['params'\]\['encoder'\]\['w'\] has shape \(4, 4\) in the target but \(3, 4\)",
        ),
        (lambda t: t["params"].update(extra=jnp.zeros(2)), r"target has a leaf at \['params'\]\['extra'\]"),
        (
            lambda t: t["params"].pop("table"),
            r"holds a leaf at \['params'\]\['table'\] that the target lacks",
        ),
    ],
    ids=["shape", "extra-key", "missing-key"],
)
def test_restore_mismatch_names_the_key(saved, edit, pattern):
    directory, _, _ = saved
    target = make_state()
    edit(target)
    with Checkpointer(directory, save_every=1) as ckpt, pytest.raises(ValueError, match=pattern):
        ckpt.restore(target=target)


def test_maybe_save_cadence_and_max_to_keep(tmp_path):
    state = {"x": jnp.arange(3, dtype=jnp.float32)}
    with Checkpointer(tmp_path, save_every=3, max_to_keep=2) as ckpt:
        written = [step for step in range(11) if ckpt.maybe_save(step, state, {"step": step})]
        assert written == [0, 3, 6, 9]
        assert ckpt.all_steps() == [6, 9]
        assert ckpt.maybe_save(10, state, force=True)
        assert ckpt.all_steps() == [9, 10] and ckpt.latest_step() == 10
        assert not ckpt.maybe_save(9, state)  # already saved: left alone
        assert not ckpt.maybe_save(10, state, force=True)
        assert ckpt.restore(9)[1] == {"step": 9}
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.isdigit()) == ["10", "9"]


def test_latest_step_ignores_partial_and_temporary_steps(tmp_path):
    state = {"x": jnp.arange(4, dtype=jnp.int32)}
    with Checkpointer(tmp_path, save_every=1) as ckpt:
        ckpt.save(2, state, {"ok": True})
    # What a crash leaves behind: orbax's temporary directory of an unfinished save, and a step-named
    # directory that lacks items (a copy cut short).
    tmp_dir = tmp_path / "5.orbax-checkpoint-tmp-1234567"
    (tmp_dir / "state").mkdir(parents=True)
    (tmp_dir / "state" / "partial").write_bytes(b"\0" * 10)
    (tmp_path / "7" / "state").mkdir(parents=True)
    with pytest.warns(RuntimeWarning, match="incomplete checkpoint directory"):
        ckpt = Checkpointer(tmp_path, save_every=1)
        assert ckpt.latest_step() == 2
    with ckpt:
        assert ckpt.all_steps() == [2]
        restored, meta = ckpt.restore(target=state)
        assert_identical(restored, state)
        assert meta == {"ok": True}
        with pytest.warns(RuntimeWarning, match="replacing the incomplete"):
            ckpt.save(7, {"x": jnp.arange(4, dtype=jnp.int32) + 1})
        assert ckpt.latest_step() == 7
        np.testing.assert_array_equal(ckpt.restore(target=state)[0]["x"], np.arange(4) + 1)
    assert not tmp_dir.exists()  # leftovers of unfinished saves are cleaned when the directory is opened


def test_nnx_state_and_optax_state_round_trip(tmp_path):
    def build():
        model = nnx.Linear(3, 2, rngs=nnx.Rngs(0))
        params = nnx.state(model, nnx.Param)
        return {"model": nnx.state(model), "opt_state": optax.adamw(1e-2).init(params)}

    state = build()
    with Checkpointer(tmp_path, save_every=1) as ckpt:
        ckpt.save(1, state)
        restored, meta = ckpt.restore(target=jax.eval_shape(build))
    assert meta == {}
    assert isinstance(restored["model"], nnx.State)
    assert_identical(restored, state)
    model = nnx.eval_shape(lambda: nnx.Linear(3, 2, rngs=nnx.Rngs(1)))
    nnx.update(model, restored["model"])
    np.testing.assert_array_equal(model.kernel[...], state["model"]["kernel"][...])


def test_meta_round_trip_and_json_rules(tmp_path):
    meta = {"config": {"lr": 3e-4, "sizes": (8, 16), "use_x": True, "note": None}, "cursor": 123}
    with Checkpointer(tmp_path, save_every=1) as ckpt:
        ckpt.save(0, {"x": np.ones(2, np.float32)}, meta)
        _, restored = ckpt.restore()
        assert restored == {
            "config": {"lr": 3e-4, "sizes": [8, 16], "use_x": True, "note": None},
            "cursor": 123,
        }
        with pytest.raises(TypeError, match="meta: expected a dict of JSON-serialisable values"):
            ckpt.save(1, {"x": np.ones(2)}, {"bad": object()})
        with pytest.raises(TypeError, match="meta: expected a dict"):
            ckpt.save(1, {"x": np.ones(2)}, ["not", "a", "dict"])


def test_asynchronous_save(tmp_path):
    state = make_state(3)
    with Checkpointer(tmp_path, save_every=1, asynchronous=True) as ckpt:
        ckpt.save(4, state)
        ckpt.wait()
        assert ckpt.latest_step() == 4
        assert_identical(ckpt.restore(target=state)[0], state)


def test_checkpointer_errors(tmp_path):
    with pytest.raises(ValueError, match="save_every: expected an int >= 1, got 0"):
        Checkpointer(tmp_path, save_every=0)
    with pytest.raises(TypeError, match="save_every"):
        Checkpointer(tmp_path, save_every=2.0)
    with pytest.raises(ValueError, match="max_to_keep"):
        Checkpointer(tmp_path, save_every=1, max_to_keep=0)
    with pytest.raises(TypeError, match="directory"):
        Checkpointer(None, save_every=1)
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="directory"):
        Checkpointer(tmp_path / "file", save_every=1)

    ckpt = Checkpointer(tmp_path / "run", save_every=1)
    with pytest.raises(FileNotFoundError, match="no complete checkpoint in"):
        ckpt.restore()
    assert ckpt.latest_step() is None
    state = {"x": jnp.ones(2)}
    with pytest.raises(ValueError, match="step: expected a non-negative int"):
        ckpt.save(-1, state)
    with pytest.raises(TypeError, match="step"):
        ckpt.save(True, state)
    with pytest.raises(ValueError, match="state: expected a pytree with at least one array leaf"):
        ckpt.save(0, {"nothing": None})
    with pytest.raises(TypeError, match=r"state: the leaf at \['name'\] is a str"):
        ckpt.save(0, {"name": "text"})
    ckpt.save(jnp.int32(1), state)  # a 0-d integer array works as a step
    with pytest.raises(FileExistsError, match="step 1 already exists"):
        ckpt.save(1, state)
    with pytest.raises(FileNotFoundError, match=r"no complete checkpoint for step 5 .*\[1\]"):
        ckpt.restore(5)
    ckpt.close()
    ckpt.close()
    with pytest.raises(RuntimeError, match="closed"):
        ckpt.save(2, state)


def test_export_and_load_params(tmp_path):
    params = make_params(5)
    path = tmp_path / "export" / "params"
    assert export_params(path, params, {"model": "tiny", "step": 100}) == path.resolve()
    loaded = load_params(path)  # no target: the stored tree as arrays
    assert jax.tree.structure(loaded) == jax.tree.structure(params)
    assert_identical(load_params(path, target=params), params)
    assert_identical(load_params(os.fspath(path), target=jax.eval_shape(lambda: params)), params)
    assert load_export_meta(path) == {"model": "tiny", "step": 100}

    with pytest.raises(FileExistsError, match="overwrite=True"):
        export_params(path, params)
    newer = make_params(6)
    export_params(path, newer, {"step": 200}, overwrite=True)
    assert_identical(load_params(path, target=newer), newer)
    assert load_export_meta(path) == {"step": 200}
    assert sorted(p.name for p in path.parent.iterdir()) == ["params"]  # no staging leftovers

    bad = {**params, "table": jnp.zeros((6,), jnp.int32)}
    with pytest.raises(ValueError, match=r"\['table'\] has shape \(6,\) in the target but \(5,\)"):
        load_params(path, target=bad)
    with pytest.raises(FileNotFoundError, match="no parameter export"):
        load_params(tmp_path / "missing")
    (tmp_path / "half" / "params").mkdir(parents=True)
    with pytest.raises(ValueError, match="not a complete parameter export"):
        load_params(tmp_path / "half")
    with pytest.raises(ValueError, match="params: expected a pytree with at least one array leaf"):
        export_params(tmp_path / "empty", {})


def test_shipped_checkpoint_is_the_named_config_and_loads():
    """checkpoints/scratch64: params only, <= 25 MB, trained with today's `scratch64` config, finite."""
    import dataclasses
    from pathlib import Path

    from trackvla_jax.configs import CONFIGS, from_json
    from trackvla_jax.model import cast_floating, count_params
    from trackvla_jax.train.export import load_export_meta
    from trackvla_jax.train.loop import load_policy_params

    path = Path(__file__).resolve().parents[2] / "checkpoints" / "scratch64"
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    assert size <= 25 * 2**20, f"{size / 2**20:.1f} MB"
    cfg = from_json(load_export_meta(path)["config"])
    # run 3 was trained before the zero-shot partition, on every appearance: the one field it differs in
    named = CONFIGS["scratch64"]
    named = dataclasses.replace(named, data=dataclasses.replace(named.data, appearances="all"))
    assert cfg == named, "the shipped checkpoint was trained with another scratch64 config"
    masters = load_policy_params(path, cfg, masters=True)
    leaves = jax.tree.leaves(masters)
    assert sum(x.size for x in leaves) == count_params(cfg.model)["total"]
    assert all(x.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    # for inference: cast once to the compute dtype (bfloat16 here), the values policy_step would cast to
    params = load_policy_params(path, cfg)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(params))
    for a, b in zip(
        jax.tree.leaves(cast_floating(masters, jnp.bfloat16)), jax.tree.leaves(params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _damage(step_dir, kind: str) -> None:
    """What a crash, a full disk or bad storage does to a checkpoint's files."""
    data = max((p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"),
               key=lambda p: p.stat().st_size)  # fmt: skip
    if kind == "metadata deleted":
        (step_dir / "state" / "manifest.ocdbt").unlink()  # the array store's root
    elif kind == "data truncated":
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    else:  # bytes flipped in the middle of the largest data file
        raw = bytearray(data.read_bytes())
        mid = len(raw) // 2
        raw[mid : mid + 16] = bytes(b ^ 0xFF for b in raw[mid : mid + 16])
        data.write_bytes(bytes(raw))


@pytest.mark.parametrize("kind", ["metadata deleted", "data truncated", "bytes flipped"])
def test_restore_falls_back_past_a_damaged_newest_checkpoint(tmp_path, kind):
    """The newest readable checkpoint is restored, with a warning naming the damaged one, which is set aside
    (kept, renamed) so the resumed run writes that step again."""
    older, newer = {"x": jnp.arange(600.0)}, {"x": jnp.arange(600.0) * 2 + 1}
    with Checkpointer(tmp_path, save_every=1) as ckpt:
        ckpt.save(1, older, {"step": 1})
        ckpt.save(2, newer, {"step": 2})
    _damage(tmp_path / "2", kind)
    with Checkpointer(tmp_path, save_every=1) as ckpt:
        with pytest.warns(RuntimeWarning, match=r"checkpoint .*2 is unreadable"):
            state, meta = ckpt.restore(target=older)
        assert_identical(state, older)
        assert meta == {"step": 1}
        assert ckpt.all_steps() == [1] and (tmp_path / "2.unreadable").is_dir()
        ckpt.save(2, newer, {"step": 2})
        assert_identical(ckpt.restore(target=older)[0], newer)
        with pytest.raises(ValueError, match="target"):  # a target that does not fit is no damage
            ckpt.restore(target={"y": jnp.zeros(3)})
