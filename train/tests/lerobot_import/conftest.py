"""Fixtures of the LeRobot importer's tests (run by ``make test-lerobot`` in train/.venv-lerobot).

- ``lerobot_run``: ``python -m abp_train.import_lerobot`` as a subprocess, the way a user runs it.
- ``abp_server``: starts the real ``abp-server`` on a package, with the harness of the abpolicy tests
  (python/tests/conftest.py's ``AbpServer``: loopback ports, health SERVING, SIGTERM at the end; the
  binary is ``$ABP_TEST_SERVER_BIN``, else target/debug/abp-server, and a missing one fails the test).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


TRAIN = Path(__file__).resolve().parents[2]
REPO = TRAIN.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))  # checkpoints.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # served_package.py
from served_package import abp_server  # noqa: E402,F401 - the fixture, offered to these tests


def run_import(*args: str | Path) -> subprocess.CompletedProcess:
    """``python -m abp_train.import_lerobot ARGS`` in train/ (stdout and stderr captured)."""
    return subprocess.run(
        [sys.executable, "-m", "abp_train.import_lerobot", *map(str, args)],
        cwd=TRAIN,
        capture_output=True,
        text=True,
        timeout=900,
    )
