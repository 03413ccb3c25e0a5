//! The hot-path calls that promise to allocate nothing really allocate nothing: `Spline::eval_into`,
//! `Spline::derivative_into`, `ChunkFitter::fit_into` and `CcrSolver::refit_into` (after warm-up).
//! `abp-alloc-count`'s counting global allocator records the allocations made on this thread.

// Test code: unexpected errors should fail the test loudly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use abp_alloc_count::allocations_in;
use abp_spline::{BSplineBasis, CcrConfig, CcrSolver, ChunkFitter};
use nalgebra::DMatrix;

#[global_allocator]
static ALLOCATOR: abp_alloc_count::Counting = abp_alloc_count::Counting;

#[test]
fn hot_paths_do_not_allocate() {
    let basis = BSplineBasis::for_chunk(3, 8, 40).unwrap();
    let fitter = ChunkFitter::new(basis.clone(), 40).unwrap();
    let chunk = DMatrix::from_fn(40, 7, |k, d| (0.1 * k as f64 + d as f64).sin());
    let spline = fitter.fit_spline(&chunk).unwrap();
    let mut point = [0.0; 7];
    let mut control_points = DMatrix::zeros(8, 7);
    let us: Vec<f64> = (0..20).map(|m| 0.53 * m as f64).collect();
    let history = DMatrix::from_fn(20, 7, |m, d| 0.01 * m as f64 + d as f64);
    let dims = [0, 1, 2, 3, 4, 5];
    let config = CcrConfig::default();
    let mut solver = CcrSolver::with_capacity(20, 8);
    let mut refitted = DMatrix::zeros(8, 7);
    let histories: Vec<DMatrix<f64>> = [8, 20, 12]
        .iter()
        .map(|&m| history.rows(0, m).into_owned())
        .collect();

    // Sanity check of the counter itself: one allocation and its free.
    assert_eq!(
        allocations_in(|| drop(std::hint::black_box(vec![1u8; 16]))),
        2
    );
    let count = allocations_in(|| {
        for k in 0..100 {
            let u = 0.39 * k as f64;
            spline.eval_into(u, &mut point).unwrap();
            spline.derivative_into(u, 1, &mut point).unwrap();
            spline.derivative_into(u, 2, &mut point).unwrap();
        }
        fitter.fit_into(&chunk, &mut control_points).unwrap();
        for executed in &histories {
            solver
                .refit_into(
                    &basis,
                    spline.control_points(),
                    &us[..executed.nrows()],
                    executed,
                    &dims,
                    &config,
                    &mut refitted,
                )
                .unwrap();
        }
    });
    assert_eq!(count, 0, "hot paths allocated {count} times");
}
