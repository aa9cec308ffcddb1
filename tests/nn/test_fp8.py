"""fp8 (E4M3) decoder kernels: the rounding bound, exact plumbing through Qwen2, errors naming the input."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_qwen2 import TINY, _logits, ids_for, random_model

from trackvla_jax.nn import fp8
from trackvla_jax.nn import qwen2 as q
from trackvla_jax.nn import qwen2_config as qc


def _kernels(seed: int, shape=(3, 40, 24)) -> np.ndarray:
    """Kernels whose output channels span 8 decades of magnitude, one channel all zero, one holding
    values deep in E4M3's subnormal range next to its largest weight."""
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(shape) * 10.0 ** rng.uniform(-4, 4, (*shape[:-2], 1, shape[-1]))
    w[..., 0] = 0.0
    w[..., 1] = rng.standard_normal(shape[:-1]) * 1e-4
    w[..., 0, 1] = 1.0
    return w.astype(np.float32)


@pytest.mark.parametrize("seed", range(4))
def test_quantize_keeps_each_weight_within_half_an_e4m3_step(seed):
    w = _kernels(seed)
    qk, scale = fp8.quantize(jnp.asarray(w))
    assert (
        qk.dtype == jnp.float8_e4m3fn and qk.shape == w.shape and scale.shape == w.shape[:-2] + w.shape[-1:]
    )
    back = np.asarray(fp8.dequantize(qk, scale, jnp.float32))
    s = np.asarray(scale)[..., None, :]
    # relative 2^-4 for normal values, absolute 2^-10 * scale in the subnormal range (below 2^-6 * scale)
    bound = np.maximum(2.0**-4 * np.abs(w), 2.0**-10 * s) * (1 + 1e-6)
    assert np.all(np.abs(back - w) <= bound)
    amax = np.abs(w).max(axis=-2)
    np.testing.assert_allclose(np.abs(back).max(axis=-2), amax, rtol=1e-6)  # largest weight: 448 x scale
    np.testing.assert_array_equal(np.asarray(scale)[..., 0], 1.0)  # the all-zero channel
    np.testing.assert_array_equal(back[..., 0], 0.0)
    assert np.abs(back - w).max() > 0  # rounded, not passed through


def test_fp8_qwen2_equals_the_dense_model_holding_its_dequantized_weights():
    dense = random_model(TINY, seed=3)
    stack = fp8.quantize_stack(nnx.state(dense.layers).to_pure_dict())
    cfg8 = dataclasses.replace(TINY, weight_format="fp8")
    model8 = nnx.eval_shape(lambda: q.Qwen2(cfg8, rngs=nnx.Rngs(0)))
    pure = nnx.state(dense).to_pure_dict() | {"layers": stack}
    state8 = nnx.state(model8)
    nnx.replace_by_pure_dict(state8, pure)
    nnx.update(model8, state8)
    assert model8.layers.qkv_kernel[...].dtype == jnp.float8_e4m3fn
    assert model8.layers.down_scale[...].shape == (TINY.num_hidden_layers, TINY.hidden_size)

    rounded = random_model(TINY, seed=3)  # the same weights, its kernels replaced by the fp8 values
    for k in fp8.KERNELS:
        getattr(rounded.layers, k).set_value(fp8.dequantize(stack[k], stack[fp8.scale_name(k)], jnp.float32))
    ids = ids_for(TINY, (2, 9), seed=4)
    out8, ref = np.asarray(_logits(model8, ids)), np.asarray(_logits(rounded, ids))
    np.testing.assert_allclose(out8, ref, atol=1e-5, rtol=0)
    drift = np.abs(out8 - np.asarray(_logits(dense, ids))) / np.std(ref)
    assert 0 < drift.max() < 0.25 and drift.mean() < 0.05, (drift.max(), drift.mean())


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="w: expected a float kernel"):
        fp8.quantize(jnp.ones((4,)))
    with pytest.raises(ValueError, match="w: expected a float kernel"):
        fp8.quantize(jnp.ones((4, 4), jnp.int32))
    with pytest.raises(ValueError, match="w: expected finite"):
        fp8.quantize(jnp.asarray([[1.0, np.nan]]))
    qk, scale = fp8.quantize(jnp.ones((2, 4, 3)))
    with pytest.raises(ValueError, match=r"scale: expected shape \(2, 3\)"):
        fp8.dequantize(qk, scale[0], jnp.float32)
    with pytest.raises(ValueError, match="q: expected an E4M3 kernel"):
        fp8.dequantize(jnp.ones((4, 3)), scale[0], jnp.float32)
    with pytest.raises(ValueError, match="arrays: expected a decoder stack"):
        fp8.quantize_stack({"qkv_kernel": jnp.ones((1, 2, 2))})
    with pytest.raises(ValueError, match="weight_format: expected one of"):
        dataclasses.replace(TINY, weight_format="int4")
    model8 = q.Qwen2(dataclasses.replace(TINY, weight_format="fp8"), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="has no HF layout"):
        q.hf_state_dict(model8)


def test_config_round_trip_keeps_the_dense_default():
    assert qc.Qwen2Config.from_hf_dict(TINY.to_hf_dict()).weight_format == "dense"
