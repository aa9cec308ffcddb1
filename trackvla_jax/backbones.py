"""Pretrained SigLIP, DINOv2 and Qwen2 weights from local Hugging Face folders, put into the model's params.

params = backbones.load_backbones(model.init_params(cfg, 0), cfg, siglip=".../siglip", llm=".../qwen2")
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from trackvla_jax.configs import ModelConfig
from trackvla_jax.model import graphdef
from trackvla_jax.nn.heads import init_reasoning_rows

__all__ = ["load_backbones"]


def _copy_state(
    name: str, dst_module: nnx.Module, src_module: nnx.Module, skip: tuple[str, ...] = ()
) -> None:
    """Copy every parameter of ``dst_module`` from the same path in ``src_module`` (shapes must agree)."""
    dst = nnx.to_flat_state(nnx.state(dst_module))
    src = dict(nnx.to_flat_state(nnx.state(src_module)))
    missing, shapes = [], []
    for path, var in dst:
        if path not in src:
            missing.append("/".join(map(str, path)))
            continue
        got = src[path].get_value()
        if tuple(got.shape) != tuple(var.get_value().shape):
            shapes.append(f"{'/'.join(map(str, path))}: {tuple(got.shape)} vs {tuple(var.get_value().shape)}")
            continue
        var.set_value(jnp.asarray(got, var.get_value().dtype))
    if missing or shapes:
        raise ValueError(
            f"{name}: checkpoint does not fit the config: missing {missing}, mis-shaped {shapes}"
        )
    nnx.update(dst_module, nnx.from_flat_state(dst))


def load_backbones(params: nnx.State, cfg: ModelConfig, *, siglip=None, dinov2=None, llm=None, key=None):
    """Parameters with the pretrained towers / LLM read from local Hugging Face folders put in.

    Args:
      params: model parameters (e.g. `init_params`); not modified. cfg: their config, whose tower and LLM
        sizes must equal the checkpoints' (the LLM's ``vocab_size`` is the checkpoint's text vocabulary).
      siglip, dinov2, llm: folders for `nn.siglip.from_pretrained`, `nn.dinov2.from_pretrained`,
        `nn.qwen2.from_pretrained` (None = keep that part). A SigLIP pooling head or DINOv2 mask token in the
        checkpoint that the config does not use is ignored.
      key: PRNG key for the appended ``<cot>``/``<act>``/reasoning rows (`Qwen2.resize_vocab`, then
        `init_reasoning_rows`).
    Returns:
      new params (float32 masters).
    """
    from trackvla_jax.nn import dinov2 as dinov2_lib
    from trackvla_jax.nn import qwen2 as qwen2_lib
    from trackvla_jax.nn import siglip as siglip_lib

    model = nnx.merge(graphdef(cfg), jax.tree.map(jnp.asarray, params))
    if siglip is not None:
        _copy_state("siglip", model.siglip, siglip_lib.from_pretrained(siglip))
    if dinov2 is not None:
        _copy_state("dinov2", model.dinov2, dinov2_lib.from_pretrained(dinov2))
    if llm is not None:
        loaded = qwen2_lib.from_pretrained(llm)
        if loaded.config.vocab_size != cfg.text_vocab:
            raise ValueError(
                f"llm: the checkpoint's vocabulary has {loaded.config.vocab_size} rows but "
                f"model.llm.vocab_size is {cfg.text_vocab}; set it to the checkpoint's size"
            )
        key = jax.random.key(0) if key is None else key
        loaded = loaded.resize_vocab(cfg.llm_vocab, key)
        init_reasoning_rows(loaded, cfg.polar, cfg.reason_offset, jax.random.fold_in(key, 1))
        _copy_state("llm", model.llm, loaded)
    return nnx.state(model)
