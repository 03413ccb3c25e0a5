//! [`SessionConfig`]: everything a session needs, resolved from file and flags, with the defaults of
//! a session against a local server.

use std::path::PathBuf;
use std::time::Duration;

use super::{
    DEFAULT_MAX_LINK_DOWN_SHARE, DEFAULT_RATE_HZ, DEFAULT_SERVER, DEFAULT_STARTUP_TIMEOUT,
};
use crate::camera::{CameraConfig, OutputEncoding};
use crate::control::ExecutionMode;
use crate::link::extras::ExtrasSchedule;
use crate::link::images::DEFAULT_MAX_IMAGE_AGE;
use crate::merge::MergeSettings;
use crate::telemetry::RerunConfig;

/// Everything a session needs, resolved from file and flags.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    /// Server URL.
    pub server: String,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Execution mode.
    pub mode: ExecutionMode,
    /// Merge mode with its settings.
    pub merge: MergeSettings,
    /// Run length (`None`: until stopped).
    pub duration: Option<Duration>,
    /// Extras and their schedule.
    pub extras: ExtrasSchedule,
    /// CSV file for every tick.
    pub record_csv: Option<PathBuf>,
    /// Sync mode: steps per chunk (`None`: half the model's horizon).
    pub execute_horizon: Option<usize>,
    /// `SCHED_FIFO` priority to ask for.
    pub realtime_priority: Option<u8>,
    /// Seed base for request noise.
    pub seed: Option<u64>,
    /// New noise per request, or one repeated (`crate::link::noise`).
    pub noise: crate::link::noise::RequestNoise,
    /// Denoising steps per request.
    pub steps: Option<u32>,
    /// First reconnect delay.
    pub backoff_initial: Duration,
    /// Longest reconnect delay.
    pub backoff_max: Duration,
    /// How long to wait for the server at start-up.
    pub startup_timeout: Duration,
    /// Control points beyond the model's action range widened by this many range widths are refused.
    pub action_range_margin: f64,
    /// Async mode: honour the server's advised interval between requests (server-advised pacing,
    /// `crate::link::pacing`); `false` asks as often as before whatever the server advises.
    pub server_pacing: bool,
    /// A run whose share of ticks held without a plan from the link (waiting for the first plan, or
    /// starved) exceeds this fails (non-zero exit, `error` in the report); 1 never fails on it.
    pub max_link_down_share: f64,
    /// The cameras, by the model's camera names.
    pub cameras: Vec<CameraConfig>,
    /// How images go on the wire unless a camera says otherwise.
    pub image_encoding: OutputEncoding,
    /// An observation whose image is older than this at its tick is not sent.
    pub max_image_age: Duration,
    /// Directory the frames sent are written to, by tick.
    pub record_frames: Option<PathBuf>,
    /// The Rerun recording of the run (none by default; needs the `rerun` cargo feature).
    pub rerun: RerunConfig,
}

impl Default for SessionConfig {
    /// A session against a server on this machine's default port, at 30 Hz, async with CCR, until
    /// stopped, at normal priority, with the link's default backoff and the shared defaults of the
    /// range check and the link-down share; callers set `server` and what they need on top.
    fn default() -> Self {
        Self {
            server: DEFAULT_SERVER.to_owned(),
            rate_hz: DEFAULT_RATE_HZ,
            mode: ExecutionMode::default(),
            merge: MergeSettings::default(),
            duration: None,
            extras: ExtrasSchedule::default(),
            record_csv: None,
            execute_horizon: None,
            realtime_priority: None,
            seed: None,
            noise: crate::link::noise::RequestNoise::Fresh,
            steps: None,
            backoff_initial: crate::link::BACKOFF_INITIAL,
            backoff_max: crate::link::BACKOFF_MAX,
            startup_timeout: DEFAULT_STARTUP_TIMEOUT,
            action_range_margin: crate::link::DEFAULT_ACTION_RANGE_MARGIN,
            server_pacing: true,
            max_link_down_share: DEFAULT_MAX_LINK_DOWN_SHARE,
            cameras: Vec::new(),
            image_encoding: OutputEncoding::Jpeg {
                quality: crate::camera::preprocess::DEFAULT_JPEG_QUALITY,
            },
            max_image_age: DEFAULT_MAX_IMAGE_AGE,
            record_frames: None,
            rerun: RerunConfig::default(),
        }
    }
}
