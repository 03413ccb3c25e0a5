//! Reaching a server: the channel to a URL, and the spec fetched from any replica of the pool (the
//! start-up check and every reconnect), or from the least-loaded replica when the server asks a
//! stream to move (rebalancing: [`fetch_least_loaded`]).

use abp_proto::v1;
use tonic::transport::{Channel, Endpoint};

use super::counters::LinkShared;
use super::transport::{ServerPool, Target};
use super::{CONNECT_TIMEOUT, KEEPALIVE, LinkError, RPC_TIMEOUT};
use crate::spec::ModelSpec;

/// A connected channel and the replica it reaches.
#[derive(Debug, Clone)]
pub struct Connection {
    /// The channel.
    pub channel: Channel,
    /// The replica.
    pub target: Target,
    /// The replica reported its load (`PolicySpec.open_streams`): a server that does ends a stream
    /// with status OK only for its maximum connection age, so such an end asks the link to move.
    pub reports_load: bool,
}

/// Builds the channel to `url` (lazy: it connects on first use).
///
/// # Errors
/// [`LinkError::BadUrl`].
pub fn endpoint(url: &str) -> Result<Endpoint, LinkError> {
    Endpoint::from_shared(url.to_owned())
        .map(|e| {
            e.connect_timeout(CONNECT_TIMEOUT)
                .tcp_nodelay(true)
                .http2_keep_alive_interval(KEEPALIVE)
                .keep_alive_timeout(KEEPALIVE)
                .keep_alive_while_idle(true)
        })
        .map_err(|e| LinkError::BadUrl {
            url: url.to_owned(),
            reason: e.to_string(),
        })
}

/// Connects to a replica of `pool` and fetches the model spec: the candidates in the pool's order
/// (round-robin, `avoid` and replicas that just failed last), the first that answers wins. Replicas that
/// cannot be reached are marked down; failed calls are counted by status code in `shared`.
///
/// # Errors
/// [`LinkError::Unreachable`] (naming every replica's failure) if none answers, or the one replica's
/// [`LinkError::Connect`] or [`LinkError::Unreachable`]; [`LinkError::Spec`] if a spec is malformed.
pub async fn fetch_spec_from(
    pool: &ServerPool,
    avoid: Option<&str>,
    shared: Option<&LinkShared>,
) -> Result<(ModelSpec, Connection), LinkError> {
    pool.refresh().await;
    let mut failures = Vec::new();
    for target in pool.candidates(avoid) {
        match fetch_spec_at(pool, &target, shared).await {
            Ok((spec, channel, load)) => {
                pool.mark_up(&target.url);
                let reports_load = load.is_some();
                return Ok((
                    spec,
                    Connection {
                        channel,
                        target,
                        reports_load,
                    },
                ));
            }
            Err(e @ (LinkError::Spec(_) | LinkError::Refused { .. })) => return Err(e),
            Err(e) => {
                pool.mark_down(&target.url);
                failures.push(e);
            }
        }
    }
    if failures.len() == 1
        && let Some(only) = failures.pop()
    {
        return Err(only);
    }
    Err(LinkError::Unreachable {
        url: pool.describe(),
        reason: if failures.is_empty() {
            "no server address".to_owned()
        } else {
            failures
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; ")
        },
    })
}

/// Connects to the least-loaded replica of `pool` for a stream that must leave `current` (its
/// server flagged `stream_ending`): every replica is asked for its spec at once, on a fresh
/// connection each, and the one with the fewest open `StreamPredict` streams wins, `current` counted
/// without the stream that is leaving it (so a balanced fleet stays where it is); ties go to
/// `current`, then to the pool's order. A replica that does not report its load (an older server)
/// ranks after those that do. Replicas that cannot be reached are marked down.
///
/// # Errors
/// As [`fetch_spec_from`]: [`LinkError::Spec`] or [`LinkError::Refused`] from any replica, else
/// [`LinkError::Unreachable`] when none answers.
pub async fn fetch_least_loaded(
    pool: &ServerPool,
    current: &str,
    shared: Option<&LinkShared>,
) -> Result<(ModelSpec, Connection), LinkError> {
    pool.refresh().await;
    // Down replicas too: one that came back up is what the move is for.
    let targets = pool.targets();
    let probes = targets.iter().map(|t| fetch_spec_at(pool, t, shared));
    let answers = futures::future::join_all(probes).await;
    let mut best: Option<((u64, bool, usize), ModelSpec, Connection)> = None;
    let mut failures = Vec::new();
    for (k, (target, answer)) in targets.into_iter().zip(answers).enumerate() {
        match answer {
            Ok((spec, channel, load)) => {
                pool.mark_up(&target.url);
                let is_current = target.url == current;
                let rank = (load_rank(load, is_current), !is_current, k);
                if best.as_ref().is_none_or(|(r, _, _)| rank < *r) {
                    let reports_load = load.is_some();
                    let conn = Connection {
                        channel,
                        target,
                        reports_load,
                    };
                    best = Some((rank, spec, conn));
                }
            }
            Err(e @ (LinkError::Spec(_) | LinkError::Refused { .. })) => return Err(e),
            Err(e) => {
                pool.mark_down(&target.url);
                failures.push(e.to_string());
            }
        }
    }
    best.map(|(_, spec, conn)| (spec, conn))
        .ok_or_else(|| LinkError::Unreachable {
            url: pool.describe(),
            reason: if failures.is_empty() {
                "no server address".to_owned()
            } else {
                failures.join("; ")
            },
        })
}

/// The rank of a replica by its reported open streams (lower is better): `current`'s own leaving
/// stream is not counted; an unreported load ranks after every reported one.
pub(super) fn load_rank(open_streams: Option<u32>, is_current: bool) -> u64 {
    match open_streams {
        Some(n) => u64::from(n.saturating_sub(u32::from(is_current))),
        None => u64::MAX,
    }
}

/// Connects to `target` and fetches its spec, with the open streams it reported (`None`: an older
/// server that does not report them).
async fn fetch_spec_at(
    pool: &ServerPool,
    target: &Target,
    shared: Option<&LinkShared>,
) -> Result<(ModelSpec, Channel, Option<u32>), LinkError> {
    let url = &target.url;
    let unreachable = |reason: String| LinkError::Unreachable {
        url: url.to_owned(),
        reason,
    };
    let channel = tokio::time::timeout(RPC_TIMEOUT, pool.endpoint(target)?.connect())
        .await
        .map_err(|_| unreachable("connect timed out".to_owned()))?
        .map_err(|source| LinkError::Connect {
            url: url.to_owned(),
            source,
        })?;
    let mut client = pool.client(channel.clone());
    let spec = tokio::time::timeout(
        RPC_TIMEOUT,
        client.get_policy_spec(v1::GetPolicySpecRequest {}),
    )
    .await
    .map_err(|_| unreachable("GetPolicySpec timed out".to_owned()))?
    .map_err(|s| {
        if let Some(shared) = shared {
            shared.counters.count_grpc_error(s.code() as i32);
        }
        match s.code() {
            tonic::Code::Unauthenticated | tonic::Code::PermissionDenied => LinkError::Refused {
                url: url.to_owned(),
                code: s.code(),
                message: s.message().to_owned(),
            },
            code => unreachable(format!("GetPolicySpec: {code:?}: {}", s.message())),
        }
    })?
    .into_inner();
    let load = spec.open_streams;
    Ok((ModelSpec::from_wire(spec)?, channel, load))
}
