//! Memory held by unfinished messages (issue 27, item 1), against the real binary with its default
//! limits: one plaintext, unauthenticated HTTP/2 connection opens 100 `StreamPredict` calls and
//! sends each a 15 MiB message missing its last byte (the gRPC framing written by hand over `h2`),
//! then keeps them all open. Before the fix the server's RSS rose from 131 MB to 1.61 GB and
//! stayed there. Now the connection gets at most `SETTINGS_MAX_CONCURRENT_STREAMS` (32) calls,
//! the unfinished bytes it may hold are one share (twice `--max-message-bytes`) of the global body
//! budget, calls that wait for more are refused (RESOURCE_EXHAUSTED, audited as `body_budget`),
//! the server's peak RSS grows by less than [`RSS_GROWTH_LIMIT_BYTES`] (server/README.md), and a
//! robot on another connection is served correctly throughout. Spread over 20 connections, within
//! each one's share, the attack is held to the global budget instead.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::net::SocketAddr;
use std::time::Duration;

use abp_tests::{
    ServerProcess, check_oracle_response, metric_value, oracle_model_dir, oracle_request,
};
use bytes::Bytes;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Calls the attacker opens on its one connection (the issue's).
const ATTACK_CALLS: usize = 100;
/// Declared size of each attacking message (the issue's); all but its last byte is sent.
const MESSAGE_BYTES: usize = 15 * 1024 * 1024;
/// The server's default `SETTINGS_MAX_CONCURRENT_STREAMS` (server/src/config/settings.rs).
const DEFAULT_STREAMS_PER_CONNECTION: usize = 32;
/// Bound on the server's peak RSS growth over its idle RSS under the attack, stated in
/// server/README.md: one connection's share of the body budget (2 x 16 MiB), its HTTP/2 window
/// (1 MiB) and what tonic and the allocator keep around them, with room to spare; the issue saw
/// 1.48 GB of growth.
const RSS_GROWTH_LIMIT_BYTES: u64 = 160 * 1024 * 1024;
/// Connections of the many-connection attack, each with [`CALLS_PER_CONNECTION`] unfinished
/// messages: 20 x 2 x 15 MiB = 600 MiB asked for, more than the 256 MiB global budget.
const ATTACK_CONNECTIONS: usize = 20;
/// Calls per connection of the many-connection attack: exactly what one connection's share holds.
const CALLS_PER_CONNECTION: usize = 2;
/// The server's default budget of unfinished request bytes (server/src/config/settings.rs).
const DEFAULT_BODY_BUDGET_BYTES: u64 = 256 * 1024 * 1024;
/// Bound on the peak RSS growth under the many-connection attack (server/README.md): the global
/// budget, one HTTP/2 window per connection (20 MiB) and what tonic and the allocator keep around
/// them.
const MANY_CONNECTIONS_RSS_GROWTH_LIMIT_BYTES: u64 = DEFAULT_BODY_BUDGET_BYTES + 96 * 1024 * 1024;
/// Bytes per DATA frame the attacker sends.
const CHUNK_BYTES: usize = 64 * 1024;
/// A call whose flow-control window stays shut this long is taken as held by the server.
const STALL: Duration = Duration::from_secs(1);
/// Longest wait for a free stream slot before the attacker stops opening calls.
const OPEN_WAIT: Duration = Duration::from_millis(500);
/// Longest the test waits for the server to refuse the calls over its budget.
const REFUSAL_WAIT: Duration = Duration::from_secs(30);
/// Requests the robot sends during the attack.
const ROBOT_REQUESTS: u64 = 20;

static ZEROS: [u8; CHUNK_BYTES] = [0; CHUNK_BYTES];

/// `VmRSS` or `VmHWM` (peak) of `pid`, in bytes.
fn proc_status_bytes(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status
        .lines()
        .find(|l| l.starts_with(field))
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"));
    let kb: u64 = line
        .trim_start_matches(field)
        .trim_start_matches(':')
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .unwrap();
    kb * 1024
}

/// One attacking call: sends the 5-byte prefix declaring [`MESSAGE_BYTES`], then zeros as the
/// server's flow control allows, up to all but the last byte; returns the bytes sent and the call
/// (kept open by the caller) once done or once the window stayed shut for [`STALL`].
async fn push_unfinished(mut send: h2::SendStream<Bytes>) -> (usize, h2::SendStream<Bytes>) {
    let mut prefix = vec![0u8];
    prefix.extend_from_slice(&u32::try_from(MESSAGE_BYTES).unwrap().to_be_bytes());
    if send.send_data(Bytes::from(prefix), false).is_err() {
        return (0, send);
    }
    let mut left = MESSAGE_BYTES - 1;
    let mut sent = 0;
    while left > 0 {
        send.reserve_capacity(left.min(CHUNK_BYTES));
        let granted =
            tokio::time::timeout(STALL, std::future::poll_fn(|cx| send.poll_capacity(cx))).await;
        let n = match granted {
            Ok(Some(Ok(n))) if n > 0 => n.min(left).min(CHUNK_BYTES),
            Ok(Some(Ok(_))) => continue,
            // Window shut (the server stopped reading), or the call was reset or refused.
            _ => break,
        };
        if send
            .send_data(Bytes::from_static(&ZEROS[..n]), false)
            .is_err()
        {
            break;
        }
        left -= n;
        sent += n;
    }
    (sent, send)
}

/// The attacker's connection and its calls, all held open until dropped.
struct Attack {
    opened: usize,
    sent_bytes: usize,
    _calls: Vec<(h2::SendStream<Bytes>, h2::client::ResponseFuture)>,
    _conn: tokio::task::JoinHandle<()>,
}

/// Opens up to `calls` `StreamPredict` calls on one connection to `addr` (stopping when no stream
/// slot frees within [`OPEN_WAIT`]) and fills each with an unfinished message.
async fn attack(addr: SocketAddr, calls: usize) -> Attack {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut client, conn) = h2::client::handshake(tcp).await.unwrap();
    let conn = tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut pushes = Vec::new();
    for _ in 0..calls {
        client = match tokio::time::timeout(OPEN_WAIT, client.ready()).await {
            Ok(Ok(ready)) => ready,
            _ => break,
        };
        let req = http::Request::post(format!(
            "http://{addr}/abpolicy.v1.PolicyService/StreamPredict"
        ))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap();
        let Ok((response, send)) = client.send_request(req, false) else {
            break;
        };
        pushes.push(tokio::spawn(async move {
            let (sent, send) = push_unfinished(send).await;
            (sent, send, response)
        }));
    }
    let opened = pushes.len();
    let mut calls = Vec::new();
    let mut sent_bytes = 0;
    for p in pushes {
        let (sent, send, response) = p.await.unwrap();
        sent_bytes += sent;
        calls.push((send, response));
    }
    Attack {
        opened,
        sent_bytes,
        _calls: calls,
        _conn: conn,
    }
}

/// A robot's session on its own connection: `n` oracle requests on one stream, each answered
/// correctly and in order.
async fn robot_session(server: &ServerProcess, seed: u64, n: u64) {
    let mut client = server.client().await.unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (requests, wants): (Vec<_>, Vec<_>) = (0..n).map(|i| oracle_request(&mut rng, i)).unzip();
    let mut answers = client
        .stream_predict(tokio_stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    for (i, want) in wants.iter().enumerate() {
        let resp = answers
            .message()
            .await
            .unwrap()
            .expect("one answer per request");
        check_oracle_response(&resp, i as u64, want).unwrap();
    }
}

/// `abp_rejected_total{reason="body_budget"}` once it is at least 1, or its value after
/// [`REFUSAL_WAIT`]: the calls waiting for budget are refused after the budget's own wait.
async fn body_budget_refusals(server: &ServerProcess) -> f64 {
    let mut refused = 0.0;
    let deadline = tokio::time::Instant::now() + REFUSAL_WAIT;
    while tokio::time::Instant::now() < deadline {
        let text = server.metrics_text().await.unwrap();
        refused = metric_value(&text, "abp_rejected_total{reason=\"body_budget\"}").unwrap_or(0.0);
        if refused >= 1.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    refused
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_messages_on_one_connection_hold_bounded_memory_and_a_robot_is_served() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let pid = server.pid().unwrap();
    // Warm up (sessions, buffers, the first stream), then take the idle RSS.
    robot_session(&server, 1, 2).await;
    let idle_rss = proc_status_bytes(pid, "VmRSS");

    let attack = attack(server.grpc_addr(), ATTACK_CALLS).await;
    // The client may send its calls before it has read the server's SETTINGS; the server refuses
    // the ones over the limit (REFUSED_STREAM), so at most the limit ever reach the handler.
    let text = server.metrics_text().await.unwrap();
    let streams = metric_value(&text, "abp_streams_in_flight").unwrap();
    assert!(
        streams <= DEFAULT_STREAMS_PER_CONNECTION as f64,
        "{streams} calls open on one connection (SETTINGS_MAX_CONCURRENT_STREAMS not in force)"
    );
    assert!(
        attack.sent_bytes >= MESSAGE_BYTES,
        "the attack sent only {} bytes: it never got going",
        attack.sent_bytes
    );

    // The calls waiting for more budget are refused, audited and counted.
    let refused = body_budget_refusals(&server).await;
    assert!(refused >= 1.0, "no call was refused for the body budget");

    // With the attack still holding its calls open, a robot is served.
    robot_session(&server, 2, ROBOT_REQUESTS).await;
    let peak_rss = proc_status_bytes(pid, "VmHWM");
    let growth = peak_rss.saturating_sub(idle_rss);
    eprintln!(
        "server RSS idle {} MiB, peak under attack {} MiB (growth {} MiB); {} calls sent, {streams} open at once, {} MiB sent, {refused} refused",
        idle_rss >> 20,
        peak_rss >> 20,
        growth >> 20,
        attack.opened,
        attack.sent_bytes >> 20
    );
    assert!(
        growth < RSS_GROWTH_LIMIT_BYTES,
        "server peak RSS grew by {} MiB under the attack (limit {} MiB)",
        growth >> 20,
        RSS_GROWTH_LIMIT_BYTES >> 20
    );
    drop(attack);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_messages_on_many_connections_hold_at_most_the_global_budget() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let pid = server.pid().unwrap();
    robot_session(&server, 3, 2).await;
    let idle_rss = proc_status_bytes(pid, "VmRSS");

    let addr = server.grpc_addr();
    let attacks = futures::future::join_all(
        (0..ATTACK_CONNECTIONS).map(|_| attack(addr, CALLS_PER_CONNECTION)),
    )
    .await;
    let sent: usize = attacks.iter().map(|a| a.sent_bytes).sum();
    // Every connection was within its share, so what was not read is what the global budget held
    // back: those calls wait, then are refused.
    let refused = body_budget_refusals(&server).await;
    let peak_rss = proc_status_bytes(pid, "VmHWM");
    let growth = peak_rss.saturating_sub(idle_rss);
    eprintln!(
        "server RSS idle {} MiB, peak under {ATTACK_CONNECTIONS} attacking connections {} MiB (growth {} MiB); {} MiB sent, {refused} refused",
        idle_rss >> 20,
        peak_rss >> 20,
        growth >> 20,
        sent >> 20
    );
    assert!(refused >= 1.0, "no call was refused for the body budget");
    assert!(
        (sent as u64) < DEFAULT_BODY_BUDGET_BYTES + (ATTACK_CONNECTIONS as u64) * 2 * 1024 * 1024,
        "{} MiB of unfinished messages were read, past the global budget",
        sent >> 20
    );
    assert!(
        growth < MANY_CONNECTIONS_RSS_GROWTH_LIMIT_BYTES,
        "server peak RSS grew by {} MiB under the attack (limit {} MiB)",
        growth >> 20,
        MANY_CONNECTIONS_RSS_GROWTH_LIMIT_BYTES >> 20
    );
    drop(attacks);
    // With the attack gone, the budget is free again and a robot is served.
    robot_session(&server, 4, ROBOT_REQUESTS).await;
}
