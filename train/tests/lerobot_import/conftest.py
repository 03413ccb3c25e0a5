"""Fixtures of the LeRobot importer's tests (run by ``make test-lerobot`` in train/.venv-lerobot).

- ``lerobot_run``: ``python -m abp_train.import_lerobot`` as a subprocess, the way a user runs it.
- ``abp_server``: starts the real ``abp-server`` on a package, with the harness of the abpolicy tests
  (python/tests/conftest.py's ``AbpServer``: loopback ports, health SERVING, SIGTERM at the end; the
  binary is ``$ABP_TEST_SERVER_BIN``, else target/debug/abp-server, and a missing one fails the test).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

TRAIN = Path(__file__).resolve().parents[2]
REPO = TRAIN.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))  # checkpoints.py


def _harness():
    spec = importlib.util.spec_from_file_location("abp_server_harness", REPO / "python" / "tests" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


HARNESS = _harness()


def run_import(*args: str | Path) -> subprocess.CompletedProcess:
    """``python -m abp_train.import_lerobot ARGS`` in train/ (stdout and stderr captured)."""
    return subprocess.run(
        [sys.executable, "-m", "abp_train.import_lerobot", *map(str, args)],
        cwd=TRAIN,
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.fixture(scope="module")
def abp_server() -> Iterator[Callable[[Path], object]]:
    """Starts ``abp-server --plaintext`` on a package; every server is stopped after the module."""
    started = []

    def start(package: Path):
        server = HARNESS.AbpServer(package, ["--plaintext"])
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()
