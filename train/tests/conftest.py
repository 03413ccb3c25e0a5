"""Shared paths and helpers of the abp_train tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

TESTS = Path(__file__).resolve().parent
FIXTURES = TESTS / "fixtures"
REPO = TESTS.parents[1]
#: scipy reference cases committed by abp-spline (spline/tests/fixtures/make_fixtures.py).
SPLINE_FIXTURE = REPO / "spline" / "tests" / "fixtures" / "scipy_cases.json"
#: The bundled real-robot data set (shared/ beside the repository, as the Makefile expects it).
G1_DATA = REPO.parent / "shared" / "data" / "g1_arm_real"

sys.path.insert(0, str(FIXTURES))  # make_fixtures.expected_episode: what the fixtures hold


@pytest.fixture(autouse=True)
def _few_threads():
    """The suite runs on two cores; one torch thread per test process keeps timings predictable."""
    torch.set_num_threads(1)
    yield

#: The LeRobot importer's tests (tests/lerobot_import/) run in LeRobot's own venv, `make test-lerobot`;
#: this venv has no lerobot (its torch pin is LeRobot's), so they are not collected here.
collect_ignore = [] if importlib.util.find_spec("lerobot") else ["lerobot_import"]
