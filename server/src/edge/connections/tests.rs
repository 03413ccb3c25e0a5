use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::caps::FD_RESERVE;
use super::reaper::MIN_REAP_INTERVAL;
use super::table::VICTIM_CANDIDATES;
use super::*;
use crate::metrics::Metrics;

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
    let text = t.metrics.encode(abp_metrics_http::Format::OpenMetrics);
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
    let text = t.metrics.encode(abp_metrics_http::Format::OpenMetrics);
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
