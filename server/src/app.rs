//! Wiring: ONNX Runtime, the package, one runner per worker, the batcher, the gRPC server (policy,
//! health, reflection) and the metrics server, with one shutdown path.
//!
//! [`prepare`] does the blocking start-up work (library, sessions, checks) and fails with one clear
//! error; [`serve`] binds, prints the bound addresses, serves until the shutdown future resolves,
//! then drains: health goes NOT_SERVING, no new calls or stream requests are taken, in-flight
//! requests are answered, workers finish their batches.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use abp_proto::domain::PolicySpec;
use abp_proto::v1::policy_service_server::PolicyServiceServer;
use tokio_util::sync::CancellationToken;
use tonic_health::ServingStatus;

use crate::batcher::{Batcher, BatcherConfig, OutputShape};
use crate::body_budget::{self, BodyBudget, BodyBudgetLayer};
use crate::config::{ConnectionSettings, ServerConfig, TlsFiles};
use crate::edge::connections::{self, ConnectionLimits, ConnectionTable};
use crate::edge::{self, Audit, ClientLimits, SecurityError, TokenStore};
use crate::engine::{PolicyRunner, RunnerError};
use crate::metrics::{self, Metrics};
use crate::pacing::{Pacing, PacingConfig};
use crate::package::layouts::Precision;
use crate::package::{ModelPackage, PackageError};
use crate::ranges::InputRanges;
use crate::runtime::{OrtRuntime, RuntimeError, SessionOptions};
use crate::sampler::SeedSource;
use crate::service::PolicyServiceImpl;

/// Stdout prefix of the bound gRPC address line (the test harness reads it).
pub const GRPC_ADDR_LINE: &str = "abp-server: grpc listening on ";
/// Stdout prefix of the bound metrics address line.
pub const METRICS_ADDR_LINE: &str = "abp-server: metrics listening on ";

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// ONNX Runtime could not be loaded.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// The package is unusable.
    #[error(transparent)]
    Package(#[from] PackageError),
    /// A worker's sessions could not be built.
    #[error(transparent)]
    Runner(#[from] RunnerError),
    /// A listener could not be bound or a thread spawned.
    #[error("{what}: {source}")]
    Io {
        /// What failed.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The gRPC transport failed.
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reflection could not be set up.
    #[error("reflection: {0}")]
    Reflection(#[source] tonic_reflection::server::Error),
    /// TLS files or the token file are unusable.
    #[error(transparent)]
    Security(#[from] SecurityError),
}

/// Everything built before serving.
pub struct Prepared {
    /// The merged configuration.
    pub config: ServerConfig,
    /// The served spec.
    pub spec: PolicySpec,
    /// The input range checks (package statistics widened by `--range-margin`).
    pub input_ranges: InputRanges,
    /// The running batcher.
    pub batcher: Arc<Batcher>,
    /// The metrics.
    pub metrics: Arc<Metrics>,
    /// The ONNX Runtime library in use.
    pub library: std::path::PathBuf,
    /// The graph layout the workers run and the package's precision, for the start-up lines.
    pub layout: String,
    /// rustls configuration; `None` serves plaintext (asked for explicitly).
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// Accepted bearer tokens; `None`: no token needed.
    pub tokens: Option<TokenStore>,
    /// Connection caps in force (the configured ones lowered to fit `fd_limit`).
    pub connection_limits: ConnectionLimits,
    /// The process's soft file-descriptor limit at start-up; `None`: unlimited or unknown.
    pub fd_limit: Option<u64>,
}

/// HTTP/2 flow-control window of each stream, in bytes (hyper's default, set here so that the
/// memory bound in server/README.md does not move with a dependency): what a peer may send on a
/// stream the server is not reading.
pub const HTTP2_STREAM_WINDOW_BYTES: u32 = 1024 * 1024;
/// HTTP/2 flow-control window of each connection, in bytes (hyper's default): what a peer may send
/// on all of a connection's streams that the server is not reading.
pub const HTTP2_CONNECTION_WINDOW_BYTES: u32 = 1024 * 1024;

/// The configured connection caps lowered to fit `fd_limit` (logged once when lowered).
fn connection_limits(
    c: &ConnectionSettings,
    fd_limit: Option<u64>,
    max_message_bytes: usize,
) -> ConnectionLimits {
    let max_connections = connections::cap_for_fd_limit(c.max_connections, fd_limit);
    if max_connections < c.max_connections {
        tracing::warn!(
            configured = c.max_connections,
            effective = max_connections,
            fd_limit = fd_limit.unwrap_or(0),
            reserve = connections::FD_RESERVE,
            "--max-connections lowered to fit the file-descriptor limit (raise `ulimit -n` to allow more)"
        );
    }
    ConnectionLimits {
        max_connections,
        max_per_ip: c.max_connections_per_ip.min(max_connections),
        idle_timeout: c.idle_timeout,
        body_bytes_per_connection: body_budget::connection_share_bytes(max_message_bytes),
    }
}

/// Whether anyone who reaches the gRPC port may call it: no bearer tokens, no mutual TLS, and a
/// listen address other peers can reach (not loopback).
pub fn is_open_to_the_network(listen: SocketAddr, tokens: bool, tls: Option<&TlsFiles>) -> bool {
    let mutual_tls = tls.is_some_and(|t| t.client_ca.is_some());
    !tokens && !mutual_tls && !listen.ip().is_loopback()
}

/// The `auth` part of the start-up lines: the token count, or a warning when the server is open
/// to the network without authentication.
pub fn auth_description(
    listen: SocketAddr,
    tokens: Option<&TokenStore>,
    tls: Option<&TlsFiles>,
) -> String {
    match tokens {
        Some(t) => format!("{} bearer tokens", t.len()),
        None if is_open_to_the_network(listen, false, tls) => format!(
            "NONE on {listen}: WARNING, any peer that reaches it may call (pass --auth-tokens FILE, or --tls-client-ca FILE)"
        ),
        None => "none".to_owned(),
    }
}

/// Loads ONNX Runtime and the package, builds and checks one session pair per worker and starts
/// the batcher. Blocking.
pub fn prepare(config: ServerConfig) -> Result<Prepared, ServeError> {
    // The cheap checks first: a bad key or token file fails before the model loads.
    let tls = config
        .tls
        .as_ref()
        .map(|t| edge::load_tls(&t.cert, &t.key, t.client_ca.as_deref()))
        .transpose()?;
    let fd_limit = connections::fd_limit();
    let connection_limits =
        connection_limits(&config.connections, fd_limit, config.max_request_bytes);
    let tokens = config
        .auth_tokens
        .as_deref()
        .map(TokenStore::load)
        .transpose()?;
    let runtime = OrtRuntime::init(config.ort_lib.as_deref())?;
    let mut pkg = ModelPackage::load(&config.model, config.steps)?;
    pkg.spec.max_request_bytes = config.max_request_bytes as u64;
    let opts = SessionOptions {
        device: config.device,
        tensorrt: config.tensorrt,
        device_id: config.device_id,
        intra_threads: config.intra_threads,
        layout: config.layout,
        io_binding: config.io_binding,
        cuda_graph: config.cuda_graph,
        noise_scale: config.noise_scale,
    };
    let seeds = Arc::new(SeedSource::from_entropy());
    let runners = (0..config.workers)
        .map(|_| PolicyRunner::new(&runtime, &pkg, &opts, config.max_batch, seeds.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let layout = format!(
        "{}, precision {}",
        runners
            .first()
            .map_or_else(String::new, PolicyRunner::layout),
        pkg.layouts.precision_note()
    );
    if pkg.layouts.precision != Precision::Fp32 && !pkg.layouts.precision_checked {
        tracing::warn!(
            precision = %pkg.layouts.precision,
            "serving a reduced-precision package that has not passed scripts/check-precision.sh"
        );
    }
    let metrics = Arc::new(Metrics::new());
    let pacing = config.pacing_max_interval.map(|max_interval| {
        let rate_hz = pkg.spec.control_rate_hz;
        let min_interval = if rate_hz.is_finite() && rate_hz > 0.0 {
            Duration::from_secs_f64(1.0 / rate_hz).min(max_interval)
        } else {
            Duration::ZERO
        };
        Arc::new(Pacing::new(
            PacingConfig {
                min_interval,
                max_interval,
                workers: config.workers,
                max_batch: config.max_batch,
            },
            Instant::now(),
            metrics.advised_interval_seconds.clone(),
        ))
    });
    let batcher = Batcher::start_paced(
        runners,
        BatcherConfig {
            max_batch: config.max_batch,
            max_wait: config.max_wait,
            queue_capacity: config.queue_capacity,
        },
        OutputShape {
            num_points: pkg.spec.num_control_points(),
            action_dim: pkg.spec.action_dim(),
            model_version: pkg.spec.model_version.clone(),
            ranges: pkg.output_ranges(config.range_margin),
        },
        metrics.clone(),
        pacing,
    )
    .map_err(|source| ServeError::Io {
        what: "starting batch workers".into(),
        source,
    })?;
    let input_ranges = pkg.input_ranges(config.range_margin);
    Ok(Prepared {
        config,
        input_ranges,
        spec: pkg.spec,
        batcher: Arc::new(batcher),
        metrics,
        library: runtime.library,
        layout,
        tls,
        tokens,
        connection_limits,
        fd_limit,
    })
}

/// Human-readable lines describing what is served.
pub fn describe(p: &Prepared) -> Vec<String> {
    let s = &p.spec;
    let o = &s.observation;
    let cameras = if o.cameras.is_empty() {
        "none".to_owned()
    } else {
        o.cameras
            .iter()
            .map(|c| format!("{} {}x{}", c.name, c.width, c.height))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let extras = if o.extras.is_empty() {
        "none".to_owned()
    } else {
        o.extras
            .iter()
            .map(|e| format!("{}{:?}", e.name, e.shape))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let c = &p.config;
    vec![
        format!(
            "abp-server: model {} {} from {}",
            s.model_name,
            s.model_version,
            c.model.display()
        ),
        format!(
            "abp-server: actions D={} {:?}, spline degree {} N={} P={} H={} at {} Hz, refit dims {:?}",
            s.action_dim(),
            s.action_names,
            s.spline.degree,
            s.spline.num_control_points,
            s.spline.history_steps,
            s.spline.horizon_steps,
            s.control_rate_hz,
            s.refit_dims
        ),
        format!(
            "abp-server: observation state {}x{}, cameras {cameras}, extras {extras}; default steps {}",
            o.state_history, o.state_dim, s.default_steps
        ),
        format!("abp-server: graph layout {}", p.layout),
        format!(
            "abp-server: device {}{}, {} workers x {} intra threads, max batch {}, max wait {} ms, queue {}, ONNX Runtime {}",
            c.device,
            if c.tensorrt { " (TensorRT)" } else { "" },
            c.workers,
            c.intra_threads,
            c.max_batch,
            c.max_wait.as_secs_f64() * 1e3,
            c.queue_capacity,
            p.library.display()
        ),
        format!(
            "abp-server: transport {}, auth {}, per-client limits: streams {} (by address: {}), requests/s {}, max message {} bytes, unfinished request bytes {} ({} per connection), streams per connection {}",
            match &c.tls {
                None => "PLAINTEXT".to_owned(),
                Some(t) => match &t.client_ca {
                    Some(ca) => format!("mutual TLS (client CA {})", ca.display()),
                    None => "TLS".to_owned(),
                },
            },
            auth_description(c.listen, p.tokens.as_ref(), c.tls.as_ref()),
            c.max_streams_per_client
                .map_or_else(|| "unlimited".to_owned(), |n| n.to_string()),
            c.max_streams_per_address
                .map_or_else(|| "unlimited".to_owned(), |n| n.to_string()),
            c.max_requests_per_second_per_client
                .map_or_else(|| "unlimited".to_owned(), |r| r.to_string()),
            c.max_request_bytes,
            c.max_body_bytes_in_flight,
            p.connection_limits.body_bytes_per_connection,
            c.max_concurrent_streams_per_connection,
        ),
        describe_connections(p),
        format!(
            "abp-server: range checks {}",
            if c.range_margin > 0.0 {
                format!(
                    "on: inputs and control points within policy.json ranges widened by {} ranges each side",
                    c.range_margin
                )
            } else {
                "off (--range-margin 0): only non-finite control points are refused".to_owned()
            }
        ),
    ]
}

/// The connection caps and timeouts line of [`describe`].
fn describe_connections(p: &Prepared) -> String {
    let (c, l) = (&p.config.connections, &p.connection_limits);
    let lowered = if l.max_connections < c.max_connections {
        format!(
            " (lowered from {} to fit the file-descriptor limit {} less {} reserved)",
            c.max_connections,
            p.fd_limit.unwrap_or(0),
            connections::FD_RESERVE
        )
    } else {
        String::new()
    };
    format!(
        "abp-server: connections: max {}{lowered}, {} per IP, idle timeout {} s, TLS handshake timeout {} s, HTTP/2 keep-alive every {} s (timeout {} s), {}",
        l.max_connections,
        l.max_per_ip,
        l.idle_timeout.as_secs_f64(),
        c.tls_handshake_timeout.as_secs_f64(),
        c.http2_keepalive_interval.as_secs_f64(),
        c.http2_keepalive_timeout.as_secs_f64(),
        c.max_age.map_or_else(
            || "max age none".to_owned(),
            |a| format!(
                "max age {} s +/-{} % (grace {} s)",
                a.max_age.as_secs_f64(),
                crate::edge::age::AGE_JITTER * 100.0,
                a.grace.as_secs_f64()
            )
        ),
    )
}

/// Connections the kernel queues for `accept` (capped by `net.core.somaxconn`): a fleet that
/// reconnects at once, or a flood the accept loop is busy evicting, fills the 128 that std and mio
/// ask for, and every SYN dropped beyond it costs its client a 1 s retransmission.
pub const LISTEN_BACKLOG: u32 = 4096;

async fn bind(addr: SocketAddr, what: &str) -> Result<tokio::net::TcpListener, ServeError> {
    let io = |source| ServeError::Io {
        what: format!("binding {what} on {addr}"),
        source,
    };
    let socket = if addr.is_ipv4() {
        tokio::net::TcpSocket::new_v4()
    } else {
        tokio::net::TcpSocket::new_v6()
    }
    .map_err(io)?;
    // As std and mio do: a restarted server rebinds at once despite connections in TIME_WAIT.
    socket.set_reuseaddr(true).map_err(io)?;
    socket.bind(addr).map_err(io)?;
    socket.listen(LISTEN_BACKLOG).map_err(io)
}

/// Serves until `shutdown` resolves, then drains (see the module docs).
pub async fn serve(
    prepared: Prepared,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    for line in describe(&prepared) {
        println!("{line}");
    }
    let grpc_listener = bind(prepared.config.listen, "gRPC").await?;
    let metrics_listener = bind(prepared.config.metrics, "metrics").await?;
    serve_on(prepared, grpc_listener, metrics_listener, shutdown).await
}

/// [`serve`] on listeners the caller bound (tests and benchmarks bind `127.0.0.1:0` themselves).
pub async fn serve_on(
    prepared: Prepared,
    grpc_listener: tokio::net::TcpListener,
    metrics_listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    let Prepared {
        config,
        spec,
        input_ranges,
        batcher,
        metrics,
        tls,
        tokens,
        connection_limits,
        ..
    } = prepared;
    let local = |l: &tokio::net::TcpListener, what: &str| {
        l.local_addr().map_err(|source| ServeError::Io {
            what: format!("{what} address"),
            source,
        })
    };
    let (grpc_addr, metrics_addr) = (
        local(&grpc_listener, "gRPC")?,
        local(&metrics_listener, "metrics")?,
    );

    let stop = CancellationToken::new();
    let metrics_task = tokio::spawn(metrics::serve(
        metrics_listener,
        metrics.clone(),
        stop.clone(),
    ));

    let (health, health_service) = tonic_health::server::health_reporter();
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(abp_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(ServeError::Reflection)?;
    let policy = PolicyServiceServer::new(
        PolicyServiceImpl::new(
            spec,
            input_ranges,
            batcher.clone(),
            metrics.clone(),
            stop.clone(),
            config.decode_threads,
        )
        .with_connection_age(config.connections.max_age),
    )
    .max_decoding_message_size(config.max_request_bytes);
    let conn = &config.connections;
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(conn.http2_keepalive_interval))
        .http2_keepalive_timeout(Some(conn.http2_keepalive_timeout))
        .max_concurrent_streams(config.max_concurrent_streams_per_connection)
        .initial_stream_window_size(HTTP2_STREAM_WINDOW_BYTES)
        .initial_connection_window_size(HTTP2_CONNECTION_WINDOW_BYTES);
    if let Some(age) = conn.max_age {
        // GOAWAY at the earliest jittered deadline: no new stream opens on an aged connection, and
        // the streams open on it end by their own deadline plus the grace (`edge::age`).
        builder = builder.max_connection_age(age.goaway_after());
    }
    if is_open_to_the_network(config.listen, tokens.is_some(), config.tls.as_ref()) {
        tracing::warn!(
            listen = %config.listen,
            "serving without authentication on a non-loopback address: any peer that reaches it may call \
             (pass --auth-tokens FILE, or --tls-client-ca FILE for mutual TLS)"
        );
    }
    match tls {
        // Each handshake runs in its own task under this timeout, so stalled ones never hold up
        // the accept loop; the connection table bounds how many there are.
        Some(tls) => builder = builder.tls_config(tls.timeout(conn.tls_handshake_timeout))?,
        None => tracing::warn!(
            "serving gRPC in PLAINTEXT (--plaintext): traffic and bearer tokens are readable on the network"
        ),
    }
    let limits = Arc::new(ClientLimits::new(
        config.max_streams_per_client,
        config.max_streams_per_address,
        config.max_requests_per_second_per_client,
    ));
    // One audit log (and its rate limit) for refused calls and refused connections.
    let audit = Arc::new(Audit::new(metrics.clone()));
    let budget = Arc::new(BodyBudget::new(
        config.max_body_bytes_in_flight,
        body_budget::BUDGET_WAIT,
        audit.clone(),
    ));
    let table = Arc::new(ConnectionTable::new(connection_limits, metrics));
    let reaper = tokio::spawn(connections::reap_idle(table.clone(), stop.clone()));
    let grpc = builder
        .layer(edge::layers(tokens, limits, audit.clone()))
        // Innermost: calls refused for auth or limits never have their bodies charged.
        .layer(BodyBudgetLayer::new(budget))
        .add_service(health_service)
        .add_service(reflection)
        .add_service(policy)
        .serve_with_incoming_shutdown(
            connections::incoming(grpc_listener, table, audit),
            stop.clone().cancelled_owned(),
        );
    let grpc_task = tokio::spawn(grpc);
    health
        .set_serving::<PolicyServiceServer<PolicyServiceImpl>>()
        .await;
    health.set_service_status("", ServingStatus::Serving).await;
    println!("{GRPC_ADDR_LINE}{grpc_addr}");
    println!("{METRICS_ADDR_LINE}{metrics_addr}");

    shutdown.await;
    tracing::info!("shutdown requested: draining");
    health
        .set_not_serving::<PolicyServiceServer<PolicyServiceImpl>>()
        .await;
    health
        .set_service_status("", ServingStatus::NotServing)
        .await;
    stop.cancel();
    let result = match tokio::time::timeout(config.drain_timeout, grpc_task).await {
        Ok(Ok(r)) => r.map_err(ServeError::from),
        Ok(Err(join)) => {
            tracing::error!(error = %join, "gRPC server task failed");
            Ok(())
        }
        Err(_) => {
            tracing::warn!(
                timeout_s = config.drain_timeout.as_secs_f64(),
                "drain timed out; closing connections"
            );
            Ok(())
        }
    };
    let drained = tokio::task::spawn_blocking(move || batcher.shutdown()).await;
    if let Err(e) = drained {
        tracing::error!(error = %e, "batch workers did not stop cleanly");
    }
    if let Err(e) = metrics_task.await {
        tracing::warn!(error = %e, "metrics task");
    }
    if let Err(e) = reaper.await {
        tracing::warn!(error = %e, "idle connection reaper task");
    }
    println!("abp-server: stopped");
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tls(client_ca: bool) -> TlsFiles {
        TlsFiles {
            cert: "c.crt".into(),
            key: "c.key".into(),
            client_ca: client_ca.then(|| "ca.crt".into()),
        }
    }

    #[test]
    fn the_auth_line_warns_when_anyone_on_the_network_may_call() {
        let any: SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let public: SocketAddr = "192.0.2.10:50051".parse().unwrap();
        let v6: SocketAddr = "[::]:50051".parse().unwrap();
        let local: SocketAddr = "127.0.0.1:50051".parse().unwrap();
        let local6: SocketAddr = "[::1]:50051".parse().unwrap();
        let tokens = TokenStore::parse("robot:s3cret\nops:s3cret-2\n").unwrap();
        for listen in [any, public, v6] {
            for t in [None, Some(tls(false))] {
                let line = auth_description(listen, None, t.as_ref());
                assert!(
                    line.starts_with(&format!("NONE on {listen}: WARNING")),
                    "{line}"
                );
                assert!(is_open_to_the_network(listen, false, t.as_ref()));
            }
            // Tokens, or mutual TLS, authenticate every caller.
            assert_eq!(
                auth_description(listen, Some(&tokens), None),
                "2 bearer tokens"
            );
            assert!(!is_open_to_the_network(listen, true, None));
            assert_eq!(auth_description(listen, None, Some(&tls(true))), "none");
            assert!(!is_open_to_the_network(listen, false, Some(&tls(true))));
        }
        // Only this host can reach a loopback address.
        for listen in [local, local6] {
            assert_eq!(auth_description(listen, None, None), "none");
            assert!(!is_open_to_the_network(listen, false, None));
        }
    }
}
