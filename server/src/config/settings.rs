//! The server's one settings struct, its flags and its defaults: what `--help`, the TOML file, the
//! `ABP_SERVER_*` environment and `--print-config` all speak.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

use clap::Parser;
use serde::{Deserialize, Serialize};

use crate::package::layouts::LayoutChoice;
use crate::ranges::DEFAULT_RANGE_MARGIN;
use crate::runtime::Device;

/// Environment variables with this prefix set settings: `ABP_SERVER_MAX_BATCH=8` sets `max_batch`.
pub const ENV_PREFIX: &str = "ABP_SERVER_";
/// The sampler's initial noise as trained: standard normal, unscaled.
pub const DEFAULT_NOISE_SCALE: f64 = 1.0;
/// Default gRPC address: every interface, the robots connect over the network.
pub const DEFAULT_LISTEN: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::UNSPECIFIED), 50051);
/// Default metrics address.
pub const DEFAULT_METRICS: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::UNSPECIFIED), 9464);
/// Default largest batch.
pub const DEFAULT_MAX_BATCH: usize = 16;
/// Default wait for more requests after a batch's first, in milliseconds: none. Batches still form
/// from the requests that queue up while the workers are busy (16 robots on the oracle average 15 per
/// batch), and a window would only add its length to a lone robot's latency (`benches/grpc_roundtrip`).
pub const DEFAULT_MAX_WAIT_MS: f64 = 0.0;
/// Default number of worker threads (session pairs).
pub const DEFAULT_WORKERS: usize = 2;
/// Default queue capacity in batches: `max_batch * workers * this` requests may wait (1024 with the
/// defaults).
///
/// Sized so that a fleet the CPU can serve is never refused: each robot has at most one request in
/// flight, so a queue at least as long as the fleet never fills. Measured on the oracle (release
/// builds, server and load tester on one 2-core VM, `abp-loadtest --find-capacity` at 30 Hz, README
/// "Sizing"): with the former 4 batches (128 requests) refusals began at 256 robots and were the
/// first limit at 320, with the server at 21 % of its cores; with room for 512, 768 robots held with
/// nothing refused and the CPU was the limit at 832 robots (host 99 % busy, 71 refusals as the queue
/// filled behind it). 1024 is the next power of two above that saturated fleet, and a full queue
/// drains in about 1024 / 22,000 requests per s = 47 ms, far inside the 517 ms round-trip budget:
/// it does not turn refusals into answers too late to use. With this default and the host also busy
/// with other work, 320 robots held and the CPU, not the queue, was the limit at 352 (0 refused).
pub const QUEUE_BATCHES_PER_WORKER: usize = 32;
/// Default largest request, in bytes (room for a few camera frames).
pub const DEFAULT_MAX_REQUEST_BYTES: usize = 16 * 1024 * 1024;
/// Default time to finish in-flight requests after SIGTERM, in seconds.
pub const DEFAULT_DRAIN_TIMEOUT_S: f64 = 30.0;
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
/// Default most HTTP/2 streams (calls) open at once on one connection, sent to the peer as
/// `SETTINGS_MAX_CONCURRENT_STREAMS`: a robot holds one `StreamPredict` and a few unary calls; the
/// harness's busiest single connection (20 unary calls and a stream while draining) fits too.
pub const DEFAULT_MAX_CONCURRENT_STREAMS_PER_CONNECTION: u32 = 32;
/// Default most calls open at once per client named by a bearer token or a TLS certificate (one
/// robot: its `StreamPredict`, a `GetPolicySpec`, a few probes). Clients named only by their
/// address (no token, no client certificate) may be a whole fleet behind one NAT: they have no
/// default limit, and their memory is bounded by the body budget and the per-connection limits.
pub const DEFAULT_MAX_STREAMS_PER_CLIENT: usize = 8;
/// Default budget of bytes of unfinished request messages held across all connections (one
/// connection holds at most twice `max_message_bytes` of it): bounds what peers that never finish
/// their messages make the server hold (`crate::body_budget`).
pub const DEFAULT_MAX_BODY_BYTES_IN_FLIGHT: usize = 256 * 1024 * 1024;
/// Default time between HTTP/2 keep-alive pings on a quiet connection, in seconds.
pub const DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S: f64 = 30.0;
/// Default time to wait for a keep-alive ping's acknowledgement before closing, in seconds.
pub const DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S: f64 = 10.0;
/// Default time a stream told to move (`max_connection_age_s`) goes on being served, in seconds:
/// far more than a client needs to open its next stream (milliseconds on a LAN), short enough that
/// a client that ignores the flag moves soon after.
pub const DEFAULT_MAX_CONNECTION_AGE_GRACE_S: f64 = 10.0;

abp_config::settings! {
    /// Every setting of the server, merged from defaults < `--config` file < `ABP_SERVER_*` < flags
    /// (see `abp_config`); [`crate::config::ServerConfig::from_settings`] checks it. The keys are the
    /// TOML keys and the flag names (`max_batch` is `--max-batch`); server/README.md has the table.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Settings;

    /// `abp-server` command line: one flag per [`Settings`] key (the tuning keys `workers`,
    /// `queue_capacity`, `intra_threads`, `tensorrt`, `device_id`, `drain_timeout_s` are file or
    /// environment only), each `None` unless given, plus `--config` and `--print-config`. Defaults in
    /// `--help` come from `Settings::default()` (`abp_config::parse_flags`).
    #[derive(Debug, Clone, Default, Parser, Serialize)]
    #[command(
        name = "abp-server",
        version,
        about = "ABPolicy gRPC policy server (ONNX Runtime, flow sampler, cross-robot batching)",
        after_help = "Every key can also be set in the --config file (same name, snake_case) or as an \
                      ABP_SERVER_<KEY> environment variable; flags win over the environment, which wins \
                      over the file, which wins over the defaults."
    )]
    pub struct Cli {
        /// TOML configuration file; the environment and flags win over it.
        #[arg(long, value_name = "FILE")]
        #[serde(skip)]
        pub config: Option<PathBuf>,
        /// Print the effective configuration (all layers merged) as TOML and exit.
        #[arg(long)]
        #[serde(skip)]
        pub print_config: bool,
    }

    keys {
        /// Model package directory; required (no default).
        model?: PathBuf => flag {
            /// Model package directory (policy.json, encoder.onnx, velocity.onnx).
            #[arg(long, value_name = "DIR")]
        };
        /// gRPC listen address.
        listen: SocketAddr = DEFAULT_LISTEN => flag {
            /// gRPC listen address (port 0 picks a free port; the bound address is printed).
            #[arg(long, value_name = "ADDR")]
        };
        /// Prometheus metrics listen address.
        metrics: SocketAddr = DEFAULT_METRICS => flag {
            /// Prometheus metrics listen address (`/metrics`).
            #[arg(long, value_name = "ADDR")]
        };
        /// Execution provider.
        device: Device = Device::default() => flag {
            /// Execution provider.
            #[arg(long, value_enum)]
        };
        /// With `device = "cuda"`: register TensorRT ahead of CUDA.
        tensorrt: bool = false;
        /// GPU ordinal.
        device_id: i32 = 0;
        /// Most requests in one batch.
        max_batch: usize = DEFAULT_MAX_BATCH => flag {
            /// Most requests in one batch.
            #[arg(long, value_name = "N")]
        };
        /// Longest wait for more requests after a batch's first, in milliseconds.
        max_wait_ms: f64 = DEFAULT_MAX_WAIT_MS => flag {
            /// Longest wait for more requests after a batch's first, in milliseconds.
            #[arg(long, value_name = "X")]
        };
        /// Scale of the sampler's initial noise, in [0, 1]: 1 samples the policy as trained (the
        /// paper's); lower values draw chunks nearer the flow's centre, so chunks asked a tick apart
        /// differ less (0: one chunk per observation, whatever the seed).
        noise_scale: f64 = DEFAULT_NOISE_SCALE => flag {
            /// Scale of the sampler's initial noise, 0..=1 (1: as trained; 0: one chunk per observation).
            #[arg(long, value_name = "S")]
        };
        /// Default denoising steps; unset: policy.json's `sampler.steps`.
        steps?: u32 => flag {
            /// Default denoising steps K (overrides policy.json's sampler.steps).
            #[arg(long, value_name = "K")]
        };
        /// Which of the package's graph layouts the workers run (docs/model-package.md "Layouts").
        layout: LayoutChoice = LayoutChoice::default() => flag {
            /// Graph layout: auto (the fastest the package has), per-step, hoisted or unrolled.
            #[arg(long, value_enum)]
        };
        /// Bind the graphs' inputs and outputs (I/O binding): the encoder's conditions stay on the
        /// device and go to the denoising graph once per chunk, not at every step. Unset: on with
        /// `device = "cuda"`, off on the CPU, where there is no upload to save and the bound path
        /// copies the host inputs (ort rc.15) and allocates more per chunk. `false` passes every
        /// input to every run (the path the binding is tested against).
        io_binding?: bool;
        /// With `device = "cuda"` and `layout = "unrolled"`: capture `sample.onnx` as CUDA graphs
        /// (one per batch size) and replay them. ONNX Runtime's CUDA graphs need every input and
        /// output at a fixed device address (I/O binding into buffers kept per batch size) and fixed
        /// shapes; the per-step and hoisted layouts run K graphs per chunk on the host's Euler
        /// update, so only the unrolled layout can, and the CPU device has no CUDA graphs.
        cuda_graph: bool = false => switch {
            /// Replay sample.onnx as CUDA graphs, one per batch size (needs --device cuda --layout unrolled).
            #[arg(long)]
        };
        /// ONNX Runtime library; unset: `ORT_DYLIB_PATH`, else the repository's `.cache`.
        ort_lib?: PathBuf => flag {
            /// ONNX Runtime shared library (else ORT_DYLIB_PATH, else the repository's .cache).
            #[arg(long, value_name = "FILE")]
        };
        /// Worker threads, each with its own session pair.
        workers: usize = DEFAULT_WORKERS;
        /// Requests that may wait before RESOURCE_EXHAUSTED; unset: `max_batch * workers * 32`.
        queue_capacity?: usize;
        /// ONNX Runtime intra-op threads per session; unset: cores / workers.
        intra_threads?: usize;
        /// Requests whose JPEG images decode at once, each on a blocking thread; unset: the cores.
        decode_threads?: usize;
        /// Largest request message in bytes (older key name: `max_request_bytes`).
        max_message_bytes: usize = DEFAULT_MAX_REQUEST_BYTES => flag {
            /// Largest request message in bytes (the gRPC decode limit and the spec's max_request_bytes).
            // Listed in --help after --max-requests-per-second-per-client, where it always was:
            // clap orders by (display order, name), and `plaintext`, next to it there, is 20th.
            #[arg(long, value_name = "B", display_order = 20)]
        };
        /// Seconds to finish in-flight requests after SIGTERM.
        drain_timeout_s: f64 = DEFAULT_DRAIN_TIMEOUT_S;
        /// TLS certificate chain (PEM); goes with `tls_key`.
        tls_cert?: PathBuf => flag {
            /// TLS certificate chain (PEM) the server presents; needs --tls-key.
            #[arg(long, value_name = "FILE")]
        };
        /// TLS private key (PEM) of `tls_cert`.
        tls_key?: PathBuf => flag {
            /// TLS private key (PEM) of --tls-cert.
            #[arg(long, value_name = "FILE")]
        };
        /// CA certificate(s) for mutual TLS.
        tls_client_ca?: PathBuf => flag {
            /// CA certificate(s) (PEM) for mutual TLS: every client must present a certificate they signed.
            #[arg(long, value_name = "FILE")]
        };
        /// Bearer token file; unset: no token needed.
        auth_tokens?: PathBuf => flag {
            /// Bearer tokens, one per line (`name:token` or a bare token; `#` starts a comment).
            #[arg(long, value_name = "FILE")]
        };
        /// Open calls per client; unset: `DEFAULT_MAX_STREAMS_PER_CLIENT` for clients named by a token
        /// or certificate, unlimited for clients named by address.
        max_streams_per_client?: usize => flag {
            /// Most gRPC calls (streams) one client may have open at once; beyond it RESOURCE_EXHAUSTED.
            /// Unset: 8 for a client named by a token or certificate, no limit for one named by address.
            #[arg(long, value_name = "N")]
        };
        /// Most HTTP/2 streams open at once on one connection (`SETTINGS_MAX_CONCURRENT_STREAMS`).
        max_concurrent_streams_per_connection: u32 = DEFAULT_MAX_CONCURRENT_STREAMS_PER_CONNECTION => flag {
            /// Most HTTP/2 streams open at once on one connection (SETTINGS_MAX_CONCURRENT_STREAMS).
            #[arg(long, value_name = "N")]
        };
        /// Bytes of unfinished request messages the server holds across all connections.
        max_body_bytes_in_flight: usize = DEFAULT_MAX_BODY_BYTES_IN_FLIGHT => flag {
            /// Bytes of unfinished request messages held across all connections (one connection: at most
            /// twice --max-message-bytes); a message that would go over waits 2 s, then RESOURCE_EXHAUSTED.
            #[arg(long, value_name = "B")]
        };
        /// Sustained requests per second per client; unset: unlimited.
        max_requests_per_second_per_client?: f64 => flag {
            /// Sustained requests per second one client may send (token bucket, one second of burst).
            #[arg(long, value_name = "R")]
        };
        /// Serve without TLS (only on a trusted network).
        plaintext: bool = false => switch {
            /// Serve without TLS (only on a trusted network); required when no --tls-cert is given.
            #[arg(long)]
        };
        /// Most open gRPC connections from all sources.
        max_connections: usize = DEFAULT_MAX_CONNECTIONS => flag {
            /// Most open gRPC connections from all sources. At the cap a new connection evicts the
            /// longest-idle one without an open call and is refused only when every one carries a call;
            /// lowered at start-up to the file-descriptor limit less 256.
            #[arg(long, value_name = "N")]
        };
        /// Most open gRPC connections from one IP address.
        max_connections_per_ip: usize = DEFAULT_MAX_CONNECTIONS_PER_IP => flag {
            /// Most open gRPC connections from one IP address (same eviction rule).
            #[arg(long, value_name = "N")]
        };
        /// Seconds a connection with no open call stays open.
        idle_timeout_s: f64 = DEFAULT_IDLE_TIMEOUT_S => flag {
            /// Seconds a connection with no open call stays open.
            #[arg(long, value_name = "S")]
        };
        /// Seconds a TLS handshake may take.
        tls_handshake_timeout_s: f64 = DEFAULT_TLS_HANDSHAKE_TIMEOUT_S => flag {
            /// Seconds a TLS handshake may take before the connection is closed.
            #[arg(long, value_name = "S")]
        };
        /// Seconds between HTTP/2 keep-alive pings on a quiet connection.
        http2_keepalive_interval_s: f64 = DEFAULT_HTTP2_KEEPALIVE_INTERVAL_S => flag {
            /// Seconds between HTTP/2 keep-alive pings on a quiet connection.
            #[arg(long, value_name = "S")]
        };
        /// Seconds to wait for a keep-alive acknowledgement before closing.
        http2_keepalive_timeout_s: f64 = DEFAULT_HTTP2_KEEPALIVE_TIMEOUT_S => flag {
            /// Seconds to wait for a keep-alive ping's acknowledgement before closing.
            #[arg(long, value_name = "S")]
        };
        /// Mean seconds a connection lives before its streams are told to move (rebalancing); unset: forever.
        max_connection_age_s?: f64 => flag {
            /// Mean seconds a gRPC connection lives (jittered +/-10 % per connection): then its streams'
            /// responses carry `stream_ending`, the client opens its next stream on the least-loaded
            /// replica, and the connection is sent GOAWAY. Unset: connections live forever (a fleet never
            /// rebalances onto a restarted or added replica).
            #[arg(long, value_name = "S")]
        };
        /// Seconds a stream told to move goes on being served before the server ends it.
        max_connection_age_grace_s: f64 = DEFAULT_MAX_CONNECTION_AGE_GRACE_S => flag {
            /// Seconds a stream past its connection's age goes on being served before the server ends it
            /// (status OK); 0 ends it right after its first flagged response.
            #[arg(long, value_name = "S")]
        };
        /// Range widths beyond policy.json's ranges that inputs and outputs may reach (0: off).
        range_margin: f64 = DEFAULT_RANGE_MARGIN => flag {
            /// Input and output range check: a state or extra value, or a served control point, farther
            /// than this many range widths outside its policy.json [min, max] is refused (0 disables the
            /// range checks; non-finite outputs are always refused).
            #[arg(long, value_name = "RANGES")]
        };
        /// Server-advised pacing: under load, every stream response carries the chunk interval the
        /// server can sustain for each stream (`advised_interval_ms`); `false`: never advised.
        pacing: bool = true => flag {
            /// Server-advised pacing (true/false): under load every stream response carries the chunk
            /// interval the server can sustain for each open stream (PredictResponse.advised_interval_ms);
            /// clients that honour it ask less often instead of queueing. false: never advised.
            #[arg(long, value_name = "BOOL")]
        };
        /// Longest chunk interval pacing advises, in milliseconds.
        pacing_max_interval_ms: f64 = crate::pacing::DEFAULT_MAX_INTERVAL_MS => flag {
            /// Longest chunk interval pacing advises, in milliseconds (300: 3.3 chunks/s, above the 3 chunks/s
            /// down to which async + CCR kept its success on the turntable); the shortest is one control period.
            #[arg(long, value_name = "MS")]
        };
        /// Log line format on stderr.
        log_format: abp_logging::LogFormat = abp_logging::LogFormat::default() => flag {
            /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
            #[arg(long, value_enum)]
        };
    }
}

impl Settings {
    /// The layers for `cli`: its `--config` file, the process's `ABP_SERVER_*` variables, its flags;
    /// `max_request_bytes` accepted as the older name of `max_message_bytes`.
    pub fn loader(cli: &Cli) -> abp_config::Loader {
        abp_config::Loader::new(ENV_PREFIX)
            .file(cli.config.as_deref())
            .alias("max_request_bytes", "max_message_bytes")
            .flags(cli)
    }

    /// The merged settings for `cli` (layer errors name the file, variable or flag).
    pub fn load(cli: &Cli) -> Result<Self, abp_config::ConfigError> {
        Self::loader(cli).load()
    }
}
