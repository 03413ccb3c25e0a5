//! An in-process TCP proxy for fault injection between a client and a server on loopback.
//!
//! [`FaultProxy`] listens on `127.0.0.1:0` and forwards every connection to an upstream address that
//! can be changed at run time (a restarted server on a new port). Each direction of each connection is
//! a reader task and a writer task joined by a bounded queue of chunks; a chunk is released after the
//! direction's latency (`base ± jitter`, uniform, seeded), never before an earlier chunk, so bytes
//! stay in order as on a real link. Outages are switched at run time:
//! - [`Outage::Freeze`]: nothing moves in either direction on any connection, new connections are
//!   accepted but stall (a silent network: peers only notice through their own timeouts); everything
//!   queued flows again when the outage ends, if the peers are still there;
//! - [`Outage::Drop`]: every connection is closed at once and new ones are closed as soon as accepted
//!   (a network that resets).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

/// Largest chunk read at once.
pub const CHUNK_BYTES: usize = 16 * 1024;
/// Chunks queued per direction before the reader waits (backpressure).
pub const QUEUE_CHUNKS: usize = 1024;
/// Upstream connect timeout.
pub const UPSTREAM_CONNECT_TIMEOUT: Duration = Duration::from_secs(1);

/// One direction's added delay: `base` plus a uniform draw in `[-jitter, +jitter]` (at least 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Latency {
    /// Mean added delay.
    pub base: Duration,
    /// Half-width of the uniform jitter.
    pub jitter: Duration,
}

impl Latency {
    /// No added delay.
    pub const NONE: Self = Self {
        base: Duration::ZERO,
        jitter: Duration::ZERO,
    };

    /// `base_ms ± jitter_ms`.
    pub fn ms(base_ms: u64, jitter_ms: u64) -> Self {
        Self {
            base: Duration::from_millis(base_ms),
            jitter: Duration::from_millis(jitter_ms),
        }
    }

    fn draw(&self, rng: &mut ChaCha8Rng) -> Duration {
        if self.jitter.is_zero() {
            return self.base;
        }
        let j = self.jitter.as_secs_f64();
        let offset = rng.random_range(-j..=j);
        Duration::from_secs_f64((self.base.as_secs_f64() + offset).max(0.0))
    }
}

/// Which way bytes flow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Client to server.
    Upstream,
    /// Server to client.
    Downstream,
}

/// The outage state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Outage {
    /// Traffic flows.
    #[default]
    Off,
    /// Nothing moves; connections stay open.
    Freeze,
    /// Connections are closed and new ones refused.
    Drop,
}

/// Counters of the proxy.
#[derive(Debug, Default)]
pub struct ProxyStats {
    /// Connections accepted and forwarded.
    pub connections: AtomicU64,
    /// Connections closed at once because of a `Drop` outage or an unreachable upstream.
    pub refused: AtomicU64,
    /// Bytes forwarded client to server.
    pub bytes_up: AtomicU64,
    /// Bytes forwarded server to client.
    pub bytes_down: AtomicU64,
}

struct Shared {
    upstream: Mutex<SocketAddr>,
    latency_up: Mutex<Latency>,
    latency_down: Mutex<Latency>,
    outage: watch::Sender<Outage>,
    rng: Mutex<ChaCha8Rng>,
    stats: ProxyStats,
}

impl Shared {
    fn latency(&self, dir: Direction) -> Latency {
        let slot = match dir {
            Direction::Upstream => &self.latency_up,
            Direction::Downstream => &self.latency_down,
        };
        slot.lock().map(|l| *l).unwrap_or_default()
    }

    fn draw(&self, dir: Direction) -> Duration {
        let latency = self.latency(dir);
        match self.rng.lock() {
            Ok(mut rng) => latency.draw(&mut rng),
            Err(_) => latency.base,
        }
    }
}

/// A running proxy; stops accepting and closes its connections when dropped.
pub struct FaultProxy {
    addr: SocketAddr,
    shared: Arc<Shared>,
    accept_task: tokio::task::JoinHandle<()>,
}

impl FaultProxy {
    /// Starts a proxy on `127.0.0.1:0` to `upstream` with the same latency both ways; `seed` seeds the
    /// jitter.
    ///
    /// # Errors
    /// If the listener cannot be bound.
    pub async fn start(upstream: SocketAddr, latency: Latency, seed: u64) -> std::io::Result<Self> {
        Self::start_on(
            SocketAddr::from(([127, 0, 0, 1], 0)),
            upstream,
            latency,
            seed,
        )
        .await
    }

    /// As [`FaultProxy::start`], listening on `listen` (port 0: any free port).
    ///
    /// # Errors
    /// If the listener cannot be bound.
    pub async fn start_on(
        listen: SocketAddr,
        upstream: SocketAddr,
        latency: Latency,
        seed: u64,
    ) -> std::io::Result<Self> {
        let listener = TcpListener::bind(listen).await?;
        let addr = listener.local_addr()?;
        let (outage, _) = watch::channel(Outage::Off);
        let shared = Arc::new(Shared {
            upstream: Mutex::new(upstream),
            latency_up: Mutex::new(latency),
            latency_down: Mutex::new(latency),
            outage,
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
            stats: ProxyStats::default(),
        });
        let accept_task = tokio::spawn(accept_loop(listener, Arc::clone(&shared)));
        Ok(Self {
            addr,
            shared,
            accept_task,
        })
    }

    /// The address clients connect to.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://ADDR`, for gRPC clients.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Sets one direction's latency (applies to chunks read from now on).
    pub fn set_latency(&self, dir: Direction, latency: Latency) {
        let slot = match dir {
            Direction::Upstream => &self.shared.latency_up,
            Direction::Downstream => &self.shared.latency_down,
        };
        if let Ok(mut l) = slot.lock() {
            *l = latency;
        }
    }

    /// Switches the outage state.
    pub fn set_outage(&self, outage: Outage) {
        self.shared.outage.send_replace(outage);
    }

    /// Points new connections at another upstream (existing ones keep theirs).
    pub fn set_upstream(&self, upstream: SocketAddr) {
        if let Ok(mut u) = self.shared.upstream.lock() {
            *u = upstream;
        }
    }

    /// The counters.
    pub fn stats(&self) -> &ProxyStats {
        &self.shared.stats
    }
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.accept_task.abort();
        // Closes every connection's pipes.
        self.shared.outage.send_replace(Outage::Drop);
    }
}

async fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    loop {
        let Ok((client, _)) = listener.accept().await else {
            continue;
        };
        if *shared.outage.borrow() == Outage::Drop {
            shared.stats.refused.fetch_add(1, Ordering::Relaxed);
            drop(client);
            continue;
        }
        tokio::spawn(serve(client, Arc::clone(&shared)));
    }
}

/// Waits while the network is frozen; returns `false` if the connection must close.
async fn wait_usable(outage: &mut watch::Receiver<Outage>) -> bool {
    loop {
        match *outage.borrow_and_update() {
            Outage::Off => return true,
            Outage::Drop => return false,
            Outage::Freeze => {}
        }
        if outage.changed().await.is_err() {
            return false;
        }
    }
}

async fn serve(client: TcpStream, shared: Arc<Shared>) {
    let mut outage = shared.outage.subscribe();
    // A connection made during a freeze stalls before it even reaches the upstream.
    if !wait_usable(&mut outage).await {
        shared.stats.refused.fetch_add(1, Ordering::Relaxed);
        return;
    }
    let upstream_addr = shared.upstream.lock().map(|u| *u).ok();
    let upstream = match upstream_addr {
        Some(addr) => {
            tokio::time::timeout(UPSTREAM_CONNECT_TIMEOUT, TcpStream::connect(addr)).await
        }
        None => return,
    };
    let Ok(Ok(upstream)) = upstream else {
        shared.stats.refused.fetch_add(1, Ordering::Relaxed);
        return; // the client sees its connection close, as with a server that is down
    };
    let _ = client.set_nodelay(true);
    let _ = upstream.set_nodelay(true);
    shared.stats.connections.fetch_add(1, Ordering::Relaxed);
    let (client_read, client_write) = client.into_split();
    let (server_read, server_write) = upstream.into_split();
    let up = pipe(
        client_read,
        server_write,
        Direction::Upstream,
        Arc::clone(&shared),
    );
    let down = pipe(
        server_read,
        client_write,
        Direction::Downstream,
        Arc::clone(&shared),
    );
    // Either direction ending (EOF, error, Drop outage) closes the whole connection.
    tokio::select! {
        () = up => {}
        () = down => {}
    }
}

async fn pipe(
    mut src: tokio::net::tcp::OwnedReadHalf,
    mut dst: tokio::net::tcp::OwnedWriteHalf,
    dir: Direction,
    shared: Arc<Shared>,
) {
    let (tx, mut rx) = mpsc::channel::<(Instant, Vec<u8>)>(QUEUE_CHUNKS);
    let reader = {
        let shared = Arc::clone(&shared);
        let mut outage = shared.outage.subscribe();
        async move {
            let mut last_release = Instant::now();
            let mut buf = vec![0u8; CHUNK_BYTES];
            loop {
                if !wait_usable(&mut outage).await {
                    return;
                }
                let n = tokio::select! {
                    r = src.read(&mut buf) => match r {
                        Ok(0) | Err(_) => return,
                        Ok(n) => n,
                    },
                    r = outage.changed() => {
                        if r.is_err() { return; }
                        continue;
                    }
                };
                let release = (Instant::now() + shared.draw(dir)).max(last_release);
                last_release = release;
                if tx.send((release, buf[..n].to_vec())).await.is_err() {
                    return;
                }
            }
        }
    };
    let writer = {
        let shared = Arc::clone(&shared);
        let mut outage = shared.outage.subscribe();
        async move {
            while let Some((release, chunk)) = rx.recv().await {
                tokio::time::sleep_until(release).await;
                if !wait_usable(&mut outage).await {
                    return;
                }
                if dst.write_all(&chunk).await.is_err() {
                    return;
                }
                let counter = match dir {
                    Direction::Upstream => &shared.stats.bytes_up,
                    Direction::Downstream => &shared.stats.bytes_down,
                };
                counter.fetch_add(chunk.len() as u64, Ordering::Relaxed);
            }
        }
    };
    tokio::select! {
        () = reader => {}
        () = writer => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An echo server on loopback.
    async fn echo() -> SocketAddr {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move {
            while let Ok((mut s, _)) = listener.accept().await {
                tokio::spawn(async move {
                    let mut buf = [0u8; 1024];
                    while let Ok(n) = s.read(&mut buf).await {
                        if n == 0 || s.write_all(&buf[..n]).await.is_err() {
                            break;
                        }
                    }
                });
            }
        });
        addr
    }

    async fn round_trip(stream: &mut TcpStream, msg: &[u8]) -> Vec<u8> {
        stream.write_all(msg).await.unwrap();
        let mut got = vec![0u8; msg.len()];
        stream.read_exact(&mut got).await.unwrap();
        got
    }

    #[tokio::test]
    async fn forwards_in_order_with_the_configured_delay() {
        let proxy = FaultProxy::start(echo().await, Latency::ms(30, 10), 1)
            .await
            .unwrap();
        let mut s = TcpStream::connect(proxy.addr()).await.unwrap();
        for i in 0..5u8 {
            let start = Instant::now();
            let msg = [i; 64];
            assert_eq!(round_trip(&mut s, &msg).await, msg);
            // Two directions of at least 30 - 10 ms each.
            assert!(
                start.elapsed() >= Duration::from_millis(40),
                "round trip {:?}",
                start.elapsed()
            );
        }
        assert_eq!(proxy.stats().bytes_up.load(Ordering::Relaxed), 5 * 64);
        assert_eq!(proxy.stats().bytes_down.load(Ordering::Relaxed), 5 * 64);
        assert_eq!(proxy.stats().connections.load(Ordering::Relaxed), 1);
    }

    #[tokio::test]
    async fn freeze_holds_bytes_until_the_outage_ends() {
        let proxy = FaultProxy::start(echo().await, Latency::NONE, 2)
            .await
            .unwrap();
        let mut s = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut s, b"before").await, b"before");
        proxy.set_outage(Outage::Freeze);
        s.write_all(b"during").await.unwrap();
        let mut got = [0u8; 6];
        let blocked =
            tokio::time::timeout(Duration::from_millis(300), s.read_exact(&mut got)).await;
        assert!(blocked.is_err(), "bytes passed a frozen proxy");
        proxy.set_outage(Outage::Off);
        tokio::time::timeout(Duration::from_secs(5), s.read_exact(&mut got))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(&got, b"during");
    }

    #[tokio::test]
    async fn drop_closes_connections_and_refuses_new_ones() {
        let proxy = FaultProxy::start(echo().await, Latency::NONE, 3)
            .await
            .unwrap();
        let mut s = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut s, b"x").await, b"x");
        proxy.set_outage(Outage::Drop);
        let mut buf = [0u8; 1];
        let n = tokio::time::timeout(Duration::from_secs(5), s.read(&mut buf))
            .await
            .unwrap();
        assert!(
            matches!(n, Ok(0) | Err(_)),
            "connection survived a drop: {n:?}"
        );
        let mut s2 = TcpStream::connect(proxy.addr()).await.unwrap();
        let n = tokio::time::timeout(Duration::from_secs(5), s2.read(&mut buf))
            .await
            .unwrap();
        assert!(matches!(n, Ok(0) | Err(_)));
        assert!(proxy.stats().refused.load(Ordering::Relaxed) >= 1);
        proxy.set_outage(Outage::Off);
        let mut s3 = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut s3, b"after").await, b"after");
    }

    #[tokio::test]
    async fn new_connections_follow_a_changed_upstream() {
        let (a, b) = (echo().await, echo().await);
        let proxy = FaultProxy::start(a, Latency::NONE, 4).await.unwrap();
        let mut s = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut s, b"a").await, b"a");
        proxy.set_upstream(b);
        let mut s2 = TcpStream::connect(proxy.addr()).await.unwrap();
        assert_eq!(round_trip(&mut s2, b"b").await, b"b");
        assert_eq!(proxy.stats().connections.load(Ordering::Relaxed), 2);
    }
}
