"""CCR against a numpy port of the paper's objective (independent of the Rust Cholesky), to 1e-9."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

import abpolicy
from reference import knots_for, reference_ccr

#: The DESIGN.md chunk basis (p = 3, N = 8, T = 40), built independently.
KNOTS = knots_for(3, 8, 39.0)


@pytest.mark.parametrize("n_free,weight", [(4, 0.05), (4, 0.0), (2, 0.05), (6, 1.0), (3, 10.0)])
@pytest.mark.parametrize("samples", [8, 12, 20])
def test_ccr_matches_the_numpy_objective(n_free: int, weight: float, samples: int) -> None:
    rng = np.random.default_rng(n_free * 31 + samples)
    basis = abpolicy.Basis.for_chunk(3, 8, 40)
    predicted = rng.normal(size=(8, 7))
    # Executed history at real (not integer) positions before the switch, as the client sees it.
    u = np.sort(rng.uniform(0.0, 11.3, samples))
    executed = rng.normal(size=(samples, 7))
    refit_dims = [0, 1, 2, 3, 5]
    result = abpolicy.ccr_refit(
        basis, predicted, u, executed, n_free=n_free, last_point_weight=weight, refit_dims=refit_dims
    )
    expected = reference_ccr(KNOTS, 3, predicted, u, executed, n_free, weight, refit_dims)
    # 1e-9 of the largest point: a poorly covered free point (n_free = 6 on 8 samples) can be ~1e4, and the
    # normal equations square the conditioning that lstsq sees (measured: up to 9e-14 relative).
    scale = max(1.0, np.abs(expected).max())
    np.testing.assert_allclose(result.control_points, expected, rtol=0, atol=1e-9 * scale)
    # Dimensions outside refit_dims keep the prediction bit for bit.
    np.testing.assert_array_equal(result.control_points[:, [4, 6]], predicted[:, [4, 6]])
    fitted = BSpline(KNOTS, result.control_points, 3)(u)[:, refit_dims]
    residual = fitted - executed[:, refit_dims]
    assert result.rms_residual == pytest.approx(np.sqrt(np.mean(residual**2)), rel=1e-9, abs=1e-12)
    assert result.max_abs_residual == pytest.approx(np.abs(residual).max(), rel=1e-9, abs=1e-12)


def test_a_history_drawn_from_the_prediction_changes_nothing() -> None:
    basis = abpolicy.Basis.for_chunk(3, 8, 40)
    predicted = np.random.default_rng(1).normal(size=(8, 3))
    u = np.arange(10.0)
    executed = abpolicy.Spline(basis, predicted)(u)
    result = abpolicy.ccr_refit(basis, predicted, u, executed)
    np.testing.assert_allclose(result.control_points, predicted, rtol=0, atol=1e-12)
    assert result.rms_residual < 1e-12


def test_defaults_are_the_design_values_and_all_dims_refit() -> None:
    assert (abpolicy.DEFAULT_N_FREE, abpolicy.DEFAULT_LAST_POINT_WEIGHT) == (4, 0.05)
    rng = np.random.default_rng(3)
    basis = abpolicy.Basis.for_chunk(3, 8, 40)
    predicted, u, executed = rng.normal(size=(8, 2)), np.arange(9.0), rng.normal(size=(9, 2))
    result = abpolicy.ccr_refit(basis, predicted, u, executed)
    expected = reference_ccr(KNOTS, 3, predicted, u, executed, 4, 0.05, [0, 1])
    np.testing.assert_allclose(result.control_points, expected, rtol=0, atol=1e-9)
