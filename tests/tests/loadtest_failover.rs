//! Two `abp-server` replicas (oracle) on loopback, 32 mock robots of `abp-client loadtest` spread over
//! them by the client's replica pool, one replica SIGKILLed mid-run: every robot fails over to the
//! survivor and keeps being served, none starves beyond the round-trip budget, and the load test's
//! report says so (failovers counted, errors only from the dead replica).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::sync::Arc;
use std::time::Duration;

use abp_client::link::transport::ServerPool;
use abp_loadtest::{LoadConfig, run_load};
use abp_tests::{ServerProcess, oracle_model_dir};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

const ROBOTS: usize = 32;
const RATE_HZ: f64 = 30.0;
const DURATION: Duration = Duration::from_secs(9);
/// When replica A is killed, after the robots started.
const KILL_AT: Duration = Duration::from_secs(3);
/// A robot counts as still running if it took over a chunk within this long of the end.
const SERVED_NEAR_END: Duration = Duration::from_secs(1);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robots_fail_over_when_a_replica_dies() {
    let a = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let b = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let servers = format!("{},{}", a.url(), b.url());
    let pool = Arc::new(ServerPool::plaintext(&servers).unwrap());
    let config = LoadConfig {
        rate_hz: RATE_HZ,
        ..LoadConfig::new(ROBOTS, DURATION)
    };
    let pid = Pid::from_raw(i32::try_from(a.pid().unwrap()).unwrap());
    let killer = async move {
        tokio::time::sleep(KILL_AT).await;
        kill(pid, Signal::SIGKILL).unwrap();
    };
    let report = run_load(Arc::clone(&pool), &config, &mut |_| {}, killer)
        .await
        .unwrap();
    println!("{}", report.table());
    let json = serde_json::to_value(&report).unwrap();

    assert_eq!(report.robots, ROBOTS);
    // Round-robin spread: half the robots were on A, and each of them failed over exactly once.
    assert_eq!(report.failovers, (ROBOTS / 2) as u64, "{json}");
    assert_eq!(json["failovers"], (ROBOTS / 2) as u64);
    let moved = report.per_robot.iter().filter(|r| r.failovers == 1).count();
    assert_eq!(moved, ROBOTS / 2);
    assert!(report.per_robot.iter().all(|r| r.failovers <= 1));
    // Every robot keeps running: served until the end of the run.
    let end_s = report.duration_s;
    for r in &report.per_robot {
        assert!(
            r.last_inference_s >= end_s - SERVED_NEAR_END.as_secs_f64(),
            "robot {} last served at {:.2} s of {end_s:.2} s",
            r.robot,
            r.last_inference_s
        );
        assert!(r.inferences > 0);
    }
    // None starves beyond the budget, and the report says so.
    assert_eq!(report.robots_starved_beyond_budget, 0, "{json}");
    assert_eq!(json["robots_starved_beyond_budget"], 0);
    assert_eq!(report.robots_never_served, 0);
    assert!(report.longest_starved_ms <= report.budget_ms, "{json}");
    assert!(report.round_trip_ms.p99 <= report.budget_ms, "{json}");
    // The only errors are the dead replica's broken streams (one per robot on it at most).
    let errors: u64 = report.errors_by_code.values().sum();
    assert!(errors <= (ROBOTS / 2) as u64, "{json}");
    for code in report.errors_by_code.keys() {
        assert!(
            code == "UNAVAILABLE" || code == "UNKNOWN" || code == "CANCELLED",
            "unexpected error code {code}: {json}"
        );
    }
    assert_eq!(report.stream_breaks, (ROBOTS / 2) as u64, "{json}");
    assert_eq!(report.connect_failures, 0, "{json}");
    assert!(report.batch_size.max >= 1.0);
    drop(b);
}
