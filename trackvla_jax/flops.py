"""Analytic FLOP counts of TrackVLA++ from its config: the floors that speed figures are quoted against.

A count is the matrix products the implementation runs (2 FLOPs per multiply-add), attention over the
whole (masked) key length as the code computes it. Elementwise work (norms, softmax, activations, RoPE,
pooling, the TIM update, the optimizer) is left out. Training counts a trained product three times
(forward, input gradient, weight gradient), a product under `stop_gradient` once, the patch embedding
twice (images need no gradient), and one more forward where ``remat`` recomputes a layer (an upper
bound: XLA skips recomputing outputs the gradient never reads).
XLA's own count (`jax.stages.Compiled.cost_analysis`) sees a scanned layer once, so it cannot serve for
the scanned models; `tests/test_flops.py` checks these counts against it on unscanned ones.
docs/design.md, section 8.
"""

from __future__ import annotations

from trackvla_jax.configs import ModelConfig, RunConfig
from trackvla_jax.nn.dinov2 import Dinov2Config
from trackvla_jax.nn.qwen2_config import Qwen2Config
from trackvla_jax.nn.siglip import SiglipVisionConfig

__all__ = ["llm_forward", "policy_step", "tower_forward", "tower_sizes", "train_step"]


def _vit_layer(t: int, d: int, ffn: int, swiglu: bool) -> float:
    """One pre-LN encoder layer over ``t`` tokens of width ``d`` (FFN width ``ffn``)."""
    attention = 2 * t * d * 3 * d + 2 * 2 * t * t * d + 2 * t * d * d  # qkv, scores and values, output
    mlp = 2 * t * d * ffn * (3 if swiglu else 2)
    return attention + mlp


def tower_sizes(
    tower: SiglipVisionConfig | Dinov2Config, height: int, width: int | None = None
) -> tuple[int, int, int, bool]:
    """(patches, tokens, FFN width, SwiGLU) of one ``height x width`` image (square when ``width`` is None)
    through a vision tower: DINOv2 adds its class and register tokens to the patches."""
    grid = (height // tower.patch_size) * ((height if width is None else width) // tower.patch_size)
    if isinstance(tower, Dinov2Config):
        return grid, grid + 1 + tower.num_register_tokens, tower.ffn_hidden, tower.use_swiglu_ffn
    return grid, grid, tower.intermediate_size, False


def tower_forward(
    tower: SiglipVisionConfig | Dinov2Config,
    height: int,
    width: int | None = None,
    pooling_head: bool = False,
) -> tuple[float, float]:
    """(patch embedding, encoder layers) FLOPs of one ``height x width`` image (square when ``width`` is
    None) through a vision tower; ``pooling_head`` adds SigLIP's attention-pooling head to the layers."""
    p, d = tower.patch_size, tower.hidden_size
    grid, t, ffn, swiglu = tower_sizes(tower, height, width)
    embed = 2 * grid * p * p * tower.num_channels * d
    layers = tower.num_hidden_layers * _vit_layer(t, d, ffn, swiglu)
    if pooling_head:  # one probe query: q and o on one token, k and v on all, its MLP on one token
        layers += 2 * (2 * d * d + 2 * t * d * d + 2 * t * d + 2 * d * ffn)
    return float(embed), float(layers)


def llm_forward(llm: Qwen2Config, queries: int, keys: int) -> float:
    """Qwen2 decoder layers: ``queries`` new tokens attending over ``keys`` positions (no LM head)."""
    d, q, kv = llm.hidden_size, llm.q_dim, llm.kv_dim
    proj = 2 * queries * d * (2 * q + 2 * kv)  # q, k, v, o
    attention = 2 * 2 * queries * keys * q
    mlp = 2 * queries * d * llm.intermediate_size * 3
    return float(llm.num_hidden_layers * (proj + attention + mlp))


def _heads(m: ModelConfig, tokens: int) -> dict[str, float]:
    """Projector over ``tokens`` visual tokens, reasoning rows at one position, the action head."""
    d = m.llm.hidden_size
    return {
        "projector": float(2 * tokens * (m.feature_dim * d + d * d)),
        "reasoning_logits": float(2 * d * m.polar.vocab_size) if m.use_cot else 0.0,
        "action_head": float(2 * (2 * d * d + d * 3 * m.num_waypoints)),
    }


def _encode(m: ModelConfig, images: int) -> tuple[float, float]:
    """(patch embeddings, encoder layers) of ``images`` images through both towers."""
    parts = [
        tower_forward(t, m.tower_input(name)) for name, t in (("siglip", m.siglip), ("dinov2", m.dinov2))
    ]
    return images * sum(p[0] for p in parts), images * sum(p[1] for p in parts)


def policy_step(m: ModelConfig) -> dict[str, float]:
    """One control step of one robot (`policy.policy_step`): encode the current views, prefill the prefix
    into a cache of ``tokens_per_step`` keys, decode ``[emb(r_T), <act>]``. FLOPs by stage and ``total``."""
    embed, layers = _encode(m, m.num_views)
    visual = m.num_tim + m.history * m.num_views * m.coarse_grid**2 + m.num_views * m.fine_grid**2
    heads = _heads(m, visual)
    keys = m.tokens_per_step
    out = {
        "encode": embed + layers,
        "projector": heads["projector"],
        "prefill": llm_forward(m.llm, m.prefix_len, keys) + heads["reasoning_logits"],
        "act": (llm_forward(m.llm, 2, keys) if m.use_cot else 0.0) + heads["action_head"],
    }
    return out | {"total": sum(out.values())}


def _trained(forward: float, trained: bool, remat: bool) -> float:
    """Training FLOPs of a forward product: 3x when trained (+1x recomputed under remat), else 1x."""
    return forward * (3 + remat) if trained else forward


def train_step(cfg: RunConfig, qa_tokens: int) -> dict[str, float]:
    """One optimizer step of ``cfg`` (`train.step.loss_fn` and its gradient): ``batch_size`` tracking
    samples and ``qa_batch_size`` QA samples of ``qa_tokens`` tokens. FLOPs by part and ``total``."""
    m, t = cfg.model, cfg.train
    b, bq, k, n = t.batch_size, t.qa_batch_size, m.history, m.num_views
    remat = m.remat
    # towers: every tracking frame and each QA frame once; history frames without gradient unless history_grad
    live = n * (b * (k + 1 if m.history_grad else 1) + bq)
    frozen = n * b * (0 if m.history_grad else k)
    embed_live, layers_live = _encode(m, live)
    embed_frozen, layers_frozen = _encode(m, frozen)
    towers = (
        _trained(layers_live, m.train_vision, remat)
        + (2 * embed_live if m.train_vision else embed_live)
        + layers_frozen
        + embed_frozen
    )
    visual = m.num_tim + k * n * m.coarse_grid**2 + n * m.fine_grid**2
    heads = _heads(m, visual)
    seq = m.tokens_per_step
    qa_seq = n * m.fine_grid**2 + qa_tokens
    llm = b * llm_forward(m.llm, seq, seq) + bq * llm_forward(m.llm, qa_seq, qa_seq)
    lm_rows = bq * 2 * qa_tokens * m.llm.hidden_size * m.text_vocab + b * heads["reasoning_logits"]
    small = b * (heads["projector"] + heads["action_head"]) + bq * _heads(m, n * m.fine_grid**2)["projector"]
    out = {
        "towers": towers,
        "llm": _trained(llm, True, remat),
        "heads": _trained(small + lm_rows, True, False),
    }
    return out | {"total": sum(out.values())}
