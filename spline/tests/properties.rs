//! Property tests of the spline identities: partition of unity, derivatives against finite
//! differences, fit/evaluate round trips, CCR idempotence, and the end-point and clamping conventions.

// Test code: unexpected errors should fail the property loudly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use abp_spline::{
    BSplineBasis, CcrConfig, ChunkFitter, MAX_DEGREE, Spline, SplineError, ccr_refit,
};
use nalgebra::DMatrix;
use proptest::prelude::*;

/// (degree, num_control_points, chunk_len) with a valid, fully determined fit.
fn shape() -> impl Strategy<Value = (usize, usize, usize)> {
    (1usize..=5, 0usize..8).prop_flat_map(|(degree, extra)| {
        let n = degree + 1 + extra;
        (Just(degree), Just(n), n..n + 40)
    })
}

fn control_points(n: usize, d: usize) -> impl Strategy<Value = DMatrix<f64>> {
    proptest::collection::vec(-3.0f64..3.0, n * d).prop_map(move |v| DMatrix::from_vec(n, d, v))
}

proptest! {
    #[test]
    fn basis_is_a_partition_of_unity((degree, n, len) in shape(), frac in 0.0f64..=1.0) {
        let basis = BSplineBasis::for_chunk(degree, n, len).unwrap();
        let u = frac * basis.domain_end();
        let values = basis.evaluate(u, 0).unwrap();
        let sum: f64 = values.values.iter().sum();
        prop_assert!((sum - 1.0).abs() < 1e-12, "Σ B_i({u}) = {sum}");
        prop_assert!(values.values.iter().all(|&b| b >= -1e-15));
        // Derivatives of a partition of unity sum to zero.
        for order in 1..=degree {
            let d: f64 = basis.evaluate(u, order).unwrap().values.iter().sum();
            prop_assert!(d.abs() < 1e-9 * (1.0 + n as f64).powi(order as i32), "order {order}: {d}");
        }
        let row = basis.design_matrix(&[u]);
        prop_assert!((row.sum() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn derivatives_match_finite_differences(
        (degree, n, len) in shape(),
        frac in 0.02f64..0.98,
        seed_points in control_points(13, 2),
    ) {
        let basis = BSplineBasis::for_chunk(degree, n, len).unwrap();
        let spline = Spline::new(basis.clone(), seed_points.rows(0, n).into_owned()).unwrap();
        let u = frac * basis.domain_end();
        // Central differences; avoid straddling a knot, where higher derivatives jump.
        let h = 1e-5;
        let straddles = basis.knots().iter().any(|&k| (k - u).abs() <= h);
        prop_assume!(!straddles);
        let mut lo = [0.0; 2];
        let mut hi = [0.0; 2];
        let mut exact = [0.0; 2];
        for order in 1..=degree.min(3) {
            spline.derivative_into(u - h, order - 1, &mut lo).unwrap();
            spline.derivative_into(u + h, order - 1, &mut hi).unwrap();
            spline.derivative_into(u, order, &mut exact).unwrap();
            for d in 0..2 {
                let numeric = (hi[d] - lo[d]) / (2.0 * h);
                let scale = 1.0 + exact[d].abs();
                prop_assert!((numeric - exact[d]).abs() < 1e-4 * scale,
                    "order {order} dim {d}: numeric {numeric} vs {}", exact[d]);
            }
        }
    }

    #[test]
    fn fitting_a_sampled_spline_recovers_its_control_points(
        (degree, n, len) in shape(),
        points in control_points(13, 3),
    ) {
        let basis = BSplineBasis::for_chunk(degree, n, len).unwrap();
        let spline = Spline::new(basis.clone(), points.rows(0, n).into_owned()).unwrap();
        let chunk = spline.sample_steps(len).unwrap();
        let fitter = ChunkFitter::new(basis, len).unwrap();
        let fitted = fitter.fit(&chunk).unwrap();
        let diff = (&fitted - spline.control_points()).abs().max();
        prop_assert!(diff < 1e-8, "max |diff| {diff:e}");
    }

    #[test]
    fn ccr_is_idempotent(
        points in control_points(8, 7),
        u_sw in 6.0f64..14.0,
        count in 8usize..=20,
        shift in -0.5f64..0.5,
        w in prop_oneof![Just(0.0), 0.0f64..1.0],
    ) {
        let basis = BSplineBasis::for_chunk(3, 8, 40).unwrap();
        let spline = Spline::new(basis.clone(), points.clone()).unwrap();
        let us: Vec<f64> = (0..count).map(|m| u_sw * m as f64 / count as f64).collect();
        let mut history = spline.sample(&us).unwrap();
        history.add_scalar_mut(shift);
        let dims = [0, 1, 2, 3, 4, 5, 6];
        let config = CcrConfig { n_free: 4, last_point_weight: w };
        let once = ccr_refit(&basis, &points, &us, &history, &dims, &config).unwrap();
        // Refitting the refitted points to the same history changes nothing when w = 0 (it is already
        // the minimiser); with w > 0 the penalty anchor moved, so only check the tail and the w = 0 case.
        let twice = ccr_refit(&basis, &once.control_points, &us, &history, &dims,
            &CcrConfig { n_free: 4, last_point_weight: 0.0 }).unwrap();
        prop_assert!(twice.rms_residual <= once.rms_residual + 1e-12);
        if w == 0.0 {
            prop_assert!((&twice.control_points - &once.control_points).abs().max() < 1e-9);
        }
        prop_assert_eq!(once.control_points.rows(4, 4), points.rows(4, 4));
    }

    #[test]
    fn positions_outside_the_domain_are_clamped(
        (degree, n, len) in shape(),
        points in control_points(13, 2),
        beyond in 1e-6f64..1e6,
    ) {
        let basis = BSplineBasis::for_chunk(degree, n, len).unwrap();
        let spline = Spline::new(basis.clone(), points.rows(0, n).into_owned()).unwrap();
        let mut inside = [0.0; 2];
        let mut outside = [0.0; 2];
        for (edge, out_u) in [(0.0, -beyond), (basis.domain_end(), basis.domain_end() + beyond)] {
            spline.eval_into(edge, &mut inside).unwrap();
            spline.eval_into(out_u, &mut outside).unwrap();
            prop_assert_eq!(inside, outside);
        }
    }
}

#[test]
fn end_points_are_the_first_and_last_control_points() {
    let basis = BSplineBasis::for_chunk(3, 8, 40).unwrap();
    let points = DMatrix::from_fn(8, 3, |i, d| (i * 3 + d) as f64 * 0.1 - 0.7);
    let spline = Spline::new(basis, points.clone()).unwrap();
    let mut out = [0.0; 3];
    spline.eval_into(0.0, &mut out).unwrap();
    assert_eq!(
        out.as_slice(),
        points.row(0).iter().copied().collect::<Vec<_>>()
    );
    spline.eval_into(39.0, &mut out).unwrap();
    assert_eq!(
        out.as_slice(),
        points.row(7).iter().copied().collect::<Vec<_>>()
    );
    spline.eval_into(f64::INFINITY, &mut out).unwrap();
    assert_eq!(
        out.as_slice(),
        points.row(7).iter().copied().collect::<Vec<_>>()
    );
}

#[test]
fn knots_follow_the_design_convention() {
    // T = 40, N = 8, p = 3: breakpoints linspace(0, 39, 6), end multiplicity 4.
    let basis = BSplineBasis::for_chunk(3, 8, 40).unwrap();
    let expected = [
        0.0, 0.0, 0.0, 0.0, 7.8, 15.6, 23.4, 31.2, 39.0, 39.0, 39.0, 39.0,
    ];
    assert_eq!(basis.knots().len(), expected.len());
    for (a, b) in basis.knots().iter().zip(expected) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }
    assert_eq!(
        (
            basis.degree(),
            basis.num_control_points(),
            basis.domain_end()
        ),
        (3, 8, 39.0)
    );
}

#[test]
fn derivatives_above_the_degree_are_zero_and_nan_is_an_error() {
    let basis = BSplineBasis::for_chunk(2, 5, 16).unwrap();
    let spline = Spline::new(basis.clone(), DMatrix::from_fn(5, 2, |i, d| (i + d) as f64)).unwrap();
    let mut out = [1.0; 2];
    spline.derivative_into(3.3, 3, &mut out).unwrap();
    assert_eq!(out, [0.0, 0.0]);
    assert_eq!(
        spline.eval_into(f64::NAN, &mut out),
        Err(SplineError::NonFinite { what: "u" })
    );
    assert!(matches!(
        spline.eval_into(1.0, &mut [0.0; 3]),
        Err(SplineError::ShapeMismatch { .. })
    ));
    let design = basis.design_matrix(&[1.0, f64::NAN]);
    assert!(design.row(1).iter().all(|v| v.is_nan()));
    assert!((design.row(0).sum() - 1.0).abs() < 1e-12);
}

#[test]
fn constructors_validate_their_input() {
    assert_eq!(
        BSplineBasis::clamped_uniform(0, 8, 39.0),
        Err(SplineError::InvalidDegree {
            degree: 0,
            max: MAX_DEGREE
        })
    );
    assert!(matches!(
        BSplineBasis::clamped_uniform(MAX_DEGREE + 1, 20, 39.0),
        Err(SplineError::InvalidDegree { .. })
    ));
    assert_eq!(
        BSplineBasis::clamped_uniform(3, 3, 39.0),
        Err(SplineError::TooFewControlPoints {
            num_control_points: 3,
            degree: 3
        })
    );
    for end in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            BSplineBasis::clamped_uniform(3, 8, end),
            Err(SplineError::InvalidDomain { .. })
        ));
    }
    assert!(BSplineBasis::for_chunk(3, 8, 1).is_err());
    let basis = BSplineBasis::for_chunk(3, 8, 40).unwrap();
    assert!(matches!(
        Spline::new(basis.clone(), DMatrix::zeros(7, 2)),
        Err(SplineError::ShapeMismatch { .. })
    ));
    assert!(matches!(
        Spline::new(basis.clone(), DMatrix::zeros(8, 0)),
        Err(SplineError::ShapeMismatch { .. })
    ));
    let mut nan = DMatrix::zeros(8, 2);
    nan[(3, 1)] = f64::NAN;
    assert!(matches!(
        Spline::new(basis.clone(), nan),
        Err(SplineError::NonFinite { .. })
    ));
    assert!(matches!(
        ChunkFitter::new(basis.clone(), 7),
        Err(SplineError::Underdetermined { .. })
    ));
    assert!(matches!(
        ChunkFitter::new(basis.clone(), 41),
        Err(SplineError::OutOfDomain { .. })
    ));
    let fitter = ChunkFitter::new(basis, 40).unwrap();
    assert!(matches!(
        fitter.fit(&DMatrix::zeros(39, 7)),
        Err(SplineError::ShapeMismatch { .. })
    ));
    let mut chunk = DMatrix::zeros(40, 7);
    chunk[(12, 3)] = f64::INFINITY;
    assert_eq!(
        fitter.fit(&chunk),
        Err(SplineError::NonFinite { what: "chunk" })
    );
    let mut wrong = DMatrix::zeros(8, 6);
    assert!(matches!(
        fitter.fit_into(&DMatrix::zeros(40, 7), &mut wrong),
        Err(SplineError::ShapeMismatch { .. })
    ));
}
