"""The native basis, fit and evaluation against scipy (independent reference), to 1e-9 or tighter."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline, make_lsq_spline

import abpolicy
from reference import knots_for

#: (degree, control points, chunk length) cases: the DESIGN.md default and the edges of the range.
CASES = [(3, 8, 40), (3, 4, 4), (2, 6, 17), (5, 12, 60), (1, 3, 9), (3, 16, 48), (7, 9, 30)]


@pytest.mark.parametrize("degree,n,chunk_len", CASES)
def test_knots_match_the_scipy_reference(degree: int, n: int, chunk_len: int) -> None:
    basis = abpolicy.Basis.for_chunk(degree, n, chunk_len)
    np.testing.assert_allclose(basis.knots, knots_for(degree, n, chunk_len - 1), rtol=0, atol=1e-12)
    assert (basis.degree, basis.num_control_points, basis.domain_end) == (degree, n, chunk_len - 1)


@pytest.mark.parametrize("degree,n,chunk_len", CASES)
def test_fit_matches_make_lsq_spline(degree: int, n: int, chunk_len: int) -> None:
    rng = np.random.default_rng(degree * 100 + n)
    y = np.cumsum(rng.normal(size=(chunk_len, 5)), axis=0)
    knots = knots_for(degree, n, chunk_len - 1)
    expected = make_lsq_spline(np.arange(chunk_len, dtype=float), y, knots, k=degree).c
    fitter = abpolicy.ChunkFitter(abpolicy.Basis.for_chunk(degree, n, chunk_len), chunk_len)
    np.testing.assert_allclose(fitter.fit(y), expected, rtol=0, atol=1e-9 * max(1.0, np.abs(y).max()))


def test_batched_fit_equals_one_fit_per_chunk_for_any_layout() -> None:
    rng = np.random.default_rng(7)
    chunks = rng.normal(size=(3, 4, 40, 6))
    fitter = abpolicy.ChunkFitter.for_chunk(3, 8, 40)
    batched = fitter.fit(chunks)
    assert batched.shape == (3, 4, 8, 6)
    knots = knots_for(3, 8, 39.0)
    for i in range(3):
        for j in range(4):
            single = make_lsq_spline(np.arange(40.0), chunks[i, j], knots, k=3).c
            np.testing.assert_allclose(batched[i, j], single, rtol=0, atol=1e-9)
    # A Fortran-ordered, a strided and a float32 batch give the same answer as the C-ordered one.
    np.testing.assert_array_equal(fitter.fit(np.asfortranarray(chunks)), batched)
    wide = np.zeros((3, 4, 40, 12))
    wide[..., ::2] = chunks
    np.testing.assert_array_equal(fitter.fit(wide[..., ::2]), batched)
    as32 = chunks.astype(np.float32)
    np.testing.assert_allclose(fitter.fit(as32), fitter.fit(as32.astype(np.float64)), rtol=0, atol=0)


@pytest.mark.parametrize("degree,n,chunk_len", CASES)
def test_values_and_derivatives_match_bspline_at_real_u(degree: int, n: int, chunk_len: int) -> None:
    rng = np.random.default_rng(n)
    points = rng.normal(size=(n, 3))
    domain_end = chunk_len - 1.0
    knots = knots_for(degree, n, domain_end)
    u = np.concatenate([rng.uniform(0.0, domain_end, 200), np.unique(knots), [0.0, domain_end]])
    spline = abpolicy.Spline(abpolicy.Basis.for_chunk(degree, n, chunk_len), points)
    reference = BSpline(knots, points, degree)
    for order in range(degree + 1):
        expected = reference(u, nu=order)
        scale = max(1.0, np.abs(expected).max())
        np.testing.assert_allclose(spline(u, order), expected, rtol=0, atol=1e-9 * scale)
    assert np.all(spline(u, degree + 1) == 0.0)


def test_basis_values_match_the_scipy_design_matrix() -> None:
    knots = knots_for(3, 8, 39.0)
    u = np.linspace(0.0, 39.0, 157)
    expected = BSpline.design_matrix(u, knots, 3).toarray()
    basis = abpolicy.Basis.for_chunk(3, 8, 40)
    np.testing.assert_allclose(basis.evaluate(u), expected, rtol=0, atol=1e-12)
    # Rows are partitions of unity; derivatives of the partition vanish.
    np.testing.assert_allclose(basis.evaluate(u).sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(basis.evaluate(u, 1).sum(axis=1), 0.0, rtol=0, atol=1e-12)


def test_evaluation_keeps_the_shape_of_u_and_clamps_outside_the_domain() -> None:
    points = np.arange(16.0).reshape(8, 2)
    spline = abpolicy.Spline(abpolicy.Basis.for_chunk(3, 8, 40), points)
    assert spline(2.5).shape == (2,)
    assert spline(np.zeros((3, 4))).shape == (3, 4, 2)
    # Clamped, never extrapolated: the ends are the end control points.
    np.testing.assert_array_equal(spline([-5.0, 0.0]), [points[0], points[0]])
    np.testing.assert_array_equal(spline([39.0, 1e9]), [points[-1], points[-1]])
    np.testing.assert_array_equal(spline.control_points, points)
    assert spline.dim == 2 and spline.basis == abpolicy.Basis.for_chunk(3, 8, 40)
