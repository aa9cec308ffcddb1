"""Forward-pass benchmark of the SigLIP and DINOv2 towers (random weights, initialised on the device).

Run from the repository root (or with the package installed)::

    python -m experiments._bench_vision --name siglip-so400m-patch14-224 --batch 32 --image 224
    python -m experiments._bench_vision --name dinov2-large --batch 32 --image 224 --attn-impl cudnn
    python -m experiments._bench_vision --tiny          # tiny configs, a CPU smoke run

`bench_vision` returns a dict: compile time, median / min steady-state forward time (each call blocked
on), images per second, and TFLOP/s from an analytic count of the matmul FLOPs (2 per multiply-add:
patch embedding, q/k/v/out projections, attention scores and values, FFN, SigLIP's pooling head; norms,
activations, softmax and the position-embedding resize are not counted). XLA's ``cost_analysis`` is not
used: it counts the body of the layer scan once, not once per layer.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp
from flax import nnx

from trackvla_jax import flops
from trackvla_jax.nn import dinov2, siglip, vit

__all__ = ["bench_vision", "forward_flops"]

TINY = {
    "tiny-siglip": siglip.SiglipVisionConfig(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=3,
        num_attention_heads=4,
        patch_size=14,
        image_size=56,
    ),
    "tiny-dinov2": dinov2.Dinov2Config(
        hidden_size=64,
        num_hidden_layers=3,
        num_attention_heads=4,
        patch_size=14,
        image_size=56,
        num_register_tokens=2,
        use_swiglu_ffn=True,
    ),
}


def _config(name):
    for table in (siglip.CONFIGS, dinov2.CONFIGS, TINY):
        if name in table:
            return table[name]
    if isinstance(name, siglip.SiglipVisionConfig | dinov2.Dinov2Config):
        return name
    known = sorted([*siglip.CONFIGS, *dinov2.CONFIGS, *TINY])
    raise ValueError(f"name: expected one of {known} or a config object, got {name!r}")


def forward_flops(cfg, batch: int, height: int, width: int) -> float:
    """Matmul FLOPs of one forward pass (2 per multiply-add) at ``batch`` images of ``height x width``."""
    head = isinstance(cfg, siglip.SiglipVisionConfig) and cfg.use_head
    return batch * sum(flops.tower_forward(cfg, height, width, pooling_head=head))


def _build(cfg, dtype, attn_impl: str, remat: bool):
    cfg = dataclasses.replace(cfg, attn_impl=attn_impl)
    if isinstance(cfg, siglip.SiglipVisionConfig):
        model = vit.init_params(lambda: siglip.SiglipVision(cfg, dtype=dtype, remat=remat, rngs=nnx.Rngs(0)))
        return model, (lambda m, x: m.encode(x)) if cfg.use_head else (lambda m, x: m(x))
    model = vit.init_params(lambda: dinov2.Dinov2(cfg, dtype=dtype, remat=remat, rngs=nnx.Rngs(0)))
    return model, lambda m, x: m(x)


def bench_vision(
    name,
    batch: int = 4,
    image: int | tuple[int, int] = 224,
    dtype=jnp.bfloat16,
    *,
    iters: int = 20,
    warmup: int = 3,
    attn_impl: str = "xla",
    remat: bool = False,
    compiler_options: dict | None = None,
) -> dict:
    """Time the forward pass of a named tower (a key of `siglip.CONFIGS`, `dinov2.CONFIGS` or ``TINY``, or
    a config object) on ``batch`` random ``image x image`` (or ``(H, W)``) inputs, parameters in ``dtype``.

    Returns:
      dict with ``compile_s``, ``median_ms``, ``min_ms``, ``images_per_s``, ``tflops`` (analytic FLOPs /
      median time), ``gflop`` (per forward), ``params``, ``device`` and the inputs.
      ``compiler_options``: XLA options for the compilation (e.g. `trackvla_jax.nn.compiler_options()`).
    """
    cfg = _config(name)
    h, w = (image, image) if isinstance(image, int) else tuple(image)
    model, call = _build(cfg, dtype, attn_impl, remat)
    graphdef, state = nnx.split(model)
    fwd = jax.jit(lambda s, x: call(nnx.merge(graphdef, s), x))
    images = jax.random.normal(jax.random.key(1), (batch, h, w, cfg.num_channels), jnp.float32)

    t0 = time.perf_counter()
    compiled = fwd.lower(state, images).compile(compiler_options)
    compile_s = time.perf_counter() - t0

    for _ in range(warmup):
        jax.block_until_ready(compiled(state, images))
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(compiled(state, images))
        times.append(time.perf_counter() - t)
    median = statistics.median(times)
    flops = forward_flops(cfg, batch, h, w)
    n_params = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    return {
        "name": name if isinstance(name, str) else type(cfg).__name__,
        "batch": batch,
        "image": [h, w],
        "dtype": jnp.dtype(dtype).name,
        "attn_impl": attn_impl,
        "remat": remat,
        "compiler_options": compiler_options or {},
        "device": str(jax.devices()[0]),
        "params": int(n_params),
        "compile_s": round(compile_s, 3),
        "median_ms": round(1e3 * median, 3),
        "min_ms": round(1e3 * min(times), 3),
        "images_per_s": round(batch / median, 1),
        "gflop": round(flops / 1e9, 3),
        "tflops": round(flops / median / 1e12, 3),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--name", action="append", help="config name (repeatable); default: so400m-224 and dinov2-large"
    )
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--image", type=int, default=224)
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32", "float16"])
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--attn-impl", default="xla", choices=["xla", "cudnn"])
    ap.add_argument("--remat", action="store_true")
    ap.add_argument("--tiny", action="store_true", help="tiny configs at 56 px (a CPU smoke run)")
    args = ap.parse_args(argv)
    if args.tiny:
        names, image, iters = list(TINY), 56, min(args.iters, 5)
    else:
        names, image, iters = (
            args.name or ["siglip-so400m-patch14-224", "dinov2-large"],
            args.image,
            args.iters,
        )
    for name in names:
        result = bench_vision(
            name,
            args.batch,
            image,
            jnp.dtype(args.dtype),
            iters=iters,
            attn_impl=args.attn_impl,
            remat=args.remat,
        )
        print(json.dumps(result))


if __name__ == "__main__":
    main()
