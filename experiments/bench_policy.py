"""The policy step beside its floor: stage by stage (encode, projector, prefill, act) at batch 1, then the
whole vmapped `policy.policy_step` at several batch sizes, for 1 and 4 views.

Weights are random, drawn by a jitted initialiser on the device and cast once to the compute dtype (what
`train.loop.load_policy_params` gives for inference). A stage's floor is the longer of its FLOPs
(`trackvla_jax.flops.policy_step`) at the bf16 matmul rate measured in this run and one read of the
weights it uses at the read bandwidth measured in this run (`common.card_ceilings`); a batched step's
floor adds its stages' floors at that batch (the weights are read once per batch). Figures are quoted as
floor / measured. ``--profile DIR`` writes a profiler trace of a few batch-1 steps (TensorBoard / Perfetto).

    python experiments/bench_policy.py --config paper-7b --views 1 4 --batch 1 8 32 --out results
    python experiments/bench_policy.py --config tiny --views 1 --batch 1 2 --out /tmp/bp   # a CPU smoke run
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import flops
from trackvla_jax import model as model_lib
from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import get_config
from trackvla_jax.nn import fp8

STAGES = ("encode", "projector", "prefill", "act")
# the parameter groups (`model.count_params`) each stage reads
STAGE_GROUPS = {
    "encode": ("siglip", "dinov2"),
    "projector": ("projector",),
    "prefill": ("llm",),
    "act": ("llm",),
}


def random_params(m):
    """Random parameters of model config ``m`` in its compute dtype, initialised on the device."""
    init = lambda: model_lib.cast_floating(
        nnx.split(model_lib.TrackVLA(m, rngs=nnx.Rngs(jax.random.key(0, impl="rbg"))))[1], m.dtype
    )
    return jax.block_until_ready(jax.jit(init)())


def stage_functions(m):
    """Jitted (encode, projector, prefill, act) of one robot's step, each taking the previous one's output."""
    gd = model_lib.graphdef(m)
    model = lambda p: nnx.merge(gd, p)
    instr = jnp.arange(2, 2 + m.instruction_len, dtype=jnp.int32)[None]
    carry = policy_lib.init_carry(m)

    def projector(p, fine):
        tim = carry.tim
        return model(p).prefix(
            tim.memory[None] if m.use_tim else None, tim.initialized[None] if m.use_tim else None,
            carry.history[None], carry.history_mask[None], fine, jnp.ones((1, m.num_views), bool), instr,
        )  # fmt: skip

    def prefill(p, embeds, mask):
        mdl = model(p)
        return mdl.prefill(embeds, mask, mdl.init_cache(1))

    def act(p, cache, token):
        return model(p).act(cache, token)

    encode = lambda p, obs: model(p).encode(obs[None])[0]
    return jax.jit(encode), jax.jit(projector), jax.jit(prefill), jax.jit(act)


def bench_stages(m, params, iters: int) -> dict[str, float]:
    """Seconds per call of each stage at batch 1 (median of ``iters``)."""
    encode, projector, prefill, act = stage_functions(m)
    obs = jnp.zeros((m.num_views, m.image_size, m.image_size, 3), jnp.uint8)
    fine = encode(params, obs)
    embeds, mask = projector(params, fine)
    logits, cache = prefill(params, embeds, mask)
    token = jnp.argmax(logits, axis=-1).astype(jnp.int32) if m.use_cot else jnp.zeros((1,), jnp.int32)
    return {
        "encode": common.median_time(encode, params, obs, iters=iters),
        "projector": common.median_time(projector, params, fine, iters=iters),
        "prefill": common.median_time(prefill, params, embeds, mask, iters=iters),
        "act": common.median_time(act, params, cache, token, iters=iters) if m.use_cot else 0.0,
    }


def batched_step(m, batch: int):
    """(jitted vmapped policy_step, its batched carry, obs, instruction) for ``batch`` robots."""
    step = jax.jit(jax.vmap(policy_lib.policy_step, in_axes=(None, 0, 0, 0)))
    carry = jax.vmap(lambda _: policy_lib.init_carry(m))(jnp.arange(batch))
    obs = jnp.zeros((batch, m.num_views, m.image_size, m.image_size, 3), jnp.uint8)
    instr = jnp.tile(jnp.arange(2, 2 + m.instruction_len, dtype=jnp.int32), (batch, 1))
    return step, carry, obs, instr


def weight_bytes(m) -> dict[str, int]:
    """Bytes of each parameter group as inference holds them: floating leaves in the compute dtype,
    fp8-stored kernels (``model.llm.weight_format=fp8``) one byte a weight."""
    out: dict[str, int] = {}
    compute = jnp.dtype(m.dtype).itemsize
    for path, leaf in jax.tree_util.tree_leaves_with_path(model_lib.abstract_params(m)):
        group = str(getattr(path[0], "key", path[0]))
        dtype = jnp.dtype(leaf.dtype)
        size = dtype.itemsize if fp8.is_fp8(leaf) or not jnp.issubdtype(dtype, jnp.floating) else compute
        out[group] = out.get(group, 0) + size * int(np.prod(leaf.shape))
    return out


def floors(m, ceilings: dict, batch: int) -> dict[str, float]:
    """Floor seconds of each stage for ``batch`` robots and their sum (``total``)."""
    work = flops.policy_step(m)
    stored = weight_bytes(m)
    out = {}
    for stage in STAGES:
        weights = sum(stored.get(g, 0) for g in STAGE_GROUPS[stage])
        out[stage] = max(
            batch * work[stage] / (ceilings["matmul_tflops"] * 1e12), weights / (ceilings["read_tbps"] * 1e12)
        )
    return out | {"total": sum(out.values())}


def _stage_row(seconds: float, floor_s: float) -> dict:
    return {"s": seconds, "floor_s": floor_s, "of_floor": floor_s / seconds if seconds else None}


def bench_config(m, batches, iters: int, ceilings: dict, profile: Path | None) -> dict:
    params = random_params(m)
    stages = bench_stages(m, params, iters)
    floor1 = floors(m, ceilings, 1)
    rows = []
    for b in batches:
        step, carry, obs, instr = batched_step(m, b)
        dt = common.median_time(step, params, carry, obs, instr, iters=iters)
        fl = floors(m, ceilings, b)["total"]
        rows.append(
            {"batch": b, "step_s": dt, "robot_steps_per_s": b / dt, "floor_s": fl, "of_floor": fl / dt}
        )
        if profile is not None and b == batches[0]:
            with jax.profiler.trace(str(profile / f"views{m.num_views}")):
                for _ in range(3):
                    jax.block_until_ready(step(params, carry, obs, instr))
    work = flops.policy_step(m)
    return {
        "views": m.num_views,
        "tokens_per_step": m.tokens_per_step,
        "flops": work,
        "stages": {s: _stage_row(stages[s], floor1[s]) for s in STAGES},
        "batched": rows,
    }


def report(name: str, kind: str, ceilings: dict, results: list[dict], sets=()) -> list[str]:
    lines = [
        f"# Policy step: `{name}`{' with `' + ' '.join(sets) + '`' if sets else ''} on {kind}",
        "",
        f"Card limits measured in the same run: bf16 matmul {ceilings['matmul_tflops']:.3g} TFLOP/s, "
        f"read {ceilings['read_tbps']:.3g} TB/s. Floor = the longer of FLOPs at that rate and one read of "
        "the stage's weights (`experiments/bench_policy.py`).",
    ]
    for r in results:
        lines += [
            "",
            f"## {r['views']} view(s), {r['tokens_per_step']} LLM tokens per step",
            "",
            "| stage | ms | floor ms | floor / measured | GFLOP |",
            "|---|---|---|---|---|",
        ]
        for s in STAGES:
            st = r["stages"][s]
            ratio = f"{st['of_floor']:.2f}" if st["of_floor"] is not None else "n/a"
            lines.append(f"| {s} | {1e3 * st['s']:.2f} | {1e3 * st['floor_s']:.2f} | {ratio} | "
                         f"{r['flops'][s] / 1e9:.3g} |")  # fmt: skip
        lines += [
            "",
            "| batch | step ms | robot-steps/s | floor ms | floor / measured |",
            "|---|---|---|---|---|",
        ]
        for b in r["batched"]:
            lines.append(
                f"| {b['batch']} | {1e3 * b['step_s']:.2f} | {b['robot_steps_per_s']:.1f} | "
                f"{1e3 * b['floor_s']:.2f} | {b['of_floor']:.2f} |"
            )
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="paper-7b")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--views", type=int, nargs="+", default=[4, 1])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8, 32])
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--profile", type=Path, default=None, help="write a profiler trace under this folder")
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--tag", default="", help="a file-name part for runs with --set (e.g. fp8)")
    args = ap.parse_args(argv)
    kind, tag = common.device_kind()
    on_gpu = jax.devices()[0].platform == "gpu"
    ceilings = common.card_ceilings() if on_gpu else common.card_ceilings(n=1024, nbytes=1 << 26)
    print(f"{kind}: {ceilings}", flush=True)
    name = get_config(args.config, args.set).name
    stem = f"policy_{name}_{args.tag + '_' if args.tag else ''}{tag}"
    results = []
    for views in args.views:  # the files are rewritten after each view count: a cut run keeps what it has
        m = get_config(args.config, [*args.set, f"model.num_views={views}"]).model
        results.append(bench_config(m, args.batch, args.iters, ceilings, args.profile))
        print(results[-1], flush=True)
        summary = {"config": name, "set": args.set, "device": kind, "ceilings": ceilings, "results": results}
        common.write_json(args.out / f"{stem}.json", summary)
        lines = report(name, kind, ceilings, results, args.set)
        common.write_text(args.out / f"{stem}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
