//! The real `abp-client` binary with `--metrics 127.0.0.1:0`, scraped during the run: every family
//! is there from the first scrape with every known label value, the tick counter grows at the loop
//! rate, round trips are observed, an outage through the fault proxy moves the starved and
//! reconnect counters, and the last scrape agrees with the run's JSON report. A second run is
//! scraped while hostile peers flood, stall and feed garbage to the endpoint: the run keeps ticking
//! on time and the scraper keeps getting answers.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod client_common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use abp_client::metrics::METRICS_ADDR_LINE;
use abp_client::metrics::serve::{HEADER_READ_TIMEOUT, MAX_CONNECTIONS};
use abp_client::report::RunReport;
use abp_tests::metric_value;
use abp_tests::proxy::{FaultProxy, Latency, Outage};
use abp_tests::{ServerProcess, oracle_model_dir};
use client_common::*;

const JOINTS: [&str; 7] = ["j1", "j2", "j3", "j4", "j5", "j6", "gripper"];
const KINDS: [&str; 5] = [
    "position",
    "velocity",
    "acceleration",
    "braking",
    "non_finite",
];
const HELD: [&str; 3] = ["starved", "first_plan", "sync_wait"];
const DROPPED: [&str; 3] = ["stale", "refused", "invalid"];
/// How often the test scrapes.
const SCRAPE_EVERY: Duration = Duration::from_millis(250);
/// The most time between two answered scrapes of the outage run, s: under the link's down time
/// after the freeze (about 2 s), so that a scrape sees it.
const MAX_SCRAPE_GAP_S: f64 = 1.5;

/// Starts `abp-client run` against `url` with `--metrics 127.0.0.1:0` (control thread at
/// `SCHED_FIFO` `priority`, 0 = normal) and returns it with the address it announced on stdout (the
/// rest of stdout is drained by a thread).
fn start_client(
    url: &str,
    duration_s: f64,
    priority: u8,
    report: &std::path::Path,
) -> (KillOnDrop, SocketAddr) {
    let mut child = Command::new(client_binary())
        .args(["run", "--server", url, "--robot", "sim", "--sim-seed", "5"])
        .args(["--duration", &duration_s.to_string()])
        .args(["--goal", &goal_arg(&GOAL_A)])
        .args(["--realtime-priority", &priority.to_string()])
        .args(["--status-interval", "0"])
        .args(["--metrics", "127.0.0.1:0"])
        .arg("--report")
        .arg(report)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let child = KillOnDrop(Some(child));
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(addr) = line.strip_prefix(METRICS_ADDR_LINE) {
                let _ = tx.send(addr.parse::<SocketAddr>().unwrap());
            }
        }
    });
    let addr = rx
        .recv_timeout(CLIENT_TIMEOUT)
        .expect("abp-client never announced its metrics address");
    (child, addr)
}

/// One scrape; `None` if the endpoint did not answer 200 (the run may just have ended).
fn scrape(addr: SocketAddr) -> Option<String> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: robot\r\nConnection: close\r\n\r\n")
        .ok()?;
    let mut raw = String::new();
    s.read_to_string(&mut raw).ok()?;
    let (head, body) = raw.split_once("\r\n\r\n")?;
    head.starts_with("HTTP/1.1 200").then(|| body.to_owned())
}

/// Value of `series` (the whole name with labels); fails the test when it is missing.
fn value(text: &str, series: &str) -> f64 {
    metric_value(text, series).unwrap_or_else(|| panic!("{series} missing from\n{text}"))
}

fn labelled(family: &str, label: &str, v: &str) -> String {
    format!("{family}{{{label}=\"{v}\"}}")
}

fn intervention(joint: &str, kind: &str) -> String {
    format!("abp_client_safety_interventions_total{{joint=\"{joint}\",kind=\"{kind}\"}}")
}

/// Every family with every label value known at the start.
fn assert_every_series_present(text: &str) {
    for name in [
        "abp_client_ticks_total",
        "abp_client_missed_deadlines_total",
        "abp_client_limited_ticks_total",
        "abp_client_tick_period_error_seconds_count",
        "abp_client_requests_total",
        "abp_client_inferences_total",
        "abp_client_round_trip_seconds_count",
        "abp_client_responses_out_of_range_total",
        "abp_client_ccr_fallbacks_total",
        "abp_client_reconnects_total",
        "abp_client_rebalances_total",
        "abp_client_connect_failures_total",
        "abp_client_stream_breaks_total",
        "abp_client_response_timeouts_total",
        "abp_client_link_up",
        "abp_client_stale_image_ticks_total",
    ] {
        value(text, name);
    }
    for reason in HELD {
        value(
            text,
            &labelled("abp_client_held_ticks_total", "reason", reason),
        );
    }
    for reason in DROPPED {
        value(
            text,
            &labelled("abp_client_responses_dropped_total", "reason", reason),
        );
    }
    for code in [
        "invalid_argument",
        "resource_exhausted",
        "unavailable",
        "data_loss",
    ] {
        value(
            text,
            &labelled("abp_client_refused_responses_total", "code", code),
        );
    }
    assert_eq!(
        text.lines()
            .filter(|l| l.starts_with("abp_client_refused_responses_total{"))
            .count(),
        16
    );
    for joint in JOINTS {
        for kind in KINDS {
            value(text, &intervention(joint, kind));
        }
    }
    assert!(
        text.lines()
            .any(|l| l.starts_with("abp_client_info{model=\"oracle\"") && l.ends_with("} 1")),
        "{text}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_follow_a_run_through_an_outage_and_end_at_the_report() {
    const DURATION_S: f64 = 12.0;
    const OUTAGE_START_S: f64 = 3.0;
    const OUTAGE: Duration = Duration::from_secs(3);
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let proxy = FaultProxy::start(server.grpc_addr(), Latency::ms(20, 5), 31)
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let report_path = dir.path().join("run.json");
    let (mut child, addr) = start_client(&proxy.url(), DURATION_S, 0, &report_path);
    let started = Instant::now();

    // The first scrape, as soon as the address is announced.
    let first = tokio::task::spawn_blocking(move || scrape(addr))
        .await
        .unwrap()
        .expect("first scrape");
    assert_every_series_present(&first);
    // Nothing of this can have happened yet.
    for series in [
        labelled("abp_client_held_ticks_total", "reason", "sync_wait"),
        labelled("abp_client_responses_dropped_total", "reason", "stale"),
        labelled(
            "abp_client_refused_responses_total",
            "code",
            "resource_exhausted",
        ),
        "abp_client_reconnects_total".to_owned(),
        intervention("gripper", "non_finite"),
    ] {
        assert_eq!(value(&first, &series), 0.0, "{series}");
    }

    // Scrape every SCRAPE_EVERY until the client exits; freeze the network mid-run.
    let mut scrapes: Vec<(f64, String)> = vec![(started.elapsed().as_secs_f64(), first)];
    let (mut frozen_at, mut resumed) = (None, false);
    while child.try_wait().is_none() {
        assert!(
            started.elapsed() < CLIENT_TIMEOUT,
            "abp-client did not finish"
        );
        let t = started.elapsed().as_secs_f64();
        match frozen_at {
            None if t >= OUTAGE_START_S => {
                proxy.set_outage(Outage::Freeze);
                frozen_at = Some(t);
            }
            Some(t0) if !resumed && t - t0 >= OUTAGE.as_secs_f64() => {
                proxy.set_outage(Outage::Off);
                resumed = true;
            }
            _ => {}
        }
        if let Some(text) = tokio::task::spawn_blocking(move || scrape(addr))
            .await
            .unwrap()
        {
            scrapes.push((started.elapsed().as_secs_f64(), text));
        }
        tokio::time::sleep(SCRAPE_EVERY).await;
    }
    let report: RunReport = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    print_report("metrics run", &report);
    assert_eq!(report.error, None);
    // What the checks below need is a scrape inside every stretch that matters, the link's ~2 s down
    // after the freeze among them, not a count: a loaded CI machine gave 29 scrapes where an idle one
    // gives about 45, every gap still well under a second.
    let max_gap = scrapes
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .fold(0.0_f64, f64::max);
    println!("{} scrapes, largest gap {max_gap:.2} s", scrapes.len());
    assert!(
        max_gap <= MAX_SCRAPE_GAP_S,
        "a {max_gap:.2} s gap between scrapes"
    );

    // Every scrape has every series; counters never go down.
    let series_of = |name: &str| -> Vec<(f64, f64)> {
        scrapes.iter().map(|(t, s)| (*t, value(s, name))).collect()
    };
    for (_, text) in &scrapes {
        assert_every_series_present(text);
    }
    let ticks = series_of("abp_client_ticks_total");
    assert!(ticks.windows(2).all(|w| w[1].1 >= w[0].1), "{ticks:?}");
    // The tick counter grows at the loop rate: over the whole run, and over every 2 s stretch.
    let (t0, n0) = ticks[1];
    let (t1, n1) = ticks[ticks.len() - 2];
    let rate = (n1 - n0) / (t1 - t0);
    println!(
        "tick rate between scrapes {rate:.2} Hz over {:.1} s",
        t1 - t0
    );
    assert!((rate - RATE_HZ).abs() < 0.1 * RATE_HZ, "tick rate {rate}");

    // Round trips observed before the outage.
    let before = scrapes
        .iter()
        .rfind(|(t, _)| *t < OUTAGE_START_S - 0.3)
        .unwrap();
    assert!(value(&before.1, "abp_client_round_trip_seconds_count") >= 30.0);
    assert_eq!(value(&before.1, "abp_client_reconnects_total"), 0.0);
    let starved = labelled("abp_client_held_ticks_total", "reason", "starved");
    assert_eq!(value(&before.1, &starved), 0.0);
    assert_eq!(value(&before.1, "abp_client_link_up"), 1.0);
    // During the outage the arm starves and the link goes down; after it, it reconnects.
    let link_up = series_of("abp_client_link_up");
    assert!(
        link_up.iter().any(|(_, v)| *v == 0.0),
        "link never reported down"
    );
    let last = &scrapes.last().unwrap().1;
    assert!(value(last, &starved) >= 30.0);
    assert!(value(last, "abp_client_reconnects_total") >= 1.0);
    assert_eq!(value(last, "abp_client_link_up"), 1.0);

    // The last scrape against the report: what both count is the same figure. The last scrape may
    // precede the run's last few ticks, each of which adds at most one to a tick-level counter: those
    // must lie within that many of the report (equal when the scrape saw every tick); the link's
    // counters stop moving once the network is healthy and must be equal.
    let behind = report.ticks as f64 - value(last, "abp_client_ticks_total");
    assert!((0.0..=RATE_HZ).contains(&behind), "ticks behind {behind}");
    let tick_level = |series: &str, expected: u64| {
        let got = value(last, series);
        let gap = expected as f64 - got;
        assert!(
            (0.0..=behind).contains(&gap),
            "{series}: scraped {got}, report {expected}, {behind} ticks after the scrape"
        );
    };
    tick_level(&starved, report.starved_ticks);
    tick_level(
        &labelled("abp_client_held_ticks_total", "reason", "first_plan"),
        report.startup_hold_ticks,
    );
    tick_level(
        &labelled("abp_client_held_ticks_total", "reason", "sync_wait"),
        report.sync_wait_ticks,
    );
    tick_level("abp_client_limited_ticks_total", report.limited_ticks);
    let same = [
        ("abp_client_reconnects_total".to_owned(), report.reconnects),
        (
            "abp_client_stream_breaks_total".to_owned(),
            report.stream_breaks,
        ),
        (
            "abp_client_connect_failures_total".to_owned(),
            report.connect_failures,
        ),
        (
            "abp_client_response_timeouts_total".to_owned(),
            report.response_timeouts,
        ),
        (
            labelled("abp_client_responses_dropped_total", "reason", "stale"),
            report.stale_responses,
        ),
        (
            labelled("abp_client_responses_dropped_total", "reason", "refused"),
            report.error_responses,
        ),
        (
            labelled("abp_client_responses_dropped_total", "reason", "invalid"),
            report.invalid_responses,
        ),
        (
            "abp_client_ccr_fallbacks_total".to_owned(),
            report.ccr_fallbacks,
        ),
    ];
    for (series, expected) in &same {
        assert_eq!(value(last, series), *expected as f64, "{series}");
    }
    let mut interventions = 0;
    for joint in JOINTS {
        for kind in KINDS {
            let expected = report.safety_interventions[joint][kind];
            interventions += expected;
            tick_level(&intervention(joint, kind), expected);
        }
    }
    println!(
        "at the end: starved {}, reconnects {}, limited ticks {}, interventions {interventions}, \
         ticks scraped {} of {}",
        report.starved_ticks,
        report.reconnects,
        report.limited_ticks,
        value(last, "abp_client_ticks_total"),
        report.ticks
    );
    // The tick counter and the histograms' counts trail the report by at most one scrape interval.
    let behind = report.ticks as f64 - value(last, "abp_client_ticks_total");
    assert!(
        (0.0..=RATE_HZ * 1.0).contains(&behind),
        "ticks behind {behind}"
    );
    let rtts = value(last, "abp_client_round_trip_seconds_count");
    assert!(rtts <= report.requests as f64 && rtts >= report.inferences as f64 - RATE_HZ);
    drop(server);
}

/// Peers that hold connections silent, never finish a request, send garbage or oversized headers.
fn attack(addr: SocketAddr, until: Instant, stop: &AtomicBool) -> (u64, u64) {
    let mut opened = 0u64;
    let mut silent: std::collections::VecDeque<TcpStream> = std::collections::VecDeque::new();
    let mut rounds = 0u64;
    while Instant::now() < until && !stop.load(Ordering::Relaxed) {
        rounds += 1;
        // Four times the connection cap, silent, kept open (the oldest dropped beyond 64).
        for _ in 0..4 * MAX_CONNECTIONS {
            if let Ok(s) = TcpStream::connect_timeout(&addr, Duration::from_millis(200)) {
                opened += 1;
                silent.push_back(s);
            }
            if silent.len() > 64 {
                silent.pop_front();
            }
        }
        // A request that never finishes.
        if let Ok(mut s) = TcpStream::connect(addr) {
            let _ = s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Slow: ");
            silent.push_back(s);
        }
        // Garbage and an oversized header.
        for payload in [
            (0..32 * 1024)
                .map(|i| (i * 13 + 7) as u8)
                .collect::<Vec<u8>>(),
            [
                b"GET /metrics HTTP/1.1\r\nX: ".as_slice(),
                &[b'a'; 64 * 1024],
            ]
            .concat(),
        ] {
            if let Ok(mut s) = TcpStream::connect(addr) {
                let _ = s.set_write_timeout(Some(Duration::from_millis(500)));
                let _ = s.write_all(&payload);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    (opened, rounds)
}

/// The cumulative buckets `(le, count)` of the tick period error histogram in a scrape.
fn period_error_buckets(text: &str) -> Vec<(f64, f64)> {
    text.lines()
        .filter_map(|l| l.strip_prefix("abp_client_tick_period_error_seconds_bucket{le=\""))
        .filter_map(|rest| {
            let (le, count) = rest.split_once("\"} ")?;
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().ok()?
            };
            Some((le, count.parse().ok()?))
        })
        .collect()
}

/// The tick period error over the ticks between two scrapes: (ticks, the smallest bucket bound
/// holding 99 % of them, ticks above 5 ms).
fn period_error_between(from: &str, to: &str) -> (f64, f64, f64) {
    let (a, b) = (period_error_buckets(from), period_error_buckets(to));
    let delta: Vec<(f64, f64)> = a.iter().zip(&b).map(|(x, y)| (y.0, y.1 - x.1)).collect();
    let total = delta.last().map_or(0.0, |d| d.1);
    let p99 = delta
        .iter()
        .find(|(_, n)| *n >= 0.99 * total)
        .map_or(f64::NAN, |d| d.0);
    let within_5ms = delta
        .iter()
        .rfind(|(le, _)| *le <= 5.2e-3)
        .map_or(0.0, |d| d.1);
    (total, p99, total - within_5ms)
}

/// CPU seconds (user + system) the thread named `name` of process `pid` has used.
fn thread_cpu_s(pid: u32, name: &str) -> f64 {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return f64::NAN;
    };
    for task in tasks.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.trim() == name {
            let stat = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
            // Fields after the parenthesised name: state is field 3, utime 14, stime 15.
            let rest = stat.rsplit_once(')').map_or("", |r| r.1);
            let f: Vec<f64> = rest
                .split_whitespace()
                .filter_map(|x| x.parse().ok())
                .collect();
            // `rest` starts at field 3 (the state, not a number), so utime is f[10], stime f[11].
            return (f.get(10).copied().unwrap_or(0.0) + f.get(11).copied().unwrap_or(0.0)) / 100.0;
        }
    }
    f64::NAN
}

/// Open file descriptors of process `pid`.
fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hostile_peer_neither_stops_the_scrape_nor_delays_the_tick() {
    const DURATION_S: f64 = 32.0;
    const QUIET: Duration = Duration::from_secs(3);
    const ATTACK: Duration = Duration::from_secs(4);
    // The share of scrapes answered is read on at least this many tries: on a loaded machine one
    // scrape can take over a second (a SYN the flood crowded out is retried by the kernel after 1 s),
    // and 3 tries in the 4 s are no share at all. The attack goes on until then, at most ATTACK_MAX.
    const MIN_SCRAPES: u32 = 12;
    const ATTACK_MAX: Duration = Duration::from_secs(16);
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let report_path = dir.path().join("run.json");
    // As deployed: the control thread under SCHED_FIFO (where the host refuses, the client says so
    // and runs at normal priority; nothing below asserts timing).
    let (mut child, addr) = start_client(&server.url(), DURATION_S, 80, &report_path);
    let pid = child.0.as_ref().unwrap().id();
    let baseline_fds = open_fds(pid);
    // A quiet stretch first, to compare the tick's timing with and without the attack.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let quiet_start = scrape(addr).unwrap();
    tokio::time::sleep(QUIET).await;
    let quiet_end = scrape(addr).unwrap();
    // The control: the same attack on another port of this machine (a sink that accepts and
    // closes), so the cost of the flood itself (the attacker, the kernel's loopback TCP work) is
    // told apart from what the endpoint adds.
    let sink = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let sink_addr = sink.local_addr().unwrap();
    std::thread::spawn(move || {
        for stream in sink.incoming() {
            drop(stream);
        }
    });
    let sink_start = scrape(addr).unwrap();
    let (sink_opened, _) = tokio::task::spawn_blocking(move || {
        attack(sink_addr, Instant::now() + ATTACK, &AtomicBool::new(false))
    })
    .await
    .unwrap();
    let sink_end = scrape(addr).unwrap();

    let started = Instant::now();
    let metrics_cpu_before = thread_cpu_s(pid, "abp-metrics");
    let stop = Arc::new(AtomicBool::new(false));
    let attacker = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || attack(addr, started + ATTACK_MAX, &stop))
    };
    // Scrape through the attack: answers keep coming, ticks keep growing at the loop rate, and the
    // client's open files stay bounded by the connection cap.
    let (mut ok, mut tried, mut max_fds) = (0u32, 0u32, 0usize);
    let mut ticks: Vec<(Instant, f64)> = Vec::new();
    let mut attacked: Vec<String> = Vec::new();
    while started.elapsed() < ATTACK_MAX && (started.elapsed() < ATTACK || tried < MIN_SCRAPES) {
        tried += 1;
        if let Some(text) = tokio::task::spawn_blocking(move || scrape(addr))
            .await
            .unwrap()
        {
            ok += 1;
            ticks.push((Instant::now(), value(&text, "abp_client_ticks_total")));
            attacked.push(text);
        }
        max_fds = max_fds.max(open_fds(pid));
        tokio::time::sleep(SCRAPE_EVERY).await;
    }
    stop.store(true, Ordering::Relaxed);
    let attack_s = started.elapsed().as_secs_f64();
    let (opened, rounds) = attacker.join().unwrap();
    let metrics_cpu = thread_cpu_s(pid, "abp-metrics") - metrics_cpu_before;
    println!("the endpoint's thread used {metrics_cpu:.2} CPU s over the {attack_s:.1} s attack");
    println!(
        "attack: {opened} connections in {rounds} rounds; scrapes answered {ok} of {tried}; \
         client fds {baseline_fds} at the start, at most {max_fds} during the attack"
    );
    assert!(
        opened > 100 * MAX_CONNECTIONS as u64,
        "attack too weak: {opened}"
    );
    assert!(
        ok * 10 >= tried * 8,
        "only {ok} of {tried} scrapes answered"
    );
    assert!(
        max_fds <= baseline_fds + MAX_CONNECTIONS + 8,
        "fds grew from {baseline_fds} to {max_fds}"
    );
    let (a, b) = (ticks.first().unwrap(), ticks.last().unwrap());
    let rate = (b.1 - a.1) / b.0.duration_since(a.0).as_secs_f64();
    println!("tick rate during the attack {rate:.2} Hz");
    // The tick's timing with and without the attack, from the endpoint's own histogram (printed,
    // not asserted: timing targets live in benchmarks; on a shared 2-core VM the attacker, the
    // server and the client compete for the cores).
    let (n, p99, over) = period_error_between(&quiet_start, &quiet_end);
    println!(
        "period error, quiet: {n} ticks, p99 <= {:.2} ms, {over} above 5 ms",
        p99 * 1e3
    );
    let (n, p99, over) = period_error_between(&sink_start, &sink_end);
    println!(
        "period error, the same flood ({sink_opened} connections) on another port: {n} ticks, \
         p99 <= {:.2} ms, {over} above 5 ms",
        p99 * 1e3
    );
    let (n, p99, over) = period_error_between(attacked.first().unwrap(), attacked.last().unwrap());
    println!(
        "period error, attacked: {n} ticks, p99 <= {:.2} ms, {over} above 5 ms",
        p99 * 1e3
    );
    assert!((rate - RATE_HZ).abs() < 0.1 * RATE_HZ, "tick rate {rate}");
    // Unfinished requests are closed after the header timeout.
    let mut slow = TcpStream::connect(addr).unwrap();
    slow.write_all(b"GET /metrics HTTP/1.1\r\n").unwrap();
    slow.set_read_timeout(Some(HEADER_READ_TIMEOUT * 3))
        .unwrap();
    let t = Instant::now();
    let mut buf = Vec::new();
    let _ = slow.read_to_end(&mut buf);
    assert!(
        t.elapsed() < HEADER_READ_TIMEOUT * 2,
        "slow request held {:?}",
        t.elapsed()
    );
    assert!(scrape(addr).is_some(), "not serving after the attack");

    let status = child.wait_exit(Instant::now()).await;
    assert!(status.success(), "abp-client exited with {status}");
    let report: RunReport = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    print_report("hostile run", &report);
    println!(
        "tick period error p50/p99/max {:.0}/{:.0}/{:.0} us, missed deadlines {}",
        report.tick_period_error_us.p50,
        report.tick_period_error_us.p99,
        report.tick_period_error_us.max,
        report.missed_deadlines
    );
    assert_eq!(report.error, None);
    let expected = (DURATION_S * RATE_HZ).round() as u64;
    assert_eq!(report.ticks + report.missed_deadlines, expected);
    // As every end-to-end run on this shared machine: skips stay rare (one in 25 at most).
    assert!(
        report.missed_deadlines <= expected / 25,
        "missed {}",
        report.missed_deadlines
    );
    assert_eq!(
        report.starved_ticks, 0,
        "the link starved during the attack"
    );
    drop(server);
}
