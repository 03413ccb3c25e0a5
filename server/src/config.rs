//! Configuration: command-line flags (clap) over an optional TOML file over defaults.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Parser;
use serde::Deserialize;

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
            max_request_bytes: file.max_request_bytes.unwrap_or(DEFAULT_MAX_REQUEST_BYTES),
            drain_timeout: Duration::from_secs_f64(drain_s),
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly on purpose

    use super::*;

    fn cli(args: &[&str]) -> Cli {
        Cli::try_parse_from(std::iter::once("abp-server").chain(args.iter().copied())).unwrap()
    }

    #[test]
    fn flags_win_over_the_file_and_defaults_fill_the_rest() {
        let file: FileConfig = toml::from_str(
            "model = \"/m\"\nmax_batch = 8\nmax_wait_ms = 5.0\nworkers = 3\nlisten = \"127.0.0.1:7000\"\n",
        )
        .unwrap();
        let c = ServerConfig::merge(cli(&["--max-batch", "32", "--steps", "4"]), file).unwrap();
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
        ]);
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
}
