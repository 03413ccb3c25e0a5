//! The link's counters and histograms ([`LinkShared`]): relaxed atomics and small locked
//! histograms that the link writes and the status line, the report and the metrics read.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

use hdrhistogram::Histogram;

use super::{BATCH_HISTOGRAM_MAX, GRPC_CODES, HANDOFF_HISTOGRAM_MAX_NS, RTT_HISTOGRAM_MAX_US};

/// Counters of the link (relaxed atomics, read by the status line and the report).
#[derive(Debug, Default)]
pub struct LinkCounters {
    /// Requests sent.
    pub requests: AtomicU64,
    /// Responses received on a stream, whatever they carried (a chunk, a stale chunk, an in-band
    /// error, a protocol violation): with `abandoned_requests` and the request in flight, every
    /// request sent is accounted for (`requests = responses + abandoned_requests + in flight`).
    pub responses: AtomicU64,
    /// Requests in flight when their session ended without their response (the stream broke, the
    /// server closed it, no response in time, or the link shut down).
    pub abandoned_requests: AtomicU64,
    /// Session-clock time at which the request now in flight was sent, µs plus 1 (0: none in flight).
    pub in_flight_since_us: AtomicU64,
    /// Chunks received and handed to the tick (inferences).
    pub inferences: AtomicU64,
    /// Chunks dropped because u_sw was past their end.
    pub stale_responses: AtomicU64,
    /// Responses carrying an error in place of control points.
    pub error_responses: AtomicU64,
    /// Responses that broke the protocol (wrong id, shape, non-finite values, points out of range).
    pub invalid_responses: AtomicU64,
    /// Of those, responses with a control point outside the (widened) action range of the spec.
    pub refused_out_of_range: AtomicU64,
    /// CCR refits that could not be solved (the raw chunk was used).
    pub ccr_fallbacks: AtomicU64,
    /// Plans published after their start tick had already begun.
    pub late_plans: AtomicU64,
    /// Sessions re-established after a break.
    pub reconnects: AtomicU64,
    /// Failed connection attempts.
    pub connect_failures: AtomicU64,
    /// Sessions that ended (stream error, close, timeout).
    pub stream_breaks: AtomicU64,
    /// Sessions that ended because no response came within the stale horizon.
    pub response_timeouts: AtomicU64,
    /// Reconnects refused because the model's contract changed.
    pub spec_mismatches: AtomicU64,
    /// Whether a session is up.
    pub connected: AtomicBool,
    /// Bits of the largest CCR max-abs residual seen (f64).
    pub ccr_max_residual_bits: AtomicU64,
    /// Sessions established on another replica than the previous session's.
    pub failovers: AtomicU64,
    /// Sessions replaced because the server flagged `stream_ending` (its maximum connection age):
    /// the next one was opened before the old one ended, on the least-loaded replica (not counted
    /// as reconnects, breaks or failovers).
    pub rebalances: AtomicU64,
    /// Errors by gRPC status code (index = code): failed calls, broken streams and in-band refusals.
    pub grpc_errors: [AtomicU64; GRPC_CODES],
    /// In-band refusals by the server (the `error_responses`), by gRPC status code (index = code;
    /// out-of-range codes count as UNKNOWN).
    pub refused_by_code: [AtomicU64; GRPC_CODES],
    /// Async mode: fresh observations not sent because the server's advised interval had not passed
    /// since the last request (server-advised pacing), while the plan had time left.
    pub paced_requests: AtomicU64,
    /// The interval the server advised in its last response, ms (0: none).
    pub advised_interval_ms: AtomicU32,
    /// Chunks taken over whose round trip was within [`LinkShared::on_time_limit`] (all of them when
    /// no limit is set): what a load test counts as served.
    pub plans_on_time: AtomicU64,
}

impl LinkCounters {
    /// Marks `t_sent` (session clock) as the send time of the request now in flight.
    pub(super) fn sent(&self, t_sent: Duration) {
        let us = u64::try_from(t_sent.as_micros()).unwrap_or(u64::MAX - 1);
        self.in_flight_since_us.store(us + 1, Ordering::Relaxed);
    }

    /// The request in flight is over without a response: counted as abandoned (nothing if none was).
    pub(super) fn abandon(&self) {
        if self.in_flight_since_us.swap(0, Ordering::Relaxed) != 0 {
            self.abandoned_requests.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Counts an error with gRPC status `code` (out-of-range codes count as UNKNOWN).
    pub fn count_grpc_error(&self, code: i32) {
        let index = usize::try_from(code)
            .ok()
            .filter(|&c| c < GRPC_CODES)
            .unwrap_or(tonic::Code::Unknown as usize);
        self.grpc_errors[index].fetch_add(1, Ordering::Relaxed);
    }
}

/// What the link shares with the session: counters and the round-trip histogram.
#[derive(Debug)]
pub struct LinkShared {
    /// Counters.
    pub counters: LinkCounters,
    /// Round trips, µs (written once per response, read by the status line and report).
    pub round_trip_us: Mutex<Histogram<u64>>,
    /// The same round trips in seconds, for the metrics endpoint.
    pub round_trip_seconds: prometheus_client::metrics::histogram::Histogram,
    /// Time from a response's arrival to its plan being published (decode, snapshot, merge, swap), ns.
    pub handoff_ns: Mutex<Histogram<u64>>,
    /// Server batch size of every response that reported its timings.
    pub batch_sizes: Mutex<Histogram<u64>>,
    /// Why the last session ended or the last connection failed (for the report's error).
    pub last_break: Mutex<Option<String>>,
    /// Longest round trip of a chunk counted in `plans_on_time`, µs (`u64::MAX`: no limit).
    pub(super) on_time_limit_us: AtomicU64,
}

impl LinkShared {
    /// Fresh counters.
    pub fn new() -> Self {
        #[allow(clippy::expect_used)]
        // constant bounds (1 <= 2 * 1 <= max, 3 digits) that cannot fail
        let hist =
            Histogram::new_with_bounds(1, RTT_HISTOGRAM_MAX_US, 3).expect("valid histogram bounds");
        #[allow(clippy::expect_used)] // constant bounds that cannot fail, as above
        let handoff = Histogram::new_with_bounds(1, HANDOFF_HISTOGRAM_MAX_NS, 3)
            .expect("valid histogram bounds");
        #[allow(clippy::expect_used)] // constant bounds that cannot fail, as above
        let batches =
            Histogram::new_with_bounds(1, BATCH_HISTOGRAM_MAX, 3).expect("valid histogram bounds");
        Self {
            counters: LinkCounters::default(),
            round_trip_us: Mutex::new(hist),
            round_trip_seconds: crate::histograms::round_trip(),
            handoff_ns: Mutex::new(handoff),
            batch_sizes: Mutex::new(batches),
            last_break: Mutex::new(None),
            on_time_limit_us: AtomicU64::new(u64::MAX),
        }
    }

    /// Fresh counters that count a chunk in `plans_on_time` only when its round trip is at most
    /// `limit` (a load test's round-trip budget).
    pub fn with_on_time_limit(limit: Duration) -> Self {
        let shared = Self::new();
        let us = u64::try_from(limit.as_micros()).unwrap_or(u64::MAX);
        shared.on_time_limit_us.store(us, Ordering::Relaxed);
        shared
    }

    /// The round trip a chunk must not exceed to count in `plans_on_time` (`None`: no limit).
    pub fn on_time_limit(&self) -> Option<Duration> {
        match self.on_time_limit_us.load(Ordering::Relaxed) {
            u64::MAX => None,
            us => Some(Duration::from_micros(us)),
        }
    }

    /// Remembers why the link broke (the newest cause wins).
    pub fn record_break(&self, cause: String) {
        if let Ok(mut last) = self.last_break.lock() {
            *last = Some(cause);
        }
    }

    /// The newest break cause, if any.
    pub fn last_break(&self) -> Option<String> {
        self.last_break.lock().ok().and_then(|l| l.clone())
    }

    /// (p50, p99, max) round trip in ms, `None` before the first response.
    pub fn round_trip_ms(&self) -> Option<(f64, f64, f64)> {
        let h = self.round_trip_us.lock().ok()?;
        if h.is_empty() {
            return None;
        }
        Some((
            h.value_at_quantile(0.5) as f64 / 1e3,
            h.value_at_quantile(0.99) as f64 / 1e3,
            h.max() as f64 / 1e3,
        ))
    }
}

impl Default for LinkShared {
    fn default() -> Self {
        Self::new()
    }
}
