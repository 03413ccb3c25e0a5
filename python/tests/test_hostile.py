"""Hostile inputs: every bad value raises a Python exception with the Rust message, never a crash."""

from __future__ import annotations

import numpy as np
import pytest

import abpolicy
from abpolicy import SplineError


def test_bad_bases_are_refused_with_the_reason() -> None:
    with pytest.raises(SplineError, match="degree 0"):
        abpolicy.Basis(0, 8, 39.0)
    with pytest.raises(SplineError, match="too few for degree 3"):
        abpolicy.Basis(3, 3, 39.0)
    with pytest.raises(SplineError, match="domain end"):
        abpolicy.Basis(3, 8, float("nan"))
    with pytest.raises(SplineError, match="outside 1..=7"):
        abpolicy.Basis(99, 200, 10.0)
    with pytest.raises(OverflowError):
        abpolicy.Basis(-1, 8, 39.0)
    assert issubclass(SplineError, ValueError)


def test_bad_fits_are_refused() -> None:
    fitter = abpolicy.ChunkFitter.for_chunk(3, 8, 40)
    with pytest.raises(SplineError, match=r"\[\.\.\., 40, D\]"):
        fitter.fit(np.zeros((39, 2)))
    with pytest.raises(SplineError, match=r"\[\.\.\., 40, D\]"):
        fitter.fit(np.zeros(40))
    with pytest.raises(SplineError, match=r"\[\.\.\., 40, D\]"):
        fitter.fit(np.zeros((40, 0)))
    batch = np.zeros((3, 40, 2))
    batch[2, 5, 1] = np.inf
    with pytest.raises(SplineError, match="chunk 2 of the batch"):
        fitter.fit(batch)
    with pytest.raises(SplineError, match="fewer|Underdetermined|usable"):
        abpolicy.ChunkFitter(abpolicy.Basis.for_chunk(3, 8, 40), 5)
    with pytest.raises((TypeError, ValueError)):
        fitter.fit([["not", "numbers"]])
    assert fitter.fit(np.zeros((0, 40, 2))).shape == (0, 8, 2)


def test_bad_evaluations_and_refits_are_refused() -> None:
    basis = abpolicy.Basis.for_chunk(3, 8, 40)
    with pytest.raises(SplineError, match="control point rows"):
        abpolicy.Spline(basis, np.zeros((7, 2)))
    with pytest.raises(SplineError, match="non-finite"):
        abpolicy.Spline(basis, np.full((8, 2), np.nan))
    spline = abpolicy.Spline(basis, np.zeros((8, 2)))
    with pytest.raises(SplineError, match="non-finite"):
        spline([1.0, np.nan])
    predicted = np.zeros((8, 2))
    u, executed = np.arange(8.0), np.zeros((8, 2))
    with pytest.raises(SplineError, match="outside the spline domain"):
        abpolicy.ccr_refit(basis, predicted, np.r_[u[:-1], 40.0], executed)
    with pytest.raises(SplineError, match="dimension 2 is out of range"):
        abpolicy.ccr_refit(basis, predicted, u, executed, refit_dims=[2])
    with pytest.raises(SplineError, match="n_free|free"):
        abpolicy.ccr_refit(basis, predicted, u, executed, n_free=0)
    with pytest.raises(SplineError, match="weight"):
        abpolicy.ccr_refit(basis, predicted, u, executed, last_point_weight=-1.0)
    with pytest.raises(SplineError):
        abpolicy.ccr_refit(basis, predicted, u[:2], executed[:2])
    with pytest.raises(SplineError, match="rank|Rank"):
        abpolicy.ccr_refit(basis, predicted, np.zeros(8), executed, last_point_weight=0.0)
    with pytest.raises(SplineError):
        abpolicy.ccr_refit(basis, predicted, u, np.zeros((7, 2)))
    with pytest.raises(SplineError, match="non-finite"):
        abpolicy.ccr_refit(basis, predicted, u, np.full((8, 2), np.nan))


def test_metrics_refuse_short_or_bad_signals() -> None:
    with pytest.raises(SplineError):
        abpolicy.velocity_zcr(np.zeros(2))
    with pytest.raises(SplineError):
        abpolicy.acceleration_p95(np.zeros(10), 0.0)
    with pytest.raises(SplineError):
        abpolicy.mean_abs_error(np.zeros(3), np.zeros(4))
    with pytest.raises(SplineError):
        abpolicy.boundary_jump(np.zeros(5), 0)
    with pytest.raises(SplineError):
        abpolicy.percentile(np.zeros(3), 101.0)
