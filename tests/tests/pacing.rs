//! Server-advised pacing (issue 31, item 2), on loopback:
//! - a loaded real `abp-server` (the turntable policy, batches of at most 2, 40 steps) advises
//!   every stream an interval in [one control period, 300 ms]; mock robots that honour it skip
//!   opportunities and are still served at the paced demand with no starvation, at a shorter round
//!   trip than robots that ignore it (an old client), which are answered as before; `--pacing false` never advises; one robot alone is not
//!   advised;
//! - against a hostile fake server whose advice is absurd (0, 1 ms, `u32::MAX` ms, 100 s) and flaps
//!   from response to response, a paced robot never starves: its next request goes out before its
//!   plan runs out.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::sync::Arc;
use std::time::Duration;

use abp_client::link::transport::ServerPool;
use abp_client::spec::oracle_wire_spec;
use abp_loadtest::pacing::PacingSettings;
use abp_loadtest::report::LoadReport;
use abp_loadtest::{LoadConfig, run_load};
use abp_proto::v1;
use abp_tests::fake_policy::{FakeBehaviour, FakePolicyServer};
use abp_tests::{ServerProcess, metric_value, repo_root};

const RATE_HZ: f64 = 30.0;
/// The server's default longest advice, ms.
const MAX_ADVICE_MS: u32 = 300;
/// One control period at 30 Hz, ms (rounded down: the server rounds the advice).
const PERIOD_MS: u32 = 33;

fn config(robots: usize, duration: Duration, pacing: PacingSettings) -> LoadConfig {
    LoadConfig {
        rate_hz: RATE_HZ,
        pacing,
        startup_timeout: Duration::from_secs(20),
        warmup: Duration::from_secs(2),
        ..LoadConfig::new(robots, duration)
    }
}

/// A turntable server running batches of at most 2 with 40 denoising steps (4 times the default):
/// a dozen robots load its two workers.
async fn small_server(extra: &[&str]) -> ServerProcess {
    let mut args = vec!["--max-batch", "2", "--steps", "40"];
    args.extend_from_slice(extra);
    ServerProcess::start(&repo_root().join("models").join("turntable"), &args)
        .await
        .unwrap()
}

async fn load(server: &ServerProcess, config: &LoadConfig) -> LoadReport {
    let pool = Arc::new(ServerPool::plaintext(&server.url()).unwrap());
    let report = run_load(pool, config, &mut |_| {}, async {}).await.unwrap();
    println!("{}", report.table());
    report
}

/// Every request answered or abandoned, nothing refused or broken.
fn every_request_answered(r: &LoadReport) {
    assert_eq!(r.lost_requests, 0);
    assert!(r.errors_by_code.is_empty(), "{:?}", r.errors_by_code);
    assert_eq!((r.stream_breaks, r.reconnects), (0, 0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_loaded_server_advises_paced_robots_skip_and_old_clients_are_served_as_before() {
    let server = small_server(&[]).await;
    // Paced robots: advised, skipping, served at 3 chunks/s or more without starving.
    let paced = load(
        &server,
        &config(12, Duration::from_secs(3), PacingSettings::paced()),
    )
    .await;
    every_request_answered(&paced);
    assert!(
        (PERIOD_MS..=MAX_ADVICE_MS).contains(&paced.advised_interval_ms_max),
        "advised {} ms",
        paced.advised_interval_ms_max
    );
    assert!(paced.paced_requests > 0);
    assert!(paced.holds, "{:?}", paced.failed_because);
    assert_eq!(paced.starved_ticks, 0);
    let gauge = metric_value(
        &server.metrics_text().await.unwrap(),
        "abp_advised_interval_seconds",
    )
    .unwrap();
    assert!(
        gauge > 0.0 && gauge <= f64::from(MAX_ADVICE_MS) / 1e3,
        "{gauge}"
    );

    // Robots that ignore the field (an old client): advised all the same, never paced, answered.
    let unpaced = load(
        &server,
        &config(
            12,
            Duration::from_secs(2),
            PacingSettings {
                ignore_advice: true,
                demand_rate_hz: None,
            },
        ),
    )
    .await;
    every_request_answered(&unpaced);
    assert_eq!(unpaced.paced_requests, 0);
    assert!(unpaced.advised_interval_ms_max >= PERIOD_MS);
    // The workers are saturated either way (the same chunks per second), but unpaced the requests
    // queue: paced, the fleet degrades by rate, not by latency.
    assert!(
        paced.round_trip_ms.p50 < unpaced.round_trip_ms.p50,
        "round trip p50: paced {:.1} ms, unpaced {:.1} ms",
        paced.round_trip_ms.p50,
        unpaced.round_trip_ms.p50
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_server_and_a_server_with_pacing_off_advise_nothing() {
    // One robot alone: not loaded.
    let server = small_server(&[]).await;
    let alone = load(
        &server,
        &config(1, Duration::from_secs(2), PacingSettings::paced()),
    )
    .await;
    every_request_answered(&alone);
    assert_eq!(
        (alone.advised_interval_ms_max, alone.paced_requests),
        (0, 0)
    );
    drop(server);
    // Loaded, but pacing is off.
    let off = small_server(&["--pacing", "false"]).await;
    let loaded = load(
        &off,
        &config(12, Duration::from_secs(2), PacingSettings::paced()),
    )
    .await;
    every_request_answered(&loaded);
    assert_eq!(
        (loaded.advised_interval_ms_max, loaded.paced_requests),
        (0, 0)
    );
    let gauge = metric_value(
        &off.metrics_text().await.unwrap(),
        "abp_advised_interval_seconds",
    );
    assert_eq!(gauge, Some(0.0));
}

/// D, N and state history of the fake model (the oracle's, as [`oracle_wire_spec`] states them).
const D: usize = 7;
const N: usize = 8;
const STATE_HISTORY: usize = 8;

/// The oracle's spec (its shapes) over the Piper's joint range.
fn fake_spec() -> v1::PolicySpec {
    let p = abp_piper::profile();
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect();
    v1::PolicySpec {
        model_name: "pacing-hostile".into(),
        action_names: p.joint_names.clone(),
        action_min: f(&p.position_min),
        action_max: f(&p.position_max),
        max_request_bytes: 1 << 20,
        ..oracle_wire_spec()
    }
}

/// A fake server that holds the arm where it is (every control point the newest state) and
/// advises `advise(n)` in the response to the `n`-th request.
async fn hostile(advise: impl Fn(u64) -> u32 + Send + Sync + 'static) -> FakePolicyServer {
    FakePolicyServer::start(FakeBehaviour {
        spec: fake_spec(),
        answer: Arc::new(|req: &v1::PredictRequest, _| {
            let newest = &req.state[(STATE_HISTORY - 1) * D..];
            Some(newest.iter().copied().cycle().take(N * D).collect())
        }),
        headers_with_first_reply: false,
        die_after_responses: None,
        advise: Some(Arc::new(advise)),
    })
    .await
    .unwrap()
}

/// Paced robots against `server` for 4 s: never starved, paced, and asking at least once per plan.
async fn never_starve(server: &FakePolicyServer) -> LoadReport {
    let pool = Arc::new(ServerPool::plaintext(&server.url()).unwrap());
    let cfg = config(4, Duration::from_secs(4), PacingSettings::paced());
    let r = run_load(pool, &cfg, &mut |_| {}, async {}).await.unwrap();
    println!("{}", r.table());
    every_request_answered(&r);
    assert_eq!(r.starved_ticks, 0);
    assert_eq!(r.longest_unserved_ticks, 0);
    assert!(r.paced_requests > 0);
    // A chunk lasts H / rate = 1.07 s: over the run's 6 s (warm-up included) each robot asked at
    // least once per chunk, less the first and last.
    for robot in &r.per_robot {
        assert!(
            robot.requests >= 4,
            "robot {}: {} requests",
            robot.robot,
            robot.requests
        );
    }
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_advice_never_starves_a_paced_robot() {
    // u32::MAX ms (49 days) on every response: the plan's end sets the pace.
    let forever = hostile(|_| u32::MAX).await;
    let r = never_starve(&forever).await;
    assert_eq!(r.advised_interval_ms_max, u32::MAX);
    drop(forever);
    // Flapping every response between none, 1 ms, 49 days and 100 s.
    let flapping = hostile(|n| [0, 1, u32::MAX, 100_000][(n % 4) as usize]).await;
    never_starve(&flapping).await;
}
