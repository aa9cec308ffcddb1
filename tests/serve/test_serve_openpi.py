"""openpi's PyPI client (`WebsocketClientPolicy`, in its own venv: it pins numpy<2) drives the server.

Runs where the venv exists (``.venv-openpi/`` or ``$TRACKVLA_OPENPI_VENV``; build it with
``python experiments/openpi_client_check.py``), and skips saying so elsewhere.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

FILE = Path(__file__).resolve().parents[2] / "experiments" / "openpi_client_check.py"
_spec = importlib.util.spec_from_file_location("openpi_client_check", FILE)
check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(check)


@pytest.mark.skipif(
    not check.venv_python().exists(),
    reason=f"no openpi-client venv at {check.VENV} (python experiments/openpi_client_check.py builds it)",
)
def test_openpi_client_drives_the_server(served):
    cfg, _, server, port = served
    key = server.config.api_key
    summary = check.run_probe(check.venv_python(), port, key, cfg.num_views, cfg.image_size)
    assert summary["steps"] == [1, 2, 3] and summary["numpy"].startswith("1.")
    assert summary["metadata"]["config"] == "tiny" and "images" in summary["error"]
