"""The zero-shot partition: training draws no held-out appearance, the zero-shot targets are all held out."""

import jax
import numpy as np
import pytest
from pins import check_pinned

from trackvla_jax import agent
from trackvla_jax.configs import CONFIGS, DataConfig
from trackvla_jax.sim import furniture, holdout, tasks
from trackvla_jax.sim import humans as hu
from trackvla_jax.sim.apartment import generate_scene
from trackvla_jax.sim.env import ZERO_SHOT_TASKS, zero_shot_config
from trackvla_jax.tokenizer import COLOR_NAMES

WORLDS = 24


def _sample(split: str, appearances: str):
    cfg = tasks.TaskConfig(split=split, appearances=appearances)
    keys = jax.random.split(jax.random.PRNGKey(77), WORLDS)
    scenes = jax.jit(jax.vmap(generate_scene))(keys)
    ep = jax.jit(jax.vmap(lambda k, s: tasks.sample_episode(k, s, cfg)))(keys, scenes)
    app = ep.humans.appearance
    attrs = np.stack(
        [np.asarray(app.shirt), np.asarray(app.pants), np.asarray(app.hat), np.asarray(app.tall)], -1
    )
    return ep, np.asarray(jax.vmap(holdout.held_out)(app)), attrs


def test_the_partition_keeps_every_word_and_both_classes():
    held = holdout.HELD_OUT_OUTFITS
    assert held.sum() == len(hu.SHIRT_COLORS)  # one outfit per shirt colour
    assert held[:, [c for c in range(len(COLOR_NAMES)) if c not in hu.PANTS_COLORS]].sum() == 0
    seen = ~held[np.ix_(hu.SHIRT_COLORS, hu.PANTS_COLORS)]
    assert seen.all(1).sum() == 0 and (seen.sum(1) >= 2).all() and (seen.sum(0) >= 2).all()
    assert (
        holdout.SEEN_TALL[1] < holdout.HELD_OUT_TALL[0] and holdout.HELD_OUT_SHORT[1] < holdout.SEEN_SHORT[0]
    )
    for band in (holdout.SEEN_TALL, holdout.SEEN_SHORT, holdout.HELD_OUT_TALL, holdout.HELD_OUT_SHORT):
        assert band[0] < band[1]


def test_training_draws_no_held_out_appearance_and_keeps_the_dt_rules():
    ep, held, a = _sample("DT", "seen")
    active = np.asarray(ep.humans.active)
    assert not held.any()  # nobody, target or not, active or not
    for w in range(WORLDS):
        others = active[w, 1:]
        diff = (a[w, 1:] != a[w, 0]).sum(-1)
        look = np.asarray(ep.lookalikes[w])
        assert int((diff[others] == 1).sum()) == int(look) >= 1  # look-alikes: exactly one attribute differs
        clear = others & (diff != 1)
        assert (a[w, 1:, :2] != a[w, 0, :2]).all(-1)[clear].all()  # the rest: shirt and pants differ


def test_zero_shot_targets_are_held_out_and_keep_the_stt_rules():
    ep, held, a = _sample("STT", "unseen")
    app = ep.humans.appearance
    assert held[:, 0].all()
    outfit = holdout.HELD_OUT_OUTFITS[a[:, 0, 0], a[:, 0, 1]]
    h, tall = np.asarray(app.height[:, 0]), a[:, 0, 3].astype(bool)
    band = np.where(tall[:, None], holdout.HELD_OUT_TALL, holdout.HELD_OUT_SHORT)
    assert outfit.all() and ((h >= band[:, 0] - 1e-6) & (h <= band[:, 1] + 1e-6)).all()  # both held out
    active = np.asarray(ep.humans.active)
    for w in range(WORLDS):
        assert (a[w, 1:, :2] != a[w, 0, :2]).all(-1)[active[w, 1:]].all()


def test_training_configs_draw_seen_appearances_and_evaluation_all():
    for name, cfg in CONFIGS.items():
        assert agent.env_config(cfg).appearances == "seen", name
        assert agent.env_config(cfg, appearances="all").task.appearances == "all", name
    with pytest.raises(ValueError, match=r"data\.appearances"):
        DataConfig(appearances="unseen")
    with pytest.raises(ValueError, match="appearances"):
        tasks.TaskConfig(appearances="novel")


def _mannequins(scene) -> int:
    p = scene.prisms
    bright = np.isin(np.asarray(p.color).round(2), np.asarray(furniture._NOVEL_COLORS).round(2)).all(-1)
    tall = np.asarray(p.z1 - p.z0) > 1.45
    return int((np.asarray(p.active) & (np.asarray(p.kind) == 1) & tall & bright).sum())


def test_zero_shot_tasks_hold_out_layouts_and_objects_that_training_never_draws():
    train_scene = agent.env_config(CONFIGS["tiny"]).scene
    assert train_scene.novel_objects == 0
    for task in ZERO_SHOT_TASKS:
        cfg = zero_shot_config(task)
        assert cfg.eval_protocol.max_steps == 500 and cfg.appearances == "unseen"
        assert cfg.scene.min_size >= train_scene.max_size  # every side longer than any training side
    key = jax.random.PRNGKey(4)
    novel = jax.jit(generate_scene, static_argnums=1)(key, zero_shot_config("unseen_objects").scene)
    plain = jax.jit(generate_scene, static_argnums=1)(key, zero_shot_config("single_target").scene)
    assert _mannequins(novel) >= 1 and _mannequins(plain) == 0
    check_pinned("zero-shot/unseen_objects scene", novel)  # the objects no training scene has (`pins.py`)
    with pytest.raises(ValueError, match="task"):
        zero_shot_config("unseen_people")
