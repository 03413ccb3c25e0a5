//! Configuration: a TOML file (`--config FILE`) plus command-line flags, the flags winning, resolved
//! into a [`SessionConfig`] and a robot choice.
//!
//! Extras (the oracle's `goal`) come from, lowest to highest precedence: the file's `[extras]` table,
//! an `--extras-file` JSON object `{"name": [values...]}`, `--extra NAME=V,...` flags, and `--goal`.
//! A goal that changes during the run is a schedule: `[[schedule]]` entries in the file
//! (`at_s = 5.0`, `goal = [...]` and/or `extras = { name = [...] }`) or `--goal-at T=V,V,...` flags.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};
use serde::Deserialize;

use crate::control::ExecutionMode;
use crate::link::extras::{Extras, ExtrasSchedule, ScheduledExtras, parse_named, parse_values};
use crate::link::{BACKOFF_INITIAL, BACKOFF_MAX, DEFAULT_ACTION_RANGE_MARGIN};
use crate::merge::{MergeMode, MergeSettings};
use crate::session::{DEFAULT_MAX_LINK_DOWN_SHARE, DEFAULT_STARTUP_TIMEOUT, SessionConfig};
use abp_piper::sim::SimConfig as PiperSimConfig;
use abp_piper::{AngleFactor, PiperConfig, PiperRobot};
use abp_robot::clock::Clock;
use abp_robot::sim::{SimArm, SimConfig};
use abp_robot::{Robot, RobotError};

/// Default loop rate (the published deployment).
pub const DEFAULT_RATE_HZ: f64 = 30.0;
/// Default `SCHED_FIFO` priority asked for (refused politely where the host does not allow it).
pub const DEFAULT_REALTIME_PRIORITY: u8 = 80;
/// Default interval of the live status line.
pub const DEFAULT_STATUS_INTERVAL: Duration = Duration::from_secs(1);
/// Name of the extra that `--goal` sets.
pub const GOAL_EXTRA: &str = "goal";
/// Interface name the simulated Piper (`--robot piper-sim`) reports.
pub const PIPER_SIM_INTERFACE: &str = "sim-can0";

/// Why the configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The TOML file is invalid.
    #[error("config file {path}: {message}")]
    Toml {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The extras JSON file is invalid.
    #[error("extras file {path}: {message}")]
    ExtrasFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A setting is missing or invalid.
    #[error("{0}")]
    Invalid(String),
}

/// `abp-client`: the robot-side ABPolicy runtime.
#[derive(Debug, Parser)]
#[command(name = "abp-client", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Sub-commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Drive a robot from a policy server.
    Run(Box<RunArgs>),
    /// AgileX Piper tools.
    Piper {
        /// Piper tool.
        #[command(subcommand)]
        command: PiperCommand,
    },
}

/// Piper sub-commands.
#[derive(Debug, Subcommand)]
pub enum PiperCommand {
    /// Bring the arm up, read firmware, limits and state, and stand it down.
    Check {
        /// SocketCAN interface, e.g. can0.
        #[arg(long)]
        can: String,
    },
}

/// Robot driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RobotKind {
    /// The simulated Piper.
    #[default]
    Sim,
    /// The AgileX Piper over SocketCAN (`--can IFACE`).
    Piper,
    /// The real Piper driver (bring-up, checks, watchdog) on a simulated Piper in real time, no CAN.
    #[serde(rename = "piper-sim")]
    PiperSim,
}

/// How the Piper driver turns radians into the arm's 0.001° units (`--angle-factor`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum AngleFactorArg {
    /// `180000 / pi`, exact and consistent with the feedback (the default).
    #[default]
    TruePi,
    /// `1000 * 180 / 3.14`, as the published deployment commands the arm (0.05 % further out).
    #[value(name = "deployment-314")]
    #[serde(rename = "deployment-314")]
    Deployment314,
}

impl From<AngleFactorArg> for AngleFactor {
    fn from(arg: AngleFactorArg) -> Self {
        match arg {
            AngleFactorArg::TruePi => Self::TruePi,
            AngleFactorArg::Deployment314 => Self::Deployment314,
        }
    }
}

/// Flags of `abp-client run` (each overrides the config file).
#[derive(Debug, Clone, Default, Args)]
pub struct RunArgs {
    /// Policy server URL, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    pub server: Option<String>,
    /// Robot driver.
    #[arg(long, value_enum)]
    pub robot: Option<RobotKind>,
    /// SocketCAN interface for `--robot piper`.
    #[arg(long)]
    pub can: Option<String>,
    /// Piper without a gripper: not enabled, not commanded, its feedback not checked.
    #[arg(long)]
    pub no_gripper: bool,
    /// Piper speed rate (0x151), 0..=100 % [default: 50].
    #[arg(long)]
    pub speed_rate_pct: Option<u8>,
    /// Piper command angle factor [default: true-pi].
    #[arg(long, value_enum)]
    pub angle_factor: Option<AngleFactorArg>,
    /// Control loop rate, Hz [default: 30].
    #[arg(long = "rate")]
    pub rate_hz: Option<f64>,
    /// How a new chunk takes over [default: ccr]; the file's `[merge]` keys apply when it names the
    /// same mode.
    #[arg(long, value_enum)]
    pub merge: Option<MergeMode>,
    /// One setting of the merge mode, KEY=VALUE (TOML value), repeatable: `window_steps=4` (fusion),
    /// `decay=0.05` (ensemble), `n_free=3` or `last_point_weight=0.1` (ccr; default: the model's).
    #[arg(long = "merge-set", value_name = "KEY=VALUE")]
    pub merge_set: Vec<String>,
    /// Execution mode [default: async].
    #[arg(long, value_enum)]
    pub mode: Option<ExecutionMode>,
    /// Run length in seconds (default: until Ctrl-C).
    #[arg(long = "duration")]
    pub duration_s: Option<f64>,
    /// Goal sent as the model's `goal` extra: comma-separated action values.
    #[arg(long, allow_hyphen_values = true)]
    pub goal: Option<String>,
    /// Goal change during the run: T=V,V,... (seconds since the start); repeatable.
    #[arg(long = "goal-at", allow_hyphen_values = true)]
    pub goal_at: Vec<String>,
    /// Any extra tensor: NAME=V,V,... (flattened row-major); repeatable.
    #[arg(long = "extra", allow_hyphen_values = true)]
    pub extra: Vec<String>,
    /// JSON object of extras, {"name": [values...]}.
    #[arg(long)]
    pub extras_file: Option<PathBuf>,
    /// Write every tick to this CSV file.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Write the run report to this JSON file.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// TOML configuration file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Sync mode: steps executed per chunk (default: half the model's horizon).
    #[arg(long)]
    pub execute_horizon: Option<usize>,
    /// SCHED_FIFO priority of the control thread, 1..=99; 0 = normal priority [default: 80].
    #[arg(long)]
    pub realtime_priority: Option<u8>,
    /// Seed base of the requests' noise (request id is added).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Denoising steps per request (default: the model's).
    #[arg(long)]
    pub steps: Option<u32>,
    /// Seed of the simulated arm's measurement noise.
    #[arg(long)]
    pub sim_seed: Option<u64>,
    /// Standard deviation of the simulated joint noise, rad.
    #[arg(long)]
    pub sim_noise: Option<f64>,
    /// How long to wait for the server at start-up, s [default: 10].
    #[arg(long = "startup-timeout")]
    pub startup_timeout_s: Option<f64>,
    /// Refuse control points beyond the model's action range widened by this many range widths on
    /// either side [default: 0.2].
    #[arg(long)]
    pub action_range_margin: Option<f64>,
    /// Fail the run (exit 1) when the arm held without a plan from the link (before the first plan,
    /// or starved) for more than this share of its ticks; 1 = never [default: 0.5].
    #[arg(long)]
    pub max_link_down_share: Option<f64>,
    /// Live status line interval, s (0 = off) [default: 1].
    #[arg(long = "status-interval")]
    pub status_interval_s: Option<f64>,
    /// TLS and bearer token (`--server` may list several replicas, comma-separated).
    #[command(flatten)]
    pub transport: crate::link::transport_flags::TransportArgs,
}

/// One `[[schedule]]` entry of the file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileScheduleEntry {
    /// When, seconds since the start.
    pub at_s: f64,
    /// New goal.
    pub goal: Option<Vec<f32>>,
    /// Other extras.
    pub extras: Option<BTreeMap<String, Vec<f32>>>,
}

/// `[piper]` of the file (for `robot = "piper"` and `"piper-sim"`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilePiper {
    /// Whether a gripper is fitted [default: true].
    pub gripper: Option<bool>,
    /// 0x151 speed rate, 0..=100 %.
    pub speed_rate_pct: Option<u8>,
    /// Command angle factor, "true-pi" or "deployment-314".
    pub angle_factor: Option<AngleFactorArg>,
}

/// The TOML file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    /// Server URL.
    pub server: Option<String>,
    /// Robot driver.
    pub robot: Option<RobotKind>,
    /// SocketCAN interface.
    pub can: Option<String>,
    /// Loop rate, Hz.
    pub rate_hz: Option<f64>,
    /// `[merge]`: `mode = "<name>"` plus that mode's keys (see `--merge-set`).
    pub merge: Option<MergeSettings>,
    /// Execution mode.
    pub mode: Option<ExecutionMode>,
    /// Run length, s.
    pub duration_s: Option<f64>,
    /// Goal.
    pub goal: Option<Vec<f32>>,
    /// Extras.
    pub extras: Option<BTreeMap<String, Vec<f32>>>,
    /// Extras JSON file.
    pub extras_file: Option<PathBuf>,
    /// Goal/extras schedule.
    pub schedule: Option<Vec<FileScheduleEntry>>,
    /// CSV file.
    pub record: Option<PathBuf>,
    /// Report file.
    pub report: Option<PathBuf>,
    /// Sync steps per chunk.
    pub execute_horizon: Option<usize>,
    /// SCHED_FIFO priority (0 = off).
    pub realtime_priority: Option<u8>,
    /// Request seed base.
    pub seed: Option<u64>,
    /// Denoising steps.
    pub steps: Option<u32>,
    /// Start-up wait, s.
    pub startup_timeout_s: Option<f64>,
    /// See [`RunArgs::action_range_margin`].
    pub action_range_margin: Option<f64>,
    /// See [`RunArgs::max_link_down_share`].
    pub max_link_down_share: Option<f64>,
    /// Reconnect backoff start, ms.
    pub backoff_initial_ms: Option<u64>,
    /// Reconnect backoff cap, ms.
    pub backoff_max_ms: Option<u64>,
    /// Status line interval, s.
    pub status_interval_s: Option<f64>,
    /// Simulated arm.
    pub sim: Option<SimConfig>,
    /// Piper driver settings.
    pub piper: Option<FilePiper>,
}

impl FileConfig {
    /// Reads a TOML file.
    ///
    /// # Errors
    /// [`ConfigError::Read`] or [`ConfigError::Toml`].
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        toml::from_str(&text).map_err(|e| ConfigError::Toml {
            path: path.to_owned(),
            message: e.to_string(),
        })
    }
}

/// Which robot to drive, with its settings.
#[derive(Debug, Clone, PartialEq)]
pub enum RobotChoice {
    /// The simulated Piper.
    Sim(SimConfig),
    /// The AgileX Piper.
    Piper(Box<PiperConfig>),
    /// The Piper driver on a simulated Piper stepped in real time.
    PiperSim(Box<PiperConfig>),
}

impl RobotChoice {
    /// Opens the robot on `clock`, the control loop's: the Piper driver's watchdog and feedback ages
    /// then count on the clock the ticks run on (the simulated arm of `Sim` keeps no time of its own).
    ///
    /// # Errors
    /// As the driver's constructor.
    pub fn open(&self, clock: Arc<dyn Clock>) -> Result<Box<dyn Robot>, RobotError> {
        match self {
            Self::Sim(cfg) => Ok(Box::new(SimArm::piper(cfg.clone())?)),
            Self::Piper(cfg) => Ok(Box::new(PiperRobot::open_with_clock(cfg, clock)?)),
            Self::PiperSim(cfg) => Ok(Box::new(PiperRobot::open_simulated(
                cfg,
                PiperSimConfig::default(),
                clock,
            )?)),
        }
    }
}

/// A fully resolved `run`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunPlan {
    /// The session settings.
    pub session: SessionConfig,
    /// The robot.
    pub robot: RobotChoice,
    /// Report file.
    pub report: Option<PathBuf>,
    /// Live status interval (`None` = off).
    pub status_interval: Option<Duration>,
}

fn seconds(what: &str, s: f64) -> Result<Duration, ConfigError> {
    Duration::try_from_secs_f64(s).map_err(|_| {
        ConfigError::Invalid(format!(
            "{what} = {s} must be a non-negative number of seconds"
        ))
    })
}

fn load_extras_file(path: &Path) -> Result<Extras, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_str::<Extras>(&text).map_err(|e| ConfigError::ExtrasFile {
        path: path.to_owned(),
        message: format!("expected {{\"name\": [numbers...]}}: {e}"),
    })
}

/// Resolves flags over the file (flags win) over the defaults.
///
/// # Errors
/// [`ConfigError`] naming the bad setting.
pub fn resolve(args: &RunArgs) -> Result<RunPlan, ConfigError> {
    let file = match &args.config {
        Some(path) => FileConfig::load(path)?,
        None => FileConfig::default(),
    };
    let server = args.server.clone().or(file.server.clone()).ok_or_else(|| {
        ConfigError::Invalid(
            "no server: give --server URL or `server` in the config file".to_owned(),
        )
    })?;

    // Extras, lowest precedence first.
    let mut base: Extras = file.extras.clone().unwrap_or_default();
    if let Some(goal) = &file.goal {
        base.insert(GOAL_EXTRA.to_owned(), goal.clone());
    }
    if let Some(path) = args.extras_file.as_ref().or(file.extras_file.as_ref()) {
        base.extend(load_extras_file(path)?);
    }
    for text in &args.extra {
        let (name, values) =
            parse_named(text).map_err(|e| ConfigError::Invalid(format!("--extra: {e}")))?;
        base.insert(name, values);
    }
    if let Some(goal) = &args.goal {
        let values =
            parse_values(goal).map_err(|e| ConfigError::Invalid(format!("--goal: {e}")))?;
        base.insert(GOAL_EXTRA.to_owned(), values);
    }
    let mut changes = Vec::new();
    for entry in file.schedule.iter().flatten() {
        let mut values = entry.extras.clone().unwrap_or_default();
        if let Some(goal) = &entry.goal {
            values.insert(GOAL_EXTRA.to_owned(), goal.clone());
        }
        changes.push(ScheduledExtras {
            at: seconds("schedule at_s", entry.at_s)?,
            values,
        });
    }
    for text in &args.goal_at {
        let (at, values) = parse_named(text)
            .map_err(|e| ConfigError::Invalid(format!("--goal-at: {e} (expected T=V,V,...)")))?;
        let at_s: f64 = at.parse().map_err(|_| {
            ConfigError::Invalid(format!("--goal-at: `{at}` is not a time in seconds"))
        })?;
        changes.push(ScheduledExtras {
            at: seconds("--goal-at time", at_s)?,
            values: Extras::from([(GOAL_EXTRA.to_owned(), values)]),
        });
    }

    let merge = merge_settings(args, &file)?;
    let realtime = args
        .realtime_priority
        .or(file.realtime_priority)
        .unwrap_or(DEFAULT_REALTIME_PRIORITY);
    let duration = args
        .duration_s
        .or(file.duration_s)
        .map(|s| seconds("duration", s))
        .transpose()?;
    let startup_timeout = args
        .startup_timeout_s
        .or(file.startup_timeout_s)
        .map(|s| seconds("startup timeout", s))
        .transpose()?
        .unwrap_or(DEFAULT_STARTUP_TIMEOUT);
    let status_s = args
        .status_interval_s
        .or(file.status_interval_s)
        .unwrap_or(DEFAULT_STATUS_INTERVAL.as_secs_f64());
    let status_interval = if status_s > 0.0 {
        Some(seconds("status interval", status_s)?)
    } else {
        None
    };
    let session = SessionConfig {
        server,
        rate_hz: args.rate_hz.or(file.rate_hz).unwrap_or(DEFAULT_RATE_HZ),
        mode: args.mode.or(file.mode).unwrap_or_default(),
        merge,
        duration,
        extras: ExtrasSchedule::new(base, changes),
        record_csv: args.record.clone().or(file.record.clone()),
        execute_horizon: args.execute_horizon.or(file.execute_horizon),
        realtime_priority: (realtime > 0).then_some(realtime),
        seed: args.seed.or(file.seed),
        steps: args.steps.or(file.steps),
        backoff_initial: file
            .backoff_initial_ms
            .map_or(BACKOFF_INITIAL, Duration::from_millis),
        backoff_max: file
            .backoff_max_ms
            .map_or(BACKOFF_MAX, Duration::from_millis),
        startup_timeout,
        action_range_margin: args
            .action_range_margin
            .or(file.action_range_margin)
            .unwrap_or(DEFAULT_ACTION_RANGE_MARGIN),
        max_link_down_share: args
            .max_link_down_share
            .or(file.max_link_down_share)
            .unwrap_or(DEFAULT_MAX_LINK_DOWN_SHARE),
    };
    let robot = match args.robot.or(file.robot).unwrap_or_default() {
        RobotKind::Sim => {
            let mut sim = file.sim.clone().unwrap_or_default();
            if let Some(seed) = args.sim_seed {
                sim.seed = seed;
            }
            if let Some(noise) = args.sim_noise {
                sim.joint_noise_rad = noise;
            }
            RobotChoice::Sim(sim)
        }
        RobotKind::Piper => {
            let can = args.can.clone().or(file.can.clone()).ok_or_else(|| {
                ConfigError::Invalid("--robot piper needs --can IFACE (e.g. can0)".to_owned())
            })?;
            RobotChoice::Piper(Box::new(piper_config(&can, args, &file)?))
        }
        RobotKind::PiperSim => {
            RobotChoice::PiperSim(Box::new(piper_config(PIPER_SIM_INTERFACE, args, &file)?))
        }
    };
    Ok(RunPlan {
        session,
        robot,
        report: args.report.clone().or(file.report.clone()),
        status_interval,
    })
}

/// The merge mode and its settings: `--merge` (the file's `[merge]` keys apply when it names the
/// same mode, else that mode's defaults), then each `--merge-set KEY=VALUE`.
fn merge_settings(args: &RunArgs, file: &FileConfig) -> Result<MergeSettings, ConfigError> {
    let mut merge = match (args.merge, file.merge.clone()) {
        (Some(mode), Some(from_file)) if from_file.mode() == mode => from_file,
        (Some(mode), _) => MergeSettings::defaults_for(mode),
        (None, from_file) => from_file.unwrap_or_default(),
    };
    for pair in &args.merge_set {
        let (key, value) = pair.split_once('=').ok_or_else(|| {
            ConfigError::Invalid(format!("--merge-set {pair}: expected KEY=VALUE"))
        })?;
        merge = merge
            .with(key.trim(), value.trim())
            .map_err(|e| ConfigError::Invalid(format!("--merge-set: {e}")))?;
    }
    Ok(merge)
}

/// The Piper driver's settings on `interface`: the defaults, then `[piper]`, then the flags.
fn piper_config(
    interface: &str,
    args: &RunArgs,
    file: &FileConfig,
) -> Result<PiperConfig, ConfigError> {
    let piper = file.piper.clone().unwrap_or_default();
    let mut cfg = PiperConfig::new(interface);
    if args.no_gripper {
        cfg.gripper = false;
    } else if let Some(gripper) = piper.gripper {
        cfg.gripper = gripper;
    }
    if let Some(pct) = args.speed_rate_pct.or(piper.speed_rate_pct) {
        cfg.speed_rate_pct = pct;
    }
    if let Some(factor) = args.angle_factor.or(piper.angle_factor) {
        cfg.angle_factor = factor.into();
    }
    cfg.validate()
        .map_err(|e| ConfigError::Invalid(e.to_string()))?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> RunArgs {
        let mut full = vec!["abp-client", "run"];
        full.extend_from_slice(args);
        match Cli::try_parse_from(full).unwrap().command {
            Command::Run(a) => *a,
            Command::Piper { .. } => panic!("expected run"),
        }
    }

    #[test]
    fn flags_resolve_with_defaults() {
        let plan = resolve(&parse(&[
            "--server",
            "http://127.0.0.1:9",
            "--goal",
            "0.1,-0.2,0,0,0,0,0.5",
        ]))
        .unwrap();
        let s = &plan.session;
        assert_eq!(s.rate_hz, 30.0);
        assert_eq!(s.merge, MergeSettings::default());
        assert_eq!(s.mode, ExecutionMode::Async);
        assert_eq!(s.duration, None);
        assert_eq!(s.realtime_priority, Some(DEFAULT_REALTIME_PRIORITY));
        assert_eq!(
            s.extras.base()["goal"],
            vec![0.1, -0.2, 0.0, 0.0, 0.0, 0.0, 0.5]
        );
        assert!(matches!(plan.robot, RobotChoice::Sim(_)));
        assert_eq!(plan.status_interval, Some(Duration::from_secs(1)));
    }

    #[test]
    fn flags_win_over_the_file_and_schedules_merge() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("client.toml");
        let extras = dir.path().join("extras.json");
        std::fs::write(
            &extras,
            r#"{"goal": [1, 1, 1, 1, 1, 1, 1], "speed": [0.5]}"#,
        )
        .unwrap();
        std::fs::write(
            &cfg,
            format!(
                r#"
server = "http://file:1"
rate_hz = 50
duration_s = 4
goal = [0, 0, 0, 0, 0, 0, 0]
extras_file = "{}"
realtime_priority = 0
[merge]
mode = "ccr"
n_free = 3
[[schedule]]
at_s = 2.0
goal = [2, 2, 2, 2, 2, 2, 2]
[sim]
seed = 9
"#,
                extras.display()
            ),
        )
        .unwrap();
        let plan = resolve(&parse(&[
            "--config",
            cfg.to_str().unwrap(),
            "--rate",
            "25",
            "--merge-set",
            "last_point_weight=0.25",
            "--goal-at",
            "3.5=-1,-1,-1,-1,-1,-1,-1",
        ]))
        .unwrap();
        let s = &plan.session;
        assert_eq!(s.server, "http://file:1");
        assert_eq!(s.rate_hz, 25.0);
        // The file's [merge] keys, then --merge-set on top.
        assert_eq!(
            s.merge,
            MergeSettings::Ccr(crate::merge::ccr::CcrSettings {
                n_free: Some(3),
                last_point_weight: Some(0.25),
            })
        );
        assert_eq!(s.duration, Some(Duration::from_secs(4)));
        assert_eq!(s.realtime_priority, None);
        // The extras file overrides the file's goal.
        assert_eq!(s.extras.base()["goal"], vec![1.0; 7]);
        assert_eq!(s.extras.base()["speed"], vec![0.5]);
        let at = |t: f64| s.extras.at(Duration::from_secs_f64(t), &Extras::new())["goal"].clone();
        assert_eq!(at(1.0), vec![1.0; 7]);
        assert_eq!(at(2.0), vec![2.0; 7]);
        assert_eq!(at(4.0), vec![-1.0; 7]);
        assert!(matches!(&plan.robot, RobotChoice::Sim(sim) if sim.seed == 9));
    }

    #[test]
    fn refuses_bad_settings_with_a_clear_message() {
        let e = resolve(&parse(&[])).unwrap_err();
        assert!(e.to_string().contains("no server"), "{e}");
        let e = resolve(&parse(&["--server", "http://x:1", "--robot", "piper"])).unwrap_err();
        assert!(e.to_string().contains("--can"), "{e}");
        let e = resolve(&parse(&["--server", "http://x:1", "--goal", "1,a"])).unwrap_err();
        assert!(e.to_string().contains("`a` is not a finite number"), "{e}");
        let e = resolve(&parse(&["--server", "http://x:1", "--goal-at", "soon=1,2"])).unwrap_err();
        assert!(e.to_string().contains("not a time"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("bad.toml");
        std::fs::write(&cfg, "sever = \"typo\"\n").unwrap();
        let e = resolve(&parse(&["--config", cfg.to_str().unwrap()])).unwrap_err();
        assert!(e.to_string().contains("unknown field `sever`"), "{e}");
    }

    #[test]
    fn the_example_config_parses() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("client.example.toml");
        let plan = resolve(&parse(&["--config", path.to_str().unwrap()])).unwrap();
        assert_eq!(plan.session.server, "http://127.0.0.1:50051");
        assert_eq!(plan.session.duration, Some(Duration::from_secs(20)));
        assert_eq!(plan.session.extras.changes().len(), 1);
        assert_eq!(plan.session.backoff_max, Duration::from_secs(2));
        assert!(matches!(&plan.robot, RobotChoice::Sim(sim) if sim.natural_frequency_hz == 4.0));
    }

    #[test]
    fn piper_settings_come_from_the_file_and_the_flags() {
        // Defaults: the driver's.
        let plan = resolve(&parse(&["--server", "http://x:1", "--robot", "piper-sim"])).unwrap();
        assert_eq!(
            plan.robot,
            RobotChoice::PiperSim(Box::new(PiperConfig::new(PIPER_SIM_INTERFACE)))
        );
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("piper.toml");
        std::fs::write(
            &cfg,
            r#"
robot = "piper"
can = "can1"
[piper]
gripper = false
speed_rate_pct = 30
angle_factor = "deployment-314"
"#,
        )
        .unwrap();
        let plan = resolve(&parse(&[
            "--server",
            "http://x:1",
            "--config",
            cfg.to_str().unwrap(),
        ]))
        .unwrap();
        let RobotChoice::Piper(piper) = &plan.robot else {
            panic!("expected the Piper, got {:?}", plan.robot);
        };
        assert_eq!(piper.interface, "can1");
        assert!(!piper.gripper);
        assert_eq!(piper.speed_rate_pct, 30);
        assert_eq!(piper.angle_factor, AngleFactor::Deployment314);
        // Flags win over the file.
        let plan = resolve(&parse(&[
            "--server",
            "http://x:1",
            "--config",
            cfg.to_str().unwrap(),
            "--robot",
            "piper-sim",
            "--speed-rate-pct",
            "80",
            "--angle-factor",
            "true-pi",
        ]))
        .unwrap();
        let RobotChoice::PiperSim(piper) = &plan.robot else {
            panic!("expected the simulated Piper, got {:?}", plan.robot);
        };
        assert_eq!(piper.interface, PIPER_SIM_INTERFACE);
        assert!(!piper.gripper);
        assert_eq!(piper.speed_rate_pct, 80);
        assert_eq!(piper.angle_factor, AngleFactor::TruePi);
        let plan = resolve(&parse(&[
            "--server",
            "http://x:1",
            "--robot",
            "piper",
            "--can",
            "can0",
            "--no-gripper",
        ]))
        .unwrap();
        assert!(
            matches!(&plan.robot, RobotChoice::Piper(p) if !p.gripper && p.interface == "can0")
        );
        // The driver's own checks name the bad setting.
        let e = resolve(&parse(&[
            "--server",
            "http://x:1",
            "--robot",
            "piper-sim",
            "--speed-rate-pct",
            "150",
        ]))
        .unwrap_err();
        assert!(
            e.to_string().contains("speed_rate_pct 150 is above 100"),
            "{e}"
        );
    }

    #[test]
    fn piper_check_parses() {
        let cli = Cli::try_parse_from(["abp-client", "piper", "check", "--can", "can0"]).unwrap();
        assert!(
            matches!(cli.command, Command::Piper { command: PiperCommand::Check { can } } if can == "can0")
        );
    }
}
