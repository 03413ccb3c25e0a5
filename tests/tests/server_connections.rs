//! Connection floods (issue 10, item 2), against the real binary: the connection caps and their
//! eviction rule, the refusal when every connection carries a call, the idle and TLS handshake
//! timeouts, and a robot that is still served (and `/metrics` that still answers) while thousands
//! of idle connections and stalled TLS handshakes from one address hold the gRPC port under a
//! `ulimit -n` of 4,096.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod tls_common;

use std::io::{ErrorKind, Read as _, Write as _};
use std::net::{IpAddr, SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use abp_proto::v1;
use abp_proto::v1::policy_service_client::PolicyServiceClient;
use abp_tests::{
    ServerProcess, check_oracle_response, metric_value, oracle_model_dir, oracle_request,
};
use nix::sys::resource::{Resource, getrlimit, setrlimit};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tls_common::Pki;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;

/// The server's file-descriptor limit in the flood tests (the issue's).
const SERVER_FD_LIMIT: u64 = 4096;
/// Descriptors the server keeps out of its connection cap (server/src/connections.rs FD_RESERVE).
const SERVER_FD_RESERVE: u64 = 256;
/// The server's default per-IP cap (server/src/config.rs DEFAULT_MAX_CONNECTIONS_PER_IP).
const DEFAULT_PER_IP_CAP: usize = 1024;
/// Idle TCP connections of the flood (they send nothing).
const IDLE_CONNECTIONS: usize = 6000;
/// Connections of the flood that send the start of a TLS ClientHello and stall.
const STALLED_HANDSHAKES: usize = 500;
/// Every this many flood connections one is a stalled handshake (6,500 / 13 = 500).
const STALLED_EVERY: usize = (IDLE_CONNECTIONS + STALLED_HANDSHAKES) / STALLED_HANDSHAKES;
/// Descriptors the test process needs beyond the flood: its own clients, pipes, libraries.
const TEST_FD_HEADROOM: u64 = 512;
/// Idle timeout of the flood tests' server.
const FLOOD_IDLE_TIMEOUT: Duration = Duration::from_secs(5);
/// TLS handshake timeout of the flood tests' server: longer than the test, so that the idle
/// timeout is what closes the flood.
const FLOOD_HANDSHAKE_TIMEOUT_S: &str = "120";
/// The bound on a new robot's first `Predict` (connection and TLS handshake included).
const ROBOT_DEADLINE: Duration = Duration::from_secs(2);
/// The bound on `GET /metrics`.
const METRICS_DEADLINE: Duration = Duration::from_secs(1);
/// Longest the flood may take to open, and the server to accept all of it; a stalled accept
/// loop would show here first.
const FLOOD_OPEN_DEADLINE: Duration = Duration::from_secs(30);
/// Connect timeout of one flood connection.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest wait for anything the server should do within a reaper interval or two.
const SETTLE_TIMEOUT: Duration = Duration::from_secs(5);
/// Pause between polls.
const POLL: Duration = Duration::from_millis(50);
/// `method` of the audit lines of refused connections (server/src/connections.rs ACCEPT_METHOD).
const ACCEPT_METHOD: &str = "(tcp accept)";

/// One flood at a time: two at once would share two cores and the test process's descriptors.
static FLOODS: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The start of a TLS 1.2+ ClientHello: a record announcing 512 bytes of which 43 are sent.
fn partial_client_hello() -> Vec<u8> {
    // Record: handshake (0x16), TLS 1.0 record version, 512 bytes; ClientHello of 508 bytes,
    // client version TLS 1.2, then the 32-byte client random and nothing more.
    let mut hello = vec![
        0x16, 0x03, 0x01, 0x02, 0x00, 0x01, 0x00, 0x01, 0xfc, 0x03, 0x03,
    ];
    hello.extend([0x5a; 32]);
    hello
}

/// Raises this process's soft descriptor limit to `needed` (fails clearly if the hard limit is
/// lower: the flood cannot be run, and skipping would hide that).
fn raise_own_fd_limit(needed: u64) {
    let (soft, hard) = getrlimit(Resource::RLIMIT_NOFILE).unwrap();
    if soft >= needed {
        return;
    }
    assert!(
        hard >= needed,
        "the flood test needs {needed} file descriptors but this process's hard limit is {hard}: \
         raise it (`ulimit -Hn {needed}`) and run again"
    );
    setrlimit(Resource::RLIMIT_NOFILE, needed, hard).unwrap();
}

/// Whether the server closed `s` (end of file or reset), without blocking (`s` is non-blocking).
fn closed_by_server(s: &mut TcpStream) -> bool {
    let mut buf = [0u8; 256];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {} // e.g. a TLS alert: read on to the end
            Err(e) if e.kind() == ErrorKind::WouldBlock => return false,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(_) => return true,
        }
    }
}

/// How many of `socks` the server has not closed.
fn still_open(socks: &mut [TcpStream]) -> usize {
    socks
        .iter_mut()
        .map(|s| usize::from(!closed_by_server(s)))
        .sum()
}

/// A non-blocking loopback connection to `addr` from `ip`.
async fn raw_connect(ip: [u8; 4], addr: SocketAddr) -> TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(SocketAddr::from((ip, 0))).unwrap();
    socket.connect(addr).await.unwrap().into_std().unwrap()
}

/// Polls `s` until the server closes it; panics after `within`.
async fn wait_closed(s: &mut TcpStream, within: Duration, what: &str) -> Duration {
    let start = Instant::now();
    while !closed_by_server(s) {
        assert!(
            start.elapsed() < within,
            "{what}: still open after {within:?}"
        );
        tokio::time::sleep(POLL).await;
    }
    start.elapsed()
}

/// The value of `series` in the server's metrics (0 when absent).
async fn metric(server: &ServerProcess, series: &str) -> f64 {
    metric_value(&server.metrics_text().await.unwrap(), series).unwrap_or(0.0)
}

/// Polls the metric `series` until `ok` holds; panics after [`SETTLE_TIMEOUT`].
async fn wait_metric(server: &ServerProcess, series: &str, ok: impl Fn(f64) -> bool) -> f64 {
    let start = Instant::now();
    loop {
        let v = metric(server, series).await;
        if ok(v) {
            return v;
        }
        assert!(
            start.elapsed() < SETTLE_TIMEOUT,
            "{series} is still {v} after {SETTLE_TIMEOUT:?}"
        );
        tokio::time::sleep(POLL).await;
    }
}

fn rejected(reason: &str) -> String {
    format!("abp_rejected_total{{reason=\"{reason}\"}}")
}

fn evicted(reason: &str) -> String {
    format!("abp_connections_evicted_total{{reason=\"{reason}\"}}")
}

/// Open descriptors of process `pid` (Linux `/proc`).
fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count()
}

/// The flood's sockets, held open by the test.
struct Flood {
    idle: Vec<TcpStream>,
    stalled: Vec<TcpStream>,
}

/// Opens the flood against `addr`, from 127.0.0.1: idle connections with a stalled handshake
/// every [`STALLED_EVERY`] (blocking).
fn open_flood(addr: SocketAddr) -> Flood {
    let hello = partial_client_hello();
    let start = Instant::now();
    let mut flood = Flood {
        idle: Vec::with_capacity(IDLE_CONNECTIONS),
        stalled: Vec::with_capacity(STALLED_HANDSHAKES),
    };
    for i in 0..IDLE_CONNECTIONS + STALLED_HANDSHAKES {
        assert!(
            start.elapsed() < FLOOD_OPEN_DEADLINE,
            "opened only {i} flood connections in {FLOOD_OPEN_DEADLINE:?}"
        );
        let mut s = TcpStream::connect_timeout(&addr, CONNECT_TIMEOUT)
            .unwrap_or_else(|e| panic!("flood connection {i}: {e}"));
        if i % STALLED_EVERY == STALLED_EVERY - 1 {
            // The server may already have evicted it: a failed write is fine.
            let _ = s.write_all(&hello);
            flood.stalled.push(s);
        } else {
            flood.idle.push(s);
        }
    }
    for s in flood.idle.iter().chain(&flood.stalled) {
        s.set_nonblocking(true).unwrap();
    }
    flood
}

/// The flood against a TLS server started with `extra_args` under `ulimit -n 4096`:
/// 6,000 idle connections and 500 stalled handshakes from 127.0.0.1; a new robot's first
/// `Predict` is answered within 2 s and `/metrics` within 1 s; the server never holds more than
/// `cap` connections and never runs out of descriptors; the idle ones are closed after the idle
/// timeout; the server goes on serving.
async fn flood_test(extra_args: &[&str], cap: usize, describe: &str) {
    let _one_at_a_time = FLOODS.lock().await;
    let flood_size = IDLE_CONNECTIONS + STALLED_HANDSHAKES;
    raise_own_fd_limit(flood_size as u64 + TEST_FD_HEADROOM);
    let pki = Pki::new();
    let (cert, key) = (pki.path("server.crt"), pki.path("server.key"));
    let idle_s = FLOOD_IDLE_TIMEOUT.as_secs_f64().to_string();
    let args = [
        &[
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--idle-timeout-s",
            &idle_s,
            "--tls-handshake-timeout-s",
            FLOOD_HANDSHAKE_TIMEOUT_S,
        ][..],
        extra_args,
    ]
    .concat();
    let mut server = ServerProcess::start_with_fd_limit(
        &oracle_model_dir(),
        &args,
        Some(Pki::trust(&pki.ca)),
        SERVER_FD_LIMIT,
    )
    .await
    .unwrap();
    let pid = server.pid().unwrap();
    let out = server.output();
    assert!(out.contains(describe), "no `{describe}` in:\n{out}");
    // The harness's health probes have gone.
    wait_metric(&server, "abp_connections_open", |v| v == 0.0).await;

    let addr = server.grpc_addr();
    let flood_start = Instant::now();
    let mut flood = tokio::task::spawn_blocking(move || open_flood(addr))
        .await
        .unwrap();
    let flood_open = flood_start.elapsed();
    // The flood is held open once the server has accepted all of it (the kernel queues what the
    // accept loop has not reached yet): each connection is then open or was evicted.
    let accepted = |text: &str| {
        [
            "abp_connections_open",
            &evicted("capacity"),
            &evicted("idle"),
        ]
        .iter()
        .map(|series| metric_value(text, series).unwrap_or(0.0))
        .sum::<f64>()
    };
    while accepted(&server.metrics_text().await.unwrap()) < flood_size as f64 {
        assert!(
            flood_start.elapsed() < FLOOD_OPEN_DEADLINE,
            "the server did not accept the flood within {FLOOD_OPEN_DEADLINE:?}"
        );
        tokio::time::sleep(POLL).await;
    }
    let flood_accepted = flood_start.elapsed();

    // A new robot: connection, TLS handshake and its first Predict.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let robot_start = Instant::now();
    let (req, want) = oracle_request(&mut rng, 1);
    let answer = tokio::time::timeout(SETTLE_TIMEOUT, async {
        let mut robot = server.client().await.unwrap();
        robot.predict(req).await.unwrap().into_inner()
    })
    .await
    .expect("the robot's first Predict was not answered at all");
    let robot_took = robot_start.elapsed();
    check_oracle_response(&answer, 1, &want).unwrap();
    let health_start = Instant::now();
    let mut health = server.health_client().await.unwrap();
    health
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    let health_took = health_start.elapsed();
    let metrics_start = Instant::now();
    let text = server.metrics_text().await.unwrap();
    let metrics_took = metrics_start.elapsed();
    let fds = open_fds(pid);
    let kept = still_open(&mut flood.idle) + still_open(&mut flood.stalled);
    eprintln!(
        "flood of {flood_size} opened in {flood_open:?}, accepted in {flood_accepted:?}; robot's \
         first Predict {robot_took:?}, \
         health {health_took:?}, /metrics {metrics_took:?}; server fds {fds}, flood sockets still \
         open {kept}"
    );
    assert!(
        robot_took < ROBOT_DEADLINE,
        "robot's first Predict took {robot_took:?}"
    );
    assert!(
        metrics_took < METRICS_DEADLINE,
        "/metrics took {metrics_took:?}"
    );
    assert!(
        health_took < ROBOT_DEADLINE,
        "health check took {health_took:?}"
    );
    let value = |series: &str| metric_value(&text, series).unwrap_or(0.0);
    let open = value("abp_connections_open");
    assert!(
        open >= 1.0 && open <= cap as f64,
        "abp_connections_open {open} with a cap of {cap}"
    );
    // Every flood connection beyond the cap was evicted for a newer one (or, on a slow machine,
    // already reaped as idle); none was refused, since each had no open stream.
    let closed = value(&evicted("capacity")) + value(&evicted("idle"));
    assert!(
        closed >= (flood_size + 1 - cap) as f64 && value(&evicted("capacity")) > 0.0,
        "evictions {closed} for {flood_size} connections and a cap of {cap}:\n{text}"
    );
    for reason in ["connection_limit", "per_ip_connection_limit"] {
        assert_eq!(value(&rejected(reason)), 0.0, "{reason}");
    }
    assert!(
        (fds as u64) < SERVER_FD_LIMIT,
        "server has {fds} descriptors open"
    );
    assert!(kept > 0 && kept <= cap, "{kept} flood sockets open");

    // After the idle timeout every flood connection is closed.
    let reap_start = Instant::now();
    while still_open(&mut flood.idle) + still_open(&mut flood.stalled) > 0 {
        assert!(
            reap_start.elapsed() < FLOOD_IDLE_TIMEOUT + SETTLE_TIMEOUT,
            "{} flood sockets still open {:?} after the flood",
            still_open(&mut flood.idle) + still_open(&mut flood.stalled),
            flood_start.elapsed()
        );
        tokio::time::sleep(POLL).await;
    }
    eprintln!(
        "all flood sockets closed {:?} after the flood began",
        flood_start.elapsed()
    );
    // The robot's connection, idle since its answer, goes too.
    wait_metric(&server, "abp_connections_open", |v| v == 0.0).await;
    assert!(metric(&server, &evicted("idle")).await >= kept as f64);
    assert!(open_fds(pid) < 256, "server descriptors after the flood");

    // And the server goes on serving.
    let (req, want) = oracle_request(&mut rng, 2);
    let mut robot = server.client().await.unwrap();
    let answer = robot.predict(req).await.unwrap().into_inner();
    check_oracle_response(&answer, 2, &want).unwrap();
    println!(
        "fd_exhausted: {}",
        metric(&server, &rejected("fd_exhausted")).await
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)] // connections close while Drop waits for the server
async fn a_flood_from_one_address_is_evicted_at_the_per_ip_cap_and_a_new_robot_is_served() {
    let global = (SERVER_FD_LIMIT - SERVER_FD_RESERVE) as usize;
    flood_test(
        &[],
        DEFAULT_PER_IP_CAP,
        &format!("connections: max {global} (lowered from 4096"),
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)] // connections close while Drop waits for the server
async fn without_a_per_ip_cap_the_flood_is_evicted_below_the_descriptor_limit() {
    let global = (SERVER_FD_LIMIT - SERVER_FD_RESERVE) as usize;
    flood_test(
        &["--max-connections-per-ip", "100000"],
        global,
        &format!("connections: max {global} (lowered from 4096 to fit the file-descriptor limit 4096 less 256 reserved), {global} per IP"),
    )
    .await;
}

/// A `StreamPredict` held open by a test robot, on its own connection.
struct Session {
    client: PolicyServiceClient<Channel>,
    tx: mpsc::Sender<v1::PredictRequest>,
    answers: tonic::Streaming<v1::PredictResponse>,
}

/// Request queue of a test session.
const SESSION_QUEUE: usize = 4;

impl Session {
    /// Connects from `ip` and opens a stream, checking one answer.
    async fn open(server: &ServerProcess, ip: [u8; 4], rng: &mut ChaCha8Rng, id: u64) -> Self {
        let channel: Channel = Endpoint::from_shared(server.url())
            .unwrap()
            .local_address(Some(IpAddr::from(ip)))
            .connect()
            .await
            .unwrap();
        let mut client = PolicyServiceClient::new(channel);
        let (tx, rx) = mpsc::channel(SESSION_QUEUE);
        let answers = client
            .stream_predict(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let mut session = Session {
            client,
            tx,
            answers,
        };
        session.answer_ok(rng, id).await;
        session
    }

    async fn answer_ok(&mut self, rng: &mut ChaCha8Rng, id: u64) {
        let (req, want) = oracle_request(rng, id);
        self.tx.send(req).await.unwrap();
        let resp = self.answers.message().await.unwrap().unwrap();
        check_oracle_response(&resp, id, &want).unwrap();
    }

    /// Ends the stream and keeps the connection: it is then open with no call on it.
    fn end_stream(self) -> PolicyServiceClient<Channel> {
        self.client
    }
}

/// Waits (bounded) for an audit line with `reason` and returns it.
async fn audit_line(server: &mut ServerProcess, reason: &str) -> String {
    let reason = format!("reason=\"{reason}\"");
    let start = Instant::now();
    loop {
        if let Some(line) = server
            .output()
            .lines()
            .find(|l| l.contains(" audit:") && l.contains(&reason))
        {
            return line.to_owned();
        }
        assert!(
            start.elapsed() < SETTLE_TIMEOUT,
            "no audit line with {reason}:\n{}",
            server.output()
        );
        tokio::time::sleep(POLL).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)] // connections close while Drop waits for the server
async fn when_every_connection_carries_a_call_a_new_one_is_refused_counted_and_audited() {
    const LOCAL: [u8; 4] = [127, 0, 0, 1];
    const OTHER: [u8; 4] = [127, 0, 0, 2];
    let mut server = ServerProcess::start(
        &oracle_model_dir(),
        &["--max-connections", "6", "--max-connections-per-ip", "4"],
    )
    .await
    .unwrap();
    let out = server.output();
    assert!(
        out.contains("connections: max 6, 4 per IP, idle timeout 60 s"),
        "{out}"
    );
    wait_metric(&server, "abp_connections_open", |v| v == 0.0).await;
    let addr = server.grpc_addr();
    let mut rng = ChaCha8Rng::seed_from_u64(2);

    // Four robots from one address, each with its stream open: that address is full.
    let mut local = Vec::new();
    for id in 0..4 {
        local.push(Session::open(&server, LOCAL, &mut rng, id).await);
    }
    let mut refused = raw_connect(LOCAL, addr).await;
    wait_closed(
        &mut refused,
        SETTLE_TIMEOUT,
        "5th connection from 127.0.0.1",
    )
    .await;
    assert_eq!(
        metric(&server, &rejected("per_ip_connection_limit")).await,
        1.0
    );
    let line = audit_line(&mut server, "per_ip_connection_limit").await;
    assert!(
        line.contains("peer=127.0.0.1:")
            && line.contains("client=\"ip:127.0.0.1\"")
            && line.contains(&format!("method=\"{ACCEPT_METHOD}\"")),
        "{line}"
    );

    // Another address still has room under its own cap, up to the global one.
    let mut other = Vec::new();
    for id in 10..12 {
        other.push(Session::open(&server, OTHER, &mut rng, id).await);
    }
    let mut refused = raw_connect(OTHER, addr).await;
    wait_closed(&mut refused, SETTLE_TIMEOUT, "7th connection").await;
    assert_eq!(metric(&server, &rejected("connection_limit")).await, 1.0);
    let line = audit_line(&mut server, "connection_limit").await;
    assert!(line.contains("peer=127.0.0.2:"), "{line}");
    assert_eq!(metric(&server, "abp_connections_open").await, 6.0);
    assert_eq!(metric(&server, &evicted("capacity")).await, 0.0);

    // The refusals harmed no open stream.
    for (i, s) in local.iter_mut().chain(other.iter_mut()).enumerate() {
        s.answer_ok(&mut rng, 100 + i as u64).await;
    }

    // One robot ends its stream but keeps its connection: that connection is idle now, so a new
    // one takes its place.
    let _idle_client = local.remove(0).end_stream();
    wait_metric(&server, "abp_streams_in_flight", |v| v == 5.0).await;
    tokio::time::sleep(Duration::from_millis(200)).await; // the response body drops just after
    let mut admitted = raw_connect(LOCAL, addr).await;
    wait_metric(&server, &evicted("capacity"), |v| v == 1.0).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        !closed_by_server(&mut admitted),
        "the new connection was refused"
    );
    assert_eq!(
        metric(&server, &rejected("per_ip_connection_limit")).await,
        1.0
    );
    for (i, s) in local.iter_mut().chain(other.iter_mut()).enumerate() {
        s.answer_ok(&mut rng, 200 + i as u64).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)] // connections close while Drop waits for the server
async fn an_idle_connection_is_closed_after_the_idle_timeout_and_a_streaming_robot_is_not() {
    const IDLE_TIMEOUT_S: f64 = 1.0;
    let server = ServerProcess::start(
        &oracle_model_dir(),
        &["--idle-timeout-s", &IDLE_TIMEOUT_S.to_string()],
    )
    .await
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut robot = Session::open(&server, [127, 0, 0, 1], &mut rng, 1).await;
    let mut idle = raw_connect([127, 0, 0, 1], server.grpc_addr()).await;
    let took = wait_closed(&mut idle, SETTLE_TIMEOUT, "idle connection").await;
    eprintln!("idle connection closed after {took:?}");
    assert!(
        took >= Duration::from_secs_f64(IDLE_TIMEOUT_S * 0.9),
        "closed after {took:?}, before the idle timeout"
    );
    // The robot's stream outlived the timeout several times over and is still served.
    tokio::time::sleep(Duration::from_secs_f64(IDLE_TIMEOUT_S * 2.0)).await;
    robot.answer_ok(&mut rng, 2).await;
    assert!(metric(&server, &evicted("idle")).await >= 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)] // connections close while Drop waits for the server
async fn a_stalled_tls_handshake_is_closed_after_the_handshake_timeout() {
    const HANDSHAKE_TIMEOUT_S: f64 = 1.0;
    let pki = Pki::new();
    let (cert, key) = (pki.path("server.crt"), pki.path("server.key"));
    let server = ServerProcess::start_tls(
        &oracle_model_dir(),
        &[
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--tls-handshake-timeout-s",
            &HANDSHAKE_TIMEOUT_S.to_string(),
        ],
        Pki::trust(&pki.ca),
    )
    .await
    .unwrap();
    let mut stalled = raw_connect([127, 0, 0, 1], server.grpc_addr()).await;
    stalled.write_all(&partial_client_hello()).unwrap();
    let took = wait_closed(&mut stalled, SETTLE_TIMEOUT, "stalled handshake").await;
    eprintln!("stalled handshake closed after {took:?}");
    assert!(
        took >= Duration::from_secs_f64(HANDSHAKE_TIMEOUT_S * 0.9),
        "closed after {took:?}, before the handshake timeout"
    );
    // Closed by the handshake timeout, not the (60 s) idle timeout; nothing left open.
    assert_eq!(metric(&server, &evicted("idle")).await, 0.0);
    wait_metric(&server, "abp_connections_open", |v| v == 0.0).await;
}
