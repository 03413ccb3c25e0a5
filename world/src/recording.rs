//! Writes expert episodes in the simulator recording format that `train/` reads
//! (`abp_train.data.load_sim_recordings`): a directory with `meta.json` and one `episode_NNNNNN.csv` per
//! episode.
//!
//! `meta.json`: `{"format": "abp-sim-episodes", "version": 1, "state_names", "action_names",
//! "extras": [{"name": "block", "shape": [6]}], "rate_hz"}` plus descriptive keys the reader ignores
//! (`columns`, `task`, `summary`). The push and stack tasks list their goal extra second
//! (`{"name": "target", "shape": [6]}` or `{"name": "base", "shape": [6]}`) and name the task in
//! `task.name` (absent in lift recordings, which stay byte for byte what they were: no name means
//! lift). A recording made with action noise ([`super::expert::noise`]) says so in `action_noise`
//! (the spec, its standard deviations and correlation time); the action columns stay the expert's
//! clean command.
//!
//! Each CSV has a header and one row per tick, every field numeric: `time_s`, `state.0..6` (measured
//! joints in rad, gripper aperture), `action.0..6` (the expert's command, same units),
//! `extra.block.0..5` (block position in m, velocity in m/s, base frame), for push and stack the goal
//! extra the same way (`extra.target.0..5`: the zone's centre; `extra.base.0..5`: the base block's
//! centre), then `phase` (the expert's [`super::expert::Phase::code`]), `held` (0/1) and `success`
//! (0/1). The reader picks columns by name, so the extra columns cost it nothing.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::episode::{EpisodeConfig, EpisodeOutcome, Summary};
use super::expert::ACTION_DIM;
use super::expert::noise::{ACTION_NOISE_SEED_STREAM, ActionNoiseSpec, EXECUTED_LIMIT_FRACTION};
use super::frames::{CameraMeta, EpisodeFrameWriter, FrameError, FrameSlot, write_frame_file};
use super::kinematics::NUM_JOINTS;
use super::scene::{BLOCK_EXTRA_DIM, BLOCK_EXTRA_NAME};
use super::task::{GOAL_EXTRA_DIM, Task};

/// `meta.json` `format` value of the simulator's recordings.
pub const SIM_FORMAT: &str = "abp-sim-episodes";
/// Version of the recording format.
pub const SIM_FORMAT_VERSION: u32 = 1;
/// Name of the metadata file.
pub const META_FILE: &str = "meta.json";
/// Prefix of the episode files (`episode_000000.csv`, ...; zero-padded so name order is episode order).
pub const EPISODE_FILE_PREFIX: &str = "episode_";

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// A file or directory operation failed.
    #[error("{path}: {error}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The error.
        error: std::io::Error,
    },
    /// The CSV writer failed.
    #[error("{path}: {error}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// The error.
        error: csv::Error,
    },
    /// The metadata could not be serialized.
    #[error("meta.json: {0}")]
    Json(#[from] serde_json::Error),
    /// The directory already holds episodes and overwriting was not asked for.
    #[error("{0} already holds episode files")]
    NotEmpty(PathBuf),
    /// Camera frames could not be rendered or written.
    #[error(transparent)]
    Frames(#[from] FrameError),
}

/// One extra observation tensor in `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExtraSpec {
    /// Tensor name.
    pub name: String,
    /// Per-step shape.
    pub shape: Vec<usize>,
}

/// The task settings stored in `meta.json` for reference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskInfo {
    /// The task; not written for lift (recordings from before the tasks have no name: lift).
    #[serde(skip_serializing_if = "is_lift")]
    pub name: Task,
    /// Turntable speed, revolutions per second.
    pub turntable_rps: f64,
    /// Centre of the turntable surface, base frame, metres.
    pub turntable_center_m: [f64; 3],
    /// Block edge length, metres.
    pub block_size_m: f64,
    /// Lift height counted as success, metres.
    pub lift_success_m: f64,
    /// Episode timeout, seconds.
    pub timeout_s: f64,
    /// Recording time after success, seconds.
    pub post_success_s: f64,
    /// Seed of the first episode; episode i of the run used `seed + i`.
    pub seed: u64,
    /// Whether failed episodes were written too.
    pub includes_failures: bool,
    /// Push: the target zone's radius, metres (the success test: the block's centre within it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_zone_radius_m: Option<f64>,
    /// Stack: the largest horizontal offset from the base block's centre at which a released block
    /// lands on it, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stack_tolerance_xy_m: Option<f64>,
}

/// Whether `task` is lift (whose name `meta.json` leaves out).
fn is_lift(task: &Task) -> bool {
    *task == Task::Lift
}

/// The `phase` column's legend of `task`'s expert.
fn phase_legend(task: Task) -> &'static str {
    match task {
        Task::Lift => "expert phase: 0 approach, 1 descend, 2 close, 3 lift, 4 hold, 5 reopen",
        Task::Push => "expert phase: 0 approach, 1 descend, 6 push, 4 hold",
        Task::Stack => {
            "expert phase: 0 approach, 1 descend, 2 close, 3 lift, 7 carry, 8 place, 9 release, \
             4 hold, 5 reopen"
        }
    }
}

/// What the `success` column means in `task`.
fn success_legend(task: Task) -> &'static str {
    match task {
        Task::Lift => "1 from the tick the block counts as lifted",
        Task::Push => "1 from the tick the block's centre is in the target zone",
        Task::Stack => "1 from the tick the block rests released on the base block",
    }
}

/// The contents of `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordingMeta {
    /// [`SIM_FORMAT`].
    pub format: &'static str,
    /// [`SIM_FORMAT_VERSION`].
    pub version: u32,
    /// Names of the state columns.
    pub state_names: Vec<String>,
    /// Names of the action columns.
    pub action_names: Vec<String>,
    /// Extra observation tensors.
    pub extras: Vec<ExtraSpec>,
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// What each non-tensor column holds.
    pub columns: serde_json::Value,
    /// The task.
    pub task: TaskInfo,
    /// Cameras whose frames the recording holds (none: state and extras only).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<CameraMeta>,
    /// The DART-style noise the arm's commands carried while recording (absent: none; the recording
    /// is then byte for byte what it was before the noise existed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_noise: Option<ActionNoiseInfo>,
    /// Statistics of the run (filled in when the recording is finished).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub summary: Option<Summary>,
}

/// `meta.json`'s `action_noise`: the noise injected into the executed commands
/// ([`super::expert::noise`]), while the action columns hold the expert's clean commands.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActionNoiseInfo {
    /// The spec as `--action-noise` takes it.
    pub spec: String,
    /// Stationary standard deviation of each joint's noise, rad.
    pub joint_std_rad: [f64; NUM_JOINTS],
    /// Stationary standard deviation of the gripper aperture's noise.
    pub gripper_std: f64,
    /// Correlation time of the Ornstein-Uhlenbeck noise, seconds.
    pub correlation_time_s: f64,
    /// Share of the profile's velocity and acceleration limits the executed commands keep to.
    pub executed_limit_fraction: f64,
    /// The `derive_seed` stream of each episode's noise.
    pub seed_stream: u64,
    /// Probability per episode of a forced missed grasp (`miss=`; absent without one, so the
    /// record reads as before the key existed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub miss_probability: Option<f64>,
    /// Sideways offset of a forced missed grasp's executed tool position, metres (with
    /// `miss_probability` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub miss_offset_m: Option<f64>,
    /// What the noise means for the columns.
    pub note: &'static str,
}

impl ActionNoiseInfo {
    /// The record of `spec`.
    pub fn of(spec: &ActionNoiseSpec) -> Self {
        Self {
            spec: spec.to_string(),
            joint_std_rad: spec.joint_std_rad,
            gripper_std: spec.gripper_std,
            correlation_time_s: spec.correlation_time_s,
            executed_limit_fraction: EXECUTED_LIMIT_FRACTION,
            seed_stream: ACTION_NOISE_SEED_STREAM,
            miss_probability: (spec.miss_probability > 0.0).then_some(spec.miss_probability),
            miss_offset_m: (spec.miss_probability > 0.0).then_some(spec.miss_offset_m),
            note: "the arm executed the expert's command plus Ornstein-Uhlenbeck noise (DART); \
                   the action columns are the expert's clean command",
        }
    }
}

impl RecordingMeta {
    /// The metadata of a run with `config` starting at `seed`; state and action names are the robot
    /// profile's joint names.
    pub fn new(
        config: &EpisodeConfig,
        joint_names: &[String],
        seed: u64,
        includes_failures: bool,
    ) -> Self {
        let task = config.task();
        let mut extras = vec![ExtraSpec {
            name: BLOCK_EXTRA_NAME.to_owned(),
            shape: vec![BLOCK_EXTRA_DIM],
        }];
        let mut columns = serde_json::json!({
            "time_s": "scene time of the tick, seconds from the episode start",
            "state": "measured joints j1..j6 (rad) and gripper aperture [0, 1]",
            "action": "expert command, same units as state",
            "extra.block": "block position x, y, z (m) then velocity (m/s), arm base frame",
            "phase": phase_legend(task),
            "held": "1 while the gripper holds the block",
            "success": success_legend(task),
        });
        if let Some(name) = task.goal_extra_name() {
            extras.push(ExtraSpec {
                name: name.to_owned(),
                shape: vec![GOAL_EXTRA_DIM],
            });
            let what = match task {
                Task::Stack => "base block centre",
                Task::Lift | Task::Push => "target zone centre (on the turntable surface)",
            };
            columns[format!("extra.{name}")] = serde_json::Value::String(format!(
                "{what} x, y, z (m) then velocity (m/s), arm base frame"
            ));
        }
        Self {
            format: SIM_FORMAT,
            version: SIM_FORMAT_VERSION,
            state_names: joint_names.to_vec(),
            action_names: joint_names.to_vec(),
            extras,
            rate_hz: config.rate_hz,
            columns,
            task: TaskInfo {
                name: task,
                turntable_rps: config.scene.turntable_rps,
                turntable_center_m: config.scene.turntable_center_m,
                block_size_m: config.scene.block_size_m,
                lift_success_m: config.scene.lift_success_m,
                timeout_s: config.timeout_s,
                post_success_s: config.post_success_s,
                seed,
                includes_failures,
                target_zone_radius_m: (task == Task::Push)
                    .then_some(config.scene.target_zone_radius_m),
                stack_tolerance_xy_m: (task == Task::Stack)
                    .then_some(config.scene.stack_tolerance_xy_m),
            },
            cameras: Vec::new(),
            action_noise: config.action_noise.as_ref().map(ActionNoiseInfo::of),
            summary: None,
        }
    }
}

/// The CSV header of a lift episode file with frames of `cameras`.
pub fn episode_header(cameras: &[String]) -> Vec<String> {
    task_episode_header(Task::Lift, cameras)
}

/// The CSV header of an episode file of `task` with frames of `cameras`: the goal extra's columns
/// (push, stack) follow the block's.
pub fn task_episode_header(task: Task, cameras: &[String]) -> Vec<String> {
    let mut header = vec!["time_s".to_owned()];
    header.extend((0..ACTION_DIM).map(|i| format!("state.{i}")));
    header.extend((0..ACTION_DIM).map(|i| format!("action.{i}")));
    header.extend((0..BLOCK_EXTRA_DIM).map(|i| format!("extra.{BLOCK_EXTRA_NAME}.{i}")));
    if let Some(name) = task.goal_extra_name() {
        header.extend((0..GOAL_EXTRA_DIM).map(|i| format!("extra.{name}.{i}")));
    }
    header.extend(["phase", "held", "success"].map(str::to_owned));
    for camera in cameras {
        header.push(format!("frame.{camera}.offset"));
        header.push(format!("frame.{camera}.bytes"));
    }
    header
}

/// Writes one episode as CSV to `writer` (`path` only names it in errors), with the columns of its
/// task ([`task_episode_header`]). Floats are written in their shortest form that reads back to the
/// same value.
///
/// # Errors
/// [`RecordingError::Csv`] if writing fails.
pub fn write_episode_csv<W: Write>(
    writer: W,
    path: &Path,
    outcome: &EpisodeOutcome,
    cameras: &[String],
    frames: &[Vec<FrameSlot>],
) -> Result<(), RecordingError> {
    let csv_err = |error| RecordingError::Csv {
        path: path.to_owned(),
        error,
    };
    let mut out = csv::Writer::from_writer(writer);
    out.write_record(task_episode_header(outcome.task, cameras))
        .map_err(csv_err)?;
    let has_goal = outcome.task.has_goal();
    let mut row: Vec<String> =
        Vec::with_capacity(1 + 2 * ACTION_DIM + BLOCK_EXTRA_DIM + GOAL_EXTRA_DIM + 3);
    for (tick, step) in outcome.steps.iter().enumerate() {
        row.clear();
        row.push(step.time_s.to_string());
        row.extend(step.state.iter().map(f64::to_string));
        row.extend(step.action.iter().map(f64::to_string));
        row.extend(step.block.iter().map(f32::to_string));
        if has_goal {
            let goal = step.goal.unwrap_or([0.0; GOAL_EXTRA_DIM]);
            row.extend(goal.iter().map(f32::to_string));
        }
        row.push(step.phase.code().to_string());
        row.push(u8::from(step.held).to_string());
        row.push(u8::from(step.success).to_string());
        for slots in frames {
            let slot = slots.get(tick).copied().unwrap_or(FrameSlot {
                offset: 0,
                bytes: 0,
            });
            row.push(slot.offset.to_string());
            row.push(slot.bytes.to_string());
        }
        out.write_record(&row).map_err(csv_err)?;
    }
    out.flush().map_err(|error| RecordingError::Io {
        path: path.to_owned(),
        error,
    })?;
    Ok(())
}

/// A recording directory being written.
#[derive(Debug)]
pub struct RecordingWriter {
    dir: PathBuf,
    meta: RecordingMeta,
    written: usize,
    frames: Option<EpisodeFrameWriter>,
}

impl RecordingWriter {
    /// Creates `dir` (and its parents) and writes `meta.json`. A directory that already holds episode
    /// files is refused unless `overwrite`, which deletes them first, so two runs never mix.
    ///
    /// # Errors
    /// [`RecordingError::NotEmpty`], or an I/O error.
    pub fn create(
        dir: &Path,
        meta: RecordingMeta,
        overwrite: bool,
    ) -> Result<Self, RecordingError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |error| RecordingError::Io { path, error }
        };
        fs::create_dir_all(dir).map_err(io(dir))?;
        let mut old = Vec::new();
        for entry in fs::read_dir(dir).map_err(io(dir))? {
            let path = entry.map_err(io(dir))?.path();
            let is_episode = path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(EPISODE_FILE_PREFIX));
            if is_episode {
                old.push(path);
            }
        }
        if !old.is_empty() {
            if !overwrite {
                return Err(RecordingError::NotEmpty(dir.to_owned()));
            }
            for path in old {
                fs::remove_file(&path).map_err(io(&path))?;
            }
        }
        let writer = Self {
            dir: dir.to_owned(),
            meta,
            written: 0,
            frames: None,
        };
        writer.write_meta()?;
        Ok(writer)
    }

    /// Records the frames of `frames`' cameras with every episode from now on (call before the first).
    ///
    /// # Errors
    /// An I/O or JSON error rewriting `meta.json`.
    pub fn with_frames(mut self, frames: EpisodeFrameWriter) -> Result<Self, RecordingError> {
        self.meta.cameras = frames.meta();
        self.frames = Some(frames);
        self.write_meta()?;
        Ok(self)
    }

    /// Records frames encoded elsewhere (a world's own cameras, rendered while its episode ran) of
    /// `cameras` with every episode from now on, through [`RecordingWriter::write_encoded_episode`]
    /// (call before the first).
    ///
    /// # Errors
    /// An I/O or JSON error rewriting `meta.json`.
    pub fn with_encoded_frames(mut self, cameras: Vec<CameraMeta>) -> Result<Self, RecordingError> {
        self.meta.cameras = cameras;
        self.write_meta()?;
        Ok(self)
    }

    /// Writes the next episode file with its frames already JPEG-encoded, `jpegs[camera][tick]` in
    /// the order of [`RecordingWriter::with_encoded_frames`]'s cameras, in the layout
    /// [`RecordingWriter::write_episode`] writes; returns the CSV's path.
    ///
    /// # Errors
    /// [`FrameError::Camera`] if `jpegs` does not hold one frame per tick of every camera; an I/O
    /// or CSV error.
    pub fn write_encoded_episode(
        &mut self,
        outcome: &EpisodeOutcome,
        jpegs: &[Vec<Vec<u8>>],
    ) -> Result<PathBuf, RecordingError> {
        if jpegs.len() != self.meta.cameras.len() {
            return Err(FrameError::Camera {
                name: "*".to_owned(),
                reason: format!(
                    "{} cameras' frames for a recording of {}",
                    jpegs.len(),
                    self.meta.cameras.len()
                ),
            }
            .into());
        }
        if let Some((camera, frames)) = self
            .meta
            .cameras
            .iter()
            .zip(jpegs)
            .find(|(_, f)| f.len() != outcome.steps.len())
        {
            return Err(FrameError::Camera {
                name: camera.name.clone(),
                reason: format!(
                    "{} frames for an episode of {} ticks",
                    frames.len(),
                    outcome.steps.len()
                ),
            }
            .into());
        }
        let stem = format!("{EPISODE_FILE_PREFIX}{:06}", self.written);
        let path = self.dir.join(format!("{stem}.csv"));
        let mut slots = Vec::with_capacity(jpegs.len());
        for (camera, frames) in self.meta.cameras.iter().zip(jpegs) {
            let file = self.dir.join(camera.file.replace("{episode}", &stem));
            slots.push(write_frame_file(&file, frames)?);
        }
        let names: Vec<String> = self.meta.cameras.iter().map(|c| c.name.clone()).collect();
        self.write_episode_file(path, outcome, &names, &slots)
    }

    /// Writes the episode's CSV at `path` (its frames already written to `slots`) and counts it.
    fn write_episode_file(
        &mut self,
        path: PathBuf,
        outcome: &EpisodeOutcome,
        names: &[String],
        slots: &[Vec<FrameSlot>],
    ) -> Result<PathBuf, RecordingError> {
        let file = fs::File::create(&path).map_err(|error| RecordingError::Io {
            path: path.clone(),
            error,
        })?;
        write_episode_csv(std::io::BufWriter::new(file), &path, outcome, names, slots)?;
        self.written += 1;
        Ok(path)
    }

    /// Episodes written so far.
    pub fn written(&self) -> usize {
        self.written
    }

    /// Writes the next episode file and returns its path.
    ///
    /// # Errors
    /// An I/O or CSV error.
    pub fn write_episode(&mut self, outcome: &EpisodeOutcome) -> Result<PathBuf, RecordingError> {
        let stem = format!("{EPISODE_FILE_PREFIX}{:06}", self.written);
        let path = self.dir.join(format!("{stem}.csv"));
        let (names, slots) = match &mut self.frames {
            Some(frames) => (
                frames.cameras().iter().map(|c| c.name.clone()).collect(),
                frames.write(&self.dir, &stem, outcome)?,
            ),
            None => (Vec::new(), Vec::new()),
        };
        self.write_episode_file(path, outcome, &names, &slots)
    }

    /// Stores the run's summary in `meta.json`.
    ///
    /// # Errors
    /// An I/O or JSON error.
    pub fn finish(mut self, summary: Summary) -> Result<PathBuf, RecordingError> {
        self.meta.summary = Some(summary);
        self.write_meta()?;
        Ok(self.dir)
    }

    fn write_meta(&self) -> Result<(), RecordingError> {
        let path = self.dir.join(META_FILE);
        let mut text = serde_json::to_string_pretty(&self.meta)?;
        text.push('\n');
        fs::write(&path, text).map_err(|error| RecordingError::Io { path, error })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{EpisodeConfig, run_expert_episode};

    fn tiny_recording(dir: &Path) -> (EpisodeConfig, Vec<EpisodeOutcome>) {
        let mut config = EpisodeConfig::with_rps(0.1);
        // Short episodes keep the test quick; the timeout cuts them before success.
        config.timeout_s = 0.5;
        let names = abp_piper::profile().joint_names;
        let meta = RecordingMeta::new(&config, &names, 40, false);
        let mut writer = RecordingWriter::create(dir, meta, false).unwrap();
        let outcomes: Vec<_> = (40..42)
            .map(|s| run_expert_episode(&config, s).unwrap())
            .collect();
        for o in &outcomes {
            writer.write_episode(o).unwrap();
        }
        let reports: Vec<_> = outcomes.iter().map(|o| o.report).collect();
        writer.finish(Summary::of(&reports)).unwrap();
        (config, outcomes)
    }

    #[test]
    fn frames_are_written_per_tick_and_camera_and_decode_to_the_render() {
        use crate::episode::episode_views;
        use crate::frames::EpisodeFrameWriter;
        use crate::kinematics::PiperKinematics;
        use crate::render::{CameraView, Renderer};
        let dir = tempfile::tempdir().unwrap();
        let mut config = EpisodeConfig::with_rps(0.1);
        config.timeout_s = 0.5;
        let names = abp_piper::profile().joint_names;
        let meta = RecordingMeta::new(&config, &names, 7, true);
        let views = vec![CameraView::front(32, 24), CameraView::side(16, 16)];
        let frames = EpisodeFrameWriter::new(&config.scene, views.clone(), 95).unwrap();
        let mut writer = RecordingWriter::create(dir.path(), meta, false)
            .unwrap()
            .with_frames(frames)
            .unwrap();
        let outcome = run_expert_episode(&config, 7).unwrap();
        writer.write_episode(&outcome).unwrap();
        let meta: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(dir.path().join("meta.json")).unwrap())
                .unwrap();
        assert_eq!(meta["cameras"][0]["name"], "front");
        assert_eq!(meta["cameras"][1]["width"], 16);
        assert_eq!(meta["cameras"][0]["file"], "{episode}.front.jpgs");
        let mut csv = csv::Reader::from_path(dir.path().join("episode_000000.csv")).unwrap();
        let header: Vec<String> = csv.headers().unwrap().iter().map(str::to_owned).collect();
        assert_eq!(
            header[header.len() - 4..],
            [
                "frame.front.offset",
                "frame.front.bytes",
                "frame.side.offset",
                "frame.side.bytes"
            ]
        );
        let rows: Vec<Vec<u64>> = csv
            .records()
            .map(|r| {
                let r = r.unwrap();
                (r.len() - 4..r.len())
                    .map(|i| r[i].parse().unwrap())
                    .collect()
            })
            .collect();
        assert_eq!(rows.len(), outcome.steps.len());
        let scenes = episode_views(&config.scene, &outcome.steps);
        let mut renderer = Renderer::new(&config.scene, PiperKinematics::piper());
        for (k, view) in views.iter().enumerate() {
            let blob = fs::read(
                dir.path()
                    .join(format!("episode_000000.{}.jpgs", view.name)),
            )
            .unwrap();
            let mut next = 0;
            for (step, row) in rows.iter().enumerate() {
                let (offset, bytes) = (row[2 * k] as usize, row[2 * k + 1] as usize);
                assert_eq!(offset, next, "frames are back to back");
                next = offset + bytes;
                let decoded = image::load_from_memory(&blob[offset..next])
                    .unwrap()
                    .into_rgb8();
                assert_eq!(decoded.dimensions(), (view.width, view.height));
                let mut rendered = Vec::new();
                renderer.render(view, &scenes[step], &mut rendered).unwrap();
                let mean = decoded
                    .as_raw()
                    .iter()
                    .zip(&rendered)
                    .map(|(a, b)| f64::from(a.abs_diff(*b)))
                    .sum::<f64>()
                    / rendered.len() as f64;
                eprintln!("MEAN {mean}");
                // JPEG q95 of flat-shaded faces: a few levels on average (edges carry the rest).
                assert!(
                    mean < 4.0,
                    "{} step {step}: mean |decoded - rendered| {mean}",
                    view.name
                );
            }
            assert_eq!(next, blob.len(), "nothing after the last frame");
        }
    }

    #[test]
    fn meta_matches_the_train_reader() {
        let dir = tempfile::tempdir().unwrap();
        tiny_recording(dir.path());
        let meta: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(dir.path().join("meta.json")).unwrap())
                .unwrap();
        // The keys and values load_sim_recordings checks.
        assert_eq!(meta["format"], "abp-sim-episodes");
        assert_eq!(meta["version"], 1);
        assert_eq!(
            meta["state_names"],
            serde_json::json!(["j1", "j2", "j3", "j4", "j5", "j6", "gripper"])
        );
        assert_eq!(meta["action_names"], meta["state_names"]);
        assert_eq!(
            meta["extras"],
            serde_json::json!([{"name": "block", "shape": [6]}])
        );
        assert_eq!(meta["rate_hz"], 30.0);
        assert_eq!(meta["summary"]["episodes"], 2);
        assert_eq!(meta["task"]["turntable_rps"], 0.1);
    }

    #[test]
    fn episode_files_have_the_reader_columns_and_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let (_, outcomes) = tiny_recording(dir.path());
        let mut names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(
            names,
            ["episode_000000.csv", "episode_000001.csv", "meta.json"]
        );
        let mut reader = csv::Reader::from_path(dir.path().join("episode_000001.csv")).unwrap();
        let header: Vec<String> = reader
            .headers()
            .unwrap()
            .iter()
            .map(str::to_owned)
            .collect();
        let expected: Vec<String> = ["time_s"]
            .into_iter()
            .map(str::to_owned)
            .chain((0..7).map(|i| format!("state.{i}")))
            .chain((0..7).map(|i| format!("action.{i}")))
            .chain((0..6).map(|i| format!("extra.block.{i}")))
            .chain(["phase", "held", "success"].map(str::to_owned))
            .collect();
        assert_eq!(header, expected);
        let rows: Vec<Vec<f64>> = reader
            .records()
            .map(|r| {
                r.unwrap()
                    .iter()
                    .map(|v| v.parse::<f64>().unwrap())
                    .collect()
            })
            .collect();
        let steps = &outcomes[1].steps;
        // 0.5 s at 30 Hz: 15 ticks.
        assert_eq!(rows.len(), 15);
        assert_eq!(rows.len(), steps.len());
        for (row, step) in rows.iter().zip(steps) {
            assert_eq!(row.len(), header.len());
            assert_eq!(row[0], step.time_s);
            assert_eq!(&row[1..8], &step.state);
            assert_eq!(&row[8..15], &step.action);
            for i in 0..6 {
                assert_eq!(row[15 + i] as f32, step.block[i]);
            }
            assert_eq!(row[21], f64::from(step.phase.code()));
        }
    }

    #[test]
    fn the_same_seeds_write_the_same_bytes() {
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        tiny_recording(a.path());
        tiny_recording(b.path());
        for name in ["meta.json", "episode_000000.csv", "episode_000001.csv"] {
            let left = fs::read(a.path().join(name)).unwrap();
            assert!(!left.is_empty());
            assert_eq!(left, fs::read(b.path().join(name)).unwrap(), "{name}");
        }
    }

    #[test]
    fn push_and_stack_recordings_carry_their_goal_extra_as_columns() {
        for (task, name, key, value) in [
            (Task::Push, "target", "target_zone_radius_m", 0.03),
            (Task::Stack, "base", "stack_tolerance_xy_m", 0.015),
        ] {
            let dir = tempfile::tempdir().unwrap();
            let mut config = EpisodeConfig::with_task(task, 0.1);
            config.timeout_s = 0.5;
            let names = abp_piper::profile().joint_names;
            let meta = RecordingMeta::new(&config, &names, 3, true);
            let mut writer = RecordingWriter::create(dir.path(), meta, false).unwrap();
            let outcome = run_expert_episode(&config, 3).unwrap();
            writer.write_episode(&outcome).unwrap();
            writer.finish(Summary::of(&[outcome.report])).unwrap();
            let meta: serde_json::Value =
                serde_json::from_str(&fs::read_to_string(dir.path().join("meta.json")).unwrap())
                    .unwrap();
            assert_eq!(
                meta["extras"],
                serde_json::json!([{"name": "block", "shape": [6]}, {"name": name, "shape": [6]}])
            );
            assert_eq!(meta["task"]["name"], task.name());
            assert_eq!(meta["task"][key], value);
            assert!(meta["columns"][format!("extra.{name}")].is_string());
            let mut reader = csv::Reader::from_path(dir.path().join("episode_000000.csv")).unwrap();
            let header: Vec<String> = reader
                .headers()
                .unwrap()
                .iter()
                .map(str::to_owned)
                .collect();
            assert_eq!(header, task_episode_header(task, &[]));
            let goal_at = header
                .iter()
                .position(|h| *h == format!("extra.{name}.0"))
                .unwrap();
            assert_eq!(goal_at, 21, "the goal follows the block's six columns");
            assert_eq!(header[goal_at + 6], "phase");
            let mut rows = 0;
            for (row, step) in reader.records().zip(&outcome.steps) {
                let row = row.unwrap();
                let goal = step.goal.unwrap();
                for i in 0..6 {
                    assert_eq!(row[goal_at + i].parse::<f32>().unwrap(), goal[i]);
                }
                rows += 1;
            }
            assert_eq!(rows, outcome.steps.len());
        }
        // A lift recording names no task (as before the tasks) and has no goal columns.
        let lift = RecordingMeta::new(
            &EpisodeConfig::with_rps(0.1),
            &abp_piper::profile().joint_names,
            0,
            false,
        );
        let json = serde_json::to_value(&lift).unwrap();
        assert!(json["task"].get("name").is_none());
        assert!(json["task"].get("target_zone_radius_m").is_none());
        assert_eq!(episode_header(&[]), task_episode_header(Task::Lift, &[]));
    }

    #[test]
    fn refuses_to_mix_runs_unless_asked() {
        let dir = tempfile::tempdir().unwrap();
        tiny_recording(dir.path());
        let config = EpisodeConfig::with_rps(0.0);
        let names = abp_piper::profile().joint_names;
        let meta = RecordingMeta::new(&config, &names, 0, false);
        assert!(matches!(
            RecordingWriter::create(dir.path(), meta.clone(), false),
            Err(RecordingError::NotEmpty(_))
        ));
        let writer = RecordingWriter::create(dir.path(), meta, true).unwrap();
        assert_eq!(writer.written(), 0);
        assert_eq!(
            fs::read_dir(dir.path()).unwrap().count(),
            1,
            "only meta.json is left"
        );
    }
}
