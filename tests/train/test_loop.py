"""The training loop: resuming after a crash reaches the same parameters; logs, exports, config guard."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from synthetic import write_synthetic  # tests/train/synthetic.py

from trackvla_jax import policy as policy_lib
from trackvla_jax.configs import get_config, override
from trackvla_jax.train.export import load_export_meta
from trackvla_jax.train.logs import read_jsonl
from trackvla_jax.train.loop import batch_for_step, check_resume_config, config_json, fit, load_policy_params

CFG = get_config(
    "tiny",
    (
        "model.history=2", "train.steps=4", "train.save_every=2", "train.log_every=1", "train.batch_size=2",
        "train.qa_batch_size=2", "train.warmup_steps=1",
    ),
)  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("synthetic"), episodes=3, frames=10, views=1, size=64)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


class Crash(RuntimeError):
    pass


def test_killed_and_resumed_run_equals_uninterrupted(dataset, tmp_path):
    straight = fit(CFG, dataset, tmp_path / "straight", progress=False)

    def crash(step, metrics):
        if step == 3:  # after the checkpoint at step 2, before the one at 4
            raise Crash

    with pytest.raises(Crash):
        fit(CFG, dataset, tmp_path / "resumed", progress=False, on_step=crash)
    assert not (tmp_path / "resumed" / "params").exists()
    resumed = fit(CFG, dataset, tmp_path / "resumed", progress=False)
    assert int(resumed.step) == int(straight.step) == 4
    for a, b in zip(_leaves(straight.params), _leaves(resumed.params), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_leaves(straight.opt_state), _leaves(resumed.opt_state), strict=True):
        np.testing.assert_array_equal(a, b)

    # logs: one jsonl row per step per run segment, every loss term, and a TensorBoard event file
    rows = read_jsonl(tmp_path / "straight" / "logs")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert {"loss/total", "loss/traj", "loss/reason", "loss/text", "grad_norm", "lr"} <= set(
        rows[0]["values"]
    )
    assert list((tmp_path / "straight" / "logs").glob("events.out.tfevents.*"))
    # the resumed run forgot what it logged past its checkpoint (step 3) and logged it again, once
    again_rows = read_jsonl(tmp_path / "resumed" / "logs")
    assert [r["step"] for r in again_rows] == [1, 2, 3, 4]
    assert [r["values"]["loss/total"] for r in again_rows] == [r["values"]["loss/total"] for r in rows]

    # the params-only export restores onto the model and drives the policy
    params = load_policy_params(tmp_path / "straight", CFG)
    meta = load_export_meta(tmp_path / "straight" / "params")
    assert meta["step"] == 4 and meta["device"] == jax.devices()[0].device_kind  # the card it trained on
    for a, b in zip(_leaves(straight.params), _leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)
    _, out = jax.jit(policy_lib.policy_step)(
        params, policy_lib.init_carry(CFG.model), np.zeros((1, 64, 64, 3), np.uint8), np.arange(2, 9)
    )
    assert out.waypoints.shape == (8, 3)

    # a finished run is a no-op when resumed; a different config refuses the workdir
    again = fit(CFG, dataset, tmp_path / "straight", progress=False)
    assert int(again.step) == 4
    other = override(CFG, "train.lr=0.5")
    with pytest.raises(ValueError, match=rf"different config \(train\.lr: {CFG.train.lr} -> 0\.5\)"):
        fit(other, dataset, tmp_path / "straight", progress=False)


def test_resume_config_check_names_fields_and_lets_steps_grow():
    saved = config_json(CFG)
    check_resume_config("w", saved, config_json(override(CFG, "train.steps=10")), 4)  # may grow
    with pytest.raises(ValueError, match=r"train\.steps >= 4"):
        check_resume_config("w", saved, config_json(override(CFG, "train.steps=2")), 4)
    changed = override(override(CFG, "model.history=3"), "model.tim_tokens=16")
    with pytest.raises(ValueError, match=r"model\.history: 2 -> 3, model\.tim_tokens: 4 -> 16\)"):
        check_resume_config("w", saved, config_json(changed), 4)


def test_batches_depend_only_on_seed_and_step(dataset):
    a, b = batch_for_step(CFG, dataset, 7), batch_for_step(CFG, dataset, 7)
    c = batch_for_step(CFG, dataset, 8)
    np.testing.assert_array_equal(a["track"]["frames"], b["track"]["frames"])
    np.testing.assert_array_equal(a["qa"]["tokens"], b["qa"]["tokens"])
    assert not np.array_equal(a["track"]["frames"], c["track"]["frames"])


def test_dataset_shape_mismatch_is_refused(tmp_path):
    small = write_synthetic(tmp_path / "d", episodes=1, frames=4, views=1, size=16)
    with pytest.raises(ValueError, match="dataset: frames are"):
        fit(CFG, small, tmp_path / "run", progress=False)
    online_only = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, own_token_prob=0.5))
    with pytest.raises(ValueError, match=r"train\.own_token_prob: only online"):
        fit(online_only, small, tmp_path / "run2", progress=False)
    for name in ("side_view_weight", "near_weight"):
        weighted = dataclasses.replace(CFG, train=dataclasses.replace(CFG.train, **{name: 2.0}))
        with pytest.raises(ValueError, match=rf"train\.{name}: only online"):
            fit(weighted, small, tmp_path / "run3", progress=False)


class _PoisonedAfter:
    """The dataset with NaN target waypoints in every batch after ``n`` batches (a broken shard's values)."""

    def __init__(self, dataset, n: int):
        self.dataset, self.n, self.calls = dataset, n, 0

    def tracking_batch(self, rng, batch, **kw):
        out = self.dataset.tracking_batch(rng, batch, **kw)
        if kw.get("history") != 0:  # the probe of the frames' shape does not count
            self.calls += 1
            if self.calls > self.n:
                out = dict(out, waypoints=np.full_like(out["waypoints"], np.nan))
        return out

    def qa_batch(self, rng, batch):
        return self.dataset.qa_batch(rng, batch)


def test_divergence_stops_the_run_on_its_last_finite_checkpoint(dataset, tmp_path):
    """A non-finite loss stops training at its step, keeps the finite checkpoints and exports nothing."""
    from trackvla_jax.train.checkpoint import Checkpointer
    from trackvla_jax.train.step import TrainingDiverged, init_train_state

    cfg = CFG  # its compiled step is shared with the tests above
    with pytest.raises(TrainingDiverged, match="diverged at step 3") as err:
        fit(cfg, _PoisonedAfter(dataset, 2), tmp_path / "run", progress=False)
    assert err.value.step == 3 and "step 2" in str(err.value)
    assert not (tmp_path / "run" / "params").exists()
    ckpt = Checkpointer(tmp_path / "run" / "checkpoints", save_every=2)
    assert ckpt.all_steps() == [2]
    state, _ = ckpt.restore(2, target=init_train_state(cfg))
    assert all(np.isfinite(x).all() for x in _leaves(state.params))
    ckpt.close()


def test_warm_start_takes_every_matching_parameter_and_keeps_the_rest_fresh(tmp_path):
    """``train.init_from``: a 4-view run started from a 1-view export holds the export's parameters
    wherever key path and shape match; `view_embed` ([N, d]) keeps its fresh init, as do the optimizer's
    moments; a model the export has no parameters for is refused, naming the leaf."""
    from trackvla_jax import model as model_lib
    from trackvla_jax.train import step as step_lib
    from trackvla_jax.train.export import export_params
    from trackvla_jax.train.loop import warm_start

    one = CFG
    noise = lambda x: x + 0.01 * jax.random.normal(jax.random.PRNGKey(x.size), x.shape, x.dtype)
    params = jax.tree.map(noise, model_lib.init_params(one.model, 5))  # every leaf unlike a fresh init
    export_params(tmp_path / "one" / "params", params, {"config": config_json(one)})
    four = override(override(CFG, "model.num_views=4"), f"train.init_from={tmp_path / 'one'}")
    fresh = step_lib.init_train_state(four)
    got = warm_start(fresh, four)
    flat = lambda t: {
        jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(t)[0]
    }
    src, new, start = flat(params), flat(fresh.params), flat(got.params)
    changed = [k for k in start if "view_embed" not in k]
    assert len(changed) == len(start) - 1 and all(np.array_equal(start[k], src[k]) for k in changed)
    [k] = [k for k in start if "view_embed" in k]
    assert start[k].shape == (4, src[k].shape[1]) and np.array_equal(start[k], new[k])
    assert not any(np.array_equal(src[k], new[k]) for k in changed)  # so each taken leaf is the export's
    assert all(np.array_equal(a, b) for a, b in zip(_leaves(got.opt_state), _leaves(fresh.opt_state)))
    assert warm_start(fresh, override(four, "train.init_from=")) is fresh
    no_tim = override(one, "model.use_tim=false")
    export_params(tmp_path / "no_tim" / "params", model_lib.init_params(no_tim.model, 5),
                  {"config": config_json(no_tim)})  # fmt: skip
    with pytest.raises(ValueError, match=r"train.init_from: .* has no parameter .*tim"):
        warm_start(fresh, override(four, f"train.init_from={tmp_path / 'no_tim'}"))
