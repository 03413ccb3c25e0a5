//! Parity with scipy: knots, least-squares fits (`make_lsq_spline`), design matrices and `BSpline`
//! values and derivatives, on the cases recorded by `tests/fixtures/make_fixtures.py`.

// Test code: a malformed fixture should fail the test loudly, so unwrap/expect are fine here.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use abp_spline::{BSplineBasis, ChunkFitter, Spline};
use nalgebra::DMatrix;
use serde::Deserialize;

/// Largest allowed absolute difference from scipy.
const TOLERANCE: f64 = 1e-9;

#[derive(Deserialize)]
struct Fixture {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    degree: usize,
    num_control_points: usize,
    chunk_len: usize,
    knots: Vec<f64>,
    data: Vec<Vec<f64>>,
    control_points: Vec<Vec<f64>>,
    eval_u: Vec<f64>,
    design_matrix: Vec<Vec<f64>>,
    derivatives: Vec<Derivative>,
}

#[derive(Deserialize)]
struct Derivative {
    order: usize,
    values: Vec<Vec<f64>>,
}

fn load() -> Vec<Case> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/scipy_cases.json"
    );
    let text = std::fs::read_to_string(path).expect("read scipy fixture");
    let fixture: Fixture = serde_json::from_str(&text).expect("parse scipy fixture");
    assert!(fixture.cases.len() >= 10, "fixture has too few cases");
    fixture.cases
}

fn matrix(rows: &[Vec<f64>]) -> DMatrix<f64> {
    DMatrix::from_fn(rows.len(), rows[0].len(), |r, c| rows[r][c])
}

fn assert_close(what: &str, actual: &DMatrix<f64>, expected: &DMatrix<f64>) {
    assert_eq!(actual.shape(), expected.shape(), "{what}: shape");
    let diff = (actual - expected).abs().max();
    assert!(
        diff <= TOLERANCE,
        "{what}: max |diff| {diff:e} > {TOLERANCE:e}"
    );
}

fn basis(case: &Case) -> BSplineBasis {
    BSplineBasis::for_chunk(case.degree, case.num_control_points, case.chunk_len).unwrap()
}

#[test]
fn knots_match_scipy_reference() {
    for case in load() {
        let basis = basis(&case);
        assert_eq!(basis.knots().len(), case.knots.len());
        for (a, b) in basis.knots().iter().zip(&case.knots) {
            assert!((a - b).abs() <= 1e-12, "knot {a} vs {b}");
        }
    }
}

#[test]
fn fit_matches_make_lsq_spline() {
    for case in load() {
        let fitter = ChunkFitter::new(basis(&case), case.chunk_len).unwrap();
        let fitted = fitter.fit(&matrix(&case.data)).unwrap();
        let what = format!(
            "fit p={} N={} T={}",
            case.degree, case.num_control_points, case.chunk_len
        );
        assert_close(&what, &fitted, &matrix(&case.control_points));
    }
}

#[test]
fn row_major_fit_matches_make_lsq_spline() {
    for case in load() {
        let fitter = ChunkFitter::new(basis(&case), case.chunk_len).unwrap();
        let dims = case.data[0].len();
        let chunk: Vec<f64> = case.data.iter().flatten().copied().collect();
        let mut out = vec![f64::NAN; case.num_control_points * dims];
        fitter.fit_row_major_into(&chunk, dims, &mut out).unwrap();
        let fitted = DMatrix::from_row_slice(case.num_control_points, dims, &out);
        let what = format!(
            "row-major fit p={} N={} T={}",
            case.degree, case.num_control_points, case.chunk_len
        );
        assert_close(&what, &fitted, &matrix(&case.control_points));
        assert!(
            fitter
                .fit_row_major_into(&chunk[1..], dims, &mut out)
                .is_err()
        );
        assert!(fitter.fit_row_major_into(&chunk, 0, &mut out).is_err());
    }
}

#[test]
fn design_matrix_matches_bspline_design_matrix() {
    for case in load() {
        let design = basis(&case).design_matrix(&case.eval_u);
        assert_close("design matrix", &design, &matrix(&case.design_matrix));
    }
}

#[test]
fn values_and_derivatives_match_bspline() {
    for case in load() {
        let spline = Spline::new(basis(&case), matrix(&case.control_points)).unwrap();
        assert_eq!(case.derivatives.len(), case.degree.min(3) + 1);
        for derivative in &case.derivatives {
            let expected = matrix(&derivative.values);
            let sampled = spline
                .sample_derivative(&case.eval_u, derivative.order)
                .unwrap();
            let what = format!("p={} order {}", case.degree, derivative.order);
            assert_close(&what, &sampled, &expected);
            // The allocation-free path gives the same numbers.
            let mut row = vec![0.0; spline.dim()];
            for (m, &u) in case.eval_u.iter().enumerate() {
                spline
                    .derivative_into(u, derivative.order, &mut row)
                    .unwrap();
                for (d, v) in row.iter().enumerate() {
                    assert!(
                        (v - expected[(m, d)]).abs() <= TOLERANCE,
                        "{what} at u = {u}"
                    );
                }
            }
        }
    }
}
