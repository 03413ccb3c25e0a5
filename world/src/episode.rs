//! One expert episode: the simulated arm, the scene and the scripted expert stepped together at a fixed
//! rate on a simulated clock, and the statistics over many episodes.
//!
//! Tick k runs at t = k / rate: read the arm's measured state (the recorded **state**), step the scene
//! with it, ask the expert for the next command (the recorded **action**), send it to the arm.
//!
//! **Success**: the task's success test holds before the timeout ([`EPISODE_TIMEOUT_S`]) with no
//! collision: for lift the held block is raised [`super::scene::LIFT_SUCCESS_M`] above its resting
//! height, for push its centre lies in the target zone, for stack it rests released on the base block
//! (see [`super::scene`]). **Completion time**: the scene time of the first tick at which success
//! holds, from the episode's first tick (t = 0). After success the episode goes on for
//! [`POST_SUCCESS_S`] (the expert holding still or rising clear) so recordings show the end of the
//! task, then stops.

use std::time::Duration;

use super::expert::noise::{ActionNoiseSpec, NoisyCommand, noise_seed};
use super::expert::{ACTION_DIM, ExpertConfig, ExpertError, Phase, ScriptedExpert};
use super::kinematics::PiperKinematics;
use super::render::{SceneView, TaskObjects, block_yaw_rad};
use super::scene::{BLOCK_EXTRA_DIM, Outcome, SceneConfig, SceneError, TurntableScene};
pub use super::seed::derive_seed;
use super::task::{GOAL_EXTRA_DIM, Task};
use abp_robot::sim::{SimArm, SimConfig};
use abp_robot::{Robot, RobotError, RobotProfile};

/// Control rate of the recordings, Hz (the deployment's rate).
pub const DEFAULT_RATE_HZ: f64 = 30.0;
/// Longest episode, seconds; an episode that has not succeeded by then failed.
pub const EPISODE_TIMEOUT_S: f64 = 15.0;
/// How long an episode goes on after success, seconds.
pub const POST_SUCCESS_S: f64 = 0.5;
/// Seed stream of the block's start position (mixed with the episode seed).
const BLOCK_SEED_STREAM: u64 = 1;
/// Seed stream of the arm's measurement noise (mixed with the episode seed).
const ARM_NOISE_SEED_STREAM: u64 = 2;

/// Settings of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeConfig {
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Longest episode, seconds.
    pub timeout_s: f64,
    /// Recording time after success, seconds.
    pub post_success_s: f64,
    /// The scene (turntable speed and geometry).
    pub scene: SceneConfig,
    /// The scripted expert.
    pub expert: ExpertConfig,
    /// The simulated arm; its `seed` is replaced by one derived from the episode seed.
    pub arm: SimConfig,
    /// DART-style noise on the commands sent to the arm (the recorded actions stay the expert's
    /// clean commands; [`super::expert::noise`]); `None`, the default, sends the expert's commands.
    pub action_noise: Option<ActionNoiseSpec>,
}

impl EpisodeConfig {
    /// The lift task with the turntable at `turntable_rps` and every other setting at its default.
    pub fn with_rps(turntable_rps: f64) -> Self {
        Self::with_task(Task::Lift, turntable_rps)
    }

    /// `task` with the turntable at `turntable_rps` (0.1 dynamic, 0 static) and every other setting
    /// at its default. The task lives in the scene's settings ([`SceneConfig::task`]).
    pub fn with_task(task: Task, turntable_rps: f64) -> Self {
        Self {
            rate_hz: DEFAULT_RATE_HZ,
            timeout_s: EPISODE_TIMEOUT_S,
            post_success_s: POST_SUCCESS_S,
            scene: SceneConfig::for_task(task, turntable_rps),
            expert: ExpertConfig::default(),
            arm: SimConfig::default(),
            action_noise: None,
        }
    }

    /// The episode's task.
    pub fn task(&self) -> Task {
        self.scene.task
    }

    /// The tick period, seconds.
    pub fn dt_s(&self) -> f64 {
        1.0 / self.rate_hz
    }

    /// Checks the rate and durations.
    ///
    /// # Errors
    /// [`EpisodeError::Config`] naming the bad setting.
    pub fn validate(&self) -> Result<(), EpisodeError> {
        for (name, v) in [("rate_hz", self.rate_hz), ("timeout_s", self.timeout_s)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(EpisodeError::Config(format!("{name} = {v} must be > 0")));
            }
        }
        if !(self.post_success_s.is_finite() && self.post_success_s >= 0.0) {
            return Err(EpisodeError::Config(
                "post_success_s must be >= 0".to_owned(),
            ));
        }
        self.scene.validate()?;
        Ok(())
    }
}

/// Why an episode could not run.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// A setting is out of range.
    #[error("bad episode setting: {0}")]
    Config(String),
    /// The arm refused a command or a read.
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// The scene refused a measurement or its settings.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// The expert refused its input or settings.
    #[error(transparent)]
    Expert(#[from] ExpertError),
}

/// One recorded tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStep {
    /// Scene time, seconds from the episode's first tick.
    pub time_s: f64,
    /// Measured arm state: 6 joints (rad), gripper aperture.
    pub state: [f64; ACTION_DIM],
    /// The expert's command: 6 joints (rad), gripper aperture.
    pub action: [f64; ACTION_DIM],
    /// The `block` extra observation: position (m), velocity (m/s).
    pub block: [f32; BLOCK_EXTRA_DIM],
    /// The task's goal extra (`target` for push, `base` for stack; `None` for lift): position (m),
    /// velocity (m/s).
    pub goal: Option<[f32; GOAL_EXTRA_DIM]>,
    /// The expert's phase when it chose the action.
    pub phase: Phase,
    /// Whether the gripper held the block.
    pub held: bool,
    /// Whether success had been reached.
    pub success: bool,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeEnd {
    /// The task's success test held (lifted, pushed in, stacked).
    Success,
    /// The tool hit the turntable surface.
    Collision,
    /// The timeout passed without success.
    Timeout,
}

/// The figures of one episode, without its steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeReport {
    /// The episode seed.
    pub seed: u64,
    /// How it ended.
    pub end: EpisodeEnd,
    /// Completion time on success, seconds.
    pub completion_time_s: Option<f64>,
    /// Grasps tried.
    pub grasp_attempts: u32,
    /// Grasps that missed.
    pub missed_grasps: u32,
    /// Ticks on which the expert's IK did not converge.
    pub ik_failures: u32,
    /// Ticks run.
    pub ticks: usize,
}

impl EpisodeReport {
    /// Whether the episode succeeded.
    pub fn success(&self) -> bool {
        self.end == EpisodeEnd::Success
    }
}

/// An episode's figures and its steps.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeOutcome {
    /// The task the episode ran.
    pub task: Task,
    /// The figures.
    pub report: EpisodeReport,
    /// Every tick, in order.
    pub steps: Vec<EpisodeStep>,
}

/// The scene of episode `seed`: the objects' starts the expert episodes with that seed use, so a
/// policy can be evaluated on exactly the expert's block (and zone or base block) positions.
///
/// # Errors
/// [`SceneError::Config`] for bad scene settings.
pub fn episode_scene(config: &EpisodeConfig, seed: u64) -> Result<TurntableScene, SceneError> {
    TurntableScene::seeded(
        config.scene.clone(),
        PiperKinematics::piper(),
        derive_seed(seed, BLOCK_SEED_STREAM),
    )
}

/// Runs one expert episode on the simulated Piper ([`SimArm`]) with `seed` choosing the block's start
/// and the arm's measurement noise.
///
/// # Errors
/// [`EpisodeError`] for bad settings, or if the arm, scene or expert refuses (which the expert's own
/// limits should never cause).
pub fn run_expert_episode(
    config: &EpisodeConfig,
    seed: u64,
) -> Result<EpisodeOutcome, EpisodeError> {
    let mut arm_config = config.arm.clone();
    arm_config.seed = derive_seed(seed, ARM_NOISE_SEED_STREAM);
    let mut arm = SimArm::new(abp_piper::profile(), arm_config)?;
    run_episode_with(&mut arm, config, seed)
}

/// Runs one expert episode on any [`Robot`] with the Piper's dimensions.
///
/// # Errors
/// As [`run_expert_episode`].
pub fn run_episode_with<R: Robot>(
    robot: &mut R,
    config: &EpisodeConfig,
    seed: u64,
) -> Result<EpisodeOutcome, EpisodeError> {
    config.validate()?;
    let kinematics = PiperKinematics::piper();
    let mut scene = episode_scene(config, seed)?;
    let profile: RobotProfile = robot.profile().clone();
    let mut noisy = config
        .action_noise
        .as_ref()
        .map(|spec| NoisyCommand::new(spec, profile.clone(), config.dt_s(), noise_seed(seed)));
    let mut expert = ScriptedExpert::new(
        config.expert.clone(),
        config.scene.clone(),
        kinematics,
        profile,
    )?;
    let max_ticks = (config.timeout_s * config.rate_hz).ceil() as usize;
    let mut steps = Vec::with_capacity(max_ticks);
    let mut state = [0.0; ACTION_DIM];
    robot.start(Duration::ZERO)?;
    let mut end = EpisodeEnd::Timeout;
    let mut now = Duration::ZERO;
    for k in 0..max_ticks {
        now = Duration::from_secs_f64(k as f64 / config.rate_hz);
        robot.read_state(now, &mut state)?;
        let scene_state = scene.step(now, &state)?;
        let action = expert.act(&state, &scene_state)?;
        // The arm gets the noisy command; the step records the expert's clean one.
        let executed = noisy
            .as_mut()
            .map_or(action, |n| n.execute(&action, expert.phase()));
        robot.command(now, &executed)?;
        steps.push(EpisodeStep {
            time_s: scene_state.time_s,
            state,
            action,
            block: scene.block_extra(),
            goal: scene.goal_extra(),
            phase: expert.phase(),
            held: scene_state.held,
            success: scene_state.outcome == Outcome::Success,
        });
        match scene_state.outcome {
            Outcome::Running => {}
            Outcome::Collision => {
                end = EpisodeEnd::Collision;
                break;
            }
            Outcome::Success => {
                end = EpisodeEnd::Success;
                let done = scene.completion_time_s().unwrap_or(scene_state.time_s);
                if scene_state.time_s >= done + config.post_success_s {
                    break;
                }
            }
        }
    }
    robot.stop(now)?;
    let last = scene.last_state();
    Ok(EpisodeOutcome {
        task: config.task(),
        report: EpisodeReport {
            seed,
            end,
            completion_time_s: scene.completion_time_s(),
            grasp_attempts: last.map_or(0, |s| s.grasp_attempts),
            missed_grasps: last.map_or(0, |s| s.missed_grasps),
            ik_failures: expert.ik_failures(),
            ticks: steps.len(),
        },
        steps,
    })
}

/// Success rate and completion times over many episodes.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that succeeded.
    pub successes: usize,
    /// Episodes that ended in a collision.
    pub collisions: usize,
    /// Episodes that timed out.
    pub timeouts: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// Mean completion time of the successes, seconds (`None` without successes).
    pub completion_time_mean_s: Option<f64>,
    /// Median completion time of the successes, seconds.
    pub completion_time_p50_s: Option<f64>,
    /// 95th percentile (nearest rank) of the completion times, seconds.
    pub completion_time_p95_s: Option<f64>,
    /// Longest completion time, seconds.
    pub completion_time_max_s: Option<f64>,
    /// Mean grasps tried per episode.
    pub grasp_attempts_mean: f64,
    /// Grasps that missed, over all episodes.
    pub missed_grasps: u32,
    /// Ticks on which the expert's IK failed, over all episodes.
    pub ik_failures: u32,
}

impl Summary {
    /// The summary of `reports` (all zeros and `None` for an empty slice).
    pub fn of(reports: &[EpisodeReport]) -> Self {
        let episodes = reports.len();
        let count = |end: EpisodeEnd| reports.iter().filter(|r| r.end == end).count();
        let successes = count(EpisodeEnd::Success);
        let mut times: Vec<f64> = reports.iter().filter_map(|r| r.completion_time_s).collect();
        times.sort_by(f64::total_cmp);
        let rank = |p: f64| -> Option<f64> {
            // Nearest rank: the smallest value with at least p of the data at or below it.
            let n = times.len();
            (n > 0).then(|| times[((p * n as f64).ceil() as usize).clamp(1, n) - 1])
        };
        let per_episode = |total: f64| {
            if episodes == 0 {
                0.0
            } else {
                total / episodes as f64
            }
        };
        Self {
            episodes,
            successes,
            collisions: count(EpisodeEnd::Collision),
            timeouts: count(EpisodeEnd::Timeout),
            success_rate: per_episode(successes as f64),
            completion_time_mean_s: (!times.is_empty())
                .then(|| times.iter().sum::<f64>() / times.len() as f64),
            completion_time_p50_s: rank(0.5),
            completion_time_p95_s: rank(0.95),
            completion_time_max_s: times.last().copied(),
            grasp_attempts_mean: per_episode(
                reports.iter().map(|r| f64::from(r.grasp_attempts)).sum(),
            ),
            missed_grasps: reports.iter().map(|r| r.missed_grasps).sum(),
            ik_failures: reports.iter().map(|r| r.ik_failures).sum(),
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let secs = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |s| format!("{s:.2} s"));
        writeln!(
            f,
            "episodes {}  success {}/{} ({:.1}%)  collisions {}  timeouts {}",
            self.episodes,
            self.successes,
            self.episodes,
            100.0 * self.success_rate,
            self.collisions,
            self.timeouts
        )?;
        write!(
            f,
            "completion time mean {}  p50 {}  p95 {}  max {}  grasps/episode {:.2}  missed {}  IK failures {}",
            secs(self.completion_time_mean_s),
            secs(self.completion_time_p50_s),
            secs(self.completion_time_p95_s),
            secs(self.completion_time_max_s),
            self.grasp_attempts_mean,
            self.missed_grasps,
            self.ik_failures
        )
    }
}

/// The task's objects at every step of an expert episode run in `config`'s scene (all
/// [`TaskObjects::None`] for lift), from the steps' goal extras.
pub fn episode_task_objects(config: &SceneConfig, steps: &[EpisodeStep]) -> Vec<TaskObjects> {
    steps
        .iter()
        .map(|step| TaskObjects::of_goal(config, step.goal.as_ref()))
        .collect()
}

/// The view of every step of an expert episode run in `config`'s scene: the measured joints and
/// aperture, the block's position and yaw ([`block_yaw_rad`]), and the turntable at `2π·rps·t`.
pub fn episode_views(config: &SceneConfig, steps: &[EpisodeStep]) -> Vec<SceneView> {
    let mut previous_yaw = None;
    steps
        .iter()
        .map(|step| {
            let block = step.block.map(f64::from);
            let yaw = block_yaw_rad(config, [block[0], block[1]], step.held, previous_yaw);
            previous_yaw = Some(yaw);
            SceneView::of_measured(
                &step.state,
                [block[0], block[1], block[2]],
                yaw,
                config.omega_rad_s() * step.time_s,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::DYNAMIC_TURNTABLE_RPS;

    /// Seeds of the success tests: 24 episodes per task, every block start different.
    const SEEDS: std::ops::Range<u64> = 0..24;

    fn run_many(rps: f64) -> Vec<EpisodeOutcome> {
        let config = EpisodeConfig::with_rps(rps);
        SEEDS
            .map(|seed| run_expert_episode(&config, seed).unwrap())
            .collect()
    }

    fn check_limits(outcome: &EpisodeOutcome, dt_s: f64) {
        let profile = abp_piper::profile();
        let mut previous: Option<&EpisodeStep> = None;
        let mut previous_velocity = [0.0; ACTION_DIM];
        for step in &outcome.steps {
            for d in 0..ACTION_DIM {
                let a = step.action[d];
                assert!(
                    a >= profile.position_min[d] && a <= profile.position_max[d],
                    "dim {d} = {a}"
                );
            }
            if let Some(p) = previous {
                for (d, previous_v) in previous_velocity.iter_mut().enumerate() {
                    let v = (step.action[d] - p.action[d]) / dt_s;
                    assert!(
                        v.abs() <= profile.max_velocity[d] + 1e-9,
                        "dim {d} speed {v}"
                    );
                    let acc = (v - *previous_v) / dt_s;
                    assert!(
                        acc.abs() <= profile.max_acceleration[d] + 1e-6,
                        "dim {d} accel {acc}"
                    );
                    *previous_v = v;
                }
            }
            previous = Some(step);
        }
    }

    fn check_successes(outcomes: &[EpisodeOutcome]) {
        let dt_s = 1.0 / DEFAULT_RATE_HZ;
        for outcome in outcomes {
            let r = &outcome.report;
            assert!(
                r.success(),
                "seed {} ended {:?} after {} ticks",
                r.seed,
                r.end,
                r.ticks
            );
            let done = r.completion_time_s.unwrap();
            assert!(
                done > 0.5 && done < EPISODE_TIMEOUT_S,
                "seed {}: {done} s",
                r.seed
            );
            // The episode ran POST_SUCCESS_S past success and stopped (within one tick).
            let last = outcome.steps.last().unwrap().time_s;
            assert!(last >= done + POST_SUCCESS_S - 1e-9 && last < done + POST_SUCCESS_S + dt_s);
            // The first successful step is at the completion time, and the block is held from then.
            let first = outcome.steps.iter().find(|s| s.success).unwrap();
            assert_eq!(first.time_s, done);
            assert!(outcome.steps.iter().filter(|s| s.success).all(|s| s.held));
            assert_eq!(r.ik_failures, 0, "seed {}", r.seed);
            check_limits(outcome, dt_s);
        }
    }

    #[test]
    fn expert_succeeds_on_the_static_turntable() {
        check_successes(&run_many(0.0));
    }

    #[test]
    fn expert_succeeds_on_the_dynamic_turntable() {
        let outcomes = run_many(DYNAMIC_TURNTABLE_RPS);
        check_successes(&outcomes);
        // The block really moved during the approach: at 0.1 rev/s and 3..8 cm it covers 1.9..5 cm/s.
        for o in &outcomes {
            let speed = f64::from(o.steps[0].block[3]).hypot(f64::from(o.steps[0].block[4]));
            assert!(
                (0.018..0.051).contains(&speed),
                "seed {}: {speed} m/s",
                o.report.seed
            );
        }
    }

    #[test]
    fn expert_copes_with_a_slower_noisier_arm() {
        // Not tuned to the default arm: half the tracking bandwidth, five times the measurement noise
        // and no acceleration headroom still succeed on the dynamic task, only later.
        let mut config = EpisodeConfig::with_rps(DYNAMIC_TURNTABLE_RPS);
        config.arm.natural_frequency_hz = 2.0;
        config.arm.joint_noise_rad *= 5.0;
        config.arm.gripper_noise *= 5.0;
        config.arm.acceleration_headroom = 1.0;
        let default_config = EpisodeConfig::with_rps(DYNAMIC_TURNTABLE_RPS);
        for seed in 0..8 {
            let slow = run_expert_episode(&config, seed).unwrap().report;
            let fast = run_expert_episode(&default_config, seed).unwrap().report;
            assert!(slow.success() && fast.success(), "seed {seed}: {slow:?}");
            assert!(
                slow.completion_time_s > fast.completion_time_s,
                "seed {seed}"
            );
        }
    }

    #[test]
    fn episodes_are_reproducible_from_their_seed() {
        let config = EpisodeConfig::with_rps(DYNAMIC_TURNTABLE_RPS);
        let a = run_expert_episode(&config, 5).unwrap();
        assert_eq!(a, run_expert_episode(&config, 5).unwrap());
        let b = run_expert_episode(&config, 6).unwrap();
        assert_ne!(a.steps[0].block, b.steps[0].block);
    }

    #[test]
    fn summary_counts_and_ranks() {
        let report = |seed, end, t: Option<f64>| EpisodeReport {
            seed,
            end,
            completion_time_s: t,
            grasp_attempts: 1,
            missed_grasps: 0,
            ik_failures: 0,
            ticks: 10,
        };
        let reports = [
            report(0, EpisodeEnd::Success, Some(3.0)),
            report(1, EpisodeEnd::Success, Some(1.0)),
            report(2, EpisodeEnd::Timeout, None),
            report(3, EpisodeEnd::Success, Some(2.0)),
            report(4, EpisodeEnd::Collision, None),
        ];
        let s = Summary::of(&reports);
        assert_eq!(
            (s.episodes, s.successes, s.collisions, s.timeouts),
            (5, 3, 1, 1)
        );
        assert_eq!(s.success_rate, 0.6);
        assert_eq!(s.completion_time_mean_s, Some(2.0));
        assert_eq!(s.completion_time_p50_s, Some(2.0));
        assert_eq!(s.completion_time_p95_s, Some(3.0));
        assert_eq!(s.completion_time_max_s, Some(3.0));
        assert_eq!(s.grasp_attempts_mean, 1.0);
        let empty = Summary::of(&[]);
        assert_eq!(
            (
                empty.episodes,
                empty.success_rate,
                empty.completion_time_mean_s
            ),
            (0, 0.0, None)
        );
    }

    #[test]
    fn refuses_bad_settings() {
        let mut config = EpisodeConfig::with_rps(0.0);
        config.rate_hz = 0.0;
        assert!(matches!(
            run_expert_episode(&config, 0),
            Err(EpisodeError::Config(_))
        ));
    }
}
