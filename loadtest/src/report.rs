//! The load test's results: the measured window's demand, service, refusals, starvation and CPU use
//! with the verdict of [`crate::rule`]; whole-run totals, round-trip and batch-size quantiles
//! (HdrHistogram), errors by gRPC code, failovers, and stale and starved counts per robot; as JSON and
//! as a table.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::rule::{CpuUse, Limit, MIN_SERVED_PERCENT};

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
    /// Requests demanded in the measured window (one per tick period).
    pub demanded: u64,
    /// Of those, served: chunks taken over within the budget (capped at `demanded`).
    pub served: u64,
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
    /// Sessions moved to the least-loaded replica when the server asked (its maximum connection age).
    pub rebalances: u64,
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
    /// Where the camera frames came from ([`crate::frames`]; no images for a model without cameras).
    pub frames: String,
    /// How they went on the wire (`jpeg`, `rgb8`).
    pub frame_encoding: String,
    /// Images each request carried (one per camera of the spec).
    pub images_per_request: usize,
    /// Mean bytes of images per request sent (all cameras together).
    pub image_bytes_per_request: f64,
    /// Ticks whose observation a robot held back because an image was missing or too old (whole run;
    /// the start-up's wait for the first frames included).
    pub stale_image_ticks: u64,
    /// Robots run.
    pub robots: usize,
    /// Run length including the ramp and the warm-up, s.
    pub duration_s: f64,
    /// Length of the measured window, s.
    pub window_s: f64,
    /// Tick rate per robot, Hz.
    pub rate_hz: f64,
    /// Round-trip budget, ms.
    pub budget_ms: f64,
    /// Requests demanded in the window: one per robot per tick period ([`crate::rule`]).
    pub demanded: u64,
    /// Requests served in the window: chunks taken over within the budget.
    pub served: u64,
    /// `served / demanded`, per cent.
    pub served_percent: f64,
    /// Requests refused with RESOURCE_EXHAUSTED in the window (the server's queue was full).
    pub refused: u64,
    /// Chunks taken over in the window with a round trip over the budget.
    pub over_budget: u64,
    /// Longest run of ticks with no usable chunk of any robot in the window, ticks.
    pub longest_unserved_ticks: u64,
    /// The same, ms.
    pub longest_unserved_ms: f64,
    /// One chunk's horizon in ticks: the longest run of unserved ticks allowed.
    pub chunk_ticks: u64,
    /// CPU use over the window (`None`: unknown, see `cpu_unknown_because`).
    pub cpu: Option<CpuUse>,
    /// Why the CPU use is unknown.
    pub cpu_unknown_because: Option<String>,
    /// The first limit reached (`None` when the run held).
    pub limit: Option<Limit>,
    /// Every limit reached, in order.
    pub limits: Vec<Limit>,
    /// Requests sent by all robots (whole run).
    pub requests: u64,
    /// Responses received, whatever they carried (chunks, stale chunks, in-band errors, violations).
    pub responses: u64,
    /// Requests whose session ended before their response (broken stream, timeout, shutdown).
    pub abandoned_requests: u64,
    /// Requests neither answered nor abandoned once the robots stopped (must be 0).
    pub lost_requests: u64,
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
    /// Sessions moved to the least-loaded replica when the server asked, all robots.
    pub rebalances: u64,
    /// Fresh observations the robots did not send because of the server's advised interval.
    pub paced_requests: u64,
    /// Largest interval the server advised in any robot's last response, ms (0: none).
    pub advised_interval_ms_max: u32,
    /// Chunks per second each robot demanded (the tick rate, or the paced demand).
    pub demand_rate_hz: f64,
    /// Chunks taken over within the budget per robot per second in the window (not capped at the
    /// demand).
    pub served_chunks_per_robot_s: f64,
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
    /// Whether the run held: at least 99 % of the demanded requests served, no robot starved longer
    /// than one chunk (in the window).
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
        if self.images_per_request > 0 {
            let _ = writeln!(
                t,
                "| images | {} a request, {:.0} bytes a request ({}, {}); {} ticks held back for a missing or old image |",
                self.images_per_request,
                self.image_bytes_per_request,
                self.frame_encoding,
                self.frames,
                self.stale_image_ticks
            );
        }
        let _ = writeln!(
            t,
            "| served / demanded (window {:.1} s) | {} / {} = **{:.2} %** (holds from {MIN_SERVED_PERCENT} %; {} refused, {} over the budget) |",
            self.window_s,
            self.served,
            self.demanded,
            self.served_percent,
            self.refused,
            self.over_budget
        );
        let _ = writeln!(
            t,
            "| longest unserved run (window) | {} ticks = {:.0} ms (one chunk: {} ticks) |",
            self.longest_unserved_ticks, self.longest_unserved_ms, self.chunk_ticks
        );
        let _ = writeln!(t, "| CPU (window) | {} |", self.cpu_text());
        let limits = if self.limits.is_empty() {
            "none".to_owned()
        } else {
            self.limits
                .iter()
                .map(|l| l.name())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let _ = writeln!(t, "| limits reached | {limits} |");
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
        let _ = writeln!(t, "| rebalances | {} |", self.rebalances);
        let _ = writeln!(
            t,
            "| pacing: advised (largest, last responses) / paced opportunities / served chunks per robot-s (demand) | {} ms / {} / {:.2} ({:.2}) |",
            self.advised_interval_ms_max,
            self.paced_requests,
            self.served_chunks_per_robot_s,
            self.demand_rate_hz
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

impl LoadReport {
    /// CPU use in words: the server's cores busy (and as a share of its cores), the load tester's.
    pub fn cpu_text(&self) -> String {
        match &self.cpu {
            Some(c) => cpu_words(c),
            None => format!(
                "unknown ({})",
                self.cpu_unknown_because
                    .as_deref()
                    .unwrap_or("not measured")
            ),
        }
    }
}

fn cpu_words(c: &CpuUse) -> String {
    let share = c.server_fraction().map_or(String::new(), |f| {
        format!(
            " = {:.0} % of its {:.0}",
            100.0 * f,
            c.server_cores.unwrap_or(0.0)
        )
    });
    let all = c.host_busy_fraction.map_or(String::new(), |f| {
        format!(", host {:.0} % busy with every process", 100.0 * f)
    });
    let host = if c.shared_host {
        format!(
            "; load tester {:.2} on the same {:.0}-core host ({:.0} % together{all})",
            c.loadtest_cores_busy,
            c.host_cores,
            100.0 * (c.server_cores_busy + c.loadtest_cores_busy) / c.host_cores.max(1.0)
        )
    } else {
        format!("; load tester {:.2}{all}", c.loadtest_cores_busy)
    };
    format!("server {:.2} cores busy{share}{host}", c.server_cores_busy)
}

/// One step of `--find-capacity`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapacityStep {
    /// Robots run.
    pub robots: usize,
    /// Requests demanded in the window.
    pub demanded: u64,
    /// Requests served in the window.
    pub served: u64,
    /// `served / demanded`, per cent.
    pub served_percent: f64,
    /// Round trip p50, ms.
    pub round_trip_p50_ms: f64,
    /// Round trip p99, ms.
    pub round_trip_p99_ms: f64,
    /// CPU use over the window (`None`: unknown).
    pub cpu: Option<CpuUse>,
    /// Requests refused with RESOURCE_EXHAUSTED in the window.
    pub refused: u64,
    /// Longest run of unserved ticks of any robot in the window, ms.
    pub longest_unserved_ms: f64,
    /// The first limit reached (`None` when it held).
    pub limit: Option<Limit>,
    /// Requests per second.
    pub requests_per_s: f64,
    /// Mean server batch size.
    pub batch_size_mean: f64,
    /// Images each request carried.
    pub images_per_request: usize,
    /// Mean bytes of images per request.
    pub image_bytes_per_request: f64,
    /// Largest interval the server advised in any robot's last response, ms (0: none).
    pub advised_interval_ms: u32,
    /// Served chunks per robot per second in the window.
    pub served_chunks_per_robot_s: f64,
    /// Whether it held.
    pub holds: bool,
    /// Why it did not hold.
    pub failed_because: Vec<String>,
}

impl CapacityStep {
    /// The step's figures from its run.
    pub fn of(r: &LoadReport) -> Self {
        Self {
            robots: r.robots,
            demanded: r.demanded,
            served: r.served,
            served_percent: r.served_percent,
            round_trip_p50_ms: r.round_trip_ms.p50,
            round_trip_p99_ms: r.round_trip_ms.p99,
            images_per_request: r.images_per_request,
            image_bytes_per_request: r.image_bytes_per_request,
            cpu: r.cpu,
            refused: r.refused,
            longest_unserved_ms: r.longest_unserved_ms,
            limit: r.limit,
            requests_per_s: r.requests_per_s,
            batch_size_mean: r.batch_size.mean,
            advised_interval_ms: r.advised_interval_ms_max,
            served_chunks_per_robot_s: r.served_chunks_per_robot_s,
            holds: r.holds,
            failed_because: r.failed_because.clone(),
        }
    }

    /// The server's CPU as `cores busy (share %)`, or `unknown`.
    pub fn cpu_cell(&self) -> String {
        match &self.cpu {
            None => "unknown".to_owned(),
            Some(c) => {
                let share = c
                    .server_fraction()
                    .map_or(String::new(), |f| format!(" ({:.0} %)", 100.0 * f));
                let host = match (c.shared_host, c.host_busy_fraction) {
                    (true, Some(f)) => format!("; host {:.0} %", 100.0 * f),
                    _ => String::new(),
                };
                format!("{:.2}{share}{host}", c.server_cores_busy)
            }
        }
    }

    /// One line of the progress output.
    pub fn line(&self) -> String {
        format!(
            "{:5} robots: served {}/{} = {:6.2} % ({:.2} chunks/robot-s, advised {} ms), rtt p50/p99 {:.2}/{:.2} ms, server CPU {}, refused {}, longest unserved {:.0} ms: {}",
            self.robots,
            self.served,
            self.demanded,
            self.served_percent,
            self.served_chunks_per_robot_s,
            self.advised_interval_ms,
            self.round_trip_p50_ms,
            self.round_trip_p99_ms,
            self.cpu_cell(),
            self.refused,
            self.longest_unserved_ms,
            if self.holds {
                "holds".to_owned()
            } else {
                format!(
                    "does not hold ({}; limit {})",
                    self.failed_because.join("; "),
                    self.limit.map_or("none", Limit::name)
                )
            }
        )
    }
}

/// The result of `--find-capacity`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapacityReport {
    /// The round-trip budget, ms.
    pub budget_ms: f64,
    /// The first limit reached: that of the smallest robot count that did not hold.
    pub first_limit: Option<Limit>,
    /// That robot count.
    pub first_limit_at_robots: Option<usize>,
    /// The largest robot count that held (0: not even the first step).
    pub capacity_robots: usize,
    /// Whether the search hit the largest count allowed without failing.
    pub capped: bool,
    /// Every step, in order.
    pub steps: Vec<CapacityStep>,
    /// The report of the largest count that held.
    pub best: Option<LoadReport>,
}

impl CapacityReport {
    /// Every step as a Markdown table, by robot count.
    pub fn steps_table(&self) -> String {
        let mut steps: Vec<&CapacityStep> = self.steps.iter().collect();
        steps.sort_by_key(|s| s.robots);
        let mut t = String::from(
            "| robots | served / demanded | chunks / robot-s | advised ms | rtt p50 / p99 ms | server CPU cores (share; shared host busy) | refused | longest unserved ms | holds | limit |\n|---:|---:|---:|---:|---:|---:|---:|---:|---|---|\n",
        );
        for s in steps {
            let _ = writeln!(
                t,
                "| {} | {} / {} = {:.2} % | {:.2} | {} | {:.2} / {:.2} | {} | {} | {:.0} | {} | {} |",
                s.robots,
                s.served,
                s.demanded,
                s.served_percent,
                s.served_chunks_per_robot_s,
                s.advised_interval_ms,
                s.round_trip_p50_ms,
                s.round_trip_p99_ms,
                s.cpu_cell(),
                s.refused,
                s.longest_unserved_ms,
                if s.holds { "yes" } else { "no" },
                s.limit.map_or("—", Limit::name)
            );
        }
        t
    }
}
