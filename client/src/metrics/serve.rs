//! The `--metrics` endpoint: `GET /metrics` in OpenMetrics text (axum, as the server's), on its own
//! OS thread with a one-thread tokio runtime, apart from the control thread and the policy link.
//!
//! It is bounded against a hostile or broken peer, since it listens on the robot PC: at most
//! [`MAX_CONNECTIONS`] connections at once (a newcomer beyond them closes the oldest, so peers that
//! open connections and say nothing cannot lock a scraper out), request headers within
//! [`HEADER_READ_TIMEOUT`] and [`MAX_REQUEST_BUFFER_BYTES`], every connection closed after
//! [`CONNECTION_LIFETIME`] whatever it does. Anything but `GET /metrics` is answered 404 or 405.
//! What it costs the run is one thread, at most [`MAX_CONNECTIONS`] sockets and a few kilobytes
//! each; the control thread never meets it.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;

use super::ClientMetrics;

/// Content type of the OpenMetrics text format (the server's).
const OPENMETRICS_CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";
/// Connections served at once; a scraper needs one, an operator's curl another.
pub const MAX_CONNECTIONS: usize = 8;
/// Time a connection has to deliver a request's headers.
pub const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(2);
/// Longest life of one connection (keep-alive included); a scraper simply reconnects.
pub const CONNECTION_LIFETIME: Duration = Duration::from_secs(10);
/// Largest buffered request (hyper's smallest allowed read buffer).
pub const MAX_REQUEST_BUFFER_BYTES: usize = 8192;
/// Pause after a failed accept (out of file descriptors), so the loop does not spin.
const ACCEPT_RETRY: Duration = Duration::from_millis(50);
/// How long a newcomer waits for the connection it evicted to close before it is dropped itself.
const EVICT_WAIT: Duration = Duration::from_millis(500);

/// Why the endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// The address could not be bound (in use, not local, no permission).
    #[error("metrics: cannot listen on {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
    /// The endpoint's runtime or thread could not be created.
    #[error("metrics: starting the endpoint: {0}")]
    Start(std::io::Error),
}

/// Binds `addr` for the endpoint; done before anything else starts, so a taken port fails the run at
/// once and the bound address (port 0 picks one) is known.
///
/// # Errors
/// [`MetricsError::Bind`].
pub fn bind(addr: SocketAddr) -> Result<std::net::TcpListener, MetricsError> {
    let bind_err = |source| MetricsError::Bind { addr, source };
    let listener = std::net::TcpListener::bind(addr).map_err(bind_err)?;
    listener.set_nonblocking(true).map_err(bind_err)?;
    Ok(listener)
}

/// The running endpoint; stops (and joins its thread) on [`MetricsServer::stop`] or drop.
#[derive(Debug)]
pub struct MetricsServer {
    addr: SocketAddr,
    shutdown: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MetricsServer {
    /// Serves `metrics` on `listener` (from [`bind`]) on a new thread `abp-metrics`.
    ///
    /// # Errors
    /// [`MetricsError::Start`] if the runtime or the thread cannot be created.
    pub fn spawn(
        listener: std::net::TcpListener,
        metrics: Arc<ClientMetrics>,
    ) -> Result<Self, MetricsError> {
        let addr = listener.local_addr().map_err(MetricsError::Start)?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(MetricsError::Start)?;
        let shutdown = CancellationToken::new();
        let token = shutdown.clone();
        let thread = std::thread::Builder::new()
            .name("abp-metrics".to_owned())
            .spawn(move || {
                lower_priority();
                runtime.block_on(async move {
                    match tokio::net::TcpListener::from_std(listener) {
                        Ok(listener) => serve(listener, metrics, token).await,
                        Err(e) => tracing::error!("metrics endpoint on {addr} stopped: {e}"),
                    }
                });
            })
            .map_err(MetricsError::Start)?;
        Ok(Self {
            addr,
            shutdown,
            thread: Some(thread),
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops serving and waits for the thread (open connections are dropped).
    pub fn stop(mut self) {
        self.shutdown_and_join();
    }

    fn shutdown_and_join(&mut self) {
        self.shutdown.cancel();
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the metrics thread panicked");
        }
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.shutdown_and_join();
    }
}

/// Puts the calling (metrics) thread at the lowest normal priority (nice 19): under load the
/// scheduler then gives the cores to the control loop (when it runs without `SCHED_FIFO`), the link
/// and the cameras first, and a flood of connections costs them as little as possible. Best effort:
/// a host that refuses leaves the thread where it was, which is only logged.
fn lower_priority() {
    use thread_priority::unix::{
        NormalThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy,
        thread_native_id,
    };
    if let Err(e) = set_thread_priority_and_policy(
        thread_native_id(),
        thread_priority::ThreadPriority::Min,
        ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Other),
    ) {
        tracing::debug!("metrics thread keeps its priority: {e:?}");
    }
}

/// The routes: `GET /metrics` only.
fn router(metrics: Arc<ClientMetrics>) -> Router {
    Router::new().route(
        "/metrics",
        get(move || {
            let metrics = Arc::clone(&metrics);
            async move {
                let body = metrics.encode();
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
                        [(header::CONTENT_TYPE, OPENMETRICS_CONTENT_TYPE)],
                        body,
                    )
                        .into_response()
                }
            }
        }),
    )
}

/// The accept loop: each connection on its own task under a permit, bounded in time and buffer;
/// when every permit is taken, the oldest connection is closed for the newcomer.
async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<ClientMetrics>,
    shutdown: CancellationToken,
) {
    let app = router(metrics);
    let permits = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    // Each open connection's token, oldest first; a finished connection cancels its own token.
    let mut open: VecDeque<CancellationToken> = VecDeque::with_capacity(MAX_CONNECTIONS + 1);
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
                .header_read_timeout(HEADER_READ_TIMEOUT)
                .max_buf_size(MAX_REQUEST_BUFFER_BYTES)
                .serve_connection(TokioIo::new(stream), service);
            tokio::select! {
                () = token.cancelled() => {}
                r = tokio::time::timeout(CONNECTION_LIFETIME, connection) => {
                    if let Ok(Err(e)) = r {
                        tracing::debug!("metrics: connection ended: {e}");
                    }
                }
            }
            token.cancel();
        });
    }
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::time::Instant;

    use super::*;

    fn start() -> MetricsServer {
        let listener = bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let metrics = ClientMetrics::new(crate::metrics::tests::fresh_sources());
        MetricsServer::spawn(listener, Arc::new(metrics)).unwrap()
    }

    fn connect(addr: SocketAddr) -> TcpStream {
        let s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        s
    }

    /// Sends `request` and reads until the server closes: the status line, or "" when it closed
    /// without answering.
    fn exchange(addr: SocketAddr, request: &[u8]) -> String {
        let mut s = connect(addr);
        // The server may close before the whole request is written (oversized input).
        let _ = s.write_all(request);
        let mut raw = Vec::new();
        let _ = s.read_to_end(&mut raw);
        String::from_utf8_lossy(&raw)
            .lines()
            .next()
            .unwrap_or("")
            .to_owned()
    }

    fn scrape(addr: SocketAddr) -> String {
        let mut s = connect(addr);
        s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .unwrap();
        let mut raw = String::new();
        s.read_to_string(&mut raw).unwrap();
        raw
    }

    #[test]
    fn answers_get_metrics_and_nothing_else() {
        let server = start();
        let addr = server.local_addr();
        let raw = scrape(addr);
        assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.300}");
        assert!(raw.contains("application/openmetrics-text"), "{raw:.300}");
        assert!(raw.contains("abp_client_ticks_total 0"), "{raw}");
        let close = "Host: x\r\nConnection: close\r\n\r\n";
        let status = |req: String| exchange(addr, req.as_bytes());
        assert!(status(format!("GET /nope HTTP/1.1\r\n{close}")).contains(" 404"));
        assert!(status(format!("POST /metrics HTTP/1.1\r\n{close}")).contains(" 405"));
        server.stop();
        assert!(
            TcpStream::connect(addr).is_err(),
            "still listening after stop"
        );
    }

    #[test]
    fn survives_garbage_oversized_and_unfinished_requests() {
        let server = start();
        let addr = server.local_addr();
        // Garbage: a 400 or a close, never a hang.
        let garbage: Vec<u8> = (0..64 * 1024).map(|i| (i * 7 + 3) as u8).collect();
        let status = exchange(addr, &garbage);
        assert!(status.is_empty() || status.contains(" 400"), "{status}");
        // A header far past the buffer: refused (431) or closed.
        let mut huge = b"GET /metrics HTTP/1.1\r\nX: ".to_vec();
        huge.extend(std::iter::repeat_n(b'a', 256 * 1024));
        let status = exchange(addr, &huge);
        assert!(status.is_empty() || status.contains(" 431"), "{status}");
        // A request that never finishes is closed after the header timeout.
        let started = Instant::now();
        let status = exchange(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n");
        let waited = started.elapsed();
        assert!(!status.contains(" 200"), "{status}");
        assert!(
            waited >= HEADER_READ_TIMEOUT - Duration::from_millis(100)
                && waited < HEADER_READ_TIMEOUT + Duration::from_secs(3),
            "closed after {waited:?}"
        );
        // And it still serves.
        assert!(scrape(addr).starts_with("HTTP/1.1 200"));
    }

    #[test]
    fn many_silent_connections_cannot_lock_a_scraper_out() {
        let server = start();
        let addr = server.local_addr();
        // Four times the cap, all silent and held open.
        let silent: Vec<TcpStream> = (0..4 * MAX_CONNECTIONS).map(|_| connect(addr)).collect();
        std::thread::sleep(Duration::from_millis(200));
        let started = Instant::now();
        let raw = scrape(addr);
        assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.200}");
        // Well before the silent ones' header timeout: the scraper evicted the oldest of them.
        assert!(
            started.elapsed() < HEADER_READ_TIMEOUT,
            "{:?}",
            started.elapsed()
        );
        // The evicted ones are closed by the server (read returns end of stream), not left open.
        let mut closed = 0;
        for mut s in silent {
            s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
            let mut buf = [0u8; 16];
            if matches!(s.read(&mut buf), Ok(0)) {
                closed += 1;
            }
        }
        assert!(closed >= 3 * MAX_CONNECTIONS, "only {closed} closed");
    }
}
