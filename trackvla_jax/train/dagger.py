"""Online training in MJX-EVT: DAgger rounds with DART noise, the data never leaving the device.

    state = fit_online(get_config("scratch64"), "runs/scratch64")    # resumes where a killed run stopped

Round r (`configs.DaggerConfig`):
  1. collect ``dagger.worlds`` episodes with `sim.policies.mixture` of the learner (`agent.sim_policy` at
     the current parameters) and the privileged expert: one jitted `sim.rollout.rollout`, vmapped over
     worlds. Each step keeps the observation, the Polar-CoT label, the camera rig, the executed command
     and the expert's waypoints from that very state (`sim.rollout.plan_waypoints`, the DAgger relabel);
  2. put the episodes into the device-resident ring buffer of the newest ``dagger.ring_rounds`` rounds
     (`train.buffer`);
  3. run this round's share of ``train.steps`` updates; each draws its batch inside the jitted step
     (`train.buffer.sample_batch`), so no batch is built on or copied from the host.

Files: an episode is fully determined by its reset key (derived from the run's seed, the round and the
world) and its executed commands, so ``rounds/round-00000.npz`` (commands [W, T, 3], with the learner's
reasoning tokens and confidences [W, T] that a replay cannot recompute: 6 KB per 300-step episode) is all
that is written of the data, atomically, before training on it. A resumed run
restores the newest checkpoint (one per round) and re-simulates the buffer's rounds from these files
(the collection program with its learner replaced by the recorded commands), then goes on.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trackvla_jax import agent
from trackvla_jax import model as model_lib
from trackvla_jax.configs import RunConfig
from trackvla_jax.sim import metrics, policies
from trackvla_jax.sim.env import make_env
from trackvla_jax.sim.rollout import plan_waypoints, rollout
from trackvla_jax.train import qa
from trackvla_jax.train.buffer import (
    Buffer,
    frame_weights,
    init_buffer,
    insert,
    sample_batch,
    sample_qa_batch,
)
from trackvla_jax.train.record import human_pixels

__all__ = ["collect", "collector", "fit_online", "online_batch", "online_step", "round_keys"]

log = logging.getLogger(__name__)
ROUND_FILE = "round-{:05d}.npz"
_GAP_SALT = 1 << 30  # fold_in(act key, this) draws an episode's teacher gap; rollout steps use 0 .. T - 1


def round_keys(cfg: RunConfig, round_index: int):
    """(reset keys [W], act keys [W]) of round ``round_index``: a function of ``data.seed`` and the round."""
    from trackvla_jax.train.record import episode_keys

    base = jax.random.fold_in(jax.random.PRNGKey(cfg.data.seed), round_index)
    return episode_keys(base, np.arange(cfg.dagger.worlds))


def _learner(params, cfg: RunConfig, actions, replay) -> policies.Policy:
    """The learner of a collection: the model at ``params`` or, where ``replay`` (a traced bool [], not
    batched: a real branch, the model does not run), the recorded commands ``actions`` [T, 3] (carry:
    (the model's carry, the step index))."""
    model, record = agent.sim_policy(params, cfg.model), policies.replay(actions)

    def init(state):
        return (model.init(state), record.init(state))

    def act(carry, state, key):
        c_model, t = carry
        t, recorded = record.act(t, state, key)
        c_model, action = jax.lax.cond(
            replay, lambda: (c_model, recorded), lambda: model.act(c_model, state, key)
        )
        return (c_model, t), action

    return policies.Policy("learner or replay", init, act)


def _in_chunks(play, chunks: int, xs):
    """``play(*xs)`` over leading axes [W] as ``chunks`` calls on [W / chunks] in sequence (`jax.lax.map`),
    the outputs joined back to [W]; one call, as the plain ``play(*xs)``, where ``chunks`` is 1."""
    if chunks == 1:
        return play(*xs)
    split = lambda x: x.reshape(chunks, x.shape[0] // chunks, *x.shape[1:])
    out = jax.lax.map(lambda x: play(*x), jax.tree.map(split, xs))
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), out)


@functools.lru_cache(maxsize=8)
def collector(cfg: RunConfig):
    """jit((params, reset keys, act keys, beta, noise, actions, replay) -> (Buffer rows, executed commands,
    episode records)): one program for collecting (``replay`` False) and re-simulating a round; `collect`
    calls it (its ``.lower(...).compile().memory_analysis()`` is a round's device memory)."""
    env_cfg = agent.env_config(cfg)
    env = make_env(env_cfg)
    expert = policies.expert(env_cfg.robot)
    protocol = env_cfg.eval_protocol
    horizon, steps = cfg.model.num_waypoints, cfg.data.steps
    size, humans = env_cfg.image_size, env_cfg.max_humans

    def record(tr):
        s = tr.state
        px, column = human_pixels(s.info["seg"][:1], humans, size)  # the front view's, as a question asks
        return {
            "visible": qa.visible_humans(px[0], s.sim.humans.active, env_cfg.label_pixels),
            "column": column[0],
            "obs": s.obs,
            "label": s.info["label"].astype(jnp.int32),
            "target_pixels": s.info["target_pixels"].astype(jnp.int32),
            "camera": s.info["camera"].astype(jnp.float32),
            "alive": ~s.done,
            "waypoints": plan_waypoints(env, expert, s, tr.carry[1], horizon),  # the teacher's carry at s
            "action": jnp.asarray(tr.action, jnp.float32),
            # the learner's reasoning from s (its carry after acting there; a replay leaves the initial one)
            "token": tr.next_carry[0][0].prev_token.astype(jnp.int32),
            "confidence": tr.next_carry[0][0].prev_confidence.astype(jnp.float32),
        }

    lo, hi = cfg.dagger.teacher_gap

    def one(params, state, key, beta, noise, actions, replay):
        learner = _learner(params, cfg, actions, replay)
        k_gap = jax.random.fold_in(key, _GAP_SALT)
        gap = lo if lo == hi else jax.random.uniform(k_gap, (), minval=lo, maxval=hi)
        teacher = policies.expert(env_cfg.robot, gap=gap)  # drives; ``expert`` (nominal) relabels
        pol = policies.mixture(learner, teacher, beta, noise, env_cfg.robot)
        final, _, recs = rollout(env, pol, state, pol.init(state), key, steps, record)
        return recs, metrics.record(protocol, final.metrics)

    def run(params, reset_keys, act_keys, beta, noise, actions, replay):
        states = jax.vmap(env.reset)(reset_keys)
        play = jax.vmap(lambda s, k, a: one(params, s, k, beta, noise, a, replay))
        recs, episodes = _in_chunks(play, cfg.dagger.collect_chunks, (states, act_keys, actions))
        app = states.sim.humans.appearance
        rows = Buffer(
            obs=recs["obs"], label=recs["label"], camera=recs["camera"], waypoints=recs["waypoints"],
            alive=recs["alive"], instruction=states.instruction.astype(jnp.int32),
            length=jnp.sum(recs["alive"], axis=1, dtype=jnp.int32), token=recs["token"],
            confidence=recs["confidence"], visible=recs["visible"], column=recs["column"],
            appearance=jnp.stack([app.shirt, app.pants, app.hat, app.tall.astype(jnp.int32)], -1),
            target_pixels=recs["target_pixels"],
        )  # fmt: skip
        return rows, recs["action"], episodes

    return jax.jit(run)


def collect(cfg: RunConfig, params, round_index: int, actions=None, reasoning=None):
    """Round ``round_index``'s episodes: (`Buffer` rows [W], executed commands [W, T, 3], records [W]).

    With ``actions`` (a round's saved commands) the learner is replaced by their open-loop replay and
    ``params`` is not used (None will do): the same episodes come back, re-simulated, by the same program.
    A replay does not run the learner, so its rows' reasoning is ``reasoning`` (the saved (token [W, T],
    confidence [W, T]) of the round), or ``<invalid>`` and 0 without it.
    """
    d = cfg.dagger
    reset_keys, act_keys = round_keys(cfg, round_index)
    replay = actions is not None
    beta = jnp.float32(0.0 if replay else d.beta(round_index))
    noise = jnp.float32(d.noise)
    want = (d.worlds, cfg.data.steps, 3)
    if replay and tuple(np.shape(actions)) != want:
        raise ValueError(f"actions: expected {want} (worlds, steps, 3), got {np.shape(actions)}")
    if replay and reasoning is not None and any(np.shape(x) != want[:2] for x in reasoning):
        shapes = [np.shape(x) for x in reasoning]
        raise ValueError(f"reasoning: expected token and confidence {want[:2]}, got {shapes}")
    actions = jnp.asarray(actions, jnp.float32) if replay else jnp.zeros(want, jnp.float32)
    if params is None:  # a replay runs no model: any parameters of the right shapes serve
        params = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), model_lib.abstract_params(cfg.model))
    # committed to one device, as a run's are: collecting and replaying share one compiled program
    params = jax.device_put(params, jax.local_devices()[0])
    rows, actions, episodes = collector(cfg)(
        params, reset_keys, act_keys, beta, noise, actions, jnp.asarray(replay)
    )
    if replay and reasoning is not None:  # checked above, before the replay runs
        token, conf = reasoning
        rows = rows.replace(token=jnp.asarray(token, jnp.int32), confidence=jnp.asarray(conf, jnp.float32))
    return rows, actions, episodes


def online_batch(cfg: RunConfig, buffer: Buffer, key) -> dict:
    """One training batch drawn from ``buffer`` on the device, as `online_step` trains on it: {"track":
    `sample_batch` (weighted by `frame_weights` with ``train.side_view_weight``, ``near_weight`` and
    ``near_dist``), with ``own_token`` [B] where ``train.own_token_prob`` > 0, and "qa": `sample_qa_batch`
    where ``train.qa_batch_size`` > 0}. Traceable (jit it, or call it inside jitted code)."""
    m, t, own = cfg.model, cfg.train, cfg.dagger.tim_own_tokens
    min_px = agent.env_config(cfg).label_pixels
    weights = frame_weights(buffer, m.polar, min_px, t.side_view_weight, t.near_weight, t.near_dist)
    track = sample_batch(
        buffer, key, t.batch_size, m.history, t.view_dropout, m.polar.invalid_id, min_px, own, weights
    )
    if t.own_token_prob > 0:
        k_own = jax.random.fold_in(key, 1)
        track["own_token"] = jax.random.bernoulli(k_own, t.own_token_prob, (t.batch_size,))
    batch = {"track": track}
    if t.qa_batch_size:  # the paper's question-answer samples, about frames of the same buffer
        batch["qa"] = sample_qa_batch(buffer, jax.random.fold_in(key, 2), t.qa_batch_size, t.view_dropout)
    return batch


@functools.lru_cache(maxsize=8)
def online_step(cfg: RunConfig):
    """jit((TrainState, Buffer, key) -> (TrainState, metrics)): `online_batch` (`sample_batch` and, with
    ``train.qa_batch_size``, `sample_qa_batch`) then `train.step.step_fn`; the state is donated. A share
    ``train.own_token_prob`` of the samples acts on its own token; with ``dagger.tim_own_tokens`` the
    learner's recorded reasoning places the memory."""
    from trackvla_jax.train.step import step_fn

    step = step_fn(cfg)
    return jax.jit(lambda state, buffer, key: step(state, online_batch(cfg, buffer, key)), donate_argnums=0)


def _save_round(path: Path, actions, token, confidence) -> None:
    from trackvla_jax.train.atomic import atomic_write

    arrays = {
        "actions": np.asarray(actions, np.float32), "token": np.asarray(token, np.int32),
        "confidence": np.asarray(confidence, np.float32),
    }  # fmt: skip
    atomic_write(path, lambda f: np.savez(f, **arrays))


def _load_round(path: Path, cfg: RunConfig):
    """(commands [W, T, 3], (token, confidence) [W, T] or None for a file written before they were kept)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            actions = z["actions"]
            reasoning = (z["token"], z["confidence"]) if "token" in z.files else None
    except Exception as e:
        raise ValueError(
            f"workdir: round file {path} could not be read ({type(e).__name__}: {e}); delete it to "
            "collect that round again"
        ) from e
    want = (cfg.dagger.worlds, cfg.data.steps, 3)
    if actions.shape != want:
        raise ValueError(f"workdir: round file {path} holds commands {actions.shape}, expected {want}")
    if reasoning is None and cfg.dagger.tim_own_tokens:
        raise ValueError(
            f"workdir: round file {path} keeps no learner reasoning, which dagger.tim_own_tokens trains the "
            "memory with; delete it to collect that round again"
        )
    return actions, reasoning


def _round_rows(cfg: RunConfig, params, round_dir: Path, r: int):
    """Round r's rows: re-simulated from its file when there is one, else collected (and the file written)."""
    path = round_dir / ROUND_FILE.format(r)
    if path.is_file():
        actions, reasoning = _load_round(path, cfg)
        rows, _, episodes = collect(cfg, params, r, actions=actions, reasoning=reasoning)
        return rows, episodes, True
    rows, actions, episodes = collect(cfg, params, r)
    _save_round(path, *jax.device_get((actions, rows.token, rows.confidence)))
    return rows, episodes, False


def fit_online(
    cfg: RunConfig,
    workdir,
    *,
    progress: bool = True,
    stop_at_round: int | None = None,
    time_budget_s: float | None = None,
):
    """Train ``cfg`` online (module docstring) in ``workdir``; returns the final `train.step.TrainState`.

    ``workdir`` gets ``rounds/`` (the commands of every round), ``checkpoints/`` (one per round),
    ``logs/`` (TensorBoard and ``metrics.jsonl``), ``config.json`` and ``params/`` for inference
    (`train.loop.load_policy_params`; its meta records the step and round it holds). ``stop_at_round`` ends
    after that many rounds, as a kill would (for tests: no export); ``time_budget_s`` stops after the last
    round that is expected to end within that many seconds of the call, counted from its start (the
    buffer's re-simulation on resume included; each round is assumed to take as long as this call's
    shortest so far, the first one compiling), so a run split over several time-limited jobs ends each one
    on a checkpoint, and exports the parameters it has reached.
    """
    from trackvla_jax.train.checkpoint import Checkpointer
    from trackvla_jax.train.export import export_params
    from trackvla_jax.train.logs import MetricsLogger
    from trackvla_jax.train.loop import config_json
    from trackvla_jax.train.step import FiniteWatch

    t_call = time.perf_counter()
    if cfg.dagger.tim_own_tokens and not (cfg.model.use_tim and cfg.model.use_cot):
        raise ValueError(
            "dagger.tim_own_tokens: places the memory with the learner's Polar-CoT tokens; the model needs "
            f"model.use_tim and model.use_cot, got {cfg.model.use_tim} and {cfg.model.use_cot}"
        )
    if cfg.train.side_view_weight != 1.0 and cfg.model.num_views == 1:
        raise ValueError(
            "train.side_view_weight: weights the frames only a side or rear camera sees the target in; a "
            f"model of model.num_views=1 has no such camera (got {cfg.train.side_view_weight})"
        )
    workdir = Path(workdir)
    round_dir = workdir / "rounds"
    round_dir.mkdir(parents=True, exist_ok=True)
    d, t = cfg.dagger, cfg.train
    meta = {"config": config_json(cfg), "device": jax.devices()[0].device_kind}  # the card it ran on
    ckpt = Checkpointer(workdir / "checkpoints", save_every=1, max_to_keep=t.keep_checkpoints)
    state, start = _resume(cfg, workdir, ckpt, meta)
    (workdir / "config.json").write_text(json.dumps(meta["config"], indent=1))
    per_round = math.ceil(t.steps / d.rounds)
    end = d.rounds if stop_at_round is None else min(stop_at_round, d.rounds)
    buffer = init_buffer(cfg)
    for r in range(max(0, start - d.ring_rounds), start):  # the buffer as it was after round start - 1
        rows, _, _ = _round_rows(cfg, state.params, round_dir, r)
        buffer = insert(cfg, buffer, rows, r)
    watch = FiniteWatch()
    round_s, done_round, out_of_time = [], start - 1, False
    resumed = int(state.step) + 1 if start else None
    with MetricsLogger(workdir / "logs", purge_step=resumed) as logger:
        for r in range(start, end):
            t0 = time.perf_counter()
            if time_budget_s is not None and t0 - t_call + min(round_s, default=0.0) > time_budget_s:
                log.info("time budget reached after round %d; run again to resume", r)
                out_of_time = True
                break
            rows, episodes, replayed = _round_rows(cfg, state.params, round_dir, r)
            buffer = insert(cfg, buffer, rows, r)
            sr, tr = (float(np.mean(jax.device_get(episodes[k]))) for k in ("success", "tracking_rate"))
            t_collect = time.perf_counter() - t0
            log.info(
                "round %d/%d: %s %d episodes (beta %.2f) in %.1f s: SR %.1f%%, TR %.1f%%",
                r + 1, d.rounds, "re-simulated" if replayed else "collected", d.worlds, d.beta(r),
                t_collect, 100 * sr, 100 * tr,
            )  # fmt: skip
            # from the state's own step: a resumed run with a grown train.steps catches up in this round
            steps = range(int(state.step), min((r + 1) * per_round, t.steps))
            t1 = time.perf_counter()
            state = _train_round(cfg, state, buffer, steps, (watch, ckpt, logger), progress, f"round {r + 1}")
            logger.scalars(
                int(state.step),
                {
                    "dagger/beta": d.beta(r), "dagger/collect_sr": sr, "dagger/collect_tr": tr,
                    "perf/collect_s": t_collect,
                    "perf/train_steps_per_s": len(steps) / max(time.perf_counter() - t1, 1e-9),
                },
            )  # fmt: skip
            ckpt.save(int(state.step), state, {**meta, "round": r})
            round_s.append(time.perf_counter() - t0)
            done_round = r
    ckpt.close()
    if done_round == d.rounds - 1 or (out_of_time and done_round >= 0):
        export = {**meta, "step": int(state.step), "round": done_round}
        export_params(workdir / "params", state.params, export, overwrite=True)
    return state


def _resume(cfg: RunConfig, workdir: Path, ckpt, meta: dict):
    """(train state, first round to run): fresh, or the newest readable round checkpoint of ``workdir``."""
    from trackvla_jax.train.loop import check_resume_config, warm_start
    from trackvla_jax.train.step import init_local_train_state

    state = init_local_train_state(cfg)  # collection and training step compile once for fresh and resumed
    if ckpt.latest_step() is None:
        return warm_start(state, cfg), 0
    state, saved = ckpt.restore(target=state)  # the newest readable one
    check_resume_config(workdir, saved.get("config"), meta["config"], int(state.step))
    log.info("resumed after round %d (step %d) in %s", int(saved["round"]), int(state.step), workdir)
    return state, int(saved["round"]) + 1


def _train_round(cfg: RunConfig, state, buffer: Buffer, steps: range, sinks, progress: bool, label: str):
    """``state`` after the updates ``steps`` (global indices), each on a batch drawn from ``buffer``;
    ``sinks`` = (FiniteWatch, Checkpointer, MetricsLogger) get the flags, the divergence check and the
    logged metrics (every ``train.log_every`` and at the round's end)."""
    watch, ckpt, logger = sinks
    train, key, every = online_step(cfg), jax.random.PRNGKey(cfg.train.seed), cfg.train.log_every
    bar = None
    if progress and len(steps):
        from tqdm.auto import tqdm

        bar = tqdm(total=len(steps), desc=f"{label}/{cfg.dagger.rounds}", unit="step", leave=False)
    for s in steps:
        state, m = train(state, buffer, jax.random.fold_in(key, s))
        m = watch.add(s + 1, m)
        if (s + 1) % every == 0 or s + 1 == steps[-1] + 1:
            watch.check(ckpt)
            values = {k: float(v) for k, v in m.items()}
            logger.scalars(s + 1, values)
            if bar is not None:
                bar.set_postfix(loss=f"{values['loss/total']:.3f}")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return state
