"""Fixtures for the deployment checks: the Go chart renderer, built once per session, and a live fleet."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
# Where `make deploy-check` installs kubernetes-validate (deploy/tests/requirements.txt).
DEPLOY_PY = HERE.parents[1] / ".cache" / "deploy-py"
if DEPLOY_PY.is_dir() and str(DEPLOY_PY) not in sys.path:
    sys.path.append(str(DEPLOY_PY))

import chart  # noqa: E402
import fleet as fleet_mod  # noqa: E402


@pytest.fixture(scope="session")
def renderer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    try:
        return chart.build_renderer(tmp_path_factory.mktemp("render"))
    except RuntimeError as e:  # no Go: fail loudly, never skip
        pytest.fail(str(e))


@pytest.fixture(scope="session")
def fleet() -> Iterator[fleet_mod.Fleet]:
    """A live abp-server and abp-client (sim arm) on loopback, shared by the monitoring checks."""
    live = fleet_mod.Fleet()
    try:
        yield live
    finally:
        live.close()
