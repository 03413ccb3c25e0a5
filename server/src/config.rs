//! Configuration: one [`Settings`] struct merged from defaults < `--config` TOML file <
//! `ABP_SERVER_*` environment < flags by `abp_config`, then checked into the [`ServerConfig`] the
//! rest of the server runs with.
//!
//! - `settings`: the keys, their defaults (`DEFAULT_*`) and the flags (`Cli`); `--help` shows the
//!   defaults from `Settings::default()`, `--print-config` prints the merged `Settings`.
//! - here: [`ServerConfig::from_settings`], the checks and derived values (TLS pairing, the plaintext
//!   requirement, ranges of counts and seconds, queue and thread sizes).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::edge::ConnectionAge;
use crate::package::layouts::LayoutChoice;
use crate::runtime::Device;

mod settings;
#[cfg(test)]
mod tests;

pub use settings::{
    Cli, DEFAULT_DRAIN_TIMEOUT_S, DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S,
    DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S, DEFAULT_IDLE_TIMEOUT_S, DEFAULT_LISTEN, DEFAULT_MAX_BATCH,
    DEFAULT_MAX_BODY_BYTES_IN_FLIGHT, DEFAULT_MAX_CONCURRENT_STREAMS_PER_CONNECTION,
    DEFAULT_MAX_CONNECTION_AGE_GRACE_S, DEFAULT_MAX_CONNECTIONS, DEFAULT_MAX_CONNECTIONS_PER_IP,
    DEFAULT_MAX_REQUEST_BYTES, DEFAULT_MAX_STREAMS_PER_CLIENT, DEFAULT_MAX_WAIT_MS,
    DEFAULT_METRICS, DEFAULT_NOISE_SCALE, DEFAULT_TLS_HANDSHAKE_TIMEOUT_S, DEFAULT_WORKERS,
    ENV_PREFIX, QUEUE_BATCHES_PER_WORKER, Settings,
};

/// Longest accepted `max_wait_ms`: a batch window longer than this would starve a 30 Hz robot.
pub const MAX_WAIT_LIMIT_MS: f64 = 1000.0;
/// Longest accepted connection timeout or interval, and `drain_timeout_s`, in seconds (one day).
pub const MAX_CONNECTION_TIMEOUT_S: f64 = 86_400.0;
/// Threads per core that `workers` and `decode_threads` may reach (`intra_threads`: one per
/// core): each worker builds its own sessions before the server listens, so 100000 workers took
/// 1.98 GB and minutes before a single request; a few per core is already past any speed-up.
pub const THREADS_PER_CORE_LIMIT: usize = 4;
/// Largest accepted `max_batch` (each worker preallocates its batch buffers for it).
pub const MAX_BATCH_LIMIT: usize = 1024;
/// Largest accepted `queue_capacity` in requests (the queue's slots are allocated at start-up).
pub const MAX_QUEUE_CAPACITY: usize = 65_536;
/// Largest accepted `max_message_bytes` (1 GiB).
pub const MAX_MESSAGE_BYTES_LIMIT: usize = 1 << 30;
/// Largest accepted `max_body_bytes_in_flight` (64 GiB).
pub const MAX_BODY_BYTES_IN_FLIGHT_LIMIT: usize = 64 << 30;
/// Largest accepted `max_concurrent_streams_per_connection`.
pub const MAX_CONCURRENT_STREAMS_LIMIT: u32 = 10_000;
/// Largest accepted `range_margin`, in range widths (beyond it the range checks mean nothing).
pub const MAX_RANGE_MARGIN: f64 = 1000.0;
/// Largest accepted `pacing_max_interval_ms`: a chunk every 10 s is no longer a control rate.
pub const MAX_PACING_INTERVAL_MS: f64 = 10_000.0;

/// Why the configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A layer could not be read or merged (the message names the file, variable or flag).
    #[error(transparent)]
    Load(#[from] abp_config::ConfigError),
    /// A value is out of range or missing.
    #[error("{0}")]
    Invalid(String),
}

/// The merged configuration the server runs with.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerConfig {
    /// Model package directory.
    pub model: PathBuf,
    /// gRPC address.
    pub listen: SocketAddr,
    /// Metrics address.
    pub metrics: SocketAddr,
    /// Execution provider.
    pub device: Device,
    /// Register TensorRT ahead of CUDA.
    pub tensorrt: bool,
    /// GPU ordinal.
    pub device_id: i32,
    /// Most requests per batch.
    pub max_batch: usize,
    /// Batch window after the first request.
    pub max_wait: Duration,
    /// Default steps override.
    pub steps: Option<u32>,
    /// Scale of the sampler's initial noise (1: as trained).
    pub noise_scale: f32,
    /// Which graph layout the workers run.
    pub layout: LayoutChoice,
    /// Bind the graphs' inputs and outputs (conditions bound once per chunk).
    pub io_binding: bool,
    /// Replay the unrolled graph as CUDA graphs (checked: CUDA, unrolled, I/O binding).
    pub cuda_graph: bool,
    /// Explicit ONNX Runtime library.
    pub ort_lib: Option<PathBuf>,
    /// Worker threads.
    pub workers: usize,
    /// Queue capacity in requests.
    pub queue_capacity: usize,
    /// Intra-op threads per session.
    pub intra_threads: usize,
    /// Requests whose JPEG images may decode at once.
    pub decode_threads: usize,
    /// Largest request in bytes.
    pub max_request_bytes: usize,
    /// Drain time after SIGTERM.
    pub drain_timeout: Duration,
    /// TLS key pair and optional client CA; `None` only when plaintext was asked for.
    pub tls: Option<TlsFiles>,
    /// Bearer token file; `None`: no token needed.
    pub auth_tokens: Option<PathBuf>,
    /// Call (stream) limit per client named by a token or certificate; `None`: unlimited.
    pub max_streams_per_client: Option<usize>,
    /// Call (stream) limit per client named by its address (no token, no client certificate);
    /// `None`: unlimited (the default: such a client may be a fleet behind one NAT).
    pub max_streams_per_address: Option<usize>,
    /// Most HTTP/2 streams open at once on one connection.
    pub max_concurrent_streams_per_connection: u32,
    /// Bytes of unfinished request messages held across all connections.
    pub max_body_bytes_in_flight: usize,
    /// Per-client sustained request rate; `None`: unlimited.
    pub max_requests_per_second_per_client: Option<f64>,
    /// Connection caps and timeouts of the gRPC port.
    pub connections: ConnectionSettings,
    /// Range widths beyond the package's statistics that inputs and outputs may reach (0: off).
    pub range_margin: f64,
    /// Longest chunk interval pacing advises (`crate::pacing`); `None`: pacing is off.
    pub pacing_max_interval: Option<Duration>,
}

/// Where the TLS material lives (PEM files, read at start-up).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// Certificate chain the server presents.
    pub cert: PathBuf,
    /// Its private key.
    pub key: PathBuf,
    /// CA(s) client certificates must chain to (mutual TLS); `None`: no client certificate asked.
    pub client_ca: Option<PathBuf>,
}

/// The one line a start without TLS and without `--plaintext` fails with.
pub const NO_TLS_MESSAGE: &str = "refusing to serve without TLS: pass --tls-cert FILE --tls-key FILE \
(and --tls-client-ca FILE for mutual TLS), or --plaintext to serve unencrypted on a trusted network";

/// Connection admission and lifetime on the gRPC port (see `crate::connections`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionSettings {
    /// Most open connections from all sources, as configured (start-up lowers it to fit the
    /// file-descriptor limit).
    pub max_connections: usize,
    /// Most open connections from one IP address.
    pub max_connections_per_ip: usize,
    /// A connection with no open call for this long is closed.
    pub idle_timeout: Duration,
    /// A TLS handshake that takes longer is abandoned.
    pub tls_handshake_timeout: Duration,
    /// HTTP/2 keep-alive ping interval on a quiet connection.
    pub http2_keepalive_interval: Duration,
    /// Wait for a ping's acknowledgement before closing the connection.
    pub http2_keepalive_timeout: Duration,
    /// Maximum connection age and its grace (rebalancing); `None`: connections live forever.
    pub max_age: Option<ConnectionAge>,
}

/// The transport from the merged settings: TLS files or an explicit plaintext.
fn tls(s: &Settings) -> Result<Option<TlsFiles>, ConfigError> {
    match (&s.tls_cert, &s.tls_key) {
        (Some(cert), Some(key)) if !s.plaintext => Ok(Some(TlsFiles {
            cert: cert.clone(),
            key: key.clone(),
            client_ca: s.tls_client_ca.clone(),
        })),
        (Some(_), Some(_)) => Err(ConfigError::Invalid(
            "--plaintext contradicts --tls-cert/--tls-key: pass one or the other".into(),
        )),
        (Some(_), None) | (None, Some(_)) => Err(ConfigError::Invalid(
            "--tls-cert and --tls-key go together: pass both".into(),
        )),
        (None, None) if s.tls_client_ca.is_some() => Err(ConfigError::Invalid(
            "--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS)".into(),
        )),
        (None, None) if s.plaintext => Ok(None),
        (None, None) => Err(ConfigError::Invalid(NO_TLS_MESSAGE.into())),
    }
}

/// The one line a `cuda_graph` start on the CPU device is refused with (the runtime's, which owns
/// the devices; re-exported so the settings' checks and their tests name it here too).
pub use crate::runtime::CUDA_GRAPH_CPU_MESSAGE;

/// `cuda_graph`, refused where it cannot run: the CPU device, a layout other than `unrolled`
/// (their K step runs per chunk feed the host's Euler update, and ONNX Runtime replays a graph only
/// on fixed input addresses and shapes), or without I/O binding (the fixed addresses are bound
/// buffers).
fn cuda_graph(s: &Settings) -> Result<bool, ConfigError> {
    if !s.cuda_graph {
        return Ok(false);
    }
    if s.device != Device::Cuda {
        return Err(ConfigError::Invalid(CUDA_GRAPH_CPU_MESSAGE.into()));
    }
    if s.layout != LayoutChoice::Unrolled {
        return Err(ConfigError::Invalid(format!(
            "--cuda-graph needs --layout unrolled (got {}): ONNX Runtime replays a CUDA graph only on              fixed input addresses and shapes, which the per-step and hoisted layouts, K runs per chunk              around the host's Euler update, do not keep",
            s.layout
        )));
    }
    if s.io_binding == Some(false) {
        return Err(ConfigError::Invalid(
            "--cuda-graph needs io_binding = true: the graph's fixed input addresses are the bound buffers"
                .into(),
        ));
    }
    Ok(true)
}

/// A duration in seconds: positive, at most a day.
fn seconds(flag: &str, s: f64) -> Result<Duration, ConfigError> {
    if !(s > 0.0 && s <= MAX_CONNECTION_TIMEOUT_S) {
        return Err(ConfigError::Invalid(format!(
            "--{flag} {s} must be a number of seconds in (0, {MAX_CONNECTION_TIMEOUT_S}]"
        )));
    }
    Ok(Duration::from_secs_f64(s))
}

/// The maximum connection age: the age in (0, a day], the grace in [0, a day].
fn connection_age(s: &Settings) -> Result<Option<ConnectionAge>, ConfigError> {
    let grace_s = s.max_connection_age_grace_s;
    if !(0.0..=MAX_CONNECTION_TIMEOUT_S).contains(&grace_s) {
        return Err(ConfigError::Invalid(format!(
            "--max-connection-age-grace-s {grace_s} must be a number of seconds in 0..={MAX_CONNECTION_TIMEOUT_S}"
        )));
    }
    s.max_connection_age_s
        .map(|age_s| {
            Ok(ConnectionAge {
                max_age: seconds("max-connection-age-s", age_s)?,
                grace: Duration::from_secs_f64(grace_s),
            })
        })
        .transpose()
}

/// The connection settings, with range checks.
fn connections(s: &Settings) -> Result<ConnectionSettings, ConfigError> {
    if s.max_connections == 0 || s.max_connections_per_ip == 0 {
        return Err(ConfigError::Invalid(
            "--max-connections and --max-connections-per-ip must be at least 1".into(),
        ));
    }
    Ok(ConnectionSettings {
        max_connections: s.max_connections,
        max_connections_per_ip: s.max_connections_per_ip,
        idle_timeout: seconds("idle-timeout-s", s.idle_timeout_s)?,
        tls_handshake_timeout: seconds("tls-handshake-timeout-s", s.tls_handshake_timeout_s)?,
        http2_keepalive_interval: seconds(
            "http2-keepalive-interval-s",
            s.http2_keepalive_interval_s,
        )?,
        http2_keepalive_timeout: seconds("http2-keepalive-timeout-s", s.http2_keepalive_timeout_s)?,
        max_age: connection_age(s)?,
    })
}

impl ServerConfig {
    /// The layers `cli` names (its `--config` file, the `ABP_SERVER_*` environment, its flags),
    /// merged over the defaults and checked.
    pub fn from_cli(cli: &Cli) -> Result<Self, ConfigError> {
        Self::from_settings(Settings::load(cli)?)
    }

    /// Checks the merged settings and derives what they leave open (queue capacity, intra-op
    /// threads). Messages name the flag; the same key in the file or environment is meant too.
    pub fn from_settings(s: Settings) -> Result<Self, ConfigError> {
        let model = s.model.clone().ok_or_else(|| {
            ConfigError::Invalid(
                "no model package: pass --model DIR (or `model` in --config)".into(),
            )
        })?;
        if s.max_batch == 0 {
            return Err(ConfigError::Invalid(
                "--max-batch must be at least 1".into(),
            ));
        }
        if s.max_batch > MAX_BATCH_LIMIT {
            return Err(ConfigError::Invalid(format!(
                "--max-batch {} must be at most {MAX_BATCH_LIMIT}",
                s.max_batch
            )));
        }
        if !(0.0..=1.0).contains(&s.noise_scale) {
            return Err(ConfigError::Invalid(format!(
                "--noise-scale {} must be in 0..=1 (1 samples the policy as trained)",
                s.noise_scale
            )));
        }
        if !(0.0..=MAX_WAIT_LIMIT_MS).contains(&s.max_wait_ms) {
            return Err(ConfigError::Invalid(format!(
                "--max-wait-ms {} must be in 0..={MAX_WAIT_LIMIT_MS}",
                s.max_wait_ms
            )));
        }
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        let per_core_limit = cores.saturating_mul(THREADS_PER_CORE_LIMIT);
        if s.workers == 0 || s.workers > per_core_limit {
            return Err(ConfigError::Invalid(format!(
                "workers {} must be in 1..={per_core_limit} ({THREADS_PER_CORE_LIMIT} per core, {cores} cores)",
                s.workers
            )));
        }
        if let Some(n) = s.intra_threads
            && (n == 0 || n > cores)
        {
            return Err(ConfigError::Invalid(format!(
                "intra_threads {n} must be in 1..={cores} (the cores)"
            )));
        }
        if let Some(n) = s.decode_threads
            && n > per_core_limit
        {
            return Err(ConfigError::Invalid(format!(
                "decode_threads {n} must be at most {per_core_limit} ({THREADS_PER_CORE_LIMIT} per core, {cores} cores)"
            )));
        }
        if let Some(n) = s.queue_capacity
            && n > MAX_QUEUE_CAPACITY
        {
            return Err(ConfigError::Invalid(format!(
                "queue_capacity {n} must be at most {MAX_QUEUE_CAPACITY}"
            )));
        }
        if s.max_streams_per_client == Some(0) {
            return Err(ConfigError::Invalid(
                "--max-streams-per-client must be at least 1".into(),
            ));
        }
        if let Some(r) = s.max_requests_per_second_per_client
            && !(r.is_finite() && r > 0.0)
        {
            return Err(ConfigError::Invalid(format!(
                "--max-requests-per-second-per-client {r} must be a positive number"
            )));
        }
        let range_margin = s.range_margin;
        if !(0.0..=MAX_RANGE_MARGIN).contains(&range_margin) {
            return Err(ConfigError::Invalid(format!(
                "--range-margin {range_margin} must be in 0..={MAX_RANGE_MARGIN} range widths (0 disables the range checks)"
            )));
        }
        if s.max_message_bytes == 0 || s.max_message_bytes > MAX_MESSAGE_BYTES_LIMIT {
            return Err(ConfigError::Invalid(format!(
                "--max-message-bytes {} must be in 1..={MAX_MESSAGE_BYTES_LIMIT}",
                s.max_message_bytes
            )));
        }
        let share = crate::body_budget::connection_share_bytes(s.max_message_bytes);
        if !(share..=MAX_BODY_BYTES_IN_FLIGHT_LIMIT).contains(&s.max_body_bytes_in_flight) {
            return Err(ConfigError::Invalid(format!(
                "--max-body-bytes-in-flight {} must be in {share}..={MAX_BODY_BYTES_IN_FLIGHT_LIMIT} \
                 (at least one connection's share: twice --max-message-bytes plus framing)",
                s.max_body_bytes_in_flight
            )));
        }
        if !(1..=MAX_CONCURRENT_STREAMS_LIMIT).contains(&s.max_concurrent_streams_per_connection) {
            return Err(ConfigError::Invalid(format!(
                "--max-concurrent-streams-per-connection {} must be in 1..={MAX_CONCURRENT_STREAMS_LIMIT}",
                s.max_concurrent_streams_per_connection
            )));
        }
        let max_ms = s.pacing_max_interval_ms;
        if !(1.0..=MAX_PACING_INTERVAL_MS).contains(&max_ms) {
            return Err(ConfigError::Invalid(format!(
                "--pacing-max-interval-ms {max_ms} must be in 1..={MAX_PACING_INTERVAL_MS}"
            )));
        }
        let pacing_max_interval = s.pacing.then(|| Duration::from_secs_f64(max_ms / 1e3));
        let tls = tls(&s)?;
        let connections = connections(&s)?;
        let drain_s = s.drain_timeout_s;
        if !(0.0..=MAX_CONNECTION_TIMEOUT_S).contains(&drain_s) {
            return Err(ConfigError::Invalid(format!(
                "drain_timeout_s {drain_s} must be a number of seconds in 0..={MAX_CONNECTION_TIMEOUT_S}"
            )));
        }
        Ok(ServerConfig {
            model,
            listen: s.listen,
            metrics: s.metrics,
            device: s.device,
            tensorrt: s.tensorrt,
            device_id: s.device_id,
            max_batch: s.max_batch,
            max_wait: Duration::from_secs_f64(s.max_wait_ms / 1e3),
            steps: s.steps,
            noise_scale: s.noise_scale as f32,
            layout: s.layout,
            io_binding: s.io_binding.unwrap_or(s.device == Device::Cuda),
            cuda_graph: cuda_graph(&s)?,
            ort_lib: s.ort_lib,
            workers: s.workers,
            queue_capacity: s
                .queue_capacity
                .unwrap_or(s.max_batch * s.workers * QUEUE_BATCHES_PER_WORKER)
                .max(1),
            intra_threads: s.intra_threads.unwrap_or((cores / s.workers).max(1)),
            decode_threads: s.decode_threads.unwrap_or(cores).max(1),
            max_request_bytes: s.max_message_bytes,
            drain_timeout: Duration::from_secs_f64(drain_s),
            tls,
            auth_tokens: s.auth_tokens,
            max_streams_per_client: Some(
                s.max_streams_per_client
                    .unwrap_or(DEFAULT_MAX_STREAMS_PER_CLIENT),
            ),
            max_streams_per_address: s.max_streams_per_client,
            max_concurrent_streams_per_connection: s.max_concurrent_streams_per_connection,
            max_body_bytes_in_flight: s.max_body_bytes_in_flight,
            max_requests_per_second_per_client: s.max_requests_per_second_per_client,
            range_margin,
            connections,
            pacing_max_interval,
        })
    }
}
