"""Training memory per device from a config's sizes: what fits on 1 and on 8 GPUs with FSDP and remat.

An analytic estimate, to be checked against XLA's ``memory_analysis`` of the compiled step on the card:
* state, sharded over the n FSDP devices: float32 masters (every parameter), AdamW's two float32 moments
  and the float32 gradient (trained parameters only; frozen towers get `optax.set_to_zero`);
* the compute-dtype copy of every parameter that `train.step.loss_fn` casts, counted whole on each device
  (the worst case: XLA may gather it one layer at a time instead);
* activations for the per-device batch (global batch / n): with remat, each decoder and trained tower layer
  keeps its input, and one layer is live at a time: its attention scores and probabilities (float32,
  the XLA kernel; a fused kernel keeps none), its MLP hidden state and its outputs. Frozen towers run
  forward only: one layer of the whole batch's images at a time. The uint8 frames of the batch.

    python experiments/memory_plan.py --config paper-7b small --devices 1 8 --out results

``--xla`` also compiles each config's sharded training step for shapes alone (nothing is allocated) on as
many local devices and reads XLA's memory analysis of the partitioned program (arguments + outputs -
aliased + temporaries, per device). On a CPU, give it the devices with
``XLA_FLAGS=--xla_force_host_platform_device_count=8``; XLA:CPU's buffer assignment is not the GPU's
(it has no fused attention and may widen bfloat16 arithmetic), so read it as a check of the plan's size
classes, not of a card's peak.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import common

from trackvla_jax import flops
from trackvla_jax.configs import get_config
from trackvla_jax.model import count_params
from trackvla_jax.train.data import RANDOM_QA_LEN

CARDS_GB = {"H100 80GB": 80, "H200": 141}


def _layer_live(batch: float, tokens: int, d: int, ffn: int, heads: int, itemsize: int) -> float:
    """Bytes live while one layer runs over ``batch`` sequences: scores and probabilities (float32), the
    MLP hidden state, q/k/v and two outputs of width ``d`` (compute dtype)."""
    scores = 2 * batch * heads * tokens * tokens * 4
    return scores + batch * tokens * (2 * ffn + 5 * d) * itemsize


def plan(cfg, devices: int) -> dict[str, float]:
    """Estimated bytes per device by part, and ``total``, for ``cfg`` on ``devices`` FSDP devices."""
    m, t = cfg.model, cfg.train
    if not m.remat:
        raise ValueError(f"model.remat: the estimate assumes remat=True, {cfg.name} has it off")
    it = jnp.dtype(m.dtype).itemsize
    counts = count_params(m)
    towers = counts["siglip"] + counts["dinov2"]
    trained = counts["total"] - (0 if m.train_vision else towers)
    b, bq = t.batch_size / devices, t.qa_batch_size / devices
    k, n = m.history, m.num_views
    llm = m.llm
    seq, qa_seq = m.tokens_per_step, n * m.fine_grid**2 + RANDOM_QA_LEN  # the benchmarks' QA length
    saved_llm = llm.num_hidden_layers * (b * seq + bq * qa_seq) * llm.hidden_size * it
    live_llm = max(
        _layer_live(b, seq, llm.hidden_size, llm.intermediate_size, llm.num_attention_heads, it),
        _layer_live(bq, qa_seq, llm.hidden_size, llm.intermediate_size, llm.num_attention_heads, it),
    )
    images = n * (b * (k + 1) + bq)
    saved_towers, live_towers = 0.0, 0.0
    for name in ("siglip", "dinov2"):
        tower = getattr(m, name)
        _, tokens, ffn, _ = flops.tower_sizes(tower, m.tower_input(name))
        d, heads = tower.hidden_size, tower.num_attention_heads
        live_towers = max(live_towers, _layer_live(images, tokens, d, ffn, heads, it))
        if m.train_vision:
            grad_images = n * (b * (k + 1 if m.history_grad else 1) + bq)
            saved_towers += tower.num_hidden_layers * grad_images * tokens * d * it
    out = {
        "masters": 4 * counts["total"] / devices,
        "adam_moments": 8 * trained / devices,
        "gradients": 4 * trained / devices,
        "compute_copy": it * counts["total"],
        "saved_layer_inputs": saved_llm + saved_towers,
        "live_layer": max(live_llm, live_towers),
        "frames": (b * (k + 1) + bq) * n * m.image_size**2 * 3,
    }
    return out | {"total": sum(out.values())}


def xla_memory(cfg, devices: int) -> dict[str, float]:
    """XLA's memory analysis (bytes per device) of ``cfg``'s training step compiled on ``devices`` local
    devices (FSDP), from abstract state and batch."""
    import jax
    import numpy as np

    from trackvla_jax import sharding
    from trackvla_jax.train import step as step_lib
    from trackvla_jax.train.data import random_batch

    if jax.device_count() < devices:
        raise SystemExit(
            f"--xla: {devices} devices wanted, {jax.device_count()} present (on a CPU set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={devices})"
        )
    t = cfg.train
    mesh = sharding.make_mesh(data=1, fsdp=devices, devices=jax.devices()[:devices])
    state = jax.eval_shape(lambda: step_lib.init_train_state(cfg))
    one = random_batch(cfg, np.random.default_rng(0), 1, qa=1 if t.qa_batch_size else 0)
    sizes = {"track": t.batch_size, "qa": t.qa_batch_size}
    batch = {
        part: jax.tree.map(lambda x, b=sizes[part]: jax.ShapeDtypeStruct((b, *x.shape[1:]), x.dtype), tree)
        for part, tree in one.items()
    }
    compiled = step_lib.sharded_train_step(cfg, mesh, state).lower(state, batch).compile()
    ma = compiled.memory_analysis()
    out = {
        "arguments": ma.argument_size_in_bytes,
        "outputs": ma.output_size_in_bytes,
        "aliased": ma.alias_size_in_bytes,
        "temporaries": ma.temp_size_in_bytes,
    }
    return out | {"total": out["arguments"] + out["outputs"] - out["aliased"] + out["temporaries"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", nargs="+", default=["paper-7b", "small"])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--out", type=Path, default=Path("results"))
    ap.add_argument("--xla", action="store_true", help="also XLA's memory analysis (docstring)")
    args = ap.parse_args(argv)
    rows = [
        {"config": name, "devices": n, **plan(get_config(name), n)}
        for name in args.config
        for n in args.devices
    ]
    if args.xla:
        import jax

        for r in rows:
            print(f"compiling {r['config']} on {r['devices']} device(s) for its memory analysis", flush=True)
            platform = jax.devices()[0].platform
            r["xla"] = xla_memory(get_config(r["config"]), r["devices"]) | {"platform": platform}
    parts = [k for k in rows[0] if k not in ("config", "devices", "xla")]
    gb = lambda x: f"{x / 1e9:.1f}"
    xla = [r["xla"] for r in rows if "xla" in r]
    checked = (
        f"The XLA columns: the compiled step's memory analysis per device on {xla[0]['platform']} "
        "(`--xla`, module docstring); state = arguments, temporaries = XLA's scratch."
        if xla
        else "Not checked against XLA's memory analysis (`--xla`)."
    )
    lines = [
        "# Training memory per device (analytic estimate, `experiments/memory_plan.py`)",
        "",
        "FSDP over the devices, remat on, each config's own batch (tracking + QA) split over the devices. "
        f"GB = 1e9 bytes. {checked}",
        "",
        "| config | devices | "
        + " | ".join(p.replace("_", " ") for p in parts)
        + " | fits |"
        + (" XLA state | XLA temporaries | XLA total | fits (XLA) |" if xla else ""),
        "|---|---|" + "---|" * (len(parts) + 1) + ("---|" * 4 if xla else ""),
    ]
    fit = lambda total: ", ".join(c for c, cap in CARDS_GB.items() if total <= cap * 1e9) or "neither card"
    for r in rows:
        fits = fit(r["total"])
        x = r.get("xla")
        extra = (
            f" {gb(x['arguments'])} | {gb(x['temporaries'])} | {gb(x['total'])} | {fit(x['total'])} |"
            if x
            else ""
        )
        lines.append(
            f"| {r['config']} | {r['devices']} | "
            + " | ".join(gb(r[p]) for p in parts)
            + f" | {fits} |"
            + extra
        )
    common.write_json(args.out / "memory_plan.json", rows)
    common.write_text(args.out / "memory_plan.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
