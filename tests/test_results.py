"""The tables in results/ are generated: rebuilding them from the committed JSON gives the same text."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"


@pytest.mark.parametrize(
    ("script", "mode", "table", "patterns"),
    [
        (
            "bench_backbones.py",
            "--summary-only",
            "backbones.md",
            ("backbones_*.json", "qwen2_profile_*.json"),
        ),
        ("bench_sim.py", "--summary-only", "sim.md", ("sim_*.json",)),
        ("bench_serve.py", "--summary-only", "serve.md", ("serve_*.json",)),
        ("main_table.py", "report", "main_table.md", ("main_table_*.json",)),
        ("zero_shot.py", "report", "zero_shot.md", ("zero_shot_*.json",)),
        ("recognition.py", "report", "recognition.md", ("recognition_*.json",)),
        ("memory_need.py", "report", "memory_need.md", ("memory_need_*.json",)),
    ],
)
def test_summary_tables_rebuild_from_their_json(tmp_path, script, mode, table, patterns):
    for pattern in patterns:
        for f in RESULTS.glob(pattern):
            shutil.copy(f, tmp_path / f.name)
    subprocess.run(
        [sys.executable, str(ROOT / "experiments" / script), mode, "--out", str(tmp_path)],
        check=True,
        capture_output=True,
        cwd=ROOT,
    )
    assert (tmp_path / table).read_text() == (RESULTS / table).read_text()


def test_a_partial_eval_keeps_the_file_only_when_it_holds_the_same_sizes(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import common

    path = tmp_path / "main_table_cpu.json"
    args = argparse.Namespace(splits=["STT"], baselines=None, episodes=8, image_size=64)
    assert common.partial_table(path, args, ["--splits", "--baselines"]) == {}  # no file yet
    old = {"episodes": 8, "image_size": 64, "rows": {"1/DT/expert": {"success": [1.0]}}}
    common.write_json(path, old)
    assert common.partial_table(path, args, ["--splits", "--baselines"]) == old
    full = argparse.Namespace(splits=None, baselines=None, episodes=8, image_size=64)
    assert common.partial_table(path, full, ["--splits", "--baselines"]) == {}  # a whole table starts afresh
    bare = argparse.Namespace(splits=None, baselines=[], episodes=8, image_size=64)  # `--baselines` alone
    assert common.partial_table(path, bare, ["--splits", "--baselines"]) == old
    other = argparse.Namespace(splits=["STT"], baselines=None, episodes=16, image_size=64)
    with pytest.raises(SystemExit, match=r"--splits: .* holds 8 episodes at 64 px, not 16 at 64"):
        common.partial_table(path, other, ["--splits", "--baselines"])
