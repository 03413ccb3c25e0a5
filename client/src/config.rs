//! Configuration of `abp-client run`: one [`RunSettings`] struct merged from defaults < `--config`
//! TOML file < `ABP_CLIENT_*` environment < flags by `abp_config`, then checked into the
//! [`RunPlan`] (a [`SessionConfig`](crate::SessionConfig) and a robot choice) the run uses.
//!
//! - here: the command line ([`Cli`], [`RunArgs`]: one flag per key that has one, each `None` unless
//!   given) and [`RunArgs::settings`], the merge plus the flags that are not plain overrides.
//! - `settings`: the keys, their defaults (`DEFAULT_*`) and tables (`[piper]`, `[[schedule]]`).
//! - `special`: those flags folded in. Extras, lowest precedence first: `[extras]`, `goal`, the
//!   `extras_file` JSON object `{"name": [values...]}`, `--extra NAME=V,...`, `--goal`; `--goal-at
//!   T=V,...` adds `[[schedule]]` entries; `--merge MODE` keeps the lower layers' `[merge]` keys only
//!   when they name the same mode, then each `--merge-set KEY=VALUE` applies on top.
//! - `plan`: [`resolve`], the checks and derived values, and the robot choice.
//! - `output`: [`check_writable`], the files the run writes, checked before it starts.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use serde::Serialize;

use crate::control::ExecutionMode;
use crate::link::transport_flags::TransportArgs;
use crate::merge::MergeMode;

mod output;
mod plan;
mod settings;
mod special;
#[cfg(test)]
mod tests;

pub use output::check_writable;
pub use plan::{PIPER_SIM_INTERFACE, RobotChoice, RunPlan, resolve};
pub use settings::{
    AngleFactorArg, CameraSettings, DEFAULT_RATE_HZ, DEFAULT_REALTIME_PRIORITY,
    DEFAULT_STATUS_INTERVAL, ENV_PREFIX, ImageEncodingArg, MAX_STATUS_INTERVAL,
    MIN_STATUS_INTERVAL, PiperSettings, RobotKind, RunSettings, ScheduleEntry,
};

/// Name of the extra that `--goal` sets.
pub const GOAL_EXTRA: &str = "goal";

/// Why the configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A layer could not be read or merged (the message names the file, variable or flag).
    #[error(transparent)]
    Load(#[from] abp_config::ConfigError),
    /// The extras file could not be read (its error names the file and the cause).
    #[error("extras file: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: abp_files::FileError,
    },
    /// The extras JSON file is invalid.
    #[error("extras file {path}: {message}")]
    ExtrasFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A file the run writes cannot be opened for writing.
    #[error("{what} {}: cannot be written: {source}", path.display())]
    Unwritable {
        /// The setting (`record`, `report`).
        what: String,
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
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
    /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
    #[arg(long, value_enum, default_value_t, global = true)]
    pub log_format: abp_logging::LogFormat,
}

impl Cli {
    /// Parses the process's arguments, `run --help` showing every default from
    /// `RunSettings::default()`; exits on `--help`, `--version` or a usage error.
    pub fn parse_documented() -> Self {
        abp_config::parse_with(document_run_defaults)
    }

    /// [`Cli::parse_documented`] from `args` (the first is the binary name).
    ///
    /// # Errors
    /// clap's error, which is also what `--help` returns (its text is the help).
    pub fn try_parse_documented<I, T>(args: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        abp_config::try_parse_with(args, document_run_defaults)
    }
}

/// `cmd` with `[default: X]` on each `run` flag, from [`RunSettings::default()`].
fn document_run_defaults(cmd: clap::Command) -> clap::Command {
    cmd.mut_subcommand("run", abp_config::document_defaults::<RunSettings>)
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

/// Skips a switch that was not given, so that it does not override the layers below.
fn is_false(b: &bool) -> bool {
    !*b
}

/// Flags of `abp-client run`: one per [`RunSettings`] key that has one (named as the key, or
/// mapped onto it: `--rate` is `rate_hz`, `--speed-rate-pct` is `piper.speed_rate_pct`), each
/// serialized into the flags layer only when given; `--merge`, `--merge-set`, `--goal`, `--extra` and
/// `--goal-at` are folded in afterwards (not plain overrides); `--config` and `--print-config` are
/// not keys. The tuning keys `backoff_initial_ms`, `backoff_max_ms` and most of `[sim]` are file or
/// environment only.
#[derive(Debug, Clone, Default, Args, Serialize)]
#[command(
    after_help = "Every key can also be set in the --config file (snake_case, e.g. rate_hz) or as an \
                  ABP_CLIENT_<KEY> environment variable (ABP_CLIENT_RATE_HZ); flags win over the \
                  environment, which wins over the file, which wins over the defaults."
)]
pub struct RunArgs {
    /// TOML configuration file; the environment and flags win over it.
    #[arg(long, value_name = "FILE")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Print the effective configuration (all layers merged) as TOML and exit (1 if it fails the
    /// start-up checks).
    #[arg(long)]
    #[serde(skip)]
    pub print_config: bool,
    /// Policy server URL, e.g. http://127.0.0.1:50051 (several replicas: comma-separated).
    #[arg(long, value_name = "URL")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server: Option<String>,
    /// Robot driver.
    #[arg(long, value_enum)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot: Option<RobotKind>,
    /// SocketCAN interface for `--robot piper`.
    #[arg(long, value_name = "IFACE")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub can: Option<String>,
    /// Piper driver flags (`[piper]`).
    #[command(flatten)]
    #[serde(skip_serializing_if = "PiperFlags::is_empty")]
    pub piper: PiperFlags,
    /// Control loop rate, Hz.
    #[arg(long = "rate", value_name = "HZ")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    /// How a new chunk takes over; the lower layers' `[merge]` keys apply when they name the same mode.
    #[arg(long, value_enum, id = "merge.mode", value_name = "MODE")]
    #[serde(skip)]
    pub merge: Option<MergeMode>,
    /// One setting of the merge mode, KEY=VALUE (TOML value), repeatable: `window_steps=4` (fusion),
    /// `decay=0.05` (ensemble), `n_free=3` or `last_point_weight=0.1` (ccr; default: the model's).
    #[arg(long = "merge-set", value_name = "KEY=VALUE")]
    #[serde(skip)]
    pub merge_set: Vec<String>,
    /// Execution mode.
    #[arg(long, value_enum)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mode: Option<ExecutionMode>,
    /// Run length in seconds (default: until Ctrl-C).
    #[arg(long = "duration", value_name = "S")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Goal sent as the model's `goal` extra: comma-separated action values (beats every other extra).
    #[arg(long, allow_hyphen_values = true, value_name = "V,V,...")]
    #[serde(skip)]
    pub goal: Option<String>,
    /// Goal change during the run: T=V,V,... (seconds since the start); repeatable.
    #[arg(long = "goal-at", allow_hyphen_values = true, value_name = "T=V,V,...")]
    #[serde(skip)]
    pub goal_at: Vec<String>,
    /// Any extra tensor: NAME=V,V,... (flattened row-major); repeatable.
    #[arg(
        long = "extra",
        allow_hyphen_values = true,
        value_name = "NAME=V,V,..."
    )]
    #[serde(skip)]
    pub extra: Vec<String>,
    /// JSON object of extras, {"name": [values...]}.
    #[arg(long, value_name = "FILE")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub extras_file: Option<PathBuf>,
    /// Write every tick to this CSV file.
    #[arg(long, value_name = "FILE")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
    /// A camera of the model and its source: `NAME=v4l2:/dev/videoN[:WxH@FPS]`, `NAME=replay:DIR[@FPS]`
    /// or `NAME=sim`; repeatable (adds or replaces the `[[camera]]` table of that name).
    #[arg(long = "camera", value_name = "NAME=SOURCE")]
    #[serde(skip)]
    pub camera: Vec<String>,
    /// Wire encoding of camera images (rgb8: exact, for a server on this machine).
    #[arg(long, value_enum)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_encoding: Option<ImageEncodingArg>,
    /// JPEG quality of camera images, 1..=100.
    #[arg(long, value_name = "Q")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub jpeg_quality: Option<u8>,
    /// An observation whose image is older than this at its tick is not sent (the arm finishes its
    /// plan and holds), ms.
    #[arg(long = "max-image-age", value_name = "MS")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_image_age_ms: Option<u64>,
    /// Write the frames sent to the policy, by tick, to this (new or empty) directory.
    #[arg(long, value_name = "DIR")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record_frames: Option<PathBuf>,
    /// Write a Rerun recording of the run (joints, plans, chunks before and after CCR, events,
    /// camera frames) to this .rrd file; needs a build with `--features rerun`.
    #[arg(long, value_name = "FILE.rrd")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rerun: Option<PathBuf>,
    /// Stream the Rerun recording live to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy (`rerun`
    /// started first); needs a build with `--features rerun`.
    #[arg(long, value_name = "URL")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rerun_connect: Option<String>,
    /// Write the run report to this JSON file.
    #[arg(long, value_name = "FILE")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub report: Option<PathBuf>,
    /// Serve Prometheus metrics of the run at http://ADDR/metrics (e.g. 127.0.0.1:9465; port 0
    /// picks one, announced on stdout).
    #[arg(long, value_name = "ADDR")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metrics: Option<std::net::SocketAddr>,
    /// Sync mode: steps executed per chunk (default: half the model's horizon).
    #[arg(long, value_name = "N")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub execute_horizon: Option<usize>,
    /// SCHED_FIFO priority of the control thread, 1..=99; 0 = normal priority.
    #[arg(long, value_name = "P")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub realtime_priority: Option<u8>,
    /// Seed base of the requests' noise (request id is added).
    #[arg(long, value_name = "N")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Denoising steps per request (default: the model's).
    #[arg(long, value_name = "K")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps: Option<u32>,
    /// Simulated arm flags (`[sim]`).
    #[command(flatten)]
    #[serde(skip_serializing_if = "SimFlags::is_empty")]
    pub sim: SimFlags,
    /// How long to wait for the server at start-up, s.
    #[arg(long = "startup-timeout", value_name = "S")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub startup_timeout_s: Option<f64>,
    /// Refuse control points beyond the model's action range widened by this many range widths on
    /// either side.
    #[arg(long, value_name = "W")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_range_margin: Option<f64>,
    /// Fail the run (exit 1) when the arm held without a plan from the link (before the first plan,
    /// or starved) for more than this share of its ticks; 1 = never.
    #[arg(long, value_name = "SHARE")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_link_down_share: Option<f64>,
    /// Live status line interval, s (0 = off).
    #[arg(long = "status-interval", value_name = "S")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub status_interval_s: Option<f64>,
    /// TLS and bearer token (keys `tls_ca`, `tls_cert`, `tls_key`, `token_file`).
    #[command(flatten)]
    #[serde(flatten)]
    pub transport: TransportArgs,
}

/// The `[piper]` flags of `run` (their ids are the dotted keys, so `--help` shows the defaults).
#[derive(Debug, Clone, Default, Args, Serialize)]
pub struct PiperFlags {
    /// Piper without a gripper: not enabled, not commanded, its feedback not checked (`gripper = false`).
    #[arg(long = "no-gripper")]
    #[serde(
        rename = "gripper",
        skip_serializing_if = "is_false",
        serialize_with = "serialize_negated"
    )]
    pub no_gripper: bool,
    /// Piper speed rate (0x151), 0..=100 %.
    #[arg(
        long = "speed-rate-pct",
        id = "piper.speed_rate_pct",
        value_name = "PCT"
    )]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speed_rate_pct: Option<u8>,
    /// Piper command angle factor.
    #[arg(
        long = "angle-factor",
        id = "piper.angle_factor",
        value_enum,
        value_name = "FACTOR"
    )]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub angle_factor: Option<AngleFactorArg>,
}

impl PiperFlags {
    /// Whether none was given (the flags layer then has no `piper` table).
    pub fn is_empty(&self) -> bool {
        !self.no_gripper && self.speed_rate_pct.is_none() && self.angle_factor.is_none()
    }
}

/// `--no-gripper` as the value of `gripper`.
fn serialize_negated<S: serde::Serializer>(b: &bool, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_bool(!*b)
}

/// The `[sim]` flags of `run`.
#[derive(Debug, Clone, Default, Args, Serialize)]
pub struct SimFlags {
    /// Seed of the simulated arm's measurement noise.
    #[arg(long = "sim-seed", id = "sim.seed", value_name = "N")]
    #[serde(rename = "seed", skip_serializing_if = "Option::is_none")]
    pub sim_seed: Option<u64>,
    /// Standard deviation of the simulated joint noise, rad.
    #[arg(long = "sim-noise", id = "sim.joint_noise_rad", value_name = "RAD")]
    #[serde(rename = "joint_noise_rad", skip_serializing_if = "Option::is_none")]
    pub sim_noise: Option<f64>,
}

impl SimFlags {
    /// Whether none was given (the flags layer then has no `sim` table).
    pub fn is_empty(&self) -> bool {
        self.sim_seed.is_none() && self.sim_noise.is_none()
    }
}

impl RunArgs {
    /// The layers these flags name (the `--config` file, the process's `ABP_CLIENT_*` variables,
    /// the flags themselves) over the defaults.
    pub fn loader(&self) -> abp_config::Loader {
        abp_config::Loader::new(ENV_PREFIX)
            .file(self.config.as_deref())
            .flags(self)
    }

    /// The effective settings: [`RunArgs::loader`]'s merge with the special flags folded in.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file, variable or flag at fault.
    pub fn settings(&self) -> Result<RunSettings, ConfigError> {
        self.settings_from(self.loader())
    }

    /// As [`RunArgs::settings`], from `loader`'s layers (tests pass their own environment).
    ///
    /// # Errors
    /// As [`RunArgs::settings`].
    pub fn settings_from(&self, loader: abp_config::Loader) -> Result<RunSettings, ConfigError> {
        special::fold(self, loader.load()?)
    }
}
