//! Server-side latency of one batch (normalize, encoder once, K velocity runs, denormalize) per
//! batch size, for any model package: the cost of batching B robots against serving one.
//!
//! `cargo bench -p abp-server --bench batch_latency` prints a Markdown table. Environment:
//! - `ABP_BENCH_MODEL`: package directory (default: the repository's `models/oracle`);
//! - `ABP_BENCH_BATCHES`: comma-separated batch sizes (default `1,4,16,64`);
//! - `ABP_BENCH_STEPS`: denoising steps K (default: the package's);
//! - `ABP_BENCH_SECONDS`: measuring time per batch size (default 3);
//! - `ABP_BENCH_THREADS`: ONNX Runtime intra-op threads (default: all cores);
//! - `ABP_BENCH_LAYOUT`: `auto` (default), `per-step`, `hoisted` or `unrolled` (`abp-server --layout`);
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
    let cores = std::thread::available_parallelism().map_or(1, usize::from);
    let threads = env_or("ABP_BENCH_THREADS", cores);

    let runtime = OrtRuntime::init(None).expect("ONNX Runtime (run `make ort`)");
    let pkg = ModelPackage::load(&model, None).expect("model package");
    let steps = env_or("ABP_BENCH_STEPS", pkg.spec.default_steps);
    let layout = match std::env::var("ABP_BENCH_LAYOUT") {
        Ok(v) => <LayoutChoice as clap::ValueEnum>::from_str(&v, true)
            .unwrap_or_else(|e| panic!("ABP_BENCH_LAYOUT={v}: {e}")),
        Err(_) => LayoutChoice::default(),
    };
    let opts = SessionOptions {
        device: Device::Cpu,
        tensorrt: false,
        device_id: 0,
        intra_threads: threads,
        layout,
    };
    let max_batch = batches.iter().copied().max().unwrap_or(1);
    let mut runner = PolicyRunner::new(
        &runtime,
        &pkg,
        &opts,
        max_batch,
        Arc::new(SeedSource::from_entropy()),
    )
    .expect("sessions");

    println!(
        "model `{}` {} from {}: K = {steps} steps, CPU, {threads} intra-op threads, {:.1} s per batch size",
        pkg.spec.model_name,
        pkg.spec.model_version,
        model.display(),
        budget.as_secs_f64()
    );
    println!();
    println!(
        "| batch | runs | median ms | p90 ms | mean encode ms | mean denoise ms | per request ms | requests/s | x batch-1 time |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut out = Vec::new();
    let mut base_ms = None;
    for &b in &batches {
        let batch: Vec<ValidRequest> = (0..b as u64)
            .map(|i| request(&mut rng, &pkg, i, steps))
            .collect();
        for _ in 0..WARMUP_RUNS {
            runner.execute(&batch, steps, &mut out).expect("batch");
        }
        let (mut total_ms, mut encode_ms, mut denoise_ms) = (Vec::new(), 0.0, 0.0);
        let started = Instant::now();
        while total_ms.len() < MAX_RUNS && (total_ms.len() < MIN_RUNS || started.elapsed() < budget)
        {
            let t0 = Instant::now();
            let t = runner.execute(&batch, steps, &mut out).expect("batch");
            total_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            encode_ms += t.encode_ms;
            denoise_ms += t.denoise_ms;
        }
        let runs = total_ms.len();
        total_ms.sort_by(f64::total_cmp);
        let median = percentile(&total_ms, 0.5);
        let base = *base_ms.get_or_insert(median);
        println!(
            "| {b} | {runs} | {median:.3} | {:.3} | {:.3} | {:.3} | {:.4} | {:.1} | {:.2} |",
            percentile(&total_ms, 0.9),
            encode_ms / runs as f64,
            denoise_ms / runs as f64,
            median / b as f64,
            b as f64 / (median / 1e3),
            median / base
        );
    }
}
