"""Online DAgger: the expert relabel, the mixture policy, re-simulation, resume, CLI."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trackvla_jax import agent
from trackvla_jax.configs import DaggerConfig, get_config
from trackvla_jax.sim import policies
from trackvla_jax.sim.env import make_env

OVERRIDES = [
    "dagger.worlds=2", "dagger.rounds=2", "dagger.buffer_rounds=2", "dagger.noise=0.2", "data.steps=12",
    "train.steps=4", "train.batch_size=2", "train.log_every=2", "train.warmup_steps=1",
]  # fmt: skip
CFG = get_config("tiny", OVERRIDES)


def test_dagger_config_checks_and_schedule():
    d = DaggerConfig(beta_decay=0.5, beta_min=0.1)
    assert [d.beta(r) for r in range(5)] == [1.0, 0.5, 0.25, 0.125, 0.1]
    bad_cases = (
        {"worlds": 0}, {"beta_decay": 1.5}, {"noise": -0.1}, {"rounds": True}, {"teacher_gap": (3.0, 1.0)},
        {"teacher_gap": (0.2, 1.0)}, {"teacher_gap": (1.0, float("inf"))}, {"teacher_gap": 2.0},
        {"teacher_gap": (True, 2.0)},
    )  # fmt: skip
    for bad in bad_cases:
        with pytest.raises(ValueError, match="dagger\\."):
            DaggerConfig(**bad)


def test_mixture_executes_teacher_or_learner():
    env = make_env(agent.env_config(CFG))
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    learner, teacher = policies.stationary(), policies.random_policy()
    key = jax.random.PRNGKey(9)
    k_teacher = jax.random.split(key, 4)[1]
    _, a_teacher = teacher.act(teacher.init(state), state, k_teacher)
    for beta, want in ((1.0, a_teacher), (0.0, jnp.zeros(3))):
        mix = policies.mixture(learner, teacher, beta, noise=0.0)
        _, action = mix.act(mix.init(state), state, key)
        np.testing.assert_array_equal(np.asarray(action), np.asarray(want))
    noisy = policies.mixture(learner, teacher, 1.0, noise=0.3)
    _, action = noisy.act(noisy.init(state), state, key)
    assert not np.allclose(np.asarray(action), np.asarray(a_teacher))


def test_round_files_keep_the_learners_reasoning(tmp_path):
    """A round file keeps commands, tokens and confidences; one from before the reasoning was kept still
    replays, but a run that trains the memory on the learner's reasoning refuses it by name."""
    from trackvla_jax.train import dagger

    w, t = CFG.dagger.worlds, CFG.data.steps
    rng = np.random.default_rng(0)
    actions, token = rng.normal(size=(w, t, 3)), rng.integers(0, 900, (w, t))
    conf = rng.uniform(size=(w, t))
    dagger._save_round(tmp_path / "new.npz", actions, token, conf)
    got, (tok, c) = dagger._load_round(tmp_path / "new.npz", CFG)
    np.testing.assert_array_equal(got, actions.astype(np.float32))
    np.testing.assert_array_equal(tok, token)
    np.testing.assert_array_equal(c, conf.astype(np.float32))
    np.savez(tmp_path / "old.npz", actions=actions.astype(np.float32))
    assert dagger._load_round(tmp_path / "old.npz", CFG)[1] is None
    own = get_config("tiny", [*OVERRIDES, "dagger.tim_own_tokens=true"])
    with pytest.raises(ValueError, match=r"old\.npz keeps no learner reasoning"):
        dagger._load_round(tmp_path / "old.npz", own)
    with pytest.raises(ValueError, match="tim_own_tokens"):
        DaggerConfig(tim_own_tokens=1)
    no_tim = get_config("tiny", [*OVERRIDES, "dagger.tim_own_tokens=true", "model.use_tim=false"])
    with pytest.raises(ValueError, match=r"model\.use_tim"):
        dagger.fit_online(no_tim, tmp_path / "run", progress=False)
    one_view = get_config("tiny", [*OVERRIDES, "train.side_view_weight=3.0", "model.num_views=1"])
    with pytest.raises(ValueError, match=r"train\.side_view_weight: .* model\.num_views=1"):
        dagger.fit_online(one_view, tmp_path / "run1v", progress=False)
    from trackvla_jax.train.loop import fit

    with pytest.raises(ValueError, match="a recorded dataset has only the labels"):
        fit(own, None, tmp_path / "offline", progress=False)  # refused before the dataset is read


@pytest.mark.slow
def test_fit_online_resume_and_cli_in_a_fresh_process():
    """`online_check.py` in a subprocess: the relabel, re-simulation, resume and CLI checks compile large
    collection programs; in the suite's own process, writing later executables to the persistent
    compilation cache then aborted (twice, in different tests), so they run apart and write nothing to
    the cache (a minimum compile time no compile reaches); they still read the session's cache, e.g. the
    reset of this module's environment compiled by the tests above."""
    script = Path(__file__).parent / "online_check.py"
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0", str(script)],
        capture_output=True, text=True, timeout=2400, cwd=Path(__file__).parents[2],
        env=dict(os.environ, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1e9"),
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-3000:]
    assert "8 passed" in r.stdout
