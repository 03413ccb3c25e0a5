//! The load test's results: totals, round-trip and batch-size quantiles (HdrHistogram), errors by gRPC
//! code, failovers, and stale and starved counts per robot; as JSON and as a table.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use hdrhistogram::Histogram;
use serde::Serialize;

/// Quantiles of a histogram.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Quantiles {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Mean.
    pub mean: f64,
}

impl Quantiles {
    /// Quantiles of `h`, each value divided by `scale` (e.g. µs to ms); zeros when empty.
    pub fn of(h: &Histogram<u64>, scale: f64) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            count: h.len(),
            p50: h.value_at_quantile(0.5) as f64 / scale,
            p90: h.value_at_quantile(0.9) as f64 / scale,
            p99: h.value_at_quantile(0.99) as f64 / scale,
            max: h.max() as f64 / scale,
            mean: h.mean() / scale,
        }
    }
}

/// One robot's figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RobotFigures {
    /// Robot index.
    pub robot: usize,
    /// Ticks run.
    pub ticks: u64,
    /// Requests sent.
    pub requests: u64,
    /// Chunks taken over (inferences).
    pub inferences: u64,
    /// Chunks dropped as stale.
    pub stale: u64,
    /// Ticks that held because the plan had run out.
    pub starved_ticks: u64,
    /// Longest run of consecutive starved ticks, ms.
    pub longest_starved_ms: f64,
    /// Seconds since the start of the test of the last chunk it took over (0: none).
    pub last_inference_s: f64,
    /// Sessions re-established.
    pub reconnects: u64,
    /// Sessions re-established on another replica.
    pub failovers: u64,
    /// Round trip p99, ms.
    pub round_trip_p99_ms: f64,
}

/// The result of one load test run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LoadReport {
    /// The servers, as given.
    pub servers: String,
    /// Model name and version.
    pub model: String,
    /// Robots run.
    pub robots: usize,
    /// Run length, s.
    pub duration_s: f64,
    /// Tick rate per robot, Hz.
    pub rate_hz: f64,
    /// Round-trip budget, ms.
    pub budget_ms: f64,
    /// Requests sent by all robots.
    pub requests: u64,
    /// Chunks taken over by all robots.
    pub inferences: u64,
    /// Requests per second over the run.
    pub requests_per_s: f64,
    /// Round trip of every response, ms.
    pub round_trip_ms: Quantiles,
    /// Server batch size of every response.
    pub batch_size: Quantiles,
    /// Errors by gRPC code name (failed calls, broken streams, in-band refusals).
    pub errors_by_code: BTreeMap<String, u64>,
    /// Streams that broke.
    pub stream_breaks: u64,
    /// Streams that went silent past the stale horizon.
    pub response_timeouts: u64,
    /// Failed connection attempts (every replica down at once).
    pub connect_failures: u64,
    /// Sessions re-established.
    pub reconnects: u64,
    /// Sessions re-established on another replica.
    pub failovers: u64,
    /// Stale chunks, all robots.
    pub stale: u64,
    /// Starved ticks, all robots.
    pub starved_ticks: u64,
    /// Longest starved hold of any robot, ms.
    pub longest_starved_ms: f64,
    /// Robots whose longest starved hold exceeded the budget.
    pub robots_starved_beyond_budget: usize,
    /// Robots that took over no chunk at all.
    pub robots_never_served: usize,
    /// Whether the run held: round trip p99 within the budget, no robot starved beyond it, no errors.
    pub holds: bool,
    /// Why it did not hold (empty when it did).
    pub failed_because: Vec<String>,
    /// Per robot.
    pub per_robot: Vec<RobotFigures>,
}

impl LoadReport {
    /// The summary table.
    pub fn table(&self) -> String {
        let mut t = String::new();
        let r = &self.round_trip_ms;
        let b = &self.batch_size;
        let _ = writeln!(
            t,
            "load test: {} robots at {} Hz for {:.1} s against {} ({})",
            self.robots, self.rate_hz, self.duration_s, self.servers, self.model
        );
        let _ = writeln!(t, "| figure | value |\n|---|---|");
        let _ = writeln!(
            t,
            "| requests/s | {:.1} ({} requests, {} chunks taken over) |",
            self.requests_per_s, self.requests, self.inferences
        );
        let _ = writeln!(
            t,
            "| round trip ms p50 / p90 / p99 / max | {:.2} / {:.2} / {:.2} / {:.2} (budget {:.1}) |",
            r.p50, r.p90, r.p99, r.max, self.budget_ms
        );
        let _ = writeln!(
            t,
            "| server batch size p50 / p90 / p99 / max / mean | {:.0} / {:.0} / {:.0} / {:.0} / {:.2} |",
            b.p50, b.p90, b.p99, b.max, b.mean
        );
        let errors = if self.errors_by_code.is_empty() {
            "none".to_owned()
        } else {
            self.errors_by_code
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let _ = writeln!(t, "| errors by code | {errors} |");
        let _ = writeln!(
            t,
            "| stream breaks / timeouts / connect failures | {} / {} / {} |",
            self.stream_breaks, self.response_timeouts, self.connect_failures
        );
        let _ = writeln!(
            t,
            "| reconnects / failovers | {} / {} |",
            self.reconnects, self.failovers
        );
        let _ = writeln!(
            t,
            "| stale chunks / starved ticks | {} / {} |",
            self.stale, self.starved_ticks
        );
        let _ = writeln!(
            t,
            "| longest starved hold | {:.0} ms; {} robots beyond the budget, {} never served |",
            self.longest_starved_ms, self.robots_starved_beyond_budget, self.robots_never_served
        );
        let verdict = if self.holds {
            "yes".to_owned()
        } else {
            format!("NO: {}", self.failed_because.join("; "))
        };
        let _ = writeln!(t, "| holds | {verdict} |");
        let worst: Vec<&RobotFigures> = {
            let mut v: Vec<&RobotFigures> = self
                .per_robot
                .iter()
                .filter(|f| f.stale > 0 || f.starved_ticks > 0)
                .collect();
            v.sort_by(|a, b| {
                b.starved_ticks
                    .cmp(&a.starved_ticks)
                    .then(b.stale.cmp(&a.stale))
            });
            v.truncate(8);
            v
        };
        if !worst.is_empty() {
            let _ = writeln!(
                t,
                "robots with stale or starved ticks (worst {}):",
                worst.len()
            );
            for f in worst {
                let _ = writeln!(
                    t,
                    "  robot {:4}: stale {:4}  starved {:5}  longest hold {:6.0} ms  failovers {}",
                    f.robot, f.stale, f.starved_ticks, f.longest_starved_ms, f.failovers
                );
            }
        }
        t
    }
}

/// One step of `--find-capacity`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapacityStep {
    /// Robots run.
    pub robots: usize,
    /// Round trip p99, ms.
    pub round_trip_p99_ms: f64,
    /// Requests per second.
    pub requests_per_s: f64,
    /// Mean server batch size.
    pub batch_size_mean: f64,
    /// Whether it held.
    pub holds: bool,
    /// Why it did not hold.
    pub failed_because: Vec<String>,
}

/// The result of `--find-capacity`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapacityReport {
    /// The round-trip budget, ms.
    pub budget_ms: f64,
    /// The largest robot count that held (0: not even the first step).
    pub capacity_robots: usize,
    /// Whether the search hit the largest count allowed without failing.
    pub capped: bool,
    /// Every step, in order.
    pub steps: Vec<CapacityStep>,
    /// The report of the largest count that held.
    pub best: Option<LoadReport>,
}
