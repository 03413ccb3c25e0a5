//! The policy link: a tokio task that keeps one `StreamPredict` session with the server, one request
//! in flight, always sending the newest observation; on each response it places the chunk on the
//! client clock, drops it if stale, merges it (CCR by default) against the executed history and hands
//! the new plan to the control tick through an `ArcSwap` (lock-free). A broken or silent stream is
//! replaced with capped exponential backoff while the arm holds.
//!
//! - [`extras`]: the extra tensors (goal) per observation, with schedules and run-time changes;
//! - [`images`]: the camera images per observation, their age at the tick and the stale-image hold;
//! - [`transport`]: TLS, the bearer token, and the pool of replicas sessions spread and fail over across;
//! - [`transport_flags`]: the TLS and token flags that become a [`transport::ServerPool`];
//! - the model spec it checks is [`crate::spec`];
//! - `counters`: the link's counters and histograms ([`LinkShared`]);
//! - `connect`: the channel to a replica and the spec fetched from the pool;
//! - `stream`: the streaming session loop, its reconnects and backoff;
//! - `placement`: a chunk placed on the client clock, merged and handed to the tick;
//! - [`pacing`]: server-advised pacing, the wait between requests the server asks for, bounded by
//!   the plan's end;
//! - this module: the link's state, its requests and the responses it reads (also stepped by the
//!   caller in virtual time).

mod connect;
mod counters;
pub mod extras;
pub mod images;
pub mod noise;
pub mod pacing;
mod placement;
mod stream;
pub mod transport;
pub mod transport_flags;

pub use connect::{Connection, endpoint, fetch_least_loaded, fetch_spec_from};
pub use counters::{LinkCounters, LinkShared};

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use abp_proto::v1;
use arc_swap::ArcSwapOption;
use nalgebra::DMatrix;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use crate::control::ExecutionMode;
use crate::history::{ExecutedHistory, HistorySnapshot};
use crate::merge::{MergeSettings, Merger, ModelMergeDefaults};
use crate::observation::Observation;
use crate::spec::{ModelSpec, SpecError};
use crate::telemetry::{NoteLevel, TelemetryTx};
use crate::trajectory::Plan;
use abp_proto::domain::CameraImage;
use abp_robot::clock::Clock;
use extras::{Extras, ExtrasSchedule};
use images::ImageFeed;
use pacing::Pacer;
use transport::ServerPool;

/// First reconnect delay.
pub const BACKOFF_INITIAL: Duration = Duration::from_millis(100);
/// Longest reconnect delay.
pub const BACKOFF_MAX: Duration = Duration::from_secs(2);
/// TCP connect timeout.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(1);
/// Timeout of `GetPolicySpec` and of opening the stream.
pub const RPC_TIMEOUT: Duration = Duration::from_secs(2);
/// HTTP/2 keep-alive ping interval and timeout: a dead connection is noticed within about twice this.
pub const KEEPALIVE: Duration = Duration::from_millis(500);
/// Margin past the stale horizon before a silent stream is declared broken.
pub const RESPONSE_TIMEOUT_MARGIN: Duration = Duration::from_millis(200);
/// Most attempts to place a plan before a racing tick; the last attempt is published anyway.
pub const PLACE_ATTEMPTS: usize = 3;
/// Longest wait for a running tick to finish before taking the history snapshot.
pub const TICK_IDLE_WAIT: Duration = Duration::from_millis(2);
/// Largest round trip the histogram records, µs (longer ones are clamped).
pub const RTT_HISTOGRAM_MAX_US: u64 = 60_000_000;
/// Largest response-to-plan hand-off the histogram records, ns.
pub const HANDOFF_HISTOGRAM_MAX_NS: u64 = 10_000_000_000;
/// Largest server batch size the histogram records.
pub const BATCH_HISTOGRAM_MAX: u64 = 65_536;
/// Number of gRPC status codes (0 OK .. 16 UNAUTHENTICATED).
pub const GRPC_CODES: usize = 17;
/// Default widening of the spec's action range a control point may reach, in range widths on each
/// side: a model may overshoot its training range a little, never by much (finite but absurd points,
/// 1e6 or 3.4e38, would drive the arm into its hard limits). The demo policy's gripper points, fitted
/// to open/close steps, overshoot by up to 0.11 widths; 0.2 still refuses 2.9 rad on a ±2 rad range.
pub const DEFAULT_ACTION_RANGE_MARGIN: f64 = 0.2;

/// Why the link could not start or keep going.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The server URL is invalid.
    #[error("invalid server URL `{url}`: {reason}")]
    BadUrl {
        /// The URL given.
        url: String,
        /// Why it is invalid.
        reason: String,
    },
    /// tonic refused the TLS settings for the server.
    #[error("invalid server URL `{url}`: TLS settings: {source}")]
    Tls {
        /// The URL.
        url: String,
        /// Why.
        #[source]
        source: tonic::transport::Error,
    },
    /// Could not connect to the server (the transport error, with its causes in the message too, as
    /// the failures of several replicas are listed by their messages).
    #[error("server {url}: connect: {}", abp_logging::error_chain(source))]
    Connect {
        /// The URL.
        url: String,
        /// Why.
        #[source]
        source: tonic::transport::Error,
    },
    /// Could not call the server, or it did not answer in time.
    #[error("server {url}: {reason}")]
    Unreachable {
        /// The URL.
        url: String,
        /// What failed.
        reason: String,
    },
    /// The server refused this client's credentials (UNAUTHENTICATED, PERMISSION_DENIED): retrying
    /// or another replica will not help.
    #[error("server {url} refused the client: {code:?}: {message}")]
    Refused {
        /// The URL.
        url: String,
        /// The gRPC status code.
        code: tonic::Code,
        /// The server's message.
        message: String,
    },
    /// The served model does not fit.
    #[error(transparent)]
    Spec(#[from] SpecError),
}

/// Settings of the link.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    /// Server URL, e.g. `http://127.0.0.1:50051`.
    pub server: String,
    /// Execution mode.
    pub mode: ExecutionMode,
    /// Merge settings.
    pub merge: MergeSettings,
    /// Control loop period, s.
    pub period_s: f64,
    /// Seed base of the requests' noise (`None`: server-chosen, or the repeat default).
    pub seed: Option<u64>,
    /// Whether each request asks for new noise or repeats one.
    pub noise: noise::RequestNoise,
    /// Denoising steps per request (`None`: the model's default).
    pub steps: Option<u32>,
    /// First reconnect delay.
    pub backoff_initial: Duration,
    /// Longest reconnect delay.
    pub backoff_max: Duration,
    /// Control points beyond the spec's action range widened by this many range widths are refused.
    pub action_range_margin: f64,
    /// Async mode: honour the server's advised interval between requests ([`pacing`]).
    pub server_pacing: bool,
}

/// The channels the link talks through.
pub struct LinkContext {
    /// Where plans go.
    pub plans: Arc<ArcSwapOption<Plan>>,
    /// What the tick executed.
    pub history: Arc<ExecutedHistory>,
    /// The newest observation.
    pub observations: watch::Receiver<Observation>,
    /// Extras schedule.
    pub extras: ExtrasSchedule,
    /// Run-time extras overrides.
    pub extras_overrides: watch::Receiver<Extras>,
    /// The cameras, in the model's order (none for a model without cameras).
    pub images: ImageFeed,
    /// The client clock.
    pub clock: Arc<dyn Clock>,
    /// Counters.
    pub shared: Arc<LinkShared>,
    /// The replicas sessions may use, with TLS and the token.
    pub servers: Arc<ServerPool>,
}

/// A request in flight.
#[derive(Debug, Clone, Copy)]
struct InFlight {
    id: u64,
    t_obs: Duration,
    t_sent: Duration,
    sync_request: u64,
}

/// A request handed out by [`Link::poll_request`], to give back with its response or its loss.
#[derive(Debug, Clone, Copy)]
pub struct SentRequest(InFlight);

impl SentRequest {
    /// When the request was sent, on the session clock.
    pub fn sent_at(&self) -> Duration {
        self.0.t_sent
    }
}

/// How a session ended.
enum SessionEnd {
    Shutdown,
    Broken,
    /// The server flagged `stream_ending`: the next session goes to the connection the move opened
    /// (`None` when opening it failed: reconnect as usual, without holding the replica down).
    Move(Option<Box<(ModelSpec, Connection)>>),
}

/// The link task's state.
pub struct Link {
    config: LinkConfig,
    spec: ModelSpec,
    ctx: LinkContext,
    merger: Merger,
    current: Option<Arc<Plan>>,
    /// The plan `current` was built on (what the tick runs until `current` is due).
    current_base: Option<Arc<Plan>>,
    retired: Vec<Arc<Plan>>,
    snapshot: HistorySnapshot,
    next_id: u64,
    last_sent_tick: Option<u64>,
    last_sync_request: u64,
    /// The replica of the last session (`None` before the first).
    last_target: Option<String>,
    /// Allowed interval per action dimension (the spec's range widened by the margin).
    action_bounds: Vec<(f64, f64)>,
    /// The images of the observation [`Link::next_observation`] returned last.
    images: Vec<CameraImage>,
    /// Where new chunks and link events also go (the Rerun logger), without waiting.
    telemetry: Option<TelemetryTx>,
    /// Server-advised pacing of the requests.
    pacer: Pacer,
}

impl Link {
    /// A link for `spec` (already checked to fit the robot).
    ///
    /// # Errors
    /// [`LinkError::Spec`] if the spec's basis cannot be built.
    pub fn new(config: LinkConfig, spec: ModelSpec, ctx: LinkContext) -> Result<Self, LinkError> {
        let model = ModelMergeDefaults {
            basis: spec.basis()?,
            refit_dims: spec.refit_dims.clone(),
            ccr: spec.ccr,
        };
        let merger = Merger::new(config.merge.clone(), &model);
        let action_bounds = spec.action_bounds(config.action_range_margin);
        let pacer = Pacer::new(
            config.server_pacing && config.mode == ExecutionMode::Async,
            config.period_s,
        );
        Ok(Self {
            pacer,
            action_bounds,
            config,
            spec,
            ctx,
            merger,
            current: None,
            current_base: None,
            retired: Vec::new(),
            snapshot: HistorySnapshot::default(),
            next_id: 1,
            last_sent_tick: None,
            last_sync_request: 0,
            last_target: None,
            images: Vec::new(),
            telemetry: None,
        })
    }

    /// Also hands every new chunk, frame sent and link event to `telemetry` (never waiting on it).
    pub fn set_telemetry(&mut self, telemetry: TelemetryTx) {
        self.ctx.images.set_telemetry(telemetry.clone());
        self.telemetry = Some(telemetry);
    }

    /// A line for the telemetry's event log, if there is one.
    fn note(&self, level: NoteLevel, text: impl FnOnce() -> String) {
        if let Some(t) = &self.telemetry {
            t.note(self.ctx.clock.now(), level, text());
        }
    }

    /// Numbers a request for `obs` and stamps its send time.
    fn in_flight(&mut self, obs: &Observation) -> InFlight {
        let sent = InFlight {
            id: self.next_id,
            t_obs: obs.t_obs,
            t_sent: self.ctx.clock.now(),
            sync_request: obs.sync_request,
        };
        self.next_id += 1;
        self.pacer.on_sent(sent.t_sent);
        sent
    }

    /// Sync mode: a request that produced no plan must be asked again, or the arm would wait forever.
    fn forget_sync_request(&mut self, sent: InFlight) {
        if sent.sync_request > 0 && self.last_sync_request == sent.sync_request {
            self.last_sync_request = sent.sync_request - 1;
        }
    }

    /// Waits for an observation worth sending ([`Link::poll_observation`]).
    async fn next_observation(&mut self, shutdown: &CancellationToken) -> Option<Observation> {
        loop {
            if let Some(obs) = self.poll_observation() {
                return Some(obs);
            }
            tokio::select! {
                () = shutdown.cancelled() => return None,
                r = self.ctx.observations.changed() => if r.is_err() { return None },
            }
        }
    }

    /// The newest observation if it is worth sending: any newer tick (async) once the server's
    /// advised interval allows ([`pacing`]), or a new chunk request (sync), whose camera images are
    /// all fresh enough ([`ImageFeed::collect`] fills `self.images`);
    /// an observation held back for its images is skipped for the next tick's.
    fn poll_observation(&mut self) -> Option<Observation> {
        let allowed = self.pacer.may_send(self.ctx.clock.now(), self.plan_end());
        let candidate = {
            let obs = self.ctx.observations.borrow_and_update();
            let fresh = obs.is_valid()
                && match self.config.mode {
                    ExecutionMode::Async => self.last_sent_tick != Some(obs.tick),
                    ExecutionMode::Sync => obs.sync_request > self.last_sync_request,
                };
            if fresh && !allowed {
                // Paced: this tick's observation is skipped; the next tick's is looked at again.
                drop(obs);
                self.ctx
                    .shared
                    .counters
                    .paced_requests
                    .fetch_add(1, Ordering::Relaxed);
                return None;
            }
            fresh.then(|| obs.clone())
        }?;
        // Never look at the same tick twice.
        self.last_sent_tick = Some(candidate.tick);
        self.ctx
            .images
            .collect(candidate.tick, candidate.t_obs, &mut self.images)
            .ok()?;
        self.last_sync_request = self.last_sync_request.max(candidate.sync_request);
        Some(candidate)
    }

    /// When the newest plan's chunk runs out, on the client clock (`None`: no plan yet).
    fn plan_end(&self) -> Option<Duration> {
        let t = &self.current.as_ref()?.trajectory;
        let future_steps = t.domain_end() - t.history_steps;
        Some(t.t_ref + Duration::try_from_secs_f64(future_steps * t.step_s).ok()?)
    }

    /// Virtual time: the request for the newest observation worth sending, if there is one now, and
    /// the ticket [`Link::deliver`] or [`Link::lose`] takes back. The caller carries it to the server
    /// itself, one at a time as the streaming session does.
    pub fn poll_request(&mut self) -> Option<(v1::PredictRequest, SentRequest)> {
        let obs = self.poll_observation()?;
        let sent = self.in_flight(&obs);
        let request = self.request(&obs, sent.id);
        self.ctx
            .shared
            .counters
            .requests
            .fetch_add(1, Ordering::Relaxed);
        self.ctx.shared.counters.sent(sent.t_sent);
        Some((request, SentRequest(sent)))
    }

    /// Virtual time: the server's `response` to `sent` arrives now (the clock's time). Returns whether
    /// a plan was published.
    ///
    /// # Errors
    /// The cause, for a response that breaks the protocol (the streaming session would end).
    pub fn deliver(
        &mut self,
        response: v1::PredictResponse,
        sent: SentRequest,
    ) -> Result<bool, String> {
        match self.handle_response(response, sent.0) {
            Ok(Served::Plan) => Ok(true),
            Ok(_) => {
                self.forget_sync_request(sent.0);
                Ok(false)
            }
            Err(ProtocolViolation(cause)) => Err(cause),
        }
    }

    /// Virtual time: `sent` got no answer (an outage): counted as a response timeout and a stream
    /// break, as the streaming session counts it, and a sync request is asked again.
    pub fn lose(&mut self, sent: SentRequest) {
        let counters = &self.ctx.shared.counters;
        counters.response_timeouts.fetch_add(1, Ordering::Relaxed);
        counters.stream_breaks.fetch_add(1, Ordering::Relaxed);
        counters.abandon();
        self.forget_sync_request(sent.0);
    }

    /// The request for `obs` with the images [`Link::next_observation`] collected for it.
    fn request(&mut self, obs: &Observation, id: u64) -> v1::PredictRequest {
        let overrides = self.ctx.extras_overrides.borrow().clone();
        let extras = self.ctx.extras.at(obs.t_obs, &overrides);
        let shapes = &self.spec.extras;
        abp_proto::domain::Observation {
            request_id: id,
            state: obs.state.iter().map(|&v| v as f32).collect(),
            images: std::mem::take(&mut self.images),
            extras: extras
                .into_iter()
                .map(|(name, data)| {
                    let shape = shapes
                        .iter()
                        .find(|e| e.name == name)
                        .map_or_else(|| vec![data.len()], |e| e.shape.clone());
                    abp_proto::domain::Tensor { name, shape, data }
                })
                .collect(),
            seed: self.config.noise.seed_for(self.config.seed, id),
            steps: self.config.steps,
        }
        .into()
    }

    /// Turns a response into a plan. Refusals and stale chunks are counted and dropped; a response that
    /// breaks the protocol ends the session.
    fn handle_response(
        &mut self,
        response: v1::PredictResponse,
        sent: InFlight,
    ) -> Result<Served, ProtocolViolation> {
        let shared = Arc::clone(&self.ctx.shared);
        let counters = &shared.counters;
        let arrival = self.ctx.clock.now();
        counters.responses.fetch_add(1, Ordering::Relaxed);
        counters.in_flight_since_us.store(0, Ordering::Relaxed);
        let round_trip = arrival.saturating_sub(sent.t_sent);
        let round_trip_us = round_trip.as_micros() as u64;
        self.pacer
            .on_response(arrival, response.advised_interval_ms, round_trip);
        counters
            .advised_interval_ms
            .store(response.advised_interval_ms, Ordering::Relaxed);
        shared.round_trip_seconds.observe(round_trip.as_secs_f64());
        if let Ok(mut h) = shared.round_trip_us.lock() {
            // Saturates at the histogram's bound instead of failing.
            h.saturating_record(round_trip_us.clamp(1, RTT_HISTOGRAM_MAX_US));
        }
        if let Some(timings) = &response.timings
            && let Ok(mut h) = shared.batch_sizes.lock()
        {
            h.saturating_record(u64::from(timings.batch_size).clamp(1, BATCH_HISTOGRAM_MAX));
        }
        let refusal_code = match &response.result {
            Some(v1::predict_response::Result::Error(e)) => {
                counters.count_grpc_error(e.code);
                Some(e.code)
            }
            _ => None,
        };
        if response.request_id != sent.id {
            counters.invalid_responses.fetch_add(1, Ordering::Relaxed);
            return Err(ProtocolViolation(format!(
                "response id {} for request {}: stream out of order",
                response.request_id, sent.id
            )));
        }
        let chunk = match abp_proto::domain::Chunk::try_from(response) {
            Ok(chunk) => chunk,
            Err(e @ abp_proto::ApiError::Malformed { .. }) => {
                counters.invalid_responses.fetch_add(1, Ordering::Relaxed);
                return Err(ProtocolViolation(format!(
                    "response {} is malformed: {e}",
                    sent.id
                )));
            }
            Err(e) => {
                counters.error_responses.fetch_add(1, Ordering::Relaxed);
                let code = refusal_code
                    .and_then(|c| usize::try_from(c).ok())
                    .filter(|&c| c < GRPC_CODES)
                    .unwrap_or(tonic::Code::Unknown as usize);
                counters.refused_by_code[code].fetch_add(1, Ordering::Relaxed);
                tracing::warn!("server refused request {}: {e}", sent.id);
                self.note(NoteLevel::Warn, || {
                    format!("server refused request {}: {e}", sent.id)
                });
                return Ok(Served::Refused);
            }
        };
        let points = chunk.control_points;
        let (n, d) = (self.spec.num_control_points, self.spec.action_dim);
        if points.num_points != n || points.action_dim != d {
            counters.invalid_responses.fetch_add(1, Ordering::Relaxed);
            return Err(ProtocolViolation(format!(
                "response {} has {} x {} control points, expected {n} x {d}",
                sent.id, points.num_points, points.action_dim,
            )));
        }
        // Finite (checked above) is not enough: a point far outside the trained range would drive
        // the arm at full speed into its joint limits. Refused like a non-finite response.
        if let Some((i, &v)) = points.data.iter().enumerate().find(|&(i, &v)| {
            let (lo, hi) = self.action_bounds[i % d];
            !(lo <= f64::from(v) && f64::from(v) <= hi)
        }) {
            counters.invalid_responses.fetch_add(1, Ordering::Relaxed);
            counters
                .refused_out_of_range
                .fetch_add(1, Ordering::Relaxed);
            let (lo, hi) = self.action_bounds[i % d];
            return Err(ProtocolViolation(format!(
                "response {} control point {} (point {}, dimension {}) is outside the model's action range \
                 widened by {} ranges, [{lo:.6}, {hi:.6}] (--action-range-margin)",
                sent.id,
                v,
                i / d,
                i % d,
                self.config.action_range_margin
            )));
        }
        let predicted = DMatrix::from_row_iterator(n, d, points.data.iter().map(|&v| f64::from(v)));
        let placed = self.place_at(predicted, sent, arrival);
        if placed && round_trip_us <= shared.on_time_limit_us.load(Ordering::Relaxed) {
            counters.plans_on_time.fetch_add(1, Ordering::Relaxed);
        }
        if placed && let Ok(mut h) = shared.handoff_ns.lock() {
            let ns = self.ctx.clock.now().saturating_sub(arrival).as_nanos() as u64;
            h.saturating_record(ns.clamp(1, HANDOFF_HISTOGRAM_MAX_NS));
        }
        Ok(if placed {
            Served::Plan
        } else {
            Served::Dropped
        })
    }
}

/// What became of a well-formed response.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Served {
    /// A plan was published.
    Plan,
    /// The chunk was dropped (stale, or it could not be placed).
    Dropped,
    /// The server refused the request in-band.
    Refused,
}

/// A response broke the protocol (the cause, for the log); the session must be replaced.
#[derive(Debug)]
struct ProtocolViolation(String);

#[cfg(test)]
mod tests;
