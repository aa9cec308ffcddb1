"""The demo: a trained export evaluated beside the baselines (no data, no training); its committed reports."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from trackvla_jax import demo
from trackvla_jax import model as model_lib
from trackvla_jax.configs import get_config
from trackvla_jax.train.export import export_params
from trackvla_jax.train.loop import config_json

# short episodes and a one-layer model keep the five rows' compile and evaluation quick
CFG = get_config(
    "tiny",
    ["data.steps=24", "train.steps=7", "model.history=2", "model.llm.num_hidden_layers=1",
     "model.siglip.num_hidden_layers=1", "model.dinov2.num_hidden_layers=1"],
)  # fmt: skip


def _export(path):
    params = model_lib.init_params(CFG.model, 3)
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(4), len(leaves))  # every leaf moved off its initial value
    leaves = [x + 0.02 * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
    meta = {"config": config_json(CFG), "step": 5}  # stopped short of its schedule's 7 steps
    return export_params(path, jax.tree.unflatten(tree, leaves), meta)


def test_demo_of_a_checkpoint_evaluates_it_beside_the_baselines_and_trains_nothing(tmp_path):
    _export(tmp_path / "mine" / "params")
    workdir, results = tmp_path / "work", tmp_path / "results"
    report = demo.run_demo(
        workdir=workdir,
        results=results,
        eval_episodes=3,
        video=False,
        checkpoint=tmp_path / "mine" / "params",
    )
    assert not workdir.exists()  # no data generated, nothing trained
    assert report["report"] == str(results / "demo_mine.md")
    assert sorted(p.name for p in results.iterdir()) == ["demo_mine.json", "demo_mine.md"]
    assert (report["checkpoint"]["steps"], report["checkpoint"]["trained_steps"]) == (7, 5)
    assert "train" not in report and "data" not in report
    rows = report["eval"]["rows"]
    assert list(rows) == ["trackvla (tiny)", "expert", "color_servo", "random", "stationary"]
    for row in rows.values():
        assert len(row["tracking_rate"]) == 3
        assert all(0.0 <= x <= 1.0 for x in row["tracking_rate"])
    # the expert tracks where a stationary robot does not: the rows ran on real episodes
    assert np.mean(rows["expert"]["tracking_rate"]) > np.mean(rows["stationary"]["tracking_rate"])
    text = (results / "demo_mine.md").read_text()
    assert "Parameters: the trained export" in text and "generated no data" in text
    assert "trained for 5 of its schedule's 7 steps" in text
    assert "| trackvla (tiny) |" in text and "Its SR interval lies wholly above" in text
    assert json.loads((results / "demo_mine.json").read_text())["config"] == "tiny"


@pytest.mark.parametrize("name", ["demo", "demo_scratch64"])
def test_committed_demo_reports_rebuild_from_their_json(name):
    results = Path(__file__).resolve().parents[1] / "results"
    report = json.loads((results / f"{name}.json").read_text())
    assert demo._markdown(report) == (results / f"{name}.md").read_text()


def test_demo_of_a_checkpoint_refuses_a_model_override_from_python_too():
    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "scratch64"
    with pytest.raises(ValueError, match=r"model\.history: the checkpoint's model is fixed"):
        demo.run_demo(checkpoint=ckpt, overrides=("model.history=2",), video=False)
