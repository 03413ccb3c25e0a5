//! The fit step of a raw-chunk package allocates nothing per request: `ChunkFit::fit` (denormalize,
//! the least-squares product through the pseudo-inverse precomputed at load, the residual) on the
//! buffers sized once. `abp-alloc-count`'s counting global allocator records the allocations made on
//! this thread.

// Test code: unexpected errors should fail the test loudly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use abp_alloc_count::allocations_in;
use abp_server::engine::chunk_fit::ChunkFit;
use abp_server::package::ModelPackage;

#[global_allocator]
static ALLOCATOR: abp_alloc_count::Counting = abp_alloc_count::Counting;

#[test]
fn fitting_a_chunk_allocates_nothing() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/raw-chunk-oracle");
    let pkg = ModelPackage::load(&dir, None).unwrap();
    let raw = pkg.raw_chunk.as_ref().unwrap();
    let mut fit = ChunkFit::new(raw, pkg.spec.action_dim());
    let chunk: Vec<f32> = (0..fit.chunk_len())
        .map(|i| (0.1 * i as f32).sin() * 0.5)
        .collect();
    let mut out = vec![0.0f32; fit.points_len()];
    let mut residual = None;
    let count = allocations_in(|| {
        for _ in 0..10 {
            residual = Some(fit.fit(&chunk, &pkg.action_norm, &mut out));
        }
    });
    assert_eq!(count, 0, "ChunkFit::fit allocated {count} times in 10 fits");
    // It did fit: a sine is no cubic spline, but it is close to one.
    let r = residual.unwrap();
    assert!(r.rms > 0.0 && r.rms < 0.5, "{r:?}");
    assert!(out.iter().all(|v| v.is_finite()));
}
