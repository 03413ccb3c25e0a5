"""The raw-chunk package kind in ``abp_train.package`` (docs/model-package.md, "Raw-chunk packages"):
``models/raw-chunk-oracle``'s policy.json reads and writes back unchanged, its chunk positions are the
ones its scipy goldens were fitted on, and an inconsistent kind is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import make_lsq_spline

from abp_train.package import KIND_RAW_CHUNK, PolicySpec, RawChunk

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "models" / "raw-chunk-oracle"
GOLDEN = REPO / "server" / "tests" / "fixtures" / "raw_chunk" / "golden.json"


def test_the_oracle_round_trips_and_declares_its_chunk() -> None:
    text = json.loads((PACKAGE / "policy.json").read_text())
    spec = PolicySpec.read(PACKAGE)
    assert spec.raw_chunk == RawChunk(chunk_steps=30, rate_hz=30.0, start_steps=0, noise=(30, 2), max_rms=1e-4, max_abs=1e-3)
    assert spec.to_json() == text
    assert spec.to_json()["kind"] == KIND_RAW_CHUNK
    np.testing.assert_array_equal(spec.raw_chunk.positions(spec.history_steps), np.arange(1.0, 31.0))


def test_a_flow_package_keeps_no_kind_and_no_raw_chunk() -> None:
    spec = PolicySpec.read(REPO / "models" / "oracle")
    assert spec.raw_chunk is None
    out = spec.to_json()
    assert "kind" not in out and "raw_chunk" not in out


def test_the_goldens_are_scipys_fit_at_the_declared_positions() -> None:
    spec = PolicySpec.read(PACKAGE)
    golden = json.loads(GOLDEN.read_text())
    u = spec.raw_chunk.positions(spec.history_steps)
    x = u / (spec.history_steps + spec.horizon_steps - 1)
    for case in golden["cases"]:
        coef = np.asarray(case["coef"]).reshape(4, 2)
        chunk = np.asarray(case["state"])[None] + np.stack([x**k for k in range(4)], 1) @ coef
        chunk += np.sin(3 * np.pi * x)[:, None] * np.asarray(case["wave"])[None]
        fit = make_lsq_spline(u, chunk, np.asarray(golden["knots"]), k=3)
        np.testing.assert_allclose(fit.c.ravel(), case["control_points"], atol=1e-12)


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: d.update(kind="diffusion"),
        lambda d: d.pop("raw_chunk"),
        lambda d: d.pop("kind"),
    ],
)
def test_an_inconsistent_kind_is_refused(edit) -> None:
    d = json.loads((PACKAGE / "policy.json").read_text())
    edit(d)
    with pytest.raises(ValueError):
        PolicySpec.from_json(d)
