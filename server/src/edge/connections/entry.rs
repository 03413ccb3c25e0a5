//! One live connection: its [`ConnEntry`] in the table, the [`StreamGuard`] of each open call on
//! it, and the [`ConnInfo`] every request of it carries (read back by [`conn_info`]).

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};

/// One live connection.
#[derive(Debug)]
pub struct ConnEntry {
    pub(super) id: u64,
    pub(super) peer: SocketAddr,
    pub(super) ip: IpAddr,
    pub(super) epoch: Instant,
    /// When the connection was accepted (its age counts from here).
    pub(super) accepted: Instant,
    pub(super) open_streams: AtomicUsize,
    /// Milliseconds after `epoch` at which the connection last had no open stream.
    pub(super) idle_since_ms: AtomicU64,
    pub(super) close: CancellationToken,
    /// One permit per byte of unfinished request messages this connection may hold.
    pub(super) body_share: Arc<Semaphore>,
}

pub(super) fn millis_since(epoch: Instant, now: Instant) -> u64 {
    u64::try_from(now.saturating_duration_since(epoch).as_millis()).unwrap_or(u64::MAX)
}

impl ConnEntry {
    /// The peer's address.
    pub fn peer(&self) -> SocketAddr {
        self.peer
    }

    /// When the connection was accepted: its age (`crate::edge::age`) counts from here.
    pub fn accepted_at(&self) -> Instant {
        self.accepted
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

    pub(super) fn stamp_idle(&self, now: Instant) {
        self.idle_since_ms
            .store(millis_since(self.epoch, now), Ordering::Release);
    }

    pub(super) fn idle_since_ms(&self) -> u64 {
        self.idle_since_ms.load(Ordering::Acquire)
    }

    /// Stream-less and idle since at or before `cutoff_ms`.
    pub(super) fn is_idle_since(&self, cutoff_ms: u64) -> bool {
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

/// The connection a request came on (set by [`super::TrackedStream`], inside
/// `TlsConnectInfo` on a TLS server).
pub fn conn_info<B>(req: &http::Request<B>) -> Option<&ConnInfo> {
    let ext = req.extensions();
    ext.get::<ConnInfo>().or_else(|| {
        ext.get::<TlsConnectInfo<ConnInfo>>()
            .map(TlsConnectInfo::get_ref)
    })
}

/// The peer address of the connection a request came on, if known.
pub fn peer_addr<B>(req: &http::Request<B>) -> Option<SocketAddr> {
    conn_info(req).and_then(|c| c.tcp.remote_addr())
}
