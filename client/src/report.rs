//! The JSON run report: every figure of a run in one place (timing, link, queue, smoothness, safety),
//! computed after the run from the recorder's figures, the tick counters and the link counters.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use crate::control::{LiveStats, RealtimeStatus};
use crate::link::LinkShared;
use crate::link::images::ImageTelemetry;
// The motion figures the report carries, defined with the motion statistics that compute them.
pub use crate::motion::{JumpStats, LIMIT_CHECK_SLACK};
use crate::recorder::{Recording, TickTelemetry};
use crate::safety::SafetyKind;
use abp_robot::RobotProfile;

/// p50, p99 and max of a distribution.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest value.
    pub max: f64,
}

impl Percentiles {
    /// From a histogram in ns, scaled to µs.
    pub fn ns_to_us(h: &Histogram<u64>) -> Self {
        Self::scaled(h, 1e-3)
    }

    /// From a histogram, each value multiplied by `scale` (all zero when it is empty).
    pub fn scaled(h: &Histogram<u64>, scale: f64) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            p50: h.value_at_quantile(0.5) as f64 * scale,
            p99: h.value_at_quantile(0.99) as f64 * scale,
            max: h.max() as f64 * scale,
        }
    }
}

/// What one camera did over the run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraReport {
    /// The model's camera name.
    pub name: String,
    /// Frames the capture thread published.
    pub frames: u64,
    /// Frames dropped because they did not decode.
    pub corrupt_frames: u64,
    /// Frames dropped because they could not be resized or encoded.
    pub preprocess_errors: u64,
    /// Times the source went away (each followed by reopen attempts with back-off).
    pub disconnects: u64,
    /// Times it came back.
    pub reopens: u64,
    /// Images sent to the policy.
    pub sent: u64,
    /// Observations held back because this camera's image was missing or too old.
    pub stale: u64,
    /// Age at its tick of the images sent, ms.
    pub image_age_ms: Percentiles,
    /// Crop, resize and encode time of the images sent, µs.
    pub encode_us: Percentiles,
    /// Mean bytes per image sent.
    pub bytes_per_image: f64,
}

/// Run settings echoed in the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportSettings {
    /// Server URL.
    pub server: String,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Merge mode.
    pub merge: String,
    /// Execution mode.
    pub mode: String,
    /// Sync mode: steps executed per chunk.
    pub execute_horizon: usize,
    /// Model name.
    pub model: String,
    /// Model version.
    pub model_version: String,
}

/// The run report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// Settings.
    pub settings: ReportSettings,
    /// Real-time scheduling of the control thread.
    pub realtime: RealtimeStatus,
    /// Run length on the client clock, s.
    pub duration_s: f64,
    /// Ticks executed.
    pub ticks: u64,
    /// Deadlines skipped after an overrun of a full period.
    pub missed_deadlines: u64,
    /// |tick interval - period|, µs.
    pub tick_period_error_us: Percentiles,
    /// Wake-up lateness after the deadline, µs.
    pub wake_latency_us: Percentiles,
    /// Work per tick, µs.
    pub tick_compute_us: Percentiles,
    /// Requests sent.
    pub requests: u64,
    /// Chunks received and handed to the tick.
    pub inferences: u64,
    /// Round trip per request, ms.
    pub round_trip_ms: Percentiles,
    /// Response arrival to plan published (decode, history snapshot, merge/CCR, swap), µs.
    pub handoff_us: Percentiles,
    /// Chunks dropped as stale.
    pub stale_responses: u64,
    /// Requests the server refused on the stream.
    pub error_responses: u64,
    /// Responses that broke the protocol.
    pub invalid_responses: u64,
    /// Of those, responses with a control point outside the model's widened action range.
    pub refused_out_of_range: u64,
    /// Ticks that held because the trajectory ran out.
    pub starved_ticks: u64,
    /// Ticks that held the start pose before the first chunk.
    pub startup_hold_ticks: u64,
    /// Sync-mode ticks spent waiting for a chunk.
    pub sync_wait_ticks: u64,
    /// Sessions re-established after a break.
    pub reconnects: u64,
    /// Failed connection attempts.
    pub connect_failures: u64,
    /// Sessions that ended.
    pub stream_breaks: u64,
    /// Sessions ended by a silent stream.
    pub response_timeouts: u64,
    /// Fresh observations not sent because the server's advised interval had not passed (pacing;
    /// absent in reports written before it).
    #[serde(default)]
    pub paced_requests: u64,
    /// Plans taken over.
    pub chunk_switches: u64,
    /// Plans taken over after their planned tick.
    pub late_switches: u64,
    /// CCR refits that fell back to the raw chunk.
    pub ccr_fallbacks: u64,
    /// Largest CCR residual against executed history.
    pub ccr_max_residual: f64,
    /// Boundary jump of the commanded actions at chunk switches (after safety), over the model's CCR
    /// refit dimensions (the joints; a gripper that CCR leaves alone switches the same in every mode).
    pub boundary_jump: JumpStats,
    /// Boundary jump of the planned actions at chunk switches (before safety), same dimensions.
    pub planned_boundary_jump: JumpStats,
    /// Largest commanded boundary jump per dimension, all dimensions.
    pub boundary_jump_max: BTreeMap<String, f64>,
    /// Velocity zero-crossing rate of the commanded actions, per dimension.
    pub velocity_zcr: BTreeMap<String, f64>,
    /// 95th percentile |acceleration| of the commanded actions, units per s², per dimension (over the
    /// last [`crate::motion::ACCELERATION_WINDOW_TICKS`] accelerations of a longer run).
    pub acceleration_p95: BTreeMap<String, f64>,
    /// Largest |velocity| commanded, units per s, per dimension.
    pub max_velocity: BTreeMap<String, f64>,
    /// Largest |acceleration| commanded, units per s², per dimension.
    pub max_acceleration: BTreeMap<String, f64>,
    /// Commands outside the joint limits (must be 0).
    pub position_limit_violations: u64,
    /// Commands faster than the velocity limit (must be 0).
    pub velocity_limit_violations: u64,
    /// Commands whose step changed faster than the acceleration limit, stops included (must be 0).
    pub acceleration_limit_violations: u64,
    /// Ticks whose command a safety limit changed.
    pub limited_ticks: u64,
    /// Ticks on which each kind of safety limit (`position`, `velocity`, `acceleration`, `braking`,
    /// `non_finite`) changed each joint's command: joint name -> kind -> ticks (every pair listed).
    #[serde(default)]
    pub safety_interventions: BTreeMap<String, BTreeMap<String, u64>>,
    /// Ticks whose command equals the previous one exactly (the arm standing still).
    pub still_ticks: u64,
    /// Pauses after the first chunk: runs of 2+ still ticks followed by motion (stop-and-go).
    pub stop_and_go_pauses: u64,
    /// Tick records the recorder dropped.
    pub dropped_records: u64,
    /// Plan evaluations that failed.
    pub eval_errors: u64,
    /// The last measured state.
    pub final_measured: Vec<f64>,
    /// The last command.
    pub final_commanded: Vec<f64>,
    /// Per camera of the model, in its order (empty without cameras).
    #[serde(default)]
    pub cameras: Vec<CameraReport>,
    /// Ticks whose observation was held back for a missing or too old image (`max_image_age`).
    #[serde(default)]
    pub stale_image_ticks: u64,
    /// Mean bytes of images per observation sent.
    #[serde(default)]
    pub image_bytes_per_observation: f64,
    /// Frames written by `--record-frames`.
    #[serde(default)]
    pub recorded_frames: u64,
    /// Frames `--record-frames` dropped because the disk was behind.
    #[serde(default)]
    pub dropped_frame_records: u64,
    /// Why the run ended early, if it did.
    pub error: Option<String>,
    /// When the robot ended it: the kind of robot error (`bus_off`, `comms_loss`, `estop`, `limit`,
    /// `fault`, ...; [`abp_robot::RobotError::kind`]), for dashboards that count stops by cause.
    #[serde(default)]
    pub robot_error_kind: Option<String>,
}

/// Inputs of [`build_report`].
pub struct ReportInputs<'a> {
    /// Settings echo.
    pub settings: ReportSettings,
    /// Robot profile (names and limits).
    pub profile: &'a RobotProfile,
    /// Recorder output.
    pub recording: &'a Recording,
    /// The recorder's live figures (safety interventions per joint and kind).
    pub ticks: &'a TickTelemetry,
    /// Tick counters.
    pub live: &'a LiveStats,
    /// Link counters.
    pub link: &'a LinkShared,
    /// Real-time status.
    pub realtime: RealtimeStatus,
    /// Early-end reason.
    pub error: Option<String>,
    /// The robot error's kind, when the robot ended the run.
    pub robot_error_kind: Option<String>,
    /// Camera figures.
    pub images: &'a ImageTelemetry,
}

/// Builds the report.
pub fn build_report(inputs: ReportInputs<'_>) -> RunReport {
    let rec = inputs.recording;
    let profile = inputs.profile;
    let names = &profile.joint_names;
    let counters = &inputs.link.counters;
    let load = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    let motion = rec.motion.figures();
    let per_dim = |values: &[Option<f64>]| -> BTreeMap<String, f64> {
        names
            .iter()
            .zip(values)
            .filter_map(|(n, v)| v.map(|v| (n.clone(), v)))
            .collect()
    };
    let round_trip_ms = inputs
        .link
        .round_trip_ms()
        .map(|(p50, p99, max)| Percentiles { p50, p99, max })
        .unwrap_or_default();
    let images = inputs.images;
    RunReport {
        cameras: images.cameras.iter().map(camera_report).collect(),
        stale_image_ticks: load(&images.stale_image_ticks),
        image_bytes_per_observation: images.bytes_per_observation(),
        recorded_frames: images.recording.as_ref().map_or(0, |r| load(&r.written)),
        dropped_frame_records: images.recording.as_ref().map_or(0, |r| load(&r.dropped)),
        duration_s: motion.duration_s,
        realtime: inputs.realtime,
        ticks: load(&inputs.live.ticks),
        missed_deadlines: load(&inputs.live.missed_deadlines),
        tick_period_error_us: Percentiles::ns_to_us(&rec.period_error_ns),
        wake_latency_us: Percentiles::ns_to_us(&rec.wake_late_ns),
        tick_compute_us: Percentiles::ns_to_us(&rec.compute_ns),
        requests: load(&counters.requests),
        inferences: load(&counters.inferences),
        round_trip_ms,
        handoff_us: inputs
            .link
            .handoff_ns
            .lock()
            .map(|h| Percentiles::ns_to_us(&h))
            .unwrap_or_default(),
        stale_responses: load(&counters.stale_responses),
        error_responses: load(&counters.error_responses),
        invalid_responses: load(&counters.invalid_responses),
        refused_out_of_range: load(&counters.refused_out_of_range),
        starved_ticks: load(&inputs.live.starved_ticks),
        startup_hold_ticks: load(&inputs.live.startup_hold_ticks),
        sync_wait_ticks: load(&inputs.live.sync_wait_ticks),
        reconnects: load(&counters.reconnects),
        connect_failures: load(&counters.connect_failures),
        stream_breaks: load(&counters.stream_breaks),
        response_timeouts: load(&counters.response_timeouts),
        paced_requests: load(&counters.paced_requests),
        chunk_switches: load(&inputs.live.chunk_switches),
        late_switches: load(&inputs.live.late_switches),
        ccr_fallbacks: load(&counters.ccr_fallbacks),
        ccr_max_residual: f64::from_bits(load(&counters.ccr_max_residual_bits)),
        boundary_jump: motion.boundary_jump,
        planned_boundary_jump: motion.planned_boundary_jump,
        boundary_jump_max: names
            .iter()
            .cloned()
            .zip(motion.boundary_jump_max.iter().copied())
            .collect(),
        velocity_zcr: per_dim(&motion.velocity_zcr),
        acceleration_p95: per_dim(&motion.acceleration_p95),
        max_velocity: per_dim(&motion.max_velocity),
        max_acceleration: per_dim(&motion.max_acceleration),
        position_limit_violations: motion.position_limit_violations,
        velocity_limit_violations: motion.velocity_limit_violations,
        acceleration_limit_violations: motion.acceleration_limit_violations,
        limited_ticks: load(&inputs.live.limited_ticks),
        safety_interventions: names
            .iter()
            .enumerate()
            .map(|(d, n)| {
                let kinds = SafetyKind::ALL
                    .iter()
                    .map(|k| (k.as_str().to_owned(), inputs.ticks.interventions(d, *k)))
                    .collect();
                (n.clone(), kinds)
            })
            .collect(),
        still_ticks: motion.still_ticks,
        stop_and_go_pauses: motion.stop_and_go_pauses,
        dropped_records: load(&inputs.live.dropped_records),
        eval_errors: load(&inputs.live.eval_errors),
        final_measured: motion.final_measured,
        final_commanded: motion.final_commanded,
        error: inputs.error,
        robot_error_kind: inputs.robot_error_kind,
        settings: inputs.settings,
    }
}

fn camera_report(c: &crate::link::images::CameraTelemetry) -> CameraReport {
    let load = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    // Both histograms are in µs: ages are reported in ms, encode times in µs.
    let us = |h: &std::sync::Mutex<Histogram<u64>>, scale: f64| {
        h.lock()
            .map(|h| Percentiles::scaled(&h, scale))
            .unwrap_or_default()
    };
    let sent = load(&c.sent);
    CameraReport {
        name: c.name.clone(),
        frames: load(&c.capture.frames),
        corrupt_frames: load(&c.capture.corrupt),
        preprocess_errors: load(&c.capture.preprocess_errors),
        disconnects: load(&c.capture.disconnects),
        reopens: load(&c.capture.reopens),
        sent,
        stale: load(&c.stale),
        image_age_ms: us(&c.age_us, 1e-3),
        encode_us: us(&c.encode_us, 1.0),
        bytes_per_image: if sent == 0 {
            0.0
        } else {
            load(&c.bytes) as f64 / sent as f64
        },
    }
}

impl RunReport {
    /// Commands outside any position, velocity or acceleration limit (must be 0).
    pub fn limit_violations(&self) -> u64 {
        self.position_limit_violations
            + self.velocity_limit_violations
            + self.acceleration_limit_violations
    }

    /// A short human summary (a few lines) for the end of a run.
    pub fn summary(&self) -> String {
        format!(
            "{} ticks in {:.1} s ({} {} at {} Hz, model {} {}), missed deadlines {}\n\
             tick period error p50/p99/max {:.1}/{:.1}/{:.1} us; tick work p99 {:.1} us\n\
             inferences {} of {} requests, round trip p50/p99/max {:.1}/{:.1}/{:.1} ms, CCR hand-off p99 {:.1} us\n\
             stale {}, refused {}, starved ticks {}, sync waits {}, reconnects {} ({} breaks)\n\
             chunk switches {}, boundary jump mean/max {:.2e}/{:.2e} (planned {:.2e}/{:.2e}), limited ticks {}, limit violations {}{}",
            self.ticks,
            self.duration_s,
            self.settings.mode,
            self.settings.merge,
            self.settings.rate_hz,
            self.settings.model,
            self.settings.model_version,
            self.missed_deadlines,
            self.tick_period_error_us.p50,
            self.tick_period_error_us.p99,
            self.tick_period_error_us.max,
            self.tick_compute_us.p99,
            self.inferences,
            self.requests,
            self.round_trip_ms.p50,
            self.round_trip_ms.p99,
            self.round_trip_ms.max,
            self.handoff_us.p99,
            self.stale_responses,
            self.error_responses,
            self.starved_ticks,
            self.sync_wait_ticks,
            self.reconnects,
            self.stream_breaks,
            self.chunk_switches,
            self.boundary_jump.mean,
            self.boundary_jump.max,
            self.planned_boundary_jump.mean,
            self.planned_boundary_jump.max,
            self.limited_ticks,
            self.limit_violations(),
            self.camera_summary(),
        )
    }

    /// The cameras' lines of [`RunReport::summary`] (empty without cameras).
    fn camera_summary(&self) -> String {
        let mut out = String::new();
        for c in &self.cameras {
            out.push_str(&format!(
                "\ncamera {}: {} frames, {} sent, image age p50/p99/max {:.1}/{:.1}/{:.1} ms, encode p50 {:.0} us, {:.0} B/image, {} corrupt, {} disconnects",
                c.name,
                c.frames,
                c.sent,
                c.image_age_ms.p50,
                c.image_age_ms.p99,
                c.image_age_ms.max,
                c.encode_us.p50,
                c.bytes_per_image,
                c.corrupt_frames,
                c.disconnects,
            ));
        }
        if !self.cameras.is_empty() {
            out.push_str(&format!(
                "\nstale-image ticks {}, {:.0} B of images per observation",
                self.stale_image_ticks, self.image_bytes_per_observation
            ));
        }
        out
    }
}
