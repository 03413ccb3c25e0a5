//! What I/O binding costs the engine's hot path in allocations on this thread (`abp-alloc-count`'s
//! counting allocator; ONNX Runtime's own threads and its arena are not seen): one chunk of the oracle
//! per layout, bound against unbound, after a warm-up chunk of the same batch size. The bound path
//! binds owned copies of its host inputs (`engine::binding::bind_host`), so it allocates more; the
//! counts are pinned exactly, so any growth shows.

// Test code: unexpected errors should fail the test loudly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use abp_alloc_count::allocations_in;
use abp_server::engine::{BatchExecutor, PolicyRunner};
use abp_server::package::ModelPackage;
use abp_server::package::layouts::LayoutChoice;
use abp_server::runtime::{Device, OrtRuntime, SessionOptions};
use abp_server::validate::ValidRequest;

#[global_allocator]
static ALLOCATOR: abp_alloc_count::Counting = abp_alloc_count::Counting;

fn request(id: u64) -> ValidRequest {
    ValidRequest {
        request_id: id,
        state: (0..56).map(|i| (i as f32 * 0.07).sin()).collect(),
        images: vec![],
        extras: vec![(0..7).map(|i| (i as f32 * 0.3).cos()).collect()],
        seed: Some(id),
        steps: 10,
    }
}

/// Allocations of one 10-step chunk of 4 requests on `layout`, after one warm-up chunk.
fn allocations_per_chunk(layout: LayoutChoice, io_binding: bool) -> u64 {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/oracle-fast");
    let pkg = ModelPackage::load(&dir, None).unwrap();
    let opts = SessionOptions {
        device: Device::Cpu,
        tensorrt: false,
        device_id: 0,
        intra_threads: 1,
        layout,
        io_binding,
        cuda_graph: false,
        noise_scale: 1.0,
    };
    let runtime = OrtRuntime::init(None).expect("ONNX Runtime: run `make ort`");
    let mut runner = PolicyRunner::new(&runtime, &pkg, &opts, 4, Default::default()).unwrap();
    let batch: Vec<_> = (0..4).map(request).collect();
    let mut out = Vec::with_capacity(4 * 56);
    runner.execute(&batch, 10, &mut out).unwrap();
    allocations_in(|| {
        runner.execute(&batch, 10, &mut out).unwrap();
    })
}

#[test]
fn binding_adds_exactly_the_measured_allocations_per_chunk() {
    // Measured with ort 2.0.0-rc.15 and ONNX Runtime 1.31.1 (both pinned), 4 requests, K = 10, and
    // the same on every run. Bound, each host tensor rebound at a step costs 8 allocations (its
    // owned copy, shape, value and name): per-step and hoisted rebind two a step (x and t, x and the
    // schedule's row) where the unbound run's input list costs less, +16 a step; unrolled binds z
    // and the condition once, +26 a chunk.
    for (layout, want_plain, want_bound) in [
        (LayoutChoice::PerStep, 116, 276),
        (LayoutChoice::Hoisted, 130, 290),
        (LayoutChoice::Unrolled, 24, 50),
    ] {
        let plain = allocations_per_chunk(layout, false);
        let bound = allocations_per_chunk(layout, true);
        assert_eq!(
            (plain, bound),
            (want_plain, want_bound),
            "{layout}: allocations per chunk (unbound, bound)"
        );
    }
}
