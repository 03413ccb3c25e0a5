//! Policy evaluation on the turntable: a trained policy served by `abp-server` drives the simulated
//! Piper through the real client (control loop, policy link, merge, safety, recorder) for a number of
//! episodes, and the task figures (success rate, completion time) are reported together with the
//! run figures of every episode (round trip, boundary jump, velocity ZCR, acceleration p95).
//!
//! One episode is one [`abp_client::Session`] ([`SessionBuilder`]): the robot is the world ([`WorldRobot`]; by default the kinematic
//! turntable around the simulated arm, see [`crate::worlds`]) reset to the episode's seed (the
//! expert's scene for the same seed), the world's extras (`block`, the task's goal) are refreshed
//! from its [`abp_world::world::WorldMonitor`] every tick period, and the session stops at the first
//! terminal outcome (success or collision) or runs out at the task timeout. The world runs on the
//! loop's clock, so the completion time includes the wait for the first chunk and every round trip.
//!
//! Aggregates over episodes: round trip p50 is the median of the episodes' medians and p99 the largest
//! episode p99; the boundary jump mean is over all chunk switches of all episodes (each episode's mean
//! weighted by its switch count) and the max is the largest; velocity ZCR and acceleration p95 are
//! per-dimension means over the episodes (each computed by `abp_spline::metrics` in the run report);
//! the share of ticks the safety layer limited is over all ticks of all episodes ([`crate::limited`]).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::extras::WorldExtras;
use super::latency::LatencyModel;
use super::limited::LimitedShare;
use super::virtual_eval::{VirtualEpisode, run_virtual_episode};
use super::worlds::{DEFAULT_WORLD, open_world};
pub use crate::error::EvalError;
use abp_client::OpenedCamera;
use abp_client::control::ExecutionMode;
use abp_client::link::extras::{Extras, ExtrasSchedule};
use abp_client::link::noise::RequestNoise;
use abp_client::link::transport::ServerPool;
use abp_client::merge::{MergeMode, MergeSettings};
use abp_client::report::{JumpStats, RunReport};
use abp_client::session::fetch_spec_with_retry;
use abp_client::session::{ClientError, DEFAULT_STARTUP_TIMEOUT, SessionBuilder, SessionConfig};
use abp_client::spec::ModelSpec;
use abp_client::telemetry::RerunConfig;
use abp_world::camera::{DEFAULT_SIM_CAMERA_FPS, SimCamera};
use abp_world::episode::{
    DEFAULT_RATE_HZ, EPISODE_TIMEOUT_S, EpisodeConfig, EpisodeEnd, EpisodeReport, Summary,
    derive_seed,
};
use abp_world::task::Task;
use abp_world::world::{EpisodeSeeds, TaskOutcome, World, WorldError, WorldMonitor, WorldRobot};

/// Seed stream of the evaluation arm's measurement noise (mixed with the episode seed).
const EVAL_ARM_NOISE_SEED_STREAM: u64 = 2;
/// Seed stream of the request noise base (mixed with the episode seed).
const EVAL_REQUEST_SEED_STREAM: u64 = 3;
/// Seed stream of the simulated network's draws (virtual time).
const EVAL_NETWORK_SEED_STREAM: u64 = 4;
/// First reconnect delay of the link.
const BACKOFF_INITIAL: Duration = Duration::from_millis(100);
/// Longest reconnect delay of the link.
const BACKOFF_MAX: Duration = Duration::from_secs(1);

/// The world's cameras for the model's: each camera of the spec named like a camera of the world
/// (`front`, `side` for the turntable) renders that view at the spec's size.
///
/// # Errors
/// [`EvalError::Config`] for a model camera the world has no view for, or one it cannot render.
fn world_cameras(
    spec: &ModelSpec,
    world: &dyn World,
    monitor: &WorldMonitor,
    fps: f64,
    paced: bool,
) -> Result<Vec<OpenedCamera>, EvalError> {
    spec.cameras
        .iter()
        .map(|c| {
            let camera = world
                .camera(&c.name, c.width, c.height)
                .map_err(|e| match e {
                    WorldError::NoCamera(_) => EvalError::Config(format!(
                        "model {} sees camera `{}`; the scene's cameras are {:?}",
                        spec.name,
                        c.name,
                        world.camera_names()
                    )),
                    other => EvalError::Config(other.to_string()),
                })?;
            let camera = if paced {
                SimCamera::new(monitor.clone(), camera, fps)
            } else {
                SimCamera::on_demand(monitor.clone(), camera, fps)
            }
            .map_err(|e| EvalError::Config(e.to_string()))?;
            Ok(camera.opened(&c.name))
        })
        .collect()
}

/// Settings of an evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalConfig {
    /// Server URL, e.g. `http://127.0.0.1:50051`.
    pub server: String,
    /// Episodes to run.
    pub episodes: usize,
    /// The world the episodes run in (a name of [`crate::worlds::WORLDS`]).
    pub world: String,
    /// The task (lift, push, stack).
    pub task: Task,
    /// Turntable speed, rev/s (0.1 dynamic, 0 static).
    pub turntable_rps: f64,
    /// Seed of the first episode; episode i uses `seed + i` (the expert's block starts for those seeds).
    pub seed: u64,
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Episode timeout, s.
    pub timeout_s: f64,
    /// Execution mode.
    pub mode: ExecutionMode,
    /// Merge mode with its settings (e.g. the fusion window).
    pub merge: MergeSettings,
    /// Sync mode: steps per chunk (`None`: half the model's horizon).
    pub execute_horizon: Option<usize>,
    /// Denoising steps per request (`None`: the model's default).
    pub steps: Option<u32>,
    /// New noise per request (the paper's sampling) or one noise repeated.
    pub noise: RequestNoise,
    /// How long each session waits for the server at start-up.
    pub startup_timeout: Duration,
    /// Rate of the rendered cameras of a vision model, frames per second.
    pub camera_fps: f64,
    /// Vision models: record the frames the first episode sent to the policy here (the client's
    /// `record_frames` layout), so a run's eyes can be audited and drawn.
    pub record_frames: Option<PathBuf>,
    /// `Some`: run in virtual time on this simulated network ([`crate::virtual_eval`]); `None`: real
    /// time over the real network.
    pub network: Option<LatencyModel>,
    /// Virtual time: the least time between two requests, modelling a policy that answers at most
    /// `1 / interval` chunks per second however short the round trip (`None`: a request goes out as
    /// soon as the previous answer is in).
    pub request_interval: Option<Duration>,
    /// The Rerun recording of each episode (the client's `rerun` feature): with several episodes,
    /// each episode's file gets its seed ([`episode_rerun`]).
    pub rerun: RerunConfig,
}

/// The Rerun application id evaluations are filed under.
pub const RERUN_APPLICATION_ID: &str = "abp-sim";

/// Episode `seed`'s Rerun recording: `config` as given for a one-episode evaluation, else its file
/// with the seed before the extension (`run.rrd` -> `run_seed7.rrd`); a viewer gets every episode as
/// a recording of its own.
pub fn episode_rerun(config: &RerunConfig, episodes: usize, seed: u64) -> RerunConfig {
    let mut out = config.clone();
    if episodes > 1
        && let Some(file) = &config.file
    {
        let stem = file
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let ext = file
            .extension()
            .map_or_else(|| "rrd".to_owned(), |e| e.to_string_lossy().into_owned());
        out.file = Some(file.with_file_name(format!("{stem}_seed{seed}.{ext}")));
    }
    out
}

impl EvalConfig {
    /// `episodes` episodes against `server` at `turntable_rps`, every other setting at its default
    /// (30 Hz, 15 s timeout, async + CCR, seed 0).
    pub fn new(server: &str, episodes: usize, turntable_rps: f64) -> Self {
        Self {
            server: server.to_owned(),
            episodes,
            world: DEFAULT_WORLD.to_owned(),
            task: Task::Lift,
            turntable_rps,
            seed: 0,
            rate_hz: DEFAULT_RATE_HZ,
            timeout_s: EPISODE_TIMEOUT_S,
            mode: ExecutionMode::Async,
            merge: MergeSettings::defaults_for(MergeMode::Ccr),
            request_interval: None,
            execute_horizon: None,
            steps: None,
            noise: RequestNoise::Fresh,
            startup_timeout: DEFAULT_STARTUP_TIMEOUT,
            camera_fps: DEFAULT_SIM_CAMERA_FPS,
            record_frames: None,
            network: None,
            rerun: RerunConfig {
                application_id: RERUN_APPLICATION_ID.to_owned(),
                ..RerunConfig::default()
            },
        }
    }

    /// The task settings of one episode.
    ///
    /// # Errors
    /// [`EvalError::Config`] for a bad rate, timeout, speed or episode count.
    pub fn episode_config(&self) -> Result<EpisodeConfig, EvalError> {
        if self.episodes == 0 {
            return Err(EvalError::Config("episodes must be at least 1".to_owned()));
        }
        let mut config = EpisodeConfig::with_task(self.task, self.turntable_rps);
        config.rate_hz = self.rate_hz;
        config.timeout_s = self.timeout_s;
        config
            .validate()
            .map_err(|e| EvalError::Config(e.to_string()))?;
        if self.request_interval.is_some() && self.network.is_none() {
            return Err(EvalError::Config(
                "a request interval is a virtual-time setting: give a simulated network too"
                    .to_owned(),
            ));
        }
        self.merge.validate().map_err(EvalError::Config)?;
        Ok(config)
    }
}

/// How an evaluation episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalEnd {
    /// The block was lifted.
    Success,
    /// The tool hit the turntable.
    Collision,
    /// The timeout passed without success.
    Timeout,
    /// The run ended early on a robot or safety fault (see the run report's `error`).
    Error,
}

/// One evaluation episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalEpisode {
    /// Episode seed (block start, arm noise and request noise derive from it).
    pub seed: u64,
    /// How it ended.
    pub end: EvalEnd,
    /// Scene time of success, s.
    pub completion_time_s: Option<f64>,
    /// Grasps tried.
    pub grasp_attempts: u32,
    /// Tick CSV of the episode, if recorded.
    pub ticks_csv: Option<PathBuf>,
    /// The client's run report of the episode.
    pub run: RunReport,
}

impl EvalEpisode {
    /// Whether the episode succeeded.
    pub fn success(&self) -> bool {
        self.end == EvalEnd::Success
    }
}

/// Task and run figures over all episodes of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that succeeded.
    pub successes: usize,
    /// Episodes that ended in a collision.
    pub collisions: usize,
    /// Episodes that timed out.
    pub timeouts: usize,
    /// Episodes that ended on a fault.
    pub errors: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// 95 % Wilson interval of the success rate, (low, high) in [0, 1].
    pub success_ci95: (f64, f64),
    /// Mean completion time of the successes, s.
    pub completion_time_mean_s: Option<f64>,
    /// Median completion time of the successes, s.
    pub completion_time_p50_s: Option<f64>,
    /// 95th percentile (nearest rank) completion time, s.
    pub completion_time_p95_s: Option<f64>,
    /// Mean grasps per episode.
    pub grasp_attempts_mean: f64,
    /// Median over episodes of the round-trip median, ms.
    pub round_trip_p50_ms: f64,
    /// Largest episode round-trip p99, ms.
    pub round_trip_p99_ms: f64,
    /// Chunk switches with a boundary jump measured, all episodes.
    pub boundary_jump_count: usize,
    /// Mean boundary jump over all those switches (refit dimensions), units per tick².
    pub boundary_jump_mean: f64,
    /// Largest boundary jump, units per tick².
    pub boundary_jump_max: f64,
    /// Mean boundary jump of the planned actions (before the safety layer), units per tick².
    pub planned_boundary_jump_mean: f64,
    /// Largest planned boundary jump, units per tick².
    pub planned_boundary_jump_max: f64,
    /// Velocity zero-crossing rate of the commands, mean over episodes, per dimension.
    pub velocity_zcr: BTreeMap<String, f64>,
    /// 95th percentile |acceleration| of the commands, mean over episodes, per dimension, units/s².
    pub acceleration_p95: BTreeMap<String, f64>,
    /// Requests answered, all episodes.
    pub inferences: u64,
    /// Chunk switches, all episodes.
    pub chunk_switches: u64,
    /// Ticks that held because the trajectory ran out, all episodes.
    pub starved_ticks: u64,
    /// Sync-mode ticks spent waiting for a chunk, all episodes.
    pub sync_wait_ticks: u64,
    /// Deadlines the loop skipped, all episodes.
    pub missed_deadlines: u64,
    /// Commands outside the position or velocity limits, all episodes (must be 0).
    pub limit_violations: u64,
    /// Vision models: the largest image-age p99 over episodes and cameras, ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_age_p99_ms: Option<f64>,
    /// Vision models: mean over episodes of the image bytes per observation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_bytes_per_observation: Option<f64>,
    /// Ticks held back for a missing or too old image, all episodes.
    pub stale_image_ticks: u64,
    /// Ticks whose command the client's safety layer changed, all episodes, with the causes
    /// ([`crate::limited`]; the goal is under 5 % in a normal run). Absent in results written before
    /// it was reported: read as no ticks.
    #[serde(default)]
    pub limited: LimitedShare,
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => values[n / 2],
        n => 0.5 * (values[n / 2 - 1] + values[n / 2]),
    }
}

fn mean_per_dimension(maps: impl Iterator<Item = BTreeMap<String, f64>>) -> BTreeMap<String, f64> {
    let mut sums: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for map in maps {
        for (name, value) in map {
            let entry = sums.entry(name).or_insert((0.0, 0));
            entry.0 += value;
            entry.1 += 1;
        }
    }
    sums.into_iter()
        .map(|(name, (sum, n))| (name, sum / n as f64))
        .collect()
}

/// Mean over all switches (each episode's mean weighted by its switch count; 0 without switches) and
/// largest of per-episode jump statistics.
fn pooled_jumps<'a>(stats: impl Iterator<Item = &'a JumpStats>) -> (f64, f64) {
    let (mut count, mut sum, mut max) = (0usize, 0.0, 0.0f64);
    for s in stats {
        count += s.count;
        sum += s.mean * s.count as f64;
        max = max.max(s.max);
    }
    (if count > 0 { sum / count as f64 } else { 0.0 }, max)
}

impl EvalSummary {
    /// The summary of `episodes` (task figures through [`Summary::of`], run figures as the module
    /// documentation says).
    pub fn of(episodes: &[EvalEpisode]) -> Self {
        let task: Vec<EpisodeReport> = episodes
            .iter()
            .map(|e| EpisodeReport {
                seed: e.seed,
                end: match e.end {
                    EvalEnd::Success => EpisodeEnd::Success,
                    EvalEnd::Collision => EpisodeEnd::Collision,
                    // A fault is a failure; it is counted apart in `errors`.
                    EvalEnd::Timeout | EvalEnd::Error => EpisodeEnd::Timeout,
                },
                completion_time_s: e.completion_time_s,
                grasp_attempts: e.grasp_attempts,
                // Expert-only figures: there is no expert here.
                missed_grasps: 0,
                ik_failures: 0,
                ticks: e.run.ticks as usize,
            })
            .collect();
        let task = Summary::of(&task);
        let count = |end: EvalEnd| episodes.iter().filter(|e| e.end == end).count();
        let mut p50s: Vec<f64> = episodes.iter().map(|e| e.run.round_trip_ms.p50).collect();
        let jump_count: usize = episodes.iter().map(|e| e.run.boundary_jump.count).sum();
        let (jump_mean, jump_max) = pooled_jumps(episodes.iter().map(|e| &e.run.boundary_jump));
        let (planned_mean, planned_max) =
            pooled_jumps(episodes.iter().map(|e| &e.run.planned_boundary_jump));
        let total = |f: fn(&RunReport) -> u64| episodes.iter().map(|e| f(&e.run)).sum::<u64>();
        Self {
            episodes: episodes.len(),
            successes: task.successes,
            collisions: task.collisions,
            timeouts: count(EvalEnd::Timeout),
            errors: count(EvalEnd::Error),
            success_rate: task.success_rate,
            success_ci95: crate::confidence::wilson_interval(
                task.successes,
                episodes.len(),
                crate::confidence::Z_95,
            )
            .unwrap_or((0.0, 1.0)),
            completion_time_mean_s: task.completion_time_mean_s,
            completion_time_p50_s: task.completion_time_p50_s,
            completion_time_p95_s: task.completion_time_p95_s,
            grasp_attempts_mean: task.grasp_attempts_mean,
            round_trip_p50_ms: median(&mut p50s),
            round_trip_p99_ms: episodes
                .iter()
                .map(|e| e.run.round_trip_ms.p99)
                .fold(0.0, f64::max),
            boundary_jump_count: jump_count,
            boundary_jump_mean: jump_mean,
            boundary_jump_max: jump_max,
            planned_boundary_jump_mean: planned_mean,
            planned_boundary_jump_max: planned_max,
            velocity_zcr: mean_per_dimension(episodes.iter().map(|e| e.run.velocity_zcr.clone())),
            acceleration_p95: mean_per_dimension(
                episodes.iter().map(|e| e.run.acceleration_p95.clone()),
            ),
            inferences: total(|r| r.inferences),
            chunk_switches: total(|r| r.chunk_switches),
            starved_ticks: total(|r| r.starved_ticks),
            sync_wait_ticks: total(|r| r.sync_wait_ticks),
            missed_deadlines: total(|r| r.missed_deadlines),
            limit_violations: total(RunReport::limit_violations),
            image_age_p99_ms: episodes
                .iter()
                .flat_map(|e| e.run.cameras.iter().map(|c| c.image_age_ms.p99))
                .reduce(f64::max),
            image_bytes_per_observation: {
                let seen: Vec<f64> = episodes
                    .iter()
                    .filter(|e| !e.run.cameras.is_empty())
                    .map(|e| e.run.image_bytes_per_observation)
                    .collect();
                (!seen.is_empty()).then(|| seen.iter().sum::<f64>() / seen.len() as f64)
            },
            stale_image_ticks: total(|r| r.stale_image_ticks),
            limited: LimitedShare::of_reports(episodes.iter().map(|e| &e.run)),
        }
    }
}

impl std::fmt::Display for EvalSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let secs = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |s| format!("{s:.2} s"));
        let per_dim = |m: &BTreeMap<String, f64>, digits: usize| {
            m.iter()
                .map(|(k, v)| format!("{k} {v:.digits$}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        writeln!(
            f,
            "success {}/{} ({:.1}%, 95% CI {:.0}-{:.0}%)  collisions {}  timeouts {}  faults {}",
            self.successes,
            self.episodes,
            100.0 * self.success_rate,
            100.0 * self.success_ci95.0,
            100.0 * self.success_ci95.1,
            self.collisions,
            self.timeouts,
            self.errors
        )?;
        writeln!(
            f,
            "completion time mean {}  p50 {}  p95 {}  (grasps per episode {:.2})",
            secs(self.completion_time_mean_s),
            secs(self.completion_time_p50_s),
            secs(self.completion_time_p95_s),
            self.grasp_attempts_mean
        )?;
        writeln!(
            f,
            "round trip p50 {:.2} ms  p99 {:.2} ms  ({} inferences, {} chunk switches, starved ticks {}, sync waits {}, missed deadlines {})",
            self.round_trip_p50_ms,
            self.round_trip_p99_ms,
            self.inferences,
            self.chunk_switches,
            self.starved_ticks,
            self.sync_wait_ticks,
            self.missed_deadlines
        )?;
        writeln!(
            f,
            "boundary jump mean {:.3e}  max {:.3e} rad/tick^2 over {} switches; limit violations {}",
            self.boundary_jump_mean,
            self.boundary_jump_max,
            self.boundary_jump_count,
            self.limit_violations
        )?;
        if let (Some(age), Some(bytes)) = (self.image_age_p99_ms, self.image_bytes_per_observation)
        {
            writeln!(
                f,
                "cameras: image age p99 {age:.1} ms, {bytes:.0} B of images per observation, stale-image ticks {}",
                self.stale_image_ticks
            )?;
        }
        writeln!(f, "safety layer: {}", self.limited)?;
        writeln!(f, "velocity ZCR: {}", per_dim(&self.velocity_zcr, 3))?;
        write!(
            f,
            "acceleration p95 (/s^2): {}",
            per_dim(&self.acceleration_p95, 2)
        )
    }
}

/// Settings echo of an evaluation report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSettings {
    /// Server URL.
    pub server: String,
    /// Turntable speed, rev/s.
    pub turntable_rps: f64,
    /// First episode seed.
    pub seed: u64,
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Episode timeout, s.
    pub timeout_s: f64,
    /// Execution mode.
    pub mode: String,
    /// Merge mode.
    pub merge: String,
    /// Request noise: `fresh` or `repeat`.
    pub noise: String,
    /// Served model name.
    pub model: String,
    /// Served model version.
    pub model_version: String,
}

/// Everything an evaluation measured: the settings, the summary, and every episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// Settings.
    pub settings: EvalSettings,
    /// Figures over all episodes.
    pub summary: EvalSummary,
    /// Every episode.
    pub episodes: Vec<EvalEpisode>,
}

/// Session settings of one episode.
fn session_config(
    config: &EvalConfig,
    seed: u64,
    extras: Extras,
    csv: Option<PathBuf>,
    frames: Option<PathBuf>,
) -> SessionConfig {
    SessionConfig {
        server: config.server.clone(),
        rate_hz: config.rate_hz,
        mode: config.mode,
        merge: config.merge.clone(),
        // The loop ends by itself at the task timeout; success or a collision stops it earlier.
        duration: Some(Duration::from_secs_f64(config.timeout_s)),
        extras: ExtrasSchedule::new(extras, vec![]),
        record_csv: csv,
        record_frames: frames,
        execute_horizon: config.execute_horizon,
        // An evaluation shares the machine with the server: no real-time priority asked for.
        realtime_priority: None,
        seed: Some(derive_seed(seed, EVAL_REQUEST_SEED_STREAM)),
        noise: config.noise,
        // The server's advice follows its wall-clock load: in virtual time it would make a run depend
        // on the machine, and the rate a policy answers at is modelled by `request_interval` instead.
        server_pacing: config.network.is_none(),
        steps: config.steps,
        backoff_initial: BACKOFF_INITIAL,
        backoff_max: BACKOFF_MAX,
        startup_timeout: config.startup_timeout,
        action_range_margin: abp_client::link::DEFAULT_ACTION_RANGE_MARGIN,
        max_link_down_share: abp_client::session::DEFAULT_MAX_LINK_DOWN_SHARE,
        rerun: episode_rerun(&config.rerun, config.episodes, seed),
        ..SessionConfig::default()
    }
}

/// Runs one episode with `seed`, recording its ticks to `csv` and the frames sent to a vision policy
/// to `frames` when given. Must be called inside a tokio runtime.
///
/// # Errors
/// [`EvalError`] if the settings are bad or the session cannot start or finish (a fault during the
/// episode is not an error: it ends the episode as [`EvalEnd::Error`]).
pub async fn run_episode(
    config: &EvalConfig,
    seed: u64,
    csv: Option<PathBuf>,
    frames: Option<PathBuf>,
) -> Result<EvalEpisode, EvalError> {
    let task = config.episode_config()?;
    let mut world = open_world(&config.world, &task)?;
    world.reset(EpisodeSeeds {
        episode: seed,
        arm_noise: derive_seed(seed, EVAL_ARM_NOISE_SEED_STREAM),
    })?;
    let monitor = world.monitor();
    // What the model sees decides what the episode gives it: the privileged extras (`block`, the
    // task's goal), the rendered cameras, or both.
    let servers = Arc::new(ServerPool::plaintext(&config.server).map_err(ClientError::from)?);
    let (spec, _) = fetch_spec_with_retry(&servers, config.startup_timeout).await?;
    let scene_extras = WorldExtras::for_model(&spec, world.as_ref());
    let cameras = world_cameras(
        &spec,
        world.as_ref(),
        &monitor,
        config.camera_fps,
        config.network.is_none(),
    )?;
    let robot = WorldRobot::new(world);
    let session_config = session_config(
        config,
        seed,
        scene_extras.values(&monitor.latest()),
        csv.clone(),
        frames,
    );
    if let Some(network) = &config.network {
        let run = run_virtual_episode(
            VirtualEpisode {
                config: session_config,
                servers,
                robot: Box::new(robot),
                monitor: monitor.clone(),
                cameras,
                camera_fps: config.camera_fps,
                scene_extras,
                max_ticks: (task.timeout_s * task.rate_hz).round() as u64,
                network_seed: derive_seed(seed, EVAL_NETWORK_SEED_STREAM),
                request_interval: config.request_interval.unwrap_or(Duration::ZERO),
            },
            network,
        )
        .await?;
        return Ok(episode_of(seed, &monitor, csv, run));
    }
    let session = SessionBuilder::new(session_config)
        .servers(servers)
        .robot(Box::new(robot))
        .cameras(cameras)
        .start()
        .await?;
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(task.dt_s()));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    while !session.is_finished() {
        ticker.tick().await;
        let scene = monitor.latest();
        if scene.outcome != TaskOutcome::Running {
            session.stop();
            break;
        }
        scene_extras.refresh(&scene, |name, values| session.set_extra(name, values))?;
    }
    let run = session.finish().await?;
    Ok(episode_of(seed, &monitor, csv, run))
}

/// The episode's outcome from its scene and its run report.
fn episode_of(
    seed: u64,
    monitor: &WorldMonitor,
    csv: Option<PathBuf>,
    run: RunReport,
) -> EvalEpisode {
    let scene = monitor.latest();
    let end = match scene.outcome {
        TaskOutcome::Success => EvalEnd::Success,
        TaskOutcome::Collision => EvalEnd::Collision,
        TaskOutcome::Running if run.error.is_some() => EvalEnd::Error,
        TaskOutcome::Running => EvalEnd::Timeout,
    };
    EvalEpisode {
        seed,
        end,
        completion_time_s: scene.completion_time_s,
        grasp_attempts: scene.grasp_attempts,
        ticks_csv: csv,
        run,
    }
}

/// Runs `config.episodes` episodes one after the other (seeds `seed`, `seed + 1`, ...); `csv_for(i,
/// seed)` says where to record episode i's ticks, and `on_episode` sees every finished episode (for a
/// progress bar). Must be called inside a tokio runtime.
///
/// # Errors
/// As [`run_episode`]; the first failing episode ends the evaluation.
pub async fn run_eval(
    config: &EvalConfig,
    csv_for: impl Fn(usize, u64) -> Option<PathBuf>,
    mut on_episode: impl FnMut(&EvalEpisode),
) -> Result<EvalReport, EvalError> {
    config.episode_config()?;
    let mut episodes = Vec::with_capacity(config.episodes);
    for i in 0..config.episodes {
        let seed = config.seed.wrapping_add(i as u64);
        let frames = config.record_frames.clone().filter(|_| i == 0);
        let episode = run_episode(config, seed, csv_for(i, seed), frames).await?;
        on_episode(&episode);
        episodes.push(episode);
    }
    let (model, model_version) = episodes
        .first()
        .map(|e| {
            (
                e.run.settings.model.clone(),
                e.run.settings.model_version.clone(),
            )
        })
        .unwrap_or_default();
    Ok(EvalReport {
        settings: EvalSettings {
            server: config.server.clone(),
            turntable_rps: config.turntable_rps,
            seed: config.seed,
            rate_hz: config.rate_hz,
            timeout_s: config.timeout_s,
            mode: config.mode.as_str().to_owned(),
            merge: config.merge.mode().as_str().to_owned(),
            noise: config.noise.as_str().to_owned(),
            model,
            model_version,
        },
        summary: EvalSummary::of(&episodes),
        episodes,
    })
}

#[cfg(test)]
mod tests;
