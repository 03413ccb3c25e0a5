//! The link's streaming session: one `StreamPredict` stream at a time with one request in flight,
//! replaced with capped exponential backoff when it breaks or falls silent, until shutdown.
//!
//! Rebalancing: a response flagged `stream_ending` (the server's maximum connection age) starts a
//! move beside the running stream: the least-loaded replica is connected and its spec checked
//! ([`fetch_least_loaded`]) while the old stream goes on serving. At the first response after the
//! new connection is ready (nothing in flight on the old stream then) the session ends and the
//! next one opens its stream on that connection at once, so the arm never waits on a reconnect. A
//! server whose grace is 0 ends the old stream right after the flagged response; the request sent
//! on it is lost and the move is awaited (milliseconds) while the queued chunk keeps the arm going.

use crate::spec::SpecError;
use crate::telemetry::NoteLevel;
use abp_proto::v1;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use super::{
    Connection, Link, LinkError, ProtocolViolation, RESPONSE_TIMEOUT_MARGIN, RPC_TIMEOUT, Served,
    SessionEnd, fetch_least_loaded, fetch_spec_from,
};
use crate::spec::ModelSpec;

/// A move in progress: the connection to the least-loaded replica being opened.
type Move = std::pin::Pin<
    Box<dyn std::future::Future<Output = Result<(ModelSpec, Connection), LinkError>> + Send>,
>;

impl Link {
    /// Runs until `shutdown`, or until the control loop drops its observation channel.
    /// `channel` is an already connected channel to reuse for the first session (`None`: the link
    /// connects through the pool itself).
    pub async fn run(mut self, mut channel: Option<Connection>, shutdown: CancellationToken) {
        let counters = Arc::clone(&self.ctx.shared);
        let counters = &counters.counters;
        let mut backoff = self.config.backoff_initial;
        let mut sessions: u64 = 0;
        // The previous session ended in a move: the next one is not a reconnect.
        let mut moved = false;
        loop {
            if shutdown.is_cancelled() {
                break;
            }
            let ch = match channel.take() {
                Some(ch) => Ok(ch),
                None => self.reconnect().await,
            };
            let mut fail_over_now = false;
            let ended = match ch {
                Ok(conn) => {
                    sessions += 1;
                    let url = conn.target.url.clone();
                    if std::mem::take(&mut moved) {
                        counters.rebalances.fetch_add(1, Ordering::Relaxed);
                        tracing::info!(
                            "policy link moved from {} to {url} (the server's maximum connection age)",
                            self.last_target.as_deref().unwrap_or("?")
                        );
                    } else if sessions > 1 {
                        counters.reconnects.fetch_add(1, Ordering::Relaxed);
                        if self.last_target.as_deref() != Some(url.as_str()) {
                            counters.failovers.fetch_add(1, Ordering::Relaxed);
                            tracing::info!(
                                "policy link failed over from {} to {url}",
                                self.last_target.as_deref().unwrap_or("?")
                            );
                        } else {
                            tracing::info!("policy link reconnected to {url}");
                        }
                    }
                    self.last_target = Some(url.clone());
                    counters.connected.store(true, Ordering::Relaxed);
                    let (end, served) = self
                        .session(conn.channel, conn.reports_load, &shutdown)
                        .await;
                    counters.connected.store(false, Ordering::Relaxed);
                    if served {
                        backoff = self.config.backoff_initial;
                    }
                    if matches!(end, SessionEnd::Broken) {
                        self.note(NoteLevel::Warn, || {
                            let cause = self.ctx.shared.last_break().unwrap_or_default();
                            format!("policy link broke ({cause}); holding and reconnecting")
                        });
                        // Let the next session try the other replicas first.
                        self.ctx.servers.mark_down(&url);
                        fail_over_now = served && self.ctx.servers.targets().len() > 1;
                    }
                    end
                }
                Err(e) => {
                    counters.connect_failures.fetch_add(1, Ordering::Relaxed);
                    // The first failure in a row is worth a line; the retries every backoff are not.
                    if backoff == self.config.backoff_initial {
                        tracing::warn!("policy link: {e}; retrying");
                    } else {
                        tracing::debug!("policy link: {e}");
                    }
                    self.ctx.shared.record_break(e.to_string());
                    SessionEnd::Broken
                }
            };
            match ended {
                SessionEnd::Shutdown => break,
                SessionEnd::Move(next) => {
                    moved = true;
                    channel = match next {
                        Some(next) => {
                            let (spec, conn) = *next;
                            match self.check_contract(&spec) {
                                Ok(()) => Some(conn),
                                Err(e) => {
                                    tracing::warn!("policy link: {e}; reconnecting");
                                    None
                                }
                            }
                        }
                        None => None,
                    };
                }
                // A healthy stream broke and other replicas exist: fail over at once.
                SessionEnd::Broken if fail_over_now => {}
                SessionEnd::Broken => {
                    tokio::select! {
                        () = shutdown.cancelled() => break,
                        () = tokio::time::sleep(backoff) => {}
                    }
                    backoff = (backoff * 2).min(self.config.backoff_max);
                }
            }
            if self.ctx.observations.has_changed().is_err() {
                break; // the control loop is gone
            }
        }
        self.wind_down();
    }

    /// Virtual time: ends the link as [`Link::run`] ends it (no plan left published, the frame
    /// recording flushed).
    pub fn finish(mut self) {
        self.wind_down();
    }

    fn wind_down(&mut self) {
        self.ctx.shared.counters.abandon();
        self.ctx.plans.store(None);
        self.current = None;
        self.retired.clear();
        if let Err(e) = self.ctx.images.finish() {
            tracing::error!("recording the frames sent: {e}");
        }
    }

    /// Connects again and checks that the model still has the same contract.
    async fn reconnect(&mut self) -> Result<Connection, LinkError> {
        let servers = Arc::clone(&self.ctx.servers);
        let (spec, channel) = fetch_spec_from(
            &servers,
            self.last_target.as_deref(),
            Some(&self.ctx.shared),
        )
        .await?;
        self.check_contract(&spec)?;
        Ok(channel)
    }

    /// Checks that `spec`, fetched for a new session, has the contract the link was built for.
    fn check_contract(&self, spec: &ModelSpec) -> Result<(), LinkError> {
        if !self.spec.same_contract(spec) {
            self.ctx
                .shared
                .counters
                .spec_mismatches
                .fetch_add(1, Ordering::Relaxed);
            tracing::error!(
                "server now serves {} {} with a different contract; holding the arm",
                spec.name,
                spec.version
            );
            return Err(
                SpecError::Mismatch("model contract changed on reconnect".to_owned()).into(),
            );
        }
        if spec.version != self.spec.version {
            tracing::warn!(
                "server model version changed: {} -> {}",
                self.spec.version,
                spec.version
            );
        }
        Ok(())
    }

    /// Starts connecting to the least-loaded replica for a stream leaving the current one.
    fn start_move(&self) -> Move {
        let (pool, shared) = (Arc::clone(&self.ctx.servers), Arc::clone(&self.ctx.shared));
        let current = self.last_target.clone().unwrap_or_default();
        tracing::debug!("policy stream to {current}: the server asks it to move");
        Box::pin(async move { fetch_least_loaded(&pool, &current, Some(&shared)).await })
    }

    /// The end of a session whose move finished with `done`.
    fn moved(done: Result<(ModelSpec, Connection), LinkError>) -> SessionEnd {
        match done {
            Ok(next) => SessionEnd::Move(Some(Box::new(next))),
            Err(e) => {
                tracing::warn!(
                    "policy link: moving to the least-loaded replica: {e}; reconnecting"
                );
                SessionEnd::Move(None)
            }
        }
    }

    /// One stream session; returns how it ended and whether any chunk was served. `reports_load`:
    /// the server reported its load, so a clean end of a stream that answered is a request to move.
    ///
    /// The first observation is queued before the call is awaited: a server may send its response
    /// headers only with its first reply (grpc-python does), and waiting for headers first would
    /// deadlock. Every way a session ends is logged with its cause.
    async fn session(
        &mut self,
        channel: Channel,
        reports_load: bool,
        shutdown: &CancellationToken,
    ) -> (SessionEnd, bool) {
        let shared = Arc::clone(&self.ctx.shared);
        let counters = &shared.counters;
        let server = self.config.server.clone();
        let broken = |cause: &str| {
            counters.stream_breaks.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("policy stream to {server} broke: {cause}; holding and reconnecting");
            shared.record_break(format!("stream to {server}: {cause}"));
            (SessionEnd::Broken, false)
        };
        let stale_horizon = Duration::from_secs_f64(
            (self.spec.chunk_len() as f64 - 1.0 - self.spec.history_steps as f64)
                * self.spec.step_s(),
        );
        let response_timeout = stale_horizon + RESPONSE_TIMEOUT_MARGIN;
        let mut client = self.ctx.servers.client(channel);
        let (tx, rx) = mpsc::channel::<v1::PredictRequest>(1);
        // A sync request sent on a previous session may have been lost with it: ask again.
        self.last_sync_request = 0;
        let Some(obs) = self.next_observation(shutdown).await else {
            return (SessionEnd::Shutdown, false);
        };
        let mut in_flight = self.in_flight(&obs);
        let first = self.request(&obs, in_flight.id);
        if tx.try_send(first).is_err() {
            return broken("the request channel refused the first observation");
        }
        let call = client.stream_predict(tokio_stream::wrappers::ReceiverStream::new(rx));
        // The headers may come only with the first reply: allow as long as a reply may take.
        let mut responses = tokio::select! {
            () = shutdown.cancelled() => return (SessionEnd::Shutdown, false),
            r = tokio::time::timeout(RPC_TIMEOUT.max(response_timeout), call) => match r {
                Ok(Ok(resp)) => resp.into_inner(),
                Ok(Err(status)) => {
                    counters.count_grpc_error(status.code() as i32);
                    return broken(&format!(
                        "StreamPredict refused: {:?}: {}",
                        status.code(),
                        status.message()
                    ));
                }
                Err(_) => {
                    counters.response_timeouts.fetch_add(1, Ordering::Relaxed);
                    return broken(&format!(
                        "no response headers within {:?}",
                        RPC_TIMEOUT.max(response_timeout)
                    ));
                }
            }
        };
        counters.requests.fetch_add(1, Ordering::Relaxed);
        counters.sent(in_flight.t_sent);
        let mut served = false;
        // Rebalancing: the flag was seen; the move in progress; the connection it opened.
        let mut ending = false;
        let mut mover: Option<Move> = None;
        let mut ready: Option<Result<(ModelSpec, Connection), LinkError>> = None;
        // Whether this stream answered at all: a clean end before any answer is a break (no
        // tight loop of moves against a server that ends every stream at once).
        let mut answered = false;
        let broken = |cause: &str, served: bool| {
            counters.stream_breaks.fetch_add(1, Ordering::Relaxed);
            counters.abandon();
            tracing::warn!("policy stream to {server} broke: {cause}; holding and reconnecting");
            shared.record_break(format!("stream to {server}: {cause}"));
            (SessionEnd::Broken, served)
        };
        loop {
            let message = tokio::select! {
                () = shutdown.cancelled() => return (SessionEnd::Shutdown, served),
                r = tokio::time::timeout(response_timeout, responses.message()) => r,
                // `message` is cancel-safe: the stream keeps its state for the next call.
                done = async {
                    match mover.as_mut() {
                        Some(m) => m.await,
                        None => std::future::pending().await,
                    }
                }, if mover.is_some() => {
                    mover = None;
                    ready = Some(done);
                    continue;
                }
            };
            let response = match message {
                Ok(Ok(Some(response))) => response,
                Ok(Ok(None)) if ending || (reports_load && answered) => {
                    // The grace is over (or 0; or the cut came with nothing in flight, so no flag):
                    // the request in flight here is lost; go where the move leads.
                    counters.abandon();
                    if !ending {
                        mover = Some(self.start_move());
                    }
                    let next = match (ready.take(), mover.take()) {
                        (Some(done), _) => done,
                        (None, Some(m)) => tokio::select! {
                            () = shutdown.cancelled() => return (SessionEnd::Shutdown, served),
                            done = m => done,
                        },
                        (None, None) => Err(LinkError::Unreachable {
                            url: server.clone(),
                            reason: "no move in progress".to_owned(),
                        }),
                    };
                    return (Self::moved(next), served);
                }
                Ok(Ok(None)) => return broken("the server closed the stream", served),
                Ok(Err(status)) => {
                    counters.count_grpc_error(status.code() as i32);
                    return broken(
                        &format!("{:?}: {}", status.code(), status.message()),
                        served,
                    );
                }
                Err(_) => {
                    counters.response_timeouts.fetch_add(1, Ordering::Relaxed);
                    return broken(&format!("no response within {response_timeout:?}"), served);
                }
            };
            answered = true;
            if response.stream_ending && !ending {
                ending = true;
                mover = Some(self.start_move());
            }
            match self.handle_response(response, in_flight) {
                Ok(Served::Plan) => served = true,
                Ok(unserved) => {
                    self.forget_sync_request(in_flight);
                    if unserved == Served::Refused {
                        // Do not hammer a server that refuses: wait a tick before the next request.
                        tokio::select! {
                            () = shutdown.cancelled() => return (SessionEnd::Shutdown, served),
                            () = tokio::time::sleep(Duration::from_secs_f64(self.config.period_s)) => {}
                        }
                    }
                }
                Err(ProtocolViolation(cause)) => return broken(&cause, served),
            }
            // Nothing is in flight on the old stream now: switch if the move is ready.
            if let Some(done) = ready.take() {
                return (Self::moved(done), served);
            }
            let Some(obs) = self.next_observation(shutdown).await else {
                return (SessionEnd::Shutdown, served);
            };
            in_flight = self.in_flight(&obs);
            let request = self.request(&obs, in_flight.id);
            if tx.send(request).await.is_err() {
                if ending || (reports_load && answered) {
                    // The server ended the stream for its age before this request went out: the
                    // next read says how it ended.
                    continue;
                }
                return broken("the request stream closed", served);
            }
            counters.requests.fetch_add(1, Ordering::Relaxed);
            counters.sent(in_flight.t_sent);
        }
    }
}
