"""Backbone benchmark: Qwen2-7B prefill / KV-cache decode and SigLIP so400m / DINOv2-L forward passes.

Random bf16 weights (speed only). In the same run it measures the card's own ceilings as the baseline:
a large bf16 matmul (TFLOP/s), a device-to-device copy and a read-only reduction (TB/s), so every figure
is also quoted as a fraction of what this card does. Each model is timed twice: compiled with XLA's
defaults and XLA attention (the baseline), and as recommended for GPUs, with
`trackvla_jax.nn.compiler_options()` (every matmul to cuBLAS) and cuDNN attention. Before timing it
checks on the device that KV-cache decoding equals the full forward pass, and (GPU) that the
recommended settings give the same logits as the defaults.

    python experiments/bench_backbones.py [--out results] [--quick] [--unrolled]

Writes ``backbones_<card>.json`` and ``.md`` into ``--out``, rebuilds ``backbones.md`` from every
``backbones_*.json`` and ``qwen2_profile_*.json`` there (``--summary-only`` does just that), and prints
this run's table last.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax.nn import compiler_options, qwen2, qwen2_config


def _small_qwen2(dtype, attn_impl="xla"):
    cfg = qwen2_config.Qwen2Config(
        vocab_size=512, hidden_size=256, intermediate_size=512, num_hidden_layers=3,
        num_attention_heads=4, num_key_value_heads=2, rope_theta=1e6, dtype=dtype, param_dtype=dtype,
        attn_impl=attn_impl,
    )  # fmt: skip
    return nnx.split(qwen2.Qwen2(cfg, rngs=nnx.Rngs(0)))


def check_decode_equals_forward() -> float:
    """Max |logits(full forward) - logits(prefill + 1-token decodes)| for a small float32 Qwen2 on device."""
    graphdef, state = _small_qwen2(jnp.float32)
    model = nnx.merge(graphdef, state)
    ids = jax.random.randint(jax.random.key(2), (2, 24), 0, model.config.vocab_size)
    with jax.default_matmul_precision("highest"):
        full = model(ids)
        cache = model.init_cache(2, 32)
        h, cache = model.forward_embeds(model.embed(ids[:, :16]), cache=cache)
        outs = [model.logits(h)]
        for t in range(16, 24):
            h, cache = model.forward_embeds(model.embed(ids[:, t : t + 1]), cache=cache)
            outs.append(model.logits(h))
    inc = jnp.concatenate(outs, axis=1)
    return float(jnp.max(jnp.abs(inc - full)))


def check_recommended_settings() -> dict:
    """Logit differences of the recommended GPU settings against XLA's defaults, small Qwen2.

    ``float32`` (highest matmul precision): the compiler options alone (cuBLAS in place of Triton);
    ``bfloat16``: options and cuDNN attention together, against the default bf16 model (the logits' own
    scale is reported beside it).
    """
    out = {}
    ids = jax.random.randint(jax.random.key(3), (2, 40), 0, 512)

    def logits(graphdef, state, options=None):
        return jax.jit(lambda s, i: nnx.merge(graphdef, s)(i), compiler_options=options)(state, ids)

    graphdef, state = _small_qwen2(jnp.float32)
    with jax.default_matmul_precision("highest"):  # not TF32, which the two paths round differently
        ref = logits(graphdef, state)
        tuned = logits(graphdef, state, compiler_options())
    out["float32, cuBLAS options vs defaults, max |diff|"] = float(jnp.max(jnp.abs(tuned - ref)))
    graphdef, state = _small_qwen2(jnp.bfloat16)
    ref = logits(graphdef, state)
    fast = logits(_small_qwen2(jnp.bfloat16, "cudnn")[0], state, compiler_options())
    out["bfloat16, cuBLAS + cuDNN vs defaults, max |diff|"] = float(jnp.max(jnp.abs(fast - ref)))
    out["bfloat16 logits, max |value|"] = float(jnp.max(jnp.abs(ref)))
    return out


def render_card(result: dict) -> list[str]:
    """The markdown section of one card's ``backbones_<card>.json``."""
    c = result["ceilings"]
    base = f"bf16 matmul {c['matmul_tflops']:.0f} TFLOP/s (8192^3), copy {c['copy_tbps']:.2f} TB/s"
    base += " (read + write)"
    if "read_tbps" in c:
        base += f", read-only {c['read_tbps']:.2f} TB/s"
    lines = [
        f"## {result['device']}",
        "",
        f"jax {result['jax']}, bf16 weights (random), `{result['script']}`.",
        f"Baseline measured in the same run: {base}.",
    ]
    lines += [f"Check on this device: {k} = {v:.2e}." for k, v in result.get("checks", {}).items()]
    lines += ["", "| what | compile (s) | time (ms) | rate |", "| --- | ---: | ---: | --- |"]
    lines += [f"| {a} | {b:.1f} | {c_:.2f} | {d} |" for a, b, c_, d in result["rows"]]
    return lines


def render_profile(p: dict) -> list[str]:
    """The markdown section of one ``qwen2_profile_<card>.json`` (experiments/profile_qwen2.py)."""
    from profile_qwen2 import table as profile_table

    # model pieces measured before run_piece named the card carry bench_qwen2's "cuda:0" instead
    card = next((r["device"] for r in p.values() if "device" in r and ":" not in r["device"]), "unknown")
    return [
        f"### Where the Qwen2-7B time goes ({card}, `experiments/profile_qwen2.py`)",
        "",
        "Each piece in its own process. `mlp`: the 3 MLP matmuls of 28 stacked layers alone, at 1 and",
        "800 tokens: `scan` slices the weights per layer as `Qwen2` does, `scan_reduce` writes the 1-token",
        "matmuls as multiply-and-sum, `separate` gives every layer its own arrays (nothing to slice).",
        "`dsf`: XLA's dynamic-slice fusion enabled. `attention x28`: one layer's attention at 800 queries",
        "x 1024 slots, times 28. Model variants: `dsf` as above, `unrollN` layers per scan iteration,",
        "`cudnn` attention, `cublas-only` = `xla_gpu_enable_triton_gemm=False`. The script updates the",
        "pieces it reruns, so the lines above and the table may come from different runs on this card.",
        "",
        *profile_table(p),
    ]


def write_summary(out: Path) -> None:
    """Rebuild ``backbones.md`` from every ``backbones_*.json`` and ``qwen2_profile_*.json`` in ``out``."""
    lines = ["# Backbone benchmark", "", "One section per card, by `experiments/bench_backbones.py`.", ""]
    for path in sorted(out.glob("backbones_*.json")):
        lines += [*render_card(json.loads(path.read_text())), ""]
        slug = path.stem.removeprefix("backbones_")
        prof = out / f"qwen2_profile_{slug}.json"
        if prof.exists():
            lines += [*render_profile(json.loads(prof.read_text())), ""]
    (out / "backbones.md").write_text("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--quick", action="store_true", help="vision at batch 4 only")
    ap.add_argument("--unrolled", action="store_true", help="also the fully unrolled Qwen2 (compiles ~1 min)")
    ap.add_argument("--summary-only", action="store_true", help="only rebuild backbones.md")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.summary_only:
        write_summary(out)
        return

    from _bench_qwen2 import bench_qwen2
    from _bench_vision import bench_vision

    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", str(dev))
    print(f"device: {card} ({dev.platform})", flush=True)
    tuned = compiler_options()
    gpu = dev.platform == "gpu"

    checks = {"KV-cache decode vs full forward, float32, max |diff|": check_decode_equals_forward()}
    if gpu:
        try:
            checks.update(check_recommended_settings())
        except Exception as e:  # e.g. cuDNN attention unavailable: the timings below say so again
            print(f"check of the recommended settings failed: {type(e).__name__}: {str(e)[:300]}")
    print(f"checks: {json.dumps(checks)}", flush=True)
    if checks["KV-cache decode vs full forward, float32, max |diff|"] > 1e-4:
        raise SystemExit(f"decode check failed: {checks}")

    ceil = common.card_ceilings()
    print(f"baseline: {json.dumps(ceil)}", flush=True)
    read_rate = max(ceil["read_tbps"], ceil["copy_tbps"])  # the faster measured stream sets the floor

    settings = [("XLA defaults", "xla", None)]
    if gpu:
        settings.append(("cuBLAS + cuDNN attention", "cudnn", tuned))
    rows, qwen, vision = [], {}, []

    def qwen2_rows(label, unroll, attn_impl, options):
        try:
            q = bench_qwen2(
                qwen2_config.QWEN2_7B, seq_len=800, cache_len=1024, repeats=10, scan_unroll=unroll,
                attn_impl=attn_impl, compiler_options=options,
            )  # fmt: skip
        except Exception as e:  # one variant failing (e.g. out of memory) must not lose the rest
            qwen[label] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"Qwen2-7B ({label}) failed: {qwen[label]['error']}", flush=True)
            return
        roofline_ms = q["params"] * 2 / (read_rate * 1e12) * 1e3  # every weight read once
        q["decode_roofline_ms"] = roofline_ms
        qwen[label] = {k: v for k, v in q.items() if not k.endswith("runs_s")}
        print(json.dumps(qwen[label]), flush=True)
        rows.append((
            f"Qwen2-7B prefill, 800 tokens, batch 1 ({label})", q["prefill_compile_s"], 1e3 * q["prefill_s"],
            f"{q['prefill_tflops']:.0f} TFLOP/s "
            f"({q['prefill_tflops'] / ceil['matmul_tflops']:.0%} of matmul)",
        ))  # fmt: skip
        rows.append((
            f"Qwen2-7B decode, 1 token, 1024-slot cache ({label})", q["decode_compile_s"],
            1e3 * q["decode_s"],
            f"{q['decode_weight_gbps'] / 1e3:.2f} TB/s of weights; {1e3 * q['decode_s'] / roofline_ms:.2f}x "
            f"the {roofline_ms:.1f} ms read roofline",
        ))  # fmt: skip

    for label, attn_impl, options in settings:
        qwen2_rows(f"layer scan, {label}", 1, attn_impl, options)

    for name in ("siglip-so400m-patch14-224", "dinov2-large"):
        for label, attn_impl, options in settings:
            for b in (4,) if args.quick or options else (1, 4, 16):
                try:
                    r = bench_vision(name, batch=b, image=224, iters=20, attn_impl=attn_impl,
                                     compiler_options=options)  # fmt: skip
                except Exception as e:
                    print(f"{name} ({label}) failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
                    continue
                vision.append(r)
                print(json.dumps(r), flush=True)
                rows.append((
                    f"{name} 224 px, batch {b} ({label})", r["compile_s"], r["median_ms"],
                    f"{r['tflops']:.0f} TFLOP/s, {r['images_per_s']:.0f} img/s",
                ))  # fmt: skip

    def write() -> dict:
        result = {
            "device": card,
            "platform": dev.platform,
            "jax": jax.__version__,
            "script": "experiments/bench_backbones.py" + (" --quick" if args.quick else ""),
            "ceilings": ceil,
            "checks": checks,
            "compiler_options": tuned,
            "qwen2_7b": qwen,
            "vision": vision,
            "rows": rows,
        }
        (out / f"backbones_{common.slug(card)}.json").write_text(json.dumps(result, indent=1))
        write_summary(out)
        return result

    result = write()
    if args.unrolled:  # last: its compile is the longest; a timeout there loses nothing else
        label, attn_impl, options = settings[-1]
        qwen2_rows(f"unrolled layers, {label}", True, attn_impl, options)
        result = write()
    print("\n".join(render_card(result)))


if __name__ == "__main__":
    main()
