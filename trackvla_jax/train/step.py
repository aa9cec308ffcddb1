"""The pure training step: ``state, metrics = train_step(state, batch)``, jitted with the state donated.

`TrainState` is a pytree (params as float32 masters, the optax state, the step). `loss_fn` merges the
parameters, cast to the compute dtype (bfloat16 for the GPU configs: mixed precision, gradients flow back to
the float32 masters through the cast), into the model and evaluates L = L_traj + alpha L_reason + beta L_text
on a batch that holds tracking samples and, 1:1, question-answer samples (`trackvla_jax.train.data`).

The optimizer is AdamW with linear warmup then cosine decay, global-norm clipping, weight decay on every
parameter of rank >= 2 (kernels and embedding tables; not norms or biases), and the vision towers frozen when
``model.train_vision`` is off.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from trackvla_jax import model as model_lib
from trackvla_jax import polar_cot, sharding
from trackvla_jax.configs import RunConfig
from trackvla_jax.train import losses
from trackvla_jax.train.qa import QA_KINDS

__all__ = [
    "FINITE", "FiniteWatch", "TrainState", "TrainingDiverged", "init_sharded_train_state", "init_train_state",
    "loss_fn", "make_optimizer", "make_train_step", "sharded_train_step", "step_fn",
]  # fmt: skip


@struct.dataclass
class TrainState:
    params: nnx.State
    opt_state: optax.OptState
    step: jax.Array


def _schedule(cfg: RunConfig):
    """Learning rate at update ``count`` (0-based): linear warmup reaching ``lr`` at update ``warmup_steps``
    (the first update already moves: lr / warmup_steps), then cosine decay to ``lr * end_lr_frac``."""
    t = cfg.train
    warmup = min(t.warmup_steps, max(t.steps - 1, 0))
    base = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=t.lr,
        warmup_steps=warmup,
        decay_steps=max(t.steps, warmup + 1),
        end_value=t.lr * t.end_lr_frac,
    )
    return lambda count: base(count + 1)


def make_optimizer(cfg: RunConfig, params) -> optax.GradientTransformation:
    """AdamW + warmup/cosine + clipping; the vision towers get zero updates unless ``train_vision``."""
    t = cfg.train
    if cfg.model.llm.weight_format != "dense":
        raise ValueError(
            f"model.llm.weight_format: {cfg.model.llm.weight_format!r} stores inference weights; train "
            "with 'dense' and load the trained parameters with it (train.loop.load_policy_params)"
        )
    decay_mask = jax.tree.map(lambda x: x.ndim >= 2, params)
    tx = optax.chain(
        optax.clip_by_global_norm(t.clip_norm),
        optax.adamw(_schedule(cfg), b1=t.b1, b2=t.b2, weight_decay=t.weight_decay, mask=decay_mask),
    )
    if cfg.model.train_vision:
        return tx
    labels = jax.tree_util.tree_map_with_path(
        lambda path, _: "frozen" if str(getattr(path[0], "key", "")) in ("siglip", "dinov2") else "trained",
        params,
    )
    return optax.multi_transform({"trained": tx, "frozen": optax.set_to_zero()}, labels)


def init_train_state(cfg: RunConfig, key=None) -> TrainState:
    """Fresh parameters (seeded by ``key``, default ``cfg.train.seed``) and optimizer state, step 0."""
    params = model_lib.init_params(cfg.model, cfg.train.seed if key is None else key)
    opt_state = make_optimizer(cfg, model_lib.abstract_params(cfg.model)).init(params)
    return TrainState(params=params, opt_state=opt_state, step=jnp.zeros((), jnp.int32))


def init_local_train_state(cfg: RunConfig) -> TrainState:
    """`init_train_state` committed to the device a checkpoint restore puts its arrays on, so a fresh run
    and a resumed one in the same process share each compiled program (an uncommitted argument compiles
    apart)."""
    return jax.device_put(init_train_state(cfg), jax.local_devices()[0])


def loss_fn(params: nnx.State, cfg: RunConfig, batch: dict) -> tuple[jax.Array, dict]:
    """Total loss and its terms on ``batch`` = {"track": tracking batch, "qa": QA batch (optional)}.

    Tracking batch (see `trackvla_jax.train.data`): frames uint8 [B, k+1, N, H, W, 3], frame_mask bool
    [B, k+1], view_mask bool [B, N], label int32 [B, k+1], instruction int32 [B, L], waypoints f32 [B, M, 3],
    camera f32 [B, 4] (height, hfov, offset forward, offset left; optional: its hfov and offset place the
    TIM candidates); tim_token int32 / tim_confidence f32 [B, k+1] (optional: they place the TIM in place of
    the labels).
    QA batch: frames uint8 [B', N, H, W, 3], view_mask bool [B', N], tokens int32 [B', T],
    answer_mask bool [B', T], kind int32 [B'] (optional: the metrics then count each kind's questions
    and exact answers, ``text/<kind>_asked`` and ``text/<kind>_right``).
    """
    mcfg, tcfg = cfg.model, cfg.train
    model = model_lib.bind(params, mcfg)
    tr = batch["track"]
    # recorded datasets carry each sample's camera rig (jittered or nominal): it places the TIM strips
    hfov, offset = (None, None) if "camera" not in tr else (tr["camera"][:, 1], tr["camera"][:, 2:4])
    # online training may place the TIM with the learner's own recorded reasoning (dagger.tim_own_tokens)
    own = (tr["tim_token"][:, :-1], tr["tim_confidence"][:, :-1]) if "tim_token" in tr else None
    logits, waypoints = model.forward_tracking(
        tr["frames"], tr["frame_mask"], tr["view_mask"], tr["label"], tr["instruction"], hfov, offset,
        tr.get("own_token"), own,
    )  # fmt: skip
    l_traj = losses.trajectory_loss(waypoints, tr["waypoints"])
    total = l_traj
    metrics = {"loss/traj": l_traj}
    if mcfg.use_cot:
        label = tr["label"][:, -1]
        l_reason = losses.reasoning_loss(logits, label)  # the one-hot CE is logged whatever is trained
        metrics |= {"loss/reason": l_reason, "acc/reason": losses.reasoning_accuracy(logits, label)}
        if tcfg.reason_sigma_angle or tcfg.reason_sigma_dist:
            soft = polar_cot.soft_label(mcfg.polar, label, tcfg.reason_sigma_angle, tcfg.reason_sigma_dist)
            l_reason = metrics["loss/reason_soft"] = losses.reasoning_loss(logits, label, soft)
        total = total + tcfg.alpha_reason * l_reason
    if "qa" in batch:
        qa = batch["qa"]
        text = model.text_logits(qa["frames"], qa["view_mask"], qa["tokens"])
        l_text = losses.text_loss(text, qa["tokens"], qa["answer_mask"])
        total = total + tcfg.beta_text * l_text
        metrics["loss/text"] = l_text
        if "kind" in qa:  # per kind (`train.qa.QA_KINDS`): questions asked and answered exactly, as counts
            right = losses.answers_right(text, qa["tokens"], qa["answer_mask"])
            for i, name in enumerate(QA_KINDS):
                asked = qa["kind"] == i
                metrics[f"text/{name}_asked"] = jnp.sum(asked).astype(jnp.float32)
                metrics[f"text/{name}_right"] = jnp.sum(asked & right).astype(jnp.float32)
    metrics["loss/total"] = total
    return total, metrics


def _check_batch(cfg: RunConfig, batch: dict) -> None:
    if not isinstance(batch, dict) or "track" not in batch:
        raise ValueError("batch: expected a dict with a 'track' entry (and optionally 'qa')")
    need = ("frames", "frame_mask", "view_mask", "label", "instruction", "waypoints")
    missing = [k for k in need if k not in batch["track"]]
    if missing:
        raise ValueError(f"batch['track']: missing {missing}")
    fr = batch["track"]["frames"]
    m = cfg.model
    want = (m.history + 1, m.num_views, m.image_size, m.image_size, 3)
    if np.ndim(fr) != 6 or tuple(np.shape(fr)[1:]) != want:
        raise ValueError(f"batch['track']['frames']: expected [B, *{want}], got {tuple(np.shape(fr))}")


@functools.lru_cache(maxsize=8)
def step_fn(cfg: RunConfig):
    """The un-jitted ``step(state, batch) -> (state, metrics)`` of ``cfg`` (jit it with your shardings)."""
    tx = make_optimizer(cfg, model_lib.abstract_params(cfg.model))
    schedule = _schedule(cfg)

    def step(state: TrainState, batch: dict):
        loss = functools.partial(loss_fn, cfg=cfg, batch=batch)
        (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        grad_norm = optax.global_norm(grads)
        finite = jnp.isfinite(metrics["loss/total"]) & jnp.isfinite(grad_norm)
        finite &= jnp.isfinite(optax.global_norm(params))
        metrics |= {"grad_norm": grad_norm, "lr": schedule(state.step), FINITE: finite}
        return TrainState(params=params, opt_state=opt_state, step=state.step + 1), metrics

    return step


FINITE = "finite"  # the metrics entry: loss, gradients and new parameters all finite (bool [])


class TrainingDiverged(RuntimeError):
    """A training step produced a non-finite loss, gradient or parameter; nothing after it was saved."""

    def __init__(self, step: int, where: str):
        super().__init__(
            f"training diverged at step {step}: a non-finite loss, gradient or parameter (train.lr, "
            f"train.clip_norm or the data?); {where}"
        )
        self.step = step


class FiniteWatch:
    """Collects each step's `FINITE` flag without waiting for the device; `check` (before a checkpoint
    and at each log) fetches them at once and raises `TrainingDiverged` at the first bad step."""

    def __init__(self):
        self._steps, self._flags = [], []

    def add(self, step: int, metrics: dict) -> dict:
        """Record step ``step``'s flag; returns the metrics without it (for the logs)."""
        self._steps.append(step)
        self._flags.append(metrics[FINITE])
        return {k: v for k, v in metrics.items() if k != FINITE}

    def check(self, ckpt) -> None:
        """Raise `TrainingDiverged` if a step since the last check was not finite; ``ckpt`` (the run's
        `train.checkpoint.Checkpointer`) names the newest checkpoint kept, all of which are finite."""
        if not self._flags:
            return
        flags = np.asarray(jax.device_get(jnp.stack(self._flags)))
        steps, self._steps, self._flags = self._steps, [], []
        if not flags.all():
            last = ckpt.latest_step()
            kept = f"newest checkpoint: step {last} in {ckpt.directory}" if last else "no checkpoint kept"
            raise TrainingDiverged(steps[int(np.argmin(flags))], f"{kept}; no parameters were exported")


@functools.lru_cache(maxsize=8)
def _jitted_step(cfg: RunConfig):
    return jax.jit(step_fn(cfg), donate_argnums=0)


def make_train_step(cfg: RunConfig):
    """``train_step(state, batch) -> (state, metrics)``: jitted (compiled once per config and batch shapes),
    with ``state`` donated (its buffers are reused for the new state); ``train_step.lower(state, batch)``
    lowers it (arrays or ``jax.ShapeDtypeStruct`` leaves)."""
    jitted = _jitted_step(cfg)

    def train_step(state: TrainState, batch: dict):
        _check_batch(cfg, batch)
        return jitted(state, batch)

    def lower(state, batch):
        _check_batch(cfg, batch)
        return jitted.lower(state, batch)

    train_step.lower = lower
    return train_step


def init_sharded_train_state(cfg, mesh: Mesh, key=None):
    """`TrainState` initialised directly into its shardings (no single-device copy of the full model)."""
    abstract = jax.eval_shape(lambda: init_train_state(cfg, key))
    shardings = sharding.train_state_shardings(abstract, mesh)
    return jax.jit(lambda: init_train_state(cfg, key), out_shardings=shardings)()


def sharded_train_step(cfg, mesh: Mesh, state):
    """`train_step` compiled for ``mesh``: state sharded by `train_state_shardings`, batch over devices.

    Returns ``step(state, batch) -> (state, metrics)``; the state is donated, metrics are replicated.
    ``step.lower(state, batch)`` lowers it for shapes alone (``jax.ShapeDtypeStruct`` leaves; the batch is
    given the sharding ``step`` would put it on), e.g. for the compiled program's memory analysis.
    """
    state_sh = sharding.train_state_shardings(state, mesh)
    fn = jax.jit(
        step_fn(cfg),
        in_shardings=(state_sh, None),
        out_shardings=(state_sh, NamedSharding(mesh, PartitionSpec())),
        donate_argnums=0,
    )

    def step(state, batch):
        _check_batch(cfg, batch)
        batch = sharding.shard_tree(batch, sharding.batch_sharding(mesh, batch))
        with jax.set_mesh(mesh):  # traced under the mesh: `sharding.constrain_batch` applies
            return fn(state, batch)

    def lower(state, batch):
        _check_batch(cfg, batch)
        shardings = sharding.batch_sharding(mesh, batch)
        batch = jax.tree.map(
            lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh), batch, shardings
        )
        with jax.set_mesh(mesh):
            return fn.lower(state, batch)

    step.lower = lower
    return step
