//! `abp-sim`: the turntable simulator's command line.
//!
//! - `abp-sim record --episodes N --out DIR [--task lift|push|stack] [--turntable-rps 0.1] [--seed S]
//!   [--rate 30] [--action-noise SPEC]` runs N scripted-expert episodes of the task and writes them in
//!   the recording format `train/` reads (`meta.json` plus `episode_NNNNNN.csv`; see
//!   `abp_world::recording`); `--action-noise` sends the arm the expert's command plus DART noise and
//!   records the clean command (`abp_world::expert::noise`).
//! - `abp-sim expert --episodes N [--task ...] [...]` only runs and scores the expert.
//! - `abp-sim eval --server URL --episodes N [--turntable-rps 0.1] [--mode async|sync] [--merge ccr]
//!   [--seed S] [--report FILE.json] [--plot FILE.png] [--record-dir DIR]` runs a served policy on the
//!   task through the real client (see `abp_sim::eval`) and prints the success rate,
//!   completion time, round trip, boundary jump, velocity ZCR and acceleration p95.
//! - `abp-sim render --out DIR [--task lift|push|stack] [--size N] [--seed S]` runs one
//!   scripted-expert episode on the dynamic turntable and writes what the two fixed cameras see at its
//!   start, approach and end as PNGs (`DIR/{front,side}_{start,approach,<task's end>}.png`, the end
//!   named `lift`, `push` or `stack`) and all six in one grid, `DIR/views.png`.
//!
//! `eval` and `sweep` give the policy the task's scene extras its spec names (`block`, and `target` or
//! `base`; `abp_sim::extras`).
//!
//! - `abp-sim paper --server abpolicy=URL --server abpolicy-p0=URL --server raw-action=URL [--out DIR]
//!   [--compare docs/paper-results.json]` runs every closed-loop table and figure of the paper in
//!   virtual time and writes the report (see `abp_sim::paper`; `make paper` starts the servers).
//!
//! `record`, `expert`, `eval` and `sweep` take `--world kinematic|mujoco` (`abp_sim::worlds::WORLDS`;
//! default `kinematic`): in the MuJoCo world `record` and `expert` run abp-world's scripted expert on
//! the physics in virtual time (`abp_sim::physics_expert`), repeatable bit for bit, and the recorded
//! frames are the world's own cameras' pictures of the state it published at each tick, what `eval
//! --world mujoco` shows a policy.
//!
//! The episode commands show a progress bar and end with the success rate and completion times.

use std::path::PathBuf;
use std::process::ExitCode;

use abp_client::control::ExecutionMode;
use abp_client::link::noise::RequestNoise;
use abp_client::merge::{MergeMode, MergeSettings};
use abp_client::telemetry::RerunConfig;
use abp_sim::eval::{EvalConfig, EvalEnd, run_eval};
use abp_sim::latency::LatencyModel;
use abp_sim::limited::{LimitedShare, TargetChunk};
use abp_sim::physics_expert::{PhysicsFrames, run_physics_expert_episode};
use abp_sim::plot::{TickSeries, plot_trajectories};
use abp_world::episode::{
    DEFAULT_RATE_HZ, EPISODE_TIMEOUT_S, EpisodeConfig, EpisodeReport, Summary, run_expert_episode,
};
use abp_world::episode::{episode_task_objects, episode_views};
use abp_world::expert::Phase;
use abp_world::expert::noise::ActionNoiseSpec;
use abp_world::frame_strip::strip_of_sent_frames;
use abp_world::frames::CameraMeta;
use abp_world::kinematics::PiperKinematics;
use abp_world::recording::{RecordingError, RecordingMeta, RecordingWriter};
use abp_world::render::strip::tile_rgb;
use abp_world::render::{CameraView, Renderer};
use abp_world::scene::{DYNAMIC_TURNTABLE_RPS, SceneConfig};
use abp_world::task::Task;
use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

/// Side of each view `abp-sim render` draws by default, pixels (the paper's camera input size).
const RENDER_DEFAULT_SIDE_PX: u32 = 224;
/// Moments of the first episode `--frame-strip` shows (first and last sent frames, two between).
const FRAME_STRIP_MOMENTS: usize = 4;
/// Gap between the frames of `views.png`, pixels.
const STRIP_GAP_PX: u32 = 4;
/// Colour of that gap.
const STRIP_GAP_RGB: [u8; 3] = [255, 255, 255];

/// Progress bar layout.
const PROGRESS_TEMPLATE: &str =
    "{bar:40} {pos}/{len} episodes  {msg}  [{elapsed_precise}, eta {eta}]";

#[derive(Debug, Parser)]
#[command(
    name = "abp-sim",
    version,
    about = "Turntable simulator: record or evaluate scripted-expert episodes"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
    #[arg(long, value_enum, default_value_t, global = true)]
    log_format: abp_logging::LogFormat,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run expert episodes and write them for train/ (meta.json + episode_*.csv).
    Record(RecordArgs),
    /// Run expert episodes and print the success rate and completion times only.
    Expert(ExpertArgs),
    /// Run a served policy on the task through the real client and report task and run figures.
    Eval(Box<EvalArgs>),
    /// Render both cameras at three moments of one expert episode (start, approach, lift) to PNGs.
    Render(RenderArgs),
    /// Success against round-trip latency in virtual time, per execution mode: a CSV and a PNG.
    Sweep(SweepArgs),
    /// Every closed-loop table and figure of the paper in virtual time: report.md, results.json, PNGs.
    Paper(abp_sim::paper::command::PaperArgs),
    /// CCR anchored to the measured joints against the commanded ones, in each world (issue 29
    /// item 7): success, boundary jump, tracking error, limited ticks; a Markdown table.
    Anchor(abp_sim::paper::anchor::AnchorArgs),
}

#[derive(Debug, Args)]
struct SweepArgs {
    #[command(flatten)]
    task: TaskArgs,
    /// Policy server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Execution modes to compare, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [ExecutionMode::Async, ExecutionMode::Sync])]
    modes: Vec<ExecutionMode>,
    /// Merge mode.
    #[arg(long, value_enum, default_value_t = MergeMode::Ccr)]
    merge: MergeMode,
    /// Round trips to evaluate at, ms, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 50.0, 100.0, 150.0, 200.0, 300.0, 400.0, 500.0, 600.0])]
    round_trips_ms: Vec<f64>,
    /// Output directory (sweep.csv, sweep.png).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Args)]
struct RenderArgs {
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Side of each (square) view, pixels.
    #[arg(long, default_value_t = RENDER_DEFAULT_SIDE_PX)]
    size: u32,
    /// Seed of the episode (block start and arm noise).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Turntable speed in revolutions per second.
    #[arg(long, default_value_t = DYNAMIC_TURNTABLE_RPS)]
    turntable_rps: f64,
    /// The task: lift, push or stack.
    #[arg(long, default_value_t = Task::Lift)]
    task: Task,
}

#[derive(Debug, Args)]
struct EvalArgs {
    #[command(flatten)]
    task: TaskArgs,
    /// Policy server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// The model package (a directory with policy.json) the server must be serving: the evaluation
    /// refuses to start if the server's spec names another model or version.
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Execution mode.
    #[arg(long, value_enum, default_value_t = ExecutionMode::Async)]
    mode: ExecutionMode,
    /// Merge mode.
    #[arg(long, value_enum, default_value_t = MergeMode::Ccr)]
    merge: MergeMode,
    /// Request noise: fresh per request (the paper's sampling) or one noise repeated, so chunks asked a
    /// tick apart differ only as their observations do.
    #[arg(long, value_enum, default_value_t = RequestNoise::Fresh)]
    noise: RequestNoise,
    /// `--merge fusion`: the cross-fade window, chunk steps (default the client's, 8).
    #[arg(long)]
    fusion_window: Option<f64>,
    /// Sync mode: steps executed per chunk (default half the model's horizon).
    #[arg(long)]
    execute_horizon: Option<usize>,
    /// Denoising steps per request (default the model's).
    #[arg(long)]
    steps: Option<u32>,
    /// How long each episode waits for the server at start-up, seconds.
    #[arg(long, default_value_t = 10.0)]
    startup_timeout_s: f64,
    /// Rate of the rendered cameras of a vision model (cameras `front`, `side`), frames per second.
    #[arg(long, default_value_t = abp_world::camera::DEFAULT_SIM_CAMERA_FPS)]
    camera_fps: f64,
    /// Write the full report (settings, summary, every episode's run report) as JSON here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Draw the first episode's joint trajectories with chunk switches marked to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Run in virtual time: the scene, the control loop, the cameras and the network on a simulated
    /// clock, each request answered by the real server while simulated time stands still, its round
    /// trip drawn from --latency. Deterministic (same seed and settings, same report) and faster than
    /// real time whenever the model is faster than the modelled latency.
    #[arg(long)]
    virtual_time: bool,
    /// Virtual time: the round trip of each request, `fixed:MS`, `normal:MEAN_MS,SD_MS` or
    /// `trace:FILE` (one round trip in ms per line, replayed in order).
    #[arg(long, default_value = "fixed:10", requires = "virtual_time")]
    latency: String,
    /// Virtual time: a window of the session clock `START-END` (seconds) in which no request is
    /// answered; repeat for several.
    #[arg(long, requires = "virtual_time")]
    outage: Vec<String>,
    /// Virtual time: the most chunks per second the policy answers (a request goes out no sooner
    /// than 1/rate after the previous one), as `make paper`'s inference-rate curve.
    #[arg(long, requires = "virtual_time")]
    inference_rate: Option<f64>,
    /// Vision models: record the frames the first episode sent to the policy to DIR (new or empty;
    /// DIR/<camera>/<tick>.jpg and DIR/frames.csv, the client's --record-frames layout).
    #[arg(long)]
    record_frames: Option<PathBuf>,
    /// Vision models: draw the frames the first episode sent, both cameras at four moments, to this
    /// PNG (the frames go to --record-frames, or next to the PNG when that is not given).
    #[arg(long)]
    frame_strip: Option<PathBuf>,
    /// Record every episode's ticks to DIR/episode_SEED.csv (with --plot alone, only the first episode
    /// is recorded, next to the PNG).
    #[arg(long)]
    record_dir: Option<PathBuf>,
    /// Write a Rerun recording of each episode to this .rrd file (several episodes: FILE_seedSEED.rrd
    /// each), on the session clock (virtual with --virtual-time); needs `--features rerun`.
    #[arg(long, value_name = "FILE.rrd")]
    rerun: Option<PathBuf>,
    /// Stream each episode live to a Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy; needs
    /// `--features rerun`.
    #[arg(long, value_name = "URL")]
    rerun_connect: Option<String>,
}

#[derive(Debug, Args)]
struct TaskArgs {
    /// The task: lift (pick the block up), push (into the target zone) or stack (on the base
    /// block). `eval` and `sweep` run lift only.
    #[arg(long, default_value_t = Task::Lift)]
    task: Task,
    /// Number of episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Turntable speed in revolutions per second (0.1 = the dynamic task, 0 = static).
    #[arg(long, default_value_t = DYNAMIC_TURNTABLE_RPS)]
    turntable_rps: f64,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Control rate, Hz.
    #[arg(long, default_value_t = DEFAULT_RATE_HZ)]
    rate: f64,
    /// Episode timeout, seconds.
    #[arg(long, default_value_t = EPISODE_TIMEOUT_S)]
    timeout_s: f64,
    /// The world the episodes run in (`abp_sim::worlds::WORLDS`): `kinematic`, the turntable in
    /// closed form around the simulated arm, or `mujoco`, the Piper, the turntable and the block in
    /// MuJoCo physics (record and expert: abp-world's scripted expert acting on the physics, frames
    /// from the world's own cameras).
    #[arg(long, default_value = abp_sim::worlds::DEFAULT_WORLD)]
    world: String,
}

/// `abp-sim expert`: the task's flags and the noise on the expert's executed commands.
#[derive(Debug, Args)]
struct ExpertArgs {
    #[command(flatten)]
    task: TaskArgs,
    #[command(flatten)]
    noise: NoiseArgs,
}

/// DART-style noise on the expert's executed commands (`abp_world::expert::noise`).
#[derive(Debug, Args)]
struct NoiseArgs {
    /// Send the arm the expert's command plus temporally correlated (Ornstein-Uhlenbeck) noise,
    /// recording the clean command: `joints=STD[:STD x6],gripper=STD,tau=SECONDS` (std in rad and
    /// in aperture, tau the correlation time, default 0.5 s), e.g. `joints=0.02,tau=0.5`; with
    /// `miss=P[,miss_offset=METRES]` a share P of the episodes also has its first grasp closed
    /// 0.04 m (or METRES) to the side, then reopened and regrasped. Off by default. Each episode's
    /// noise comes from its seed.
    #[arg(long, value_name = "SPEC")]
    action_noise: Option<ActionNoiseSpec>,
}

#[derive(Debug, Args)]
struct RecordArgs {
    #[command(flatten)]
    task: TaskArgs,
    #[command(flatten)]
    noise: NoiseArgs,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Write failed episodes too (by default only successes are recorded).
    #[arg(long)]
    keep_failures: bool,
    /// Replace episode files already in the output directory.
    #[arg(long)]
    overwrite: bool,
    /// Cameras whose frames to record with each episode, comma-separated (`front`, `side`); none by
    /// default (state and the block extra only).
    #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
    cameras: Vec<String>,
    /// Side of the recorded square frames, pixels.
    #[arg(long, default_value_t = 96)]
    camera_size: u32,
    /// JPEG quality of the recorded frames.
    #[arg(long, default_value_t = abp_world::frames::DEFAULT_FRAME_QUALITY)]
    frame_quality: u8,
}

/// The scene's camera `name` at `side` x `side` pixels.
fn recording_view(
    scene: &SceneConfig,
    name: &str,
    side: u32,
) -> Result<abp_world::render::CameraView> {
    scene.camera(name, side, side).ok_or_else(|| {
        anyhow!(
            "--cameras: the scene's cameras are {:?}, not `{name}`",
            scene.camera_names()
        )
    })
}

impl TaskArgs {
    fn config(&self) -> Result<EpisodeConfig> {
        let mut config = EpisodeConfig::with_task(self.task, self.turntable_rps);
        config.rate_hz = self.rate;
        config.timeout_s = self.timeout_s;
        config.validate().context("invalid task settings")?;
        if self.episodes == 0 {
            bail!("--episodes must be at least 1");
        }
        Ok(config)
    }
}

fn progress_bar(len: usize) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    if abp_logging::is_json() {
        // Every stderr line is a JSON record in this format; a bar is not one.
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    if let Ok(style) = ProgressStyle::with_template(PROGRESS_TEMPLATE) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// What the client's safety layer makes of the expert's episodes: its commands as they are, and the
/// B-spline training targets a policy would learn from them ([`LimitedShare::of_spline_targets`]).
#[derive(Default)]
struct ExpertLimited {
    commands: LimitedShare,
    targets: LimitedShare,
}

impl std::fmt::Display for ExpertLimited {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "safety layer on the expert's commands: {}",
            self.commands
        )?;
        write!(
            f,
            "safety layer on its B-spline targets (N 8, P 8, H 32, a chunk a tick): {}",
            self.targets
        )
    }
}

/// The expert's recoveries: episodes in which a grasp missed or slipped (the expert reopened) and,
/// of those, the ones it then grasped again and finished (a reopen followed by a lift, and success).
#[derive(Debug, Default)]
struct Recoveries {
    reopened: usize,
    regrasped: usize,
}

impl Recoveries {
    fn add(&mut self, outcome: &abp_world::episode::EpisodeOutcome) {
        let Some(first) = outcome.steps.iter().position(|s| s.phase == Phase::Reopen) else {
            return;
        };
        self.reopened += 1;
        let lifted_after = outcome.steps[first..]
            .iter()
            .any(|s| s.phase == Phase::Lift && s.held);
        if lifted_after && outcome.report.success() {
            self.regrasped += 1;
        }
    }
}

impl std::fmt::Display for Recoveries {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "recoveries: {} episodes reopened after a missed or lost grasp, {} of them regrasped and succeeded",
            self.reopened, self.regrasped
        )
    }
}

/// Where the expert's episodes run: abp-world's kinematic turntable (its frames rendered from the
/// episode's steps by the recording's writer), or the MuJoCo world (its frames rendered while the
/// episode runs, by the world's own cameras).
enum ExpertWorld {
    /// `--world kinematic`.
    Kinematic,
    /// `--world mujoco`: the world, and the cameras to record.
    Mujoco {
        world: Box<abp_mujoco_world::MujocoWorld>,
        frames: Option<PhysicsFrames>,
    },
}

impl ExpertWorld {
    /// The world `name` for `config`, with the cameras `cameras` at `side` px and JPEG `quality`
    /// when it renders its own frames.
    fn open(
        name: &str,
        config: &EpisodeConfig,
        cameras: &[String],
        side: u32,
        quality: u8,
    ) -> Result<Self> {
        match name {
            "kinematic" => Ok(Self::Kinematic),
            "mujoco" => {
                let world = abp_mujoco_world::MujocoWorld::new(
                    config,
                    &abp_mujoco_world::MujocoSettings::default(),
                )
                .context("opening the MuJoCo world")?;
                let frames = if cameras.is_empty() {
                    None
                } else {
                    Some(PhysicsFrames::new(&world, cameras, side, quality).context("--cameras")?)
                };
                Ok(Self::Mujoco {
                    world: Box::new(world),
                    frames,
                })
            }
            other => bail!(
                "unknown world `{other}`; the worlds are {}",
                abp_sim::worlds::world_names().join(", ")
            ),
        }
    }

    /// Episode `seed`, and its frames when the world renders them (`[camera][tick]` JPEG).
    fn episode(
        &mut self,
        config: &EpisodeConfig,
        seed: u64,
    ) -> Result<(abp_world::episode::EpisodeOutcome, Vec<Vec<Vec<u8>>>)> {
        match self {
            Self::Kinematic => Ok((run_expert_episode(config, seed)?, Vec::new())),
            Self::Mujoco { world, frames } => {
                let episode = run_physics_expert_episode(world, config, seed, frames.as_mut())?;
                Ok((episode.outcome, episode.jpegs))
            }
        }
    }
}

/// Runs the episodes of `task` in `world`, calling `sink` with each outcome and its frames (those a
/// world renders itself); returns every episode's report and the share of the expert's commands (and
/// of their spline targets) the client's safety layer limits, and the expert's recoveries.
fn run(
    task: &TaskArgs,
    config: &EpisodeConfig,
    world: &mut ExpertWorld,
    mut sink: impl FnMut(&abp_world::episode::EpisodeOutcome, &[Vec<Vec<u8>>]) -> Result<()>,
) -> Result<(Vec<EpisodeReport>, ExpertLimited, Recoveries)> {
    let bar = progress_bar(task.episodes);
    let mut recoveries = Recoveries::default();
    let profile = abp_piper::profile();
    let mut limited = ExpertLimited::default();
    let mut reports = Vec::with_capacity(task.episodes);
    for i in 0..task.episodes {
        let seed = task.seed.wrapping_add(i as u64);
        let (outcome, jpegs) = world
            .episode(config, seed)
            .with_context(|| format!("episode seed {seed}"))?;
        if !outcome.report.success() {
            tracing::warn!(seed, end = ?outcome.report.end, "expert episode failed");
        }
        sink(&outcome, &jpegs)?;
        recoveries.add(&outcome);
        limited
            .commands
            .merge(&LimitedShare::of_expert(&outcome, &profile, config.rate_hz));
        limited.targets.merge(
            &LimitedShare::of_spline_targets(
                &outcome,
                &profile,
                config.rate_hz,
                &TargetChunk::default(),
            )
            .with_context(|| format!("spline targets of episode seed {seed}"))?,
        );
        reports.push(outcome.report);
        let successes = reports.iter().filter(|r| r.success()).count();
        bar.set_message(format!("success {successes}/{}", reports.len()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok((reports, limited, recoveries))
}

/// With action noise, the noise and the expert's recoveries (nothing without, so the lines read as
/// before).
fn print_noise(noise: Option<&ActionNoiseSpec>, recoveries: &Recoveries) {
    if let Some(spec) = noise {
        println!("action noise (DART; the recorded actions are the clean commands): {spec}");
        println!("{recoveries}");
    }
}

/// `in the NAME world ` for a world other than the default (the default's lines read as before).
fn world_note(world: &str) -> String {
    if world == abp_sim::worlds::DEFAULT_WORLD {
        String::new()
    } else {
        format!("in the {world} world, ")
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    abp_logging::init(cli.log_format, "warn");
    match run_cli(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One line: the error and its causes.
            abp_logging::fatal(&format!(
                "abp-sim: {}",
                abp_logging::error_chain(err.as_ref())
            ));
            ExitCode::FAILURE
        }
    }
}

fn run_cli(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Eval(args) => eval(&args)?,
        Command::Render(args) => render(&args)?,
        Command::Sweep(args) => sweep(&args)?,
        Command::Paper(args) => abp_sim::paper::command::run(&args)?,
        Command::Anchor(args) => abp_sim::paper::anchor::run(&args)?,
        Command::Expert(ExpertArgs { task, noise }) => {
            let mut config = task.config()?;
            config.action_noise = noise.action_noise;
            let mut world = ExpertWorld::open(&task.world, &config, &[], 0, 0)?;
            let (reports, limited, recoveries) = run(&task, &config, &mut world, |_, _| Ok(()))?;
            println!(
                "expert, task {}, {}on the turntable at {} rev/s, {} Hz",
                task.task,
                world_note(&task.world),
                task.turntable_rps,
                task.rate
            );
            println!("{}", Summary::of(&reports));
            println!("{limited}");
            print_noise(config.action_noise.as_ref(), &recoveries);
        }
        Command::Record(args) => {
            let mut config = args.task.config()?;
            config.action_noise = args.noise.action_noise;
            let names = abp_piper::profile().joint_names;
            let meta = RecordingMeta::new(&config, &names, args.task.seed, args.keep_failures);
            let mut writer = RecordingWriter::create(&args.out, meta, args.overwrite).map_err(
                |err| match err {
                    RecordingError::NotEmpty(_) => {
                        anyhow!("{err} (--overwrite replaces them)")
                    }
                    other => anyhow::Error::new(other).context("cannot start the recording"),
                },
            )?;
            let mut world = ExpertWorld::open(
                &args.task.world,
                &config,
                &args.cameras,
                args.camera_size,
                args.frame_quality,
            )?;
            if !args.cameras.is_empty() {
                let views = args
                    .cameras
                    .iter()
                    .map(|name| recording_view(&config.scene, name, args.camera_size))
                    .collect::<Result<Vec<_>>>()?;
                writer = match world {
                    ExpertWorld::Kinematic => {
                        let frames = abp_world::frames::EpisodeFrameWriter::new(
                            &config.scene,
                            views,
                            args.frame_quality,
                        )
                        .context("--cameras")?;
                        writer.with_frames(frames)?
                    }
                    ExpertWorld::Mujoco { .. } => writer.with_encoded_frames(
                        views
                            .iter()
                            .map(|v| CameraMeta::jpeg(v, args.frame_quality))
                            .collect(),
                    )?,
                };
            }
            let keep_failures = args.keep_failures;
            let (reports, limited, recoveries) =
                run(&args.task, &config, &mut world, |outcome, jpegs| {
                    if keep_failures || outcome.report.success() {
                        if jpegs.is_empty() {
                            writer.write_episode(outcome)?;
                        } else {
                            writer.write_encoded_episode(outcome, jpegs)?;
                        }
                    }
                    Ok(())
                })?;
            let written = writer.written();
            let summary = Summary::of(&reports);
            let dir = writer.finish(summary.clone())?;
            println!(
                "recorded {written} episodes to {} (task {}, {}turntable {} rev/s, {} Hz)",
                dir.display(),
                args.task.task,
                world_note(&args.task.world),
                args.task.turntable_rps,
                args.task.rate
            );
            println!("{summary}");
            println!("{limited}");
            print_noise(config.action_noise.as_ref(), &recoveries);
            if written == 0 {
                bail!("no episode was recorded: the expert failed every episode");
            }
        }
    }
    Ok(())
}

fn sweep(args: &SweepArgs) -> Result<()> {
    args.task.config()?;
    let mut config = EvalConfig::new(&args.server, args.task.episodes, args.task.turntable_rps);
    config.task = args.task.task;
    config.seed = args.task.seed;
    config.rate_hz = args.task.rate;
    config.timeout_s = args.task.timeout_s;
    config.world = args.task.world.clone();
    config.merge = MergeSettings::defaults_for(args.merge);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("abp-sweep")
        .build()
        .context("starting the tokio runtime")?;
    let wall = std::time::Instant::now();
    println!(
        "| mode | round trip | success | 95 % interval | completion time mean | starved ticks | limited |\n|---|---|---|---|---|---|---|"
    );
    let points = runtime
        .block_on(abp_sim::sweep::run_sweep(
            &config,
            &args.modes,
            &args.round_trips_ms,
            |p| {
                println!(
                    "| {} | {} ms | {}/{} | {:.0}-{:.0} % | {} | {} | {:.1} % |",
                    p.mode,
                    p.round_trip_ms,
                    p.successes,
                    p.episodes,
                    100.0 * p.success_ci95.0,
                    100.0 * p.success_ci95.1,
                    p.completion_time_mean_s
                        .map_or_else(|| "-".to_owned(), |t| format!("{t:.2} s")),
                    p.starved_ticks,
                    100.0 * p.limited_share
                );
            },
        ))
        .context("sweep")?;
    let csv = args.out.join("sweep.csv");
    abp_sim::sweep::write_sweep_csv(&csv, &points)
        .with_context(|| format!("writing {}", csv.display()))?;
    let png = args.out.join("sweep.png");
    let title = format!(
        "success vs round trip, turntable {} rev/s, {} episodes per point from seed {} (virtual time)",
        args.task.turntable_rps, args.task.episodes, args.task.seed
    );
    abp_sim::sweep::plot_sweep(&png, &points, &title)?;
    println!(
        "{} cells in {:.0} s; {} and {}",
        points.len(),
        wall.elapsed().as_secs_f64(),
        csv.display(),
        png.display()
    );
    Ok(())
}

/// The merge settings of `--merge` (with `--fusion-window` for fusion only).
fn merge_of(mode: MergeMode, fusion_window: Option<f64>) -> Result<MergeSettings> {
    match (mode, fusion_window) {
        (_, None) => Ok(MergeSettings::defaults_for(mode)),
        (MergeMode::Fusion, Some(window_steps)) => Ok(MergeSettings::Fusion(
            abp_client::merge::fusion::FusionSettings { window_steps },
        )),
        (other, Some(_)) => bail!(
            "--fusion-window is for --merge fusion, not {}",
            other.as_str()
        ),
    }
}

/// The simulated network of `--virtual-time`.
fn network_of(args: &EvalArgs) -> Result<LatencyModel> {
    let mut network = LatencyModel::new(LatencyModel::parse_round_trip(&args.latency)?);
    for spec in &args.outage {
        network.outages.push(LatencyModel::parse_outage(spec)?);
    }
    Ok(network)
}

/// The model name and version of the package in `dir` (its policy.json).
fn package_identity(dir: &std::path::Path) -> Result<(String, String)> {
    let path = dir.join("policy.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("--model: reading {}", path.display()))?;
    let json: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("--model: parsing {}", path.display()))?;
    let field = |key: &str| {
        json.get(key)
            .and_then(serde_json::Value::as_str)
            .map(str::to_owned)
            .ok_or_else(|| anyhow!("--model: {} has no string `{key}`", path.display()))
    };
    Ok((field("name")?, field("version")?))
}

/// The model name and version the server at `url` serves (its spec).
async fn served_identity(url: &str, timeout: std::time::Duration) -> Result<(String, String)> {
    let servers = abp_client::link::transport::ServerPool::plaintext(url)
        .map_err(|e| anyhow!("--server {url}: {e}"))?;
    let (spec, _) = abp_client::session::fetch_spec_with_retry(&servers, timeout)
        .await
        .with_context(|| format!("asking {url} for its model"))?;
    Ok((spec.name, spec.version))
}

/// The tick CSV of episode `index` (seed `seed`), if the flags ask for one.
fn eval_csv_path(args: &EvalArgs, index: usize, seed: u64) -> Option<PathBuf> {
    match (&args.record_dir, &args.plot) {
        (Some(dir), _) => Some(dir.join(format!("episode_{seed:06}.csv"))),
        (None, Some(plot)) if index == 0 => Some(plot.with_extension("ticks.csv")),
        _ => None,
    }
}

fn eval(args: &EvalArgs) -> Result<()> {
    // Checks the task flags (rate, timeout, episodes) the same way record does.
    args.task.config()?;
    if !(args.startup_timeout_s.is_finite() && args.startup_timeout_s > 0.0) {
        bail!("--startup-timeout-s must be a positive number of seconds");
    }
    let config = EvalConfig {
        server: args.server.clone(),
        episodes: args.task.episodes,
        world: args.task.world.clone(),
        task: args.task.task,
        turntable_rps: args.task.turntable_rps,
        seed: args.task.seed,
        rate_hz: args.task.rate,
        timeout_s: args.task.timeout_s,
        mode: args.mode,
        noise: args.noise,
        merge: merge_of(args.merge, args.fusion_window)?,
        execute_horizon: args.execute_horizon,
        steps: args.steps,
        startup_timeout: std::time::Duration::from_secs_f64(args.startup_timeout_s),
        camera_fps: args.camera_fps,
        network: args.virtual_time.then(|| network_of(args)).transpose()?,
        request_interval: args
            .inference_rate
            .map(|hz| {
                if hz.is_finite() && hz > 0.0 {
                    Ok(std::time::Duration::from_secs_f64(1.0 / hz))
                } else {
                    Err(anyhow!(
                        "--inference-rate {hz} must be a positive number of chunks per second"
                    ))
                }
            })
            .transpose()?,
        record_frames: args.record_frames.clone().or_else(|| {
            args.frame_strip
                .as_ref()
                .map(|png| png.with_extension("frames"))
        }),
        rerun: RerunConfig {
            file: args.rerun.clone(),
            connect: args.rerun_connect.clone(),
            application_id: abp_sim::eval::RERUN_APPLICATION_ID.to_owned(),
        },
    };
    // Before any server is contacted.
    config.rerun.check_available().map_err(|e| anyhow!(e))?;
    if let Some(dir) = &args.record_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    for path in [&args.report, &args.plot, &args.frame_strip]
        .into_iter()
        .flatten()
    {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
    }
    // Two workers: the link and the gRPC transport; the control loop has its own thread.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("abp-eval")
        .build()
        .context("starting the tokio runtime")?;
    if let Some(dir) = &args.model {
        let expected = package_identity(dir)?;
        let served = runtime.block_on(served_identity(&config.server, config.startup_timeout))?;
        if served != expected {
            bail!(
                "the server at {} serves {} {}, not the package {} ({} {})",
                config.server,
                served.0,
                served.1,
                dir.display(),
                expected.0,
                expected.1
            );
        }
    }
    let bar = progress_bar(args.task.episodes);
    let mut successes = 0usize;
    let mut done = 0usize;
    let wall = std::time::Instant::now();
    let report = runtime
        .block_on(run_eval(
            &config,
            |i, seed| eval_csv_path(args, i, seed),
            |episode| {
                done += 1;
                successes += usize::from(episode.success());
                if episode.end == EvalEnd::Error {
                    tracing::warn!(seed = episode.seed, error = ?episode.run.error, "episode ended on a fault");
                }
                bar.set_message(format!("success {successes}/{done}"));
                bar.inc(1);
            },
        ))
        .context("evaluation")?;
    bar.finish_and_clear();
    println!(
        "policy {} {} on the turntable at {} rev/s, {} {} at {} Hz, {} episodes from seed {}",
        report.settings.model,
        report.settings.model_version,
        config.turntable_rps,
        report.settings.mode,
        report.settings.merge,
        config.rate_hz,
        config.episodes,
        config.seed
    );
    println!("{}", report.summary);
    if let Some(network) = &config.network {
        let simulated: f64 = report.episodes.iter().map(|e| e.run.duration_s).sum();
        let wall_s = wall.elapsed().as_secs_f64();
        println!(
            "virtual time ({:?}, {} outages): {simulated:.1} s simulated in {wall_s:.1} s wall, {:.1}x real time",
            network.round_trip,
            network.outages.len(),
            simulated / wall_s.max(1e-9)
        );
    }
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&report).context("encoding the report")?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
        println!("report written to {}", path.display());
    }
    if let Some(path) = &args.plot {
        let first = report
            .episodes
            .first()
            .ok_or_else(|| anyhow!("no episode to plot"))?;
        let csv = first
            .ticks_csv
            .as_ref()
            .ok_or_else(|| anyhow!("the first episode was not recorded"))?;
        let series = TickSeries::from_csv(csv)?;
        let outcome = match first.completion_time_s {
            Some(t) if first.success() => format!("success at {t:.2} s"),
            _ => format!("{:?}", first.end).to_lowercase(),
        };
        let title = format!(
            "{} {}, turntable {} rev/s, episode seed {}: {}, {} chunk switches",
            report.settings.mode,
            report.settings.merge,
            config.turntable_rps,
            first.seed,
            outcome,
            series.switch_indices.len()
        );
        plot_trajectories(path, &series, &title)?;
        println!(
            "plot written to {} (ticks in {})",
            path.display(),
            csv.display()
        );
    }
    if let (Some(png), Some(frames)) = (&args.frame_strip, &config.record_frames) {
        let strip = strip_of_sent_frames(frames, FRAME_STRIP_MOMENTS)
            .with_context(|| format!("drawing the frames of {}", frames.display()))?;
        save_png(png, &strip.rgb, strip.width, strip.height)?;
        println!(
            "frames sent to the policy written to {} (cameras {} top to bottom, ticks {:?}; all frames in {})",
            png.display(),
            strip.cameras.join(", "),
            strip.ticks,
            frames.display()
        );
    }
    Ok(())
}

/// The ticks `abp-sim render` draws: the first, the last tick of the descent (the open gripper
/// around the block just before it closes; for push the closed fingers behind the block just before
/// they push) and the last (the block lifted, pushed in or stacked), named after `task`. An episode
/// that never gets there shows its middle tick as the approach.
fn render_moments(task: Task, phases: &[Phase]) -> [(&'static str, usize); 3] {
    let last = phases.len().saturating_sub(1);
    let approach = phases
        .iter()
        .position(|p| matches!(p, Phase::Close | Phase::Push))
        .map(|k| k.saturating_sub(1))
        .unwrap_or(last / 2);
    [("start", 0), ("approach", approach), (task.name(), last)]
}

fn render(args: &RenderArgs) -> Result<()> {
    let config = EpisodeConfig::with_task(args.task, args.turntable_rps);
    config.validate().context("invalid task settings")?;
    let views = [
        CameraView::front(args.size, args.size),
        CameraView::side(args.size, args.size),
    ];
    for view in &views {
        view.validate().context("--size")?;
    }
    let outcome = run_expert_episode(&config, args.seed)
        .with_context(|| format!("episode seed {}", args.seed))?;
    if !outcome.report.success() {
        tracing::warn!(seed = args.seed, end = ?outcome.report.end, "expert episode failed");
    }
    let scene_views = episode_views(&config.scene, &outcome.steps);
    let objects = episode_task_objects(&config.scene, &outcome.steps);
    let phases: Vec<Phase> = outcome.steps.iter().map(|s| s.phase).collect();
    let moments = render_moments(args.task, &phases);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut renderer = Renderer::new(&config.scene, PiperKinematics::piper());
    let mut frames = Vec::with_capacity(views.len() * moments.len());
    for view in &views {
        for (moment, tick) in moments {
            let scene = scene_views
                .get(tick)
                .ok_or_else(|| anyhow!("the episode has no tick {tick}"))?;
            let task_objects = objects.get(tick).copied().unwrap_or_default();
            let mut rgb = Vec::new();
            renderer
                .render_task(view, scene, &task_objects, &mut rgb)
                .with_context(|| format!("rendering {} at {moment}", view.name))?;
            let path = args.out.join(format!("{}_{moment}.png", view.name));
            save_png(&path, &rgb, args.size, args.size)?;
            frames.push(rgb);
        }
    }
    let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    let (w, h, grid) = tile_rgb(
        &refs,
        args.size,
        args.size,
        moments.len(),
        STRIP_GAP_PX,
        STRIP_GAP_RGB,
    )
    .ok_or_else(|| anyhow!("cannot tile the frames"))?;
    let strip = args.out.join("views.png");
    save_png(&strip, &grid, w, h)?;
    let times: Vec<String> = moments
        .iter()
        .map(|(m, k)| format!("{m} t = {:.2} s", outcome.steps[*k].time_s))
        .collect();
    println!(
        "episode seed {} ({:?}, {} ticks): {}",
        args.seed,
        outcome.report.end,
        outcome.steps.len(),
        times.join(", ")
    );
    println!(
        "wrote {} views of {}x{} px to {} (rows: front, side; columns: start, approach, {} in {})",
        frames.len(),
        args.size,
        args.size,
        args.out.display(),
        args.task,
        strip.display()
    );
    Ok(())
}

/// Writes packed RGB8 as a PNG.
fn save_png(path: &std::path::Path, rgb: &[u8], width: u32, height: u32) -> Result<()> {
    image::save_buffer(path, rgb, width, height, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("writing {}", path.display()))
}
