//! `abp-client loadtest`: many mock robots in one process, each a full policy link (the production
//! link, merge and tick code with a [`mock::MockArm`]), streaming as a real robot does (one request in
//! flight, always the newest observation), to measure what a server (or a set of replicas) sustains.
//!
//! - [`mock`]: one mock robot (tick task + link task on the tokio runtime);
//! - [`frames`]: the camera frames the robots send (generated or a replay directory), encoded once;
//! - [`rule`]: when a run holds (99 % of the demanded requests served within the budget, no robot
//!   starved longer than one chunk) and which limit it reached (queue, CPU, budget, latency);
//! - [`pacing`]: whether the robots honour the server's advised interval, and a paced robot's demand;
//! - [`scrape`]: the server's CPU time from its `/metrics`, bounded in time and size;
//! - [`report`]: the figures, as JSON and as a table;
//! - [`snapshot`]: the run as a time series (cumulative counters, each window's round trips), for soaks;
//! - [`args`]: the command-line flags and the command itself (progress display, capacity search);
//! - this module: one run ([`run_load`]) and the capacity search ([`find_capacity`]).
//!
//! A run is the ramp, a warm-up, then the measured window of `duration`: the rule and the CPU figures
//! look at the window only (the whole-run totals are reported beside them).
//!
//! The robots run on a multi-thread tokio runtime and tick on tokio intervals: they are not real-time
//! arms (a late tick is late, an overrun one skipped), which costs nothing when the runtime keeps up and
//! shows as starved ticks when it does not.

pub mod args;
pub mod frames;
pub mod mock;
pub mod pacing;
pub mod report;
pub mod rule;
pub mod scrape;
pub mod snapshot;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use hdrhistogram::Histogram;
use tokio_util::sync::CancellationToken;

use abp_client::ClientError;
use abp_client::link::extras::Extras;
use abp_client::link::transport::ServerPool;
use abp_client::link::{BATCH_HISTOGRAM_MAX, GRPC_CODES, RTT_HISTOGRAM_MAX_US};
use abp_client::merge::MergeMode;
use abp_client::session::fetch_spec_with_retry;
use abp_client::spec::ModelSpec;
use abp_robot::clock::{Clock, MonotonicClock};
use frames::{FrameEncoding, FrameLibrary, FramesArg};
use mock::{MockRobot, RobotSettings};
use report::{CapacityReport, CapacityStep, LoadReport, Quantiles, RobotFigures};
use rule::{CpuUse, WindowCounts};
use scrape::{CpuSample, MetricsUrl, ScrapeError};

/// Most robots one load test runs.
pub const MAX_ROBOTS: usize = 4096;
/// Chunk steps kept as margin when the round-trip budget is derived from the spec: a chunk's last
/// usable point is step `H - 1` after its observation.
pub const EXECUTE_MARGIN_STEPS: usize = 1;
/// Default goal of the oracle's `goal` extra (joints then gripper), when the model takes one.
pub const DEFAULT_GOAL: [f32; 7] = [0.4, 0.8, -0.6, 0.3, 0.2, -0.3, 0.5];
/// Longest `--find-capacity` search, steps.
pub const MAX_CAPACITY_STEPS: usize = 16;
/// Default time between the ramp's end and the measured window: sessions up, first chunks in.
pub const DEFAULT_WARMUP: Duration = Duration::from_secs(1);

/// Settings of one load test run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadConfig {
    /// Robots to run.
    pub robots: usize,
    /// Length of the measured window (after the ramp and the warm-up).
    pub duration: Duration,
    /// Tick rate per robot, Hz.
    pub rate_hz: f64,
    /// The robots start evenly over this long (zero: all within one tick period).
    pub ramp: Duration,
    /// Merge mode of every robot.
    pub merge: MergeMode,
    /// Server-advised pacing: honoured or ignored, and the chunk rate each robot demands.
    pub pacing: pacing::PacingSettings,
    /// Extras given (missing ones of the model are filled in, see [`extras_for`]).
    pub extras: Extras,
    /// Round-trip budget (`None`: derived from the spec, [`default_budget`]).
    pub budget: Option<Duration>,
    /// How long to wait for the servers at start-up.
    pub startup_timeout: Duration,
    /// Between the ramp's end and the measured window (at least one tick period is used).
    pub warmup: Duration,
    /// The server's `/metrics`, for its CPU use (`None`: CPU reported as unknown).
    pub metrics: Option<MetricsUrl>,
    /// Where the camera frames come from (a model without cameras sends none).
    pub frames: FramesArg,
    /// How the frames go on the wire.
    pub frame_encoding: FrameEncoding,
}

/// How long [`LoadConfig::new`] waits for the servers at start-up.
pub const DEFAULT_STARTUP_TIMEOUT: Duration = Duration::from_secs(10);

impl LoadConfig {
    /// `robots` robots measured for `duration`, every other setting the command line's default: 30 Hz
    /// ticks, all started at once, CCR, the server's advice honoured with a demand of one chunk a tick,
    /// the model's missing extras filled in, the spec's round-trip budget, [`DEFAULT_WARMUP`],
    /// [`DEFAULT_STARTUP_TIMEOUT`], no server metrics, generated JPEG frames for a camera model. Tests
    /// and embeddings set what they measure on top (`LoadConfig { ramp, ..LoadConfig::new(8, d) }`).
    pub fn new(robots: usize, duration: Duration) -> Self {
        Self {
            robots,
            duration,
            rate_hz: abp_client::config::DEFAULT_RATE_HZ,
            ramp: Duration::ZERO,
            merge: MergeMode::Ccr,
            pacing: pacing::PacingSettings::default(),
            extras: Extras::default(),
            budget: None,
            startup_timeout: DEFAULT_STARTUP_TIMEOUT,
            warmup: DEFAULT_WARMUP,
            metrics: None,
            frames: FramesArg::default(),
            frame_encoding: FrameEncoding::default(),
        }
    }
}

/// The default round-trip budget: the round trip the trajectory horizon allows before the arm starves,
/// `(H - EXECUTE_MARGIN_STEPS) / rate / 2`.
///
/// Why half: with one request in flight, the next observation is taken when a chunk arrives, so the
/// chunk observed at `t0` is in use until the answer to the observation taken at `t0 + rtt` arrives at
/// `t0 + 2 rtt`; it runs out at `t0 + (H - 1) / rate`. (`(H - 1) / rate` alone is when a single chunk
/// goes stale: measured with the DiT package, robots at a 500 ms median round trip, under that but over
/// half of it, starved.)
pub fn default_budget(spec: &ModelSpec) -> Duration {
    let steps = spec
        .horizon_steps
        .saturating_sub(EXECUTE_MARGIN_STEPS)
        .max(1);
    Duration::from_secs_f64(steps as f64 * spec.step_s() / 2.0)
}

/// The extras each robot sends: those given, the model's `goal` set to [`DEFAULT_GOAL`] when it takes
/// one of that size and none was given, any other missing extra zeros of its shape (a load test
/// measures serving, not the task).
pub fn extras_for(spec: &ModelSpec, given: &Extras) -> Extras {
    let mut extras = given.clone();
    for e in &spec.extras {
        if extras.contains_key(&e.name) {
            continue;
        }
        let len: usize = e.shape.iter().product();
        let values = if e.name == abp_client::config::GOAL_EXTRA && len == DEFAULT_GOAL.len() {
            DEFAULT_GOAL.to_vec()
        } else {
            vec![0.0; len]
        };
        extras.insert(e.name.clone(), values);
    }
    extras
}

/// Called about every `PROGRESS_INTERVAL` while a run goes, with a live view.
pub type Progress<'a> = &'a mut (dyn FnMut(&LiveView) + Send);

/// Called every snapshot period with a [`snapshot::Snapshot`] of the robots.
pub type SnapshotSink<'a> = &'a mut (dyn FnMut(&snapshot::Snapshot) + Send);

/// How often the progress callback runs.
pub const PROGRESS_INTERVAL: Duration = Duration::from_millis(500);

/// A live view of a run, for the progress display.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveView {
    /// Seconds since the start.
    pub elapsed_s: f64,
    /// Planned run length including the ramp, s.
    pub total_s: f64,
    /// Robots started.
    pub robots_started: usize,
    /// Robots with a session up.
    pub connected: usize,
    /// Requests so far.
    pub requests: u64,
    /// Round trip p99 so far, ms.
    pub round_trip_p99_ms: f64,
    /// Errors so far.
    pub errors: u64,
    /// Failovers so far.
    pub failovers: u64,
    /// Starved ticks so far.
    pub starved_ticks: u64,
    /// Whether the measured window has begun.
    pub measuring: bool,
}

/// Fetches the spec from any replica and checks it fits the mock robot and the extras.
///
/// # Errors
/// [`ClientError`] if no replica answers in time or the model does not fit.
pub async fn connect(
    servers: &ServerPool,
    config: &LoadConfig,
) -> Result<(ModelSpec, Extras), ClientError> {
    let (spec, _conn) = fetch_spec_with_retry(servers, config.startup_timeout).await?;
    let extras = extras_for(&spec, &config.extras);
    spec.check_fits(&abp_piper::profile(), &extras)?;
    Ok((spec, extras))
}

/// The frames of `spec`'s cameras from `config.frames` (a replay directory is read and resized here).
///
/// # Errors
/// [`ClientError::Config`] with the one-line reason ([`frames::FramesError`]).
pub fn frame_library(spec: &ModelSpec, config: &LoadConfig) -> Result<FrameLibrary, ClientError> {
    let cameras: Vec<(String, u32, u32)> = spec
        .cameras
        .iter()
        .map(|c| (c.name.clone(), c.width, c.height))
        .collect();
    if cameras.is_empty()
        && let FramesArg::Replay(dir) = &config.frames
    {
        tracing::warn!(
            "--frames {}: model {} takes no camera, the robots send no images",
            dir.display(),
            spec.name
        );
    }
    FrameLibrary::prepare(&config.frames, config.frame_encoding, &cameras)
        .map_err(|e| ClientError::Config(e.to_string()))
}

/// Runs `config.robots` mock robots against `servers` (must be called inside a multi-thread tokio
/// runtime), calling `progress` about every [`PROGRESS_INTERVAL`]; `during` runs beside the robots
/// (e.g. a test killing a replica) and the run lasts until the later of it and the duration.
///
/// # Errors
/// [`ClientError`] if the spec cannot be fetched or does not fit, or a setting is invalid.
pub async fn run_load<F>(
    servers: Arc<ServerPool>,
    config: &LoadConfig,
    progress: Progress<'_>,
    during: F,
) -> Result<LoadReport, ClientError>
where
    F: std::future::Future<Output = ()>,
{
    run_load_with_snapshots(servers, config, progress, during, None).await
}

/// [`run_load`], handing `snapshots`' sink a [`snapshot::Snapshot`] every period (the first one period
/// after the start, and one at the end of the run).
///
/// # Errors
/// As [`run_load`].
pub async fn run_load_with_snapshots<F>(
    servers: Arc<ServerPool>,
    config: &LoadConfig,
    progress: Progress<'_>,
    during: F,
    mut snapshots: Option<(Duration, SnapshotSink<'_>)>,
) -> Result<LoadReport, ClientError>
where
    F: std::future::Future<Output = ()>,
{
    validate(config)?;
    let (spec, extras) = connect(&servers, config).await?;
    let library = Arc::new(frame_library(&spec, config)?);
    let budget = config.budget.unwrap_or_else(|| default_budget(&spec));
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let settings = RobotSettings {
        spec: spec.clone(),
        servers: Arc::clone(&servers),
        extras,
        rate_hz: config.rate_hz,
        budget,
        merge: config.merge,
        server_pacing: !config.pacing.ignore_advice,
        backoff_initial: abp_client::link::BACKOFF_INITIAL,
        backoff_max: abp_client::link::BACKOFF_MAX,
        clock: Arc::clone(&clock),
        frames: Arc::clone(&library),
    };
    let shutdown = CancellationToken::new();
    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let mut robots = Vec::with_capacity(config.robots);
    for index in 0..config.robots {
        // Spread over the ramp, and within a tick period so that robots do not tick in lockstep.
        let ramp_at = config.ramp.mul_f64(index as f64 / config.robots as f64);
        let phase = period.mul_f64(index as f64 / config.robots as f64);
        robots.push(MockRobot::spawn(index, ramp_at + phase, &settings, &shutdown).await?);
    }
    // Every robot has started (the last one within a tick period of the ramp's end) before the window.
    let window_at = config.ramp + config.warmup.max(period);
    let total = window_at + config.duration;
    let started = clock.now();
    let run = async {
        let mut ticker = tokio::time::interval(PROGRESS_INTERVAL);
        let mut measuring = false;
        let show = |progress: &mut (dyn FnMut(&LiveView) + Send), measuring: bool| {
            let mut view = live_view(&robots, clock.now() - started, total);
            view.measuring = measuring;
            progress(&view);
        };
        let mut snapshotter = snapshot::Snapshotter::new();
        let mut snap_ticker = snapshots.as_ref().map(|(every, _)| {
            let mut t = tokio::time::interval_at(tokio::time::Instant::now() + *every, *every);
            t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            t
        });
        let mut snap = |snapshotter: &mut snapshot::Snapshotter| {
            if let Some((_, sink)) = snapshots.as_mut() {
                let now = clock.now();
                let s = snapshotter.take(&robots, now, (now - started).as_secs_f64());
                sink(&s);
            }
        };
        let mut opened = None;
        for (until, phase_ends_window) in [(window_at, false), (total, true)] {
            let deadline = tokio::time::sleep(until.saturating_sub(clock.now() - started));
            tokio::pin!(deadline);
            loop {
                let next_snapshot = async {
                    match snap_ticker.as_mut() {
                        Some(t) => {
                            t.tick().await;
                        }
                        None => std::future::pending::<()>().await,
                    }
                };
                tokio::select! {
                    () = &mut deadline => break,
                    _ = ticker.tick() => show(&mut *progress, measuring),
                    () = next_snapshot => snap(&mut snapshotter),
                }
            }
            if phase_ends_window {
                break;
            }
            opened = Some(open_window(&robots, &*clock, config.metrics.as_ref()).await);
            measuring = true;
        }
        let closed = open_window(&robots, &*clock, config.metrics.as_ref()).await;
        snap(&mut snapshotter);
        (opened, closed)
    };
    let ((opened, closed), ()) = tokio::join!(run, during);
    let elapsed = clock.now() - started;
    shutdown.cancel();
    for robot in &mut robots {
        robot.join().await;
    }
    let window = opened.map(|o| (o, closed));
    let mut report = build_report(
        &robots,
        &servers,
        &spec,
        config,
        budget,
        elapsed,
        window.as_ref(),
    );
    add_image_figures(&mut report, &robots, &library);
    Ok(report)
}

/// The images of the run: what each request carried (count, bytes) and the observations held back.
fn add_image_figures(report: &mut LoadReport, robots: &[MockRobot], library: &FrameLibrary) {
    let (mut bytes, mut observations, mut stale) = (0u64, 0u64, 0u64);
    for r in robots {
        observations += r.images.observations.load(Ordering::Relaxed);
        stale += r.images.stale_image_ticks.load(Ordering::Relaxed);
        bytes += r
            .images
            .cameras
            .iter()
            .map(|c| c.bytes.load(Ordering::Relaxed))
            .sum::<u64>();
    }
    report.frames = library.describe();
    report.frame_encoding = match library.encoding() {
        FrameEncoding::Jpeg => "jpeg",
        FrameEncoding::Rgb8 => "rgb8",
    }
    .to_owned();
    report.images_per_request = library.images_per_request();
    report.image_bytes_per_request = if observations == 0 {
        0.0
    } else {
        bytes as f64 / observations as f64
    };
    report.stale_image_ticks = stale;
}

/// Counters of one robot at one edge of the measured window.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct RobotMark {
    on_time: u64,
    inferences: u64,
    refused: u64,
}

/// What is read at each edge of the measured window.
#[derive(Debug, Clone)]
struct WindowMark {
    /// Client time of the robots' counters.
    at: Duration,
    robots: Vec<RobotMark>,
    /// The load tester's own CPU seconds at `at`.
    own_cpu_s: Option<f64>,
    /// The host's `(busy, total)` CPU ticks at `at`.
    host_ticks: Option<(u64, u64)>,
    /// The server's CPU, and the client time halfway through the scrape.
    server: Result<(CpuSample, Duration), ScrapeError>,
    /// Whether a server CPU figure was asked for.
    scraped: bool,
}

/// Reads every robot's counters (and, at the window's start, resets its longest unserved run), then
/// the server's CPU.
async fn open_window(
    robots: &[MockRobot],
    clock: &dyn Clock,
    metrics: Option<&MetricsUrl>,
) -> WindowMark {
    let at = clock.now();
    let marks = robots
        .iter()
        .map(|r| {
            r.ticks
                .window_longest_unserved_run_ticks
                .store(0, Ordering::Relaxed);
            let c = &r.link.counters;
            RobotMark {
                on_time: c.plans_on_time.load(Ordering::Relaxed),
                inferences: c.inferences.load(Ordering::Relaxed),
                refused: c.grpc_errors[tonic::Code::ResourceExhausted as usize]
                    .load(Ordering::Relaxed),
            }
        })
        .collect();
    let own_cpu_s = scrape::own_cpu_seconds();
    let host_ticks = scrape::host_cpu_ticks();
    let server = match metrics {
        None => Err(ScrapeError::BadUrl {
            url: String::new(),
            reason: "no --metrics".to_owned(),
        }),
        Some(url) => {
            let before = clock.now();
            let sample = scrape::scrape_cpu(url).await;
            let mid = before + (clock.now() - before) / 2;
            sample.map(|s| (s, mid))
        }
    };
    WindowMark {
        at,
        robots: marks,
        own_cpu_s,
        host_ticks,
        server,
        scraped: metrics.is_some(),
    }
}

/// CPU use between two marks, or why it is unknown.
fn cpu_use(opened: &WindowMark, closed: &WindowMark, shared_host: bool) -> Result<CpuUse, String> {
    if !opened.scraped {
        return Err("no --metrics address".to_owned());
    }
    let ((first, t0), (last, t1)) = match (&opened.server, &closed.server) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => return Err(e.to_string()),
    };
    let wall_s = t1.saturating_sub(*t0).as_secs_f64();
    if wall_s <= 0.0 || last.cpu_seconds < first.cpu_seconds {
        return Err("the server's CPU counter went backwards (restarted?)".to_owned());
    }
    let own_wall_s = closed.at.saturating_sub(opened.at).as_secs_f64().max(1e-9);
    let loadtest_cores_busy = match (opened.own_cpu_s, closed.own_cpu_s) {
        (Some(a), Some(b)) => (b - a).max(0.0) / own_wall_s,
        _ => 0.0,
    };
    let host_busy_fraction = match (opened.host_ticks, closed.host_ticks) {
        (Some((b0, t0)), Some((b1, t1))) if t1 > t0 && b1 >= b0 => {
            Some((b1 - b0) as f64 / (t1 - t0) as f64)
        }
        _ => None,
    };
    Ok(CpuUse {
        host_busy_fraction,
        server_cores_busy: (last.cpu_seconds - first.cpu_seconds) / wall_s,
        server_cores: last.cores,
        loadtest_cores_busy,
        shared_host,
        host_cores: std::thread::available_parallelism().map_or(1, |n| n.get()) as f64,
    })
}

fn validate(config: &LoadConfig) -> Result<(), ClientError> {
    if config.robots == 0 || config.robots > MAX_ROBOTS {
        return Err(ClientError::Config(format!(
            "--robots must be 1..={MAX_ROBOTS}"
        )));
    }
    if !(config.rate_hz.is_finite() && config.rate_hz > 0.0 && config.rate_hz <= 1000.0) {
        return Err(ClientError::Config(
            "--rate must be in (0, 1000] Hz".to_owned(),
        ));
    }
    if config.duration.is_zero() {
        return Err(ClientError::Config("--duration must be > 0".to_owned()));
    }
    if config.duration.as_secs_f64() * config.rate_hz < 1.0 {
        return Err(ClientError::Config(
            "--duration must last at least one tick period".to_owned(),
        ));
    }
    if config.budget.is_some_and(|b| b.is_zero()) {
        return Err(ClientError::Config("--budget-ms must be > 0".to_owned()));
    }
    Ok(())
}

fn live_view(robots: &[MockRobot], elapsed: Duration, total: Duration) -> LiveView {
    let mut rtt = empty_histogram(RTT_HISTOGRAM_MAX_US);
    let mut view = LiveView {
        elapsed_s: elapsed.as_secs_f64(),
        total_s: total.as_secs_f64(),
        ..LiveView::default()
    };
    for r in robots {
        let c = &r.link.counters;
        if r.live.ticks.load(Ordering::Relaxed) > 0 {
            view.robots_started += 1;
        }
        view.connected += usize::from(c.connected.load(Ordering::Relaxed));
        view.requests += c.requests.load(Ordering::Relaxed);
        view.errors += c
            .grpc_errors
            .iter()
            .map(|e| e.load(Ordering::Relaxed))
            .sum::<u64>();
        view.failovers += c.failovers.load(Ordering::Relaxed);
        view.starved_ticks += r.live.starved_ticks.load(Ordering::Relaxed);
        if let Ok(h) = r.link.round_trip_us.lock() {
            let _ = rtt.add(&*h);
        }
    }
    view.round_trip_p99_ms = Quantiles::of(&rtt, 1e3).p99;
    view
}

pub(crate) fn empty_histogram(max: u64) -> Histogram<u64> {
    #[allow(clippy::expect_used)] // constant bounds (1 <= 2 <= max, 3 digits) that cannot fail
    Histogram::new_with_bounds(1, max, 3).expect("valid histogram bounds")
}

/// Name of gRPC status code `code` (`OK`, `UNAVAILABLE`, ...).
pub fn code_name(code: usize) -> String {
    let name = format!("{:?}", tonic::Code::from(code as i32));
    // CamelCase -> SCREAMING_SNAKE_CASE, as gRPC spells them.
    let mut out = String::new();
    for (i, c) in name.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

fn build_report(
    robots: &[MockRobot],
    servers: &ServerPool,
    spec: &ModelSpec,
    config: &LoadConfig,
    budget: Duration,
    elapsed: Duration,
    window: Option<&(WindowMark, WindowMark)>,
) -> LoadReport {
    let period_ms = 1e3 / config.rate_hz;
    let window_s = window.map_or(0.0, |(o, c)| c.at.saturating_sub(o.at).as_secs_f64());
    let demand_each = rule::demanded_per_robot(window_s, config.pacing.demand_hz(config.rate_hz));
    let mut counts = WindowCounts {
        max_starved_ticks: rule::chunk_ticks(spec.horizon_steps, spec.step_s(), config.rate_hz),
        ..WindowCounts::default()
    };
    let budget_ms = budget.as_secs_f64() * 1e3;
    // Chunks on time in the window, all robots, not capped at the demand (the paced robots' rate).
    let mut on_time_total = 0u64;
    let mut rtt = empty_histogram(RTT_HISTOGRAM_MAX_US);
    let mut batches = empty_histogram(BATCH_HISTOGRAM_MAX);
    let mut codes = [0u64; GRPC_CODES];
    let mut report = LoadReport {
        servers: servers.describe(),
        model: format!("{} {}", spec.name, spec.version),
        robots: robots.len(),
        duration_s: elapsed.as_secs_f64(),
        rate_hz: config.rate_hz,
        budget_ms,
        ..LoadReport::default()
    };
    for (index, r) in robots.iter().enumerate() {
        let c = &r.link.counters;
        let load = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
        let robot_rtt_p99 = match r.link.round_trip_us.lock() {
            Ok(h) => {
                let _ = rtt.add(&*h);
                Quantiles::of(&h, 1e3).p99
            }
            Err(_) => 0.0,
        };
        if let Ok(h) = r.link.batch_sizes.lock() {
            let _ = batches.add(&*h);
        }
        for (total, count) in codes.iter_mut().zip(c.grpc_errors.iter()) {
            *total += load(count);
        }
        let (demanded, served) = match window {
            Some((opened, closed)) => {
                let (a, b) = (
                    opened.robots.get(index).copied().unwrap_or_default(),
                    closed.robots.get(index).copied().unwrap_or_default(),
                );
                let on_time = b.on_time.saturating_sub(a.on_time);
                let taken = b.inferences.saturating_sub(a.inferences);
                counts.refused += b.refused.saturating_sub(a.refused);
                on_time_total += on_time;
                counts.over_budget += taken.saturating_sub(on_time);
                counts.longest_starved_ticks = counts
                    .longest_starved_ticks
                    .max(load(&r.ticks.window_longest_unserved_run_ticks));
                (demand_each, on_time.min(demand_each))
            }
            None => (0, 0),
        };
        counts.demanded += demanded;
        counts.served += served;
        let figures = RobotFigures {
            robot: index,
            demanded,
            served,
            ticks: load(&r.live.ticks),
            requests: load(&c.requests),
            inferences: load(&c.inferences),
            stale: load(&c.stale_responses),
            starved_ticks: load(&r.live.starved_ticks),
            longest_starved_ms: load(&r.ticks.longest_starved_run_ticks) as f64 * period_ms,
            last_inference_s: load(&r.ticks.last_inference_us) as f64 / 1e6,
            reconnects: load(&c.reconnects),
            failovers: load(&c.failovers),
            rebalances: load(&c.rebalances),
            round_trip_p99_ms: robot_rtt_p99,
        };
        report.responses += load(&c.responses);
        report.abandoned_requests += load(&c.abandoned_requests);
        report.requests += figures.requests;
        report.inferences += figures.inferences;
        report.stale += figures.stale;
        report.starved_ticks += figures.starved_ticks;
        report.reconnects += figures.reconnects;
        report.failovers += figures.failovers;
        report.rebalances += figures.rebalances;
        report.paced_requests += load(&c.paced_requests);
        report.advised_interval_ms_max = report
            .advised_interval_ms_max
            .max(c.advised_interval_ms.load(Ordering::Relaxed));
        report.stream_breaks += load(&c.stream_breaks);
        report.response_timeouts += load(&c.response_timeouts);
        report.connect_failures += load(&c.connect_failures);
        report.longest_starved_ms = report.longest_starved_ms.max(figures.longest_starved_ms);
        report.robots_starved_beyond_budget += usize::from(figures.longest_starved_ms > budget_ms);
        report.robots_never_served += usize::from(figures.inferences == 0);
        report.per_robot.push(figures);
    }
    report.errors_by_code = codes
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(code, n)| (code_name(code), *n))
        .collect::<BTreeMap<_, _>>();
    // After the robots stopped nothing is in flight: what is neither answered nor abandoned is lost.
    report.lost_requests = report
        .requests
        .saturating_sub(report.responses + report.abandoned_requests);
    report.requests_per_s = report.requests as f64 / elapsed.as_secs_f64().max(1e-9);
    report.demand_rate_hz = config.pacing.demand_hz(config.rate_hz);
    report.served_chunks_per_robot_s =
        on_time_total as f64 / (window_s.max(1e-9) * robots.len().max(1) as f64);
    report.round_trip_ms = Quantiles::of(&rtt, 1e3);
    report.batch_size = Quantiles::of(&batches, 1.0);
    let shared_host = config.metrics.as_ref().is_some_and(MetricsUrl::is_loopback);
    match window.map(|(o, c)| cpu_use(o, c, shared_host)) {
        Some(Ok(cpu)) => counts.cpu = Some(cpu),
        Some(Err(why)) => report.cpu_unknown_because = Some(why),
        None => report.cpu_unknown_because = Some("no measured window".to_owned()),
    }
    let verdict = rule::judge(&counts);
    report.window_s = window_s;
    report.demanded = counts.demanded;
    report.served = counts.served;
    report.served_percent = rule::percent(counts.served, counts.demanded);
    report.refused = counts.refused;
    report.over_budget = counts.over_budget;
    report.longest_unserved_ticks = counts.longest_starved_ticks;
    report.longest_unserved_ms = counts.longest_starved_ticks as f64 * period_ms;
    report.chunk_ticks = counts.max_starved_ticks;
    report.cpu = counts.cpu;
    report.limit = verdict.limits.first().copied();
    report.limits = verdict.limits;
    report.holds = verdict.holds;
    report.failed_because = verdict.failed_because;
    report
}

/// Ramps the robot count until a run no longer holds ([`rule`]: under 99 % of the demanded requests
/// served within the budget, or a robot starved longer than one chunk): doubles from `config.robots`
/// while runs hold, then bisects between the last count that held and the first that did not, to
/// within 10 % (at most [`MAX_CAPACITY_STEPS`] runs, and never more than `max_robots`). Reports the
/// largest count that held, and the first limit reached: that of the smallest count that did not.
///
/// # Errors
/// As [`run_load`].
pub async fn find_capacity(
    servers: Arc<ServerPool>,
    config: &LoadConfig,
    max_robots: usize,
    progress: Progress<'_>,
    mut on_step: impl FnMut(&CapacityStep),
) -> Result<CapacityReport, ClientError> {
    let max_robots = max_robots.clamp(1, MAX_ROBOTS);
    let mut n = config.robots.clamp(1, max_robots);
    let mut best: Option<LoadReport> = None;
    let mut failed_at: Option<usize> = None;
    let mut steps = Vec::new();
    let mut budget_ms = 0.0;
    for _ in 0..MAX_CAPACITY_STEPS {
        let run = LoadConfig {
            robots: n,
            ..config.clone()
        };
        let report = run_load(Arc::clone(&servers), &run, &mut *progress, async {}).await?;
        budget_ms = report.budget_ms;
        let step = CapacityStep::of(&report);
        on_step(&step);
        steps.push(step);
        let held = best.as_ref().map_or(0, |b| b.robots);
        if report.holds {
            best = Some(report);
        } else {
            failed_at = Some(n);
        }
        let held = held.max(best.as_ref().map_or(0, |b| b.robots));
        let next = match failed_at {
            None if n >= max_robots => break,
            None => (n * 2).min(max_robots),
            Some(fail) => {
                if fail <= held + (held / 10).max(1) {
                    break;
                }
                (held + fail) / 2
            }
        };
        if next == 0 || next == n {
            break;
        }
        n = next;
    }
    let capacity = best.as_ref().map_or(0, |b| b.robots);
    let first_failure = steps
        .iter()
        .filter(|s: &&CapacityStep| !s.holds)
        .min_by_key(|s| s.robots);
    Ok(CapacityReport {
        budget_ms,
        first_limit: first_failure.and_then(|s| s.limit),
        first_limit_at_robots: first_failure.map(|s| s.robots),
        capacity_robots: capacity,
        capped: failed_at.is_none() && capacity >= max_robots,
        steps,
        best,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use abp_client::spec::oracle_wire_spec;

    #[test]
    fn the_default_budget_is_the_horizon_less_the_margin() {
        let spec = ModelSpec::from_wire(oracle_wire_spec()).unwrap();
        let budget = default_budget(&spec);
        // Oracle: H = 32 at 30 Hz, 31 steps over two round trips = 516.7 ms.
        let expected = (spec.horizon_steps - 1) as f64 / spec.control_rate_hz / 2.0;
        assert!((expected - 0.516_666).abs() < 1e-5, "{expected}");
        assert!((budget.as_secs_f64() - expected).abs() < 1e-9, "{budget:?}");
    }

    #[test]
    fn missing_extras_are_filled_and_given_ones_kept() {
        let spec = ModelSpec::from_wire(oracle_wire_spec()).unwrap();
        let filled = extras_for(&spec, &Extras::new());
        assert_eq!(filled["goal"], DEFAULT_GOAL.to_vec());
        let given = Extras::from([("goal".to_owned(), vec![0.1; 7])]);
        assert_eq!(extras_for(&spec, &given)["goal"], vec![0.1; 7]);
    }

    #[test]
    fn grpc_code_names_are_spelled_as_grpc_does() {
        assert_eq!(code_name(14), "UNAVAILABLE");
        assert_eq!(code_name(8), "RESOURCE_EXHAUSTED");
        assert_eq!(code_name(16), "UNAUTHENTICATED");
        assert_eq!(code_name(0), "OK");
    }
}
