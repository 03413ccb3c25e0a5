//! Tests of I/O binding on the CPU provider: the bound path gives the unbound path's control points
//! bit for bit, per layout, and hands the conditions over once per chunk (counted through
//! [`PolicyRunner::bind_counts`], not timed).

use super::*;
use crate::package::layouts::LayoutChoice;
use crate::runtime::tests::{cpu_options, runtime};
use rand::{Rng, SeedableRng};

fn turntable_vision_dir() -> std::path::PathBuf {
    crate::package::tests::oracle_dir().join("../turntable-vision")
}

/// A request with random state, images and extras of `pkg`'s sizes, seeded by `id`.
fn request(rng: &mut impl Rng, pkg: &ModelPackage, id: u64, steps: u32) -> ValidRequest {
    let o = &pkg.spec.observation;
    let image_len: usize = o
        .cameras
        .iter()
        .map(|c| 3 * c.width as usize * c.height as usize)
        .sum();
    ValidRequest {
        request_id: id,
        state: (0..o.state_history * o.state_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        images: (0..image_len).map(|_| rng.random_range(0.0..1.0)).collect(),
        extras: o
            .extras
            .iter()
            .map(|e| {
                (0..e.num_values())
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect()
            })
            .collect(),
        seed: Some(1000 + id),
        steps,
    }
}

fn runner(pkg: &ModelPackage, layout: LayoutChoice, io_binding: bool) -> PolicyRunner {
    let opts = SessionOptions {
        layout,
        io_binding,
        ..cpu_options()
    };
    PolicyRunner::new(&runtime(), pkg, &opts, 4, Default::default()).unwrap()
}

/// Chunks of (batch size, steps), batch sizes changing so a stale binding of the last chunk's
/// conditions would show; 5 steps runs the unrolled choice's stepping layout.
const CHUNKS: [(u64, u32); 4] = [(1, 10), (3, 10), (2, 5), (3, 10)];

#[test]
fn bound_runs_give_the_unbound_control_points_bit_for_bit_per_layout() {
    let pkg = ModelPackage::load(&turntable_vision_dir(), None).unwrap();
    for (layout, fixed) in [
        (LayoutChoice::PerStep, false),
        (LayoutChoice::Hoisted, false),
        (LayoutChoice::Unrolled, false),
        (LayoutChoice::Unrolled, true),
    ] {
        let mut plain = runner(&pkg, layout, false);
        let mut bound = runner(&pkg, layout, true);
        assert!(!plain.io_binding() && bound.io_binding());
        if fixed {
            bound.use_fixed_buffers();
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut want, mut got) = (Vec::new(), Vec::new());
        for (b, steps) in CHUNKS {
            let batch: Vec<_> = (0..b).map(|i| request(&mut rng, &pkg, i, steps)).collect();
            plain.execute(&batch, steps, &mut want).unwrap();
            bound.execute(&batch, steps, &mut got).unwrap();
            assert_eq!(want.len(), b as usize * 8 * pkg.spec.action_dim());
            let want_bits: Vec<u32> = want.iter().map(|v| v.to_bits()).collect();
            let got_bits: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
            assert_eq!(
                got_bits, want_bits,
                "{layout} (fixed buffers {fixed}) b={b} K={steps}"
            );
            // Different seeds give different chunks: the comparison is not of constants.
            if b > 1 {
                assert_ne!(
                    want[..want.len() / b as usize],
                    want[want.len() / b as usize..][..want.len() / b as usize]
                );
            }
        }
    }
}

#[test]
fn conditions_go_in_once_per_chunk_when_bound_and_once_per_step_when_not() {
    // turntable-vision: the encoder returns `cond` and six cross-attention keys and values. The
    // per-step velocity and sample.onnx take all seven; the hoisted schedule takes `cond` (once per
    // chunk, K rows), the step the six others and 29 schedule outputs.
    let pkg = ModelPackage::load(&turntable_vision_dir(), None).unwrap();
    let (k, chunks) = (10u64, 3u64);
    let cases = [
        // (layout, bound conditions, unbound conditions, host tensors per step) per chunk.
        (LayoutChoice::PerStep, 7, 7 * k, 2),
        (LayoutChoice::Hoisted, 1 + 6, 1 + 6 * k, 1 + 29),
        (LayoutChoice::Unrolled, 7, 7, 0),
    ];
    for (layout, bound_per_chunk, plain_per_chunk, per_step) in cases {
        for (io_binding, per_chunk) in [(true, bound_per_chunk), (false, plain_per_chunk)] {
            let mut r = runner(&pkg, layout, io_binding);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
            let mut out = Vec::new();
            for c in 0..chunks {
                let batch: Vec<_> = (0..2).map(|i| request(&mut rng, &pkg, i, 10)).collect();
                r.execute(&batch, 10, &mut out).unwrap();
                assert_eq!(
                    r.bind_counts(),
                    binding::BindCounts {
                        conditions: (c + 1) * per_chunk,
                        samples: c + 1,
                        per_step: (c + 1) * k * per_step,
                    },
                    "{layout}, io_binding {io_binding}, after chunk {c}"
                );
            }
        }
    }
}

#[test]
fn cuda_graphs_are_refused_on_the_cpu_in_one_line() {
    let pkg = ModelPackage::load(&turntable_vision_dir(), None).unwrap();
    let opts = SessionOptions {
        layout: LayoutChoice::Unrolled,
        cuda_graph: true,
        ..cpu_options()
    };
    let err = PolicyRunner::new(&runtime(), &pkg, &opts, 1, Default::default())
        .err()
        .unwrap();
    assert_eq!(err.to_string(), crate::config::CUDA_GRAPH_CPU_MESSAGE);
    // A layout that never runs sample.onnx cannot use them, whatever the device.
    let opts = SessionOptions {
        layout: LayoutChoice::Hoisted,
        ..opts
    };
    let raw = ModelPackage::load(
        &crate::package::tests::oracle_dir().join("../raw-chunk-oracle"),
        None,
    )
    .unwrap();
    for (pkg, opts) in [(&pkg, &opts), (&raw, &opts)] {
        let err = PolicyRunner::new(&runtime(), pkg, opts, 1, Default::default())
            .err()
            .unwrap();
        assert!(
            err.to_string().ends_with(CUDA_GRAPH_LAYOUT_MESSAGE),
            "{err}"
        );
    }
}
