//! From the effective [`RunSettings`] to the [`RunPlan`] a run uses: the checks (each message names
//! the flag; the same key in the file or environment is meant too) and the derived values.

use std::path::PathBuf;
use std::time::Duration;

use super::settings::{MAX_STATUS_INTERVAL, MIN_STATUS_INTERVAL};
use super::special::{base_extras, seconds};
use super::{ConfigError, GOAL_EXTRA, ImageEncodingArg, RobotChoice, RunSettings};
use crate::camera::OutputEncoding;
use crate::link::extras::{ExtrasSchedule, ScheduledExtras};
use crate::link::transport::check_servers;
use crate::link::transport_flags::TransportArgs;
use crate::refusal::readable;
use crate::session::CameraConfig;
use crate::session::SessionConfig;
use crate::session::validate;
use crate::telemetry::RerunConfig;

/// A fully resolved `run`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunPlan {
    /// The session settings.
    pub session: SessionConfig,
    /// The robot.
    pub robot: RobotChoice,
    /// Report file.
    pub report: Option<PathBuf>,
    /// Prometheus metrics address (`None` = no endpoint).
    pub metrics: Option<std::net::SocketAddr>,
    /// Live status interval (`None` = off).
    pub status_interval: Option<Duration>,
    /// TLS and bearer-token files of the connection to the servers.
    pub transport: TransportArgs,
}

/// Checks the effective settings and builds the plan (reads the extras file, opens nothing else).
/// Every check a session start runs on its settings ([`crate::session::validate`]) runs here too, so
/// `--print-config` exits 0 only for settings the run accepts; what needs the served model
/// (`execute_horizon` and CCR's `n_free` against it, extras, cameras) or the devices and files
/// (cameras, TLS and token files, output paths) is checked when the run starts.
///
/// # Errors
/// [`ConfigError`] naming the bad setting.
pub fn resolve(s: &RunSettings) -> Result<RunPlan, ConfigError> {
    let server = s.server.clone().ok_or_else(|| {
        ConfigError::Invalid(
            "no server: give --server URL, `server` in the config file or ABP_CLIENT_SERVER"
                .to_owned(),
        )
    })?;
    // The run's own check of the list (ServerPool::new), without reading the TLS files.
    check_servers(&server, s.tls_ca.is_some()).map_err(|e| ConfigError::Invalid(e.to_string()))?;
    if s.tls_ca.is_none() && (s.tls_cert.is_some() || s.tls_key.is_some()) {
        return Err(ConfigError::Invalid(
            "tls_cert/tls_key need tls_ca (the CA that signed the server's certificate)".to_owned(),
        ));
    }
    let session = session_config(s, server)?;
    let status_interval = status_interval(s.status_interval_s)?;
    // The same checks every session start runs: what --print-config passes, the run accepts.
    validate(&session).map_err(|e| ConfigError::Invalid(e.to_string()))?;
    let robot = s.robot.plan(s)?;
    Ok(RunPlan {
        session,
        robot,
        report: s.report.clone(),
        metrics: s.metrics,
        status_interval,
        transport: TransportArgs {
            tls_ca: s.tls_ca.clone(),
            tls_cert: s.tls_cert.clone(),
            tls_key: s.tls_key.clone(),
            token_file: s.token_file.clone(),
        },
    })
}

/// The session settings of `s` against `server`, converted but not yet checked by
/// [`validate`] (the tests hand the same value to the run's check).
pub(super) fn session_config(
    s: &RunSettings,
    server: String,
) -> Result<SessionConfig, ConfigError> {
    let base = base_extras(s)?;
    let mut changes = Vec::with_capacity(s.schedule.len());
    for entry in &s.schedule {
        let mut values = entry.extras.clone().unwrap_or_default();
        if let Some(goal) = &entry.goal {
            values.insert(GOAL_EXTRA.to_owned(), goal.clone());
        }
        changes.push(ScheduledExtras {
            at: seconds("schedule at_s", entry.at_s)?,
            values,
        });
    }
    let duration = s.duration_s.map(|d| seconds("duration", d)).transpose()?;
    let startup_timeout = seconds("startup timeout", s.startup_timeout_s)?;
    Ok(SessionConfig {
        server,
        rate_hz: s.rate_hz,
        mode: s.mode,
        merge: s.merge.clone(),
        duration,
        extras: ExtrasSchedule::new(base, changes),
        record_csv: s.record.clone(),
        execute_horizon: s.execute_horizon,
        realtime_priority: (s.realtime_priority > 0).then_some(s.realtime_priority),
        seed: s.seed,
        noise: s.noise,
        steps: s.steps,
        backoff_initial: Duration::from_millis(s.backoff_initial_ms),
        backoff_max: Duration::from_millis(s.backoff_max_ms),
        startup_timeout,
        action_range_margin: s.action_range_margin,
        server_pacing: s.server_pacing,
        max_link_down_share: s.max_link_down_share,
        cameras: cameras(s)?,
        image_encoding: encoding("image_encoding", s.image_encoding, s.jpeg_quality)?,
        max_image_age: Duration::from_millis(s.max_image_age_ms),
        record_frames: s.record_frames.clone(),
        rerun: RerunConfig {
            file: s.rerun.clone(),
            connect: s.rerun_connect.clone(),
            ..RerunConfig::default()
        },
    })
}

/// The live status interval of `status_interval_s`: 0 is off, anything else finite in
/// `[MIN_STATUS_INTERVAL, MAX_STATUS_INTERVAL]` (1e-9 s wrote megabytes a second to stderr and
/// slowed the ticks; NaN was taken silently as off).
fn status_interval(interval_s: f64) -> Result<Option<Duration>, ConfigError> {
    if interval_s == 0.0 {
        return Ok(None);
    }
    let (lo, hi) = (
        MIN_STATUS_INTERVAL.as_secs_f64(),
        MAX_STATUS_INTERVAL.as_secs_f64(),
    );
    if !(interval_s.is_finite() && (lo..=hi).contains(&interval_s)) {
        return Err(ConfigError::Invalid(format!(
            "status_interval_s = {} must be 0 (off) or in [{lo}, {hi}] s (--status-interval)",
            readable(interval_s)
        )));
    }
    seconds("status interval", interval_s).map(Some)
}

/// The `[[camera]]` tables, checked: each named once, with a source and a valid encoding.
fn cameras(s: &RunSettings) -> Result<Vec<CameraConfig>, ConfigError> {
    let mut out: Vec<CameraConfig> = Vec::with_capacity(s.camera.len());
    for c in &s.camera {
        if c.name.trim().is_empty() || c.source.trim().is_empty() {
            return Err(ConfigError::Invalid(format!(
                "[[camera]] name = {:?}, source = {:?}: both must be given (--camera NAME=SOURCE)",
                c.name, c.source
            )));
        }
        if out.iter().any(|o| o.name == c.name) {
            return Err(ConfigError::Invalid(format!(
                "camera `{}` is given twice",
                c.name
            )));
        }
        let encoding = match (c.encoding, c.jpeg_quality) {
            (None, None) => None,
            (e, q) => Some(encoding(
                &format!("camera `{}`", c.name),
                e.unwrap_or(s.image_encoding),
                q.unwrap_or(s.jpeg_quality),
            )?),
        };
        out.push(CameraConfig {
            name: c.name.clone(),
            source: c.source.clone(),
            encoding,
        });
    }
    if s.max_image_age_ms == 0 {
        return Err(ConfigError::Invalid(
            "--max-image-age 0: an image is never that fresh; give milliseconds > 0".to_owned(),
        ));
    }
    Ok(out)
}

/// The wire encoding of `arg` at `quality`; `what` names the setting in the error.
fn encoding(what: &str, arg: ImageEncodingArg, quality: u8) -> Result<OutputEncoding, ConfigError> {
    match arg {
        ImageEncodingArg::Rgb8 => Ok(OutputEncoding::Rgb8),
        ImageEncodingArg::Jpeg if (1..=100).contains(&quality) => {
            Ok(OutputEncoding::Jpeg { quality })
        }
        ImageEncodingArg::Jpeg => Err(ConfigError::Invalid(format!(
            "{what}: JPEG quality {quality} must be in 1..=100 (--jpeg-quality)"
        ))),
    }
}
