//! Round-trip latency of `Predict` over loopback gRPC against an in-process server: what one robot
//! sees, alone and with others, with and without a batching window.
//!
//! `cargo bench -p abp-server --bench grpc_roundtrip` prints a Markdown table. Environment:
//! - `ABP_BENCH_MODEL`: package directory (default: the repository's `models/oracle`);
//! - `ABP_BENCH_ROBOTS`: comma-separated numbers of concurrent robots (default `1,16`);
//! - `ABP_BENCH_WAITS_MS`: comma-separated `--max-wait-ms` values (default `0,2`);
//! - `ABP_BENCH_SECONDS`: measuring time per configuration (default 2).
//!
//! Each robot sends its next request when the previous answer arrives (one in flight per robot,
//! as the client's policy link does).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark that cannot run should stop loudly

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use abp_proto::v1;
use abp_proto::v1::policy_service_client::PolicyServiceClient;
use abp_server::app;
use abp_server::config::{ServerConfig, Settings};
use rand::{Rng, SeedableRng};

/// Untimed requests per robot before measuring.
const WARMUP_REQUESTS: usize = 20;

fn env_list<T: std::str::FromStr>(name: &str, default: &str) -> Vec<T> {
    std::env::var(name)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

fn request(rng: &mut impl Rng, spec: &v1::PolicySpec, id: u64) -> v1::PredictRequest {
    let o = spec.observation.clone().unwrap_or_default();
    v1::PredictRequest {
        request_id: id,
        state: (0..o.state_history * o.state_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        images: vec![],
        extras: o
            .extras
            .iter()
            .map(|e| v1::NamedTensor {
                name: e.name.clone(),
                shape: e.shape.clone(),
                data: (0..e.shape.iter().product::<u32>())
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect(),
            })
            .collect(),
        seed: Some(id),
        steps: None,
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

async fn measure(
    model: &Path,
    robots: usize,
    max_wait_ms: f64,
    budget: Duration,
) -> (Vec<f64>, f64, f64) {
    let settings = Settings {
        model: Some(model.to_path_buf()),
        max_wait_ms,
        max_batch: 64,
        plaintext: true,
        ..Settings::default()
    };
    let config = ServerConfig::from_settings(settings).expect("config");
    let prepared = tokio::task::spawn_blocking(move || app::prepare(config))
        .await
        .unwrap()
        .expect("server");
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let metrics = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = grpc.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app::serve_on(prepared, grpc, metrics, async {
        let _ = stopped.await;
    }));
    let mut client = loop {
        match PolicyServiceClient::connect(format!("http://{addr}")).await {
            Ok(c) => break c,
            Err(_) => tokio::time::sleep(Duration::from_millis(10)).await,
        }
    };
    let spec = client
        .get_policy_spec(v1::GetPolicySpecRequest {})
        .await
        .unwrap()
        .into_inner();
    let started = Instant::now();
    let mut tasks = Vec::new();
    for robot in 0..robots {
        let mut client = PolicyServiceClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
        let spec = spec.clone();
        tasks.push(tokio::spawn(async move {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(robot as u64);
            let (mut latencies_ms, mut batch_sum) = (Vec::new(), 0u64);
            for i in 0.. {
                let req = request(&mut rng, &spec, i);
                let t0 = Instant::now();
                let resp = client.predict(req).await.expect("predict").into_inner();
                if i >= WARMUP_REQUESTS as u64 {
                    latencies_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    batch_sum += u64::from(resp.timings.map_or(0, |t| t.batch_size));
                }
                if started.elapsed() > budget && latencies_ms.len() >= WARMUP_REQUESTS {
                    break;
                }
            }
            (latencies_ms, batch_sum)
        }));
    }
    let (mut all, mut batch_sum) = (Vec::new(), 0u64);
    for t in tasks {
        let (l, b) = t.await.unwrap();
        all.extend(l);
        batch_sum += b;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let _ = stop.send(());
    let _ = server.await;
    all.sort_by(f64::total_cmp);
    let mean_batch = batch_sum as f64 / all.len() as f64;
    (all.clone(), all.len() as f64 / elapsed, mean_batch)
}

fn main() {
    let model = std::env::var_os("ABP_BENCH_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/oracle"));
    let robots: Vec<usize> = env_list("ABP_BENCH_ROBOTS", "1,16");
    let waits: Vec<f64> = env_list("ABP_BENCH_WAITS_MS", "0,2");
    let budget = Duration::from_secs_f64(
        env_list::<f64>("ABP_BENCH_SECONDS", "2")
            .first()
            .copied()
            .unwrap_or(2.0),
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let mut rows = Vec::new();
    for &r in &robots {
        for &w in &waits {
            let (lat, rate, mean_batch) = rt.block_on(measure(&model, r, w, budget));
            rows.push(format!(
                "| {r} | {w} | {} | {:.3} | {:.3} | {:.3} | {rate:.0} | {mean_batch:.2} |",
                lat.len(),
                percentile(&lat, 0.5),
                percentile(&lat, 0.9),
                percentile(&lat, 0.99)
            ));
        }
    }
    // The table comes last, after the servers' own start and stop lines.
    println!();
    println!(
        "Predict round trip over loopback gRPC, model {}",
        model.display()
    );
    println!();
    println!(
        "| robots | max wait ms | requests | median ms | p90 ms | p99 ms | requests/s | mean batch |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|");
    for row in rows {
        println!("{row}");
    }
}
