//! The `--metrics` endpoint: `GET /metrics` in OpenMetrics or classic text (by `Accept`), served by the bounded endpoint the
//! server shares (`abp_metrics_http`), on its own OS thread with a one-thread tokio runtime, apart
//! from the control thread and the policy link.
//!
//! It is bounded against a hostile or broken peer, since it listens on the robot PC
//! ([`Bounds::DEFAULT`]): at most [`MAX_CONNECTIONS`] connections at once (a newcomer beyond them
//! closes the oldest, so peers that open connections and say nothing cannot lock a scraper out),
//! request headers within [`HEADER_READ_TIMEOUT`] and [`MAX_REQUEST_BUFFER_BYTES`], every
//! connection closed after [`CONNECTION_LIFETIME`] whatever it does. Anything but `GET /metrics`
//! is answered 404 or 405. What it costs the run is one thread, at most [`MAX_CONNECTIONS`]
//! sockets and a few kilobytes each; the control thread never meets it.

use std::net::SocketAddr;
use std::sync::Arc;

pub use abp_metrics_http::{
    Bounds, CONNECTION_LIFETIME, HEADER_READ_TIMEOUT, MAX_CONNECTIONS, MAX_REQUEST_BUFFER_BYTES,
};
use tokio_util::sync::CancellationToken;

use super::ClientMetrics;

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
                        Ok(listener) => {
                            let render = move |format| metrics.encode(format);
                            abp_metrics_http::serve(listener, render, Bounds::DEFAULT, token).await;
                        }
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

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};
    use std::net::TcpStream;

    use super::*;

    /// The client's wiring only: its registry on its thread, stopped by `stop`. The endpoint's
    /// bounds are tested in `abp-metrics-http`.
    #[test]
    fn serves_the_run_metrics_until_stopped() {
        let listener = bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let metrics = ClientMetrics::new(crate::metrics::tests::fresh_sources());
        let server = MetricsServer::spawn(listener, Arc::new(metrics)).unwrap();
        let addr = server.local_addr();
        let mut s = TcpStream::connect(addr).unwrap();
        s.write_all(
            b"GET /metrics HTTP/1.1\r\nHost: x\r\nAccept: application/openmetrics-text\r\n\
              Connection: close\r\n\r\n",
        )
        .unwrap();
        let mut raw = String::new();
        s.read_to_string(&mut raw).unwrap();
        assert!(raw.starts_with("HTTP/1.1 200"), "{raw:.300}");
        assert!(raw.contains("application/openmetrics-text"), "{raw:.300}");
        assert!(raw.contains("abp_client_ticks_total 0"), "{raw}");
        server.stop();
        assert!(
            TcpStream::connect(addr).is_err(),
            "still listening after stop"
        );
    }
}
