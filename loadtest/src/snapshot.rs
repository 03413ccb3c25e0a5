//! Time series of a run: every `--snapshot-every` seconds one [`Snapshot`] of the robots' cumulative
//! counters and of the round trips answered since the previous one, written as a JSON line
//! (`--snapshots FILE`), for a soak test that needs to know *when* something happened, not only how
//! much over the whole run.
//!
//! Request accounting: every request a link sent is answered (`responses`: a chunk, a stale chunk,
//! an in-band error or a protocol violation), abandoned (`abandoned`: its session ended first: the
//! stream broke, the server closed it, no response within the response timeout, shutdown), or still
//! in flight (`in_flight`, at most one per robot). `unaccounted = requests - responses - abandoned -
//! in_flight` is 0 when the counters agree (the counters of a robot are read one after the other while
//! it runs, so a snapshot may be off by the robots that sent or got an answer meanwhile), and
//! `oldest_in_flight_ms` says how long the oldest unanswered request has waited: a request that is
//! never answered and never given up on shows as an age that keeps growing.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::time::Duration;

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::mock::MockRobot;
use crate::{code_name, empty_histogram};
use abp_client::link::RTT_HISTOGRAM_MAX_US;

/// One point of the time series (counters are cumulative since the start of the run).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Snapshot {
    /// Seconds since the run started (the load tester's clock).
    pub t_s: f64,
    /// Robots that ticked at least once.
    pub robots_started: usize,
    /// Robots with a session up.
    pub connected: usize,
    /// Requests sent.
    pub requests: u64,
    /// Responses received (any kind).
    pub responses: u64,
    /// Chunks taken over as plans.
    pub chunks: u64,
    /// Chunks dropped as stale.
    pub stale: u64,
    /// Responses carrying an in-band error.
    pub error_responses: u64,
    /// Responses that broke the protocol.
    pub invalid_responses: u64,
    /// Requests whose session ended before their response.
    pub abandoned: u64,
    /// Requests in flight now.
    pub in_flight: u64,
    /// `requests - responses - abandoned - in_flight` (see the module docs).
    pub unaccounted: i64,
    /// Age of the oldest request in flight, ms (0: none).
    pub oldest_in_flight_ms: f64,
    /// Sessions that ended because no response came in time.
    pub response_timeouts: u64,
    /// Sessions that ended.
    pub stream_breaks: u64,
    /// Sessions re-established.
    pub reconnects: u64,
    /// Failed connection attempts.
    pub connect_failures: u64,
    /// Ticks with no plan to follow (the arm held).
    pub starved_ticks: u64,
    /// Errors by gRPC code: failed calls, broken streams and in-band refusals.
    pub errors_by_code: BTreeMap<String, u64>,
    /// Round trips answered since the previous snapshot.
    pub window_responses: u64,
    /// Their median, ms (0 when none).
    pub window_rtt_p50_ms: f64,
    /// Their 99th percentile, ms.
    pub window_rtt_p99_ms: f64,
    /// Their maximum, ms.
    pub window_rtt_max_ms: f64,
}

/// Builds snapshots; keeps the round trips of the previous one to report each window's own.
pub struct Snapshotter {
    previous: Histogram<u64>,
}

impl Default for Snapshotter {
    fn default() -> Self {
        Self::new()
    }
}

impl Snapshotter {
    /// No snapshot taken yet.
    pub fn new() -> Self {
        Self {
            previous: empty_histogram(RTT_HISTOGRAM_MAX_US),
        }
    }

    /// Reads every robot's counters at `now` (the robots' clock; `t_s` since the run started).
    pub fn take(&mut self, robots: &[MockRobot], now: Duration, t_s: f64) -> Snapshot {
        let load = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
        let mut s = Snapshot {
            t_s,
            ..Snapshot::default()
        };
        let mut rtt = empty_histogram(RTT_HISTOGRAM_MAX_US);
        let mut codes = [0u64; abp_client::link::GRPC_CODES];
        let now_us = u64::try_from(now.as_micros()).unwrap_or(u64::MAX);
        let mut oldest_us = 0u64;
        for r in robots {
            let c = &r.link.counters;
            if load(&r.live.ticks) > 0 {
                s.robots_started += 1;
            }
            s.connected += usize::from(c.connected.load(Ordering::Relaxed));
            s.requests += load(&c.requests);
            s.responses += load(&c.responses);
            s.chunks += load(&c.inferences);
            s.stale += load(&c.stale_responses);
            s.error_responses += load(&c.error_responses);
            s.invalid_responses += load(&c.invalid_responses);
            s.abandoned += load(&c.abandoned_requests);
            let since = load(&c.in_flight_since_us);
            if since != 0 {
                s.in_flight += 1;
                oldest_us = oldest_us.max(now_us.saturating_sub(since - 1));
            }
            s.response_timeouts += load(&c.response_timeouts);
            s.stream_breaks += load(&c.stream_breaks);
            s.reconnects += load(&c.reconnects);
            s.connect_failures += load(&c.connect_failures);
            s.starved_ticks += load(&r.live.starved_ticks);
            for (total, count) in codes.iter_mut().zip(c.grpc_errors.iter()) {
                *total += load(count);
            }
            if let Ok(h) = r.link.round_trip_us.lock() {
                let _ = rtt.add(&*h);
            }
        }
        s.unaccounted =
            signed(s.requests) - signed(s.responses) - signed(s.abandoned) - signed(s.in_flight);
        s.oldest_in_flight_ms = oldest_us as f64 / 1e3;
        s.errors_by_code = codes
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(code, n)| (code_name(code), *n))
            .collect();
        let mut window = rtt.clone();
        // The histograms only grow, so the difference is this window's round trips.
        if window.subtract(&self.previous).is_ok() {
            s.window_responses = window.len();
            if !window.is_empty() {
                s.window_rtt_p50_ms = window.value_at_quantile(0.5) as f64 / 1e3;
                s.window_rtt_p99_ms = window.value_at_quantile(0.99) as f64 / 1e3;
                s.window_rtt_max_ms = window.max() as f64 / 1e3;
            }
        }
        self.previous = rtt;
        s
    }
}

fn signed(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}
