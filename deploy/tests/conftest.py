"""Fixtures for the deployment checks: the Go chart renderer, built once per session."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import chart  # noqa: E402


@pytest.fixture(scope="session")
def renderer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    try:
        return chart.build_renderer(tmp_path_factory.mktemp("render"))
    except RuntimeError as e:  # no Go: fail loudly, never skip
        pytest.fail(str(e))
