"""Qwen2 timings for the backbone benchmark: compile, prefill and one-token KV-cache decode.

Weights are random (drawn by a jitted initialiser straight on the device, never on the host), so the
numbers measure speed only. Run ``python experiments/_bench_qwen2.py`` on a GPU for the 7B model in
bfloat16, or ``--tiny`` for a smoke run on CPU; the result is printed as JSON.

``prefill_tflops`` counts the computation actually performed: 2 x (multiply-adds) of every matmul in
the layers, the attention score and value products of the T prompt tokens against all ``cache_len``
slots (masked entries are computed too), and the LM head for the one position whose logits are read.
``prefill_causal_tflops`` counts attention only over the causal prefix (T(T+1)/2 pairs), the usual
"model FLOPs" convention. The decode bandwidth counts the bytes of
the weights read per step (every layer, the final norm and the LM head; one embedding row), not the
KV cache, which is reported separately.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

if __package__ in (None, ""):  # run as a script from anywhere: make the package importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trackvla_jax import flops
from trackvla_jax.nn.kv_cache import init_cache
from trackvla_jax.nn.qwen2 import Qwen2, count_params
from trackvla_jax.nn.qwen2_config import QWEN2_7B, Qwen2Config

TINY = Qwen2Config(
    vocab_size=256, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
    num_attention_heads=4, num_key_value_heads=2, rope_theta=1e6,
)  # fmt: skip


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def bench_qwen2(
    cfg: Qwen2Config = QWEN2_7B,
    seq_len: int = 800,
    dtype=jnp.bfloat16,
    *,
    cache_len: int = 1024,
    batch: int = 1,
    repeats: int = 5,
    seed: int = 0,
    scan_unroll: int | bool = 1,
    attn_impl: str = "xla",
    compiler_options: dict | None = None,
    hlo_dir: Path | None = None,
) -> dict:
    """Time prefill (``seq_len`` tokens into a ``cache_len`` cache) and single-token decode steps.

    ``compiler_options`` (XLA debug options, e.g. ``{"xla_gpu_enable_dynamic_slice_fusion": True}``)
    go to both compilations; with ``hlo_dir`` the optimised HLO of each is written there.
    Returns a dict of seconds (compile times, medians of ``repeats`` runs), the achieved prefill
    TFLOP/s, the decode weight-read bandwidth in GB/s and the device used.
    """
    if seq_len + repeats + 1 > cache_len:
        raise ValueError(
            f"cache_len: {cache_len} cannot hold seq_len {seq_len} plus {repeats + 1} decode steps"
        )
    cfg = dataclasses.replace(
        cfg, dtype=dtype, param_dtype=dtype, scan_unroll=scan_unroll, attn_impl=attn_impl
    )
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: Qwen2(cfg, rngs=nnx.Rngs(seed))))

    # the rbg generator compiles much faster than threefry (and the values only need to be non-degenerate)
    init = jax.jit(lambda: nnx.state(Qwen2(cfg, rngs=nnx.Rngs(jax.random.key(seed, impl="rbg")))))
    state, init_s = _timed(init)

    def run(state, ids, cache):
        model = nnx.merge(graphdef, state)
        hidden, cache = model.forward_embeds(model.embed(ids), cache=cache)
        return model.logits(hidden[:, -1:]), cache

    step = jax.jit(run, donate_argnums=2)
    new_cache = jax.jit(lambda: init_cache(cfg, batch, cache_len))
    rng = np.random.default_rng(seed)
    prompt = jnp.asarray(rng.integers(0, cfg.vocab_size, (batch, seq_len)), jnp.int32)
    token = jnp.asarray(rng.integers(0, cfg.vocab_size, (batch, 1)), jnp.int32)

    cache = jax.block_until_ready(new_cache())
    t0 = time.perf_counter()
    prefill = step.lower(state, prompt, cache).compile(compiler_options)
    prefill_compile_s = time.perf_counter() - t0
    prefill_times = []
    for _ in range(repeats + 1):  # the first run is a warm-up
        cache = jax.block_until_ready(new_cache())
        (_, cache), dt = _timed(prefill, state, prompt, cache)
        prefill_times.append(dt)

    t0 = time.perf_counter()
    decode = step.lower(state, token, cache).compile(compiler_options)
    decode_compile_s = time.perf_counter() - t0
    if hlo_dir is not None:
        hlo_dir.mkdir(parents=True, exist_ok=True)
        (hlo_dir / "prefill.hlo.txt").write_text(prefill.as_text())
        (hlo_dir / "decode.hlo.txt").write_text(decode.as_text())
    decode_times = []
    for _ in range(repeats + 1):
        (_, cache), dt = _timed(decode, state, token, cache)
        decode_times.append(dt)

    prefill_s = statistics.median(prefill_times[1:])
    decode_s = statistics.median(decode_times[1:])
    itemsize = jnp.dtype(dtype).itemsize
    n_params = count_params(cfg)
    embed_rows = cfg.vocab_size * cfg.hidden_size
    # tied: the embedding is the head and is read whole; untied: the head plus one embedding row per token
    read_params = n_params if cfg.tie_word_embeddings else n_params - embed_rows + cfg.hidden_size * batch
    head_flops = 2.0 * batch * cfg.hidden_size * cfg.vocab_size
    prefill_flops = batch * flops.llm_forward(cfg, seq_len, cache_len) + head_flops
    causal_flops = batch * flops.llm_forward(cfg, seq_len, (seq_len + 1) / 2) + head_flops
    cache_bytes = 2 * cfg.num_hidden_layers * batch * cache_len * cfg.kv_dim * itemsize
    return {
        "device": str(jax.devices()[0]),
        "dtype": jnp.dtype(dtype).name,
        "scan_unroll": scan_unroll,
        "attn_impl": attn_impl,
        "compiler_options": compiler_options or {},
        "params": n_params,
        "batch": batch,
        "seq_len": seq_len,
        "cache_len": cache_len,
        "init_s": init_s,
        "prefill_compile_s": prefill_compile_s,
        "prefill_s": prefill_s,
        "prefill_tflops": prefill_flops / prefill_s / 1e12,
        "prefill_causal_tflops": causal_flops / prefill_s / 1e12,
        "prefill_tokens_per_s": batch * seq_len / prefill_s,
        "decode_compile_s": decode_compile_s,
        "decode_s": decode_s,
        "decode_tokens_per_s": batch / decode_s,
        "decode_weight_gbps": read_params * itemsize / decode_s / 1e9,
        "decode_cache_gbps": cache_bytes / decode_s / 1e9,
        "prefill_runs_s": prefill_times,
        "decode_runs_s": decode_times,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="a tiny float32 config (CPU smoke run)")
    parser.add_argument("--seq-len", type=int, default=None)
    parser.add_argument("--cache-len", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--unroll", action="store_true", help="unroll the layer scan completely")
    args = parser.parse_args(argv)
    if args.tiny:
        result = bench_qwen2(
            TINY, args.seq_len or 16, jnp.float32, cache_len=args.cache_len or 32, repeats=args.repeats,
            scan_unroll=args.unroll or 1,
        )  # fmt: skip
    else:
        result = bench_qwen2(
            QWEN2_7B,
            args.seq_len or 800,
            jnp.bfloat16,
            cache_len=args.cache_len or 1024,
            repeats=args.repeats,
            scan_unroll=args.unroll or 1,
        )
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
