"""The real abp-server for the importers' tests (``lerobot_import/``, ``official_import/``).

The harness is the abpolicy tests' own (python/tests/conftest.py's ``AbpServer``: loopback ports, health
SERVING, SIGTERM at the end; the binary is ``$ABP_TEST_SERVER_BIN``, else target/debug/abp-server, and
a missing one fails the test), loaded from its file so both venvs use the same code. A conftest that
imports :func:`abp_server` offers the fixture to its tests.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _harness():
    spec = importlib.util.spec_from_file_location("abp_server_harness", REPO / "python" / "tests" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: python/tests/conftest.py as a module.
HARNESS = _harness()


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
