//! abp-world's scripted experts driving the MuJoCo world: the same expert the kinematic world's
//! recordings come from, acting on [`MujocoWorld::scene_state`] each control tick, in virtual time,
//! with two of its settings fitted to this world's arm and contacts ([`physics_expert_config`]):
//!
//! - **lead time**: the expert aims at where the block will be one lead time ahead, to cancel the
//!   arm's lag. abp-world's 0.1 s is the kinematic arm's (a 4 Hz critically damped joint response,
//!   0.08 s behind a ramp, plus half a tick of zero-order hold). The MuJoCo arm's position servos
//!   lag a ramp by `kv / kp` = 35 ms ([`MujocoWorld::servo_lag_s`]), and the expert's command runs
//!   one tick ahead of its target, less half a tick of hold: 35 - 33.3 + 16.7 = 18 ms at 30 Hz.
//!   With 0.1 s the tool ran about 80 ms ahead of the block on the turning table, 4.4 mm at 55 mm/s
//!   on a block 87 mm from the centre, just outside the expert's 4 mm close tolerance, so it
//!   descended beside the block and never closed (18 of the 19 failed dynamic stacks, both failed
//!   dynamic lifts).
//! - **rise after a lost push** ([`abp_world::expert::PushExpertConfig::rise_after_loss`]): the
//!   closed fingers' friction drags the block along while the push re-aims, so some pushes lose it;
//!   the expert then made for the next pre-push point at once, up and sideways from beside the
//!   block, and the fingers caught it and swept it off the platform or drove the arm into the table
//!   (every failed push, static and dynamic). Rising straight up first keeps the block on the
//!   platform for the next push.

use std::time::Duration;

use abp_world::scene::SceneState;

use abp_world::episode::EpisodeConfig;
use abp_world::expert::noise::{NoisyCommand, noise_seed};
use abp_world::expert::{ExpertConfig, Phase, ScriptedExpert};
use abp_world::kinematics::PiperKinematics;
use abp_world::world::{EpisodeSeeds, TaskOutcome, World, WorldError, WorldState};

use crate::world::{ACTION_DIM, MujocoWorld};

/// `expert`'s settings fitted to `world`'s arm at the control rate `rate_hz` (see the module
/// documentation): the lead time is the servos' lag ([`MujocoWorld::servo_lag_s`]) less half a
/// tick (the command runs a tick ahead of its target; the hold adds half a tick back), never
/// negative, and a lost push rises before it approaches again. The other settings are `expert`'s.
pub fn physics_expert_config(
    expert: &ExpertConfig,
    world: &MujocoWorld,
    rate_hz: f64,
) -> ExpertConfig {
    let mut config = expert.clone();
    config.lead_time_s = (world.servo_lag_s() - 0.5 / rate_hz).max(0.0);
    config.push.rise_after_loss = true;
    config
}

/// The millimetres by which the fingers must close past the block's width, with neither holding
/// it, for [`MissedGrasps`] to count a missed grasp: well beyond the fingers' squeeze of a held
/// block (about a millimetre) and the flicker of a grasp that loses a contact for a tick.
pub const MISSED_GRASP_MARGIN_M: f64 = 0.005;

/// Missed grasps in the MuJoCo world, which the expert needs to reopen after one: the kinematic
/// scene counts them by its grasp rule ([`SceneState::missed_grasps`]); here, where the contacts
/// decide, a grasp missed when, while the expert closes the gripper on the block ([`Phase::Close`]),
/// the measured aperture closes [`MISSED_GRASP_MARGIN_M`] past the block's width with the block not
/// held, after the gripper was open wider than the block. (A push's closed fingers are no grasp.) Without
/// it the expert closed on nothing stayed in its close phase, following the block with the gripper
/// shut until the timeout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissedGrasps {
    /// Apertures (fractions of the full opening): the block's width, and the miss threshold.
    block_aperture: f64,
    missed_below: f64,
    armed: bool,
    count: u32,
}

impl MissedGrasps {
    /// The counter for `config`'s block and gripper.
    pub fn new(config: &EpisodeConfig) -> Self {
        let opening = config.scene.gripper_max_opening_m;
        Self {
            block_aperture: config.scene.block_size_m / opening,
            missed_below: (config.scene.block_size_m - MISSED_GRASP_MARGIN_M) / opening,
            armed: false,
            count: 0,
        }
    }

    /// Updates the count from `scene` (this tick's state) with the expert in `phase`, and writes it
    /// into `scene.missed_grasps`.
    pub fn update(&mut self, scene: &mut SceneState, phase: Phase) {
        let aperture = scene.gripper_aperture;
        if scene.held {
            self.armed = false;
        } else if aperture > self.block_aperture {
            self.armed = true;
        } else if self.armed && phase == Phase::Close && aperture < self.missed_below {
            self.armed = false;
            self.count += 1;
        }
        scene.missed_grasps = self.count;
    }

    /// Missed grasps counted so far.
    pub fn count(&self) -> u32 {
        self.count
    }
}

/// Ticks the two-finger contact of a grasp being lifted may be lost before the expert counts the
/// block as lost (and reopens): 100 ms at 30 Hz.
pub const LOST_GRASP_TICKS: u32 = 3;

/// A lifted grasp is lost only after [`LOST_GRASP_TICKS`] ticks without both fingers' contact. Under
/// the DART noise (`abp_world::expert::noise`) a fresh grasp often loses one finger's contact for a
/// single tick while the fingers still pinch the block; the expert then reopened (opening the
/// gripper on a block it held, in 51 of 394 noisy lifts) instead of lifting it. Applied only to
/// episodes with `config.action_noise`, so that recordings without noise stay byte for byte what
/// they were; the clean expert shows the same flicker in 12 of 400 dynamic lifts (seeds 0..399),
/// where applying it too would change those recordings.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LostGrasp {
    unheld_ticks: u32,
}

impl LostGrasp {
    /// With the expert lifting (`phase` [`Phase::Lift`]), reports the block still held in `scene`
    /// for the first [`LOST_GRASP_TICKS`] - 1 ticks without contact.
    pub fn update(&mut self, scene: &mut SceneState, phase: Phase) {
        if phase == Phase::Lift && !scene.held {
            self.unheld_ticks += 1;
            if self.unheld_ticks < LOST_GRASP_TICKS {
                scene.held = true;
            }
        } else {
            self.unheld_ticks = 0;
        }
    }
}

/// How one expert episode in the MuJoCo world ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertRun {
    /// The outcome at the end (success, collision, or running at the timeout).
    pub outcome: TaskOutcome,
    /// When success was first reached, seconds.
    pub completion_time_s: Option<f64>,
    /// Grasps (ticks at which the block became held).
    pub grasp_attempts: u32,
    /// Grasps that closed on nothing ([`MissedGrasps`]).
    pub missed_grasps: u32,
    /// Control ticks run.
    pub ticks: u64,
    /// World time simulated, seconds.
    pub simulated_s: f64,
}

/// Runs the scripted expert of `config`'s task in `world` (built with the same `config`), with its
/// settings fitted to the world ([`physics_expert_config`] of `config.expert`), for the episode
/// `seeds`, at the config's rate until success plus its post-success time, a collision, or
/// the timeout. With `config.action_noise` the world is sent the expert's commands plus the noise of
/// the episode seed (`noise_seed(seeds.episode)`, as in abp-world's kinematic episodes).
///
/// # Errors
/// [`WorldError`] if the world cannot reset or step, or refuses a command; the expert's own errors
/// as [`WorldError::Episode`].
pub fn run_expert_episode(
    world: &mut MujocoWorld,
    config: &EpisodeConfig,
    seeds: EpisodeSeeds,
) -> Result<ExpertRun, WorldError> {
    run_expert_episode_with(world, config, seeds, |_| Ok(()))
}

/// One control tick of an expert episode, as [`run_expert_episode_ticks`] hands it out: what the
/// world published after the step and what the expert chose from it (a recording's row).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertTick {
    /// The state the world published after the step.
    pub state: WorldState,
    /// The measured joints and aperture the expert read (with the arm's noise).
    pub measured: [f64; ACTION_DIM],
    /// The expert's command for this tick (its clean command: what a recording's action columns
    /// hold).
    pub action: [f64; ACTION_DIM],
    /// The command sent to the world: `action`, or with `config.action_noise` the expert's command
    /// plus the episode's noise, inside the arm's limits ([`abp_world::expert::noise`]).
    pub executed: [f64; ACTION_DIM],
    /// The expert's phase once it chose the command (as abp-world's episodes record it).
    pub phase: Phase,
    /// Whether the block was held (both fingers touching it).
    pub held: bool,
}

/// As [`run_expert_episode`], calling `on_tick` with each tick's published state (after the step,
/// before the command): to render the cameras, say.
///
/// # Errors
/// As [`run_expert_episode`], and what `on_tick` returns.
pub fn run_expert_episode_with(
    world: &mut MujocoWorld,
    config: &EpisodeConfig,
    seeds: EpisodeSeeds,
    mut on_tick: impl FnMut(&WorldState) -> Result<(), WorldError>,
) -> Result<ExpertRun, WorldError> {
    run_expert_episode_ticks(world, config, seeds, |tick| on_tick(&tick.state)).map(|(run, _)| run)
}

/// As [`run_expert_episode`], calling `on_tick` with each tick's state, command and phase (after the
/// expert chose, before the command is applied): what a recording of the episode writes. Also
/// returns the ticks on which the expert's IK did not converge.
///
/// # Errors
/// As [`run_expert_episode`], and what `on_tick` returns.
pub fn run_expert_episode_ticks(
    world: &mut MujocoWorld,
    config: &EpisodeConfig,
    seeds: EpisodeSeeds,
    mut on_tick: impl FnMut(&ExpertTick) -> Result<(), WorldError>,
) -> Result<(ExpertRun, u32), WorldError> {
    let episode = |e: abp_world::expert::ExpertError| WorldError::Episode(Box::new(e));
    world.reset(seeds)?;
    let mut expert = ScriptedExpert::new(
        physics_expert_config(&config.expert, world, config.rate_hz),
        config.scene.clone(),
        PiperKinematics::piper(),
        world.profile().clone(),
    )
    .map_err(episode)?;
    let mut noisy = config.action_noise.as_ref().map(|spec| {
        NoisyCommand::new(
            spec,
            world.profile().clone(),
            1.0 / config.rate_hz,
            noise_seed(seeds.episode),
        )
    });
    let mut missed = MissedGrasps::new(config);
    // With noise only, so that recordings without it stay what they were (see LostGrasp).
    let mut lost = config.action_noise.is_some().then(LostGrasp::default);
    let max_ticks = (config.timeout_s * config.rate_hz).ceil() as u64;
    let tick = |k: u64| Duration::from_secs_f64(k as f64 / config.rate_hz);
    let mut measured = [0.0; ACTION_DIM];
    let monitor = world.monitor();
    world.start(Duration::ZERO)?;
    let mut ticks = 0;
    let mut now = Duration::ZERO;
    for k in 0..max_ticks {
        now = tick(k);
        ticks = k + 1;
        world.step_to(now, &mut measured)?;
        let state = monitor.latest();
        let mut scene = world.scene_state();
        let held = scene.held;
        if let Some(lost) = lost.as_mut() {
            lost.update(&mut scene, expert.phase());
        }
        missed.update(&mut scene, expert.phase());
        let action = expert.act(&measured, &scene).map_err(episode)?;
        let executed = noisy
            .as_mut()
            .map_or(action, |n| n.execute(&action, expert.phase()));
        on_tick(&ExpertTick {
            state,
            measured,
            action,
            executed,
            phase: expert.phase(),
            held,
        })?;
        world.apply(now, &executed)?;
        match state.outcome {
            TaskOutcome::Running => {}
            TaskOutcome::Collision => break,
            TaskOutcome::Success => {
                let done = state.completion_time_s.unwrap_or(scene.time_s);
                if scene.time_s >= done + config.post_success_s {
                    break;
                }
            }
        }
    }
    world.stop(now)?;
    let state = monitor.latest();
    Ok((
        ExpertRun {
            outcome: state.outcome,
            completion_time_s: state.completion_time_s,
            grasp_attempts: state.grasp_attempts,
            missed_grasps: missed.count(),
            ticks,
            simulated_s: now.as_secs_f64(),
        },
        expert.ik_failures(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use abp_world::scene::Outcome;
    use nalgebra::Vector3;

    fn scene(aperture: f64, held: bool) -> SceneState {
        SceneState {
            time_s: 0.0,
            block_position_m: Vector3::zeros(),
            block_velocity_m_s: Vector3::zeros(),
            tcp_position_m: Vector3::zeros(),
            gripper_aperture: aperture,
            held,
            grasp_attempts: 0,
            missed_grasps: 0,
            outcome: Outcome::Running,
            goal: None,
            stacked: false,
        }
    }

    #[test]
    fn a_grasp_misses_when_the_fingers_close_past_the_block_unheld() {
        let config = EpisodeConfig::with_rps(0.1);
        let opening = config.scene.gripper_max_opening_m;
        // 40 mm block, 70 mm stroke: the block is 0.571 of the opening, the miss 35 mm = 0.5.
        let block = config.scene.block_size_m / opening;
        let miss = (config.scene.block_size_m - MISSED_GRASP_MARGIN_M) / opening;
        let mut m = MissedGrasps::new(&config);
        let count = |m: &mut MissedGrasps, a: f64, held: bool, phase: Phase| {
            let mut s = scene(a, held);
            m.update(&mut s, phase);
            s.missed_grasps
        };
        // Not armed until open wider than the block.
        assert_eq!(count(&mut m, miss - 0.01, false, Phase::Close), 0);
        assert_eq!(count(&mut m, block + 0.01, false, Phase::Descend), 0);
        // Closing onto the block's width, or past it while holding: no miss.
        assert_eq!(count(&mut m, miss + 0.001, false, Phase::Close), 0);
        assert_eq!(count(&mut m, miss - 0.01, true, Phase::Close), 0);
        // Held disarms; reopened, then closed past the block unheld: one miss, counted once.
        assert_eq!(count(&mut m, block + 0.2, false, Phase::Reopen), 0);
        assert_eq!(count(&mut m, miss - 0.001, false, Phase::Close), 1);
        assert_eq!(count(&mut m, 0.1, false, Phase::Close), 1);
        // A push's closed fingers are no grasp.
        assert_eq!(count(&mut m, block + 0.2, false, Phase::Approach), 1);
        assert_eq!(count(&mut m, 0.1, false, Phase::Push), 1);
        assert_eq!(m.count(), 1);
    }

    #[test]
    fn a_lifted_grasp_is_lost_after_three_ticks_without_contact() {
        let mut lost = LostGrasp::default();
        let held_after = |lost: &mut LostGrasp, held: bool, phase: Phase| {
            let mut s = scene(0.5, held);
            lost.update(&mut s, phase);
            s.held
        };
        // One and two ticks without contact while lifting still read held; contact back resets.
        assert!(held_after(&mut lost, false, Phase::Lift));
        assert!(held_after(&mut lost, false, Phase::Lift));
        assert!(held_after(&mut lost, true, Phase::Lift));
        assert!(held_after(&mut lost, false, Phase::Lift));
        assert!(held_after(&mut lost, false, Phase::Lift));
        assert!(!held_after(&mut lost, false, Phase::Lift));
        // Outside the lift the contact is what it is.
        let mut lost = LostGrasp::default();
        assert!(!held_after(&mut lost, false, Phase::Close));
    }
}
