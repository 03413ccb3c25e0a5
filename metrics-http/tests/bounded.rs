//! The endpoint against hostile and broken peers (moved from the client's `metrics::serve`): only
//! `GET /metrics` is answered, garbage, oversized and unfinished requests are closed, and silent
//! connections cannot lock a scraper out.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::net::TcpStream;
use std::time::{Duration, Instant};

use abp_metrics_http::testing::{
    ACCEPT_OPENMETRICS, ACCEPT_TEXT, Endpoint, closed_by_server, connect, exchange, scrape,
    scrape_accepting,
};
use abp_metrics_http::{Bounds, Format, HEADER_READ_TIMEOUT, MAX_CONNECTIONS, serve};

/// The text an OpenMetrics scrape of the test endpoint returns.
const OPENMETRICS: &str = "# TYPE test_ticks counter\ntest_ticks_total 0\n# EOF\n";
/// The text a classic scrape of the test endpoint returns.
const TEXT: &str = "# TYPE test_ticks_total counter\ntest_ticks_total 0\n";

fn start_with(render: impl Fn(Format) -> String + Send + Sync + 'static) -> Endpoint {
    Endpoint::spawn(move |listener, stop| serve(listener, render, Bounds::DEFAULT, stop)).unwrap()
}

fn start() -> Endpoint {
    start_with(|format| match format {
        Format::OpenMetrics => OPENMETRICS.to_owned(),
        Format::Text => TEXT.to_owned(),
    })
}

#[test]
fn answers_in_the_format_the_accept_header_prefers() {
    let endpoint = start();
    let addr = endpoint.addr();
    let cases = [
        (
            Some(ACCEPT_OPENMETRICS),
            OPENMETRICS,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        ),
        (
            Some(ACCEPT_TEXT),
            TEXT,
            "text/plain; version=0.0.4; charset=utf-8",
        ),
        (
            Some("*/*"),
            TEXT,
            "text/plain; version=0.0.4; charset=utf-8",
        ),
        (None, TEXT, "text/plain; version=0.0.4; charset=utf-8"),
    ];
    for (accept, body, content_type) in cases {
        let raw = match accept {
            Some(accept) => scrape_accepting(addr, accept).unwrap(),
            None => scrape(addr).unwrap(),
        };
        assert!(raw.starts_with("HTTP/1.1 200"), "{accept:?}: {raw:.300}");
        assert!(
            raw.contains(&format!("content-type: {content_type}\r\n")),
            "{accept:?}: {raw:.300}"
        );
        assert!(raw.contains("vary: accept\r\n"), "{accept:?}: {raw:.300}");
        assert!(
            raw.ends_with(&format!("\r\n\r\n{body}")),
            "{accept:?}: {raw}"
        );
    }
}

#[test]
fn answers_get_metrics_and_nothing_else() {
    let endpoint = start();
    let addr = endpoint.addr();
    let raw = scrape_accepting(addr, ACCEPT_OPENMETRICS).unwrap();
    assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.300}");
    assert!(
        raw.contains("content-type: application/openmetrics-text; version=1.0.0; charset=utf-8"),
        "{raw:.300}"
    );
    assert!(raw.ends_with(OPENMETRICS), "{raw}");
    let close = "Host: x\r\nConnection: close\r\n\r\n";
    let status = |req: String| exchange(addr, req.as_bytes()).unwrap();
    assert!(status(format!("GET /nope HTTP/1.1\r\n{close}")).contains(" 404"));
    assert!(status(format!("POST /metrics HTTP/1.1\r\n{close}")).contains(" 405"));
    drop(endpoint);
    assert!(
        TcpStream::connect(addr).is_err(),
        "still listening after stop"
    );
}

#[test]
fn an_empty_rendering_is_a_500_not_an_empty_200() {
    let endpoint = start_with(|_| String::new());
    let raw = scrape(endpoint.addr()).unwrap();
    assert!(raw.starts_with("HTTP/1.1 500"), "{raw:.300}");
    assert!(raw.contains("content-type: text/plain"), "{raw:.300}");
}

#[test]
fn survives_garbage_oversized_and_unfinished_requests() {
    let endpoint = start();
    let addr = endpoint.addr();
    // Garbage: a 400 or a close, never a hang.
    let garbage: Vec<u8> = (0..64 * 1024).map(|i| (i * 7 + 3) as u8).collect();
    let status = exchange(addr, &garbage).unwrap();
    assert!(status.is_empty() || status.contains(" 400"), "{status}");
    // A header far past the buffer: refused (431) or closed.
    let mut huge = b"GET /metrics HTTP/1.1\r\nX: ".to_vec();
    huge.extend(std::iter::repeat_n(b'a', 256 * 1024));
    let status = exchange(addr, &huge).unwrap();
    assert!(status.is_empty() || status.contains(" 431"), "{status}");
    // A request that never finishes is closed after the header timeout.
    let started = Instant::now();
    let status = exchange(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n").unwrap();
    let waited = started.elapsed();
    assert!(!status.contains(" 200"), "{status}");
    assert!(
        waited >= HEADER_READ_TIMEOUT - Duration::from_millis(100)
            && waited < HEADER_READ_TIMEOUT + Duration::from_secs(3),
        "closed after {waited:?}"
    );
    // And it still serves.
    assert!(scrape(addr).unwrap().starts_with("HTTP/1.1 200"));
}

#[test]
fn many_silent_connections_cannot_lock_a_scraper_out() {
    let endpoint = start();
    let addr = endpoint.addr();
    // Four times the cap, all silent and held open.
    let silent: Vec<TcpStream> = (0..4 * MAX_CONNECTIONS)
        .map(|_| connect(addr).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    let started = Instant::now();
    let raw = scrape(addr).unwrap();
    assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.200}");
    // Well before the silent ones' header timeout: the scraper evicted the oldest of them.
    assert!(
        started.elapsed() < HEADER_READ_TIMEOUT,
        "{:?}",
        started.elapsed()
    );
    // The evicted ones are closed by the server (read returns end of stream), not left open.
    let closed = closed_by_server(silent);
    assert!(closed >= 3 * MAX_CONNECTIONS, "only {closed} closed");
}
