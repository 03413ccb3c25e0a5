//! Prometheus metrics of a run, served by `abp-client run --metrics ADDR` at `GET /metrics` (the
//! server's `prometheus-client` crate, naming rules and bounded endpoint, `abp_metrics_http`; every
//! family of the run is `abp_client_*`, counters end in `_total`, durations are `_seconds`
//! histograms with a `# UNIT`). Each scrape is answered in OpenMetrics or the classic text format,
//! as its `Accept` header asks; besides the run's families it carries the conventional `process_*`
//! series (CPU time, memory, file descriptors, start time) and `abp_build_info{binary="abp-client"}`
//! ([`abp_metrics_http::process`], [`abp_metrics_http::BuildInfo`]).
//!
//! Nothing here runs on the control tick. Each figure is kept where it already happens, by the thread
//! it happens on, and read at scrape time:
//! - tick counters (ticks, holds, missed deadlines, limited ticks): the tick's relaxed atomics
//!   ([`crate::control::LiveStats`]), the same the report reads;
//! - the tick period error histogram and the safety interventions per joint and kind: the recorder
//!   thread, from the tick records it drains ([`crate::recorder::TickTelemetry`]);
//! - round trips, dropped and refused responses, reconnects: the link task
//!   ([`crate::link::LinkShared`]);
//! - image ages and withheld images per camera: the link, when it assembles an observation
//!   ([`crate::link::images::ImageTelemetry`]).
//!
//! The values at the end of a run are therefore the report's own (`--report`), figure for figure.
//! Every labelled family carries every label value known at the start (all reasons, every joint x
//! kind, every camera of the model), at zero until something happens.
//!
//! - [`labels`]: the label values known before the run;
//! - [`collect`]: the families, encoded from the run's telemetry at each scrape;
//! - [`serve`]: the bounded HTTP endpoint on its own thread.

pub mod collect;
pub mod labels;
pub mod serve;

use std::sync::Arc;

use abp_metrics_http::process::ProcessCollector;
use abp_metrics_http::{BuildInfo, Format};
use prometheus_client::registry::Registry;

use crate::control::LiveStats;
use crate::link::LinkShared;
use crate::link::images::ImageTelemetry;
use crate::recorder::TickTelemetry;

pub use serve::{MetricsError, MetricsServer};

/// Prefix of every family (`abp_client_ticks_total`, ...).
pub const PREFIX: &str = "abp_client";
/// `abp_build_info` of this binary.
pub const BUILD_INFO: BuildInfo = BuildInfo {
    binary: "abp-client",
    version: env!("CARGO_PKG_VERSION"),
};
/// Stdout prefix of the line with which `abp-client run` announces the bound metrics address (as
/// the server's `abp-server: metrics listening on `).
pub const METRICS_ADDR_LINE: &str = "abp-client: metrics listening on ";

/// What identifies the run: the labels of `abp_client_info`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunInfo {
    /// Model name (the spec's).
    pub model: String,
    /// Model version (the spec's).
    pub model_version: String,
    /// Execution mode, `async` or `sync`.
    pub mode: String,
    /// Merge mode, e.g. `ccr`.
    pub merge: String,
}

/// The run's telemetry the families are read from: the structures its threads already update.
#[derive(Debug, Clone)]
pub struct MetricsSources {
    /// The `abp_client_info` labels.
    pub info: RunInfo,
    /// The `joint` label values: the robot's joint names, in action order.
    pub joints: Vec<String>,
    /// The tick's counters.
    pub live: Arc<LiveStats>,
    /// The recorder's live figures.
    pub ticks: Arc<TickTelemetry>,
    /// The link's counters and round trips.
    pub link: Arc<LinkShared>,
    /// The cameras' figures (one per camera of the model, in its order).
    pub images: Arc<ImageTelemetry>,
}

/// The registry of one run; cheap to share behind an `Arc`.
#[derive(Debug)]
pub struct ClientMetrics {
    registry: Registry,
}

impl ClientMetrics {
    /// Registers every family of the run under [`PREFIX`], read from `sources` at each scrape, and
    /// the process and build series at the root (their conventional names, no prefix).
    pub fn new(sources: MetricsSources) -> Self {
        let mut root = Registry::default();
        root.sub_registry_with_prefix(PREFIX)
            .register_collector(Box::new(collect::RunCollector::new(sources)));
        root.register_collector(Box::new(ProcessCollector));
        root.register_collector(Box::new(BUILD_INFO));
        Self { registry: root }
    }

    /// The metrics in `format`'s text (empty if encoding failed, which the endpoint answers with
    /// HTTP 500).
    pub fn encode(&self, format: Format) -> String {
        abp_metrics_http::encode(&self.registry, format)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicU64, Ordering};

    use super::*;
    use crate::link::images::CameraTelemetry;
    use crate::safety::SafetyKind;

    /// The Piper's joint names, as the sim arm's profile has them.
    fn joints() -> Vec<String> {
        abp_piper::profile().joint_names
    }

    /// Fresh telemetry of a run with the Piper's joints and cameras `left`, `wrist`.
    pub(crate) fn fresh_sources() -> MetricsSources {
        let camera = |name: &str| CameraTelemetry {
            name: name.to_owned(),
            capture: Arc::default(),
            age_us: Mutex::new(hdrhistogram::Histogram::new(3).unwrap()),
            age_seconds: crate::histograms::image_age(),
            encode_us: Mutex::new(hdrhistogram::Histogram::new(3).unwrap()),
            sent: AtomicU64::new(0),
            bytes: AtomicU64::new(0),
            stale: AtomicU64::new(0),
        };
        MetricsSources {
            info: RunInfo {
                model: "oracle".to_owned(),
                model_version: "1".to_owned(),
                mode: "async".to_owned(),
                merge: "ccr".to_owned(),
            },
            joints: joints(),
            live: Arc::default(),
            ticks: Arc::default(),
            link: Arc::default(),
            images: Arc::new(ImageTelemetry {
                cameras: vec![camera("left"), camera("wrist")],
                ..ImageTelemetry::default()
            }),
        }
    }

    /// The sample lines (`name{labels} value`) of `family`.
    fn samples<'a>(text: &'a str, family: &str) -> Vec<&'a str> {
        text.lines()
            .filter(|l| !l.starts_with('#'))
            .filter(|l| {
                l.strip_prefix(family)
                    .is_some_and(|rest| rest.starts_with(['{', ' ']))
            })
            .collect()
    }

    #[test]
    fn every_family_and_every_known_label_value_is_there_from_the_start_at_zero() {
        let text = ClientMetrics::new(fresh_sources()).encode(Format::OpenMetrics);
        let zero = |family: &str, n: usize| {
            let lines = samples(&text, family);
            assert_eq!(lines.len(), n, "{family}: {lines:?}\n{text}");
            for l in lines {
                let v = l.rsplit_once(' ').and_then(|(_, v)| v.parse::<f64>().ok());
                assert_eq!(v, Some(0.0), "{l} is not zero");
            }
        };
        for family in [
            "abp_client_ticks_total",
            "abp_client_missed_deadlines_total",
            "abp_client_limited_ticks_total",
            "abp_client_requests_total",
            "abp_client_inferences_total",
            "abp_client_responses_out_of_range_total",
            "abp_client_ccr_fallbacks_total",
            "abp_client_reconnects_total",
            "abp_client_rebalances_total",
            "abp_client_connect_failures_total",
            "abp_client_stream_breaks_total",
            "abp_client_response_timeouts_total",
            "abp_client_stale_image_ticks_total",
            "abp_client_link_up",
            "abp_client_paced_requests_total",
            "abp_client_advised_interval_seconds",
            "abp_client_tick_period_error_seconds_count",
            "abp_client_tick_period_error_seconds_sum",
            "abp_client_round_trip_seconds_count",
        ] {
            zero(family, 1);
        }
        zero("abp_client_held_ticks_total", 3);
        zero("abp_client_responses_dropped_total", 3);
        zero("abp_client_refused_responses_total", 16);
        zero(
            "abp_client_safety_interventions_total",
            7 * SafetyKind::COUNT,
        );
        zero("abp_client_images_withheld_total", 2);
        zero("abp_client_image_age_seconds_count", 2);
        for series in [
            "abp_client_held_ticks_total{reason=\"starved\"} 0",
            "abp_client_held_ticks_total{reason=\"first_plan\"} 0",
            "abp_client_held_ticks_total{reason=\"sync_wait\"} 0",
            "abp_client_responses_dropped_total{reason=\"stale\"} 0",
            "abp_client_responses_dropped_total{reason=\"refused\"} 0",
            "abp_client_responses_dropped_total{reason=\"invalid\"} 0",
            "abp_client_refused_responses_total{code=\"invalid_argument\"} 0",
            "abp_client_refused_responses_total{code=\"resource_exhausted\"} 0",
            "abp_client_safety_interventions_total{joint=\"j1\",kind=\"position\"} 0",
            "abp_client_safety_interventions_total{joint=\"gripper\",kind=\"non_finite\"} 0",
            "abp_client_images_withheld_total{camera=\"wrist\"} 0",
            "abp_client_image_age_seconds_count{camera=\"left\"} 0",
            "# TYPE abp_client_round_trip_seconds histogram",
            "# UNIT abp_client_round_trip_seconds seconds",
            "# UNIT abp_client_tick_period_error_seconds seconds",
            "# UNIT abp_client_image_age_seconds seconds",
            "# UNIT process_resident_memory_bytes bytes",
            "# TYPE abp_client_ticks counter",
            "# TYPE abp_client_info gauge",
        ] {
            assert!(text.contains(series), "{series} missing from\n{text}");
        }
        let info = samples(&text, "abp_client_info");
        assert_eq!(info.len(), 1, "{text}");
        assert!(
            info[0].starts_with("abp_client_info{model=\"oracle\",model_version=\"1\",version=\"")
                && info[0].ends_with(",mode=\"async\",merge=\"ccr\"} 1"),
            "{}",
            info[0]
        );
        // Every sample is of an `abp_client_` family, but the process and build series.
        assert!(
            text.lines()
                .filter(|l| !l.starts_with('#'))
                .all(|l| l.starts_with("abp_client_")
                    || l.starts_with("process_")
                    || l.starts_with("abp_build_info{binary=\"abp-client\",")),
            "{text}"
        );
        assert!(text.contains("process_open_fds "), "{text}");
        assert_eq!(samples(&text, "abp_build_info").len(), 1, "{text}");
    }

    #[test]
    fn the_families_read_the_run_s_own_counters() {
        let sources = fresh_sources();
        let metrics = ClientMetrics::new(sources.clone());
        sources.live.ticks.store(42, Ordering::Relaxed);
        sources.live.starved_ticks.store(5, Ordering::Relaxed);
        sources
            .link
            .counters
            .stale_responses
            .store(2, Ordering::Relaxed);
        sources.link.counters.refused_by_code[8].store(3, Ordering::Relaxed);
        sources
            .link
            .counters
            .connected
            .store(true, Ordering::Relaxed);
        sources.ticks.safety_interventions[1][SafetyKind::Velocity.index()]
            .store(4, Ordering::Relaxed);
        sources.link.round_trip_seconds.observe(0.002);
        sources.images.cameras[1].age_seconds.observe(0.03);
        sources.images.cameras[1].stale.store(6, Ordering::Relaxed);
        let text = metrics.encode(Format::OpenMetrics);
        for series in [
            "abp_client_ticks_total 42",
            "abp_client_held_ticks_total{reason=\"starved\"} 5",
            "abp_client_responses_dropped_total{reason=\"stale\"} 2",
            "abp_client_refused_responses_total{code=\"resource_exhausted\"} 3",
            "abp_client_link_up 1",
            "abp_client_safety_interventions_total{joint=\"j2\",kind=\"velocity\"} 4",
            "abp_client_safety_interventions_total{joint=\"j1\",kind=\"velocity\"} 0",
            "abp_client_round_trip_seconds_count 1",
            "abp_client_image_age_seconds_count{camera=\"wrist\"} 1",
            "abp_client_image_age_seconds_count{camera=\"left\"} 0",
            "abp_client_images_withheld_total{camera=\"wrist\"} 6",
        ] {
            assert!(text.contains(series), "{series} missing from\n{text}");
        }
    }
}
