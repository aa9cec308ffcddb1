"""Where the time of a Qwen2-7B prefill and one-token decode goes, and which variants change it.

Every piece runs in its own process (a compiler crash or an out-of-memory in one loses nothing else)
on random bf16 weights:

* ``ceilings``: bf16 matmul at 8192^3, device copy (read + write) and a read-only reduction.
* ``mlp`` / ``mlp_dsf`` / ``mlp_cublas``: the layer MLP alone (gate, up and down: 81% of the
  weights) over 28 stacked layers at 1 and 800 tokens. Weights as ``lax.scan`` xs (what `Qwen2`
  does); at 1 token also as a multiply-and-reduce instead of a matmul; and 28 separate weight
  arrays in an unrolled loop (no slicing at all: the floor). ``mlp_dsf`` repeats it with XLA's
  dynamic-slice fusion enabled, ``mlp_cublas`` with XLA's Triton GEMM fusions disabled (every
  matmul to cuBLAS).
* ``attention``: one layer's attention at prefill shapes (800 queries over 1024 cache slots, 28 query
  heads on 4 kv heads), XLA einsums against cuDNN, times 28.
* ``model:<variant>``: the whole model through `_bench_qwen2.bench_qwen2` (prefill of 800 tokens into a
  1024-slot cache, then 1-token decodes) for each variant in `MODEL_VARIANTS`.

    python experiments/profile_qwen2.py [--out results] [--only mlp,model:scan]

Writes ``qwen2_profile_<card>.json`` into ``--out`` (updating the pieces it ran, when the file exists)
and prints a table last. ``--tiny`` runs every piece on a small config (a CPU smoke run; compiler
options that a backend lacks are reported as errors).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # common and _bench_qwen2 sit beside this file
import common  # noqa: E402

DSF = {"xla_gpu_enable_dynamic_slice_fusion": True}
CUBLAS = {"xla_gpu_enable_triton_gemm": False}
MLP_PIECES = {"mlp": None, "mlp_dsf": DSF, "mlp_cublas": CUBLAS}  # name -> compiler options

# name -> keyword arguments of bench_qwen2
MODEL_VARIANTS: dict[str, dict] = {
    "scan": {},
    "scan+dsf": {"compiler_options": DSF},
    "unroll2": {"scan_unroll": 2},
    "unroll4": {"scan_unroll": 4},
    "unroll4+dsf": {"scan_unroll": 4, "compiler_options": DSF},
    "cudnn": {"attn_impl": "cudnn"},
    "cudnn+dsf": {"attn_impl": "cudnn", "compiler_options": DSF},
    "cublas-only": {"compiler_options": CUBLAS},
    "cublas-only+cudnn": {"attn_impl": "cudnn", "compiler_options": CUBLAS},
    "cublas+cudnn+unroll4": {"attn_impl": "cudnn", "compiler_options": CUBLAS, "scan_unroll": 4},
    "cublas+cudnn+unroll7": {"attn_impl": "cudnn", "compiler_options": CUBLAS, "scan_unroll": 7},
    "cublas+cudnn+unrolled": {"attn_impl": "cudnn", "compiler_options": CUBLAS, "scan_unroll": True},
}
PIECES = ("ceilings", *MLP_PIECES, "attention", *(f"model:{v}" for v in MODEL_VARIANTS))


def _median_ms(fn, *args, iters: int = 10) -> float:

    return 1e3 * common.median_time(fn, *args, iters=iters)


def _shapes(tiny: bool) -> dict:
    if tiny:
        return dict(layers=2, d=64, f=128, tokens=16, slots=32, heads=4, kv=2, hd=16)
    return dict(layers=28, d=3584, f=18944, tokens=800, slots=1024, heads=28, kv=4, hd=128)  # Qwen2-7B


def piece_ceilings(tiny: bool) -> dict:

    return common.card_ceilings(512, 1 << 21) if tiny else common.card_ceilings()


def _mlp(x, g, u, d):
    import jax

    return (jax.nn.silu(x @ g) * (x @ u)) @ d


def _mlp_reduce(x, g, u, d):
    """The same MLP with each matmul written as a broadcast multiply and a float32 sum (x: [M, D])."""
    import jax
    import jax.numpy as jnp

    def mv(a, w):  # [M, K] x [K, N] -> [M, N]
        return jnp.sum(a.astype(jnp.float32)[:, :, None] * w, axis=1).astype(a.dtype)

    return mv(jax.nn.silu(mv(x, g)) * mv(x, u), d)


def piece_mlp(tiny: bool, options: dict | None) -> dict:
    import jax
    import jax.numpy as jnp

    s = _shapes(tiny)
    n, d, f = s["layers"], s["d"], s["f"]
    keys = jax.random.split(jax.random.key(0), 3)
    make = jax.jit(lambda k, shape: 0.02 * jax.random.normal(k, shape, jnp.bfloat16), static_argnums=1)
    stacked = (make(keys[0], (n, d, f)), make(keys[1], (n, d, f)), make(keys[2], (n, f, d)))
    jax.block_until_ready(stacked)
    weight_bytes = sum(w.nbytes for w in stacked)

    def scanned(body):
        def run(x, ws):
            return jax.lax.scan(lambda h, w: (h + body(h, *w), None), x, ws)[0]

        return run

    def unrolled(x, ws):
        for w in ws:
            x = x + _mlp(x, *w)
        return x

    out = {"weight_gb": weight_bytes / 1e9}
    forms = {"scan": (scanned(_mlp), stacked)}
    forms["scan_reduce"] = (scanned(_mlp_reduce), stacked)
    for tokens in (1, s["tokens"]):
        x = jnp.ones((tokens, d), jnp.bfloat16)
        for name, (fn, ws) in forms.items():
            if name == "scan_reduce" and tokens > 1:
                continue
            try:
                compiled = jax.jit(fn).lower(x, ws).compile(options)
                out[f"{name}_t{tokens}_ms"] = _median_ms(compiled, x, ws)
            except Exception as e:  # an option this backend lacks, or a kernel it cannot build
                out[f"{name}_t{tokens}_error"] = f"{type(e).__name__}: {str(e)[:200]}"
    # the floor: separate arrays per layer, nothing to slice (made last: it needs a second copy)
    separate = [tuple(w[i] for w in stacked) for i in range(n)]
    del stacked
    jax.block_until_ready(separate)
    for tokens in (1, s["tokens"]):
        x = jnp.ones((tokens, d), jnp.bfloat16)
        compiled = jax.jit(unrolled).lower(x, separate).compile(options)
        out[f"separate_t{tokens}_ms"] = _median_ms(compiled, x, separate)
    return out


def piece_attention(tiny: bool) -> dict:
    import jax
    import jax.numpy as jnp

    from trackvla_jax.nn import decoder

    s = _shapes(tiny)
    b, t, m, h, kv, hd = 1, s["tokens"], s["slots"], s["heads"], s["kv"], s["hd"]
    ks = jax.random.split(jax.random.key(0), 3)
    q = jax.random.normal(ks[0], (b, t, h, hd), jnp.bfloat16)
    k = jax.random.normal(ks[1], (b, m, kv, hd), jnp.bfloat16)
    v = jax.random.normal(ks[2], (b, m, kv, hd), jnp.bfloat16)
    allowed = (jnp.arange(m)[None, :] <= jnp.arange(t)[:, None])[None]
    out = {"layers": s["layers"]}
    ref = None
    for impl in ("xla", "cudnn"):
        fn = jax.jit(lambda q, k, v, a, impl=impl: decoder.attention(q, k, v, a, impl))
        try:
            y = fn(q, k, v, allowed)
            out[f"{impl}_ms"] = s["layers"] * _median_ms(fn, q, k, v, allowed)
        except Exception as e:
            out[f"{impl}_error"] = f"{type(e).__name__}: {str(e)[:200]}"
            continue
        if ref is None:
            ref = y.astype(jnp.float32)
        else:
            out[f"{impl}_max_abs_vs_xla"] = float(jnp.max(jnp.abs(y.astype(jnp.float32) - ref)))
    return out


def piece_model(tiny: bool, variant: str, out_dir: Path) -> dict:
    import jax.numpy as jnp
    from _bench_qwen2 import TINY, bench_qwen2

    from trackvla_jax.nn.qwen2_config import QWEN2_7B

    kwargs = dict(MODEL_VARIANTS[variant])
    hlo = out_dir / "hlo" / variant.replace("+", "_") if variant in ("scan", "scan+dsf") else None
    if tiny:
        r = bench_qwen2(TINY, 16, jnp.float32, cache_len=32, repeats=3, hlo_dir=hlo, **kwargs)
    else:
        r = bench_qwen2(QWEN2_7B, 800, jnp.bfloat16, cache_len=1024, repeats=10, hlo_dir=hlo, **kwargs)
    return {k: v for k, v in r.items() if not k.endswith("runs_s")}


def run_piece(name: str, tiny: bool, out_dir: Path) -> dict:
    import jax

    if name == "ceilings":
        result = piece_ceilings(tiny)
    elif name in MLP_PIECES:
        result = piece_mlp(tiny, MLP_PIECES[name])
    elif name == "attention":
        result = piece_attention(tiny)
    elif name.startswith("model:"):
        result = piece_model(tiny, name.split(":", 1)[1], out_dir)
    else:
        raise ValueError(f"piece: expected one of {PIECES}, got {name!r}")
    dev = jax.devices()[0]
    # last, so that the card's name replaces the device string a piece may report (bench_qwen2's "cuda:0")
    return {**result, "piece": name, "device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__}


def _last_error_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if "Error" in ln or "error" in ln]
    return (lines[-1] if lines else text.strip())[:160]


def table(results: dict[str, dict]) -> list[str]:
    c = results.get("ceilings", {})
    lines = []
    if "matmul_tflops" in c:
        lines.append(
            f"ceilings: bf16 matmul {c['matmul_tflops']:.0f} TFLOP/s, copy {c['copy_tbps']:.2f} TB/s "
            f"(read + write), read-only {c['read_tbps']:.2f} TB/s"
        )
    for key in MLP_PIECES:
        r = results.get(key, {})
        cells = [f"{k[:-3]} {v:.2f} ms" for k, v in r.items() if k.endswith("_ms")]
        cells += [f"{k}: {v}" for k, v in r.items() if k.endswith("_error")]
        if cells:
            lines.append(f"{key} ({r.get('weight_gb', 0):.1f} GB of weights): " + ", ".join(cells))
    skip = ("piece", "device", "jax", "wall_s")
    a = {k: v for k, v in results.get("attention", {}).items() if k not in skip}
    if a:
        lines.append(
            "attention x28: "
            + ", ".join(f"{k}: {v:.3g}" if isinstance(v, float) else f"{k}: {v}" for k, v in a.items())
        )
    lines += [
        "",
        "| variant | prefill compile (s) | prefill (ms) | TFLOP/s | decode compile (s) | decode (ms) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for v in MODEL_VARIANTS:
        r = results.get(f"model:{v}")
        if r is None:
            continue
        if "error" in r:
            lines.append(f"| {v} | failed: {_last_error_line(r['error'])} | | | | |")
            continue
        lines.append(
            f"| {v} | {r['prefill_compile_s']:.1f} | {1e3 * r['prefill_s']:.2f} | {r['prefill_tflops']:.0f} "
            f"| {r['decode_compile_s']:.1f} | {1e3 * r['decode_s']:.2f} |"
        )
    return lines


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results")
    ap.add_argument("--only", default="", help="comma-separated pieces (default: all)")
    ap.add_argument("--tiny", action="store_true", help="small shapes (CPU smoke run)")
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds allowed per piece")
    ap.add_argument("--piece", help=argparse.SUPPRESS)  # internal: run one piece in this process
    ap.add_argument("--json", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.piece:
        sys.path.insert(0, str(HERE.parent))
        Path(args.json).write_text(json.dumps(run_piece(args.piece, args.tiny, out_dir)))
        return {}

    pieces = [p for p in args.only.split(",") if p] or list(PIECES)
    unknown = [p for p in pieces if p not in PIECES]
    if unknown:
        raise SystemExit(f"--only: unknown piece(s) {unknown}; expected some of {list(PIECES)}")
    results: dict[str, dict] = {}
    for name in pieces:
        tmp = out_dir / f".piece_{name.replace(':', '_').replace('+', '_')}.json"
        cmd = [sys.executable, __file__, "--piece", name, "--json", str(tmp), "--out", str(out_dir)]
        cmd += ["--tiny"] if args.tiny else []
        t0 = time.perf_counter()
        print(f"[{name}] running", flush=True)
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=os.environ)
            ok = proc.returncode == 0 and tmp.exists()
            results[name] = (
                json.loads(tmp.read_text())
                if ok
                else {"error": f"exit {proc.returncode}: " + (proc.stderr or "").strip()[-400:]}
            )
        except subprocess.TimeoutExpired:
            results[name] = {"error": f"timed out after {args.timeout:.0f} s"}
        tmp.unlink(missing_ok=True)
        results[name]["wall_s"] = time.perf_counter() - t0
        print(f"[{name}] {json.dumps(results[name])}", flush=True)

    card = next((r["device"] for r in results.values() if "device" in r), "unknown")
    path = out_dir / f"qwen2_profile_{common.slug(card)}.json"
    if path.exists():  # pieces run now replace their earlier results; the others are kept
        results = {**json.loads(path.read_text()), **results}
    path.write_text(json.dumps(results, indent=1))
    print("\n".join(table(results)))
    return results


if __name__ == "__main__":
    main()
