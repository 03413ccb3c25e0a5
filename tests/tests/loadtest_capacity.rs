//! The load test's honest capacity figures against a real `abp-server` (oracle) on loopback: demand is
//! exactly one request per robot per tick period of the measured window, served never exceeds it, the
//! server's CPU use comes from its own `/metrics` (process CPU seconds and cores), the verdict is the
//! rule's on the reported counts, and with an unreachable `--metrics` the CPU is reported as unknown
//! (with the reason) instead of invented. Bounded in time (two short runs); no speed is asserted.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::sync::Arc;
use std::time::Duration;

use abp_client::link::transport::ServerPool;
use abp_loadtest::rule::{self, Limit, WindowCounts};
use abp_loadtest::scrape::MetricsUrl;
use abp_loadtest::{LoadConfig, run_load};
use abp_tests::{ServerProcess, oracle_model_dir};

const ROBOTS: usize = 4;
const RATE_HZ: f64 = 30.0;

fn config(metrics: Option<MetricsUrl>) -> LoadConfig {
    LoadConfig {
        rate_hz: RATE_HZ,
        warmup: Duration::from_millis(500),
        metrics,
        ..LoadConfig::new(ROBOTS, Duration::from_secs(2))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demand_service_and_server_cpu_are_measured_on_a_real_server() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let pool = Arc::new(ServerPool::plaintext(&server.url()).unwrap());
    let metrics = MetricsUrl::parse(&server.metrics_addr().to_string()).unwrap();
    assert!(metrics.is_loopback());
    let report = run_load(
        Arc::clone(&pool),
        &config(Some(metrics)),
        &mut |_| {},
        async {},
    )
    .await
    .unwrap();
    println!("{}", report.table());
    let json = serde_json::to_value(&report).unwrap();

    // Demand: one request per tick period of the window, the same for every robot.
    let each = rule::demanded_per_robot(report.window_s, RATE_HZ);
    assert!(each >= 59, "window {} s", report.window_s);
    assert_eq!(report.demanded, each * ROBOTS as u64, "{json}");
    for r in &report.per_robot {
        assert_eq!(r.demanded, each);
        assert!(r.served <= r.demanded);
    }
    assert_eq!(
        report.served,
        report.per_robot.iter().map(|r| r.served).sum::<u64>()
    );
    assert!(report.served > 0, "{json}");
    assert_eq!(
        report.served_percent,
        rule::percent(report.served, report.demanded)
    );
    assert_eq!(report.refused, 0, "{json}");
    // The oracle chunk: H = 32 steps at 30 Hz.
    assert_eq!(report.chunk_ticks, 32);

    // CPU from the server's /metrics: cores known, busy a non-negative amount; same host.
    let cpu = report.cpu.expect("CPU measured");
    assert!(report.cpu_unknown_because.is_none());
    let cores = std::thread::available_parallelism().unwrap().get() as f64;
    assert_eq!(cpu.server_cores, Some(cores));
    assert!(cpu.server_cores_busy >= 0.0 && cpu.server_cores_busy.is_finite());
    assert!(cpu.shared_host);
    assert!(json["cpu"]["server_cores_busy"].is_number(), "{json}");

    // The verdict is the rule's on the reported counts.
    let verdict = rule::judge(&WindowCounts {
        demanded: report.demanded,
        served: report.served,
        refused: report.refused,
        over_budget: report.over_budget,
        longest_starved_ticks: report.longest_unserved_ticks,
        max_starved_ticks: report.chunk_ticks,
        cpu: report.cpu,
    });
    assert_eq!(report.holds, verdict.holds, "{json}");
    assert_eq!(report.limits, verdict.limits);
    assert_eq!(report.limit, verdict.limits.first().copied());
    assert!(report.table().contains("served / demanded"));

    // An unreachable /metrics: the run goes on, CPU unknown with the reason, never invented.
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let nowhere = MetricsUrl::parse(&format!("127.0.0.1:{closed}")).unwrap();
    let report = run_load(pool, &config(Some(nowhere)), &mut |_| {}, async {})
        .await
        .unwrap();
    assert!(report.cpu.is_none());
    let why = report.cpu_unknown_because.clone().unwrap();
    assert!(why.contains("connecting"), "{why}");
    assert!(
        report.table().contains("unknown (connecting"),
        "{}",
        report.table()
    );
    assert!(report.served > 0);
    if !report.holds {
        // Without CPU figures a shortfall is never blamed on the CPU.
        assert!(!report.limits.contains(&Limit::Cpu), "{:?}", report.limits);
    }
    drop(server);
}
