"""Pretrained towers and LLM from local Hugging Face folders into TrackVLA parameters."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from trackvla_jax import backbones
from trackvla_jax import model as model_lib
from trackvla_jax.configs import get_config
from trackvla_jax.nn import dinov2, qwen2, siglip

torch = pytest.importorskip("torch", reason="the parity extra (torch, transformers) writes the checkpoints")
transformers = pytest.importorskip("transformers")


def _perturb(model, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=g))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("hf")
    m = get_config("tiny").model
    s, d, q = m.siglip, m.dinov2, m.llm
    torch.manual_seed(0)
    sig = transformers.SiglipVisionModel(
        transformers.SiglipVisionConfig(
            hidden_size=s.hidden_size,
            intermediate_size=s.intermediate_size,
            num_hidden_layers=s.num_hidden_layers,
            num_attention_heads=s.num_attention_heads,
            image_size=s.image_size,
            patch_size=s.patch_size,
        )
    )  # fmt: skip  (with its pooling head: the loader drops it)
    dino = transformers.Dinov2Model(
        transformers.Dinov2Config(
            hidden_size=d.hidden_size,
            num_hidden_layers=d.num_hidden_layers,
            num_attention_heads=d.num_attention_heads,
            mlp_ratio=d.mlp_ratio,
            image_size=d.image_size,
            patch_size=d.patch_size,
        )
    )  # fmt: skip  (with a mask token: dropped too)
    llm = transformers.Qwen2ForCausalLM(transformers.Qwen2Config(
        vocab_size=q.vocab_size, hidden_size=q.hidden_size, intermediate_size=q.intermediate_size,
        num_hidden_layers=q.num_hidden_layers, num_attention_heads=q.num_attention_heads,
        num_key_value_heads=q.num_key_value_heads, tie_word_embeddings=False,
    ))  # fmt: skip
    for i, mod in enumerate((sig, dino, llm)):
        _perturb(mod, i)
    out = {}
    for name, mod in (("siglip", sig), ("dinov2", dino), ("llm", llm)):
        mod.save_pretrained(root / name)
        out[name] = root / name
    return out


def test_load_backbones_puts_the_checkpoints_in(folders):
    cfg = get_config("tiny").model
    fresh = model_lib.init_params(cfg, 0)
    params = backbones.load_backbones(fresh, cfg, **folders, key=jax.random.key(1))
    model = nnx.merge(model_lib.graphdef(cfg), params)
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 64, 64, 3)), jnp.float32)
    np.testing.assert_allclose(model.siglip(x), siglip.from_pretrained(folders["siglip"])(x), atol=1e-5)
    np.testing.assert_allclose(model.dinov2(x), dinov2.from_pretrained(folders["dinov2"])(x), atol=1e-5)
    ref = qwen2.from_pretrained(folders["llm"])
    ids = jnp.asarray([[3, 9, 27, 5, 60]])
    got = model.llm(ids)[..., : cfg.text_vocab]
    np.testing.assert_allclose(got, ref(ids), atol=1e-5)
    # the appended rows exist and carry the sector structure; other parts keep their fresh values
    assert model.llm.embed_tokens.get_value().shape == (cfg.llm_vocab, cfg.llm.hidden_size)
    np.testing.assert_array_equal(params["projector"]["fc1"]["kernel"].get_value(),
                                  fresh["projector"]["fc1"]["kernel"].get_value())  # fmt: skip


def test_load_backbones_size_mismatch(folders):
    cfg = get_config("tiny").model
    wrong = dataclasses.replace(cfg, llm=dataclasses.replace(cfg.llm, vocab_size=cfg.llm.vocab_size + 1))
    with pytest.raises(ValueError, match="llm: the checkpoint's vocabulary"):
        backbones.load_backbones(model_lib.init_params(wrong, 0), wrong, llm=folders["llm"])
    bigger = dataclasses.replace(cfg, siglip=dataclasses.replace(cfg.siglip, intermediate_size=256))
    with pytest.raises(ValueError, match="siglip: checkpoint does not fit"):
        backbones.load_backbones(model_lib.init_params(bigger, 0), bigger, siglip=folders["siglip"])
