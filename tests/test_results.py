"""The tables in results/ are generated: rebuilding them from the committed JSON gives the same text."""

from __future__ import annotations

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
