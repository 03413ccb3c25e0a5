//! The one settings struct of `abp-client run`, its tables and its defaults: what `--help`, the TOML
//! file, the `ABP_CLIENT_*` environment and `--print-config` all speak.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::camera::preprocess::DEFAULT_JPEG_QUALITY;
use crate::control::ExecutionMode;
use crate::link::images::DEFAULT_MAX_IMAGE_AGE;
use crate::link::{BACKOFF_INITIAL, BACKOFF_MAX, DEFAULT_ACTION_RANGE_MARGIN};
use crate::merge::MergeSettings;
use crate::session::{DEFAULT_MAX_LINK_DOWN_SHARE, DEFAULT_STARTUP_TIMEOUT};
use abp_piper::{AngleFactor, PiperConfig};
use abp_robot::sim::SimConfig;

/// Environment variables with this prefix set settings: `ABP_CLIENT_RATE_HZ=50` sets `rate_hz`.
pub const ENV_PREFIX: &str = "ABP_CLIENT_";
/// Default loop rate (the published deployment).
pub const DEFAULT_RATE_HZ: f64 = 30.0;
/// Default `SCHED_FIFO` priority asked for (refused politely where the host does not allow it).
pub const DEFAULT_REALTIME_PRIORITY: u8 = 80;
/// Default interval of the live status line.
pub const DEFAULT_STATUS_INTERVAL: Duration = Duration::from_secs(1);
/// Shortest interval of the live status line (0 turns it off).
pub const MIN_STATUS_INTERVAL: Duration = Duration::from_millis(100);
/// Longest interval of the live status line.
pub const MAX_STATUS_INTERVAL: Duration = Duration::from_secs(3600);

/// Robot driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize, Default)]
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize, Default)]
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

impl From<AngleFactor> for AngleFactorArg {
    fn from(factor: AngleFactor) -> Self {
        match factor {
            AngleFactor::TruePi => Self::TruePi,
            AngleFactor::Deployment314 => Self::Deployment314,
        }
    }
}

/// One `[[schedule]]` entry: at `at_s` the goal and/or other extras change (`--goal-at` adds one).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleEntry {
    /// When, seconds since the start.
    pub at_s: f64,
    /// New goal.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal: Option<Vec<f32>>,
    /// Other extras.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub extras: Option<BTreeMap<String, Vec<f32>>>,
}

/// How camera images go on the wire (`image_encoding`, and per `[[camera]]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncodingArg {
    /// JPEG at `jpeg_quality` (MJPEG from a camera of the right size passes through unchanged).
    #[default]
    Jpeg,
    /// Raw RGB8, exact and 3 bytes a pixel: for a server on the same machine.
    Rgb8,
}

/// One `[[camera]]` table (`--camera NAME=SOURCE` adds or replaces one).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSettings {
    /// The model's camera name (its spec's `cameras[].name`).
    pub name: String,
    /// Where frames come from: `v4l2:/dev/videoN[:WxH@FPS]`, `replay:DIR[@FPS]` or `sim`.
    pub source: String,
    /// This camera's wire encoding; unset: `image_encoding`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoding: Option<ImageEncodingArg>,
    /// This camera's JPEG quality; unset: `jpeg_quality`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub jpeg_quality: Option<u8>,
}

/// `[piper]`: the Piper driver's settings a robot PC may change (`robot = "piper"` and
/// `"piper-sim"`); the defaults are the driver's own (`PiperConfig::new`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PiperSettings {
    /// Whether a gripper is fitted (enabled, commanded, its feedback checked).
    pub gripper: bool,
    /// 0x151 speed rate, 0..=100 %.
    pub speed_rate_pct: u8,
    /// Command angle factor, "true-pi" or "deployment-314".
    pub angle_factor: AngleFactorArg,
}

impl Default for PiperSettings {
    /// The driver's defaults.
    fn default() -> Self {
        let driver = PiperConfig::new("");
        Self {
            gripper: driver.gripper,
            speed_rate_pct: driver.speed_rate_pct,
            angle_factor: driver.angle_factor.into(),
        }
    }
}

/// Every setting of `abp-client run`, merged from defaults < `--config` file < `ABP_CLIENT_*` <
/// flags (see `abp_config`), then the flags that are not plain overrides (`--merge`, `--merge-set`,
/// `--goal`, `--extra`, `--goal-at`) folded in; [`crate::config::resolve`] checks it. The keys are
/// the TOML keys; client/README.md has the table with their flags and variables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSettings {
    /// Policy server URL(s), comma-separated; required (no default).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server: Option<String>,
    /// Robot driver.
    pub robot: RobotKind,
    /// SocketCAN interface of `robot = "piper"`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub can: Option<String>,
    /// Control loop rate, Hz.
    pub rate_hz: f64,
    /// Execution mode.
    pub mode: ExecutionMode,
    /// Run length, s; unset: until stopped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// The model's `goal` extra (beats `[extras]`, loses to `extras_file`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub goal: Option<Vec<f32>>,
    /// JSON object of extras, `{"name": [values...]}` (beats `[extras]` and `goal`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub extras_file: Option<PathBuf>,
    /// CSV file of every tick.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
    /// JSON run report file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub report: Option<PathBuf>,
    /// Prometheus metrics address (`GET /metrics` during the run); unset: no endpoint.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metrics: Option<SocketAddr>,
    /// Sync mode: steps per chunk; unset: half the model's horizon.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub execute_horizon: Option<usize>,
    /// `SCHED_FIFO` priority of the control thread, 1..=99; 0: normal priority.
    pub realtime_priority: u8,
    /// Seed base of the requests' noise; unset: unseeded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Denoising steps per request; unset: the model's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps: Option<u32>,
    /// Seconds to wait for the server at start-up.
    pub startup_timeout_s: f64,
    /// Control points beyond the model's action range widened by this many range widths are refused.
    pub action_range_margin: f64,
    /// A run held without a plan for more than this share of its ticks fails (1: never).
    pub max_link_down_share: f64,
    /// First reconnect delay, ms.
    pub backoff_initial_ms: u64,
    /// Longest reconnect delay, ms.
    pub backoff_max_ms: u64,
    /// Live status line interval, s (0: off).
    pub status_interval_s: f64,
    /// CA certificate (PEM) of the server's certificate; needed for https:// servers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate chain (PEM) for mutual TLS, with `tls_key`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_cert: Option<PathBuf>,
    /// Client private key (PEM) for mutual TLS, with `tls_cert`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_key: Option<PathBuf>,
    /// Bearer token file sent with every call.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token_file: Option<PathBuf>,
    /// Wire encoding of camera images.
    pub image_encoding: ImageEncodingArg,
    /// JPEG quality of camera images, 1..=100.
    pub jpeg_quality: u8,
    /// An observation whose image is older than this at its tick is not sent, ms.
    pub max_image_age_ms: u64,
    /// Directory the frames sent to the policy are written to, by tick.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record_frames: Option<PathBuf>,
    /// Rerun recording (`.rrd`) of the run (needs the `rerun` cargo feature).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rerun: Option<PathBuf>,
    /// Rerun viewer to stream the run to, e.g. `rerun+http://127.0.0.1:9876/proxy` (needs the
    /// `rerun` cargo feature).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rerun_connect: Option<String>,
    /// `[merge]`: `mode = "<name>"` plus that mode's keys (see `--merge-set`).
    pub merge: MergeSettings,
    /// `[extras]`: extra tensors by name, flattened row-major (lowest precedence).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub extras: BTreeMap<String, Vec<f32>>,
    /// `[[schedule]]`: goal and extras changes during the run.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub schedule: Vec<ScheduleEntry>,
    /// `[[camera]]`: the cameras by the model's camera names.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub camera: Vec<CameraSettings>,
    /// `[sim]`: the simulated arm.
    pub sim: SimConfig,
    /// `[piper]`: the Piper driver.
    pub piper: PiperSettings,
}

impl Default for RunSettings {
    /// The `DEFAULT_*` constants and the driver's and link's defaults: what `run` does when nothing
    /// is configured.
    fn default() -> Self {
        Self {
            server: None,
            robot: RobotKind::default(),
            can: None,
            rate_hz: DEFAULT_RATE_HZ,
            mode: ExecutionMode::default(),
            duration_s: None,
            goal: None,
            extras_file: None,
            record: None,
            report: None,
            metrics: None,
            execute_horizon: None,
            realtime_priority: DEFAULT_REALTIME_PRIORITY,
            seed: None,
            steps: None,
            startup_timeout_s: DEFAULT_STARTUP_TIMEOUT.as_secs_f64(),
            action_range_margin: DEFAULT_ACTION_RANGE_MARGIN,
            max_link_down_share: DEFAULT_MAX_LINK_DOWN_SHARE,
            backoff_initial_ms: millis(BACKOFF_INITIAL),
            backoff_max_ms: millis(BACKOFF_MAX),
            status_interval_s: DEFAULT_STATUS_INTERVAL.as_secs_f64(),
            tls_ca: None,
            tls_cert: None,
            tls_key: None,
            token_file: None,
            image_encoding: ImageEncodingArg::default(),
            jpeg_quality: DEFAULT_JPEG_QUALITY,
            max_image_age_ms: millis(DEFAULT_MAX_IMAGE_AGE),
            record_frames: None,
            rerun: None,
            rerun_connect: None,
            merge: MergeSettings::default(),
            extras: BTreeMap::new(),
            schedule: Vec::new(),
            camera: Vec::new(),
            sim: SimConfig::default(),
            piper: PiperSettings::default(),
        }
    }
}

/// A delay as whole milliseconds (the backoff constants are whole milliseconds).
fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}
