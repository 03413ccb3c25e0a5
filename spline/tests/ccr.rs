//! CCR behaviour: idempotence on exact history, meeting a shifted history while leaving the tail alone,
//! the penalty weight as documented, and errors (never panics) on bad input.

// Test code: unexpected errors should fail the test loudly, so unwrap/expect are fine here.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use abp_spline::{BSplineBasis, CcrConfig, CcrSolver, Spline, SplineError, ccr_refit};
use nalgebra::DMatrix;

const CHUNK_LEN: usize = 40;
const N: usize = 8;
const D: usize = 7;

fn basis() -> BSplineBasis {
    BSplineBasis::for_chunk(3, N, CHUNK_LEN).unwrap()
}

/// A deterministic, non-trivial N x D set of predicted control points.
fn predicted() -> DMatrix<f64> {
    DMatrix::from_fn(N, D, |i, d| {
        (0.3 * i as f64 + 0.7 * d as f64).sin() + 0.1 * d as f64 - 0.05 * (i * i) as f64
    })
}

/// Executed positions at real (non-integer) u in [0, u_sw).
fn executed_u(count: usize, u_sw: f64) -> Vec<f64> {
    (0..count)
        .map(|m| u_sw * (m as f64 + 0.25) / count as f64)
        .collect()
}

fn sample(spline: &Spline, us: &[f64]) -> DMatrix<f64> {
    spline.sample(us).unwrap()
}

fn config(n_free: usize, w: f64) -> CcrConfig {
    CcrConfig {
        n_free,
        last_point_weight: w,
    }
}

const ALL_DIMS: [usize; D] = [0, 1, 2, 3, 4, 5, 6];

#[test]
fn exact_history_changes_nothing() {
    let pred = predicted();
    let spline = Spline::new(basis(), pred.clone()).unwrap();
    for count in [8, 12, 16, 20] {
        let us = executed_u(count, 9.4);
        let history = sample(&spline, &us);
        for w in [0.0, 0.05, 10.0] {
            let result =
                ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, w)).unwrap();
            // CCR solves for the correction against the prediction's errors, which are exactly zero
            // here (the history was evaluated with the same basis arithmetic): nothing moves at all.
            assert_eq!(result.control_points, pred, "M={count} w={w}");
            assert_eq!((result.rms_residual, result.max_abs_residual), (0.0, 0.0));
        }
    }
}

#[test]
fn shifted_history_is_met_and_tail_is_untouched() {
    let pred = predicted();
    let spline = Spline::new(basis(), pred.clone()).unwrap();
    let us = executed_u(12, 9.4);
    // The robot really ran 0.2 above the prediction in dims 0..3 (e.g. a lag or a disturbance).
    let mut history = sample(&spline, &us);
    for d in 0..3 {
        history.column_mut(d).add_scalar_mut(0.2);
    }
    let refit_dims = [0, 1, 2, 3, 4, 5];
    let result = ccr_refit(&basis(), &pred, &us, &history, &refit_dims, &config(4, 0.0)).unwrap();
    // Un-freed control points (rows 4..8) and the non-refit dimension 6 keep the prediction exactly.
    for i in 0..N {
        for d in 0..D {
            if i >= 4 || d == 6 {
                assert_eq!(
                    result.control_points[(i, d)],
                    pred[(i, d)],
                    "({i}, {d}) moved"
                );
            }
        }
    }
    // Dims 4, 5 had exact history: unchanged. Dims 0..3 moved towards the history.
    for d in 4..6 {
        for i in 0..4 {
            assert!((result.control_points[(i, d)] - pred[(i, d)]).abs() <= 1e-9);
        }
    }
    let refitted = Spline::new(basis(), result.control_points.clone()).unwrap();
    let on_history = sample(&refitted, &us);
    // With 4 free points and a constant offset over u in [0, 9.4) the fit is close but not exact,
    // because the fixed points 4.. also shape the curve there; the residual is what CCR reports.
    let mut sum_sq = 0.0;
    let mut max_abs: f64 = 0.0;
    for &d in &refit_dims {
        for m in 0..us.len() {
            let r = on_history[(m, d)] - history[(m, d)];
            sum_sq += r * r;
            max_abs = max_abs.max(r.abs());
        }
    }
    let rms = (sum_sq / (us.len() * refit_dims.len()) as f64).sqrt();
    assert!((rms - result.rms_residual).abs() <= 1e-12);
    assert!((max_abs - result.max_abs_residual).abs() <= 1e-12);
    // Far better than not refitting at all (the shift itself, 0.2 on three of six dims).
    let unrefitted_rms = (0.04_f64 * 3.0 / 6.0).sqrt();
    assert!(
        result.rms_residual < 0.1 * unrefitted_rms,
        "rms {}",
        result.rms_residual
    );
    // At the first sample (u ~ 0.2) the curve starts at the history (the clamped start point is free).
    for d in 0..3 {
        assert!((on_history[(0, d)] - history[(0, d)]).abs() < 0.01);
    }
}

#[test]
fn history_reachable_by_free_points_is_met_exactly() {
    // If the history comes from a spline that differs from the prediction only in the free points,
    // CCR with w = 0 recovers that spline exactly.
    let pred = predicted();
    let mut truth = pred.clone();
    for i in 0..4 {
        for d in 0..D {
            truth[(i, d)] += 0.1 * (i + d) as f64 - 0.25;
        }
    }
    let truth_spline = Spline::new(basis(), truth.clone()).unwrap();
    let us = executed_u(10, 9.4);
    let history = sample(&truth_spline, &us);
    let result = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, 0.0)).unwrap();
    assert!((&result.control_points - &truth).abs().max() <= 1e-9);
    assert!(result.max_abs_residual <= 1e-10);
}

/// Plain least squares through nalgebra's SVD, for comparison with CCR at w = 0 and w > 0.
fn reference_refit(
    pred: &DMatrix<f64>,
    us: &[f64],
    history: &DMatrix<f64>,
    n_free: usize,
    w: f64,
) -> DMatrix<f64> {
    let design = basis().design_matrix(us);
    let b_free = design.columns(0, n_free).into_owned();
    let b_fixed = design.columns(n_free, N - n_free).into_owned();
    let mut out = pred.clone();
    for d in 0..D {
        let target = history.column(d) - &b_fixed * pred.view((n_free, d), (N - n_free, 1));
        // Stack the penalty row sqrt(w) * e_last = sqrt(w) * c_pred_last below the samples.
        let rows = us.len() + 1;
        let mut a = DMatrix::zeros(rows, n_free);
        a.view_mut((0, 0), (us.len(), n_free)).copy_from(&b_free);
        a[(us.len(), n_free - 1)] = w.sqrt();
        let mut b = nalgebra::DVector::zeros(rows);
        b.rows_mut(0, us.len()).copy_from(&target);
        b[us.len()] = w.sqrt() * pred[(n_free - 1, d)];
        let solution = a.svd(true, true).solve(&b, 1e-14).unwrap();
        out.view_mut((0, d), (n_free, 1)).copy_from(&solution);
    }
    out
}

#[test]
fn penalty_matches_the_documented_objective() {
    let pred = predicted();
    let us = executed_u(14, 9.4);
    let history = DMatrix::from_fn(us.len(), D, |m, d| 0.3 + 0.02 * m as f64 - 0.1 * d as f64);
    for (n_free, w) in [(4, 0.0), (4, 0.05), (4, 3.0), (3, 0.5), (5, 0.05)] {
        let result = ccr_refit(
            &basis(),
            &pred,
            &us,
            &history,
            &ALL_DIMS,
            &config(n_free, w),
        )
        .unwrap();
        let expected = reference_refit(&pred, &us, &history, n_free, w);
        let diff = (&result.control_points - &expected).abs().max();
        assert!(diff <= 1e-9, "n_free={n_free} w={w}: |diff| {diff:e}");
    }
}

#[test]
fn large_weight_pins_the_last_free_point() {
    let pred = predicted();
    let us = executed_u(14, 9.4);
    let history = DMatrix::from_fn(us.len(), D, |m, d| 0.3 + 0.02 * m as f64 - 0.1 * d as f64);
    let free = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, 0.0)).unwrap();
    let pinned = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, 1e9)).unwrap();
    let mut moved_free: f64 = 0.0;
    for d in 0..D {
        moved_free = moved_free.max((free.control_points[(3, d)] - pred[(3, d)]).abs());
        assert!(
            (pinned.control_points[(3, d)] - pred[(3, d)]).abs() <= 1e-6,
            "dim {d}"
        );
    }
    assert!(
        moved_free > 0.1,
        "w = 0 should move the last free point (moved {moved_free})"
    );
    // The movement of the last free point shrinks monotonically as w grows.
    let mut previous = f64::INFINITY;
    for w in [0.0, 0.01, 0.1, 1.0, 10.0, 100.0] {
        let r = ccr_refit(&basis(), &pred, &us, &history, &[0], &config(4, w)).unwrap();
        let moved = (r.control_points[(3, 0)] - pred[(3, 0)]).abs();
        assert!(moved < previous, "w = {w}: moved {moved} >= {previous}");
        previous = moved;
    }
}

#[test]
fn solver_reuse_matches_one_shot_and_leaves_non_refit_dims() {
    let pred = predicted();
    let mut solver = CcrSolver::with_capacity(20, N);
    let mut out = DMatrix::zeros(N, D);
    for count in [8, 20, 12] {
        let us = executed_u(count, 9.4);
        let history = DMatrix::from_fn(count, D, |m, d| (m as f64 * 0.1 + d as f64).cos());
        let one_shot = ccr_refit(
            &basis(),
            &pred,
            &us,
            &history,
            &[1, 3],
            &CcrConfig::default(),
        )
        .unwrap();
        let residuals = solver
            .refit_into(
                &basis(),
                &pred,
                &us,
                &history,
                &[1, 3],
                &CcrConfig::default(),
                &mut out,
            )
            .unwrap();
        assert_eq!(out, one_shot.control_points);
        assert_eq!(residuals.rms_residual, one_shot.rms_residual);
        for d in [0, 2, 4, 5, 6] {
            assert_eq!(out.column(d), pred.column(d));
        }
    }
}

#[test]
fn empty_refit_dims_returns_the_prediction() {
    let pred = predicted();
    let result = ccr_refit(
        &basis(),
        &pred,
        &[],
        &DMatrix::zeros(0, D),
        &[],
        &CcrConfig::default(),
    )
    .unwrap();
    assert_eq!(result.control_points, pred);
    assert_eq!((result.rms_residual, result.max_abs_residual), (0.0, 0.0));
}

#[test]
fn too_few_samples_is_underdetermined() {
    let pred = predicted();
    let spline = Spline::new(basis(), pred.clone()).unwrap();
    let us = executed_u(3, 5.0);
    let history = sample(&spline, &us);
    let err = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, 0.0)).unwrap_err();
    assert_eq!(
        err,
        SplineError::Underdetermined {
            usable_samples: 3,
            required: 4
        }
    );
    // With w > 0 the last free point is pinned, so three samples suffice for four free points.
    let ok = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, 0.05)).unwrap();
    assert!((&ok.control_points - &pred).abs().max() <= 1e-9);
    let none = ccr_refit(
        &basis(),
        &pred,
        &[],
        &DMatrix::zeros(0, D),
        &ALL_DIMS,
        &config(2, 0.0),
    );
    assert_eq!(
        none.unwrap_err(),
        SplineError::Underdetermined {
            usable_samples: 0,
            required: 2
        }
    );
}

#[test]
fn samples_that_miss_the_free_points_do_not_count() {
    // With T = 40, N = 8 the breakpoints are 0, 7.8, 15.6, ...: control point 0 only acts on [0, 7.8).
    let pred = predicted();
    let us = [20.0, 21.0, 22.0, 23.0, 24.0];
    let history = DMatrix::zeros(us.len(), D);
    let err = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(1, 0.0)).unwrap_err();
    assert_eq!(
        err,
        SplineError::Underdetermined {
            usable_samples: 0,
            required: 1
        }
    );
}

#[test]
fn repeated_position_is_rank_deficient() {
    let pred = predicted();
    let us = [2.5; 6];
    let history = DMatrix::from_element(us.len(), D, 0.1);
    let err = ccr_refit(&basis(), &pred, &us, &history, &ALL_DIMS, &config(4, 0.0)).unwrap_err();
    assert!(
        matches!(err, SplineError::RankDeficient { unknown: 1, .. }),
        "{err:?}"
    );
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let pred = predicted();
    let us = executed_u(10, 9.4);
    let history = DMatrix::from_element(us.len(), D, 0.1);
    let cfg = CcrConfig::default();
    let b = basis();
    let shape = |r: Result<_, SplineError>| matches!(r, Err(SplineError::ShapeMismatch { .. }));
    assert!(shape(ccr_refit(
        &b,
        &pred.rows(0, 7).into_owned(),
        &us,
        &history,
        &ALL_DIMS,
        &cfg
    )));
    assert!(shape(ccr_refit(
        &b,
        &pred,
        &us[..9],
        &history,
        &ALL_DIMS,
        &cfg
    )));
    assert!(shape(ccr_refit(
        &b,
        &pred,
        &us,
        &history.columns(0, 6).into_owned(),
        &ALL_DIMS,
        &cfg
    )));
    assert!(shape(ccr_refit(
        &b,
        &DMatrix::zeros(N, 0),
        &us,
        &DMatrix::zeros(10, 0),
        &[],
        &cfg
    )));
    assert_eq!(
        ccr_refit(&b, &pred, &us, &history, &[7], &cfg).unwrap_err(),
        SplineError::DimensionOutOfRange {
            dim: 7,
            num_dims: 7
        }
    );
    for n_free in [0, 9] {
        let err = ccr_refit(&b, &pred, &us, &history, &ALL_DIMS, &config(n_free, 0.0)).unwrap_err();
        assert_eq!(
            err,
            SplineError::InvalidFreeCount {
                n_free,
                num_control_points: N
            }
        );
    }
    for w in [-1.0, f64::NAN, f64::INFINITY] {
        let err = ccr_refit(&b, &pred, &us, &history, &ALL_DIMS, &config(4, w)).unwrap_err();
        assert!(matches!(err, SplineError::InvalidWeight { .. }));
    }
    let mut bad_u = us.clone();
    bad_u[3] = f64::NAN;
    assert_eq!(
        ccr_refit(&b, &pred, &bad_u, &history, &ALL_DIMS, &cfg).unwrap_err(),
        SplineError::NonFinite { what: "executed_u" }
    );
    bad_u[3] = -0.5;
    assert!(matches!(
        ccr_refit(&b, &pred, &bad_u, &history, &ALL_DIMS, &cfg).unwrap_err(),
        SplineError::OutOfDomain { .. }
    ));
    bad_u[3] = 39.5;
    assert!(matches!(
        ccr_refit(&b, &pred, &bad_u, &history, &ALL_DIMS, &cfg).unwrap_err(),
        SplineError::OutOfDomain { .. }
    ));
    let mut bad_history = history.clone();
    bad_history[(2, 5)] = f64::NAN;
    assert_eq!(
        ccr_refit(&b, &pred, &us, &bad_history, &ALL_DIMS, &cfg).unwrap_err(),
        SplineError::NonFinite {
            what: "executed samples"
        }
    );
    // A NaN in a column that is not refitted (e.g. a gripper that reports nothing) is not read.
    assert!(ccr_refit(&b, &pred, &us, &bad_history, &[0, 1, 2, 3, 4, 6], &cfg).is_ok());
    let mut bad_pred = pred.clone();
    bad_pred[(6, 0)] = f64::INFINITY;
    assert_eq!(
        ccr_refit(&b, &bad_pred, &us, &history, &ALL_DIMS, &cfg).unwrap_err(),
        SplineError::NonFinite {
            what: "predicted control points"
        }
    );
    // After a shape-valid call fails, the output holds the prediction (a safe fallback).
    let mut solver = CcrSolver::new();
    let mut out = DMatrix::from_element(N, D, 9.0);
    let err = solver.refit_into(
        &b,
        &pred,
        &[2.5; 6],
        &DMatrix::zeros(6, D),
        &ALL_DIMS,
        &config(4, 0.0),
        &mut out,
    );
    assert!(matches!(err, Err(SplineError::RankDeficient { .. })));
    assert_eq!(out, pred);
    let mut wrong_out = DMatrix::zeros(N, D - 1);
    assert!(matches!(
        solver.refit_into(&b, &pred, &us, &history, &ALL_DIMS, &cfg, &mut wrong_out),
        Err(SplineError::ShapeMismatch { .. })
    ));
}
