"""Online training end to end: resume after a stop, and the CLI (run in a fresh process by test_dagger.py)."""

import jax
import numpy as np
import pytest
from test_dagger import CFG, OVERRIDES

from trackvla_jax.configs import get_config
from trackvla_jax.train import dagger
from trackvla_jax.train.loop import load_policy_params


def test_fit_online_resumes_to_the_same_parameters(tmp_path):
    whole = dagger.fit_online(CFG, tmp_path / "whole", progress=False)
    dagger.fit_online(CFG, tmp_path / "cut", progress=False, stop_at_round=1)  # "killed" after round 1
    assert not (tmp_path / "cut" / "params").exists()
    resumed = dagger.fit_online(CFG, tmp_path / "cut", progress=False)
    assert int(resumed.step) == int(whole.step) == CFG.train.steps
    for a, b in zip(jax.tree.leaves(whole.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert sorted(p.name for p in (tmp_path / "cut" / "rounds").iterdir()) == [
        "round-00000.npz", "round-00001.npz",
    ]  # fmt: skip
    exported = load_policy_params(tmp_path / "whole", CFG)
    np.testing.assert_array_equal(
        np.asarray(jax.tree.leaves(exported)[0]), np.asarray(jax.tree.leaves(whole.params)[0])
    )
    with pytest.raises(ValueError, match="different config"):
        dagger.fit_online(get_config("tiny", ["dagger.worlds=2"]), tmp_path / "whole", progress=False)


def test_cli_train_without_data_trains_online(tmp_path, capsys):
    from trackvla_jax.cli import main

    assert main(["train", "--config", "tiny", "--workdir", str(tmp_path), "--set", *OVERRIDES]) == 0
    assert "online to step 4 of 4" in capsys.readouterr().out
    assert (tmp_path / "params").is_dir() and len(list((tmp_path / "rounds").iterdir())) == 2
    # eval reads the config saved with the parameters: no --config, the workdir or its params folder
    for where in (tmp_path, tmp_path / "params"):
        argv = [
            "eval",
            "--policy",
            "trackvla",
            "--checkpoint",
            str(where),
            "--episodes",
            "1",
            "--worlds",
            "1",
        ]
        assert main(argv) == 0
        assert (
            "evaluating trackvla (tiny) on STT: 1 episodes, 1 worlds, 1 view(s) at 64 px"
            in capsys.readouterr().out
        )
    with pytest.raises(SystemExit, match="trained with 'tiny', not 'small'"):
        main(["eval", "--policy", "trackvla", "--checkpoint", str(tmp_path), "--config", "small"])
