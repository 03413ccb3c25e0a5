//! The runner on raw-chunk packages: models/raw-chunk-oracle (a chunk that is a closed form of the
//! observation) against independent answers (a cubic's exact B-spline coefficients by blossoming,
//! scipy's `make_lsq_spline` in server/tests/fixtures/raw_chunk/golden.json), and the hostile chunk
//! graphs of that fixture directory, each refused with one line.

use std::path::{Path, PathBuf};

use super::*;
use crate::package::raw_chunk::CHUNK_FILE;
use crate::runtime::tests::{cpu_options, runtime};
use abp_proto::domain::SplineSpec;

const N: usize = 8;
const D: usize = 2;
/// Spline positions of the oracle's chunk: u = 1..=30 on the domain [0, 31].
const FIRST_U: usize = 1;
const CHUNK: usize = 30;
const DOMAIN_END: f64 = 31.0;

fn package_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/raw-chunk-oracle")
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/raw_chunk")
}

fn runner(dir: &Path, max_batch: usize) -> Result<PolicyRunner, RunnerError> {
    let pkg = ModelPackage::load(dir, None).map_err(RunnerError::Package)?;
    PolicyRunner::new(
        &runtime(),
        &pkg,
        &cpu_options(),
        max_batch,
        Default::default(),
    )
}

fn request(id: u64, state: &[f64], coef: &[f64], wave: &[f64], gain: f32) -> ValidRequest {
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    ValidRequest {
        request_id: id,
        state: f(state),
        images: vec![],
        extras: vec![f(coef), f(wave), vec![gain]],
        seed: Some(id),
        steps: 1,
    }
}

/// The blossom of the cubic `sum_k a[k] x^k` at (x1, x2, x3) (Marsden's identity: control point i
/// of a polynomial of degree <= 3 on knots t is the blossom at t[i+1], t[i+2], t[i+3]).
fn blossom(a: [f64; 4], [x1, x2, x3]: [f64; 3]) -> f64 {
    a[0] + a[1] * (x1 + x2 + x3) / 3.0
        + a[2] * (x1 * x2 + x1 * x3 + x2 * x3) / 3.0
        + a[3] * x1 * x2 * x3
}

struct Golden {
    state: Vec<f64>,
    coef: Vec<f64>,
    wave: Vec<f64>,
    control_points: Vec<f64>,
    rms: f64,
    max_abs: f64,
}

fn golden() -> Vec<Golden> {
    let text = std::fs::read_to_string(fixtures().join("golden.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let nums = |c: &serde_json::Value, k: &str| -> Vec<f64> {
        c[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    // The fixture's knots are the spec's: scipy fitted onto the same spline.
    assert_eq!(
        nums(&v, "knots"),
        SplineSpec::clamped_uniform_knots(3, N, 32)
    );
    v["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| Golden {
            state: nums(c, "state"),
            coef: nums(c, "coef"),
            wave: nums(c, "wave"),
            control_points: nums(c, "control_points"),
            rms: c["residual_rms"].as_f64().unwrap(),
            max_abs: c["residual_max"].as_f64().unwrap(),
        })
        .collect()
}

#[test]
fn a_cubic_chunk_is_served_as_its_exact_control_points_with_zero_residual() {
    let mut runner = runner(&package_dir(), 4).unwrap();
    assert_eq!(
        runner.layout(),
        "raw chunk (30 steps from u = 1, fitted; probe fit residual RMS 0.00e0, largest 0.00e0)"
    );
    let cases: Vec<Golden> = golden()
        .into_iter()
        .filter(|g| g.wave == [0.0; 2])
        .collect();
    assert_eq!(cases.len(), 3);
    let batch: Vec<ValidRequest> = cases
        .iter()
        .enumerate()
        .map(|(i, g)| request(i as u64, &g.state, &g.coef, &g.wave, 0.0))
        .collect();
    let mut out = Vec::new();
    runner.execute(&batch, 1, &mut out).unwrap();
    assert_eq!(out.len(), 3 * N * D);
    let knots = SplineSpec::clamped_uniform_knots(3, N, 32);
    let mut worst: f64 = 0.0;
    for (b, g) in cases.iter().enumerate() {
        for d in 0..D {
            // a(u) = s + sum_k coef[k] (u / 31)^k: a cubic in u with coefficients coef[k] / 31^k.
            let mut a = [0.0; 4];
            for (k, ak) in a.iter_mut().enumerate() {
                *ak = g.coef[k * D + d] / DOMAIN_END.powi(k as i32);
            }
            a[0] += g.state[d];
            for i in 0..N {
                let want = blossom(a, [knots[i + 1], knots[i + 2], knots[i + 3]]);
                let got = f64::from(out[(b * N + i) * D + d]);
                // Float32 graph and output: a few ulps of values of order 1.
                assert!(
                    (got - want).abs() < 2e-6,
                    "case {b} point {i} dim {d}: {got} vs {want}"
                );
                // scipy's fit of the same chunk agrees.
                assert!((got - g.control_points[i * D + d]).abs() < 2e-6);
                worst = worst.max((got - want).abs());
            }
        }
    }
    let residuals = runner.fit_residuals();
    assert_eq!(residuals.len(), 3);
    for r in residuals {
        // The graph computes in float32: the chunk is the cubic to ~1e-7, the spline represents the
        // cubic exactly.
        assert!(r.rms < 5e-7 && r.max_abs < 1e-6, "{r:?}");
    }
    eprintln!("cubic: worst |served - blossom| {worst:.2e}, residuals {residuals:?}");
}

#[test]
fn a_non_polynomial_chunk_is_served_as_scipys_least_squares_fit_and_residual() {
    let mut runner = runner(&package_dir(), 8).unwrap();
    let cases: Vec<Golden> = golden()
        .into_iter()
        .filter(|g| g.wave != [0.0; 2])
        .collect();
    assert_eq!(cases.len(), 3);
    let batch: Vec<ValidRequest> = cases
        .iter()
        .enumerate()
        .map(|(i, g)| request(10 + i as u64, &g.state, &g.coef, &g.wave, 0.0))
        .collect();
    let mut out = Vec::new();
    runner.execute(&batch, 1, &mut out).unwrap();
    let residuals = runner.fit_residuals().to_vec();
    for (b, g) in cases.iter().enumerate() {
        let served = &out[b * N * D..(b + 1) * N * D];
        let worst = served
            .iter()
            .zip(&g.control_points)
            .map(|(&s, &w)| (f64::from(s) - w).abs())
            .fold(0.0, f64::max);
        assert!(
            worst < 2e-6,
            "case {b}: control points off scipy's by {worst:.2e}"
        );
        let r = residuals[b];
        // The residual is what scipy's spline leaves (1e-2 here), to float32 round-off of the chunk.
        assert!(
            g.rms > 5e-3,
            "the case must not be representable: {}",
            g.rms
        );
        assert!(
            (r.rms - g.rms).abs() < 1e-6,
            "case {b}: RMS {} vs scipy {}",
            r.rms,
            g.rms
        );
        assert!(
            (r.max_abs - g.max_abs).abs() < 1e-6,
            "case {b}: max {} vs scipy {}",
            r.max_abs,
            g.max_abs
        );
        eprintln!(
            "wave case {b}: |points - scipy| {worst:.2e}; RMS {:.6e} (scipy {:.6e}), max {:.6e} (scipy {:.6e})",
            r.rms, g.rms, r.max_abs, g.max_abs
        );
    }
}

#[test]
fn the_noise_input_is_seeded_per_request_and_reaches_the_chunk() {
    // noise_gain 1: the chunk is the cubic plus the request's seeded standard normal noise.
    let runner = runner(&package_dir(), 2).unwrap();
    check_noisy_chunks(runner, 1.0);
}

#[test]
fn the_servers_noise_scale_multiplies_every_requests_noise() {
    // The chunk is the cubic plus the scaled noise; at scale 0 it is the cubic, whatever the seed.
    for scale in [0.25f32, 0.0] {
        let pkg = ModelPackage::load(&package_dir(), None).unwrap();
        let opts = SessionOptions {
            noise_scale: scale,
            ..cpu_options()
        };
        let runner = PolicyRunner::new(&runtime(), &pkg, &opts, 2, Default::default()).unwrap();
        check_noisy_chunks(runner, scale);
    }
}

/// Serves two requests (seeds 7 and 8, noise gain 1) and checks each against the fit of the cubic
/// plus `scale` times its seeded noise, computed here from the documented generator.
fn check_noisy_chunks(mut runner: PolicyRunner, scale: f32) {
    let state = [0.25, -0.5];
    let coef = [0.1, -0.2, 0.3, 0.0, -0.1, 0.2, 0.05, -0.05];
    let batch = [
        request(7, &state, &coef, &[0.0; 2], 1.0),
        request(8, &state, &coef, &[0.0; 2], 1.0),
    ];
    let mut out = Vec::new();
    runner.execute(&batch, 1, &mut out).unwrap();
    let basis = abp_spline::BSplineBasis::for_chunk(3, N, 32).unwrap();
    let fitter = abp_spline::ChunkFitter::with_first_step(basis, FIRST_U, CHUNK).unwrap();
    for (b, seed) in [7u64, 8].into_iter().enumerate() {
        let mut noise = vec![0.0f32; CHUNK * D];
        fill_noise(seed, &mut noise);
        let chunk: Vec<f64> = (0..CHUNK)
            .flat_map(|j| {
                let x = (FIRST_U + j) as f64 / DOMAIN_END;
                let noise = &noise;
                (0..D).map(move |d| {
                    state[d]
                        + (0..4)
                            .map(|k| coef[k * D + d] * x.powi(k as i32))
                            .sum::<f64>()
                        + f64::from(noise[j * D + d] * scale)
                })
            })
            .collect();
        let mut want = vec![0.0; N * D];
        fitter.fit_row_major_into(&chunk, D, &mut want).unwrap();
        for (got, want) in out[b * N * D..(b + 1) * N * D].iter().zip(&want) {
            assert!(
                (f64::from(*got) - want).abs() < 5e-6,
                "seed {seed}: {got} vs {want}"
            );
        }
        // Noise is not a cubic: the residual is of the noise's order (none without noise).
        let rms = runner.fit_residuals()[b].rms;
        if scale == 0.0 {
            assert!(rms < 5e-7, "{:?}", runner.fit_residuals());
        } else {
            assert!(rms > 0.3 * f64::from(scale), "{:?}", runner.fit_residuals());
        }
    }
}

/// A copy of the oracle package with `chunk.onnx` replaced by the fixture graph `graph`.
fn with_graph(graph: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["policy.json", CHUNK_FILE] {
        std::fs::copy(package_dir().join(f), dir.path().join(f)).unwrap();
    }
    std::fs::copy(fixtures().join(graph), dir.path().join(CHUNK_FILE)).unwrap();
    dir
}

#[test]
fn hostile_chunk_graphs_are_refused_at_load_with_one_line() {
    for (graph, want) in [
        (
            "nan.onnx",
            "chunk.onnx fails the package check: the chunk graph returned a non-finite action on the probe observation",
        ),
        // Declared with free axes, but ONNX Runtime infers the 29 rows from the graph's constant.
        (
            "short.onnx",
            "chunk.onnx does not match policy.json: output `actions` has shape [-1, 29, 2], expected [batch, 30, 2]",
        ),
        (
            "wide.onnx",
            "chunk.onnx does not match policy.json: output `actions` has shape [-1, 30, 3], expected [batch, 30, 2]",
        ),
        (
            "zigzag.onnx",
            "chunk.onnx fails the package check: the fit residual on the probe observation, RMS",
        ),
        // The oracle's encoder is no chunk graph: it lacks the extras and returns no `actions`.
        (
            "../../../../models/oracle/encoder.onnx",
            "chunk.onnx does not match policy.json: input `state` has shape [-1, 8, 7], expected [batch, 1, 2]",
        ),
    ] {
        let dir = with_graph(graph);
        let err = runner(dir.path(), 1).err().unwrap();
        let msg = err.to_string();
        assert!(msg.contains(want), "{graph}: {msg}");
        assert!(!msg.contains('\n'), "{graph}: {msg}");
        eprintln!("{graph}: {msg}");
    }
}

#[test]
fn a_chunk_that_is_nan_for_one_request_fails_that_request_alone() {
    // sqrt(coef[0]) on every row: finite on the probe (coef 0), NaN for a negative coefficient.
    let dir = with_graph("sqrt.onnx");
    let mut runner = runner(dir.path(), 2).unwrap();
    let coef_ok = [0.25, 0.16, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let coef_bad = [-0.25, 0.16, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let batch = [
        request(1, &[0.0; 2], &coef_ok, &[0.0; 2], 0.0),
        request(2, &[0.0; 2], &coef_bad, &[0.0; 2], 0.0),
    ];
    let mut out = Vec::new();
    runner.execute(&batch, 1, &mut out).unwrap();
    let pkg = ModelPackage::load(dir.path(), None).unwrap();
    let check = pkg.output_ranges(0.0);
    // The constant chunk (0.5, 0.4) normalized is (2, 1.6) in action units: its points are constant.
    for (i, &v) in out[..N * D].iter().enumerate() {
        let want = if i % 2 == 0 { 2.0 } else { 1.6 };
        assert!((v - want).abs() < 1e-6, "{i}: {v}");
    }
    check.check(&out[..N * D]).unwrap();
    let err = check.check(&out[N * D..]).unwrap_err();
    assert!(
        err.to_string()
            .contains("the model produced a non-finite control point NaN (point 0, dimension 0)"),
        "{err}"
    );
    let r = runner.fit_residuals();
    assert!(r[0].is_finite() && !r[1].is_finite(), "{r:?}");
}

/// The value of the series `name` (no labels) in a scrape.
fn series(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse::<f64>().ok())
        .unwrap_or_else(|| panic!("{name} missing from\n{text}"))
}

#[test]
fn the_batcher_exports_each_requests_fit_residual_as_a_metric() {
    use crate::batcher::{Batcher, BatcherConfig, OutputShape};
    use crate::metrics::Metrics;
    let pkg = ModelPackage::load(&package_dir(), None).unwrap();
    let metrics = std::sync::Arc::new(Metrics::new());
    let batcher = Batcher::start(
        vec![runner(&package_dir(), 4).unwrap()],
        BatcherConfig {
            max_batch: 4,
            max_wait: std::time::Duration::ZERO,
            queue_capacity: 16,
        },
        OutputShape {
            num_points: N,
            action_dim: D,
            model_version: pkg.spec.model_version.clone(),
            ranges: pkg.output_ranges(0.0),
        },
        metrics.clone(),
    )
    .unwrap();
    let cases: Vec<Golden> = golden()
        .into_iter()
        .filter(|g| g.wave != [0.0; 2])
        .collect();
    for (i, g) in cases.iter().enumerate() {
        let rx = batcher
            .submit(request(i as u64, &g.state, &g.coef, &g.wave, 0.0))
            .unwrap();
        let chunk = rx.blocking_recv().unwrap().unwrap();
        assert_eq!(chunk.control_points.data.len(), N * D);
    }
    batcher.shutdown();
    let text = metrics.encode(abp_metrics_http::Format::OpenMetrics);
    assert_eq!(series(&text, "abp_fit_residual_rms_count"), 3.0);
    assert_eq!(series(&text, "abp_fit_residual_max_count"), 3.0);
    let (rms, max): (f64, f64) = cases
        .iter()
        .map(|g| (g.rms, g.max_abs))
        .fold((0.0, 0.0), |(a, b), (r, m)| (a + r, b + m));
    assert!(
        (series(&text, "abp_fit_residual_rms_sum") - rms).abs() < 3e-6,
        "{text}"
    );
    assert!(
        (series(&text, "abp_fit_residual_max_sum") - max).abs() < 3e-6,
        "{text}"
    );
    // Every residual is between 1e-3 and 1e-1 action units.
    assert_eq!(
        series(&text, "abp_fit_residual_rms_bucket{le=\"0.001\"}"),
        0.0,
        "{text}"
    );
    assert_eq!(
        series(&text, "abp_fit_residual_rms_bucket{le=\"0.1\"}"),
        3.0
    );
}
