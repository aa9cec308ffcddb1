import json

import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

from trackvla_jax.nn.loading import (
    CheckpointError,
    KeyMismatchError,
    Rule,
    SafetensorsFolder,
    load_into,
    read_config,
    transpose,
    write_safetensors,
)


class Tiny(nnx.Module):
    def __init__(self, rngs):
        self.proj = nnx.Linear(3, 5, rngs=rngs)
        self.stack = nnx.Param(jnp.zeros((4, 3, 5)))
        self.norm = nnx.Param(jnp.ones((5,)))


RULES = [
    Rule("proj.kernel", "proj.weight", transpose),
    Rule("proj.bias", "proj.bias"),
    Rule("stack", "layers.{i}.w", transpose),
    Rule("norm", "norm.weight", optional=True),
]


def tensors(rng):
    t = {"proj.weight": rng.standard_normal((5, 3)), "proj.bias": rng.standard_normal(5)}
    t.update({f"layers.{i}.w": rng.standard_normal((5, 3)) for i in range(4)})
    return {k: v.astype(np.float32) for k, v in t.items()}


def test_roundtrip_single_file_and_stacking(tmp_path):
    t = tensors(np.random.default_rng(0))
    t["norm.weight"] = np.full(5, 2.0, np.float32)
    write_safetensors(tmp_path / "model.safetensors", t)
    m = load_into(nnx.eval_shape(lambda: Tiny(nnx.Rngs(0))), SafetensorsFolder(tmp_path), RULES)
    np.testing.assert_array_equal(m.norm[...], t["norm.weight"])
    np.testing.assert_array_equal(m.proj.kernel[...], t["proj.weight"].T)
    for i in range(4):
        np.testing.assert_array_equal(m.stack[...][i], t[f"layers.{i}.w"].T)


def test_abstract_module_needs_every_parameter(tmp_path):
    t = tensors(np.random.default_rng(0))
    write_safetensors(tmp_path / "model.safetensors", t)
    # norm's rule is optional, but an abstract module has no initial value to keep
    with pytest.raises(KeyMismatchError, match=r"norm\.weight"):
        load_into(nnx.eval_shape(lambda: Tiny(nnx.Rngs(0))), SafetensorsFolder(tmp_path), RULES)


def test_abstract_module_with_uncovered_parameter_is_an_error(tmp_path):
    t = tensors(np.random.default_rng(0))
    write_safetensors(tmp_path / "model.safetensors", t)
    t["norm.weight"] = np.ones(5, np.float32)
    write_safetensors(tmp_path / "model.safetensors", t)
    rules = [r for r in RULES if r.target != "proj.bias"]
    with pytest.raises(KeyMismatchError, match=r"proj\.bias has no rule") as err:
        load_into(nnx.eval_shape(lambda: Tiny(nnx.Rngs(0))), SafetensorsFolder(tmp_path), rules)
    assert "proj.bias" in err.value.unexpected


def test_sharded_with_index_and_prefix_and_bf16(tmp_path):
    t = tensors(np.random.default_rng(1))
    keys = sorted(t)
    shard_a = {f"vision_model.{k}": t[k].astype(ml_dtypes.bfloat16) for k in keys[:3]}
    shard_b = {f"vision_model.{k}": t[k].astype(ml_dtypes.bfloat16) for k in keys[3:]}
    write_safetensors(tmp_path / "model-00001-of-00002.safetensors", shard_a)
    write_safetensors(tmp_path / "model-00002-of-00002.safetensors", shard_b)
    weight_map = {k: "model-00001-of-00002.safetensors" for k in shard_a}
    weight_map.update({k: "model-00002-of-00002.safetensors" for k in shard_b})
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    reader = SafetensorsFolder(tmp_path, strip_prefixes=("vision_model.",))
    assert reader.keys() == set(t)
    m = load_into(Tiny(nnx.Rngs(0)), reader, RULES, dtype=jnp.bfloat16)
    assert m.proj.kernel[...].dtype == jnp.bfloat16
    np.testing.assert_array_equal(
        np.asarray(m.proj.kernel[...], np.float32),
        t["proj.weight"].T.astype(ml_dtypes.bfloat16).astype(np.float32),
    )
    np.testing.assert_array_equal(m.norm[...], np.ones(5))  # optional, absent: initial value kept


def test_mismatch_lists_every_problem(tmp_path):
    t = tensors(np.random.default_rng(2))
    del t["layers.2.w"]
    t["proj.bias"] = np.zeros(7, np.float32)
    t["extra.thing"] = np.zeros(1, np.float32)
    t["rotary.inv_freq"] = np.zeros(2, np.float32)
    write_safetensors(tmp_path / "model.safetensors", t)
    with pytest.raises(KeyMismatchError) as err:
        load_into(Tiny(nnx.Rngs(0)), SafetensorsFolder(tmp_path), RULES, ignore=[r"inv_freq$"])
    e = err.value
    assert e.missing == ["layers.2.w"]
    assert e.unexpected == ["extra.thing"]
    assert len(e.misshaped) == 1 and "proj.bias" in e.misshaped[0]
    assert "layers.2.w" in str(e) and "extra.thing" in str(e) and "mis-shaped" in str(e)


def test_truncated_and_corrupt_files(tmp_path):
    t = tensors(np.random.default_rng(3))
    write_safetensors(tmp_path / "model.safetensors", t)
    data = (tmp_path / "model.safetensors").read_bytes()
    (tmp_path / "model.safetensors").write_bytes(data[:-7])
    with pytest.raises(CheckpointError, match="truncated"):
        SafetensorsFolder(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(data[:5])
    with pytest.raises(CheckpointError, match="truncated"):
        SafetensorsFolder(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(data[:8] + b"{not json" + data[17:])
    with pytest.raises(CheckpointError, match="corrupt"):
        SafetensorsFolder(tmp_path)


def test_folder_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        SafetensorsFolder(tmp_path / "nope")
    with pytest.raises(CheckpointError, match="neither"):
        SafetensorsFolder(tmp_path)
    (tmp_path / "model.safetensors.index.json").write_text(
        json.dumps({"weight_map": {"a": "gone.safetensors"}})
    )
    with pytest.raises(CheckpointError, match="missing"):
        SafetensorsFolder(tmp_path)
    with pytest.raises(CheckpointError, match=r"config\.json"):
        read_config(tmp_path)


def test_reads_files_written_by_the_safetensors_library(tmp_path):
    st = pytest.importorskip(
        "safetensors.numpy", reason="the safetensors package is the format's reference writer"
    )
    t = tensors(np.random.default_rng(4))
    st.save_file(t, str(tmp_path / "model.safetensors"))
    reader = SafetensorsFolder(tmp_path)
    for k, v in t.items():
        np.testing.assert_array_equal(reader.get(k), v)
    write_safetensors(tmp_path / "ours.safetensors", t)
    back = st.load_file(str(tmp_path / "ours.safetensors"))
    for k, v in t.items():
        np.testing.assert_array_equal(back[k], v)


class Fused(nnx.Module):
    def __init__(self):
        self.qkv = nnx.Param(jnp.zeros((2, 3, 7)))  # 2 layers; q (4 wide) and k (3 wide) side by side


FUSED = [Rule("qkv", ("l.{i}.q", "l.{i}.k"), transpose, concat_axis=-1)]


def test_fused_rule_joins_its_parts_and_names_them_in_errors(tmp_path):
    rng = np.random.default_rng(3)
    widths = {"q": 4, "k": 3}
    t = {f"l.{i}.{n}": rng.standard_normal((w, 3)) for i in range(2) for n, w in widths.items()}
    t = {k: v.astype(np.float32) for k, v in t.items()}
    write_safetensors(tmp_path / "model.safetensors", t)
    m = load_into(nnx.eval_shape(Fused), SafetensorsFolder(tmp_path), FUSED)
    for i in range(2):
        np.testing.assert_array_equal(m.qkv[...][i], np.concatenate([t[f"l.{i}.q"].T, t[f"l.{i}.k"].T], -1))
    # a part of the wrong width: one mis-shaped entry naming both parts of that layer
    bad = dict(t, **{"l.1.k": np.zeros((2, 3), np.float32)})
    write_safetensors(tmp_path / "model.safetensors", bad)
    with pytest.raises(KeyMismatchError) as err:
        load_into(nnx.eval_shape(Fused), SafetensorsFolder(tmp_path), FUSED)
    (entry,) = err.value.misshaped
    assert "l.1.q" in entry and "l.1.k" in entry
    # parts that cannot be joined at all (different inner sizes) are reported, not raised as a crash
    bad = dict(t, **{"l.0.k": np.zeros((3, 2), np.float32)})
    write_safetensors(tmp_path / "model.safetensors", bad)
    with pytest.raises(KeyMismatchError, match="not joinable"):
        load_into(nnx.eval_shape(Fused), SafetensorsFolder(tmp_path), FUSED)
    # one part absent: that key is missing, its sibling is not "unexpected"
    del t["l.0.k"]
    write_safetensors(tmp_path / "model.safetensors", t)
    with pytest.raises(KeyMismatchError) as err:
        load_into(nnx.eval_shape(Fused), SafetensorsFolder(tmp_path), FUSED)
    assert err.value.missing == ["l.0.k"] and err.value.unexpected == []


def test_integer_tensor_for_a_float_weight_is_refused_not_cast(tmp_path):
    t = tensors(np.random.default_rng(4))
    t["proj.bias"] = np.arange(5, dtype=np.int32)
    t["layers.1.w"] = np.ones((5, 3), np.bool_)
    write_safetensors(tmp_path / "model.safetensors", t)
    with pytest.raises(KeyMismatchError) as err:
        load_into(Tiny(nnx.Rngs(0)), SafetensorsFolder(tmp_path), RULES)
    bad = err.value.misshaped
    assert len(bad) == 2, bad
    assert any("proj.bias: dtype int32, expected a floating-point tensor" in m for m in bad)
    assert any("layers.1.w: dtype bool" in m and "for stack" in m for m in bad)
