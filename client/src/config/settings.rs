//! The one settings struct of `abp-client run`, its tables and its defaults: what `--help`, the TOML
//! file, the `ABP_CLIENT_*` environment and `--print-config` all speak.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, ValueEnum};
use serde::{Deserialize, Serialize};

use super::drivers::RobotKind;

use crate::camera::preprocess::DEFAULT_JPEG_QUALITY;
use crate::control::ExecutionMode;
use crate::link::images::DEFAULT_MAX_IMAGE_AGE;
use crate::link::noise::RequestNoise;
use crate::link::transport_flags::TransportArgs;
use crate::link::{BACKOFF_INITIAL, BACKOFF_MAX, DEFAULT_ACTION_RANGE_MARGIN};
use crate::merge::MergeMode;
use crate::merge::MergeSettings;
pub use crate::session::DEFAULT_RATE_HZ;
use crate::session::{DEFAULT_MAX_LINK_DOWN_SHARE, DEFAULT_STARTUP_TIMEOUT};
use abp_piper::settings::{PiperFlags, PiperSettings};
use abp_robot::sim::SimConfig;

/// Environment variables with this prefix set settings: `ABP_CLIENT_RATE_HZ=50` sets `rate_hz`.
pub const ENV_PREFIX: &str = "ABP_CLIENT_";
/// Default `SCHED_FIFO` priority asked for (refused politely where the host does not allow it).
pub const DEFAULT_REALTIME_PRIORITY: u8 = 80;
/// Default interval of the live status line.
pub const DEFAULT_STATUS_INTERVAL: Duration = Duration::from_secs(1);
/// Shortest interval of the live status line (0 turns it off).
pub const MIN_STATUS_INTERVAL: Duration = Duration::from_millis(100);
/// Longest interval of the live status line.
pub const MAX_STATUS_INTERVAL: Duration = Duration::from_secs(3600);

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

abp_config::settings! {
    /// Every setting of `abp-client run`, merged from defaults < `--config` file < `ABP_CLIENT_*` <
    /// flags (see `abp_config`), then the flags that are not plain overrides (`--merge`, `--merge-set`,
    /// `--goal`, `--extra`, `--goal-at`) folded in; [`crate::config::resolve`] checks it. The keys are
    /// the TOML keys; client/README.md has the table with their flags and variables.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    pub struct RunSettings;

    /// Flags of `abp-client run`: one per [`RunSettings`] key that has one (named as the key, or
    /// mapped onto it: `--rate` is `rate_hz`, `--speed-rate-pct` is `piper.speed_rate_pct`), each
    /// serialized into the flags layer only when given; `--merge`, `--merge-set`, `--goal`, `--extra`,
    /// `--goal-at` and `--camera` are folded in afterwards (not plain overrides); `--config` and
    /// `--print-config` are not keys. The tuning keys `backoff_initial_ms`, `backoff_max_ms` and most
    /// of `[sim]` are file or environment only.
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
    }

    keys {
        /// Policy server URL(s), comma-separated; required (no default).
        server?: String => flag {
            /// Policy server URL, e.g. http://127.0.0.1:50051 (several replicas: comma-separated).
            #[arg(long, value_name = "URL")]
        };
        /// Robot driver.
        robot: RobotKind = RobotKind::default() => flag {
            /// Robot driver.
            #[arg(long, value_enum)]
        };
        /// SocketCAN interface of `robot = "piper"`.
        can?: String => flag {
            /// SocketCAN interface for `--robot piper`.
            #[arg(long, value_name = "IFACE")]
        };
        /// Control loop rate, Hz.
        rate_hz: f64 = DEFAULT_RATE_HZ => flag {
            /// Control loop rate, Hz.
            #[arg(long = "rate", value_name = "HZ")]
        };
        /// Execution mode.
        mode: ExecutionMode = ExecutionMode::default() => flag {
            /// Execution mode.
            #[arg(long, value_enum)]
        };
        /// Run length, s; unset: until stopped.
        duration_s?: f64 => flag {
            /// Run length in seconds (default: until Ctrl-C).
            #[arg(long = "duration", value_name = "S")]
        };
        /// The model's `goal` extra (beats `[extras]`, loses to `extras_file`).
        goal?: Vec<f32>;
        /// JSON object of extras, `{"name": [values...]}` (beats `[extras]` and `goal`).
        extras_file?: PathBuf => flag {
            /// JSON object of extras, {"name": [values...]}.
            #[arg(long, value_name = "FILE")]
        };
        /// CSV file of every tick.
        record?: PathBuf => flag {
            /// Write every tick to this CSV file.
            #[arg(long, value_name = "FILE")]
        };
        /// JSON run report file.
        report?: PathBuf => flag {
            /// Write the run report to this JSON file.
            #[arg(long, value_name = "FILE")]
        };
        /// Prometheus metrics address (`GET /metrics` during the run); unset: no endpoint.
        metrics?: SocketAddr => flag {
            /// Serve Prometheus metrics of the run at http://ADDR/metrics (e.g. 127.0.0.1:9465; port 0
            /// picks one, announced on stdout).
            #[arg(long, value_name = "ADDR")]
        };
        /// Sync mode: steps per chunk; unset: half the model's horizon.
        execute_horizon?: usize => flag {
            /// Sync mode: steps executed per chunk (default: half the model's horizon).
            #[arg(long, value_name = "N")]
        };
        /// `SCHED_FIFO` priority of the control thread, 1..=99; 0: normal priority.
        realtime_priority: u8 = DEFAULT_REALTIME_PRIORITY => flag {
            /// SCHED_FIFO priority of the control thread, 1..=99; 0 = normal priority.
            #[arg(long, value_name = "P")]
        };
        /// Seed base of the requests' noise; unset: unseeded.
        seed?: u64 => flag {
            /// Seed base of the requests' noise (request id is added).
            #[arg(long, value_name = "N")]
        };
        /// New noise per request (`fresh`) or the same noise for every request (`repeat`).
        noise: RequestNoise = RequestNoise::default() => flag {
            /// Noise of each request: fresh (seed + request id, as the paper samples) or repeat (the
            /// seed base, or 0, every time: chunks asked a tick apart differ only as their observations do).
            #[arg(long, value_enum)]
        };
        /// Denoising steps per request; unset: the model's.
        steps?: u32 => flag {
            /// Denoising steps per request (default: the model's).
            #[arg(long, value_name = "K")]
        };
        /// Seconds to wait for the server at start-up.
        startup_timeout_s: f64 = DEFAULT_STARTUP_TIMEOUT.as_secs_f64() => flag {
            /// How long to wait for the server at start-up, s.
            #[arg(long = "startup-timeout", value_name = "S")]
        };
        /// Control points beyond the model's action range widened by this many range widths are refused.
        action_range_margin: f64 = DEFAULT_ACTION_RANGE_MARGIN => flag {
            /// Refuse control points beyond the model's action range widened by this many range widths on
            /// either side.
            #[arg(long, value_name = "W")]
        };
        /// Async mode: honour the server's advised interval between requests (server-advised pacing).
        server_pacing: bool = true => flag {
            /// Async mode: honour the chunk interval the server advises under load (true/false): wait at
            /// least that long between requests, never so long that the plan runs out first. false asks
            /// as soon as a chunk arrives whatever the server advises.
            #[arg(long, value_name = "BOOL")]
        };
        /// A run held without a plan for more than this share of its ticks fails (1: never).
        max_link_down_share: f64 = DEFAULT_MAX_LINK_DOWN_SHARE => flag {
            /// Fail the run (exit 1) when the arm held without a plan from the link (before the first plan,
            /// or starved) for more than this share of its ticks; 1 = never.
            #[arg(long, value_name = "SHARE")]
        };
        /// First reconnect delay, ms.
        backoff_initial_ms: u64 = millis(BACKOFF_INITIAL);
        /// Longest reconnect delay, ms.
        backoff_max_ms: u64 = millis(BACKOFF_MAX);
        /// Live status line interval, s (0: off).
        status_interval_s: f64 = DEFAULT_STATUS_INTERVAL.as_secs_f64() => flag {
            /// Live status line interval, s (0 = off).
            #[arg(long = "status-interval", value_name = "S")]
        };
        /// CA certificate (PEM) of the server's certificate; needed for https:// servers.
        tls_ca?: PathBuf;
        /// Client certificate chain (PEM) for mutual TLS, with `tls_key`.
        tls_cert?: PathBuf;
        /// Client private key (PEM) for mutual TLS, with `tls_cert`.
        tls_key?: PathBuf;
        /// Bearer token file sent with every call.
        token_file?: PathBuf;
        /// Wire encoding of camera images.
        image_encoding: ImageEncodingArg = ImageEncodingArg::default() => flag {
            /// Wire encoding of camera images (rgb8: exact, for a server on this machine).
            #[arg(long, value_enum)]
        };
        /// JPEG quality of camera images, 1..=100.
        jpeg_quality: u8 = DEFAULT_JPEG_QUALITY => flag {
            /// JPEG quality of camera images, 1..=100.
            #[arg(long, value_name = "Q")]
        };
        /// An observation whose image is older than this at its tick is not sent, ms.
        max_image_age_ms: u64 = millis(DEFAULT_MAX_IMAGE_AGE) => flag {
            /// An observation whose image is older than this at its tick is not sent (the arm finishes its
            /// plan and holds), ms.
            #[arg(long = "max-image-age", value_name = "MS")]
        };
        /// Directory the frames sent to the policy are written to, by tick.
        record_frames?: PathBuf => flag {
            /// Write the frames sent to the policy, by tick, to this (new or empty) directory.
            #[arg(long, value_name = "DIR")]
        };
        /// Rerun recording (`.rrd`) of the run (needs the `rerun` cargo feature).
        rerun?: PathBuf => flag {
            /// Write a Rerun recording of the run (joints, plans, chunks before and after CCR, events,
            /// camera frames) to this .rrd file; needs a build with `--features rerun`.
            #[arg(long, value_name = "FILE.rrd")]
        };
        /// Rerun viewer to stream the run to, e.g. `rerun+http://127.0.0.1:9876/proxy` (needs the
        /// `rerun` cargo feature).
        rerun_connect?: String => flag {
            /// Stream the Rerun recording live to a viewer, e.g. rerun+http://127.0.0.1:9876/proxy (`rerun`
            /// started first); needs a build with `--features rerun`.
            #[arg(long, value_name = "URL")]
        };
        /// `[merge]`: `mode = "<name>"` plus that mode's keys (see `--merge-set`).
        merge: MergeSettings = MergeSettings::default();
        /// `[extras]`: extra tensors by name, flattened row-major (lowest precedence).
        #[serde(skip_serializing_if = "BTreeMap::is_empty")]
        extras: BTreeMap<String, Vec<f32>> = BTreeMap::new();
        /// `[[schedule]]`: goal and extras changes during the run.
        #[serde(skip_serializing_if = "Vec::is_empty")]
        schedule: Vec<ScheduleEntry> = Vec::new();
        /// `[[camera]]`: the cameras by the model's camera names.
        #[serde(skip_serializing_if = "Vec::is_empty")]
        camera: Vec<CameraSettings> = Vec::new();
        /// `[sim]`: the simulated arm.
        sim: SimConfig = SimConfig::default() => flags(SimFlags) {
            /// Simulated arm flags (`[sim]`).
        };
        /// `[piper]`: the Piper driver.
        piper: PiperSettings = PiperSettings::default() => flags(PiperFlags) {
            /// Piper driver flags (`[piper]`).
        };
    }

    then {
        /// How a new chunk takes over; the lower layers' `[merge]` keys apply when they name the same mode.
        #[arg(long, value_enum, id = "merge.mode", value_name = "MODE")]
        #[serde(skip)]
        pub merge: Option<MergeMode>,
        /// One setting of the merge mode, KEY=VALUE (TOML value), repeatable: `window_steps=4` (fusion),
        /// `decay=0.05` (ensemble), `n_free=3` or `last_point_weight=0.1` (ccr; default: the model's).
        #[arg(long = "merge-set", value_name = "KEY=VALUE")]
        #[serde(skip)]
        pub merge_set: Vec<String>,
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
        /// A camera of the model and its source: `NAME=v4l2:/dev/videoN[:WxH@FPS]`, `NAME=replay:DIR[@FPS]`
        /// or `NAME=sim`; repeatable (adds or replaces the `[[camera]]` table of that name).
        #[arg(long = "camera", value_name = "NAME=SOURCE")]
        #[serde(skip)]
        pub camera: Vec<String>,
        /// TLS and bearer token (keys `tls_ca`, `tls_cert`, `tls_key`, `token_file`).
        #[command(flatten)]
        #[serde(flatten)]
        pub transport: TransportArgs,
    }
}

/// The `[sim]` flags of `run`.
#[derive(Debug, Clone, Default, PartialEq, Args, Serialize)]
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

/// A delay as whole milliseconds (the backoff constants are whole milliseconds).
fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}
