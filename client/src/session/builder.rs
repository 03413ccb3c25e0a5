//! [`SessionBuilder`], the one way to build a session: the settings, the servers, the robot, the
//! cameras and the clock go in; a real-time [`Session`], a
//! [`VirtualSession`](crate::virtual_session::VirtualSession) the caller steps (its
//! `SessionBuilder::start_virtual` lives with it), or the
//! wired parts ([`Assembled`]) of a robot the caller ticks itself (the load tester's mock robots) come
//! out. The start-up sequence (validate, open the Rerun recording, fetch the spec with retry, check
//! the cameras, open the robot on the session's clock, wire the tick, the link and the recorder) is
//! written once here, whatever runs the parts afterwards.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use arc_swap::ArcSwapOption;
use tokio::sync::{oneshot, watch};
use tokio_util::sync::CancellationToken;

use super::{
    ClientError, MIN_HISTORY_CAPACITY, OpenedCamera, RECORD_RING_CAPACITY, STARTUP_RETRY, Session,
    SessionConfig, open_cameras, validate,
};
use crate::camera::record::FrameRecorder;
use crate::camera::{CameraHandle, CameraSource, Preprocessor, spawn_camera};
use crate::control::{
    Controller, ControllerConfig, ControllerLinks, LiveStats, LoopConfig, spawn_control_thread,
};
use crate::history::ExecutedHistory;
use crate::link::extras::Extras;
use crate::link::images::{ImageFeed, ImageTelemetry};
use crate::link::transport::ServerPool;
use crate::link::{
    Connection, Link, LinkConfig, LinkContext, LinkError, LinkShared, fetch_spec_from,
};
use crate::merge::ModelMergeDefaults;
use crate::motion::MotionStats;
use crate::observation::Observation;
use crate::recorder::{RecorderConfig, RecorderError, Recording, TickTelemetry, spawn_recorder};
use crate::spec::ModelSpec;
use crate::telemetry::{Opened, RunLayout, Telemetry};
use crate::trajectory::Plan;
use abp_robot::clock::{Clock, ManualClock, MonotonicClock};
use abp_robot::{Robot, RobotError};

/// Opens the session's robot on the session's clock, once the server has answered: a driver that
/// keeps time itself (the Piper's watchdog and feedback ages) then counts on the clock the control
/// loop ticks on.
pub type RobotOpener<'a> =
    Box<dyn FnOnce(Arc<dyn Clock>) -> Result<Box<dyn Robot>, RobotError> + Send + 'a>;

/// Starts one camera of the model (its name, its source, its preprocessor), stamping frames on the
/// session's clock: a capture thread, or a camera the caller steps.
pub(crate) type StartCamera<'f> = &'f mut (
            dyn FnMut(&str, Box<dyn CameraSource>, Preprocessor, &Arc<dyn Clock>) -> CameraStarted
                + Send
        );

/// A camera started by [`StartCamera`].
pub(crate) type CameraStarted = Result<CameraHandle, ClientError>;

/// The clock a session runs on.
enum SessionClock {
    /// A monotonic clock whose epoch is the session start (made once the server has answered).
    Monotonic,
    /// A clock the caller shares across sessions (the load tester's robots).
    Shared(Arc<dyn Clock>),
    /// A simulated clock the caller moves (virtual time).
    Manual(Arc<ManualClock>),
}

/// Builds a session. Every way a session is made (`abp-client run`, the simulator's evaluations in
/// real and virtual time, the load tester's mock robots, the tests) goes through this one path:
///
/// ```no_run
/// # async fn run(config: abp_client::SessionConfig, robot: Box<dyn abp_robot::Robot>)
/// # -> Result<(), abp_client::ClientError> {
/// let session = abp_client::SessionBuilder::new(config).robot(robot).start().await?;
/// let report = session.finish().await?;
/// # Ok(()) }
/// ```
///
/// Defaults: the plaintext server(s) of `config.server`, the cameras of `config.cameras` opened
/// before the server is contacted, a monotonic clock whose epoch is the session start, the spec
/// fetched from the servers (retried for `config.startup_timeout`), and the recorder thread running.
/// A robot is required.
pub struct SessionBuilder<'a> {
    config: SessionConfig,
    servers: Option<Arc<ServerPool>>,
    robot: Option<RobotOpener<'a>>,
    cameras: Option<Vec<OpenedCamera>>,
    clock: SessionClock,
    spec: Option<ModelSpec>,
    record: bool,
    on_time_limit: Option<Duration>,
}

impl std::fmt::Debug for SessionBuilder<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionBuilder")
            .field("server", &self.config.server)
            .field("robot", &self.robot.is_some())
            .field("cameras", &self.cameras)
            .field("spec", &self.spec.as_ref().map(|s| &s.name))
            .field("record", &self.record)
            .finish_non_exhaustive()
    }
}

impl<'a> SessionBuilder<'a> {
    /// A builder for a session with `config`, with every part at its default.
    pub fn new(config: SessionConfig) -> Self {
        Self {
            config,
            servers: None,
            robot: None,
            cameras: None,
            clock: SessionClock::Monotonic,
            spec: None,
            record: true,
            on_time_limit: None,
        }
    }

    /// The servers to talk to (TLS, bearer token, several replicas); `config.server` is then only
    /// the name the report gives. Default: plaintext to `config.server`.
    #[must_use]
    pub fn servers(mut self, servers: Arc<ServerPool>) -> Self {
        self.servers = Some(servers);
        self
    }

    /// A robot that is already open (a simulated arm that keeps no time of its own).
    #[must_use]
    pub fn robot(self, robot: Box<dyn Robot>) -> Self {
        self.open_robot(move |_clock| Ok(robot))
    }

    /// The robot, opened by `open` on the session's clock once the server has answered (see
    /// [`RobotOpener`]); its error fails the start as [`ClientError::Robot`].
    #[must_use]
    pub fn open_robot(
        mut self,
        open: impl FnOnce(Arc<dyn Clock>) -> Result<Box<dyn Robot>, RobotError> + Send + 'a,
    ) -> Self {
        self.robot = Some(Box::new(open));
        self
    }

    /// Camera sources already open, one per camera of the model (`config.cameras` is then only read
    /// for each camera's encoding): the way in for sources this crate does not open itself, such as
    /// the simulator's renderer. Default: `config.cameras`, opened before the server is contacted.
    #[must_use]
    pub fn cameras(mut self, cameras: Vec<OpenedCamera>) -> Self {
        self.cameras = Some(cameras);
        self
    }

    /// A clock the caller shares (the load tester's robots tick on one clock). Default: a monotonic
    /// clock whose epoch is the session start.
    #[must_use]
    pub fn clock(mut self, clock: Arc<dyn Clock>) -> Self {
        self.clock = SessionClock::Shared(clock);
        self
    }

    /// A simulated clock the caller moves, for [`SessionBuilder::start_virtual`] (which otherwise
    /// makes one at 0).
    #[must_use]
    pub fn manual_clock(mut self, clock: Arc<ManualClock>) -> Self {
        self.clock = SessionClock::Manual(clock);
        self
    }

    /// The served model's spec, already fetched (and checked) by the caller: the load tester fetches
    /// it once for all its robots. The link then connects when it first runs.
    #[must_use]
    pub fn spec(mut self, spec: ModelSpec) -> Self {
        self.spec = Some(spec);
        self
    }

    /// Whether the tick records go to a recorder thread (default: yes). Only the parts
    /// [`SessionBuilder::assemble`] hands out can go without one (the load tester's many mock robots
    /// need no per-tick figures); [`SessionBuilder::start`] and [`SessionBuilder::start_virtual`]
    /// always record, since their report is built from it.
    #[must_use]
    pub fn record(mut self, record: bool) -> Self {
        self.record = record;
        self
    }

    /// The round trip a chunk must not exceed to count in `plans_on_time` (default: no limit; see
    /// [`LinkShared::with_on_time_limit`]).
    #[must_use]
    pub fn on_time_limit(mut self, limit: Duration) -> Self {
        self.on_time_limit = Some(limit);
        self
    }

    /// Starts a real-time session: the control loop on its own thread, the link as a task, each
    /// camera on its capture thread. Must be called inside a tokio runtime.
    ///
    /// # Errors
    /// [`ClientError::Config`] for bad settings or no robot; [`ClientError::Camera`] if a camera of
    /// `config.cameras` cannot be opened; [`ClientError::Link`] if the server stays unreachable for
    /// `startup_timeout`; [`ClientError::Spec`] if the model does not fit (or the cameras are not the
    /// model's); [`ClientError::Robot`] if the robot cannot be opened; thread errors.
    pub async fn start(mut self) -> Result<Session, ClientError> {
        self.record = true;
        let parts = self.assemble().await?;
        Session::run(parts)
    }

    /// The simulated clock of a virtual session: the one of [`SessionBuilder::manual_clock`] or a
    /// new one at 0 (which the session then runs on).
    ///
    /// # Errors
    /// [`ClientError::Config`] for a clock of [`SessionBuilder::clock`], which the caller cannot step.
    pub(crate) fn virtual_clock(&mut self) -> Result<Arc<ManualClock>, ClientError> {
        let clock = match &self.clock {
            SessionClock::Manual(clock) => Arc::clone(clock),
            SessionClock::Monotonic => Arc::new(ManualClock::new(Duration::ZERO)),
            SessionClock::Shared(_) => {
                return Err(ClientError::Config(
                    "a virtual session needs a manual clock, not a shared one".to_owned(),
                ));
            }
        };
        self.clock = SessionClock::Manual(Arc::clone(&clock));
        Ok(clock)
    }

    /// Runs the start-up sequence and returns the parts wired but not running (the recorder thread,
    /// if any, excepted), each camera on its capture thread: the caller ticks
    /// [`Assembled::controller`] and runs [`Assembled::link`] itself, as the load tester does for its
    /// mock robots. The robot is not started.
    ///
    /// # Errors
    /// As [`SessionBuilder::start`].
    pub async fn assemble(self) -> Result<Assembled, ClientError> {
        self.prepare(&mut |name, source, pre, clock| {
            spawn_camera(name, source, pre, Arc::clone(clock)).map_err(|source| {
                ClientError::Spawn {
                    what: format!("camera {name}"),
                    source,
                }
            })
        })
        .await
    }

    /// The start-up sequence, written once: validate, open the cameras and the Rerun recording, fetch
    /// and check the spec, open the robot on the session's clock and wire the parts, starting each
    /// camera with `start_camera` (a capture thread, or a camera the caller steps).
    pub(crate) async fn prepare(
        self,
        start_camera: StartCamera<'_>,
    ) -> Result<Assembled, ClientError> {
        let servers = match self.servers {
            Some(servers) => servers,
            None => Arc::new(ServerPool::plaintext(&self.config.server)?),
        };
        validate(&self.config)?;
        let Some(open_robot) = self.robot else {
            return Err(ClientError::Config(
                "the session has no robot (SessionBuilder::robot or open_robot)".to_owned(),
            ));
        };
        let cameras = match self.cameras {
            Some(cameras) => cameras,
            None => open_cameras(&self.config.cameras)?,
        };
        let rerun = crate::telemetry::open_async(&self.config.rerun).await?;
        let (spec, connection) = match self.spec {
            Some(spec) => (spec, None),
            None => {
                let (spec, connection) =
                    fetch_spec_with_retry(&servers, self.config.startup_timeout).await?;
                (spec, Some(connection))
            }
        };
        spec.check_cameras(cameras.iter().map(|c| c.name.as_str()))?;
        // The epoch of a session's own clock is its start: the server has answered.
        let clock: Arc<dyn Clock> = match self.clock {
            SessionClock::Monotonic => Arc::new(MonotonicClock::new()),
            SessionClock::Shared(clock) => clock,
            SessionClock::Manual(clock) => clock,
        };
        let robot = open_robot(Arc::clone(&clock))?;
        wire(
            Wiring {
                config: self.config,
                spec,
                robot,
                cameras,
                clock,
                servers,
                connection,
                rerun,
                record: self.record,
                on_time_limit: self.on_time_limit,
            },
            start_camera,
        )
    }
}

/// What a session runs, wired together but not started: the tick, the policy link, the recorder and
/// the counters they share. [`Session`] runs the tick on its control thread and the link as a task;
/// [`VirtualSession`](crate::virtual_session::VirtualSession) steps both itself on a simulated clock; the load tester ticks the controller
/// of each mock robot from a tokio task ([`SessionBuilder::assemble`]).
pub struct Assembled {
    /// The settings the session was built with.
    pub config: SessionConfig,
    /// The served model's spec.
    pub spec: ModelSpec,
    /// The session's clock.
    pub clock: Arc<dyn Clock>,
    /// The connection the spec came from, for [`Link::run`] (`None` when the spec was handed in).
    pub connection: Option<Connection>,
    /// The tick, with the robot (not started).
    pub controller: Controller,
    /// The policy link (not running).
    pub link: Link,
    /// The newest plan the link published (`None` until the first), as the tick reads it.
    pub plans: Arc<ArcSwapOption<Plan>>,
    /// The tick's counters.
    pub live: Arc<LiveStats>,
    /// The link's counters and histograms.
    pub link_shared: Arc<LinkShared>,
    /// The run-time overrides of the extras (`set_extra`).
    pub overrides: watch::Sender<Extras>,
    /// The robot's profile.
    pub profile: abp_robot::RobotProfile,
    /// The cameras' figures.
    pub images: Arc<ImageTelemetry>,
    /// The tick figures the recorder keeps.
    pub ticks: Arc<TickTelemetry>,
    pub(crate) recorder: Option<RecorderRun>,
    pub(crate) telemetry: Option<Telemetry>,
}

impl std::fmt::Debug for Assembled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Assembled")
            .field("model", &self.spec.name)
            .field("server", &self.config.server)
            .field("recorder", &self.recorder.is_some())
            .finish_non_exhaustive()
    }
}

/// The recorder thread, which returns what it wrote.
type RecorderThread = std::thread::JoinHandle<Result<Recording, RecorderError>>;

/// The running recorder thread and its stop flag; dropped, it asks the thread to stop.
pub(crate) struct RecorderRun {
    stop: Arc<AtomicBool>,
    thread: Option<RecorderThread>,
}

impl RecorderRun {
    /// Asks the recorder to stop and returns what it wrote.
    ///
    /// # Errors
    /// [`ClientError::Recorder`] if the CSV could not be written; [`ClientError::Thread`] if the
    /// thread died or was already joined.
    pub(crate) fn finish(&mut self) -> Result<Recording, ClientError> {
        self.stop.store(true, Ordering::Release);
        match self.thread.take() {
            Some(handle) => Ok(handle
                .join()
                .map_err(|_| ClientError::Thread("the recorder thread panicked".to_owned()))??),
            None => Err(ClientError::Thread("recorder already joined".to_owned())),
        }
    }

    /// Asks the recorder to stop (it ends once it has drained what the tick wrote).
    pub(crate) fn stop(&self) {
        self.stop.store(true, Ordering::Release);
    }
}

impl Drop for RecorderRun {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The parts of one session, each from its own start-up step.
struct Wiring {
    config: SessionConfig,
    spec: ModelSpec,
    robot: Box<dyn Robot>,
    cameras: Vec<OpenedCamera>,
    clock: Arc<dyn Clock>,
    servers: Arc<ServerPool>,
    connection: Option<Connection>,
    rerun: Option<Opened>,
    record: bool,
    on_time_limit: Option<Duration>,
}

/// Checks that the spec fits the robot and every extras state of the schedule, starts the model's
/// cameras with `start_camera` and wires the tick, the link and the recorder (the recorder thread is
/// started; nothing else runs yet).
fn wire(parts: Wiring, start_camera: StartCamera<'_>) -> Result<Assembled, ClientError> {
    let Wiring {
        config,
        spec,
        robot,
        cameras,
        clock,
        ..
    } = parts;
    let Wiring {
        servers,
        connection,
        rerun,
        record,
        on_time_limit,
        ..
    } = parts;
    let profile = robot.profile().clone();
    for state in config.extras.all_states() {
        spec.check_fits(&profile, &state)?;
    }
    // Bounds that depend on the model (CCR's n_free against its control points), before anything
    // starts: outside them every refit would fall back to the raw chunk.
    config
        .merge
        .check_model(&ModelMergeDefaults {
            basis: spec.basis()?,
            refit_dims: spec.refit_dims.clone(),
            ccr: spec.ccr,
        })
        .map_err(ClientError::Config)?;
    let image_feed = camera_feed(&config, &spec, cameras, &clock, start_camera)?;
    let images = image_feed.telemetry();
    let execute_horizon = config
        .execute_horizon
        .unwrap_or(spec.horizon_steps / 2)
        .max(1);
    if execute_horizon > spec.horizon_steps {
        return Err(ClientError::Config(format!(
            "execute_horizon {execute_horizon} exceeds the model's horizon of {} steps",
            spec.horizon_steps
        )));
    }
    if (spec.control_rate_hz - config.rate_hz).abs() > 1e-9 {
        tracing::warn!(
            "loop rate {} Hz differs from the model's {} Hz: chunks are sampled at fractional u",
            config.rate_hz,
            spec.control_rate_hz
        );
    }
    let period_s = 1.0 / config.rate_hz;
    let dof = profile.dof();
    let chunk_span_s = spec.chunk_len() as f64 * spec.step_s();
    let history_capacity =
        MIN_HISTORY_CAPACITY.max((4.0 * chunk_span_s / period_s).ceil() as usize);
    let plans = Arc::new(ArcSwapOption::empty());
    let history = Arc::new(ExecutedHistory::new(history_capacity, dof));
    let (obs_tx, obs_rx) = watch::channel(Observation::empty(spec.state_history, spec.state_dim));
    let (overrides, overrides_rx) = watch::channel(Extras::new());
    let live = Arc::new(LiveStats::default());
    let link_shared = Arc::new(match on_time_limit {
        Some(limit) => LinkShared::with_on_time_limit(limit),
        None => LinkShared::new(),
    });
    let telemetry = rerun
        .map(|opened| {
            opened.start(RunLayout {
                joint_names: profile.joint_names.clone(),
                spec: spec.clone(),
                period_s,
            })
        })
        .transpose()?;
    let (producer, consumer) = if record {
        let (producer, consumer) = rtrb::RingBuffer::new(RECORD_RING_CAPACITY);
        (Some(producer), Some(consumer))
    } else {
        (None, None)
    };

    let controller = Controller::new(
        robot,
        ControllerConfig {
            period_s,
            mode: config.mode,
            state_history: spec.state_history,
            history_steps: spec.history_steps as f64,
            execute_horizon,
            anchor: config.merge.ccr_anchor(),
        },
        ControllerLinks {
            plans: Arc::clone(&plans),
            history: Arc::clone(&history),
            observations: obs_tx,
            records: producer,
            live: Arc::clone(&live),
        },
    )?;
    let ticks = Arc::new(TickTelemetry::default());
    let recorder = consumer
        .map(|consumer| {
            let stop = Arc::new(AtomicBool::new(false));
            spawn_recorder(
                consumer,
                RecorderConfig {
                    csv: config.record_csv.clone(),
                    names: profile.joint_names.clone(),
                    period_s,
                    telemetry: telemetry.as_ref().map(Telemetry::sender),
                    metrics: Arc::clone(&ticks),
                    motion: MotionStats::new(&profile, &spec.refit_dims, config.rate_hz),
                },
                Arc::clone(&stop),
            )
            .map(|thread| RecorderRun {
                stop,
                thread: Some(thread),
            })
            .map_err(|source| ClientError::Spawn {
                what: "recorder".to_owned(),
                source,
            })
        })
        .transpose()?;

    let mut link = Link::new(
        LinkConfig {
            server: config.server.clone(),
            mode: config.mode,
            merge: config.merge.clone(),
            period_s,
            seed: config.seed,
            noise: config.noise,
            steps: config.steps,
            backoff_initial: config.backoff_initial,
            backoff_max: config.backoff_max,
            action_range_margin: config.action_range_margin,
            server_pacing: config.server_pacing,
        },
        spec.clone(),
        LinkContext {
            plans: Arc::clone(&plans),
            history,
            observations: obs_rx,
            extras: config.extras.clone(),
            extras_overrides: overrides_rx,
            images: image_feed,
            clock: Arc::clone(&clock),
            shared: Arc::clone(&link_shared),
            servers,
        },
    )?;
    if let Some(t) = &telemetry {
        link.set_telemetry(t.sender());
    }
    Ok(Assembled {
        config,
        spec,
        clock,
        connection,
        controller,
        link,
        plans,
        live,
        link_shared,
        overrides,
        profile,
        images,
        ticks,
        recorder,
        telemetry,
    })
}

/// The image feed of the model's cameras, each preprocessed to its size and started by `start`
/// (a capture thread, or a camera the caller steps), with the frame recording when asked.
fn camera_feed(
    config: &SessionConfig,
    spec: &ModelSpec,
    mut opened: Vec<OpenedCamera>,
    clock: &Arc<dyn Clock>,
    start: StartCamera<'_>,
) -> Result<ImageFeed, ClientError> {
    let mut handles = Vec::with_capacity(spec.cameras.len());
    for camera in &spec.cameras {
        let failed = |cause| ClientError::Camera {
            name: camera.name.clone(),
            cause,
        };
        let Some(k) = opened.iter().position(|c| c.name == camera.name) else {
            return Err(ClientError::Config(format!(
                "camera `{}` has no source",
                camera.name
            )));
        };
        let source = opened.swap_remove(k).source;
        let encoding = config
            .cameras
            .iter()
            .find(|c| c.name == camera.name)
            .and_then(|c| c.encoding)
            .unwrap_or(config.image_encoding);
        let pre = Preprocessor::new(camera.width, camera.height, encoding).map_err(failed)?;
        tracing::info!(
            "camera `{}`: {} -> {}x{} {:?}",
            camera.name,
            source.describe(),
            camera.width,
            camera.height,
            encoding
        );
        handles.push(start(&camera.name, source, pre, clock)?);
    }
    let recorder = match &config.record_frames {
        Some(dir) => {
            let names: Vec<String> = spec.cameras.iter().map(|c| c.name.clone()).collect();
            if names.is_empty() {
                tracing::warn!(
                    "record_frames {}: model {} has no cameras, nothing to record",
                    dir.display(),
                    spec.name
                );
            }
            Some(
                FrameRecorder::create(dir, &names).map_err(|cause| ClientError::Camera {
                    name: "record_frames".to_owned(),
                    cause,
                })?,
            )
        }
        None => None,
    };
    Ok(ImageFeed::new(handles, config.max_image_age, recorder))
}

/// Fetches the spec from any replica of `servers`, retrying until `timeout`.
///
/// # Errors
/// [`ClientError::Link`] if no replica answers in time or the spec is malformed.
pub async fn fetch_spec_with_retry(
    servers: &ServerPool,
    timeout: Duration,
) -> Result<(ModelSpec, Connection), ClientError> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        match fetch_spec_from(servers, None, None).await {
            Ok(found) => return Ok(found),
            Err(LinkError::Unreachable { .. } | LinkError::Connect { .. })
                if tokio::time::Instant::now() < deadline =>
            {
                tokio::time::sleep(STARTUP_RETRY).await;
            }
            Err(e) => return Err(e.into()),
        }
    }
}

impl Session {
    /// Runs assembled parts in real time: the link as a task on the current tokio runtime, the tick
    /// on its control thread.
    fn run(parts: Assembled) -> Result<Self, ClientError> {
        let (config, spec, clock, live) = (parts.config, parts.spec, parts.clock, parts.live);
        let link_shutdown = CancellationToken::new();
        let link_task = tokio::spawn(parts.link.run(parts.connection, link_shutdown.clone()));

        let stop_loop = Arc::new(AtomicBool::new(false));
        let (done_tx, done_rx) = oneshot::channel();
        let control_thread = spawn_control_thread(
            parts.controller,
            Arc::clone(&clock),
            LoopConfig {
                rate_hz: config.rate_hz,
                duration: config.duration,
                realtime_priority: config.realtime_priority,
            },
            Arc::clone(&stop_loop),
            Arc::clone(&live),
            done_tx,
        )
        .map_err(|source| ClientError::Spawn {
            what: "control".to_owned(),
            source,
        })?;
        tracing::info!(
            "running {} {} against {} {} at {} Hz ({} refit dims, model CCR n_free {}, w {}; merge {:?})",
            config.mode.as_str(),
            config.merge.mode().as_str(),
            spec.name,
            spec.version,
            config.rate_hz,
            spec.refit_dims.len(),
            spec.ccr.n_free,
            spec.ccr.last_point_weight,
            config.merge,
        );
        Ok(Self {
            config,
            spec,
            profile: parts.profile,
            clock,
            live,
            link_shared: parts.link_shared,
            images: parts.images,
            ticks: parts.ticks,
            metrics: None,
            overrides: parts.overrides,
            stop_loop,
            link_shutdown,
            loop_done: Some(done_rx),
            control_thread: Some(control_thread),
            recorder: parts.recorder,
            link_task: Some(link_task),
            telemetry: parts.telemetry,
        })
    }
}
