"""The command line's error boundary: one line and exit 2 for expected errors, the traceback with --debug."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from trackvla_jax import cli

CHECKPOINT = str(Path(__file__).resolve().parents[1] / "checkpoints" / "scratch64")

BAD = [
    (["eval", "--episodes", "0"], "--episodes"),
    (["eval", "--worlds", "-3"], "--worlds"),
    (["eval", "--views", "3"], "--views"),
    (["video", "--steps", "0"], "--steps"),
    (["video", "--every", "x"], "--every"),
    (["example", "--robots", "0"], "--robots"),
    (["train", "--workdir", "w", "--time-budget", "-5"], "--time-budget"),
    (["eval", "--policy", "nope"], "--policy"),
    (["eval", "--policy", "trackvla"], "--checkpoint"),
    (["eval", "--policy", "trackvla", "--checkpoint", "/nonexistent/run"], "--checkpoint"),
    (["train", "--workdir", "w", "--set", "train.steps=abc"], "train.steps"),
    (["train", "--workdir", "w", "--set", "train.lr=1e999"], "train.lr"),
    (["train", "--workdir", "w", "--set", "model.nope=1"], "nope"),
    (["gen-data", "--out", "d", "--config", "huge"], "config"),
    (["train", "--workdir", "w", "--data", "."], "--data"),
    (["eval", "--policy", "trackvla", "--checkpoint", CHECKPOINT, "--set", "model.hfov=1.0"], "model.hfov"),
    (["eval", "--policy", "trackvla", "--checkpoint", CHECKPOINT, "--config", "tiny"], "--config"),
    (["eval", "--policy", "trackvla", "--checkpoint", CHECKPOINT, "--views", "4"], "--views"),
    (["train", "--workdir", "w", "--set", "train.b2=1.5"], "train.b2"),
    (["train", "--workdir", "w", "--set", "train.b1=5"], "train.b1"),
    (["train", "--workdir", "w", "--set", "train.clip_norm=-1"], "train.clip_norm"),
    (["train", "--workdir", "w", "--set", "train.batch_size=0"], "train.batch_size"),
    (["train", "--workdir", "w", "--set", "train.steps"], "train.steps"),
    (["train", "--workdir", "a_file/w"], "--workdir"),
    (["gen-data", "--out", "a_file"], "--out"),
    (["eval", "--out", "a_file/summary.json"], "--out"),
    (["demo", "--results", "a_file/r"], "--results"),
    (["demo", "--checkpoint", CHECKPOINT, "--set", "model.history=2"], "model.history"),
    (["demo", "--checkpoint", CHECKPOINT, "--config", "tiny"], "--config"),
    (["demo", "--checkpoint", "/nonexistent/run"], "--checkpoint"),
    (["eval", "--split", "XX"], "--split"),
    (["eval", "--seed", "abc"], "--seed"),
    (["eval", "--image-size", "0"], "--image-size"),
]


SERVE_BAD = [
    (["serve"], "--config"),
    (["serve", "--config", "huge"], "config"),
    (["serve", "--port", "70000"], "--port"),
    (["serve", "--batch-sizes", "0,4"], "--batch-sizes"),
    (["serve", "--batch-sizes", "a"], "--batch-sizes"),
    (["serve", "--max-clients", "0"], "--max-clients"),
    (["serve", "--config", "tiny", "--api-key", " "], "--api-key"),
    (["serve", "--checkpoint", "/nonexistent/run"], "--checkpoint"),
    (["serve", "--checkpoint", CHECKPOINT, "--config", "tiny"], "--config"),
    (["serve", "--checkpoint", CHECKPOINT, "--set", "model.history=2"], "model.history"),
]


@pytest.mark.parametrize(("argv", "named"), SERVE_BAD, ids=[" ".join(a[1:3]) for a, _ in SERVE_BAD])
def test_serve_expected_errors_are_one_line(argv, named, capsys, tmp_path, monkeypatch):
    test_expected_errors_are_one_line(argv, named, capsys, tmp_path, monkeypatch)


@pytest.mark.parametrize(("argv", "named"), BAD)
def test_expected_errors_are_one_line(argv, named, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("not a folder")
    monkeypatch.delenv("TRACKVLA_DEBUG", raising=False)
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse's own errors: usage line + one message line, status 2
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err and named in err
    assert len([line for line in err.splitlines() if "error:" in line]) == 1


def test_debug_shows_the_traceback(monkeypatch):
    monkeypatch.delenv("TRACKVLA_DEBUG", raising=False)
    with pytest.raises(ValueError, match=r"train\.steps"):
        cli.main(["train", "--debug", "--workdir", "w", "--set", "train.steps=abc"])
    monkeypatch.setenv("TRACKVLA_DEBUG", "1")
    with pytest.raises(ValueError, match=r"train\.lr"):
        cli.main(["train", "--workdir", "w", "--set", "train.lr=-1"])


def test_out_folder_is_made_before_the_work(tmp_path):
    out = tmp_path / "new" / "deeper" / "summary.json"
    args = cli.build_parser().parse_args(["eval", "--out", str(out)])
    assert out.parent.is_dir() and args.out == str(out)
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["eval", "--out", str(tmp_path)])  # a folder, not a file


def test_every_flag_has_help():
    parser = cli.build_parser()
    subs = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))
    for name, sub in subs.choices.items():
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings} has no help text"
    assert set(subs.choices) == set(cli.COMMANDS)  # every command the parser declares has its handler


def test_a_bad_flag_in_a_fresh_process_prints_no_traceback_and_no_import_noise():
    run = subprocess.run(
        [sys.executable, "-m", "trackvla_jax.cli", "eval", "--policy", "nope", "--episodes", "4"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and "--policy" in run.stderr
    assert "warp" not in run.stdout + run.stderr


def test_progress_lines_show_when_a_checkpoint_read_imported_orbax_first():
    """`demo --checkpoint` reads the export (orbax, whose import installs absl's WARNING handler on the root
    logger) before logging is set up; the run's INFO lines must still show."""
    code = (
        "import logging, orbax.checkpoint; from trackvla_jax import cli; cli._setup_logging(); "
        "logging.getLogger('trackvla_jax.demo').info('training round 1')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "training round 1" in r.stderr, r.stderr


def test_a_checkpoint_loads_with_fp8_llm_kernels_and_nothing_else_of_its_model_changes():
    import argparse

    import jax.numpy as jnp

    args = argparse.Namespace(checkpoint=CHECKPOINT, config=None, set=["model.llm.weight_format=fp8"])
    cfg, params = cli._checkpoint(args)
    assert cfg.name == "scratch64" and cfg.model.llm.weight_format == "fp8"
    assert params["llm"]["layers"]["down_kernel"][...].dtype == jnp.float8_e4m3fn
    assert params["llm"]["embed_tokens"][...].dtype == cfg.model.dtype
    args.set = ["model.llm.attn_impl=cudnn"]
    with pytest.raises(cli.UsageError, match=r"model\.llm\.weight_format may be overridden"):
        cli._checkpoint(args)
