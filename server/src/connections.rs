//! Admission and lifetime of the gRPC port's TCP connections, so that a flood of idle connections
//! or unfinished TLS handshakes cannot take the file descriptors that robots, health probes and
//! reconnects need.
//!
//! - [`ConnectionTable`] holds every live connection as a [`ConnEntry`]: its peer, how many HTTP/2
//!   streams it has open, since when it has had none, a token that closes it, and its share of the
//!   budget of unfinished request bytes (`crate::body_budget`). The table's lock
//!   is taken at accept, close and reap only, never per message.
//! - [`incoming`] is the accept loop handed to tonic: it admits each connection against a global
//!   cap and a per-source-IP cap. At a cap the new connection evicts the longest-idle connection
//!   that has no open stream (of that IP for the per-IP cap, of anyone for the global one); it is
//!   refused only when every candidate carries a stream, so robots behind one NAT are not locked
//!   out by a per-IP cap. Running out of file descriptors evicts too, then backs off briefly: the
//!   loop never spins and never stops.
//! - [`TrackedStream`] is the accepted socket: it fails its reads and writes once its entry is
//!   closed (so hyper or the TLS handshake drops it) and leaves the table when dropped. Its
//!   [`ConnInfo`] reaches every request, where the security layer holds a [`StreamGuard`] for the
//!   life of each response body.
//! - [`reap_idle`] closes connections that have had no open stream for the idle timeout.
//! - [`cap_for_fd_limit`] keeps the global cap below the process's `RLIMIT_NOFILE`.
//!
//! Refused connections are audited and counted in `abp_rejected_total{reason}`; evictions in
//! `abp_connections_evicted_total{reason}`; the live count is `abp_connections_open`.

use std::collections::HashMap;
use std::future::Future as _;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures::Stream;
use nix::errno::Errno;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio_util::sync::{CancellationToken, WaitForCancellationFutureOwned};
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics::Metrics;
use crate::security::{
    Audit, REASON_CONNECTION_LIMIT, REASON_FD_EXHAUSTED, REASON_PER_IP_CONNECTION_LIMIT,
};

/// File descriptors kept out of the connection cap for everything else the process opens: the
/// metrics listener and its clients, model files, logs, ONNX Runtime's libraries.
pub const FD_RESERVE: u64 = 256;
/// Pause of the accept loop after the process ran out of file descriptors (after evicting one
/// idle connection), so a listener that stays readable does not make the loop spin.
pub const FD_EXHAUSTED_BACKOFF: Duration = Duration::from_millis(10);
/// Pause after an accept error that is not about one connection (e.g. out of kernel memory).
pub const ACCEPT_ERROR_BACKOFF: Duration = Duration::from_millis(10);
/// The idle reaper looks this many times per idle timeout...
const REAP_CHECKS_PER_IDLE_TIMEOUT: u32 = 4;
/// ...but not more often than this...
const MIN_REAP_INTERVAL: Duration = Duration::from_millis(50);
/// ...nor less often than this.
const MAX_REAP_INTERVAL: Duration = Duration::from_secs(5);
/// `method` of the audit lines of refused connections (they never got to a gRPC method).
pub const ACCEPT_METHOD: &str = "(tcp accept)";
/// Audit `client` of accept failures that concern no one peer.
const LISTENER_CLIENT: &str = "listener";
/// Eviction reason: no open stream for the idle timeout.
pub const EVICTED_IDLE: &str = "idle";
/// Eviction reason: made room for a new connection at a cap or when descriptors ran out.
pub const EVICTED_CAPACITY: &str = "capacity";
/// Every eviction reason, so that `abp_connections_evicted_total` starts at 0 for each.
pub const EVICT_REASONS: [&str; 2] = [EVICTED_IDLE, EVICTED_CAPACITY];
/// What a read or write of a closed connection fails with.
const CLOSED_MESSAGE: &str = "connection closed by the server (idle, or evicted for a new one)";

/// The caps and the idle timeout the table enforces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionLimits {
    /// Most open connections from all sources (already lowered to fit the descriptor limit).
    pub max_connections: usize,
    /// Most open connections from one source IP.
    pub max_per_ip: usize,
    /// Connections with no open stream for this long are closed.
    pub idle_timeout: Duration,
    /// Bytes of unfinished request messages one connection may hold (its share of the budget of
    /// `crate::body_budget`).
    pub body_bytes_per_connection: usize,
}

/// The global cap for `configured` under a soft `RLIMIT_NOFILE` of `fd_limit` (`None`: unlimited):
/// at most the limit less [`FD_RESERVE`] (less half the limit when that is smaller), at least 1.
pub fn cap_for_fd_limit(configured: usize, fd_limit: Option<u64>) -> usize {
    let Some(limit) = fd_limit else {
        return configured.max(1);
    };
    let usable = limit.saturating_sub(FD_RESERVE.min(limit / 2));
    let usable = usize::try_from(usable).unwrap_or(usize::MAX);
    configured.min(usable).max(1)
}

/// This process's soft `RLIMIT_NOFILE`; `None` when unlimited or unreadable.
pub fn fd_limit() -> Option<u64> {
    use nix::sys::resource::{RLIM_INFINITY, Resource, getrlimit};
    match getrlimit(Resource::RLIMIT_NOFILE) {
        Ok((soft, _hard)) if soft != RLIM_INFINITY => Some(soft),
        Ok(_) => None,
        Err(e) => {
            tracing::warn!(error = %e, "cannot read RLIMIT_NOFILE; connection cap not checked against it");
            None
        }
    }
}

/// One live connection.
#[derive(Debug)]
pub struct ConnEntry {
    id: u64,
    peer: SocketAddr,
    ip: IpAddr,
    epoch: Instant,
    open_streams: AtomicUsize,
    /// Milliseconds after `epoch` at which the connection last had no open stream.
    idle_since_ms: AtomicU64,
    close: CancellationToken,
    /// One permit per byte of unfinished request messages this connection may hold.
    body_share: Arc<Semaphore>,
}

fn millis_since(epoch: Instant, now: Instant) -> u64 {
    u64::try_from(now.saturating_duration_since(epoch).as_millis()).unwrap_or(u64::MAX)
}

impl ConnEntry {
    /// The peer's address.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    /// HTTP/2 streams (calls) open on this connection now.
    pub fn open_streams(&self) -> usize {
        self.open_streams.load(Ordering::Acquire)
    }

    /// This connection's share of the budget of unfinished request bytes (`crate::body_budget`).
    pub fn body_share(&self) -> Arc<Semaphore> {
        self.body_share.clone()
    }

    /// Whether the connection left the table: evicted, reaped, or ended by itself.
    pub fn is_closed(&self) -> bool {
        self.close.is_cancelled()
    }

    /// Counts one open stream until the guard drops; a connection with one is never evicted or
    /// reaped.
    pub fn open_stream(self: &Arc<Self>) -> StreamGuard {
        // Stamp first: a reaper that still reads zero streams then reads a fresh idle time.
        self.stamp_idle(Instant::now());
        self.open_streams.fetch_add(1, Ordering::AcqRel);
        StreamGuard(self.clone())
    }

    fn stamp_idle(&self, now: Instant) {
        self.idle_since_ms
            .store(millis_since(self.epoch, now), Ordering::Release);
    }

    fn idle_since_ms(&self) -> u64 {
        self.idle_since_ms.load(Ordering::Acquire)
    }

    /// Stream-less and idle since at or before `cutoff_ms`.
    fn is_idle_since(&self, cutoff_ms: u64) -> bool {
        self.open_streams() == 0 && self.idle_since_ms() <= cutoff_ms
    }
}

/// One open stream of a connection (see [`ConnEntry::open_stream`]); dropping it ends the stream
/// and, for the last one, starts the connection's idle time.
#[derive(Debug)]
pub struct StreamGuard(Arc<ConnEntry>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        // Stamp before the count can reach zero, so the idle time never looks older than it is.
        self.0.stamp_idle(Instant::now());
        self.0.open_streams.fetch_sub(1, Ordering::AcqRel);
    }
}

/// What each request of a connection carries in its extensions (inside tonic's
/// `TlsConnectInfo` on a TLS server).
#[derive(Debug, Clone)]
pub struct ConnInfo {
    /// Local and peer address, as tonic reports them for a plain TCP stream.
    pub tcp: TcpConnectInfo,
    /// The connection's entry in the table.
    pub entry: Arc<ConnEntry>,
}

/// Why a new connection was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConnRefusal {
    /// Its IP has the per-IP maximum of connections open, each with a stream.
    PerIp,
    /// The server has the global maximum open, each with a stream.
    Global,
}

impl ConnRefusal {
    /// The audit and metrics reason.
    pub fn reason(self) -> &'static str {
        match self {
            ConnRefusal::PerIp => REASON_PER_IP_CONNECTION_LIMIT,
            ConnRefusal::Global => REASON_CONNECTION_LIMIT,
        }
    }
}

/// Eviction candidates one scan keeps for the next evictions.
const VICTIM_CANDIDATES: usize = 64;

/// The longest-idle stream-less connections of one scope (one IP, or all), as one scan found
/// them, longest idle last. A scan costs O(connections) and runs once per [`VICTIM_CANDIDATES`]
/// evictions, so a flood that evicts at every accept cannot slow the accept loop down to a crawl.
///
/// The cache stays exact: entries only ever get *younger* idle times (a new connection starts at
/// now, a stream that ends stamps now), so nothing outside the cache can overtake a cached
/// candidate that is still valid (still open, still without a stream, same idle time); a candidate
/// that changed is dropped, and an empty cache scans again.
#[derive(Debug, Default)]
struct Candidates(Vec<(u64, u64, Arc<ConnEntry>)>);

impl Candidates {
    /// The longest-idle cached candidate still valid.
    fn pop_valid(&mut self) -> Option<Arc<ConnEntry>> {
        while let Some((since, _, e)) = self.0.pop() {
            if !e.is_closed() && e.open_streams() == 0 && e.idle_since_ms() == since {
                return Some(e);
            }
        }
        None
    }

    /// Keeps the [`VICTIM_CANDIDATES`] longest-idle of `entries` without an open stream (ties: the
    /// oldest first).
    fn refill<'a>(&mut self, entries: impl Iterator<Item = &'a Arc<ConnEntry>>) {
        let mut found: Vec<(u64, u64, &Arc<ConnEntry>)> = entries
            .filter(|e| e.open_streams() == 0)
            .map(|e| (e.idle_since_ms(), e.id, e))
            .collect();
        if found.len() > VICTIM_CANDIDATES {
            found.select_nth_unstable_by_key(VICTIM_CANDIDATES - 1, |&(since, id, _)| (since, id));
            found.truncate(VICTIM_CANDIDATES);
        }
        // Longest idle last, for `pop`.
        found.sort_unstable_by_key(|&(since, id, _)| std::cmp::Reverse((since, id)));
        self.0 = found
            .into_iter()
            .map(|(since, id, e)| (since, id, e.clone()))
            .collect();
    }
}

/// The connections of one source IP.
#[derive(Debug, Default)]
struct IpConns {
    conns: HashMap<u64, Arc<ConnEntry>>,
    candidates: Candidates,
}

/// The live connections, grouped by source IP so that the per-IP cap looks at one address's only.
#[derive(Debug, Default)]
struct Live {
    by_ip: HashMap<IpAddr, IpConns>,
    candidates: Candidates,
    len: usize,
}

impl Live {
    /// Open connections from `ip`.
    fn count(&self, ip: IpAddr) -> usize {
        self.by_ip.get(&ip).map_or(0, |c| c.conns.len())
    }

    fn entries(&self) -> impl Iterator<Item = &Arc<ConnEntry>> {
        self.by_ip.values().flat_map(|c| c.conns.values())
    }

    /// The eviction victim: the longest-idle connection without an open stream (of `ip` if given).
    fn victim(&mut self, ip: Option<IpAddr>) -> Option<Arc<ConnEntry>> {
        match ip {
            Some(ip) => {
                let conns = self.by_ip.get_mut(&ip)?;
                conns.candidates.pop_valid().or_else(|| {
                    conns.candidates.refill(conns.conns.values());
                    conns.candidates.pop_valid()
                })
            }
            None => self.candidates.pop_valid().or_else(|| {
                let by_ip = &self.by_ip;
                self.candidates
                    .refill(by_ip.values().flat_map(|c| c.conns.values()));
                self.candidates.pop_valid()
            }),
        }
    }

    fn insert(&mut self, entry: Arc<ConnEntry>) {
        self.by_ip
            .entry(entry.ip)
            .or_default()
            .conns
            .insert(entry.id, entry);
        self.len += 1;
    }

    /// Takes `id` out of the table and closes it (whoever holds its stream sees the close).
    fn remove(&mut self, ip: IpAddr, id: u64) -> Option<Arc<ConnEntry>> {
        let conns = self.by_ip.get_mut(&ip)?;
        let entry = conns.conns.remove(&id)?;
        if conns.conns.is_empty() {
            self.by_ip.remove(&ip);
        }
        self.len -= 1;
        entry.close.cancel();
        Some(entry)
    }
}

/// Every live connection of the gRPC port, with the caps (see the module docs).
#[derive(Debug)]
pub struct ConnectionTable {
    limits: ConnectionLimits,
    epoch: Instant,
    next_id: AtomicU64,
    live: Mutex<Live>,
    metrics: Arc<Metrics>,
}

impl ConnectionTable {
    /// An empty table enforcing `limits`, counting into `metrics`.
    pub fn new(limits: ConnectionLimits, metrics: Arc<Metrics>) -> Self {
        ConnectionTable {
            limits,
            epoch: Instant::now(),
            next_id: AtomicU64::new(0),
            live: Mutex::new(Live::default()),
            metrics,
        }
    }

    /// The limits in force.
    pub fn limits(&self) -> ConnectionLimits {
        self.limits
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Live> {
        self.live.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Open connections now.
    pub fn len(&self) -> usize {
        self.lock().len
    }

    /// Whether no connection is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Admits a connection from `peer`, evicting an idle one at a cap (see the module docs).
    pub fn admit(&self, peer: SocketAddr) -> Result<Arc<ConnEntry>, ConnRefusal> {
        self.admit_at(peer, Instant::now())
    }

    fn admit_at(&self, peer: SocketAddr, now: Instant) -> Result<Arc<ConnEntry>, ConnRefusal> {
        let ip = peer.ip();
        let mut live = self.lock();
        if live.count(ip) >= self.limits.max_per_ip {
            let victim = live.victim(Some(ip)).ok_or(ConnRefusal::PerIp)?;
            self.evict(&mut live, &victim, EVICTED_CAPACITY);
        }
        if live.len >= self.limits.max_connections {
            let victim = live.victim(None).ok_or(ConnRefusal::Global)?;
            self.evict(&mut live, &victim, EVICTED_CAPACITY);
        }
        let entry = Arc::new(ConnEntry {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            peer,
            ip,
            epoch: self.epoch,
            open_streams: AtomicUsize::new(0),
            idle_since_ms: AtomicU64::new(millis_since(self.epoch, now)),
            close: CancellationToken::new(),
            body_share: Arc::new(Semaphore::new(
                self.limits
                    .body_bytes_per_connection
                    .min(Semaphore::MAX_PERMITS),
            )),
        });
        live.insert(entry.clone());
        self.publish(&live);
        Ok(entry)
    }

    /// Closes and forgets `entry`, counting it under `reason`.
    fn evict(&self, live: &mut Live, entry: &ConnEntry, reason: &'static str) {
        if live.remove(entry.ip, entry.id).is_some() {
            self.metrics.evict(reason);
        }
    }

    fn publish(&self, live: &Live) {
        self.metrics
            .connections_open
            .set(i64::try_from(live.len).unwrap_or(i64::MAX));
    }

    /// Forgets a connection that closed (a no-op for one already evicted).
    pub fn remove(&self, entry: &ConnEntry) {
        let mut live = self.lock();
        if live.remove(entry.ip, entry.id).is_some() {
            self.publish(&live);
        }
    }

    /// Evicts the longest-idle connection without an open stream, if any (when descriptors run
    /// out); whether one was.
    pub fn evict_longest_idle(&self) -> bool {
        let mut live = self.lock();
        let Some(victim) = live.victim(None) else {
            return false;
        };
        self.evict(&mut live, &victim, EVICTED_CAPACITY);
        self.publish(&live);
        true
    }

    /// Closes every connection that has had no open stream for the idle timeout at `now`; how many.
    pub fn reap_idle(&self, now: Instant) -> usize {
        let cutoff_ms = match now.checked_sub(self.limits.idle_timeout) {
            Some(cutoff) if cutoff >= self.epoch => millis_since(self.epoch, cutoff),
            _ => return 0,
        };
        let mut live = self.lock();
        let idle: Vec<Arc<ConnEntry>> = live
            .entries()
            .filter(|e| e.is_idle_since(cutoff_ms))
            .cloned()
            .collect();
        for victim in &idle {
            self.evict(&mut live, victim, EVICTED_IDLE);
        }
        if !idle.is_empty() {
            self.publish(&live);
        }
        idle.len()
    }
}

/// How often [`reap_idle`] looks for `idle_timeout`: a quarter of it, within 50 ms ..= 5 s.
pub fn reap_interval(idle_timeout: Duration) -> Duration {
    (idle_timeout / REAP_CHECKS_PER_IDLE_TIMEOUT).clamp(MIN_REAP_INTERVAL, MAX_REAP_INTERVAL)
}

/// Closes idle connections of `table` (see [`ConnectionTable::reap_idle`]) until `stop`.
pub async fn reap_idle(table: Arc<ConnectionTable>, stop: CancellationToken) {
    let mut tick = tokio::time::interval(reap_interval(table.limits.idle_timeout));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            () = stop.cancelled() => break,
            _ = tick.tick() => {
                let closed = table.reap_idle(Instant::now());
                if closed > 0 {
                    tracing::debug!(closed, "closed idle connections");
                }
            }
        }
    }
}

/// An accepted connection of the gRPC port (see the module docs).
pub struct TrackedStream {
    io: TcpStream,
    info: ConnInfo,
    closed: Pin<Box<WaitForCancellationFutureOwned>>,
    table: Arc<ConnectionTable>,
}

impl std::fmt::Debug for TrackedStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrackedStream")
            .field("info", &self.info)
            .finish_non_exhaustive()
    }
}

impl TrackedStream {
    fn new(io: TcpStream, entry: Arc<ConnEntry>, table: Arc<ConnectionTable>) -> Self {
        let tcp = TcpConnectInfo {
            local_addr: io.local_addr().ok(),
            remote_addr: Some(entry.peer),
        };
        TrackedStream {
            io,
            closed: Box::pin(entry.close.clone().cancelled_owned()),
            info: ConnInfo { tcp, entry },
            table,
        }
    }

    /// The error of a closed connection; registers for the close otherwise.
    fn closed_error(&mut self, cx: &mut Context<'_>) -> Option<io::Error> {
        self.closed
            .as_mut()
            .poll(cx)
            .is_ready()
            .then(|| io::Error::new(io::ErrorKind::ConnectionAborted, CLOSED_MESSAGE))
    }
}

impl Drop for TrackedStream {
    fn drop(&mut self) {
        // An evicted or reaped entry left the table when it was closed.
        if !self.info.entry.is_closed() {
            self.table.remove(&self.info.entry);
        }
    }
}

impl Connected for TrackedStream {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.info.clone()
    }
}

impl AsyncRead for TrackedStream {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.io).poll_read(cx, buf)
    }
}

impl AsyncWrite for TrackedStream {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.io).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error(cx) {
            return Poll::Ready(Err(e));
        }
        Pin::new(&mut this.io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }
}

/// Whether an accept error means the process or the system is out of file descriptors.
fn is_fd_exhaustion(e: &io::Error) -> bool {
    matches!(e.raw_os_error(), Some(code) if code == Errno::EMFILE as i32 || code == Errno::ENFILE as i32)
}

/// Whether an accept error concerns only the one connection being accepted.
fn is_per_connection(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::Interrupted
            | io::ErrorKind::WouldBlock
    )
}

/// The accept loop state of [`incoming`].
struct Acceptor {
    listener: TcpListener,
    table: Arc<ConnectionTable>,
    audit: Arc<Audit>,
}

impl Acceptor {
    /// Accepts until one connection is admitted; refusals and errors are handled here, never
    /// returned (tonic would end the server on some accept errors).
    async fn next(&self) -> TrackedStream {
        loop {
            match self.listener.accept().await {
                Ok((io, peer)) => {
                    match self.table.admit(peer) {
                        Ok(entry) => {
                            // Small messages both ways: Nagle plus delayed ACKs would add ~40 ms
                            // per request.
                            if let Err(e) = io.set_nodelay(true) {
                                tracing::debug!(error = %e, %peer, "TCP_NODELAY");
                            }
                            return TrackedStream::new(io, entry, self.table.clone());
                        }
                        Err(refused) => {
                            drop(io);
                            let client = format!("ip:{}", peer.ip());
                            self.audit
                                .reject(Some(peer), &client, refused.reason(), ACCEPT_METHOD);
                        }
                    }
                }
                Err(e) if is_fd_exhaustion(&e) => {
                    let evicted = self.table.evict_longest_idle();
                    self.audit
                        .reject(None, LISTENER_CLIENT, REASON_FD_EXHAUSTED, ACCEPT_METHOD);
                    tracing::debug!(error = %e, evicted, "out of file descriptors at accept");
                    tokio::time::sleep(FD_EXHAUSTED_BACKOFF).await;
                }
                Err(e) if is_per_connection(&e) => {
                    tracing::debug!(error = %e, "accept");
                }
                Err(e) => {
                    tracing::warn!(error = %e, "accept failed; retrying");
                    tokio::time::sleep(ACCEPT_ERROR_BACKOFF).await;
                }
            }
        }
    }
}

/// The admitted connections of `listener`, for tonic's `serve_with_incoming_shutdown`; never
/// yields an error and never ends (tonic drops it at shutdown).
pub fn incoming(
    listener: TcpListener,
    table: Arc<ConnectionTable>,
    audit: Arc<Audit>,
) -> impl Stream<Item = io::Result<TrackedStream>> + Send + 'static {
    let acceptor = Acceptor {
        listener,
        table,
        audit,
    };
    futures::stream::unfold(acceptor, |acceptor| async move {
        let stream = acceptor.next().await;
        Some((Ok(stream), acceptor))
    })
}

#[cfg(test)]
mod tests {

    use super::*;

    fn table(max_connections: usize, max_per_ip: usize) -> ConnectionTable {
        ConnectionTable::new(
            ConnectionLimits {
                max_connections,
                max_per_ip,
                idle_timeout: Duration::from_secs(10),
                body_bytes_per_connection: 1 << 20,
            },
            Arc::new(Metrics::new()),
        )
    }

    fn addr(ip: [u8; 4], port: u16) -> SocketAddr {
        SocketAddr::from((ip, port))
    }

    const A: [u8; 4] = [10, 0, 0, 1];
    const B: [u8; 4] = [10, 0, 0, 2];

    #[test]
    fn a_full_ip_evicts_its_own_longest_idle_connection_never_one_with_a_stream() {
        let t = table(100, 3);
        let t0 = Instant::now();
        let s = Duration::from_secs;
        let oldest_busy = t.admit_at(addr(A, 1), t0).unwrap();
        let _busy = oldest_busy.open_stream();
        let idle_early = t.admit_at(addr(A, 2), t0 + s(1)).unwrap();
        let idle_late = t.admit_at(addr(A, 3), t0 + s(2)).unwrap();
        let other_ip = t.admit_at(addr(B, 1), t0).unwrap();
        // A is full: the new one takes the place of A's longest-idle stream-less connection, not
        // the busy one (older) nor B's (idle longer, but another address).
        let new = t.admit_at(addr(A, 4), t0 + s(3)).unwrap();
        assert!(idle_early.is_closed());
        assert!(!oldest_busy.is_closed() && !idle_late.is_closed() && !other_ip.is_closed());
        assert_eq!(t.len(), 4);
        // Then idle_late goes, then the newest; with every A connection busy, A is refused.
        let _g = new.open_stream();
        t.admit_at(addr(A, 5), t0 + s(4)).unwrap();
        assert!(idle_late.is_closed());
        let last = t.lock().entries().find(|e| e.peer == addr(A, 5)).cloned();
        let _g2 = last.unwrap().open_stream();
        assert_eq!(
            t.admit_at(addr(A, 6), t0 + s(5)).unwrap_err(),
            ConnRefusal::PerIp
        );
        assert!(!other_ip.is_closed());
        let text = t.metrics.encode();
        assert!(
            text.contains("abp_connections_evicted_total{reason=\"capacity\"} 2"),
            "{text}"
        );
    }

    #[test]
    fn a_full_table_evicts_the_longest_idle_anywhere_and_refuses_when_every_one_has_a_stream() {
        let t = table(3, 10);
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let a1 = t.admit_at(addr(A, 1), t0).unwrap();
        let b1 = t.admit_at(addr(B, 1), t0 + ms(10)).unwrap();
        let a2 = t.admit_at(addr(A, 2), t0 + ms(20)).unwrap();
        // a1 is the oldest but carries a stream: b1 is the longest idle without one.
        let _g1 = a1.open_stream();
        let b2 = t.admit_at(addr(B, 2), t0 + ms(30)).unwrap();
        assert!(b1.is_closed() && !a1.is_closed() && !a2.is_closed());
        let (_g2, _g3) = (a2.open_stream(), b2.open_stream());
        assert_eq!(
            t.admit_at(addr(B, 3), t0 + ms(40)).unwrap_err(),
            ConnRefusal::Global
        );
        assert_eq!(t.len(), 3);
        // A closed connection frees its place and its IP's count.
        t.remove(&b2);
        assert_eq!(t.len(), 2);
        let b4 = t.admit_at(addr(B, 4), t0 + ms(50)).unwrap();
        // Out of descriptors: the one stream-less connection goes, then there is none to evict.
        assert!(t.evict_longest_idle());
        assert!(b4.is_closed());
        assert!(!t.evict_longest_idle());
        assert_eq!(t.len(), 2);
    }

    /// The idle time of the victim a full scan would choose: the longest among the stream-less
    /// entries of `ip` (or of all), with every such entry's idle time.
    fn full_scan(t: &ConnectionTable, ip: Option<IpAddr>) -> (Option<u64>, HashMap<u64, u64>) {
        let idle: HashMap<u64, u64> = t
            .lock()
            .entries()
            .filter(|e| ip.is_none_or(|ip| e.ip == ip) && e.open_streams() == 0)
            .map(|e| (e.id, e.idle_since_ms()))
            .collect();
        (idle.values().min().copied(), idle)
    }

    #[test]
    fn cached_candidates_always_pick_what_a_full_scan_would() {
        // More connections than one scan caches, streams opening and closing between evictions,
        // all on the real clock (as in the server: idle times only ever move forward).
        let (cap, per_ip) = (3 * VICTIM_CANDIDATES, 2 * VICTIM_CANDIDATES);
        let t = table(cap, per_ip);
        let mut guards: Vec<StreamGuard> = Vec::new();
        let mut rng = 0x2545_f491_4f6c_dd1d_u64; // xorshift: a fixed, varied sequence
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        let (mut evictions, mut refusals) = (0, 0);
        for i in 0..3000u64 {
            if i % 100 == 0 {
                std::thread::sleep(Duration::from_millis(2)); // spread the idle times
            }
            let ip = if next() % 3 == 0 { A } else { B };
            let scope = if t.lock().count(IpAddr::from(ip)) >= per_ip {
                Some(Some(IpAddr::from(ip)))
            } else if t.len() >= cap {
                Some(None)
            } else {
                None
            };
            let before = scope.map(|s| full_scan(&t, s));
            match (t.admit(addr(ip, (i % 60_000) as u16)), before) {
                (Ok(_), Some((Some(longest), idle))) => {
                    evictions += 1;
                    let gone: Vec<u64> = {
                        let live = t.lock();
                        let ids: std::collections::HashSet<u64> =
                            live.entries().map(|e| e.id).collect();
                        idle.keys()
                            .filter(|id| !ids.contains(id))
                            .copied()
                            .collect()
                    };
                    // One victim, as long idle as the longest (ties within a millisecond may
                    // go either way).
                    assert_eq!(gone.len(), 1, "step {i}: evicted {gone:?}");
                    assert_eq!(idle[&gone[0]], longest, "step {i}");
                }
                (Ok(_), None) => {}
                (Err(_), Some((None, _))) => refusals += 1,
                (got, want) => panic!("step {i}: got {got:?}, expected {want:?}"),
            }
            // Open or close a stream on a random live connection now and then.
            match next() % 4 {
                0 => {
                    let live: Vec<_> = t.lock().entries().cloned().collect();
                    if !live.is_empty() {
                        let e = &live[(next() % live.len() as u64) as usize];
                        guards.push(e.open_stream());
                    }
                }
                1 if !guards.is_empty() => {
                    let k = (next() % guards.len() as u64) as usize;
                    guards.swap_remove(k);
                }
                _ => {}
            }
        }
        assert!(
            evictions > 1000 && refusals < evictions,
            "{evictions} evictions, {refusals} refusals"
        );
    }

    #[test]
    fn only_connections_idle_for_the_timeout_are_reaped() {
        let t = table(100, 100);
        let t0 = Instant::now();
        let s = Duration::from_secs;
        let old = t.admit_at(addr(A, 1), t0).unwrap();
        let busy = t.admit_at(addr(A, 2), t0).unwrap();
        let _stream = busy.open_stream();
        let young = t.admit_at(addr(B, 1), t0 + s(5)).unwrap();
        assert_eq!(t.reap_idle(t0 + s(9)), 0);
        assert_eq!(t.reap_idle(t0 + s(10)), 1);
        assert!(old.is_closed() && !busy.is_closed() && !young.is_closed());
        assert_eq!(t.reap_idle(t0 + s(15)), 1);
        assert!(young.is_closed() && !busy.is_closed());
        assert_eq!(t.len(), 1);
        let text = t.metrics.encode();
        assert!(text.contains("abp_connections_open 1"), "{text}");
        assert!(
            text.contains("abp_connections_evicted_total{reason=\"idle\"} 2"),
            "{text}"
        );
    }

    #[test]
    fn the_cap_stays_below_the_descriptor_limit() {
        assert_eq!(cap_for_fd_limit(4096, None), 4096);
        assert_eq!(
            cap_for_fd_limit(4096, Some(4096)),
            4096 - FD_RESERVE as usize
        );
        assert_eq!(cap_for_fd_limit(4096, Some(1_048_576)), 4096);
        assert_eq!(cap_for_fd_limit(4096, Some(100)), 50);
        assert_eq!(cap_for_fd_limit(0, Some(100)), 1);
        assert_eq!(
            reap_interval(Duration::from_secs(60)),
            Duration::from_secs(5)
        );
        assert_eq!(
            reap_interval(Duration::from_secs(3)),
            Duration::from_millis(750)
        );
        assert_eq!(reap_interval(Duration::from_millis(1)), MIN_REAP_INTERVAL);
    }
}
