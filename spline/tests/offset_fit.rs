//! [`ChunkFitter::with_first_step`]: a chunk that covers only part of the spline's domain, as a
//! policy's raw action chunk does. Checked against the exact B-spline coefficients of a cubic
//! (blossoming: a polynomial of degree <= p is a spline of degree p, whatever the knots), so the
//! expected values owe nothing to the fitter.

// Test code: unexpected errors should fail the test loudly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use abp_spline::{BSplineBasis, ChunkFitter, SplineError};

/// The blossom of `a0 + a1 x + a2 x² + a3 x³` at (x1, x2, x3): control point i of the cubic on a
/// knot vector t is the blossom at (t[i+1], t[i+2], t[i+3]) (Marsden's identity).
fn blossom(a: [f64; 4], x: [f64; 3]) -> f64 {
    let [x1, x2, x3] = x;
    a[0] + a[1] * (x1 + x2 + x3) / 3.0
        + a[2] * (x1 * x2 + x1 * x3 + x2 * x3) / 3.0
        + a[3] * x1 * x2 * x3
}

#[test]
fn a_cubic_sampled_on_part_of_the_domain_gives_its_exact_control_points() {
    // N = 8 on [0, 31]; the chunk holds u = 1..=30 (30 steps), missing both ends.
    let basis = BSplineBasis::for_chunk(3, 8, 32).unwrap();
    let fitter = ChunkFitter::with_first_step(basis.clone(), 1, 30).unwrap();
    assert_eq!((fitter.first_step(), fitter.chunk_len()), (1, 30));
    let dims = [[0.3, -0.2, 0.01, -0.0004], [-1.0, 0.05, 0.002, 0.00003]];
    let chunk: Vec<f64> = (1..=30)
        .flat_map(|k| {
            let u = f64::from(k);
            dims.map(|a| a[0] + a[1] * u + a[2] * u * u + a[3] * u * u * u)
        })
        .collect();
    let mut out = vec![0.0; 8 * 2];
    fitter.fit_row_major_into(&chunk, 2, &mut out).unwrap();
    let t = basis.knots();
    for i in 0..8 {
        for (d, a) in dims.iter().enumerate() {
            let want = blossom(*a, [t[i + 1], t[i + 2], t[i + 3]]);
            let got = out[i * 2 + d];
            assert!(
                (got - want).abs() < 1e-9,
                "point {i} dim {d}: {got} vs {want}"
            );
        }
    }
}

#[test]
fn a_chunk_that_leaves_a_control_point_undetermined_or_runs_past_the_domain_is_refused() {
    let basis = BSplineBasis::for_chunk(3, 8, 32).unwrap();
    // Samples from u = 8 on: the first basis function (support [0, 6.2)) is never sampled.
    assert!(matches!(
        ChunkFitter::with_first_step(basis.clone(), 8, 24),
        Err(SplineError::RankDeficient { .. })
    ));
    // u = 2..=32 ends past the domain end 31.
    assert!(matches!(
        ChunkFitter::with_first_step(basis.clone(), 2, 31),
        Err(SplineError::OutOfDomain { .. })
    ));
    // First step 0 is the plain fitter.
    let plain = ChunkFitter::new(basis.clone(), 32).unwrap();
    let offset = ChunkFitter::with_first_step(basis, 0, 32).unwrap();
    assert_eq!(plain.pseudo_inverse(), offset.pseudo_inverse());
}
