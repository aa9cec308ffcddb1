"""SigLIP and DINOv2 ports: parity with transformers, loading variants and errors, remat, bf16, sizes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from trackvla_jax.nn import dinov2, siglip
from trackvla_jax.nn.loading import CheckpointError, KeyMismatchError, write_safetensors

torch = pytest.importorskip("torch", reason="parity references are transformers' torch models")
transformers = pytest.importorskip("transformers", reason="parity references are transformers' models")
safetensors_numpy = pytest.importorskip("safetensors.numpy", reason="reading saved checkpoints back")

PARITY_ATOL = 1e-4
# bf16 weights and activations vs float32, as a fraction of the float32 output's standard deviation.
# Measured on the tiny configs below (1-3 layers, post-LayerNorm outputs of std ~1): 0.021-0.042.
BF16_REL_TOL = 0.08

# --------------------------------------------------------------------------------------------------------
# Tiny configs (HF keyword arguments) and the image sizes each is run at
# --------------------------------------------------------------------------------------------------------

SIGLIP_CASES = {
    # odd head count (3 heads of 10), with the pooling head; native 4x4 grid, non-square, upsampled
    "head-3heads": (
        dict(hidden_size=30, intermediate_size=37, num_hidden_layers=2, num_attention_heads=3, patch_size=4,
             image_size=16, vision_use_head=True),
        [(16, 16), (12, 20), (24, 24)],
    ),
    # no head, 5 heads, 3-pixel patches; mixed up/down resize and a pure downsample
    "nohead-5heads": (
        dict(hidden_size=40, intermediate_size=24, num_hidden_layers=3, num_attention_heads=5, patch_size=3,
             image_size=15, vision_use_head=False),
        [(21, 9), (9, 9)],
    ),
    # native size not a multiple of the patch (like 384 / 14): the remainder is dropped, no interpolation
    "remainder": (
        dict(hidden_size=16, intermediate_size=20, num_hidden_layers=1, num_attention_heads=2, patch_size=4,
             image_size=18, vision_use_head=True),
        [(18, 18)],
    ),
}  # fmt: skip

DINO_CASES = {
    # plain Dinov2Model: GELU MLP, mask token, layer scale 0.5, odd heads; non-square, downsample (the
    # native size runs in test_dinov2_mask_token_parity)
    "mlp": (
        "Dinov2Model",
        dict(hidden_size=24, num_hidden_layers=2, num_attention_heads=3, patch_size=4, image_size=16,
             layerscale_value=0.5),
        [(20, 12), (8, 8)],
    ),
    # registers + SwiGLU (antialiased position resize in HF): native, upsample, downsample
    "registers-swiglu": (
        "Dinov2WithRegistersModel",
        dict(hidden_size=40, num_hidden_layers=2, num_attention_heads=5, patch_size=4, image_size=12,
             num_register_tokens=3, use_swiglu_ffn=True),
        [(12, 12), (28, 16), (8, 8)],
    ),
    # SwiGLU without registers, no qkv bias, no mask token, mlp_ratio 3
    "swiglu-nobias": (
        "Dinov2Model",
        dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, patch_size=4, image_size=16,
             use_swiglu_ffn=True, qkv_bias=False, use_mask_token=False, mlp_ratio=3),
        [(12, 20)],
    ),
    # registers with the GELU MLP, a single register
    "registers-mlp": (
        "Dinov2WithRegistersModel",
        dict(hidden_size=18, num_hidden_layers=1, num_attention_heads=3, patch_size=3, image_size=9,
             num_register_tokens=1),
        [(15, 6)],
    ),
}  # fmt: skip


def _perturb(model, seed: int) -> None:
    """Move every parameter (norms, biases, layer scales, tokens, position embeddings) off its init."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=g))


def _images(shape, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def _nchw(x: np.ndarray):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def _siglip_hf(kwargs, seed=0):
    cfg = transformers.SiglipVisionConfig(**kwargs, attn_implementation="eager")
    torch.manual_seed(seed)
    model = transformers.SiglipVisionModel(cfg).eval()
    _perturb(model, seed)
    return model


def _dino_hf(arch, kwargs, seed=0):
    config_cls = {"Dinov2Model": transformers.Dinov2Config,
                  "Dinov2WithRegistersModel": transformers.Dinov2WithRegistersConfig}[arch]  # fmt: skip
    torch.manual_seed(seed)
    model = getattr(transformers, arch)(config_cls(**kwargs, attn_implementation="eager")).eval()
    _perturb(model, seed)
    return model


@nnx.jit
def _siglip_fwd(model, images):
    return model.encode(images)


@nnx.jit
def _dino_fwd(model, images):
    return model(images)


def _flat(module) -> dict[str, np.ndarray]:
    return {".".join(map(str, k)): np.asarray(v.get_value()) for k, v in nnx.to_flat_state(nnx.state(module))}


def _assert_same_params(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


@pytest.fixture(scope="module")
def siglip_saved(tmp_path_factory):
    """Each SigLIP case saved with save_pretrained: {name: (hf_model, folder)}."""
    out = {}
    for i, (name, (kwargs, _)) in enumerate(SIGLIP_CASES.items()):
        model = _siglip_hf(kwargs, seed=i)
        folder = tmp_path_factory.mktemp(f"siglip-{name}")
        model.save_pretrained(folder)
        out[name] = (model, folder)
    return out


@pytest.fixture(scope="module")
def dino_saved(tmp_path_factory):
    out = {}
    for i, (name, (arch, kwargs, _)) in enumerate(DINO_CASES.items()):
        model = _dino_hf(arch, kwargs, seed=10 + i)
        folder = tmp_path_factory.mktemp(f"dino-{name}")
        model.save_pretrained(folder)
        out[name] = (model, folder)
    return out


# --------------------------------------------------------------------------------------------------------
# Parity
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SIGLIP_CASES))
def test_siglip_parity(name, siglip_saved):
    kwargs, sizes = SIGLIP_CASES[name]
    hf, folder = siglip_saved[name]
    ours = siglip.from_pretrained(folder)
    native = kwargs["image_size"]
    for k, (h, w) in enumerate(sizes):
        x = _images((2, h, w, 3), seed=k)
        with torch.no_grad():
            ref = hf(pixel_values=_nchw(x), interpolate_pos_encoding=(h, w) != (native, native))
        got = _siglip_fwd(ours, jnp.asarray(x))
        assert got.last_hidden_state.shape == tuple(ref.last_hidden_state.shape)
        err = np.abs(np.asarray(got.last_hidden_state) - ref.last_hidden_state.numpy()).max()
        assert err <= PARITY_ATOL, f"{name} {h}x{w}: last_hidden_state max abs diff {err:.2e}"
        if kwargs["vision_use_head"]:
            perr = np.abs(np.asarray(got.pooler_output) - ref.pooler_output.numpy()).max()
            assert perr <= PARITY_ATOL, f"{name} {h}x{w}: pooler_output max abs diff {perr:.2e}"
        else:
            assert got.pooler_output is None


@pytest.mark.parametrize("name", list(DINO_CASES))
def test_dinov2_parity(name, dino_saved):
    arch, kwargs, sizes = DINO_CASES[name]
    hf, folder = dino_saved[name]
    ours = dinov2.from_pretrained(folder)
    assert ours.cfg.interpolate_antialias == (arch == "Dinov2WithRegistersModel")
    for k, (h, w) in enumerate(sizes):
        x = _images((2, h, w, 3), seed=k)
        with torch.no_grad():
            ref = hf(pixel_values=_nchw(x)).last_hidden_state.numpy()
        got = np.asarray(_dino_fwd(ours, jnp.asarray(x)))
        n_reg = kwargs.get("num_register_tokens", 0) if arch != "Dinov2Model" else 0
        p = kwargs["patch_size"]
        assert got.shape == ref.shape == (2, 1 + n_reg + (h // p) * (w // p), kwargs["hidden_size"])
        err = np.abs(got - ref).max()
        assert err <= PARITY_ATOL, f"{name} {h}x{w}: max abs diff {err:.2e}"


def test_dinov2_mask_token_parity(dino_saved):
    hf, folder = dino_saved["mlp"]
    ours = dinov2.from_pretrained(folder)
    x = _images((2, 16, 16, 3), seed=5)
    masked = np.random.default_rng(5).random((2, 16)) < 0.4
    with torch.no_grad():
        ref = hf(pixel_values=_nchw(x), bool_masked_pos=torch.from_numpy(masked)).last_hidden_state.numpy()
    got = np.asarray(nnx.jit(lambda m, a, b: m(a, b))(ours, jnp.asarray(x), jnp.asarray(masked)))
    assert np.abs(got - ref).max() <= PARITY_ATOL
    with pytest.raises(ValueError, match="masked"):
        ours(jnp.asarray(x), jnp.asarray(masked[:, :8]))


# --------------------------------------------------------------------------------------------------------
# Checkpoint layouts
# --------------------------------------------------------------------------------------------------------


def _copy_with_tensors(src: Path, dst: Path, tensors: dict, config: dict | None = None) -> Path:
    dst.mkdir()
    (dst / "config.json").write_text(
        json.dumps(config if config is not None else json.loads((src / "config.json").read_text()))
    )
    write_safetensors(dst / "model.safetensors", tensors)
    return dst


def test_siglip_prefix_variants_load_identically(siglip_saved, tmp_path):
    hf, folder = siglip_saved["head-3heads"]
    base = siglip.from_pretrained(folder)
    tensors = safetensors_numpy.load_file(folder / "model.safetensors")
    assert all(k.startswith(("embeddings.", "encoder.", "post_layernorm.", "head.")) for k in tensors)

    prefixed = _copy_with_tensors(
        folder, tmp_path / "prefixed", {f"vision_model.{k}": v for k, v in tensors.items()}
    )
    _assert_same_params(base, siglip.from_pretrained(prefixed))

    # a full SiglipModel (text + vision) holding the same vision weights
    kwargs = SIGLIP_CASES["head-3heads"][0]
    text = dict(
        hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2, vocab_size=40,
        max_position_embeddings=8, bos_token_id=1, eos_token_id=2, pad_token_id=0,
    )  # fmt: skip
    full_cfg = transformers.SiglipConfig(vision_config=kwargs, text_config=text)
    full = transformers.SiglipModel(full_cfg)
    full.vision_model.load_state_dict(hf.state_dict())
    full.save_pretrained(tmp_path / "full")
    assert "vision_config" in json.loads((tmp_path / "full" / "config.json").read_text())
    keys = safetensors_numpy.load_file(tmp_path / "full" / "model.safetensors").keys()
    assert any(k.startswith("text_model.") for k in keys) and "logit_scale" in keys
    _assert_same_params(base, siglip.from_pretrained(tmp_path / "full"))


def test_sharded_checkpoints_load_identically(siglip_saved, dino_saved, tmp_path):
    hf, folder = siglip_saved["head-3heads"]
    hf.save_pretrained(tmp_path / "siglip", max_shard_size="20KB")
    assert (tmp_path / "siglip" / "model.safetensors.index.json").exists()
    assert len(list((tmp_path / "siglip").glob("model-*.safetensors"))) > 1
    _assert_same_params(siglip.from_pretrained(folder), siglip.from_pretrained(tmp_path / "siglip"))

    hf, folder = dino_saved["registers-swiglu"]
    hf.save_pretrained(tmp_path / "dino", max_shard_size="20KB")
    assert (tmp_path / "dino" / "model.safetensors.index.json").exists()
    _assert_same_params(dinov2.from_pretrained(folder), dinov2.from_pretrained(tmp_path / "dino"))


@pytest.mark.parametrize("name", ["registers-swiglu", "mlp"])
def test_dinov2_renamed_keys_load_identically(name, dino_saved, tmp_path):
    """transformers 5's in-memory names (q_proj, gate_proj/up_proj/down_proj) load like the Hub's names."""
    hf, folder = dino_saved[name]
    state = {k: v.detach().numpy() for k, v in hf.state_dict().items()}
    assert "encoder.layer.0.attention.q_proj.weight" in state
    renamed = _copy_with_tensors(folder, tmp_path / "renamed", state)
    _assert_same_params(dinov2.from_pretrained(folder), dinov2.from_pretrained(renamed))


# --------------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("family", ["siglip", "dinov2"])
def test_bad_images(family):
    # abstract modules: the checks run before any parameter is used
    if family == "siglip":
        cfg = siglip.SiglipVisionConfig(**_our_kwargs_siglip("nohead-5heads"))
        model = nnx.eval_shape(lambda: siglip.SiglipVision(cfg, rngs=nnx.Rngs(0)))
    else:
        cfg = dinov2.Dinov2Config(hidden_size=12, num_hidden_layers=1, num_attention_heads=3, patch_size=4,
                                  image_size=16)  # fmt: skip
        model = nnx.eval_shape(lambda: dinov2.Dinov2(cfg, rngs=nnx.Rngs(0)))
    p = model.cfg.patch_size
    for bad in [
        jnp.zeros((4 * p, 4 * p, 3)),  # rank 3
        jnp.zeros((1, 4 * p, 4 * p, 4)),  # 4 channels
        jnp.zeros((1, 3, 4 * p, 4 * p)),  # NCHW
        jnp.zeros((1, 4 * p + 1, 4 * p, 3)),  # height not a multiple of the patch
        jnp.zeros((1, 4 * p, 2 * p - 1, 3)),  # width not a multiple of the patch
        jnp.zeros((1, 4 * p, 4 * p, 3), jnp.int32),  # not float
    ]:
        with pytest.raises(ValueError, match="images"):
            model(bad)


def _our_kwargs_siglip(name):
    kwargs = dict(SIGLIP_CASES[name][0])
    kwargs["use_head"] = kwargs.pop("vision_use_head")
    return kwargs


def test_mismatched_keys_are_all_listed(siglip_saved, dino_saved, tmp_path):
    _, folder = siglip_saved["head-3heads"]
    tensors = safetensors_numpy.load_file(folder / "model.safetensors")
    tensors.pop("encoder.layers.1.mlp.fc2.bias")
    tensors.pop("head.probe")
    tensors["encoder.layers.0.extra.weight"] = np.zeros(3, np.float32)
    tensors["post_layernorm.weight"] = np.zeros(7, np.float32)
    with pytest.raises(KeyMismatchError) as e:
        siglip.from_pretrained(_copy_with_tensors(folder, tmp_path / "s", tensors))
    assert e.value.missing == ["encoder.layers.1.mlp.fc2.bias", "head.probe"]
    assert e.value.unexpected == ["encoder.layers.0.extra.weight"]
    assert len(e.value.misshaped) == 1 and "post_layernorm.weight" in e.value.misshaped[0]
    for key in ["encoder.layers.1.mlp.fc2.bias", "head.probe", "encoder.layers.0.extra.weight"]:
        assert key in str(e.value)

    # text keys are only tolerated in a full SiglipModel folder
    tensors = safetensors_numpy.load_file(folder / "model.safetensors")
    tensors["text_model.final_layer_norm.weight"] = np.zeros(4, np.float32)
    with pytest.raises(KeyMismatchError, match=r"text_model\.final_layer_norm\.weight"):
        siglip.from_pretrained(_copy_with_tensors(folder, tmp_path / "t", tensors))

    # DINOv2 checkpoint whose config claims registers it does not have
    _, folder = dino_saved["mlp"]
    config = json.loads((folder / "config.json").read_text())
    config.update(model_type="dinov2_with_registers", num_register_tokens=2)
    tensors = safetensors_numpy.load_file(folder / "model.safetensors")
    with pytest.raises(KeyMismatchError, match=r"embeddings\.register_tokens"):
        dinov2.from_pretrained(_copy_with_tensors(folder, tmp_path / "d", tensors, config))


@pytest.mark.parametrize("family", ["siglip", "dinov2"])
def test_truncated_checkpoint(family, siglip_saved, dino_saved, tmp_path):
    _, folder = siglip_saved["nohead-5heads"] if family == "siglip" else dino_saved["mlp"]
    shutil.copytree(folder, tmp_path / "t")
    file = tmp_path / "t" / "model.safetensors"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    loader = siglip.from_pretrained if family == "siglip" else dinov2.from_pretrained
    with pytest.raises(CheckpointError, match="truncated"):
        loader(tmp_path / "t")
    (tmp_path / "t" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError):
        loader(tmp_path / "t")


# --------------------------------------------------------------------------------------------------------
# remat, scan, bf16
# --------------------------------------------------------------------------------------------------------


def test_remat_matches(dino_saved):
    """Same forward and gradients with the scanned layer body rematerialised (shared by both towers)."""
    folder = dino_saved["registers-swiglu"][1]
    plain, remat = dinov2.from_pretrained(folder), dinov2.from_pretrained(folder, remat=True)
    x = jnp.asarray(_images((1, 12, 12, 3), seed=3))

    def loss(model, images):
        return jnp.sum(jnp.sin(model(images)))

    @nnx.jit  # one compile for both
    def both(a, b, images):
        return nnx.value_and_grad(loss)(a, images), nnx.value_and_grad(loss)(b, images)

    (l0, g0), (l1, g1) = both(plain, remat, x)
    np.testing.assert_allclose(float(l0), float(l1), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5)


def test_layers_run_as_one_scan():
    cfg = dinov2.Dinov2Config(
        hidden_size=12, num_hidden_layers=5, num_attention_heads=3, patch_size=4, image_size=8
    )
    graphdef, state = nnx.split(nnx.eval_shape(lambda: dinov2.Dinov2(cfg, rngs=nnx.Rngs(0))))
    jaxpr = jax.make_jaxpr(lambda s, x: nnx.merge(graphdef, s)(x))(
        state, jax.ShapeDtypeStruct((1, 8, 8, 3), jnp.float32)
    )
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1 and scans[0].params["length"] == 5
    body = lambda scan: {e.primitive.name for e in scan.params["jaxpr"].jaxpr.eqns}
    assert not any(name.startswith(("remat", "checkpoint")) for name in body(scans[0]))

    graphdef, state = nnx.split(nnx.eval_shape(lambda: dinov2.Dinov2(cfg, remat=True, rngs=nnx.Rngs(0))))
    jaxpr = jax.make_jaxpr(lambda s, x: nnx.merge(graphdef, s)(x))(
        state, jax.ShapeDtypeStruct((1, 8, 8, 3), jnp.float32)
    )
    (scan,) = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert any(name.startswith(("remat", "checkpoint")) for name in body(scan))


def test_bf16_close_to_float32(siglip_saved, dino_saved):
    cases = [
        (siglip.from_pretrained, siglip_saved["head-3heads"][1], (2, 12, 20, 3), _siglip_fwd),
        (
            dinov2.from_pretrained,
            dino_saved["registers-swiglu"][1],
            (2, 28, 16, 3),
            lambda m, x: (_dino_fwd(m, x),),
        ),
    ]
    for loader, folder, shape, fn in cases:
        x = jnp.asarray(_images(shape, seed=4))
        full = fn(loader(folder), x)
        half_model = loader(folder, dtype=jnp.bfloat16)
        assert half_model.layers.attn.q.kernel.get_value().dtype == jnp.bfloat16
        half = fn(half_model, x)
        for a, b in zip(full, half, strict=True):
            if a is None:
                continue
            assert b.dtype == jnp.bfloat16
            a, b = np.asarray(a), np.asarray(b, np.float32)
            rel = np.abs(a - b).max() / a.std()
            assert rel <= BF16_REL_TOL, f"bf16 deviates by {rel:.3f} x std"


# --------------------------------------------------------------------------------------------------------
# Configs and parameter counts
# --------------------------------------------------------------------------------------------------------


def _hf_count(model_cls, config) -> int:
    with torch.device("meta"):
        model = model_cls(config)
    return sum(p.numel() for p in model.parameters())


def test_param_counts_match_transformers():
    so400m = dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                  patch_size=14)  # fmt: skip
    for size in (224, 384):
        ours = siglip.CONFIGS[f"siglip-so400m-patch14-{size}"]
        ref = _hf_count(
            transformers.SiglipVisionModel, transformers.SiglipVisionConfig(**so400m, image_size=size)
        )
        assert siglip.count_params(ours) == ref, size
    assert siglip.count_params(siglip.CONFIGS["siglip-so400m-patch14-384"]) == 428_225_600

    sizes = {"small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16), "giant": (1536, 40, 24)}
    published = {"small": 22_056_576, "base": 86_580_480, "large": 304_368_640, "giant": 1_136_480_768}
    for name, (d, layers, heads) in sizes.items():
        hf_cfg = dict(hidden_size=d, num_hidden_layers=layers, num_attention_heads=heads, image_size=518,
                      patch_size=14, use_swiglu_ffn=name == "giant")  # fmt: skip
        ref = _hf_count(transformers.Dinov2Model, transformers.Dinov2Config(**hf_cfg))
        assert dinov2.count_params(dinov2.CONFIGS[f"dinov2-{name}"]) == ref == published[name], name
        ref = _hf_count(
            transformers.Dinov2WithRegistersModel, transformers.Dinov2WithRegistersConfig(**hf_cfg)
        )
        assert dinov2.count_params(dinov2.CONFIGS[f"dinov2-with-registers-{name}"]) == ref, name


def test_configs_from_hf_dict(siglip_saved):
    hub_384 = {  # the vision part of google/siglip-so400m-patch14-384's config.json (defaults elsewhere)
        "model_type": "siglip",
        "text_config": {"hidden_size": 1152},
        "vision_config": {"hidden_size": 1152, "image_size": 384, "intermediate_size": 4304,
                          "model_type": "siglip_vision_model", "num_attention_heads": 16,
                          "num_hidden_layers": 27, "patch_size": 14},
    }  # fmt: skip
    assert siglip.SiglipVisionConfig.from_hf_dict(hub_384) == siglip.CONFIGS["siglip-so400m-patch14-384"]
    saved = json.loads((siglip_saved["nohead-5heads"][1] / "config.json").read_text())
    assert siglip.SiglipVisionConfig.from_hf_dict(saved) == siglip.SiglipVisionConfig(
        **_our_kwargs_siglip("nohead-5heads")
    )

    giant = {"model_type": "dinov2", "hidden_size": 1536, "num_hidden_layers": 40, "num_attention_heads": 24,
             "image_size": 518, "use_swiglu_ffn": True, "mlp_ratio": 4, "layerscale_value": 1.0}  # fmt: skip
    assert dinov2.Dinov2Config.from_hf_dict(giant) == dinov2.CONFIGS["dinov2-giant"]
    assert dinov2.CONFIGS["dinov2-giant"].ffn_hidden == 4096
    reg = dinov2.Dinov2Config.from_hf_dict({**giant, "model_type": "dinov2_with_registers", "patch_size": 14})
    assert reg == dinov2.CONFIGS["dinov2-with-registers-giant"]
    with pytest.raises(ValueError, match="num_attention_heads"):
        dinov2.Dinov2Config(hidden_size=10, num_attention_heads=3)
    with pytest.raises(ValueError, match="hidden_act"):
        siglip.SiglipVisionConfig(hidden_act="nope")
    with pytest.raises(ValueError, match="attn_impl"):
        dinov2.Dinov2Config(attn_impl="flash")


@pytest.mark.parametrize(
    ("make", "key", "value", "error", "match"),
    [
        (siglip.SiglipVisionConfig.from_hf_dict, "hidden_size", "big", TypeError,
         r"SiglipVisionConfig.hidden_size: expected an int, got 'big'"),
        (siglip.SiglipVisionConfig.from_hf_dict, "layer_norm_eps", "tiny", TypeError,
         r"SiglipVisionConfig.layer_norm_eps: expected a float"),
        (siglip.SiglipVisionConfig.from_hf_dict, "hidden_act", 3, TypeError,
         r"SiglipVisionConfig.hidden_act: expected a string"),
        (siglip.SiglipVisionConfig.from_hf_dict, "patch_size", 0, ValueError,
         r"SiglipVisionConfig.patch_size: expected an int >= 1, got 0"),
        (dinov2.Dinov2Config.from_hf_dict, "num_hidden_layers", 2.5, TypeError,
         r"Dinov2Config.num_hidden_layers: expected an int, got 2.5"),
        (dinov2.Dinov2Config.from_hf_dict, "qkv_bias", "yes", TypeError,
         r"Dinov2Config.qkv_bias: expected a bool"),
        (dinov2.Dinov2Config.from_hf_dict, "mlp_ratio", float("nan"), ValueError,
         r"Dinov2Config.mlp_ratio: expected a finite number"),
    ],
)  # fmt: skip
def test_config_values_of_the_wrong_type_are_named(make, key, value, error, match):
    with pytest.raises(error, match=match):
        make({key: value})
