//! Configuration: command-line flags (clap) over an optional TOML file over defaults.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Parser;
use serde::Deserialize;

use crate::ranges::DEFAULT_RANGE_MARGIN;
use crate::runtime::Device;

/// Default gRPC address: every interface, the robots connect over the network.
pub const DEFAULT_LISTEN: &str = "0.0.0.0:50051";
/// Default metrics address.
pub const DEFAULT_METRICS: &str = "0.0.0.0:9464";
/// Default largest batch.
pub const DEFAULT_MAX_BATCH: usize = 16;
/// Default wait for more requests after a batch's first, in milliseconds: none. Batches still form
/// from the requests that queue up while the workers are busy (16 robots on the oracle average 15 per
/// batch), and a window would only add its length to a lone robot's latency (`benches/grpc_roundtrip`).
pub const DEFAULT_MAX_WAIT_MS: f64 = 0.0;
/// Default number of worker threads (session pairs).
pub const DEFAULT_WORKERS: usize = 2;
/// Default queue capacity in batches: `max_batch * workers * this` requests may wait.
pub const QUEUE_BATCHES_PER_WORKER: usize = 4;
/// Default largest request, in bytes (room for a few camera frames).
pub const DEFAULT_MAX_REQUEST_BYTES: usize = 16 * 1024 * 1024;
/// Default time to finish in-flight requests after SIGTERM, in seconds.
pub const DEFAULT_DRAIN_TIMEOUT_S: f64 = 30.0;
/// Longest accepted `max_wait_ms`: a batch window longer than this would starve a 30 Hz robot.
pub const MAX_WAIT_LIMIT_MS: f64 = 1000.0;
/// Default cap on open gRPC connections from all sources: a 256-robot fleet with a few connections
/// each stays far below it. Lowered at start-up to fit the file-descriptor limit.
pub const DEFAULT_MAX_CONNECTIONS: usize = 4096;
/// Default cap on open gRPC connections from one IP address: room for a whole fleet behind one NAT.
pub const DEFAULT_MAX_CONNECTIONS_PER_IP: usize = 1024;
/// Default time a connection with no open call stays open, in seconds (a robot's `StreamPredict`
/// is always open, so a robot is never idle).
pub const DEFAULT_IDLE_TIMEOUT_S: f64 = 60.0;
/// Default time a TLS handshake may take, in seconds.
pub const DEFAULT_TLS_HANDSHAKE_TIMEOUT_S: f64 = 10.0;
/// Default time between HTTP/2 keep-alive pings on a quiet connection, in seconds.
pub const DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S: f64 = 30.0;
/// Default time to wait for a keep-alive ping's acknowledgement before closing, in seconds.
pub const DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S: f64 = 10.0;
/// Longest accepted connection timeout or interval, in seconds (one day).
pub const MAX_CONNECTION_TIMEOUT_S: f64 = 86_400.0;

/// `abp-server` command line.
#[derive(Debug, Clone, Default, Parser)]
#[command(
    name = "abp-server",
    version,
    about = "ABPolicy gRPC policy server (ONNX Runtime, flow sampler, cross-robot batching)"
)]
pub struct Cli {
    /// Model package directory (policy.json, encoder.onnx, velocity.onnx).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// gRPC listen address (port 0 picks a free port; the bound address is printed).
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Prometheus metrics listen address (`/metrics`).
    #[arg(long, value_name = "ADDR")]
    pub metrics: Option<SocketAddr>,
    /// Execution provider.
    #[arg(long, value_enum)]
    pub device: Option<Device>,
    /// Most requests in one batch.
    #[arg(long, value_name = "N")]
    pub max_batch: Option<usize>,
    /// Longest wait for more requests after a batch's first, in milliseconds.
    #[arg(long, value_name = "X")]
    pub max_wait_ms: Option<f64>,
    /// Default denoising steps K (overrides policy.json's sampler.steps).
    #[arg(long, value_name = "K")]
    pub steps: Option<u32>,
    /// TOML configuration file; flags win over it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// ONNX Runtime shared library (else ORT_DYLIB_PATH, else the repository's .cache).
    #[arg(long, value_name = "FILE")]
    pub ort_lib: Option<PathBuf>,
    /// TLS certificate chain (PEM) the server presents; needs --tls-key.
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM) of --tls-cert.
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// CA certificate(s) (PEM) for mutual TLS: every client must present a certificate they signed.
    #[arg(long, value_name = "FILE")]
    pub tls_client_ca: Option<PathBuf>,
    /// Bearer tokens, one per line (`name:token` or a bare token; `#` starts a comment).
    #[arg(long, value_name = "FILE")]
    pub auth_tokens: Option<PathBuf>,
    /// Most gRPC calls (streams) one client may have open at once; beyond it RESOURCE_EXHAUSTED.
    #[arg(long, value_name = "N")]
    pub max_streams_per_client: Option<usize>,
    /// Sustained requests per second one client may send (token bucket, one second of burst).
    #[arg(long, value_name = "R")]
    pub max_requests_per_second_per_client: Option<f64>,
    /// Largest request message in bytes (the gRPC decode limit and the spec's max_request_bytes).
    #[arg(long, value_name = "B")]
    pub max_message_bytes: Option<usize>,
    /// Serve without TLS (only on a trusted network); required when no --tls-cert is given.
    #[arg(long)]
    pub plaintext: bool,
    /// Most open gRPC connections from all sources. At the cap a new connection evicts the
    /// longest-idle one without an open call and is refused only when every one carries a call;
    /// lowered at start-up to the file-descriptor limit less 256 [default: 4096].
    #[arg(long, value_name = "N")]
    pub max_connections: Option<usize>,
    /// Most open gRPC connections from one IP address (same eviction rule) [default: 1024].
    #[arg(long, value_name = "N")]
    pub max_connections_per_ip: Option<usize>,
    /// Seconds a connection with no open call stays open [default: 60].
    #[arg(long, value_name = "S")]
    pub idle_timeout_s: Option<f64>,
    /// Seconds a TLS handshake may take before the connection is closed [default: 10].
    #[arg(long, value_name = "S")]
    pub tls_handshake_timeout_s: Option<f64>,
    /// Seconds between HTTP/2 keep-alive pings on a quiet connection [default: 30].
    #[arg(long, value_name = "S")]
    pub http2_keepalive_interval_s: Option<f64>,
    /// Seconds to wait for a keep-alive ping's acknowledgement before closing [default: 10].
    #[arg(long, value_name = "S")]
    pub http2_keepalive_timeout_s: Option<f64>,
    /// Input and output range check: a state or extra value, or a served control point, farther
    /// than this many range widths outside its policy.json [min, max] is refused (0 disables the
    /// range checks; non-finite outputs are always refused) [default: 10].
    #[arg(long, value_name = "RANGES")]
    pub range_margin: Option<f64>,
    /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
    #[arg(long, value_enum, default_value_t)]
    pub log_format: abp_logging::LogFormat,
}

/// The TOML file: every key optional, same names as the flags plus tuning keys.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    /// See [`Cli::model`].
    pub model: Option<PathBuf>,
    /// See [`Cli::listen`].
    pub listen: Option<SocketAddr>,
    /// See [`Cli::metrics`].
    pub metrics: Option<SocketAddr>,
    /// See [`Cli::device`].
    pub device: Option<Device>,
    /// See [`Cli::max_batch`].
    pub max_batch: Option<usize>,
    /// See [`Cli::max_wait_ms`].
    pub max_wait_ms: Option<f64>,
    /// See [`Cli::steps`].
    pub steps: Option<u32>,
    /// See [`Cli::ort_lib`].
    pub ort_lib: Option<PathBuf>,
    /// Worker threads, each with its own session pair.
    pub workers: Option<usize>,
    /// Requests that may wait in the queue before RESOURCE_EXHAUSTED.
    pub queue_capacity: Option<usize>,
    /// ONNX Runtime intra-op threads per session.
    pub intra_threads: Option<usize>,
    /// With `device = "cuda"`: register TensorRT ahead of CUDA.
    pub tensorrt: Option<bool>,
    /// GPU ordinal.
    pub device_id: Option<i32>,
    /// Largest request in bytes.
    pub max_request_bytes: Option<usize>,
    /// Seconds to finish in-flight requests after SIGTERM.
    pub drain_timeout_s: Option<f64>,
    /// See [`Cli::tls_cert`].
    pub tls_cert: Option<PathBuf>,
    /// See [`Cli::tls_key`].
    pub tls_key: Option<PathBuf>,
    /// See [`Cli::tls_client_ca`].
    pub tls_client_ca: Option<PathBuf>,
    /// See [`Cli::auth_tokens`].
    pub auth_tokens: Option<PathBuf>,
    /// See [`Cli::max_streams_per_client`].
    pub max_streams_per_client: Option<usize>,
    /// See [`Cli::max_requests_per_second_per_client`].
    pub max_requests_per_second_per_client: Option<f64>,
    /// See [`Cli::max_message_bytes`]; the same limit as `max_request_bytes` (both set: must agree).
    pub max_message_bytes: Option<usize>,
    /// See [`Cli::plaintext`].
    pub plaintext: Option<bool>,
    /// See [`Cli::max_connections`].
    pub max_connections: Option<usize>,
    /// See [`Cli::max_connections_per_ip`].
    pub max_connections_per_ip: Option<usize>,
    /// See [`Cli::idle_timeout_s`].
    pub idle_timeout_s: Option<f64>,
    /// See [`Cli::tls_handshake_timeout_s`].
    pub tls_handshake_timeout_s: Option<f64>,
    /// See [`Cli::http2_keepalive_interval_s`].
    pub http2_keepalive_interval_s: Option<f64>,
    /// See [`Cli::http2_keepalive_timeout_s`].
    pub http2_keepalive_timeout_s: Option<f64>,
    /// See [`Cli::range_margin`].
    pub range_margin: Option<f64>,
}

/// Why the configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML file could not be read.
    #[error("config {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML file is not valid.
    #[error("config {path}: {source}")]
    Toml {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        source: toml::de::Error,
    },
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
    /// Explicit ONNX Runtime library.
    pub ort_lib: Option<PathBuf>,
    /// Worker threads.
    pub workers: usize,
    /// Queue capacity in requests.
    pub queue_capacity: usize,
    /// Intra-op threads per session.
    pub intra_threads: usize,
    /// Largest request in bytes.
    pub max_request_bytes: usize,
    /// Drain time after SIGTERM.
    pub drain_timeout: Duration,
    /// TLS key pair and optional client CA; `None` only when plaintext was asked for.
    pub tls: Option<TlsFiles>,
    /// Bearer token file; `None`: no token needed.
    pub auth_tokens: Option<PathBuf>,
    /// Per-client call (stream) limit; `None`: unlimited.
    pub max_streams_per_client: Option<usize>,
    /// Per-client sustained request rate; `None`: unlimited.
    pub max_requests_per_second_per_client: Option<f64>,
    /// Connection caps and timeouts of the gRPC port.
    pub connections: ConnectionSettings,
    /// Range widths beyond the package's statistics that inputs and outputs may reach (0: off).
    pub range_margin: f64,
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

/// Flags over the file for the transport: TLS files or an explicit plaintext.
fn merge_tls(cli: &Cli, file: &FileConfig) -> Result<Option<TlsFiles>, ConfigError> {
    let cert = cli.tls_cert.clone().or_else(|| file.tls_cert.clone());
    let key = cli.tls_key.clone().or_else(|| file.tls_key.clone());
    let client_ca = cli
        .tls_client_ca
        .clone()
        .or_else(|| file.tls_client_ca.clone());
    let plaintext = cli.plaintext || file.plaintext.unwrap_or(false);
    match (cert, key) {
        (Some(cert), Some(key)) if !plaintext => Ok(Some(TlsFiles {
            cert,
            key,
            client_ca,
        })),
        (Some(_), Some(_)) => Err(ConfigError::Invalid(
            "--plaintext contradicts --tls-cert/--tls-key: pass one or the other".into(),
        )),
        (Some(_), None) | (None, Some(_)) => Err(ConfigError::Invalid(
            "--tls-cert and --tls-key go together: pass both".into(),
        )),
        (None, None) if client_ca.is_some() => Err(ConfigError::Invalid(
            "--tls-client-ca needs --tls-cert and --tls-key (mutual TLS is TLS)".into(),
        )),
        (None, None) if plaintext => Ok(None),
        (None, None) => Err(ConfigError::Invalid(NO_TLS_MESSAGE.into())),
    }
}

/// `max_message_bytes` (flag, then file) and the older `max_request_bytes` key name one limit.
fn merge_message_bytes(cli: &Cli, file: &FileConfig) -> Result<usize, ConfigError> {
    if let (Some(a), Some(b)) = (file.max_message_bytes, file.max_request_bytes)
        && a != b
    {
        return Err(ConfigError::Invalid(format!(
            "config: max_message_bytes {a} and max_request_bytes {b} disagree (they are one limit)"
        )));
    }
    let bytes = cli
        .max_message_bytes
        .or(file.max_message_bytes)
        .or(file.max_request_bytes)
        .unwrap_or(DEFAULT_MAX_REQUEST_BYTES);
    if bytes == 0 {
        return Err(ConfigError::Invalid(
            "--max-message-bytes must be at least 1".into(),
        ));
    }
    Ok(bytes)
}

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
}

/// A duration flag in seconds (flag, then file, then `default`): positive, at most a day.
fn merge_seconds(
    flag: &str,
    cli: Option<f64>,
    file: Option<f64>,
    default: f64,
) -> Result<Duration, ConfigError> {
    let s = cli.or(file).unwrap_or(default);
    if !(s > 0.0 && s <= MAX_CONNECTION_TIMEOUT_S) {
        return Err(ConfigError::Invalid(format!(
            "--{flag} {s} must be a number of seconds in (0, {MAX_CONNECTION_TIMEOUT_S}]"
        )));
    }
    Ok(Duration::from_secs_f64(s))
}

/// Flags over the file over defaults for the connection settings, with range checks.
fn merge_connections(cli: &Cli, file: &FileConfig) -> Result<ConnectionSettings, ConfigError> {
    let max_connections = cli
        .max_connections
        .or(file.max_connections)
        .unwrap_or(DEFAULT_MAX_CONNECTIONS);
    let max_connections_per_ip = cli
        .max_connections_per_ip
        .or(file.max_connections_per_ip)
        .unwrap_or(DEFAULT_MAX_CONNECTIONS_PER_IP);
    if max_connections == 0 || max_connections_per_ip == 0 {
        return Err(ConfigError::Invalid(
            "--max-connections and --max-connections-per-ip must be at least 1".into(),
        ));
    }
    Ok(ConnectionSettings {
        max_connections,
        max_connections_per_ip,
        idle_timeout: merge_seconds(
            "idle-timeout-s",
            cli.idle_timeout_s,
            file.idle_timeout_s,
            DEFAULT_IDLE_TIMEOUT_S,
        )?,
        tls_handshake_timeout: merge_seconds(
            "tls-handshake-timeout-s",
            cli.tls_handshake_timeout_s,
            file.tls_handshake_timeout_s,
            DEFAULT_TLS_HANDSHAKE_TIMEOUT_S,
        )?,
        http2_keepalive_interval: merge_seconds(
            "http2-keepalive-interval-s",
            cli.http2_keepalive_interval_s,
            file.http2_keepalive_interval_s,
            DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S,
        )?,
        http2_keepalive_timeout: merge_seconds(
            "http2-keepalive-timeout-s",
            cli.http2_keepalive_timeout_s,
            file.http2_keepalive_timeout_s,
            DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S,
        )?,
    })
}

fn parse_addr(s: &str) -> Result<SocketAddr, ConfigError> {
    s.parse()
        .map_err(|e| ConfigError::Invalid(format!("address {s}: {e}")))
}

/// Reads a TOML config file.
pub fn read_file(path: &Path) -> Result<FileConfig, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    toml::from_str(&text).map_err(|source| ConfigError::Toml {
        path: path.to_path_buf(),
        source,
    })
}

impl ServerConfig {
    /// Flags over the file (if `--config` names one) over defaults.
    pub fn from_cli(cli: Cli) -> Result<Self, ConfigError> {
        let file = match &cli.config {
            Some(p) => read_file(p)?,
            None => FileConfig::default(),
        };
        Self::merge(cli, file)
    }

    /// Flags over `file` over defaults, with range checks.
    pub fn merge(cli: Cli, file: FileConfig) -> Result<Self, ConfigError> {
        // Read before `model` moves out of `cli`; their errors come after the missing-model one.
        let max_request_bytes = merge_message_bytes(&cli, &file);
        let tls = merge_tls(&cli, &file);
        let connections = merge_connections(&cli, &file);
        let auth_tokens = cli.auth_tokens.clone().or_else(|| file.auth_tokens.clone());
        let model = cli.model.or(file.model).ok_or_else(|| {
            ConfigError::Invalid(
                "no model package: pass --model DIR (or `model` in --config)".into(),
            )
        })?;
        let max_batch = cli
            .max_batch
            .or(file.max_batch)
            .unwrap_or(DEFAULT_MAX_BATCH);
        if max_batch == 0 {
            return Err(ConfigError::Invalid(
                "--max-batch must be at least 1".into(),
            ));
        }
        let max_wait_ms = cli
            .max_wait_ms
            .or(file.max_wait_ms)
            .unwrap_or(DEFAULT_MAX_WAIT_MS);
        if !(0.0..=MAX_WAIT_LIMIT_MS).contains(&max_wait_ms) {
            return Err(ConfigError::Invalid(format!(
                "--max-wait-ms {max_wait_ms} must be in 0..={MAX_WAIT_LIMIT_MS}"
            )));
        }
        let workers = file.workers.unwrap_or(DEFAULT_WORKERS);
        if workers == 0 {
            return Err(ConfigError::Invalid("workers must be at least 1".into()));
        }
        let max_streams_per_client = cli.max_streams_per_client.or(file.max_streams_per_client);
        if max_streams_per_client == Some(0) {
            return Err(ConfigError::Invalid(
                "--max-streams-per-client must be at least 1".into(),
            ));
        }
        let max_requests_per_second_per_client = cli
            .max_requests_per_second_per_client
            .or(file.max_requests_per_second_per_client);
        if let Some(r) = max_requests_per_second_per_client
            && !(r.is_finite() && r > 0.0)
        {
            return Err(ConfigError::Invalid(format!(
                "--max-requests-per-second-per-client {r} must be a positive number"
            )));
        }
        let range_margin = cli
            .range_margin
            .or(file.range_margin)
            .unwrap_or(DEFAULT_RANGE_MARGIN);
        if !(range_margin.is_finite() && range_margin >= 0.0) {
            return Err(ConfigError::Invalid(format!(
                "--range-margin {range_margin} must be a finite number >= 0 (0 disables the range checks)"
            )));
        }
        let max_request_bytes = max_request_bytes?;
        let tls = tls?;
        let connections = connections?;
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        let drain_s = file.drain_timeout_s.unwrap_or(DEFAULT_DRAIN_TIMEOUT_S);
        if !(drain_s.is_finite() && drain_s >= 0.0) {
            return Err(ConfigError::Invalid(format!(
                "drain_timeout_s {drain_s} must be >= 0"
            )));
        }
        Ok(ServerConfig {
            model,
            listen: match cli.listen.or(file.listen) {
                Some(a) => a,
                None => parse_addr(DEFAULT_LISTEN)?,
            },
            metrics: match cli.metrics.or(file.metrics) {
                Some(a) => a,
                None => parse_addr(DEFAULT_METRICS)?,
            },
            device: cli.device.or(file.device).unwrap_or(Device::Cpu),
            tensorrt: file.tensorrt.unwrap_or(false),
            device_id: file.device_id.unwrap_or(0),
            max_batch,
            max_wait: Duration::from_secs_f64(max_wait_ms / 1e3),
            steps: cli.steps.or(file.steps),
            ort_lib: cli.ort_lib.or(file.ort_lib),
            workers,
            queue_capacity: file
                .queue_capacity
                .unwrap_or(max_batch * workers * QUEUE_BATCHES_PER_WORKER)
                .max(1),
            intra_threads: file.intra_threads.unwrap_or((cores / workers).max(1)),
            max_request_bytes,
            drain_timeout: Duration::from_secs_f64(drain_s),
            tls,
            auth_tokens,
            max_streams_per_client,
            max_requests_per_second_per_client,
            range_margin,
            connections,
        })
    }
}

#[cfg(test)]
mod tests {

    use super::*;

    fn cli(args: &[&str]) -> Cli {
        Cli::try_parse_from(std::iter::once("abp-server").chain(args.iter().copied())).unwrap()
    }

    #[test]
    fn connection_settings_have_defaults_flags_win_and_bad_values_are_refused() {
        let base = ["--model", "m", "--plaintext"];
        let c = ServerConfig::merge(cli(&base), FileConfig::default()).unwrap();
        assert_eq!(
            c.connections,
            ConnectionSettings {
                max_connections: DEFAULT_MAX_CONNECTIONS,
                max_connections_per_ip: DEFAULT_MAX_CONNECTIONS_PER_IP,
                idle_timeout: Duration::from_secs_f64(DEFAULT_IDLE_TIMEOUT_S),
                tls_handshake_timeout: Duration::from_secs_f64(DEFAULT_TLS_HANDSHAKE_TIMEOUT_S),
                http2_keepalive_interval: Duration::from_secs_f64(
                    DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S
                ),
                http2_keepalive_timeout: Duration::from_secs_f64(DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S),
            }
        );
        let file: FileConfig = toml::from_str(
            "max_connections = 100\nmax_connections_per_ip = 10\nidle_timeout_s = 5.0\n\
             tls_handshake_timeout_s = 2.0\nhttp2_keepalive_interval_s = 7.0\nhttp2_keepalive_timeout_s = 3.0\n",
        )
        .unwrap();
        let flags = [
            &base[..],
            &["--max-connections-per-ip", "4", "--idle-timeout-s", "0.5"],
        ]
        .concat();
        let c = ServerConfig::merge(cli(&flags), file).unwrap().connections;
        assert_eq!((c.max_connections, c.max_connections_per_ip), (100, 4));
        assert_eq!(
            (
                c.idle_timeout,
                c.tls_handshake_timeout,
                c.http2_keepalive_interval,
                c.http2_keepalive_timeout
            ),
            (
                Duration::from_millis(500),
                Duration::from_secs(2),
                Duration::from_secs(7),
                Duration::from_secs(3)
            )
        );
        for bad in [
            &["--max-connections", "0"][..],
            &["--max-connections-per-ip", "0"],
            &["--idle-timeout-s", "0"],
            &["--tls-handshake-timeout-s=-1"],
            &["--http2-keepalive-interval-s", "NaN"],
            &["--http2-keepalive-timeout-s", "1e30"],
        ] {
            let args = [&base[..], bad].concat();
            assert!(
                ServerConfig::merge(cli(&args), FileConfig::default()).is_err(),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn flags_win_over_the_file_and_defaults_fill_the_rest() {
        let file: FileConfig = toml::from_str(
            "model = \"/m\"\nmax_batch = 8\nmax_wait_ms = 5.0\nworkers = 3\nlisten = \"127.0.0.1:7000\"\n",
        )
        .unwrap();
        let c = ServerConfig::merge(
            cli(&["--max-batch", "32", "--steps", "4", "--plaintext"]),
            file,
        )
        .unwrap();
        assert_eq!(c.model, PathBuf::from("/m"));
        assert_eq!(
            (c.max_batch, c.max_wait, c.workers, c.steps),
            (32, Duration::from_millis(5), 3, Some(4))
        );
        assert_eq!(c.listen, parse_addr("127.0.0.1:7000").unwrap());
        assert_eq!(c.metrics, parse_addr(DEFAULT_METRICS).unwrap());
        assert_eq!(
            (c.device, c.queue_capacity),
            (Device::Cpu, 32 * 3 * QUEUE_BATCHES_PER_WORKER)
        );
    }

    #[test]
    fn every_flag_parses() {
        let c = cli(&[
            "--model",
            "m",
            "--listen",
            "127.0.0.1:0",
            "--metrics",
            "127.0.0.1:0",
            "--device",
            "cuda",
            "--max-batch",
            "4",
            "--max-wait-ms",
            "0.5",
            "--steps",
            "7",
            "--config",
            "c.toml",
            "--ort-lib",
            "/lib.so",
            "--tls-cert",
            "s.crt",
            "--tls-key",
            "s.key",
            "--tls-client-ca",
            "ca.crt",
            "--auth-tokens",
            "tokens",
            "--max-streams-per-client",
            "4",
            "--max-requests-per-second-per-client",
            "120",
            "--max-message-bytes",
            "1024",
        ]);
        assert_eq!(
            (
                c.max_streams_per_client,
                c.max_requests_per_second_per_client,
                c.max_message_bytes
            ),
            (Some(4), Some(120.0), Some(1024))
        );
        let merged = ServerConfig::merge(c.clone(), FileConfig::default()).unwrap();
        assert_eq!(
            merged.tls,
            Some(TlsFiles {
                cert: "s.crt".into(),
                key: "s.key".into(),
                client_ca: Some("ca.crt".into())
            })
        );
        assert_eq!(merged.auth_tokens, Some(PathBuf::from("tokens")));
        assert_eq!(merged.max_request_bytes, 1024);
        assert_eq!(c.device, Some(Device::Cuda));
        assert_eq!(
            (c.max_batch, c.max_wait_ms, c.steps),
            (Some(4), Some(0.5), Some(7))
        );
    }

    #[test]
    fn bad_values_are_refused() {
        assert!(
            ServerConfig::merge(cli(&[]), FileConfig::default())
                .unwrap_err()
                .to_string()
                .contains("--model")
        );
        assert!(
            ServerConfig::merge(
                cli(&["--model", "m", "--max-batch", "0"]),
                FileConfig::default()
            )
            .is_err()
        );
        assert!(
            ServerConfig::merge(
                cli(&["--model", "m", "--max-wait-ms", "5000"]),
                FileConfig::default()
            )
            .is_err()
        );
        assert!(toml::from_str::<FileConfig>("modle = \"x\"").is_err());
    }

    fn merge_err(args: &[&str], file: &str) -> String {
        let file: FileConfig = toml::from_str(file).unwrap();
        ServerConfig::merge(cli(args), file)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn no_tls_without_plaintext_is_refused_with_one_line() {
        assert_eq!(merge_err(&["--model", "m"], ""), NO_TLS_MESSAGE);
        assert!(!NO_TLS_MESSAGE.contains('\n'));
        assert!(merge_err(&["--model", "m", "--tls-cert", "c"], "").contains("--tls-key"));
        assert!(
            merge_err(
                &["--model", "m", "--plaintext", "--tls-client-ca", "ca"],
                ""
            )
            .contains("needs --tls-cert")
        );
        assert!(
            merge_err(
                &[
                    "--model",
                    "m",
                    "--plaintext",
                    "--tls-cert",
                    "c",
                    "--tls-key",
                    "k"
                ],
                ""
            )
            .contains("contradicts")
        );
        assert!(
            merge_err(
                &[
                    "--model",
                    "m",
                    "--plaintext",
                    "--max-streams-per-client",
                    "0"
                ],
                ""
            )
            .contains("at least 1")
        );
        assert!(
            merge_err(
                &[
                    "--model",
                    "m",
                    "--plaintext",
                    "--max-requests-per-second-per-client",
                    "0"
                ],
                ""
            )
            .contains("positive")
        );
    }

    #[test]
    fn security_keys_come_from_the_file_and_flags_win() {
        let file: FileConfig = toml::from_str(
            "model = \"m\"\ntls_cert = \"f.crt\"\ntls_key = \"f.key\"\nauth_tokens = \"f.tokens\"\n\
             max_streams_per_client = 2\nmax_requests_per_second_per_client = 10.0\nmax_message_bytes = 4096\n",
        )
        .unwrap();
        let c = ServerConfig::merge(
            cli(&["--tls-cert", "c.crt", "--max-streams-per-client", "8"]),
            file.clone(),
        )
        .unwrap();
        assert_eq!(
            c.tls,
            Some(TlsFiles {
                cert: "c.crt".into(),
                key: "f.key".into(),
                client_ca: None
            })
        );
        assert_eq!(
            (
                c.max_streams_per_client,
                c.max_requests_per_second_per_client
            ),
            (Some(8), Some(10.0))
        );
        assert_eq!(
            (c.auth_tokens, c.max_request_bytes),
            (Some(PathBuf::from("f.tokens")), 4096)
        );
        // The flag wins over both file keys of the one message limit.
        let c = ServerConfig::merge(cli(&["--max-message-bytes", "100"]), file).unwrap();
        assert_eq!(c.max_request_bytes, 100);
        // The old key alone still sets it; both disagreeing is an error.
        let c = ServerConfig::merge(
            cli(&["--model", "m", "--plaintext"]),
            toml::from_str("max_request_bytes = 777\n").unwrap(),
        )
        .unwrap();
        assert_eq!(c.max_request_bytes, 777);
        assert!(
            merge_err(
                &["--model", "m", "--plaintext"],
                "max_request_bytes = 1\nmax_message_bytes = 2\n"
            )
            .contains("disagree")
        );
        let c = ServerConfig::merge(
            cli(&["--model", "m"]),
            toml::from_str("plaintext = true\n").unwrap(),
        )
        .unwrap();
        assert_eq!(c.tls, None);
    }
}
