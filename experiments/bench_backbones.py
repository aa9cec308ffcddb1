"""Backbone benchmark: Qwen2-7B prefill / KV-cache decode and SigLIP so400m / DINOv2-L forward passes.

Random bf16 weights (speed only). In the same run it measures the card's own ceilings as the baseline:
a large bf16 matmul (TFLOP/s) and a device-to-device copy (TB/s), so every figure is also quoted as a
fraction of what this card does. It first checks, on the device, that KV-cache decoding equals the full
forward pass for a small Qwen2 in float32.

    python experiments/bench_backbones.py [--out results] [--quick]

Writes ``backbones.json`` and ``backbones.md`` into ``--out`` and prints the table last.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from _bench_qwen2 import bench_qwen2
from _bench_vision import bench_vision

from trackvla_jax.nn import qwen2


def _median_time(fn, *args, iters=10):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def card_ceilings(n: int = 8192) -> dict:
    """Measured bf16 matmul TFLOP/s and copy bandwidth (bytes read + written) of this device."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.bfloat16)
    mm = jax.jit(lambda x, y: x @ y)
    t_mm = _median_time(mm, a, b)
    buf = jnp.ones((1 << 30) // 2, jnp.bfloat16)  # 1 GiB
    cp = jax.jit(lambda x: x + jnp.bfloat16(1))
    t_cp = _median_time(cp, buf)
    return {"matmul_tflops": 2 * n**3 / t_mm / 1e12, "copy_tbps": 2 * buf.nbytes / t_cp / 1e12}


def check_decode_equals_forward() -> float:
    """Max |logits(full forward) - logits(prefill + 1-token decodes)| for a small float32 Qwen2 on device."""
    from flax import nnx

    cfg = qwen2.Qwen2Config(
        vocab_size=512,
        hidden_size=128,
        intermediate_size=256,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        rope_theta=1e6,
    )
    model = qwen2.Qwen2(cfg, rngs=nnx.Rngs(0))
    ids = jax.random.randint(jax.random.key(2), (2, 24), 0, cfg.vocab_size)
    with jax.default_matmul_precision("highest"):
        full = model(ids)
        cache = qwen2.init_cache(cfg, 2, 32)
        h, cache = model.forward_embeds(model.embed(ids[:, :16]), cache=cache)
        outs = [model.logits(h)]
        for t in range(16, 24):
            h, cache = model.forward_embeds(model.embed(ids[:, t : t + 1]), cache=cache)
            outs.append(model.logits(h))
    inc = jnp.concatenate(outs, axis=1)
    return float(jnp.max(jnp.abs(inc - full)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--quick", action="store_true", help="fewer sizes (smoke run)")
    ap.add_argument("--skip-unrolled", action="store_true", help="only the scanned-layer Qwen2")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", str(dev))
    print(f"device: {card} ({dev.platform})", flush=True)

    err = check_decode_equals_forward()
    print(f"check: KV-cache decode vs full forward, small float32 Qwen2: max |diff| = {err:.2e}", flush=True)
    if err > 1e-4:
        raise SystemExit(f"decode check failed: {err}")

    ceil = card_ceilings()
    print(
        f"baseline: bf16 matmul {ceil['matmul_tflops']:.0f} TFLOP/s, copy {ceil['copy_tbps']:.2f} TB/s",
        flush=True,
    )

    rows = []
    variants = {}

    def qwen2_rows(label, unroll):
        try:
            q = bench_qwen2(qwen2.QWEN2_7B, seq_len=800, cache_len=1024, repeats=5, scan_unroll=unroll)
        except Exception as e:  # one variant failing (e.g. out of memory) must not lose the rest
            variants[label] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"Qwen2-7B ({label}) failed: {variants[label]['error']}", flush=True)
            return
        variants[label] = q
        print(json.dumps({k: v for k, v in q.items() if not k.endswith("runs_s")}), flush=True)
        rows.append(
            (
                f"Qwen2-7B prefill, 800 tokens, batch 1 ({label})",
                q["prefill_compile_s"],
                1e3 * q["prefill_s"],
                f"{q['prefill_tflops']:.0f} TFLOP/s "
                f"({q['prefill_tflops'] / ceil['matmul_tflops']:.0%} of matmul)",
            )
        )
        # the decode floor: every weight read once at the card's measured memory rate (the copy's read +
        # write traffic per second: a read-only stream runs at least that fast)
        roofline_ms = q["params"] * 2 / (ceil["copy_tbps"] * 1e12) * 1e3
        q["decode_roofline_ms"] = roofline_ms
        rows.append(
            (
                f"Qwen2-7B decode, 1 token, 1024-slot cache ({label})",
                q["decode_compile_s"],
                1e3 * q["decode_s"],
                f"{q['decode_weight_gbps'] / 1e3:.2f} TB/s of weights; "
                f"{1e3 * q['decode_s'] / roofline_ms:.2f}x "
                f"the {roofline_ms:.1f} ms read roofline",
            )
        )

    qwen2_rows("layer scan", 1)
    vision = []
    batches = (4,) if args.quick else (1, 4, 16)
    for name in ("siglip-so400m-patch14-224", "dinov2-large"):
        for b in batches:
            r = bench_vision(name, batch=b, image=224, iters=20)
            vision.append(r)
            print(json.dumps(r), flush=True)
            rows.append(
                (
                    f"{name} 224 px, batch {b}",
                    r["compile_s"],
                    r["median_ms"],
                    f"{r['tflops']:.0f} TFLOP/s, {r['images_per_s']:.0f} img/s",
                )
            )
        try:
            r = bench_vision(name, batch=4, image=224, iters=20, attn_impl="cudnn")
        except Exception as e:  # cuDNN attention is optional (needs a GPU and a supported head size)
            print(f"{name} with cuDNN attention failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
            continue
        vision.append(r)
        rows.append(
            (
                f"{name} 224 px, batch 4, cuDNN attention",
                r["compile_s"],
                r["median_ms"],
                f"{r['tflops']:.0f} TFLOP/s, {r['images_per_s']:.0f} img/s",
            )
        )

    def write_report() -> list[str]:
        result = {
            "device": card,
            "platform": dev.platform,
            "jax": jax.__version__,
            "ceilings": ceil,
            "decode_check_max_abs": err,
            "qwen2_7b": variants,
            "vision": vision,
        }
        (out / "backbones.json").write_text(json.dumps(result, indent=1))
        lines = [
            "# Backbone benchmark",
            "",
            f"Device: **{card}**, jax {jax.__version__}, bf16 weights (random), "
            "`experiments/bench_backbones.py`.",
            f"Baseline measured in the same run: bf16 matmul {ceil['matmul_tflops']:.0f} TFLOP/s (8192^3), "
            f"device copy {ceil['copy_tbps']:.2f} TB/s (read + write).",
            "Check: KV-cache decoding equals the full forward pass on this device "
            f"(max |diff| {err:.1e}, float32).",
            "",
            "| what | compile (s) | time (ms) | rate |",
            "| --- | ---: | ---: | --- |",
        ]
        lines += [f"| {a} | {b:.1f} | {c:.2f} | {d} |" for a, b, c, d in rows]
        (out / "backbones.md").write_text("\n".join(lines) + "\n")
        return lines

    lines = write_report()
    if not args.skip_unrolled:  # last: its compile is the longest; a timeout there loses nothing else
        qwen2_rows("unrolled layers", True)
        lines = write_report()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
