"""TrackVLA++ assembly: train/inference parity, gradient to every parameter, overfitting, paper-7b sizes."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from trackvla_jax import model as model_lib
from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import CONFIGS, get_config, override
from trackvla_jax.nn import dinov2, qwen2, qwen2_config, siglip
from trackvla_jax.train import step as step_lib
from trackvla_jax.train.data import random_batch

ABLATIONS = {
    "full": (),
    "tim16": ("model.tim_tokens=16",),
    "no_tim": ("model.use_tim=false",),
    "base": ("model.use_tim=false", "model.use_cot=false"),
}


def small_run(*extra, history=3):
    """The tiny config with a short history so that tests compile and run fast."""
    return get_config(
        "tiny", (f"model.history={history}", "train.batch_size=4", "train.qa_batch_size=4", *extra)
    )


def test_training_memory_from_own_reasoning_equals_the_policy_steps():
    """With the policy's own recorded tokens and confidences (``tim_reasoning``), the training pass builds
    the memory the policy step carried: from an episode start, its waypoints equal the step's; the labels'
    memory (confidence 1) differs."""
    cfg = small_run().model
    params = model_lib.init_params(cfg, 2)
    rng = np.random.default_rng(4)
    obs = rng.integers(0, 256, (4, cfg.num_views, 64, 64, 3), dtype=np.uint8)
    instr = rng.integers(2, cfg.text_vocab, (9,)).astype(np.int32)
    step = jax.jit(policy_lib.policy_step)
    carry, tokens, confs = policy_lib.init_carry(cfg), [], []
    for o in obs:
        carry, out = step(params, carry, o, instr)
        tokens.append(int(carry.prev_token))
        confs.append(float(carry.prev_confidence))
    assert 0 < min(confs[:3]) < max(confs[:3]) < 1 and len(set(tokens)) > 1  # a real gate, several sectors
    model = nnx.merge(model_lib.graphdef(cfg), params)
    labels = jnp.asarray([[(t + 101) % cfg.polar.invalid_id for t in tokens[:3]] + [tokens[3]]], jnp.int32)
    own = (jnp.asarray([tokens[:3]], jnp.int32), jnp.asarray([confs[:3]], jnp.float32))
    instr_pad = jnp.pad(instr, (0, cfg.instruction_len - len(instr)))[None]
    forward = lambda reasoning: model.forward_tracking(
        jnp.asarray(obs)[None], jnp.ones((1, 4), bool), jnp.ones((1, cfg.num_views), bool), labels,
        instr_pad, tim_reasoning=reasoning,
    )  # fmt: skip
    logits, waypoints = forward(own)
    np.testing.assert_allclose(waypoints[0], out.waypoints, atol=1e-6, rtol=0)  # measured: 2e-8
    np.testing.assert_allclose(logits[0], out.reasoning_logits, atol=1e-5, rtol=0)
    logits_labels, wp_labels = forward(None)  # measured: 7e-5 and 6e-4 apart
    assert float(jnp.max(jnp.abs(wp_labels - waypoints))) > 1e-5
    assert float(jnp.max(jnp.abs(logits_labels - logits))) > 1e-4


@pytest.mark.parametrize("name", ["full", "base"])
def test_teacher_forced_equals_prefill_and_decode(name):
    """The training pass (label fed back) equals the inference path (KV cache) on the same inputs."""
    cfg = small_run(*ABLATIONS[name]).model
    params = model_lib.init_params(cfg, 1)
    rng = np.random.default_rng(0)
    obs = [rng.integers(0, 256, (cfg.num_views, 64, 64, 3), dtype=np.uint8) for _ in range(5)]
    instr = rng.integers(2, cfg.text_vocab, (11,)).astype(np.int32)
    step = jax.jit(policy_lib.policy_step)
    carry = policy_lib.init_carry(cfg)
    for o in obs[:-1]:  # fills the history (3 slots) and the TIM
        carry, out = step(params, carry, o, instr)
    # force a confident valid previous token so the TIM update below is non-trivial
    carry = carry.replace(prev_token=jnp.asarray(617, jnp.int32), prev_confidence=jnp.asarray(0.7))
    new_carry, out = step(params, carry, obs[-1], instr)

    model = nnx.merge(model_lib.graphdef(cfg), params)
    memory = policy_lib._tim_step(cfg, carry) if cfg.use_tim else None
    fine, _ = model.encode(jnp.asarray(obs[-1])[None])
    embeds, mask = model.prefix(
        memory.memory[None] if memory is not None else None,
        memory.initialized[None] if memory is not None else None,
        carry.history[None],
        carry.history_mask[None],
        fine,
        jnp.ones((1, cfg.num_views), bool),
        jnp.pad(instr, (0, cfg.instruction_len - len(instr)))[None],
    )
    logits, waypoints = model.forward(embeds, mask, out.token[None])
    np.testing.assert_allclose(waypoints[0], out.waypoints, atol=1e-5, rtol=0)
    if cfg.use_cot:
        np.testing.assert_allclose(logits[0], out.reasoning_logits, atol=1e-5, rtol=0)
        assert bool(new_carry.tim.initialized)
        # own_token: the action follows the model's argmax (= the policy's token) instead of the label fed
        other = jnp.asarray([(int(out.token) + 7) % cfg.polar.invalid_id], jnp.int32)
        _, wp_label = model.forward(embeds, mask, other)
        _, wp_kept = model.forward(embeds, mask, other, jnp.zeros((1,), bool))
        logits_own, wp_own = model.forward(embeds, mask, other, jnp.ones((1,), bool))
        np.testing.assert_allclose(wp_kept, wp_label, atol=1e-5, rtol=0)
        np.testing.assert_allclose(wp_own[0], out.waypoints, atol=1e-5, rtol=0)
        np.testing.assert_allclose(logits_own[0], out.reasoning_logits, atol=1e-5, rtol=0)
        assert float(jnp.max(jnp.abs(wp_own - wp_label))) > 1e-4
    assert float(jnp.max(jnp.abs(out.waypoints))) > 0


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_every_parameter_receives_gradient(name):
    cfg = small_run(*ABLATIONS[name])
    params = model_lib.init_params(cfg.model, 2)
    # QA samples are what reaches the LM head without CoT; with CoT the reasoning loss does (a smaller graph)
    batch = random_batch(cfg, np.random.default_rng(1), qa=0 if cfg.model.use_cot and name != "full" else 4)
    grads = jax.jit(jax.grad(lambda p: step_lib.loss_fn(p, cfg, batch)[0]))(params)
    flat = jax.tree_util.tree_leaves_with_path(grads)
    dead = [jax.tree_util.keystr(p) for p, g in flat if not float(jnp.max(jnp.abs(g))) > 0]
    assert not dead, f"no gradient reaches {dead}"
    assert all(bool(jnp.all(jnp.isfinite(g))) for _, g in flat)


def test_own_token_and_soft_targets_reach_every_parameter():
    cfg = small_run("train.reason_sigma_angle=1.0", "train.reason_sigma_dist=2.0")
    params = model_lib.init_params(cfg.model, 2)
    batch = random_batch(cfg, np.random.default_rng(1), qa=4)
    batch["track"]["own_token"] = jnp.arange(cfg.train.batch_size) % 2 == 0
    (loss, metrics), grads = jax.jit(
        jax.value_and_grad(lambda p: step_lib.loss_fn(p, cfg, batch), has_aux=True)
    )(params)
    assert {"loss/reason", "loss/reason_soft"} <= set(metrics) and bool(jnp.isfinite(loss))
    flat = jax.tree_util.tree_leaves_with_path(grads)
    dead = [jax.tree_util.keystr(p) for p, g in flat if not float(jnp.max(jnp.abs(g))) > 0]
    assert not dead, f"no gradient reaches {dead}"


def test_tiny_model_overfits_eight_samples():
    # 40 steps: the loss is down ~100x by step 30 (4.5 -> 0.02), so a tenth is a wide margin
    cfg = small_run("train.lr=0.003", "train.warmup_steps=5", "train.steps=40", "train.weight_decay=0.0")
    batch = random_batch(cfg, np.random.default_rng(5), batch=8, qa=8)
    train_step = step_lib.make_train_step(cfg)
    state = step_lib.init_train_state(cfg)
    first = None
    for _ in range(cfg.train.steps):
        state, metrics = train_step(state, batch)
        first = first if first is not None else float(metrics["loss/total"])
    last = float(metrics["loss/total"])
    assert last < first / 10, (first, last)


def test_bf16_compute_matches_f32():
    cfg32 = small_run()
    cfg16 = override(cfg32, "model.compute_dtype=bfloat16")
    params = model_lib.init_params(cfg32.model, 0)
    batch = random_batch(cfg32, np.random.default_rng(2), qa=0)
    l32 = float(step_lib.loss_fn(params, cfg32, batch)[0])
    l16 = float(step_lib.loss_fn(params, cfg16, batch)[0])
    assert np.isfinite(l16) and abs(l16 - l32) < 0.05 * abs(l32)


def test_history_grad_off_trains_the_towers_on_the_current_frame_only():
    cfg = small_run()
    off = override(cfg, "model.history_grad=false")
    params = model_lib.init_params(cfg.model, 3)
    batch = random_batch(cfg, np.random.default_rng(4), qa=0)
    results = [
        jax.jit(jax.value_and_grad(lambda p, c=c: step_lib.loss_fn(p, c, batch)[0]))(params)
        for c in (cfg, off)
    ]
    (loss_on, g_on), (loss_off, g_off) = results
    np.testing.assert_allclose(float(loss_off), float(loss_on), rtol=1e-6)  # same forward pass
    towers = ("siglip", "dinov2")
    for (path, a), (_, b) in zip(
        jax.tree_util.tree_leaves_with_path(g_on), jax.tree_util.tree_leaves_with_path(g_off)
    ):
        name = jax.tree_util.keystr(path)
        if any(name.startswith(f"['{t}']") for t in towers):
            continue
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=1e-7, err_msg=name)
    for t in towers:
        on, off_ = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g[t])]) for g in (g_on, g_off))
        assert np.abs(off_).max() > 0, f"{t}: no gradient from the current frame"
        assert not np.allclose(off_, on, rtol=1e-3, atol=1e-8), f"{t}: history frames still send gradients"


def test_frozen_vision_gets_no_update():
    cfg = small_run("model.train_vision=false")
    state = step_lib.init_train_state(cfg)
    before = jax.tree.map(np.asarray, state.params)
    state, _ = step_lib.make_train_step(cfg)(state, random_batch(cfg, np.random.default_rng(0)))
    after = state.params
    np.testing.assert_array_equal(np.asarray(after["siglip"]["pos_embed"].get_value()),
                                  before["siglip"]["pos_embed"].get_value())  # fmt: skip
    assert not np.array_equal(np.asarray(after["projector"]["fc1"]["kernel"].get_value()),
                              before["projector"]["fc1"]["kernel"].get_value())  # fmt: skip


def test_paper_7b_builds_abstractly_with_expected_sizes():
    cfg = CONFIGS["paper-7b"].model
    counts = model_lib.count_params(cfg)
    d, c = 3584, 1152 + 1024
    # published counts: Qwen2-7B 7,615,616,512; SigLIP so400m/14-384 vision tower 428,225,600 of which the
    # attention-pooling head (dropped here) is probe + MHA + LayerNorm + MLP; DINOv2-L/14 304,368,640
    s = 1152
    head = s + (3 * s * s + 3 * s) + (s * s + s) + 2 * s + (s * 4304 + 4304 + 4304 * s + s)
    assert counts["siglip"] == 428_225_600 - head
    assert counts["dinov2"] == 304_368_640
    assert counts["llm"] == 7_615_616_512 + (2 + 1801) * d * 2  # <cot>, <act>, K reasoning rows (untied)
    assert counts["projector"] == c * d + d + d * d + d
    assert counts["action_head"] == 2 * (d * d + d) + d * 24 + 24
    assert counts["view_embed"] + counts["age_embed"] + counts["tim_embed"] == (4 + 33 + 4) * d
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert 8.3e9 < counts["total"] < 8.5e9
    # tokens per step: 4 TIM + 32 history x 4 views x 4 + 4 views x 64 + 16 instruction + <cot> + 2
    assert cfg.tokens_per_step == 4 + 32 * 4 * 4 + 4 * 64 + 16 + 1 + 2 == 791
    assert qwen2.count_params(qwen2_config.QWEN2_7B) == 7_615_616_512
    assert siglip.count_params(dataclasses.replace(cfg.siglip, use_head=True)) == 428_225_600
    assert dinov2.count_params(cfg.dinov2) == 304_368_640


def test_config_errors_and_overrides():
    cfg = get_config("tiny", ["model.tim_tokens=16", "train.lr=3e-4", "data.split=DT"])
    assert cfg.model.tim_tokens == 16 and cfg.train.lr == 3e-4 and cfg.data.split == "DT"
    with pytest.raises(ValueError, match="tim_tokens"):
        get_config("tiny", ["model.tim_tokens=8"])
    with pytest.raises(ValueError, match="use_tim"):
        get_config("tiny", ["model.use_cot=false"])
    with pytest.raises(ValueError, match="no field 'nope'"):
        get_config("tiny", ["model.nope=1"])
    with pytest.raises(ValueError, match=r"train\.steps"):
        get_config("tiny", ["train.steps=1.5"])
    with pytest.raises(ValueError, match="config"):
        get_config("huge")


@pytest.mark.parametrize(
    "override",
    ["train.lr=1e999", "train.lr=0", "train.lr=10000", "train.b1=5", "train.b2=1.5", "train.b2=1.0",
     "train.clip_norm=-1", "train.clip_norm=0", "train.weight_decay=-0.1", "train.end_lr_frac=2",
     "train.alpha_reason=nan", "train.view_dropout=1.5", "train.warmup_steps=-1"],
)  # fmt: skip
def test_training_recipe_ranges(override):
    """Every numeric field of the training recipe is range-checked, naming the field."""
    field = override.split("=")[0]
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        get_config("tiny", [override])


def test_loss_reads_the_field_of_view_from_the_batch_camera():
    """The hfov and offset of ``track["camera"]`` place the TIM candidates: the nominal rig equals no rig."""
    cfg = small_run()
    params = model_lib.init_params(cfg.model, 5)
    batch = random_batch(cfg, np.random.default_rng(6), qa=0)
    loss = jax.jit(lambda p, b: step_lib.loss_fn(p, cfg, b)[0])
    base = float(loss(params, batch))
    b = len(batch["track"]["label"])
    rig = np.tile(np.float32([0.7, cfg.model.hfov, 0.0, 0.0]), (b, 1))
    with_rig = dict(batch, track=dict(batch["track"], camera=rig))
    np.testing.assert_allclose(float(loss(params, with_rig)), base, rtol=1e-6)
    wide = rig.copy()
    wide[:, 1] = math.radians(105.0)
    other = float(loss(params, dict(batch, track=dict(batch["track"], camera=wide))))
    assert abs(other - base) > 1e-5 * abs(base)
    moved = rig.copy()
    moved[:, 3] = 0.3  # the camera 0.3 m left of the robot centre
    other = float(loss(params, dict(batch, track=dict(batch["track"], camera=moved))))
    assert abs(other - base) > 1e-5 * abs(base)


def test_fp8_llm_policy_step_equals_dense_step_on_the_dequantized_weights():
    """`model.quantize_params` through the real policy step: the fp8 model plays exactly like the dense
    model whose LLM kernels hold the rounded values, and close to the unrounded one."""
    from trackvla_jax.nn import fp8

    cfg = small_run().model
    cfg8 = override(small_run(), "model.llm.weight_format=fp8").model
    params = model_lib.init_params(cfg, 5)
    params8 = model_lib.quantize_params(params, cfg8)
    layers8 = params8["llm"]["layers"]
    assert layers8["gate_up_kernel"][...].dtype == jnp.float8_e4m3fn
    assert model_lib.cast_floating(params8, jnp.bfloat16)["llm"]["layers"]["o_kernel"][...].dtype == (
        jnp.float8_e4m3fn
    )
    rounded = jax.tree.map(lambda x: x, params)
    for k in fp8.KERNELS:
        rounded["llm"]["layers"][k].set_value(
            fp8.dequantize(layers8[k][...], layers8[fp8.scale_name(k)][...], jnp.float32)
        )
    rng = np.random.default_rng(1)
    obs = rng.integers(0, 256, (cfg.num_views, 64, 64, 3), dtype=np.uint8)
    instr = rng.integers(2, cfg.text_vocab, (9,)).astype(np.int32)
    step, outs = jax.jit(policy_lib.policy_step), {}
    for name, c, p in (("fp8", cfg8, params8), ("rounded", cfg, rounded), ("dense", cfg, params)):
        outs[name] = step(p, policy_lib.init_carry(c), obs, instr)[1]
    np.testing.assert_allclose(outs["fp8"].reasoning_logits, outs["rounded"].reasoning_logits, atol=1e-5)
    np.testing.assert_allclose(outs["fp8"].waypoints, outs["rounded"].waypoints, atol=1e-5)
    drift = np.abs(outs["fp8"].reasoning_logits - outs["dense"].reasoning_logits)
    assert 0 < drift.max() < 0.25 * np.std(outs["dense"].reasoning_logits)
    with pytest.raises(ValueError, match=r"expected llm\.weight_format='fp8'"):
        model_lib.quantize_params(params, cfg)
    with pytest.raises(ValueError, match=r"model\.llm\.weight_format: 'fp8' stores inference weights"):
        step_lib.init_train_state(override(small_run(), "model.llm.weight_format=fp8"))
