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


def test_a_partial_eval_keeps_the_file_only_when_it_holds_the_same_bank(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import common

    flags = ["--splits", "--baselines"]
    path = tmp_path / "main_table_cpu.json"
    ns = lambda splits=("STT",), baselines=None, **kw: argparse.Namespace(
        splits=splits, baselines=baselines, **{"episodes": 8, "worlds": 1024, "image_size": 64, **kw}
    )
    assert common.partial_table(path, ns(), flags) == {}  # no file yet
    old = {"episodes": 8, "worlds": 8, "image_size": 64, "rows": {"1/DT/expert": {"success": [1.0]}}}
    common.write_json(path, old)
    assert common.partial_table(path, ns(), flags) == old  # --worlds 1024 deals 8 episodes to 8 worlds
    assert common.partial_table(path, ns(worlds=8), flags) == old
    assert common.partial_table(path, ns(splits=None), flags) == {}  # a whole table starts afresh
    assert common.partial_table(path, ns(splits=None, baselines=[]), flags) == old  # `--baselines` alone
    with pytest.raises(SystemExit, match=r"holds episodes 8, worlds 8, .* not episodes 16, worlds 16"):
        common.partial_table(path, ns(episodes=16), flags)
    with pytest.raises(SystemExit, match=r"holds episodes 8, worlds 8, .* not episodes 8, worlds 4"):
        common.partial_table(path, ns(worlds=4), flags)  # 2 episodes a world: other policy keys
    common.write_json(path, {k: v for k, v in old.items() if k != "worlds"})
    with pytest.raises(SystemExit, match=r"--baselines: .* holds episodes 8, worlds unrecorded"):
        common.partial_table(path, ns(splits=None, baselines=[]), flags)  # a file from before the field
