"""The training loop: batches -> `train_step` -> logs and atomic checkpoints; resumes where it stopped.

    state = fit(cfg, Dataset("data/stt"), "runs/tiny")      # a killed run continues from its last checkpoint

Batch ``s`` is drawn from ``np.random.default_rng([seed, s])``, so the data a step sees depends only on the
seed and the step number: a run resumed from the checkpoint at step ``n`` replays exactly the batches an
uninterrupted run would have seen after ``n`` and reaches the same parameters. Metrics go to TensorBoard
event files and ``metrics.jsonl`` under ``workdir/logs``; checkpoints (params, optimizer state, step) to
``workdir/checkpoints`` every ``train.save_every`` steps and at the end; the final parameters alone are
exported to ``workdir/params`` for inference (`load_policy_params`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import jax
import numpy as np

from trackvla_jax import model as model_lib
from trackvla_jax.configs import RunConfig, from_json
from trackvla_jax.train import step as step_lib
from trackvla_jax.train.checkpoint import Checkpointer
from trackvla_jax.train.export import export_params, load_params
from trackvla_jax.train.logs import MetricsLogger
from trackvla_jax.train.step import TrainState, make_train_step

__all__ = [
    "INFERENCE_FIELDS", "batch_for_step", "config_json", "export_dir", "finished", "fit",
    "load_policy_params", "override_trained", "trained_config", "trained_step",
]  # fmt: skip

log = logging.getLogger(__name__)


def config_json(cfg: RunConfig) -> dict:
    """The run config as JSON-able nested dicts (stored with every checkpoint)."""

    def conv(x):
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, tuple | list):
            return [conv(v) for v in x]
        if isinstance(x, int | float | str | bool) or x is None:
            return x
        return str(x)

    return conv(cfg)


GROWABLE = ("train.steps",)  # fields a resumed run may change: a finished run can be trained further


def check_resume_config(workdir, saved: dict | None, now: dict, step: int) -> None:
    """Refuse to resume ``workdir`` (at ``step``) under a config other than the ``saved`` one, naming each
    field that differs; only `GROWABLE` fields may change (``train.steps`` to no fewer than ``step``)."""

    def flat(d, prefix=""):
        out = {}
        for k, v in (d or {}).items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    a, b = flat(saved), flat(now)
    diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k) and k not in GROWABLE]
    if diff:
        shown = ", ".join(f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in diff[:6])
        more = f" (and {len(diff) - 6} more)" if len(diff) > 6 else ""
        raise ValueError(
            f"workdir: {workdir} holds checkpoints of a different config ({shown}{more}); use a fresh "
            "workdir, or the same config to resume"
        )
    if b.get("train.steps", step) < step:
        raise ValueError(
            f"train.steps: the run in {workdir} is at step {step}; expected train.steps >= {step}, got "
            f"{b['train.steps']}"
        )


def batch_for_step(cfg: RunConfig, dataset, step: int) -> dict:
    """The batch of training step ``step`` (deterministic in (seed, step)): tracking + QA samples."""
    t = cfg.train
    rng = np.random.default_rng([t.seed, step])
    batch = {
        "track": dataset.tracking_batch(
            rng, t.batch_size, history=cfg.model.history, view_dropout=t.view_dropout
        )
    }
    if t.qa_batch_size:
        batch["qa"] = dataset.qa_batch(rng, t.qa_batch_size)
    return batch


def _check_dataset(cfg: RunConfig, dataset) -> None:
    probe = dataset.tracking_batch(np.random.default_rng(0), 1, history=0)["frames"]
    m = cfg.model
    want = (m.num_views, m.image_size, m.image_size, 3)
    if tuple(probe.shape[2:]) != want:
        raise ValueError(
            f"dataset: frames are {tuple(probe.shape[2:])} but model {cfg.name!r} expects {want} "
            "(num_views, image_size, image_size, 3)"
        )


def fit(
    cfg: RunConfig,
    dataset,
    workdir,
    *,
    progress: bool = True,
    stop_at: int | None = None,
    on_step=None,
    mesh=None,
) -> TrainState:
    """Train ``cfg`` on ``dataset`` (a `trackvla_jax.train.data.Dataset`) in ``workdir``.

    Resumes from the newest complete checkpoint in ``workdir/checkpoints`` (refusing one written for another
    config). ``stop_at`` ends the run early after that step (checkpointing it), as an interruption would;
    ``on_step(step, metrics)`` is called after every step (e.g. to fail on purpose in tests). With a
    ``mesh`` (`trackvla_jax.sharding.make_mesh`) the state is created and restored sharded (data + FSDP) and
    each batch is split over the devices. Returns the final `TrainState`.
    """
    if cfg.train.own_token_prob:
        raise ValueError(
            "train.own_token_prob: only online training (train.dagger.fit_online) draws the samples that act "
            f"on their own token; got {cfg.train.own_token_prob} for a recorded dataset"
        )
    for name in ("side_view_weight", "near_weight"):
        if getattr(cfg.train, name) != 1.0:
            raise ValueError(
                f"train.{name}: only online training (train.dagger.fit_online) weights its draws; got "
                f"{getattr(cfg.train, name)} for a recorded dataset (1.0 draws every frame alike)"
            )
    if cfg.dagger.tim_own_tokens:
        raise ValueError(
            "dagger.tim_own_tokens: only online training (train.dagger.fit_online) records the learner's own "
            "reasoning that places the memory; a recorded dataset has only the labels"
        )
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    _check_dataset(cfg, dataset)
    t = cfg.train
    meta = {"config": config_json(cfg), "device": jax.devices()[0].device_kind}  # the card it ran on
    if mesh is None:
        state = step_lib.init_local_train_state(cfg)
    else:
        state = step_lib.init_sharded_train_state(cfg, mesh)
    ckpt = Checkpointer(workdir / "checkpoints", save_every=t.save_every, max_to_keep=t.keep_checkpoints)
    start = 0
    if not ckpt.latest_step():
        state = warm_start(state, cfg)
    else:
        state, saved = ckpt.restore(target=state)  # the newest readable one
        start = int(state.step)
        check_resume_config(workdir, saved.get("config"), meta["config"], start)
        log.info("resumed from step %d in %s", start, ckpt.directory)
    (workdir / "config.json").write_text(json.dumps(meta["config"], indent=1))
    end = t.steps if stop_at is None else min(stop_at, t.steps)
    if mesh is None:
        train_step = make_train_step(cfg)
    else:
        train_step = step_lib.sharded_train_step(cfg, mesh, state)
    bar = None
    if progress and end > start:
        from tqdm.auto import tqdm

        bar = tqdm(total=end - start, desc=f"train {cfg.name}", unit="step")
    t0 = time.perf_counter()
    watch = step_lib.FiniteWatch()
    with MetricsLogger(workdir / "logs", purge_step=start + 1 if start else None) as logger:
        for step in range(start, end):
            state, metrics = train_step(state, batch_for_step(cfg, dataset, step))
            metrics = watch.add(step + 1, metrics)
            done = step + 1
            log_now = done % t.log_every == 0 or done == end
            if log_now or ckpt.should_save(done):
                watch.check(ckpt)
            if log_now:
                values = {k: float(v) for k, v in metrics.items()}
                values["perf/steps_per_s"] = (done - start) / (time.perf_counter() - t0)
                logger.scalars(done, values)
                if bar is not None:
                    bar.set_postfix(loss=f"{values['loss/total']:.3f}")
            ckpt.maybe_save(done, state, meta, force=done == end)
            if on_step is not None:
                on_step(done, metrics)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    ckpt.close()
    if end == t.steps:
        export_params(workdir / "params", state.params, {**meta, "step": int(state.step)}, overwrite=True)
    return state


def export_dir(workdir_or_params) -> Path:
    """The parameter export of a training workdir (``workdir/params``), or the export folder itself."""
    path = Path(workdir_or_params)
    # an export holds the items params/, meta/ and layout/; a workdir holds the export as params/
    return path if (path / "layout").is_dir() else path / "params"


def warm_start(state, cfg: RunConfig):
    """A fresh ``state`` with the parameters of the export ``cfg.train.init_from`` (or its workdir) wherever
    the key path and shape match; the other leaves keep their fresh init and are logged (e.g. `view_embed`,
    [N, d], between 1 and 4 views), and the optimizer state stays fresh. A leaf of ``cfg``'s model that the
    export lacks (another architecture) is a ValueError naming it. No ``init_from``: ``state`` unchanged."""
    if not cfg.train.init_from:
        return state
    path = export_dir(cfg.train.init_from)
    source = load_policy_params(path, trained_config(path), masters=True)  # training exports are dense
    stored = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(source)[0]}
    leaves, treedef = jax.tree_util.tree_flatten_with_path(state.params)
    out, fresh = [], []
    for p, leaf in leaves:
        key = jax.tree_util.keystr(p)
        if key not in stored:
            raise ValueError(f"train.init_from: {path} has no parameter {key} (a model of another layout)")
        if stored[key].shape != leaf.shape:
            fresh.append(f"{key} {tuple(stored[key].shape)} -> {tuple(leaf.shape)}")
            out.append(leaf)
        else:
            out.append(jax.device_put(stored[key].astype(leaf.dtype), leaf.sharding))
    log.info("started from %s: %d of %d parameters; fresh: %s", path, len(out) - len(fresh), len(out),
             ", ".join(fresh) or "none")  # fmt: skip
    return state.replace(params=jax.tree_util.tree_unflatten(treedef, out))


def trained_step(workdir_or_params) -> int | None:
    """The training step a parameter export holds (None for an export that does not record it)."""
    from trackvla_jax.train.export import load_export_meta

    step = load_export_meta(export_dir(workdir_or_params)).get("step")
    return None if step is None else int(step)


def finished(workdir_or_params, cfg: RunConfig) -> bool:
    """Whether a parameter export exists and holds the end of ``cfg``'s schedule (``cfg.train.steps``).

    A run stopped on a time budget exports the step it reached, which reads as unfinished; an export that
    records no step predates the record and reads as finished (`fit` exported only at the end)."""
    if not (export_dir(workdir_or_params) / "layout").is_dir():
        return False
    step = trained_step(workdir_or_params)
    return step is None or step >= cfg.train.steps


def trained_config(workdir_or_params) -> RunConfig:
    """The `RunConfig` a parameter export (``workdir/params`` or that folder) was trained with."""
    from trackvla_jax.train.export import load_export_meta

    return from_json(load_export_meta(export_dir(workdir_or_params)).get("config"))


# model fields that change how trained parameters are held for inference, not the parameters themselves
INFERENCE_FIELDS = ("model.llm.weight_format",)


def override_trained(cfg: RunConfig, overrides) -> RunConfig:
    """``cfg`` (a trained run's config, `trained_config`) with dotted ``key=value`` overrides on top:
    non-model fields and the model's inference-only `INFERENCE_FIELDS`. Any other model key raises a
    ValueError naming it: the trained parameters fix the model."""
    import operator

    from trackvla_jax.configs import override

    for item in overrides:
        key = item.partition("=")[0].strip()
        changed = override(cfg, item)  # a key the config does not have is named here
        if key.startswith("model.") and key not in INFERENCE_FIELDS:
            raise ValueError(
                f"{key}: the checkpoint's model is fixed by the config it was trained with "
                f"({key} = {operator.attrgetter(key)(cfg)!r}); only non-model fields and "
                f"{', '.join(INFERENCE_FIELDS)} may be overridden here"
            )
        cfg = changed
    return cfg


def load_policy_params(workdir_or_params, cfg: RunConfig, masters: bool = False):
    """Parameters exported by `fit` (``workdir/params`` or that folder), restored onto ``cfg``'s model.

    For inference the floating leaves come in the model's compute dtype (``model.compute_dtype``), cast
    once here: `policy.policy_step` casts what it is given, and weights already in that dtype pass through,
    so no step re-reads float32 masters to cast them. ``masters=True`` keeps the stored float32 (to train
    on from them). With ``model.llm.weight_format="fp8"`` the stored dense parameters are cast, then the
    LLM's decoder kernels quantized to fp8 once (`model.quantize_params`).
    """
    path = export_dir(workdir_or_params)
    fmt = cfg.model.llm.weight_format
    if fmt != "dense" and masters:
        raise ValueError(f"masters: float32 masters are dense; got model.llm.weight_format={fmt!r}")
    dense = dataclasses.replace(cfg.model, llm=dataclasses.replace(cfg.model.llm, weight_format="dense"))
    params = load_params(path, target=model_lib.abstract_params(dense))
    if masters:
        return params
    params = model_lib.cast_floating(params, cfg.model.dtype)
    return params if fmt == "dense" else model_lib.quantize_params(params, cfg.model)
