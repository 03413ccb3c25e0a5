//! The table of live connections and its admission: a global cap and a per-source-IP cap, eviction
//! of the longest-idle connection without an open stream at a cap (cached candidates, so a flood
//! cannot make accept slow), refusal only when every candidate carries a stream, and the idle
//! reap. Its lock is taken at accept, close and reap only, never per message.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;

use super::caps::ConnectionLimits;
use super::entry::{ConnEntry, millis_since};
use crate::labels::{EvictReason, RejectReason};
use crate::metrics::Metrics;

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
    pub fn reason(self) -> RejectReason {
        match self {
            ConnRefusal::PerIp => RejectReason::PerIpConnectionLimit,
            ConnRefusal::Global => RejectReason::ConnectionLimit,
        }
    }
}

/// Eviction candidates one scan keeps for the next evictions.
pub(super) const VICTIM_CANDIDATES: usize = 64;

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
pub(super) struct Live {
    by_ip: HashMap<IpAddr, IpConns>,
    candidates: Candidates,
    len: usize,
}

impl Live {
    /// Open connections from `ip`.
    pub(super) fn count(&self, ip: IpAddr) -> usize {
        self.by_ip.get(&ip).map_or(0, |c| c.conns.len())
    }

    pub(super) fn entries(&self) -> impl Iterator<Item = &Arc<ConnEntry>> {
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
    pub(super) metrics: Arc<Metrics>,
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

    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, Live> {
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

    /// [`ConnectionTable::admit`] at `now` (tests step the clock).
    pub(super) fn admit_at(
        &self,
        peer: SocketAddr,
        now: Instant,
    ) -> Result<Arc<ConnEntry>, ConnRefusal> {
        let ip = peer.ip();
        let mut live = self.lock();
        if live.count(ip) >= self.limits.max_per_ip {
            let victim = live.victim(Some(ip)).ok_or(ConnRefusal::PerIp)?;
            self.evict(&mut live, &victim, EvictReason::Capacity);
        }
        if live.len >= self.limits.max_connections {
            let victim = live.victim(None).ok_or(ConnRefusal::Global)?;
            self.evict(&mut live, &victim, EvictReason::Capacity);
        }
        let entry = Arc::new(ConnEntry {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            peer,
            ip,
            epoch: self.epoch,
            accepted: now,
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
    fn evict(&self, live: &mut Live, entry: &ConnEntry, reason: EvictReason) {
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
        self.evict(&mut live, &victim, EvictReason::Capacity);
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
            self.evict(&mut live, victim, EvictReason::Idle);
        }
        if !idle.is_empty() {
            self.publish(&live);
        }
        idle.len()
    }
}
