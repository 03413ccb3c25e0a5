//! The server's `/metrics` endpoint is bounded (it was a bare `axum::serve`): silent connections
//! beyond the cap cannot lock a scraper out, and a peer that sends its headers slowly is closed
//! after the header timeout instead of holding its socket.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use abp_metrics_http::testing::{
    ACCEPT_OPENMETRICS, ACCEPT_TEXT, Endpoint, closed_by_server, connect, scrape, scrape_accepting,
};
use abp_server::metrics::{self, METRICS_BOUNDS, Metrics};

/// The server's endpoint, its metrics fresh, on its own thread.
fn start() -> Endpoint {
    Endpoint::spawn(|listener, stop| metrics::serve(listener, Arc::new(Metrics::new()), stop))
        .unwrap()
}

#[test]
fn answers_openmetrics_to_prometheus_and_the_classic_text_to_everyone_else() {
    let endpoint = start();
    let raw = scrape_accepting(endpoint.addr(), ACCEPT_OPENMETRICS).unwrap();
    assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.300}");
    assert!(
        raw.contains("content-type: application/openmetrics-text; version=1.0.0; charset=utf-8"),
        "{raw:.300}"
    );
    assert!(
        raw.contains("abp_rejected_total{reason=\"body_budget\"} 0"),
        "{raw}"
    );
    assert!(raw.contains("# TYPE abp_rejected counter\n"), "{raw}");
    assert!(raw.trim_end().ends_with("# EOF"), "{raw}");
    for raw in [
        scrape(endpoint.addr()).unwrap(),
        scrape_accepting(endpoint.addr(), ACCEPT_TEXT).unwrap(),
    ] {
        assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.300}");
        assert!(
            raw.contains("content-type: text/plain; version=0.0.4; charset=utf-8"),
            "{raw:.300}"
        );
        assert!(raw.contains("# TYPE abp_rejected_total counter\n"), "{raw}");
        assert!(
            raw.contains("abp_rejected_total{reason=\"body_budget\"} 0"),
            "{raw}"
        );
        assert!(!raw.contains("# EOF"), "{raw}");
    }
}

#[test]
fn many_silent_connections_cannot_lock_a_scraper_out() {
    let endpoint = start();
    let addr = endpoint.addr();
    let cap = METRICS_BOUNDS.max_connections;
    let silent: Vec<TcpStream> = (0..4 * cap).map(|_| connect(addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(200));
    let started = Instant::now();
    let raw = scrape(addr).unwrap();
    assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.200}");
    // Well before the silent ones' header timeout: the scraper evicted the oldest of them.
    assert!(
        started.elapsed() < METRICS_BOUNDS.header_read_timeout,
        "{:?}",
        started.elapsed()
    );
    let closed = closed_by_server(silent);
    assert!(closed >= 3 * cap, "only {closed} of {} closed", 4 * cap);
}

#[test]
fn a_peer_dripping_its_headers_is_closed_after_the_header_timeout() {
    let endpoint = start();
    let mut s = connect(endpoint.addr()).unwrap();
    s.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    let started = Instant::now();
    let limit = METRICS_BOUNDS.header_read_timeout + Duration::from_secs(3);
    // One header byte every 100 ms, never the blank line: a slowloris.
    let closed_after = loop {
        assert!(started.elapsed() < limit, "still open after {limit:?}");
        let mut buf = [0u8; 256];
        match s.read(&mut buf) {
            Ok(0) => break started.elapsed(),
            Ok(n) => {
                let text = String::from_utf8_lossy(&buf[..n]);
                assert!(
                    !text.contains(" 200"),
                    "answered an unfinished request: {text}"
                );
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(_) => break started.elapsed(),
        }
        if s.write_all(b"X").is_err() {
            break started.elapsed();
        }
    };
    assert!(
        closed_after >= METRICS_BOUNDS.header_read_timeout - Duration::from_millis(200),
        "closed after {closed_after:?}, before the header timeout"
    );
    // The endpoint still serves.
    assert!(scrape(endpoint.addr()).unwrap().starts_with("HTTP/1.1 200"));
}
