"""Analytic FLOP counts against XLA's own count, on models whose layers XLA sees one by one (one layer
per tower, the decoder's layer scan unrolled): forward, policy step and training gradient."""

import jax
import numpy as np
import pytest

from trackvla_jax import flops
from trackvla_jax import model as model_lib
from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import CONFIGS, get_config, override
from trackvla_jax.train import step as step_lib
from trackvla_jax.train.data import RANDOM_QA_LEN, random_batch

QA_TOKENS = RANDOM_QA_LEN
# wide enough that products dominate elementwise work (which the analytic count leaves out)
UNSCANNED = (
    "model.siglip.hidden_size=128", "model.siglip.intermediate_size=512", "model.siglip.num_hidden_layers=1",
    "model.dinov2.hidden_size=128", "model.dinov2.num_hidden_layers=1",
    "model.llm.hidden_size=256", "model.llm.intermediate_size=768", "model.llm.num_hidden_layers=2",
    "model.llm.scan_unroll=true", "model.history=2", "train.batch_size=2", "train.qa_batch_size=2",
)  # fmt: skip


def xla_flops(fn, *args) -> float:
    """XLA's HLO cost analysis of the lowered (not yet optimised) program: no compile needed."""
    cost = jax.jit(fn).lower(*args).cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"])


@pytest.mark.parametrize(
    "extra",
    [
        (),
        ("model.history_grad=false", "model.use_tim=false", "model.remat=true"),
        ("model.train_vision=false", "model.use_tim=false", "model.use_cot=false"),
    ],
    ids=["full", "history_frozen_remat", "towers_frozen"],
)
def test_train_step_count_matches_xla(extra):
    cfg = get_config("tiny", (*UNSCANNED, *extra))
    params = model_lib.init_params(cfg.model, 0)
    batch = random_batch(cfg, np.random.default_rng(0), cfg.train.batch_size, cfg.train.qa_batch_size)
    assert batch["qa"]["tokens"].shape[1] == QA_TOKENS
    got = xla_flops(jax.grad(lambda p: step_lib.loss_fn(p, cfg, batch)[0]), params)
    want = flops.train_step(cfg, QA_TOKENS)["total"]
    # remat recomputes at most one forward: the gradient drops the products whose outputs it never reads
    plain = flops.train_step(override(cfg, "model.remat=false"), QA_TOKENS)["total"]
    # XLA also counts elementwise work (0.4-2% here); a missing or doubled product would show
    assert plain <= got <= 1.04 * want, (got / want, flops.train_step(cfg, QA_TOKENS))


def test_policy_step_count_matches_xla():
    cfg = get_config("tiny", UNSCANNED).model
    params = model_lib.init_params(cfg, 0)
    obs = np.zeros((cfg.num_views, cfg.image_size, cfg.image_size, 3), np.uint8)
    instr = np.arange(2, 2 + cfg.instruction_len, dtype=np.int32)
    step = lambda p, c: policy_lib.policy_step(p, c, obs, instr)
    got = xla_flops(step, params, policy_lib.init_carry(cfg))
    want = flops.policy_step(cfg)
    assert want["total"] <= got <= 1.04 * want["total"], (got / want["total"], want)


def test_counts_scale_as_the_architecture_says():
    m = CONFIGS["paper-7b"].model
    step = flops.policy_step(m)
    # the 7B decoder dominates the prefill: ~2 x parameters x tokens, attention a few percent on top
    llm_params = m.llm.num_hidden_layers * (
        m.llm.hidden_size * (2 * m.llm.q_dim + 2 * m.llm.kv_dim)
        + 3 * m.llm.hidden_size * m.llm.intermediate_size
    )
    ratio = step["prefill"] / (2 * llm_params * m.prefix_len)
    assert 1.0 < ratio < 1.1, ratio
    # twice the views, twice the encoding; the decode is two tokens over the same cache
    two = flops.policy_step(get_config("paper-7b", ["model.num_views=2"]).model)
    one = flops.policy_step(get_config("paper-7b", ["model.num_views=1"]).model)
    assert two["encode"] == pytest.approx(2 * one["encode"])
    assert step["act"] < step["prefill"] / 300
    # remat adds one forward of every trained layer: training 4/3 of the plain count for the decoder
    plain, remat = (
        flops.train_step(get_config("small", [f"model.remat={on}"]), QA_TOKENS) for on in ("false", "true")
    )
    assert remat["llm"] == pytest.approx(plain["llm"] * 4 / 3)
    assert remat["heads"] == plain["heads"]  # the heads run outside the rematerialised layer scans
