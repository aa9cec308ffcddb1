"""Qwen2 port: parity with transformers, KV cache, padding, bf16, loading errors, remat, sizes."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from trackvla_jax.nn import GPU_COMPILER_OPTIONS, compiler_options, decoder
from trackvla_jax.nn import qwen2 as q
from trackvla_jax.nn import qwen2_config as qc
from trackvla_jax.nn.loading import CheckpointError, KeyMismatchError, write_safetensors

TINY = qc.Qwen2Config(
    vocab_size=61, hidden_size=24, intermediate_size=40, num_hidden_layers=2,
    num_attention_heads=6, num_key_value_heads=2, head_dim=6, rope_theta=1e4,
)  # fmt: skip

# Published totals (tied heads counted once); test_param_counts_match_transformers re-derives them.
PUBLISHED = {"qwen2-0.5b": 494_032_768, "qwen2-1.5b": 1_543_714_304, "qwen2-7b": 7_615_616_512}

PARITY_ATOL = 1e-4
CACHE_ATOL = 1e-5
# bf16 vs float32 logits, relative to the float32 logits' standard deviation, on the config of
# test_bf16_close_to_float32 (4 layers, D = 64, logit std ~0.8). Measured over seeds: max 0.07-0.08,
# mean 0.010-0.012 (bf16 keeps 8 significant bits, so ~0.4% per rounding, compounded over the layers).
BF16_MAX_REL = 0.15
BF16_MEAN_REL = 0.03


@nnx.jit
def _logits_jit(model, ids, mask):
    return model(ids, mask)


def _logits(model, ids, mask=None):
    """Logits through one jitted function; an explicit all-ones mask keeps the number of compiles down."""
    return _logits_jit(model, ids, jnp.ones(ids.shape, bool) if mask is None else mask)


@nnx.jit
def _hidden(model, ids):
    return model.forward_embeds(model.embed(ids))[0]


@nnx.jit
def _step(model, ids, mask, cache):
    return model.forward(ids, mask, cache=cache)


def random_model(cfg: qc.Qwen2Config, seed: int = 0, scale: float = 0.1) -> q.Qwen2:
    """A model with every parameter random: norm weights 1 + noise, all others (biases too) noise.

    Values come from numpy and fill an abstract module, so no JAX random kernel is compiled (on a busy
    2-core CPU that compile dominates the tiny tests).
    """
    model = nnx.eval_shape(lambda: q.Qwen2(cfg, rngs=nnx.Rngs(0)))
    rng = np.random.default_rng(seed)
    for path, var in nnx.to_flat_state(nnx.state(model)):
        base = 1.0 if str(path[-1]).endswith("norm") else 0.0
        var.set_value(jnp.asarray(base + scale * rng.standard_normal(var.get_value().shape), cfg.param_dtype))
    return model


def ids_for(cfg, shape, seed=0):
    return jnp.asarray(np.random.default_rng(seed).integers(0, cfg.vocab_size, shape), jnp.int32)


# --------------------------------------------------------------------------------------------------
# Parity with transformers


def _hf_modules(reason="parity tests compare against transformers' Qwen2ForCausalLM"):
    torch = pytest.importorskip("torch", reason=reason)
    transformers = pytest.importorskip("transformers", reason=reason)
    return torch, transformers


PARITY_CASES = {
    # 3 heads sharing 1 kv head, head_dim 10 != 24 / 3, untied, theta 1e4
    "gqa3to1-hd10-untied-1e4": dict(
        hidden_size=24, heads=3, kv=1, head_dim=10, tie=False, theta=1e4, layers=2
    ),
    # plain multi-head (GQA ratio 1), 3 heads, head_dim = 24 / 3, tied, theta 1e6
    "mha3-tied-1e6": dict(hidden_size=24, heads=3, kv=3, head_dim=None, tie=True, theta=1e6, layers=2),
    # 6 heads over 2 kv heads, head_dim 4 != 30 / 6, tied, theta 1e6, 3 layers
    "gqa6to2-hd4-tied-1e6": dict(hidden_size=30, heads=6, kv=2, head_dim=4, tie=True, theta=1e6, layers=3),
    # 5 heads, GQA ratio 1, untied, theta 1e4
    "mha5-untied-1e4": dict(hidden_size=20, heads=5, kv=5, head_dim=None, tie=False, theta=1e4, layers=2),
}


def hf_checkpoint(path: Path, case: dict, seed: int = 0, **save_kwargs):
    """Save a random transformers Qwen2 (every parameter perturbed) to ``path``; returns the torch model."""
    torch, transformers = _hf_modules()
    kwargs = dict(
        vocab_size=53, hidden_size=case["hidden_size"], intermediate_size=36,
        num_hidden_layers=case["layers"], num_attention_heads=case["heads"], num_key_value_heads=case["kv"],
        tie_word_embeddings=case["tie"], rms_norm_eps=1e-6,
        rope_parameters={"rope_type": "default", "rope_theta": case["theta"]},
    )  # fmt: skip
    if case["head_dim"] is not None:
        kwargs["head_dim"] = case["head_dim"]
    config = transformers.Qwen2Config(**kwargs)
    config._attn_implementation = "eager"
    torch.manual_seed(seed)
    model = transformers.Qwen2ForCausalLM(config).eval()
    with torch.no_grad():
        for p in model.parameters():  # tied weights appear once
            p.add_(0.1 * torch.randn_like(p))
    model.save_pretrained(path, **save_kwargs)
    return model


def hf_logits(model, ids, mask=None):
    torch, _ = _hf_modules()
    with torch.no_grad():
        if mask is None:
            return model(torch.tensor(np.asarray(ids))).logits.numpy()
        mask = np.asarray(mask, np.int64)
        positions = np.maximum(np.cumsum(mask, axis=1) - 1, 0)
        out = model(
            torch.tensor(np.asarray(ids)),
            attention_mask=torch.tensor(mask),
            position_ids=torch.tensor(positions),
        )
        return out.logits.numpy()


@pytest.mark.parametrize("name", list(PARITY_CASES))
def test_parity_with_transformers(tmp_path, name):
    case = PARITY_CASES[name]
    hf = hf_checkpoint(tmp_path, case)
    model = q.from_pretrained(tmp_path)
    cfg = model.config
    assert cfg.rope_theta == case["theta"] and cfg.tie_word_embeddings == case["tie"]
    assert cfg.head_dim == (case["head_dim"] or case["hidden_size"] // case["heads"])
    assert (model.lm_head is None) == case["tie"]

    # row 0 unpadded, row 1 left-padded by 3 (HF given the same cumulative positions)
    ids = ids_for(cfg, (2, 9), seed=1)
    mask = np.ones((2, 9), bool)
    mask[1, :3] = False
    ref = hf_logits(hf, ids, mask)
    out = np.asarray(_logits(model, ids, jnp.asarray(mask)))
    assert out.shape == ref.shape == (2, 9, cfg.vocab_size)
    assert ref.std() > 0.3  # the comparison is not between near-zero numbers
    assert np.abs(out - ref)[mask].max() <= PARITY_ATOL
    ref_unpadded = hf_logits(hf, ids[:1])
    assert np.abs(out[0] - ref_unpadded[0]).max() <= PARITY_ATOL


def test_sharded_checkpoint_matches_single_file(tmp_path):
    case = PARITY_CASES["gqa3to1-hd10-untied-1e4"]
    hf = hf_checkpoint(tmp_path / "one", case, seed=3)
    hf.save_pretrained(tmp_path / "sharded", max_shard_size="20KB")
    assert (tmp_path / "sharded" / "model.safetensors.index.json").exists()
    assert len(list((tmp_path / "sharded").glob("*.safetensors"))) > 1
    single, sharded = q.from_pretrained(tmp_path / "one"), q.from_pretrained(tmp_path / "sharded")
    ids = ids_for(single.config, (1, 6), seed=2)
    a, b = np.asarray(_logits(single, ids)), np.asarray(_logits(sharded, ids))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - hf_logits(hf, ids)).max() <= PARITY_ATOL


def test_param_counts_match_transformers():
    torch, transformers = _hf_modules(
        "the expected counts are re-derived from transformers on the meta device"
    )
    for name, cfg in qc.CONFIGS.items():
        hf_cfg = transformers.Qwen2Config(**cfg.to_hf_dict())
        with torch.device("meta"):
            hf = transformers.Qwen2ForCausalLM(hf_cfg)
        meta = sum(p.numel() for p in hf.parameters())  # parameters() yields a tied tensor once
        assert meta == PUBLISHED[name] == q.count_params(cfg), name


# --------------------------------------------------------------------------------------------------
# Sizes and configs


def test_param_counts_without_allocation():
    # 7B in float32 is 30 GB: only shapes are evaluated, so this runs in well under a second anywhere
    for name, cfg in qc.CONFIGS.items():
        assert q.count_params(cfg) == PUBLISHED[name], name
    assert qc.CONFIGS["qwen2-7b"].head_dim == 128 and not qc.QWEN2_7B.tie_word_embeddings
    assert qc.QWEN2_0_5B.tie_word_embeddings and qc.QWEN2_1_5B.tie_word_embeddings


def test_config_from_hf_dict_variants():
    base = dict(
        vocab_size=10, hidden_size=8, intermediate_size=16, num_hidden_layers=1, num_attention_heads=2
    )
    assert qc.Qwen2Config.from_hf_dict({**base, "rope_theta": 5e5}).rope_theta == 5e5
    v5 = {**base, "rope_parameters": {"rope_type": "default", "rope_theta": 2e5}}
    assert qc.Qwen2Config.from_hf_dict(v5).rope_theta == 2e5
    per_type = {**base, "rope_parameters": {"full_attention": {"rope_type": "default", "rope_theta": 3e5}}}
    assert qc.Qwen2Config.from_hf_dict(per_type).rope_theta == 3e5
    cfg = qc.Qwen2Config.from_hf_dict({**base, "num_key_value_heads": None, "head_dim": 6}, remat=True)
    assert (cfg.num_key_value_heads, cfg.head_dim, cfg.rope_theta, cfg.remat) == (2, 6, 1e4, True)
    assert qc.Qwen2Config.from_hf_dict(qc.QWEN2_7B.to_hf_dict()) == qc.QWEN2_7B
    for bad, match in [
        ({**base, "rope_scaling": {"type": "yarn", "factor": 4.0}}, "RoPE type 'yarn'"),
        ({**base, "rope_parameters": {"rope_type": "linear", "rope_theta": 1e4}}, "RoPE type 'linear'"),
        ({**base, "use_sliding_window": True}, "use_sliding_window"),
        ({**base, "hidden_act": "gelu"}, "hidden_act"),
        ({k: v for k, v in base.items() if k != "hidden_size"}, "hidden_size"),
    ]:
        with pytest.raises(ValueError, match=match):
            qc.Qwen2Config.from_hf_dict(bad)
    with pytest.raises(ValueError, match="num_key_value_heads"):
        dataclasses.replace(TINY, num_key_value_heads=4)
    with pytest.raises(ValueError, match="head_dim"):
        dataclasses.replace(TINY, head_dim=5)


# --------------------------------------------------------------------------------------------------
# KV cache and padding


def test_incremental_decoding_equals_full_forward():
    model = random_model(TINY, seed=4)
    ids = ids_for(TINY, (2, 12), seed=5)
    full = np.asarray(_logits(model, ids))
    cache = model.init_cache(2, 16)
    ones = jnp.ones((2, 12), bool)
    chunks = [(0, 7), (7, 8), (8, 9), (9, 10), (10, 12)]  # prefill 7, three single steps, then 2 at once
    for a, b in chunks:
        out, cache = _step(model, ids[:, a:b], ones[:, a:b], cache)
        assert np.abs(np.asarray(out) - full[:, a:b]).max() <= CACHE_ATOL, (a, b)
    assert int(cache.length) == 12 and cache.next_pos.tolist() == [12, 12]
    assert bool(cache.valid[:, :12].all()) and not bool(cache.valid[:, 12:].any())


def test_left_padding_matches_unpadded_sequences():
    model = random_model(TINY, seed=6)
    # two prompts (7 and 4 tokens) with three continuation tokens each
    seqs = [np.asarray(ids_for(TINY, (1, 10), seed=7))[0], np.asarray(ids_for(TINY, (1, 7), seed=8))[0]]
    lens = [7, 4]
    alone = [np.asarray(_logits(model, jnp.asarray(seq[None])))[0] for seq in seqs]
    ids = np.zeros((2, 7), np.int32)
    mask = np.zeros((2, 7), bool)
    for r, (seq, n) in enumerate(zip(seqs, lens, strict=True)):
        ids[r, 7 - n :], mask[r, 7 - n :] = seq[:n], True
    batch = np.asarray(_logits(model, jnp.asarray(ids), jnp.asarray(mask)))
    for r, n in enumerate(lens):
        assert np.abs(batch[r, 7 - n :] - alone[r][:n]).max() <= CACHE_ATOL

    # what sits under the mask does not matter
    other = np.where(mask, ids, (ids + 17) % TINY.vocab_size)
    batch2 = np.asarray(_logits(model, jnp.asarray(other), jnp.asarray(mask)))
    assert np.abs(batch2 - batch)[mask].max() <= 1e-6

    # padded prefill into a cache, then three decode steps: the pads stay masked and positions continue
    cache = model.init_cache(2, 16)
    out, cache = _step(model, jnp.asarray(ids), jnp.asarray(mask), cache)
    assert np.abs(np.asarray(out) - batch)[mask].max() <= CACHE_ATOL
    assert cache.next_pos.tolist() == [7, 4] and cache.valid[:, :7].tolist() == mask.tolist()
    steps = []
    for j in range(3):
        nxt = np.stack([seq[n + j] for seq, n in zip(seqs, lens, strict=True)])[:, None]
        out, cache = _step(model, jnp.asarray(nxt), jnp.ones((2, 1), bool), cache)
        steps.append(np.asarray(out)[:, 0])
    for r, n in enumerate(lens):
        assert np.abs(np.stack([s[r] for s in steps]) - alone[r][n:]).max() <= CACHE_ATOL


# --------------------------------------------------------------------------------------------------
# Precision, remat, vocabulary rows


def test_bf16_close_to_float32():
    cfg = qc.Qwen2Config(
        vocab_size=97, hidden_size=64, intermediate_size=128, num_hidden_layers=4,
        num_attention_heads=4, num_key_value_heads=2, rope_theta=1e6,
    )  # fmt: skip
    model = random_model(cfg, seed=10)
    bf_cfg = dataclasses.replace(cfg, dtype=jnp.bfloat16, param_dtype=jnp.bfloat16)
    bf_model = nnx.eval_shape(lambda: q.Qwen2(bf_cfg, rngs=nnx.Rngs(0)))
    nnx.update(bf_model, jax.tree.map(lambda x: x.astype(jnp.bfloat16), nnx.state(model)))
    ids = ids_for(cfg, (2, 16), seed=11)
    ref = np.asarray(_logits(model, ids))
    out = np.asarray(_logits(bf_model, ids))
    assert out.dtype == np.float32 and bf_model.layers.qkv_kernel[...].dtype == jnp.bfloat16
    err = np.abs(out - ref) / ref.std()
    assert ref.std() > 0.5
    assert err.max() <= BF16_MAX_REL and err.mean() <= BF16_MEAN_REL, (err.max(), err.mean())


def test_remat_gives_identical_logits_and_gradients():
    model = random_model(TINY, seed=12)
    graphdef, state = nnx.split(model)
    remat_cfg = dataclasses.replace(TINY, remat=True)
    remat_graphdef = nnx.graphdef(nnx.eval_shape(lambda: q.Qwen2(remat_cfg, rngs=nnx.Rngs(0))))
    ids = ids_for(TINY, (2, 5), seed=13)
    weights = jax.random.normal(jax.random.key(0), (2, 5, TINY.vocab_size))

    def loss(state, gd):
        logits = nnx.merge(gd, state)(ids)
        return jnp.sum(logits * weights), logits

    grad_fn = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)
    ((_, logits0), g0), ((_, logits1), g1) = (grad_fn(state, gd) for gd in (graphdef, remat_graphdef))
    # the rematerialised program is fused differently, so equality is up to float32 rounding, not bit
    # for bit (seen: logits 4e-7 apart, embedding-gradient entries of 0.08 apart by 2.5e-6)
    np.testing.assert_allclose(np.asarray(logits0), np.asarray(logits1), rtol=0, atol=2e-6)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * np.abs(a).max())


def test_unrolled_layer_scan_gives_the_same_logits_and_cache():
    model = random_model(TINY, seed=17)
    _, state = nnx.split(model)
    ids = ids_for(TINY, (2, 6), seed=18)
    outs = []
    for unroll in (1, True):
        cfg = dataclasses.replace(TINY, scan_unroll=unroll)
        m = nnx.merge(nnx.graphdef(nnx.eval_shape(lambda cfg=cfg: q.Qwen2(cfg, rngs=nnx.Rngs(0)))), state)
        h, cache = m.forward_embeds(m.embed(ids), cache=q.init_cache(cfg, 2, 8))
        outs.append((np.asarray(m.logits(h)), np.asarray(cache.k), np.asarray(cache.v)))
    for a, b in zip(*outs, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-6)
    with pytest.raises(ValueError, match="scan_unroll"):
        dataclasses.replace(TINY, scan_unroll=0)


@pytest.mark.parametrize("tied", [True, False])
def test_logit_rows_and_resize_vocab(tied):
    cfg = dataclasses.replace(TINY, tie_word_embeddings=tied)
    model = random_model(cfg, seed=14)
    ids = ids_for(cfg, (1, 5), seed=15)
    hidden = _hidden(model, ids)
    full = np.asarray(model.logits(hidden))
    np.testing.assert_allclose(
        np.asarray(model.logits(hidden, rows=slice(50, 61))), full[..., 50:], atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(model.logits(hidden, rows=jnp.array([3, 0]))), full[..., [3, 0]], atol=1e-6
    )
    assert model.lm_head_weight().shape == (61, 24)

    grown = model.resize_vocab(66, jax.random.key(1))
    assert grown.config.vocab_size == 66 and model.config.vocab_size == 61
    assert grown.embed_tokens[...].shape == (66, 24) and model.embed_tokens[...].shape == (61, 24)
    assert (grown.lm_head is None) == tied
    np.testing.assert_array_equal(
        np.asarray(grown.embed_tokens[...][:61]), np.asarray(model.embed_tokens[...])
    )
    # the layers are the same, so the hidden states are too: only the head grew
    new = np.asarray(grown.logits(hidden))
    np.testing.assert_allclose(new[..., :61], full, atol=1e-6)
    assert np.abs(new[..., 61:]).max() > 0
    np.testing.assert_array_equal(
        np.asarray(grown.layers.qkv_kernel[...]), np.asarray(model.layers.qkv_kernel[...])
    )
    if not tied:  # the added head rows are drawn independently of the added embedding rows
        assert not np.allclose(grown.lm_head[...][61:], grown.embed_tokens[...][61:])
    shrunk = grown.resize_vocab(61, jax.random.key(2))
    np.testing.assert_array_equal(np.asarray(shrunk.embed_tokens[...]), np.asarray(model.embed_tokens[...]))


# --------------------------------------------------------------------------------------------------
# Loading errors and input checks


def _saved(tmp_path, cfg=TINY, seed=16) -> tuple[q.Qwen2, Path]:
    model = random_model(cfg, seed=seed)
    q.save_pretrained(model, tmp_path)
    return model, tmp_path


def test_save_load_round_trip(tmp_path):
    model, path = _saved(tmp_path)
    loaded = q.from_pretrained(path)
    ids = ids_for(TINY, (1, 4))
    np.testing.assert_array_equal(np.asarray(_logits(model, ids)), np.asarray(_logits(loaded, ids)))
    assert json.loads((path / "config.json").read_text())["head_dim"] == 6
    bf = q.from_pretrained(path, jnp.bfloat16, attn_impl="cudnn")
    assert bf.embed_tokens[...].dtype == jnp.bfloat16 and bf.config.dtype == jnp.bfloat16
    assert bf.config.attn_impl == "cudnn" and loaded.config.attn_impl == "xla"


def test_key_mismatch_lists_every_problem(tmp_path):
    model, path = _saved(tmp_path)
    tensors = q.hf_state_dict(model)
    del tensors["model.layers.1.mlp.up_proj.weight"], tensors["lm_head.weight"]
    tensors["model.layers.0.self_attn.o_proj.bias"] = np.zeros(24, np.float32)
    tensors["model.norm.weight"] = np.ones(25, np.float32)
    tensors["model.rotary_emb.inv_freq"] = np.ones(3, np.float32)  # an ignored buffer
    write_safetensors(path / "model.safetensors", tensors)
    with pytest.raises(KeyMismatchError) as err:
        q.from_pretrained(path)
    e = err.value
    assert e.missing == ["lm_head.weight", "model.layers.1.mlp.up_proj.weight"]
    assert e.unexpected == ["model.layers.0.self_attn.o_proj.bias"]
    assert len(e.misshaped) == 1 and e.misshaped[0].startswith("model.norm.weight")
    assert "2 missing" in str(e) and "1 unexpected" in str(e) and "1 mis-shaped" in str(e)


def test_tied_checkpoint_may_carry_lm_head(tmp_path):
    cfg = dataclasses.replace(TINY, tie_word_embeddings=True)
    model, path = _saved(tmp_path, cfg)
    tensors = q.hf_state_dict(model)
    assert "lm_head.weight" not in tensors
    tensors["lm_head.weight"] = tensors["model.embed_tokens.weight"]
    write_safetensors(path / "model.safetensors", tensors)
    loaded = q.from_pretrained(path)
    ids = ids_for(cfg, (1, 3))
    np.testing.assert_array_equal(np.asarray(_logits(model, ids)), np.asarray(_logits(loaded, ids)))


def test_truncated_or_absent_checkpoint(tmp_path):
    _, path = _saved(tmp_path)
    file = path / "model.safetensors"
    file.write_bytes(file.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated"):
        q.from_pretrained(path)
    with pytest.raises(CheckpointError, match=r"config\.json"):
        q.from_pretrained(tmp_path / "nowhere")


def test_bad_inputs_name_the_argument():
    model = random_model(TINY)
    ids = ids_for(TINY, (2, 3))
    with pytest.raises(ValueError, match="input_ids"):
        model(ids[0])
    with pytest.raises(ValueError, match="input_ids"):
        model(ids.astype(jnp.float32))
    with pytest.raises(ValueError, match="input_ids"):
        model(ids + TINY.vocab_size)
    with pytest.raises(ValueError, match="inputs_embeds"):
        model.forward_embeds(jnp.zeros((3, 24)))
    with pytest.raises(ValueError, match="inputs_embeds"):
        model.forward_embeds(jnp.zeros((1, 3, 23)))
    with pytest.raises(ValueError, match="attention_mask"):
        model(ids, jnp.ones((2, 4)))
    with pytest.raises(ValueError, match="positions"):
        model(ids, None, jnp.zeros((3,), jnp.int32))
    with pytest.raises(ValueError, match="cache"):
        model.forward(ids, cache=model.init_cache(3, 8))
    with pytest.raises(ValueError, match="cache"):
        model.forward(ids, cache=model.init_cache(2, 2))
    with pytest.raises(ValueError, match="hidden"):
        model.logits(jnp.zeros((2, 5)))


def test_attention_impl_choice():
    with pytest.raises(ValueError, match="attn_impl"):
        dataclasses.replace(TINY, attn_impl="flash")
    # one query keeps the einsum path whatever the choice (cuDNN's kernel is for T > 1; none on a CPU)
    rng = np.random.default_rng(0)
    qy = jnp.asarray(rng.normal(size=(2, 1, 6, 8)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(2, 5, 2, 8)), jnp.float32) for _ in range(2))
    allowed = jnp.asarray(rng.random((2, 1, 5)) < 0.7).at[:, :, 0].set(True)
    np.testing.assert_array_equal(
        np.asarray(decoder.attention(qy, k, v, allowed, "cudnn")),
        np.asarray(decoder.attention(qy, k, v, allowed)),
    )


def test_gpu_compiler_options_are_valid_and_change_nothing_numerically():
    assert compiler_options("gpu") == GPU_COMPILER_OPTIONS and compiler_options("cpu") == {}
    assert compiler_options("cuda") is not GPU_COMPILER_OPTIONS  # a copy: callers may edit it
    with pytest.raises(ValueError, match="backend"):
        compiler_options(3)
    # the GPU options are real XLA options (an unknown name is refused at compile time on any backend)
    # and leave this backend's result unchanged
    model = random_model(TINY, seed=21)
    graphdef, state = nnx.split(model)
    ids = ids_for(TINY, (2, 5), seed=22)
    fn = lambda s, x: nnx.merge(graphdef, s)(x)
    ref = jax.jit(fn)(state, ids)
    tuned = jax.jit(fn, compiler_options=compiler_options("gpu"))(state, ids)
    np.testing.assert_allclose(np.asarray(tuned), np.asarray(ref), rtol=0, atol=1e-6)
    with pytest.raises(Exception, match="xla_gpu_no_such_option"):
        jax.jit(fn, compiler_options={"xla_gpu_no_such_option": True})(state, ids)


# --------------------------------------------------------------------------------------------------
# Benchmark script


def test_bench_runs_with_tiny_config():
    file = Path(__file__).resolve().parents[2] / "experiments" / "_bench_qwen2.py"
    spec = importlib.util.spec_from_file_location("_bench_qwen2", file)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = bench.bench_qwen2(
        bench.TINY, 8, jnp.float32, cache_len=16, repeats=2, compiler_options=compiler_options("gpu")
    )
    assert out["params"] == q.count_params(bench.TINY)
    assert out["compiler_options"] == GPU_COMPILER_OPTIONS
    for key in ("prefill_s", "decode_s", "prefill_tflops", "decode_weight_gbps", "prefill_compile_s"):
        assert out[key] > 0, key


def test_layers_run_as_one_scan():
    cfg = dataclasses.replace(TINY, num_hidden_layers=5)
    graphdef, state = nnx.split(nnx.eval_shape(lambda: q.Qwen2(cfg, rngs=nnx.Rngs(0))))
    ids = jax.ShapeDtypeStruct((1, 4), jnp.int32)
    cache = jax.eval_shape(lambda: q.init_cache(cfg, 1, 8))
    for fn, args in (
        (lambda s, x: nnx.merge(graphdef, s)(x), (state, ids)),
        (lambda s, x, c: nnx.merge(graphdef, s).forward(x, cache=c)[0], (state, ids, cache)),
    ):
        jaxpr = jax.make_jaxpr(fn)(*args)
        scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
        assert len(scans) == 1 and scans[0].params["length"] == 5
