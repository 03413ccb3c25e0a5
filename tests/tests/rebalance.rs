//! Rebalancing by the server's maximum connection age: 8 mock robots of `abp-client loadtest` all
//! start on replica A while replica B is down; B comes up at an address the pool already names; A's
//! `--max-connection-age-s` flags each stream `stream_ending` at its jittered age, the client opens
//! its next stream on the least-loaded replica before the old one ends, and within two ages of B
//! coming up the streams split between A and B, read from both servers' `abp_streams_in_flight`.
//! No robot starves a tick, breaks a stream or fails over. The same when B is restarted (a rolling
//! restart: SIGTERM, drain, start again): its robots move to A and come back within two ages. The edge case: an age shorter than a
//! chunk's round trip with no grace, so every stream serves one chunk and ends.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::net::{SocketAddr, TcpListener};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use abp_client::link::transport::ServerPool;
use abp_loadtest::report::LoadReport;
use abp_loadtest::{LoadConfig, run_load};
use abp_tests::{ServerProcess, metric_value, oracle_model_dir};

const ROBOTS: usize = 8;
const RATE_HZ: f64 = 30.0;
/// Mean connection age of A and B; each connection's is drawn in [0.9, 1.1] times it.
const AGE: Duration = Duration::from_secs(2);
/// How long a flagged stream is still served: far longer than a move takes on loopback.
const GRACE_S: &str = "1";
/// Most the two replicas' stream counts may differ by once split. Moves are decided one at a time
/// on the replicas' reported loads (A has 8, 7, 6, 5 streams, each mover counting A without its own
/// stream, until A - 1 is no longer above B: 4/4, after which nobody moves), so a split is exact
/// unless two robots ask within one probe round trip of each other and both take B (3/5); the next
/// aged stream on B then moves back. One such race is allowed.
const MAX_IMBALANCE: f64 = 2.0;

/// One test at a time: each runs two servers and a fleet whose round trips are the measurement, and
/// three at once on two shared cores (a CI build beside them) stretched the shortest age's round trips
/// to 500 ms.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn load_config(robots: usize, duration: Duration) -> LoadConfig {
    LoadConfig {
        rate_hz: RATE_HZ,
        ..LoadConfig::new(robots, duration)
    }
}

/// The server flags of a replica with connection age `age_s` and grace `grace_s` (seconds), then `more`.
fn aged_args(age_s: &str, grace_s: &str, more: &[&str]) -> Vec<String> {
    [
        "--max-connection-age-s",
        age_s,
        "--max-connection-age-grace-s",
        grace_s,
    ]
    .iter()
    .chain(more)
    .map(|a| (*a).to_owned())
    .collect()
}

/// A loopback address no one listens on (bound, then released).
fn free_addr() -> SocketAddr {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
}

async fn streams(server: &ServerProcess) -> f64 {
    let text = server.metrics_text().await.unwrap();
    metric_value(&text, "abp_streams_in_flight").unwrap()
}

/// Runs the robots against `pool` for as long as `during` takes (the duration only has to cover the
/// robots' start), then prints the report's table and the figures `during` noted.
async fn run_robots(
    pool: &Arc<ServerPool>,
    during: impl std::future::Future<Output = ()>,
    figures: &Mutex<Vec<String>>,
) -> LoadReport {
    let report = run_load(
        Arc::clone(pool),
        &load_config(ROBOTS, Duration::from_secs(3)),
        &mut |_| {},
        during,
    )
    .await
    .unwrap();
    println!("{}", report.table());
    for line in figures.lock().unwrap().iter() {
        println!("{line}");
    }
    report
}

fn assert_nobody_starved(report: &LoadReport) {
    let json = serde_json::to_value(report).unwrap();
    assert_eq!(report.robots, report.per_robot.len());
    assert_eq!(report.starved_ticks, 0, "{json}");
    for r in &report.per_robot {
        assert_eq!(r.starved_ticks, 0, "robot {}: {json}", r.robot);
        assert!(r.inferences > 0, "robot {} never served", r.robot);
    }
    assert_eq!(report.robots_never_served, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_split_onto_a_replica_that_comes_up_within_two_ages() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let owned = aged_args(&AGE.as_secs_f64().to_string(), GRACE_S, &[]);
    let args: Vec<&str> = owned.iter().map(String::as_str).collect();
    let a = ServerProcess::start(&oracle_model_dir(), &args)
        .await
        .unwrap();
    let b_addr = free_addr();
    let servers = format!("{},http://{b_addr}", a.url());
    let pool = Arc::new(ServerPool::plaintext(&servers).unwrap());
    // B down while the robots start, so all of them land on A.
    let b_slot: Arc<Mutex<Option<ServerProcess>>> = Arc::default();
    let figures: Arc<Mutex<Vec<String>>> = Arc::default();
    let (slot, notes) = (Arc::clone(&b_slot), Arc::clone(&figures));
    let a_ref = &a;
    let during = async move {
        let t0 = Instant::now();
        while streams(a_ref).await < ROBOTS as f64 {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "robots never all on A"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert_eq!(streams(a_ref).await, ROBOTS as f64, "all robots on A first");
        let b = ServerProcess::start_at(&oracle_model_dir(), b_addr, &args)
            .await
            .unwrap();
        let up = Instant::now();
        let mut split_after = None;
        let (mut on_a, mut on_b) = (0.0, 0.0);
        // Two ages from B's start, with the age's full jitter: every stream on A aged once.
        while up.elapsed() < AGE.mul_f64(2.0 * 1.1) {
            (on_a, on_b) = (streams(a_ref).await, streams(&b).await);
            if split_after.is_none()
                && on_a + on_b == ROBOTS as f64
                && (on_a - on_b).abs() <= MAX_IMBALANCE
            {
                split_after = Some(up.elapsed());
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // A moving robot holds its old stream until its new one answers: wait for a quiet moment.
        let settle = Instant::now();
        while on_a + on_b != ROBOTS as f64 && settle.elapsed() < Duration::from_secs(1) {
            tokio::time::sleep(Duration::from_millis(20)).await;
            (on_a, on_b) = (streams(a_ref).await, streams(&b).await);
        }
        notes.lock().unwrap().push(format!(
            "split {on_a}/{on_b} at two ages; first within {MAX_IMBALANCE} after {:?}",
            split_after
        ));
        assert_eq!(on_a + on_b, ROBOTS as f64, "every robot holds one stream");
        assert!(
            (on_a - on_b).abs() <= MAX_IMBALANCE,
            "streams on A {on_a}, on B {on_b} two ages after B came up"
        );
        assert!(split_after.is_some());
        *slot.lock().unwrap() = Some(b);
    };
    let report = run_robots(&pool, during, &figures).await;
    let json = serde_json::to_value(&report).unwrap();
    assert_nobody_starved(&report);
    // Moves are neither breaks nor failovers, and lose no request (the grace outlasts a move).
    assert_eq!(
        (report.stream_breaks, report.reconnects, report.failovers),
        (0, 0, 0),
        "{json}"
    );
    // The only requests without an answer are those in flight when the run stopped.
    assert_eq!(
        report.requests,
        report.responses + report.abandoned_requests,
        "{json}"
    );
    assert!(report.abandoned_requests <= ROBOTS as u64, "{json}");
    // Every robot aged at least once on A (those that stayed, again later).
    assert!(report.per_robot.iter().all(|r| r.rebalances >= 1), "{json}");
    assert!(b_slot.lock().unwrap().is_some());
}

/// Polls both replicas until their streams add up to every robot and differ by at most
/// [`MAX_IMBALANCE`], or `within` passes; the first such split's time, if any, and the last counts.
async fn wait_for_split(
    a: &ServerProcess,
    b: &ServerProcess,
    within: Duration,
) -> (Option<Duration>, f64, f64) {
    let start = Instant::now();
    let (mut on_a, mut on_b) = (0.0, 0.0);
    while start.elapsed() < within {
        (on_a, on_b) = (streams(a).await, streams(b).await);
        if on_a + on_b == ROBOTS as f64 && (on_a - on_b).abs() <= MAX_IMBALANCE {
            return (Some(start.elapsed()), on_a, on_b);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (None, on_a, on_b)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_return_to_a_restarted_replica_within_two_ages() {
    let _serial = ONE_AT_A_TIME.lock().await;
    let owned = aged_args(&AGE.as_secs_f64().to_string(), GRACE_S, &[]);
    let args: Vec<&str> = owned.iter().map(String::as_str).collect();
    let a = ServerProcess::start(&oracle_model_dir(), &args)
        .await
        .unwrap();
    let b_addr = free_addr();
    let b = ServerProcess::start_at(&oracle_model_dir(), b_addr, &args)
        .await
        .unwrap();
    let servers = format!("{},http://{b_addr}", a.url());
    let pool = Arc::new(ServerPool::plaintext(&servers).unwrap());
    let figures: Arc<Mutex<Vec<String>>> = Arc::default();
    let notes = Arc::clone(&figures);
    let a_ref = &a;
    let during = async move {
        let mut b = b;
        let (first, on_a, on_b) = wait_for_split(a_ref, &b, AGE.mul_f64(3.0)).await;
        assert!(
            first.is_some(),
            "never split before the restart: {on_a}/{on_b}"
        );
        // The rolling restart: B drains (SIGTERM) and exits; its robots move to A.
        b.terminate().unwrap();
        let gone = Instant::now();
        while streams(a_ref).await < ROBOTS as f64 {
            assert!(
                gone.elapsed() < Duration::from_secs(5),
                "B's robots never all reached A"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let moved_in = gone.elapsed();
        let b = ServerProcess::start_at(&oracle_model_dir(), b_addr, &args)
            .await
            .unwrap();
        let (back, on_a, on_b) = wait_for_split(a_ref, &b, AGE.mul_f64(2.0 * 1.1)).await;
        notes.lock().unwrap().push(format!(
            "all {ROBOTS} on A {moved_in:?} after B's SIGTERM; back to {on_a}/{on_b} {back:?} after \
             B restarted"
        ));
        assert!(
            back.is_some(),
            "two ages after B restarted: A {on_a}, B {on_b} streams"
        );
    };
    let report = run_robots(&pool, during, &figures).await;
    let json = serde_json::to_value(&report).unwrap();
    // The drain ends B's streams as breaks (its robots fail over, not move as after an age); still
    // no tick starves and no request is lost.
    assert_nobody_starved(&report);
    assert_eq!(
        report.requests,
        report.responses + report.abandoned_requests,
        "{json}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_age_shorter_than_a_round_trip_with_no_grace_still_serves_every_tick() {
    let _serial = ONE_AT_A_TIME.lock().await;
    // A 300 ms batch window makes every round trip at least 300 ms, twice the 150 ms age: each
    // stream's first response is already past its deadline (at most 165 ms), so it is flagged and
    // the stream ends with it. GOAWAY comes at 135 ms, well after a move has opened its stream
    // (a few ms plus at most a tick of waiting for the next observation).
    let owned = aged_args("0.15", "0", &["--max-wait-ms", "300"]);
    let args: Vec<&str> = owned.iter().map(String::as_str).collect();
    let a = ServerProcess::start(&oracle_model_dir(), &args)
        .await
        .unwrap();
    let b = ServerProcess::start(&oracle_model_dir(), &args)
        .await
        .unwrap();
    let pool = Arc::new(ServerPool::plaintext(&format!("{},{}", a.url(), b.url())).unwrap());
    let duration = Duration::from_secs(4);
    let report = run_load(pool, &load_config(2, duration), &mut |_| {}, async {})
        .await
        .unwrap();
    println!("{}", report.table());
    let json = serde_json::to_value(&report).unwrap();
    assert_nobody_starved(&report);
    for r in &report.per_robot {
        // One chunk per stream, a round trip of at least 300 ms plus a move and a tick: no more
        // than one chunk per 300 ms, and (moves taking milliseconds) at least one per 600 ms.
        let per_s = r.inferences as f64 / report.duration_s;
        assert!(
            (1.0 / 0.6..=1.0 / 0.3).contains(&per_s),
            "robot {}: {per_s} chunks/s: {json}",
            r.robot
        );
    }
    // Every stream ended cleanly (none broke, none failed over); each move lost at most the
    // request sent after the flagged response.
    assert_eq!((report.stream_breaks, report.failovers), (0, 0), "{json}");
    for r in &report.per_robot {
        // Each chunk but the last came on a stream that then ended: one move per chunk.
        assert!(
            r.rebalances + 1 >= r.inferences,
            "robot {}: {json}",
            r.robot
        );
        assert!(r.rebalances <= r.inferences, "robot {}: {json}", r.robot);
    }
    // Plus the one each robot had in flight when the run stopped.
    assert!(
        report.abandoned_requests <= report.rebalances + report.robots as u64,
        "{json}"
    );
    // Nothing piles up on the servers: every ended stream's connection went away.
    tokio::time::sleep(Duration::from_millis(500)).await;
    for s in [&a, &b] {
        let text = s.metrics_text().await.unwrap();
        assert_eq!(metric_value(&text, "abp_streams_in_flight"), Some(0.0));
        let open = metric_value(&text, "abp_connections_open").unwrap();
        assert!(open <= 2.0, "{open} connections left open");
    }
}
