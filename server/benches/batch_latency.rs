//! Server-side latency of one batch (normalize, encoder once, K velocity runs, denormalize) per
//! batch size, for any model package: the cost of batching B robots against serving one.
//!
//! `cargo bench -p abp-server --bench batch_latency` prints a Markdown table. Environment:
//! - `ABP_BENCH_MODEL`: package directory (default: the repository's `models/oracle`);
//! - `ABP_BENCH_BATCHES`: comma-separated batch sizes (default `1,4,16,64`);
//! - `ABP_BENCH_STEPS`: denoising steps K (default: the package's);
//! - `ABP_BENCH_SECONDS`: measuring time per batch size (default 3);
//! - `ABP_BENCH_THREADS`: ONNX Runtime intra-op threads (default: all cores);
//! - `ABP_BENCH_LAYOUT`: comma-separated layouts, each `auto` (default), `per-step`, `hoisted` or
//!   `unrolled` (`abp-server --layout`), measured interleaved;
//! - `ABP_BENCH_MIN_RUNS`: fewest timed runs per batch size and layout (default 10);
//! - `ABP_BENCH_DEVICE`: `cpu` (default), `cuda` or `tensorrt` (`scripts/gpu-check.sh`);
//! - `ABP_BENCH_IO_BINDING`: `1` (default) binds the conditions once per chunk, `0` passes them at
//!   every step (`io_binding` in the server's config);
//! - `ABP_BENCH_CUDA_GRAPH`: `1` replays the unrolled graph as CUDA graphs (`--cuda-graph`; CUDA and
//!   the unrolled layout only);
//! - `ABP_BENCH_LABEL`: a prefix for the layout names (e.g. the package's precision);
//! - `ABP_BENCH_JSON`: also write the medians to this file (for `scripts/bench-sampling.sh`);
//! - `ORT_DYLIB_PATH`: the ONNX Runtime library (default: the repository cache).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark that cannot run should stop loudly

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use abp_server::engine::{BatchExecutor, PolicyRunner};
use abp_server::package::ModelPackage;
use abp_server::package::layouts::LayoutChoice;
use abp_server::runtime::{Device, OrtRuntime, SessionOptions};
use abp_server::sampler::SeedSource;
use abp_server::validate::ValidRequest;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Untimed runs before measuring each batch size.
const WARMUP_RUNS: usize = 5;
/// Fewest timed runs per batch size, whatever the time budget.
const MIN_RUNS: usize = 10;
/// Most timed runs per batch size.
const MAX_RUNS: usize = 100_000;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn request(rng: &mut ChaCha8Rng, pkg: &ModelPackage, id: u64, steps: u32) -> ValidRequest {
    let o = &pkg.spec.observation;
    let state = (0..o.state_history * o.state_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let image_len: usize = o
        .cameras
        .iter()
        .map(|c| 3 * c.width as usize * c.height as usize)
        .sum();
    let images = (0..image_len).map(|_| rng.random_range(0.0..1.0)).collect();
    let extras = o
        .extras
        .iter()
        .map(|e| {
            (0..e.num_values())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect()
        })
        .collect();
    ValidRequest {
        request_id: id,
        state,
        images,
        extras,
        seed: Some(id),
        steps,
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// One measured (layout, batch size).
struct Row {
    layout: String,
    batch: usize,
    runs: usize,
    median_ms: f64,
    p90_ms: f64,
    p99_ms: f64,
    encode_ms: f64,
    denoise_ms: f64,
}

fn measure(
    runner: &mut PolicyRunner,
    batch: &[ValidRequest],
    steps: u32,
    budget: Duration,
    min_runs: usize,
) -> (Vec<f64>, f64, f64) {
    let mut out = Vec::new();
    for _ in 0..WARMUP_RUNS {
        runner.execute(batch, steps, &mut out).expect("batch");
    }
    let (mut total_ms, mut encode_ms, mut denoise_ms) = (Vec::new(), 0.0, 0.0);
    let started = Instant::now();
    while total_ms.len() < MAX_RUNS && (total_ms.len() < min_runs || started.elapsed() < budget) {
        let t0 = Instant::now();
        let t = runner.execute(batch, steps, &mut out).expect("batch");
        total_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        encode_ms += t.encode_ms;
        denoise_ms += t.denoise_ms;
    }
    total_ms.sort_by(f64::total_cmp);
    let runs = total_ms.len() as f64;
    (total_ms, encode_ms / runs, denoise_ms / runs)
}

fn main() {
    let model = std::env::var_os("ABP_BENCH_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/oracle"));
    let batches: Vec<usize> = std::env::var("ABP_BENCH_BATCHES")
        .unwrap_or_else(|_| "1,4,16,64".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let budget = Duration::from_secs_f64(env_or("ABP_BENCH_SECONDS", 3.0));
    let min_runs = env_or("ABP_BENCH_MIN_RUNS", MIN_RUNS).max(1);
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = env_or("ABP_BENCH_THREADS", cores);

    let runtime = OrtRuntime::init(None).expect("ONNX Runtime (run `make ort`)");
    let pkg = ModelPackage::load(&model, None).expect("model package");
    let steps = env_or("ABP_BENCH_STEPS", pkg.spec.default_steps);
    let layouts: Vec<LayoutChoice> = std::env::var("ABP_BENCH_LAYOUT")
        .unwrap_or_else(|_| "auto".into())
        .split(',')
        .map(|v| {
            <LayoutChoice as clap::ValueEnum>::from_str(v.trim(), true)
                .unwrap_or_else(|e| panic!("ABP_BENCH_LAYOUT={v}: {e}"))
        })
        .collect();
    // cpu, cuda, or tensorrt (TensorRT ahead of CUDA); a provider that cannot register fails loudly.
    let device_name = std::env::var("ABP_BENCH_DEVICE").unwrap_or_else(|_| "cpu".into());
    let (device, tensorrt) = match device_name.as_str() {
        "cpu" => (Device::Cpu, false),
        "cuda" => (Device::Cuda, false),
        "tensorrt" => (Device::Cuda, true),
        other => panic!("ABP_BENCH_DEVICE={other}: expected cpu, cuda or tensorrt"),
    };
    let label =
        std::env::var("ABP_BENCH_LABEL").map_or_else(|_| String::new(), |l| format!("{l} "));
    let max_batch = batches.iter().copied().max().unwrap_or(1);
    // As the server's `io_binding` default: bound on CUDA, plain on the CPU.
    let io_binding = env_or("ABP_BENCH_IO_BINDING", u8::from(device == Device::Cuda)) != 0;
    let cuda_graph = env_or("ABP_BENCH_CUDA_GRAPH", 0u8) != 0;
    let mut runners: Vec<(String, PolicyRunner)> = layouts
        .iter()
        .map(|&layout| {
            let opts = SessionOptions {
                device,
                tensorrt,
                device_id: 0,
                intra_threads: threads,
                layout,
                io_binding,
                cuda_graph,
                noise_scale: 1.0,
            };
            let runner = PolicyRunner::new(
                &runtime,
                &pkg,
                &opts,
                max_batch,
                Arc::new(SeedSource::from_entropy()),
            )
            .expect("sessions");
            (format!("{label}{layout}"), runner)
        })
        .collect();

    println!(
        "model `{}` {} from {}: K = {steps} steps, {device_name}, {threads} intra-op threads, {:.1} s per batch size and layout",
        pkg.spec.model_name,
        pkg.spec.model_version,
        model.display(),
        budget.as_secs_f64()
    );
    println!();
    println!(
        "| layout | batch | runs | median ms | p90 ms | mean encode ms | mean denoise ms | per request ms | requests/s | x batch-1 time |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut rows = Vec::new();
    for &b in &batches {
        let batch: Vec<ValidRequest> = (0..b as u64)
            .map(|i| request(&mut rng, &pkg, i, steps))
            .collect();
        // Layouts interleaved per batch size, so a burst of load on the machine hits them alike.
        for (name, runner) in &mut runners {
            let (sorted, encode_ms, denoise_ms) = measure(runner, &batch, steps, budget, min_runs);
            rows.push(Row {
                layout: name.clone(),
                batch: b,
                runs: sorted.len(),
                median_ms: percentile(&sorted, 0.5),
                p90_ms: percentile(&sorted, 0.9),
                p99_ms: percentile(&sorted, 0.99),
                encode_ms,
                denoise_ms,
            });
        }
    }
    for row in &rows {
        let base = rows
            .iter()
            .find(|r| r.layout == row.layout)
            .map_or(row.median_ms, |r| r.median_ms);
        println!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.4} | {:.1} | {:.2} |",
            row.layout,
            row.batch,
            row.runs,
            row.median_ms,
            row.p90_ms,
            row.encode_ms,
            row.denoise_ms,
            row.median_ms / row.batch as f64,
            row.batch as f64 / (row.median_ms / 1e3),
            row.median_ms / base
        );
    }
    if let Some(path) = std::env::var_os("ABP_BENCH_JSON") {
        let json: Vec<serde_json::Value> = rows
            .iter()
            .map(|r| {
                serde_json::json!({
                    "layout": r.layout, "batch": r.batch, "runs": r.runs, "median_ms": r.median_ms,
                    "p90_ms": r.p90_ms, "p99_ms": r.p99_ms, "io_binding": io_binding,
                    "cuda_graph": cuda_graph, "threads": threads, "steps": steps, "device": device_name,
                    "model": model.display().to_string(),
                })
            })
            .collect();
        std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap())
            .expect("ABP_BENCH_JSON");
    }
}
