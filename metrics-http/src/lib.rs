//! One bounded `GET /metrics` endpoint for both binaries: the server's `--metrics` port and the
//! client's `--metrics` port serve their metrics through [`serve`], which knows nothing of either
//! one's families: the caller hands it a [`Render`] (a closure returning the text in the
//! [`Format`] asked for).
//!
//! Each scrape is answered in the format its `Accept` header prefers ([`Format::negotiate`]):
//! OpenMetrics 1.0.0 for Prometheus, which asks for it first, the classic text format 0.0.4 for
//! everyone else (`promtool check metrics`, a bare `curl`, older scrapers). Both texts come from
//! `prometheus-client`'s own encoders ([`encode`]). What every binary exports besides its own
//! families is here too: the conventional `process_*` series ([`process::ProcessCollector`]) and
//! `abp_build_info` ([`BuildInfo`]).
//!
//! The endpoint is bounded against a hostile or broken peer: at most [`Bounds::max_connections`]
//! connections at once (a newcomer beyond them closes the oldest, so peers that open connections and
//! say nothing cannot lock a scraper out), request headers within [`Bounds::header_read_timeout`] and
//! [`Bounds::max_request_buffer_bytes`], every connection closed after
//! [`Bounds::connection_lifetime`] whatever it does. Anything but `GET /metrics` is answered 404 or
//! 405; an empty rendering is answered 500 (the encoder failed), never a partial text. What it costs
//! is at most `max_connections` sockets and a few kilobytes each, on whatever runtime runs
//! [`serve`].

mod build_info;
mod format;
pub mod process;
#[cfg(feature = "testing")]
pub mod testing;

pub use build_info::{BUILD_INFO, BuildInfo};
pub use format::{Format, OPENMETRICS_CONTENT_TYPE, TEXT_CONTENT_TYPE, encode};

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;

/// The route served.
pub const METRICS_PATH: &str = "/metrics";
/// Default connections served at once; a scraper needs one, an operator's curl another.
pub const MAX_CONNECTIONS: usize = 8;
/// Default time a connection has to deliver a request's headers.
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(2);
/// Default longest life of one connection (keep-alive included); a scraper simply reconnects.
pub const CONNECTION_LIFETIME: Duration = Duration::from_secs(10);
/// Default largest buffered request: hyper's smallest allowed read buffer, also the floor
/// [`serve`] raises a smaller [`Bounds::max_request_buffer_bytes`] to (hyper refuses less).
pub const MAX_REQUEST_BUFFER_BYTES: usize = 8192;
/// Pause after a failed accept (out of file descriptors), so the loop does not spin.
const ACCEPT_RETRY: Duration = Duration::from_millis(50);
/// How long a newcomer waits for the connection it evicted to close before it is dropped itself.
const EVICT_WAIT: Duration = Duration::from_millis(500);

/// What one endpoint allows a peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bounds {
    /// Connections served at once (at least 1); a newcomer beyond them closes the oldest.
    pub max_connections: usize,
    /// Time a connection has to deliver a request's headers.
    pub header_read_timeout: Duration,
    /// Longest life of one connection, whatever it does.
    pub connection_lifetime: Duration,
    /// Largest buffered request, bytes (at least [`MAX_REQUEST_BUFFER_BYTES`]).
    pub max_request_buffer_bytes: usize,
}

impl Bounds {
    /// The client's bounds: [`MAX_CONNECTIONS`], [`HEADER_READ_TIMEOUT`], [`CONNECTION_LIFETIME`],
    /// [`MAX_REQUEST_BUFFER_BYTES`].
    pub const DEFAULT: Bounds = Bounds {
        max_connections: MAX_CONNECTIONS,
        header_read_timeout: HEADER_READ_TIMEOUT,
        connection_lifetime: CONNECTION_LIFETIME,
        max_request_buffer_bytes: MAX_REQUEST_BUFFER_BYTES,
    };
}

impl Default for Bounds {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// What renders the metrics text at each scrape, in the format negotiated; an empty string means
/// encoding failed (answered 500). Any `Fn(Format) -> String` closure is one, typically
/// `move |format| abp_metrics_http::encode(&registry, format)`.
pub trait Render: Send + Sync + 'static {
    /// The whole text of this scrape in `format`.
    fn render(&self, format: Format) -> String;
}

impl<F> Render for F
where
    F: Fn(Format) -> String + Send + Sync + 'static,
{
    fn render(&self, format: Format) -> String {
        self(format)
    }
}

/// The routes: `GET /metrics` only (axum answers 404 elsewhere and 405 for other methods). The
/// answer says `Vary: Accept`, since its format depends on that header.
fn router<R: Render>(render: Arc<R>) -> Router {
    Router::new().route(
        METRICS_PATH,
        get(move |headers: HeaderMap| {
            let render = Arc::clone(&render);
            async move {
                let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok());
                let format = Format::negotiate(accept);
                let body = render.render(format);
                if body.is_empty() {
                    (
                        StatusCode::INTERNAL_SERVER_ERROR,
                        [(header::CONTENT_TYPE, "text/plain")],
                        String::new(),
                    )
                        .into_response()
                } else {
                    (
                        StatusCode::OK,
                        [
                            (header::CONTENT_TYPE, format.content_type()),
                            (header::VARY, "accept"),
                        ],
                        body,
                    )
                        .into_response()
                }
            }
        }),
    )
}

/// Serves `GET /metrics` on `listener` with `render`'s text until `shutdown` is cancelled (open
/// connections are closed then): each connection on its own task under a permit, bounded in time
/// and buffer as `bounds` says; when every permit is taken, the oldest connection is closed for the
/// newcomer. Accept errors are retried after a pause, never returned.
pub async fn serve<R: Render>(
    listener: tokio::net::TcpListener,
    render: R,
    bounds: Bounds,
    shutdown: CancellationToken,
) {
    let app = router(Arc::new(render));
    let max_connections = bounds.max_connections.max(1);
    let buffer_bytes = bounds
        .max_request_buffer_bytes
        .max(MAX_REQUEST_BUFFER_BYTES);
    let permits = Arc::new(Semaphore::new(max_connections));
    // Each open connection's token, oldest first; a finished connection cancels its own token.
    let mut open: VecDeque<CancellationToken> = VecDeque::with_capacity(max_connections + 1);
    loop {
        let accepted = tokio::select! {
            () = shutdown.cancelled() => return,
            accepted = listener.accept() => accepted,
        };
        let stream = match accepted {
            Ok((stream, _peer)) => stream,
            Err(e) => {
                tracing::debug!("metrics: accept failed: {e}");
                tokio::time::sleep(ACCEPT_RETRY).await;
                continue;
            }
        };
        open.retain(|token| !token.is_cancelled());
        let permit = match Arc::clone(&permits).try_acquire_owned() {
            Ok(permit) => permit,
            Err(_) => {
                if let Some(oldest) = open.pop_front() {
                    oldest.cancel();
                }
                match tokio::time::timeout(EVICT_WAIT, Arc::clone(&permits).acquire_owned()).await {
                    Ok(Ok(permit)) => permit,
                    _ => continue, // drops the newcomer
                }
            }
        };
        let token = shutdown.child_token();
        open.push_back(token.clone());
        let service = TowerToHyperService::new(app.clone());
        tokio::spawn(async move {
            let _permit = permit;
            let connection = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(bounds.header_read_timeout)
                .max_buf_size(buffer_bytes)
                .serve_connection(TokioIo::new(stream), service);
            tokio::select! {
                () = token.cancelled() => {}
                r = tokio::time::timeout(bounds.connection_lifetime, connection) => {
                    if let Ok(Err(e)) = r {
                        tracing::debug!("metrics: connection ended: {e}");
                    }
                }
            }
            token.cancel();
        });
    }
}
