//! Server-advised pacing: the chunk interval each stream can be served at, from what the batcher
//! measures, sent in `PredictResponse.advised_interval_ms` while the server is loaded.
//!
//! A robot in async mode asks again as soon as its chunk arrives, so a fleet the workers cannot keep
//! up with fills the queue and every round trip grows (it degrades by latency). The paper's results
//! show async + CCR succeeding as often down to a few chunks per second, so a loaded server should
//! rather share its throughput by rate: it advises every stream the interval at which the streams
//! that are open would load the workers to [`TARGET_UTILISATION`], and a client that honours the
//! advice waits that long between requests (never so long that its queued chunk runs out).
//!
//! The estimator ([`PacingEstimator`]) is a plain struct fed once per executed batch group with its
//! size, service time and queue waits, on an injected clock, and tested with exact numbers. Every
//! [`WINDOW`] it estimates the workers' capacity in chunks per second when busy (chunks per second
//! of busy worker time, times the workers; smoothed), and from it the interval
//! `open_streams / (TARGET_UTILISATION * capacity)`. Hysteresis: advice starts only under load (the
//! workers [`LOADED_UTILISATION`] busy, the mean batch at [`LOADED_BATCH_FRACTION`] of its cap, or
//! requests waiting longer than a batch takes) and when the interval is over one control period;
//! it stops when the interval falls under [`RELEASE_FRACTION`] of a period; in between it changes
//! only by more than [`DEAD_BAND`]. It is bounded to `[min_interval, max_interval]`.
//! [`Pacing`] wraps it for the workers (a mutex taken once per batch) and the service (one atomic
//! read per response) and keeps the `abp_advised_interval_seconds` gauge.

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

use prometheus_client::metrics::gauge::Gauge;

/// How long the estimator measures before it revises the advice.
pub const WINDOW: Duration = Duration::from_millis(500);
/// Share of the workers' capacity the advised interval aims to use: room for bursts and for the
/// streams' phases to line up.
pub const TARGET_UTILISATION: f64 = 0.8;
/// Busy share of the workers from which the server counts as loaded.
pub const LOADED_UTILISATION: f64 = 0.85;
/// Mean batch size, as a share of the largest batch, from which the server counts as loaded.
pub const LOADED_BATCH_FRACTION: f64 = 0.75;
/// Advice stops when the interval needed falls under this share of the minimum interval (one
/// control period): the fleet then fits unpaced with room to spare.
pub const RELEASE_FRACTION: f64 = 0.7;
/// Relative change below which the advice in effect is kept (no flapping on noise).
pub const DEAD_BAND: f64 = 0.1;
/// Weight of a new window's capacity in the smoothed capacity.
pub const CAPACITY_SMOOTHING: f64 = 0.5;
/// Default longest interval advised, in milliseconds: 3.3 chunks per second, above the lowest rate
/// (3 chunks per second) at which the paper's async + CCR still succeeded 100 in 100 on the dynamic
/// turntable, with room for a robot that can only ask at its ticks.
pub const DEFAULT_MAX_INTERVAL_MS: f64 = 300.0;

/// The estimator's fixed settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PacingConfig {
    /// Shortest interval advised: one control period of the served model (a client never asks
    /// more often than it ticks).
    pub min_interval: Duration,
    /// Longest interval advised.
    pub max_interval: Duration,
    /// Batch worker threads.
    pub workers: usize,
    /// Most requests in one batch.
    pub max_batch: usize,
}

/// One executed batch group, as the worker saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchSample {
    /// When the batch finished.
    pub at: Instant,
    /// Requests in it.
    pub size: usize,
    /// From the batch's start to its end.
    pub service: Duration,
    /// Sum of its requests' queue waits.
    pub queue_wait_sum: Duration,
}

/// What one window measured (kept for the tests and the log line).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowFigures {
    /// Busy share of the workers over the window.
    pub utilisation: f64,
    /// Smoothed capacity when busy, chunks per second over all workers.
    pub capacity_per_s: f64,
    /// The interval the open streams need, seconds (before the bounds).
    pub needed_s: f64,
    /// Whether the window counted as loaded.
    pub loaded: bool,
}

/// Turns batch samples into an advised interval (see the module doc).
#[derive(Debug, Clone)]
pub struct PacingEstimator {
    config: PacingConfig,
    window_start: Instant,
    busy: Duration,
    chunks: u64,
    batches: u64,
    queue_wait_sum: Duration,
    capacity_per_s: Option<f64>,
    advised_ms: u32,
}

impl PacingEstimator {
    /// An estimator with nothing measured and no advice, its first window opening at `start`.
    pub fn new(config: PacingConfig, start: Instant) -> Self {
        Self {
            config,
            window_start: start,
            busy: Duration::ZERO,
            chunks: 0,
            batches: 0,
            queue_wait_sum: Duration::ZERO,
            capacity_per_s: None,
            advised_ms: 0,
        }
    }

    /// The advice in effect, ms (0: none).
    pub fn advised_ms(&self) -> u32 {
        self.advised_ms
    }

    /// Adds a batch; when it closes a window, revises the advice for `open_streams` streams and
    /// returns that window's figures.
    pub fn record(&mut self, sample: BatchSample, open_streams: usize) -> Option<WindowFigures> {
        let start = self.window_start;
        self.busy += sample.service;
        self.chunks += sample.size as u64;
        self.batches += 1;
        self.queue_wait_sum += sample.queue_wait_sum;
        let elapsed = sample.at.saturating_duration_since(start);
        if elapsed < WINDOW {
            return None;
        }
        let figures = self.close_window(elapsed, open_streams);
        self.window_start = sample.at;
        self.busy = Duration::ZERO;
        self.chunks = 0;
        self.batches = 0;
        self.queue_wait_sum = Duration::ZERO;
        figures
    }

    fn close_window(&mut self, elapsed: Duration, open_streams: usize) -> Option<WindowFigures> {
        let busy_s = self.busy.as_secs_f64();
        if self.chunks == 0 || busy_s <= 0.0 {
            return None;
        }
        let workers = self.config.workers.max(1) as f64;
        let utilisation = busy_s / (elapsed.as_secs_f64() * workers);
        let measured = self.chunks as f64 / busy_s * workers;
        let capacity_per_s = match self.capacity_per_s {
            Some(c) => c + CAPACITY_SMOOTHING * (measured - c),
            None => measured,
        };
        self.capacity_per_s = Some(capacity_per_s);
        let mean_batch = self.chunks as f64 / self.batches as f64;
        let mean_wait_s = self.queue_wait_sum.as_secs_f64() / self.chunks as f64;
        let mean_service_s = busy_s / self.batches as f64;
        let loaded = utilisation >= LOADED_UTILISATION
            || mean_batch >= LOADED_BATCH_FRACTION * self.config.max_batch.max(1) as f64
            || mean_wait_s >= mean_service_s;
        let needed_s = open_streams as f64 / (TARGET_UTILISATION * capacity_per_s);
        let min_s = self.config.min_interval.as_secs_f64();
        let bounded_ms = |s: f64| {
            let ms = s.clamp(min_s, self.config.max_interval.as_secs_f64().max(min_s)) * 1e3;
            (ms.round() as u32).max(1)
        };
        if self.advised_ms == 0 {
            if loaded && needed_s > min_s {
                self.advised_ms = bounded_ms(needed_s);
            }
        } else if needed_s < RELEASE_FRACTION * min_s {
            self.advised_ms = 0;
        } else {
            let next = bounded_ms(needed_s);
            let current = f64::from(self.advised_ms);
            if (f64::from(next) - current).abs() > DEAD_BAND * current {
                self.advised_ms = next;
            }
        }
        Some(WindowFigures {
            utilisation,
            capacity_per_s,
            needed_s,
            loaded,
        })
    }
}

/// The estimator shared by the workers and the service, with the advice in an atomic and a gauge.
#[derive(Debug)]
pub struct Pacing {
    estimator: Mutex<PacingEstimator>,
    advised_ms: AtomicU32,
    gauge: Gauge<f64, std::sync::atomic::AtomicU64>,
}

impl Pacing {
    /// Pacing with `config` from `start`, publishing the advice in `gauge` (seconds; 0: none).
    pub fn new(
        config: PacingConfig,
        start: Instant,
        gauge: Gauge<f64, std::sync::atomic::AtomicU64>,
    ) -> Self {
        gauge.set(0.0);
        Self {
            estimator: Mutex::new(PacingEstimator::new(config, start)),
            advised_ms: AtomicU32::new(0),
            gauge,
        }
    }

    /// A worker finished a batch group; `open_streams` streams are open.
    pub fn record(&self, sample: BatchSample, open_streams: usize) {
        let mut estimator = self
            .estimator
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let before = estimator.advised_ms();
        let figures = estimator.record(sample, open_streams);
        let after = estimator.advised_ms();
        drop(estimator);
        if after != before {
            self.advised_ms.store(after, Ordering::Relaxed);
            self.gauge.set(f64::from(after) / 1e3);
            if let Some(f) = figures {
                tracing::info!(
                    advised_interval_ms = after,
                    open_streams,
                    utilisation = f.utilisation,
                    capacity_per_s = f.capacity_per_s,
                    "pacing advice changed"
                );
            }
        }
    }

    /// The interval to advise in the next response, ms (0: none).
    pub fn advised_ms(&self) -> u32 {
        self.advised_ms.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> PacingConfig {
        PacingConfig {
            min_interval: Duration::from_micros(33_333),
            max_interval: Duration::from_millis(333),
            workers: 2,
            max_batch: 16,
        }
    }

    /// Exactly one window from `start`: `n` batches per worker of `size` requests taking
    /// `service_ms`, each request having waited `wait_ms`, evenly spaced so that worker A's last one
    /// ends at `start + WINDOW` (worker B's end 1 ms before A's). Returns the window's figures.
    fn window(
        record: &mut dyn FnMut(BatchSample) -> Option<WindowFigures>,
        start: Instant,
        n: u32,
        size: usize,
        service_ms: u64,
        wait_ms: u64,
    ) -> Option<WindowFigures> {
        let mut closed = None;
        for k in 1..=n {
            let a_end = start + WINDOW * k / n;
            for at in [a_end - Duration::from_millis(1), a_end] {
                let f = record(BatchSample {
                    at,
                    size,
                    service: Duration::from_millis(service_ms),
                    queue_wait_sum: Duration::from_millis(wait_ms * size as u64),
                });
                assert!(closed.is_none(), "the window closed early");
                closed = f;
            }
        }
        closed
    }

    /// Runs windows of (streams, n, size, service_ms, wait_ms) one after another.
    fn run(
        e: &mut PacingEstimator,
        t0: Instant,
        windows: &[(usize, u32, usize, u64, u64)],
    ) -> Vec<WindowFigures> {
        windows
            .iter()
            .enumerate()
            .map(|(i, &(streams, n, size, service, wait))| {
                let start = t0 + WINDOW * i as u32;
                window(&mut |s| e.record(s, streams), start, n, size, service, wait)
                    .expect("each window closes on its last batch")
            })
            .collect()
    }

    #[test]
    fn an_idle_server_advises_nothing() {
        let t0 = Instant::now();
        let mut e = PacingEstimator::new(config(), t0);
        // 5 batches of 1 in 10 ms per worker and window: 10 % busy; 200 chunks/s when busy.
        for f in run(&mut e, t0, &[(1, 5, 1, 10, 0); 4]) {
            assert!(!f.loaded, "{f:?}");
            assert!((f.utilisation - 0.1).abs() < 1e-9, "{f:?}");
            assert!((f.capacity_per_s - 200.0).abs() < 1e-9, "{f:?}");
            assert_eq!(e.advised_ms(), 0);
        }
    }

    #[test]
    fn a_saturated_server_advises_the_interval_its_capacity_sustains() {
        let t0 = Instant::now();
        // Full batches of 16 in 50 ms, 10 per worker and window: 100 % busy, capacity
        // 2 * 16 / 0.050 = 640 chunks/s; 320 streams need 320 / (0.8 * 640) = 625 ms: bounded to 333.
        let mut e = PacingEstimator::new(config(), t0);
        let f = run(&mut e, t0, &[(320, 10, 16, 50, 50)])[0];
        assert!(f.loaded);
        assert!((f.utilisation - 1.0).abs() < 1e-9, "{f:?}");
        assert!((f.capacity_per_s - 640.0).abs() < 1e-9, "{f:?}");
        assert!((f.needed_s - 0.625).abs() < 1e-9, "{f:?}");
        assert_eq!(e.advised_ms(), 333);
        // 128 streams: 128 / 512 = 250 ms, inside the bounds.
        let mut e = PacingEstimator::new(config(), t0);
        run(&mut e, t0, &[(128, 10, 16, 50, 50)]);
        assert_eq!(e.advised_ms(), 250);
        // 8 streams on the same saturated workers need 15.6 ms, under one period: no advice.
        let mut e = PacingEstimator::new(config(), t0);
        run(&mut e, t0, &[(8, 10, 16, 50, 50)]);
        assert_eq!(e.advised_ms(), 0);
    }

    #[test]
    fn advice_holds_inside_the_dead_band_and_follows_a_larger_change() {
        let t0 = Instant::now();
        let mut e = PacingEstimator::new(config(), t0);
        let mut advised = Vec::new();
        // 250 ms; 135 streams need 263.7 ms (5.5 % off): kept; 150 need 293 ms (17 %): followed.
        for (i, streams) in [128, 135, 150].into_iter().enumerate() {
            let start = t0 + WINDOW * i as u32;
            window(&mut |s| e.record(s, streams), start, 10, 16, 50, 50).unwrap();
            advised.push(e.advised_ms());
        }
        assert_eq!(advised, [250, 250, 293]);
    }

    #[test]
    fn advice_stops_only_under_the_release_fraction_of_a_period() {
        let t0 = Instant::now();
        let mut e = PacingEstimator::new(config(), t0);
        // Saturated with 128 streams (250 ms); then paced, batches of 4 in 25 ms, 10 per worker: half
        // busy, 320 chunks/s measured, not loaded. The smoothed capacity goes 640, 480, 400, 360.
        let figures = run(
            &mut e,
            t0,
            &[
                (128, 10, 16, 50, 50),
                (20, 10, 4, 25, 0),
                (10, 10, 4, 25, 0),
                (5, 10, 4, 25, 0),
            ],
        );
        let capacities: Vec<f64> = figures.iter().map(|f| f.capacity_per_s).collect();
        assert_eq!(capacities, [640.0, 480.0, 400.0, 360.0]);
        assert!(
            figures[1..]
                .iter()
                .all(|f| !f.loaded && (f.utilisation - 0.5).abs() < 1e-9)
        );
        // Not loaded, yet still advised: 20 / (0.8 * 480) = 52 ms.
        let mut e = PacingEstimator::new(config(), t0);
        let advised: Vec<u32> = [
            (128, 10, 16, 50, 50),
            (20, 10, 4, 25, 0),
            (10, 10, 4, 25, 0),
            (5, 10, 4, 25, 0),
        ]
        .iter()
        .enumerate()
        .map(|(i, &(streams, n, size, service, wait))| {
            let start = t0 + WINDOW * i as u32;
            window(&mut |s| e.record(s, streams), start, n, size, service, wait).unwrap();
            e.advised_ms()
        })
        .collect();
        // 10 streams need 31.25 ms: under a period (33.3 ms) but over 0.7 of it: one period.
        // 5 streams need 17.4 ms < 23.3 ms: released.
        assert_eq!(advised, [250, 52, 33, 0]);
    }

    #[test]
    fn queue_wait_longer_than_a_batch_counts_as_load() {
        let t0 = Instant::now();
        let mut e = PacingEstimator::new(config(), t0);
        // Batches of 2 (under 75 % of 16) in 10 ms, 25 per worker: 50 % busy, but each request
        // waited 30 ms: loaded. Capacity 2 * 2 / 0.01 = 400 chunks/s; 40 streams need 125 ms.
        let f = run(&mut e, t0, &[(40, 25, 2, 10, 30)])[0];
        assert!(f.loaded && (f.utilisation - 0.5).abs() < 1e-9, "{f:?}");
        assert_eq!(e.advised_ms(), 125);
    }

    #[test]
    fn full_batches_count_as_load() {
        let t0 = Instant::now();
        let mut e = PacingEstimator::new(config(), t0);
        // Batches of 12 (75 % of 16) in 10 ms, 5 per worker: 10 % busy, no wait: loaded.
        // Capacity 2 * 12 / 0.01 = 2400 chunks/s; 960 streams need 960 / 1920 = 500 ms: 333.
        let f = run(&mut e, t0, &[(960, 5, 12, 10, 0)])[0];
        assert!(f.loaded, "{f:?}");
        assert_eq!(e.advised_ms(), 333);
    }

    #[test]
    fn the_shared_handle_publishes_the_advice_and_the_gauge() {
        let gauge = Gauge::<f64, std::sync::atomic::AtomicU64>::default();
        let t0 = Instant::now();
        let pacing = Pacing::new(config(), t0, gauge.clone());
        window(
            &mut |s| {
                pacing.record(s, 128);
                None
            },
            t0,
            10,
            16,
            50,
            50,
        );
        assert_eq!(pacing.advised_ms(), 250);
        assert!((gauge.get() - 0.25).abs() < 1e-12);
    }
}
