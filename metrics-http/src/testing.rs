//! What the tests of an endpoint (this crate's, the server's) need: the endpoint on its own thread
//! ([`Endpoint`]), and a peer over blocking loopback sockets: connect, scrape, send raw bytes, count
//! the connections the server closed. Behind the `testing` feature, for dev-dependencies only.

use std::future::Future;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use tokio_util::sync::CancellationToken;

/// An endpoint on its own thread and one-thread runtime on a loopback port, as the client runs it;
/// cancelled and joined on drop.
#[derive(Debug)]
pub struct Endpoint {
    addr: SocketAddr,
    stop: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Endpoint {
    /// Binds a free loopback port and runs `serve(listener, shutdown)` on a new thread.
    pub fn spawn<F, Fut>(serve: F) -> io::Result<Self>
    where
        F: FnOnce(tokio::net::TcpListener, CancellationToken) -> Fut + Send + 'static,
        Fut: Future<Output = ()>,
    {
        let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let stop = CancellationToken::new();
        let token = stop.clone();
        let thread = std::thread::spawn(move || {
            runtime.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(listener) => serve(listener, token).await,
                    Err(e) => tracing::error!("test endpoint on {addr}: {e}"),
                }
            });
        });
        Ok(Endpoint {
            addr,
            stop,
            thread: Some(thread),
        })
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for Endpoint {
    fn drop(&mut self) {
        self.stop.cancel();
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("the test endpoint's thread panicked");
        }
    }
}

/// Longest a test peer waits on one read before it gives up.
pub const READ_TIMEOUT: Duration = Duration::from_secs(15);
/// A complete `GET /metrics` that asks the server to close after answering.
pub const GET_METRICS: &[u8] = b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n";

/// A connection to `addr` with reads bounded by [`READ_TIMEOUT`].
pub fn connect(addr: SocketAddr) -> io::Result<TcpStream> {
    let s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(READ_TIMEOUT))?;
    Ok(s)
}

/// One `GET /metrics` on a new connection, without an `Accept` header: the whole raw response.
pub fn scrape(addr: SocketAddr) -> io::Result<String> {
    let mut s = connect(addr)?;
    s.write_all(GET_METRICS)?;
    let mut raw = String::new();
    s.read_to_string(&mut raw)?;
    Ok(raw)
}

/// `Accept` value that asks for OpenMetrics, as Prometheus does.
pub const ACCEPT_OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0";
/// `Accept` value that asks for the classic text format, as `promtool` users and older scrapers do.
pub const ACCEPT_TEXT: &str = "text/plain; version=0.0.4";

/// One `GET /metrics` with `Accept: accept` on a new connection: the whole raw response.
pub fn scrape_accepting(addr: SocketAddr, accept: &str) -> io::Result<String> {
    let mut s = connect(addr)?;
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: x\r\nAccept: {accept}\r\nConnection: close\r\n\r\n"
    )?;
    let mut raw = String::new();
    s.read_to_string(&mut raw)?;
    Ok(raw)
}

/// Sends `request` and reads until the server closes: the status line, or "" when it closed
/// without answering (the server may close before the whole request is written).
pub fn exchange(addr: SocketAddr, request: &[u8]) -> io::Result<String> {
    let mut s = connect(addr)?;
    let _ = s.write_all(request);
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    Ok(String::from_utf8_lossy(&raw)
        .lines()
        .next()
        .unwrap_or("")
        .to_owned())
}

/// How many of `streams` the server has closed (a read returns end of stream within 50 ms).
pub fn closed_by_server(streams: Vec<TcpStream>) -> usize {
    streams
        .into_iter()
        .filter(|s| {
            let mut s = s;
            s.set_read_timeout(Some(Duration::from_millis(50))).is_ok()
                && matches!(s.read(&mut [0u8; 16]), Ok(0))
        })
        .count()
}
