//! Prometheus metrics (prometheus-client), served at `/metrics` on their own port, apart from gRPC,
//! by the bounded endpoint both binaries share (`abp_metrics_http`, [`serve`]). Their label values
//! are declared in [`crate::labels`].
//!
//! Each scrape is answered in OpenMetrics or the classic text format, as its `Accept` header asks
//! ([`Metrics::encode`]). Besides the `abp_` families, every scrape reads the conventional
//! `process_*` series (CPU time, resident and virtual memory, open and maximum file descriptors,
//! start time: [`abp_metrics_http::process`]) and carries `abp_build_info{binary="abp-server"}`;
//! `abp_cpu_cores` says how many cores the process may run on: a load tester turns it and
//! `process_cpu_seconds_total` into "cores busy" over a run.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;

use abp_metrics_http::process::ProcessCollector;
use abp_metrics_http::{Bounds, BuildInfo, Format};
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::{Registry, Unit};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::labels::{EvictReason, METHODS, RejectReason, code_label, error_codes};

/// What the `/metrics` endpoint allows a peer: the client's bounds ([`Bounds::DEFAULT`]: headers
/// within 2 s and 8 KiB, 10 s a connection) with room for more scrapers at once (Prometheus
/// replicas, a load tester, an operator's curl); a newcomer beyond them closes the oldest.
pub const METRICS_BOUNDS: Bounds = Bounds {
    max_connections: 16,
    ..Bounds::DEFAULT
};
/// `abp_build_info` of this binary.
pub const BUILD_INFO: BuildInfo = BuildInfo {
    binary: "abp-server",
    version: env!("CARGO_PKG_VERSION"),
};
/// Batch size buckets: powers of two up to 256.
const BATCH_SIZE_BUCKETS: [f64; 9] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];
/// Smallest latency bucket: 50 µs.
const LATENCY_BUCKET_START_S: f64 = 50e-6;
/// Latency buckets grow by this factor.
const LATENCY_BUCKET_FACTOR: f64 = 2.0;
/// Number of latency buckets: 50 µs .. about 1.6 s.
const LATENCY_BUCKETS: u16 = 16;
/// Fit residual buckets, action units: decades from 1e-7 (float32 round-off of an exact fit) to 1,
/// written out so that the bucket labels are the round numbers.
const RESIDUAL_BUCKETS: [f64; 8] = [1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0];

/// Labels of a request counter.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MethodLabels {
    /// `predict` or `stream_predict`.
    pub method: &'static str,
}

/// Labels of an error counter.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ErrorLabels {
    /// `predict` or `stream_predict`.
    pub method: &'static str,
    /// gRPC code name in snake case, e.g. `invalid_argument` ([`code_label`]).
    pub code: &'static str,
}

/// Labels of the rejected-requests counter.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RejectLabels {
    /// Why ([`RejectReason::as_str`]).
    pub reason: &'static str,
}

/// Labels of the evicted-connections counter.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct EvictLabels {
    /// Why ([`EvictReason::as_str`]).
    pub reason: &'static str,
}

/// All server metrics; cheap to share behind an `Arc`.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    /// Requests received, by method.
    pub requests: Family<MethodLabels, Counter>,
    /// Requests refused or failed, by method and gRPC code.
    pub errors: Family<ErrorLabels, Counter>,
    /// Requests per executed batch.
    pub batch_size: Histogram,
    /// Seconds from admission to the start of the request's batch.
    pub queue_wait_seconds: Histogram,
    /// Seconds of each batch's encoder run.
    pub encode_seconds: Histogram,
    /// Seconds of each batch's K velocity runs.
    pub denoise_seconds: Histogram,
    /// Per request of a raw-chunk package: RMS of the fit residual, action units.
    pub fit_residual_rms: Histogram,
    /// Per request of a raw-chunk package: largest absolute fit residual, action units.
    pub fit_residual_max: Histogram,
    /// Requests, calls and connections refused by authentication, limits or decoding, by reason.
    pub rejected: Family<RejectLabels, Counter>,
    /// Open gRPC connections (TCP, including those still in the TLS handshake).
    pub connections_open: Gauge,
    /// gRPC connections the server closed, by reason.
    pub connections_evicted: Family<EvictLabels, Counter>,
    /// Open `StreamPredict` sessions.
    pub streams_in_flight: Gauge,
    /// Requests admitted to the queue and not answered yet.
    pub requests_in_flight: Gauge,
    /// Cores this process may run on (set once at start-up).
    pub cpu_cores: Gauge,
    /// The chunk interval advised to every stream (`crate::pacing`), seconds; 0: no advice.
    pub advised_interval_seconds: Gauge<f64, AtomicU64>,
}

fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(
        LATENCY_BUCKET_START_S,
        LATENCY_BUCKET_FACTOR,
        LATENCY_BUCKETS,
    ))
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Registers every metric under the `abp_` prefix.
    pub fn new() -> Self {
        let requests = Family::<MethodLabels, Counter>::default();
        let errors = Family::<ErrorLabels, Counter>::default();
        let rejected = Family::<RejectLabels, Counter>::default();
        let connections_evicted = Family::<EvictLabels, Counter>::default();
        let connections_open = Gauge::default();
        let batch_size = Histogram::new(BATCH_SIZE_BUCKETS);
        let (queue_wait_seconds, encode_seconds, denoise_seconds) = (
            latency_histogram(),
            latency_histogram(),
            latency_histogram(),
        );
        let (streams_in_flight, requests_in_flight) = (Gauge::default(), Gauge::default());
        let residual_histogram = || Histogram::new(RESIDUAL_BUCKETS);
        let (fit_residual_rms, fit_residual_max) = (residual_histogram(), residual_histogram());
        // The `abp_` families in a prefixed sub-registry; the process and build collectors at the
        // root, so that their series keep their conventional names.
        let mut root = Registry::default();
        let registry = root.sub_registry_with_prefix("abp");
        registry.register("requests", "Requests received, by method", requests.clone());
        registry.register(
            "errors",
            "Requests refused or failed, by method and gRPC code",
            errors.clone(),
        );
        registry.register(
            "rejected",
            "Requests, calls and connections refused by authentication, limits or decoding, by reason",
            rejected.clone(),
        );
        registry.register(
            "connections_open",
            "Open gRPC connections, including those in the TLS handshake",
            connections_open.clone(),
        );
        registry.register(
            "connections_evicted",
            "gRPC connections closed by the server: idle timeout, or room for a new one",
            connections_evicted.clone(),
        );
        registry.register(
            "batch_size",
            "Requests per executed batch",
            batch_size.clone(),
        );
        registry.register_with_unit(
            "queue_wait",
            "Time from admission to the start of the batch",
            Unit::Seconds,
            queue_wait_seconds.clone(),
        );
        registry.register_with_unit(
            "encode",
            "Encoder time per batch",
            Unit::Seconds,
            encode_seconds.clone(),
        );
        registry.register_with_unit(
            "denoise",
            "Time of the K velocity runs per batch",
            Unit::Seconds,
            denoise_seconds.clone(),
        );
        registry.register(
            "fit_residual_rms",
            "Raw-chunk packages: RMS of each request's chunk minus its fitted spline, action units",
            fit_residual_rms.clone(),
        );
        registry.register(
            "fit_residual_max",
            "Raw-chunk packages: largest absolute value of each request's chunk minus its fitted spline, action units",
            fit_residual_max.clone(),
        );
        registry.register(
            "streams_in_flight",
            "Open StreamPredict sessions",
            streams_in_flight.clone(),
        );
        registry.register(
            "requests_in_flight",
            "Requests admitted and not answered yet",
            requests_in_flight.clone(),
        );
        let cpu_cores = Gauge::default();
        cpu_cores.set(std::thread::available_parallelism().map_or(1, |n| n.get() as i64));
        registry.register(
            "cpu_cores",
            "Cores this process may run on (affinity and quota), for CPU use as a fraction",
            cpu_cores.clone(),
        );
        let advised_interval_seconds = Gauge::<f64, AtomicU64>::default();
        registry.register_with_unit(
            "advised_interval",
            "Chunk interval advised to every stream under load (server-advised pacing); 0: no advice",
            Unit::Seconds,
            advised_interval_seconds.clone(),
        );
        root.register_collector(Box::new(ProcessCollector));
        root.register_collector(Box::new(BUILD_INFO));
        let metrics = Metrics {
            registry: root,
            cpu_cores,
            requests,
            errors,
            rejected,
            connections_open,
            connections_evicted,
            batch_size,
            queue_wait_seconds,
            encode_seconds,
            denoise_seconds,
            fit_residual_rms,
            fit_residual_max,
            streams_in_flight,
            requests_in_flight,
            advised_interval_seconds,
        };
        metrics.create_known_series();
        metrics
    }

    /// Creates every series whose labels are known in advance at 0: each method's requests and
    /// errors by every gRPC code, every rejection and eviction reason. A scrape then shows the whole
    /// set from the start, and a rate or an absent-series alert works before the first event.
    fn create_known_series(&self) {
        for method in METHODS {
            // Each call returns a read guard on the family: dropped at once.
            drop(self.requests.get_or_create(&MethodLabels { method }));
            for code in error_codes() {
                drop(self.errors.get_or_create(&ErrorLabels {
                    method,
                    code: code_label(code),
                }));
            }
        }
        for reason in RejectReason::ALL {
            drop(self.rejected.get_or_create(&RejectLabels {
                reason: reason.as_str(),
            }));
        }
        for reason in EvictReason::ALL {
            drop(self.connections_evicted.get_or_create(&EvictLabels {
                reason: reason.as_str(),
            }));
        }
    }

    /// Counts a received request.
    pub fn request(&self, method: &'static str) {
        self.requests.get_or_create(&MethodLabels { method }).inc();
    }

    /// Counts a refused or failed request.
    pub fn error(&self, method: &'static str, code: tonic::Code) {
        let code = code_label(code);
        self.errors
            .get_or_create(&ErrorLabels { method, code })
            .inc();
    }

    /// Counts a request refused by authentication or a per-client limit.
    pub fn reject(&self, reason: RejectReason) {
        self.rejected
            .get_or_create(&RejectLabels {
                reason: reason.as_str(),
            })
            .inc();
    }

    /// Counts a connection the server closed for `reason`.
    pub fn evict(&self, reason: EvictReason) {
        self.connections_evicted
            .get_or_create(&EvictLabels {
                reason: reason.as_str(),
            })
            .inc();
    }

    /// The metrics in `format`'s text (empty if encoding failed, which the endpoint answers with
    /// HTTP 500).
    pub fn encode(&self, format: Format) -> String {
        abp_metrics_http::encode(&self.registry, format)
    }
}

/// Binds the metrics listener (so the bound address is known before serving).
pub async fn bind(addr: SocketAddr) -> std::io::Result<TcpListener> {
    TcpListener::bind(addr).await
}

/// Serves `GET /metrics` on `listener` within [`METRICS_BOUNDS`] until `shutdown` is cancelled.
pub async fn serve(listener: TcpListener, metrics: Arc<Metrics>, shutdown: CancellationToken) {
    let render = move |format| metrics.encode(format);
    abp_metrics_http::serve(listener, render, METRICS_BOUNDS, shutdown).await;
}

#[cfg(test)]
mod tests {

    use super::*;

    #[test]
    fn known_series_start_at_zero() {
        let text = Metrics::new().encode(Format::OpenMetrics);
        for series in [
            "abp_requests_total{method=\"stream_predict\"} 0",
            "abp_errors_total{method=\"predict\",code=\"unauthenticated\"} 0",
            "abp_errors_total{method=\"stream_predict\",code=\"cancelled\"} 0",
            "abp_rejected_total{reason=\"fd_exhausted\"} 0",
            "abp_connections_evicted_total{reason=\"idle\"} 0",
        ] {
            assert!(text.contains(series), "{series} missing from\n{text}");
        }
        // Sixteen non-OK codes for each of the two methods, nothing for OK.
        assert_eq!(text.matches("abp_errors_total{").count(), 32, "{text}");
        assert!(!text.contains("code=\"ok\""), "{text}");
    }

    #[test]
    fn process_series_build_info_and_cores_are_exported() {
        let text = Metrics::new().encode(Format::OpenMetrics);
        let value = |name: &str| {
            text.lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse::<f64>().ok())
                .unwrap_or_else(|| panic!("{name} missing from\n{text}"))
        };
        for line in [
            "# TYPE process_cpu_seconds counter",
            "# UNIT process_cpu_seconds seconds",
            "# UNIT process_resident_memory_bytes bytes",
            "# TYPE process_open_fds gauge",
            "# UNIT process_start_time_seconds seconds",
            "# UNIT abp_queue_wait_seconds seconds",
        ] {
            assert!(text.contains(line), "{line} missing from\n{text}");
        }
        assert!(value("process_cpu_seconds_total") >= 0.0);
        assert!(value("process_resident_memory_bytes") > 0.0);
        assert!(value("process_open_fds") <= value("process_max_fds"));
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        assert_eq!(value("abp_cpu_cores"), cores as f64);
        let build = format!(
            "abp_build_info{{binary=\"abp-server\",version=\"{}\",",
            env!("CARGO_PKG_VERSION")
        );
        assert!(text.contains(&build), "{build} missing from\n{text}");
    }

    #[test]
    fn the_classic_format_names_each_sample_s_family() {
        let text = Metrics::new().encode(Format::Text);
        for line in [
            "# TYPE abp_requests_total counter",
            "# TYPE process_cpu_seconds_total counter",
            "# TYPE abp_queue_wait_seconds histogram",
        ] {
            assert!(text.contains(line), "{line} missing from\n{text}");
        }
        assert!(
            !text.contains("# UNIT") && !text.contains("# EOF"),
            "{text}"
        );
    }

    #[test]
    fn encoded_text_has_every_family() {
        let m = Metrics::new();
        m.request("predict");
        m.error("predict", tonic::Code::InvalidArgument);
        m.batch_size.observe(3.0);
        let text = m.encode(Format::OpenMetrics);
        assert!(
            text.contains("abp_requests_total{method=\"predict\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("abp_errors_total{method=\"predict\",code=\"invalid_argument\"} 1"),
            "{text}"
        );
        assert!(
            text.contains("abp_batch_size_bucket{le=\"2.0\"} 0"),
            "{text}"
        );
        assert!(
            text.contains("abp_batch_size_bucket{le=\"4.0\"} 1"),
            "{text}"
        );
        for name in [
            "queue_wait_seconds",
            "encode_seconds",
            "denoise_seconds",
            "fit_residual_rms",
            "fit_residual_max",
            "streams_in_flight",
            "requests_in_flight",
            "connections_open",
            "advised_interval_seconds",
        ] {
            assert!(
                text.contains(&format!("abp_{name}")),
                "{name} missing in {text}"
            );
        }
    }
}
