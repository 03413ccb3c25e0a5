"""train/'s chunk spline (abpolicy, the Rust abp-spline): parity with scipy, abp-spline's shared fixture and the
numpy implementation train/ used before, so the move did not change the training targets."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.interpolate import BSpline, make_lsq_spline

import abpolicy
from abp_train.spline import ChunkFitter, ChunkSpline

import numpy_spline
from numpy_spline import basis_matrix, clamped_uniform_knots

from conftest import SPLINE_FIXTURE


def shared_cases() -> list[dict]:
    return json.loads(SPLINE_FIXTURE.read_text())["cases"]


def test_shared_fixture_has_the_default_chunk() -> None:
    cases = shared_cases()
    assert len(cases) >= 10
    assert any((c["degree"], c["num_control_points"], c["chunk_len"]) == (3, 8, 40) for c in cases)


@pytest.mark.parametrize("case", shared_cases(), ids=lambda c: f"p{c['degree']}n{c['num_control_points']}T{c['chunk_len']}")
def test_fit_parity_with_abp_spline_fixture(case: dict) -> None:
    spline = ChunkSpline(case["degree"], case["num_control_points"], case["chunk_len"])
    np.testing.assert_array_equal(spline.knots, np.asarray(case["knots"]))
    design = spline.design_matrix(np.asarray(case["eval_u"]))
    np.testing.assert_allclose(design, np.asarray(case["design_matrix"]), rtol=0, atol=1e-12)
    points = ChunkFitter(spline).fit(np.asarray(case["data"]))
    np.testing.assert_allclose(points, np.asarray(case["control_points"]), rtol=0, atol=1e-10)
    values = spline.evaluate(points, np.asarray(case["eval_u"]))
    order0 = next(d for d in case["derivatives"] if d["order"] == 0)
    np.testing.assert_allclose(values, np.asarray(order0["values"]), rtol=0, atol=1e-10)


def test_default_knots_match_design() -> None:
    knots = ChunkSpline(3, 8, 40).knots
    expected = [0, 0, 0, 0, 7.8, 15.6, 23.4, 31.2, 39, 39, 39, 39]
    np.testing.assert_allclose(knots, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("degree,n,chunk_len", [(3, 8, 40), (3, 4, 4), (2, 6, 17), (5, 9, 30)])
def test_basis_and_fit_match_scipy(degree: int, n: int, chunk_len: int) -> None:
    rng = np.random.default_rng(degree * 100 + n)
    spline = ChunkSpline(degree, n, chunk_len)
    u = np.concatenate([[0.0, chunk_len - 1.0], rng.uniform(0, chunk_len - 1, 200)])
    ref = BSpline.design_matrix(u, spline.knots, degree).toarray()
    np.testing.assert_allclose(spline.design_matrix(u), ref, rtol=0, atol=1e-13)
    y = rng.normal(size=(chunk_len, 3))
    lsq = make_lsq_spline(np.arange(chunk_len, dtype=float), y, spline.knots, k=degree)
    np.testing.assert_allclose(ChunkFitter(spline).fit(y), lsq.c, rtol=0, atol=1e-10)


def test_basis_is_a_partition_of_unity_and_clamps_outside() -> None:
    u = np.linspace(-5.0, 45.0, 1001)
    basis = ChunkSpline(3, 8, 40).design_matrix(u)
    np.testing.assert_allclose(basis, basis_matrix(clamped_uniform_knots(3, 8, 39.0), 3, u), rtol=0, atol=1e-13)
    np.testing.assert_allclose(basis.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.all(basis >= 0.0)
    np.testing.assert_array_equal(basis[u <= 0.0], np.eye(8)[[0]].repeat((u <= 0).sum(), 0))
    np.testing.assert_array_equal(basis[u >= 39.0], np.eye(8)[[7]].repeat((u >= 39).sum(), 0))


def test_batched_fit_equals_one_by_one() -> None:
    fitter = ChunkFitter(ChunkSpline(3, 8, 40))
    chunks = np.random.default_rng(1).normal(size=(5, 4, 40, 7))
    batched = fitter.fit(chunks)
    assert batched.shape == (5, 4, 8, 7)
    for i in range(5):
        for j in range(4):
            np.testing.assert_allclose(batched[i, j], fitter.fit(chunks[i, j]), rtol=0, atol=1e-13)


def test_invalid_sizes_are_refused() -> None:
    with pytest.raises(abpolicy.SplineError, match="too few for degree 3"):
        ChunkSpline(3, 3, 10)
    with pytest.raises(ValueError, match="chunk_len"):
        ChunkSpline(3, 8, 7)
    with pytest.raises(ValueError, match=r"\[..., 40, D\]"):
        ChunkFitter(ChunkSpline(3, 8, 40)).fit(np.zeros((39, 2)))


@pytest.mark.parametrize("degree,n,chunk_len", [(3, 8, 40), (3, 6, 24), (2, 10, 48)])
def test_targets_equal_the_former_numpy_fit(degree: int, n: int, chunk_len: int) -> None:
    chunks = np.cumsum(np.random.default_rng(n).normal(size=(6, chunk_len, 14)), axis=1)
    native = ChunkFitter(ChunkSpline(degree, n, chunk_len)).fit(chunks)
    former = numpy_spline.fit(clamped_uniform_knots(degree, n, chunk_len - 1.0), degree, chunks)
    np.testing.assert_allclose(native, former, rtol=0, atol=1e-10 * np.abs(chunks).max())
