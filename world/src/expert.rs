//! The scripted expert: a privileged controller that sees the block and the turntable's motion, and
//! picks the block up.
//!
//! Phases, each tick: **approach** (tool pointing down, hovering above where the block will be one
//! lead time ahead), **descend** (lower at a fixed speed while tracking the block), **close** (close the
//! gripper once the tool centre point is within the expert's tolerance of the block centre, still
//! tracking), **lift** (raise the held block), **hold** (after success). A grasp that misses sends it to
//! **reopen** (open, rise to the hover height) and then to approach again.
//!
//! Every tick it solves the IK for the phase's Cartesian target (warm-started from the previous
//! solution) and moves its joint command toward that solution no faster than a fraction of the robot
//! profile's velocity and acceleration limits, inside the joint limits; the gripper command is limited
//! the same way. The lead time compensates the arm's tracking lag (a 4 Hz critically damped response
//! lags a ramp by 2ζ/ω ≈ 0.08 s) plus half a tick of zero-order hold.
//!
//! **Headroom for the policies trained on it.** The client's safety layer enforces the profile's limits
//! (the Piper's 5 rad/s² from `shared/docs/piper.md`) on whatever a policy commands, and a policy
//! reproduces the expert through its chunk's B-spline fit, which overshoots what it fits: the
//! acceleration of a time-optimal (bang-bang) move, and the position of a gripper closing onto the end
//! of its range; and a policy's own noise about a gripper parked on that end is clamped on every other
//! tick. So the expert accelerates at half the limits (not at 80 %), and its gripper opens to 0.9
//! and closes to 0.1 of its 70 mm stroke (63 mm, clear of the 40 mm block, and 7 mm, well inside it)
//! rather than to the range's ends. Measured on 10 episodes per task (`abp-sim expert`, which puts the
//! expert's B-spline training targets through the client's safety filter): the targets' limited share
//! fell from 23 % (lift), 4.4 % (push) and 30 % (stack), mostly the gripper's position and j1's
//! acceleration, to 0.1..0.7 %, for about 0.3 s more per episode; the expert's own commands are
//! limited on no tick either way.
//!
//! The phases above are the lift task's. The scene's task ([`SceneConfig::task`]) picks the phases
//! the expert runs; the IK, the limits and the tracking are shared:
//! - `push` ([`PushExpertConfig`]): approach a point behind the block with closed fingers, descend,
//!   **push** it into the zone, hold;
//! - `stack` ([`StackExpertConfig`]): pick as in lift, then **carry** it above the base block,
//!   **place** it, **release** it, hold.

pub mod noise;
mod push;
mod stack;

pub use push::PushExpertConfig;
pub use stack::StackExpertConfig;

use nalgebra::Vector3;

use super::kinematics::{IkConfig, NUM_JOINTS, PiperKinematics};
use super::scene::{Outcome, SceneConfig, SceneState};
use super::task::Task;
use abp_robot::RobotProfile;

/// Action dimensions: 6 joints, then the gripper aperture.
pub const ACTION_DIM: usize = NUM_JOINTS + 1;

/// Posture the first IK solve starts from (turned toward the target by J1): elbow up, wrist bent down,
/// the posture the arm works in over the turntable.
pub const WORKING_SEED_RAD: [f64; NUM_JOINTS] = [0.0, 1.5, -1.5, 0.0, 0.5, 0.0];

/// The expert's phase. `code()` is the number the recordings store.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Move above the block's predicted position.
    Approach,
    /// Lower onto the block while tracking it.
    Descend,
    /// Close the gripper while tracking the block.
    Close,
    /// Raise the held block.
    Lift,
    /// Success reached: hold still.
    Hold,
    /// A grasp missed: open and rise before approaching again.
    Reopen,
    /// Push: move the closed fingers through the block toward the zone.
    Push,
    /// Stack: carry the held block above the base block.
    Carry,
    /// Stack: lower the held block onto the base block.
    Place,
    /// Stack: open the gripper above the base block.
    Release,
}

impl Phase {
    /// The phase's number in recordings: approach 0, descend 1, close 2, lift 3, hold 4, reopen 5,
    /// push 6, carry 7, place 8, release 9.
    pub fn code(self) -> u8 {
        match self {
            Phase::Approach => 0,
            Phase::Descend => 1,
            Phase::Close => 2,
            Phase::Lift => 3,
            Phase::Hold => 4,
            Phase::Reopen => 5,
            Phase::Push => 6,
            Phase::Carry => 7,
            Phase::Place => 8,
            Phase::Release => 9,
        }
    }
}

/// Settings of the scripted expert.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Height of the hover point above the block centre, metres.
    pub hover_height_m: f64,
    /// Height above the block's resting height the expert lifts it to, metres (above the scene's
    /// success height, so success is reached while still rising).
    pub lift_height_m: f64,
    /// Descent speed of the Cartesian target, m/s.
    pub descend_speed_m_s: f64,
    /// Lift speed of the Cartesian target, m/s.
    pub lift_speed_m_s: f64,
    /// How far ahead the expert predicts the block's position, seconds.
    pub lead_time_s: f64,
    /// Distance from the hover point at which the approach is done, metres.
    pub approach_tolerance_m: f64,
    /// Horizontal distance from the block centre at which the expert closes, metres (inside the
    /// scene's grasp tolerance, with margin for the motion while the fingers close).
    pub close_tolerance_xy_m: f64,
    /// Vertical distance from the block centre at which the expert closes, metres.
    pub close_tolerance_z_m: f64,
    /// Acceleration of the Cartesian target's vertical motion (descent and lift start and stop
    /// smoothly), m/s².
    pub vertical_acceleration_m_s2: f64,
    /// Fraction of the profile's velocity limits the expert commands.
    pub velocity_fraction: f64,
    /// Fraction of the profile's acceleration limits the expert commands (0.5: the B-spline fit of its
    /// moves stays under the limits, see the module documentation).
    pub acceleration_fraction: f64,
    /// Gripper command when open (0.9, not the range's end 1: a policy's fit of it overshoots).
    pub gripper_open: f64,
    /// Gripper command when closed (0.1, not the range's end 0, as above; still well inside the block's
    /// width, so the fingers close on it).
    pub gripper_closed: f64,
    /// Measured aperture above which a reopened gripper counts as open.
    pub reopened_aperture: f64,
    /// IK settings.
    pub ik: IkConfig,
    /// The push task's settings.
    pub push: PushExpertConfig,
    /// The stack task's settings.
    pub stack: StackExpertConfig,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            hover_height_m: 0.06,
            lift_height_m: 0.08,
            descend_speed_m_s: 0.10,
            lift_speed_m_s: 0.10,
            vertical_acceleration_m_s2: 0.5,
            lead_time_s: 0.10,
            approach_tolerance_m: 0.01,
            close_tolerance_xy_m: 0.004,
            close_tolerance_z_m: 0.004,
            velocity_fraction: 0.8,
            acceleration_fraction: 0.5,
            gripper_open: 0.9,
            gripper_closed: 0.1,
            reopened_aperture: 0.85,
            ik: IkConfig::default(),
            push: PushExpertConfig::default(),
            stack: StackExpertConfig::default(),
        }
    }
}

/// Why the expert could not act.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExpertError {
    /// The robot profile is not a 6-joint arm plus gripper, or a buffer has the wrong length.
    #[error("expected {expected} dimensions, got {got}")]
    Dimension {
        /// 7.
        expected: usize,
        /// The length found.
        got: usize,
    },
    /// A setting is out of range.
    #[error("bad expert setting: {0}")]
    Config(String),
    /// A measured value is NaN or infinite.
    #[error("measured state is not finite")]
    NotFinite,
}

/// The scripted expert. One instance per episode.
#[derive(Debug, Clone)]
pub struct ScriptedExpert {
    config: ExpertConfig,
    scene: SceneConfig,
    kinematics: PiperKinematics,
    profile: RobotProfile,
    phase: Phase,
    /// Last command and its velocity (per tick), per action dimension.
    command: [f64; ACTION_DIM],
    command_velocity: [f64; ACTION_DIM],
    /// Last desired joints from the IK (the warm start) and the desired gripper aperture.
    desired: Option<[f64; ACTION_DIM]>,
    last_time_s: Option<f64>,
    /// Cartesian target height while descending or lifting, metres, and its vertical speed, m/s.
    target_z_m: f64,
    target_z_velocity_m_s: f64,
    /// Horizontal position held while lifting, metres.
    lift_xy_m: [f64; 2],
    missed_at_close: u32,
    ik_failures: u32,
    /// Push: the unit push direction (block toward zone), the pre-push point, and the push point
    /// with its velocity, all in the turntable's frame (metres, m/s).
    push_dir: [f64; 2],
    push_start_m: [f64; 2],
    push_point_m: [f64; 2],
    push_velocity_m_s: [f64; 2],
    /// Stack: the block's horizontal offset from the tool centre point when it was released, metres.
    release_offset_m: [f64; 2],
}

impl ScriptedExpert {
    /// An expert for `scene` driving an arm with `profile` (6 joints + gripper).
    ///
    /// # Errors
    /// [`ExpertError::Dimension`] for a profile that is not 7-dimensional; [`ExpertError::Config`] for a
    /// non-positive speed, tolerance or fraction above 1.
    pub fn new(
        config: ExpertConfig,
        scene: SceneConfig,
        kinematics: PiperKinematics,
        profile: RobotProfile,
    ) -> Result<Self, ExpertError> {
        if profile.dof() != ACTION_DIM
            || profile.max_velocity.len() != ACTION_DIM
            || profile.max_acceleration.len() != ACTION_DIM
            || profile.position_min.len() != ACTION_DIM
            || profile.position_max.len() != ACTION_DIM
        {
            return Err(ExpertError::Dimension {
                expected: ACTION_DIM,
                got: profile.dof(),
            });
        }
        for (name, v) in [
            ("hover_height_m", config.hover_height_m),
            ("lift_height_m", config.lift_height_m),
            ("descend_speed_m_s", config.descend_speed_m_s),
            ("lift_speed_m_s", config.lift_speed_m_s),
            (
                "vertical_acceleration_m_s2",
                config.vertical_acceleration_m_s2,
            ),
            ("approach_tolerance_m", config.approach_tolerance_m),
            ("close_tolerance_xy_m", config.close_tolerance_xy_m),
            ("close_tolerance_z_m", config.close_tolerance_z_m),
        ]
        .into_iter()
        .chain(config.push.positive())
        .chain(config.stack.positive())
        {
            if !(v.is_finite() && v > 0.0) {
                return Err(ExpertError::Config(format!("{name} = {v} must be > 0")));
            }
        }
        for (name, v) in [
            ("velocity_fraction", config.velocity_fraction),
            ("acceleration_fraction", config.acceleration_fraction),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err(ExpertError::Config(format!(
                    "{name} = {v} must lie in (0, 1]"
                )));
            }
        }
        if !(config.lead_time_s.is_finite() && config.lead_time_s >= 0.0) {
            return Err(ExpertError::Config("lead_time_s must be >= 0".to_owned()));
        }
        Ok(Self {
            config,
            scene,
            kinematics,
            profile,
            phase: Phase::Approach,
            command: [0.0; ACTION_DIM],
            command_velocity: [0.0; ACTION_DIM],
            desired: None,
            last_time_s: None,
            target_z_m: 0.0,
            target_z_velocity_m_s: 0.0,
            lift_xy_m: [0.0; 2],
            missed_at_close: 0,
            ik_failures: 0,
            push_dir: [1.0, 0.0],
            push_start_m: [0.0; 2],
            push_point_m: [0.0; 2],
            push_velocity_m_s: [0.0; 2],
            release_offset_m: [0.0; 2],
        })
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Ticks on which the IK did not converge (the expert then held its previous target).
    pub fn ik_failures(&self) -> u32 {
        self.ik_failures
    }

    /// The next action (6 joint targets in rad, gripper aperture in [0, 1]) from the arm's measured state
    /// and the scene after this tick's step. The first call returns the measured position (the command
    /// starts where the arm is).
    ///
    /// # Errors
    /// [`ExpertError::Dimension`] if `measured` is not 7 values, [`ExpertError::NotFinite`] if one
    /// of them is NaN or infinite.
    pub fn act(
        &mut self,
        measured: &[f64],
        scene: &SceneState,
    ) -> Result<[f64; ACTION_DIM], ExpertError> {
        if measured.len() != ACTION_DIM {
            return Err(ExpertError::Dimension {
                expected: ACTION_DIM,
                got: measured.len(),
            });
        }
        if !measured.iter().all(|v| v.is_finite()) {
            return Err(ExpertError::NotFinite);
        }
        let time_s = scene.time_s;
        let Some(last_time_s) = self.last_time_s.filter(|last| time_s > *last) else {
            if self.last_time_s.is_none() {
                for (c, (m, (lo, hi))) in self.command.iter_mut().zip(
                    measured.iter().zip(
                        self.profile
                            .position_min
                            .iter()
                            .zip(&self.profile.position_max),
                    ),
                ) {
                    *c = m.clamp(*lo, *hi);
                }
                self.last_time_s = Some(time_s);
            }
            return Ok(self.command);
        };
        let dt_s = time_s - last_time_s;
        self.last_time_s = Some(time_s);

        self.update_phase(scene, dt_s);
        let (target_m, gripper) = self.phase_target(scene);
        let mut desired = self.desired.unwrap_or(self.command);
        desired[NUM_JOINTS] = gripper;
        let mut seed = [0.0; NUM_JOINTS];
        match self.desired {
            Some(d) => seed.copy_from_slice(&d[..NUM_JOINTS]),
            None => {
                seed = WORKING_SEED_RAD;
                seed[0] = target_m.y.atan2(target_m.x);
            }
        }
        match self
            .kinematics
            .solve_tool_down(&target_m, &seed, &self.config.ik)
        {
            Ok(solution) => desired[..NUM_JOINTS].copy_from_slice(&solution.q_rad),
            Err(_) => {
                // Hold the previous target (on the first tick: the arm's position) rather than chase a
                // configuration that misses.
                self.ik_failures += 1;
            }
        }
        let previous_desired = self.desired.unwrap_or(desired);
        self.desired = Some(desired);
        self.track(&desired, &previous_desired, dt_s);
        Ok(self.command)
    }

    /// Phase transitions from what the scene shows, by the scene's task.
    fn update_phase(&mut self, scene: &SceneState, dt_s: f64) {
        match self.scene.task {
            Task::Lift => self.update_lift_phase(scene, dt_s),
            Task::Push => self.update_push_phase(scene, dt_s),
            Task::Stack => self.update_stack_phase(scene, dt_s),
        }
    }

    /// The Cartesian target of the tool centre point and the gripper command, by the scene's task.
    fn phase_target(&self, scene: &SceneState) -> (Vector3<f64>, f64) {
        match self.scene.task {
            Task::Lift => self.lift_target(scene),
            Task::Push => self.push_target(scene),
            Task::Stack => self.stack_target(scene),
        }
    }

    /// Phase transitions of the lift task (and of the stack task's pick).
    fn update_lift_phase(&mut self, scene: &SceneState, dt_s: f64) {
        let tcp = scene.tcp_position_m;
        let block = scene.block_position_m;
        let resting_z = self.scene.resting_z_m();
        if scene.outcome == Outcome::Success && self.phase != Phase::Hold {
            self.phase = Phase::Hold;
        }
        match self.phase {
            Phase::Approach => {
                let hover = Vector3::new(block.x, block.y, resting_z + self.config.hover_height_m);
                if !scene.held && (tcp - hover).norm() <= self.config.approach_tolerance_m {
                    self.phase = Phase::Descend;
                    self.target_z_m = hover.z;
                    self.target_z_velocity_m_s = 0.0;
                }
            }
            Phase::Descend => {
                self.move_target_z(block.z, self.config.descend_speed_m_s, dt_s);
                let offset = tcp - block;
                if offset.xy().norm() <= self.config.close_tolerance_xy_m
                    && offset.z.abs() <= self.config.close_tolerance_z_m
                {
                    self.phase = Phase::Close;
                    self.missed_at_close = scene.missed_grasps;
                }
            }
            Phase::Close => {
                if scene.held {
                    self.phase = Phase::Lift;
                    self.lift_xy_m = [tcp.x, tcp.y];
                    self.target_z_m = tcp.z;
                    self.target_z_velocity_m_s = 0.0;
                } else if scene.missed_grasps > self.missed_at_close {
                    self.phase = Phase::Reopen;
                }
            }
            Phase::Lift => {
                if !scene.held {
                    self.phase = Phase::Reopen;
                } else {
                    let top = resting_z + self.config.lift_height_m;
                    self.move_target_z(top, self.config.lift_speed_m_s, dt_s);
                }
            }
            Phase::Reopen => {
                if scene.gripper_aperture >= self.config.reopened_aperture {
                    self.phase = Phase::Approach;
                }
            }
            Phase::Hold => {
                // Finish the lift smoothly and stay there.
                let top = resting_z + self.config.lift_height_m;
                self.move_target_z(top, self.config.lift_speed_m_s, dt_s);
            }
            // Phases of the other tasks: never entered in lift.
            Phase::Push | Phase::Carry | Phase::Place | Phase::Release => {}
        }
    }

    /// Moves the target height toward `goal_z_m` at up to `speed_m_s`, speeding up and braking at the
    /// vertical acceleration so it arrives at rest.
    fn move_target_z(&mut self, goal_z_m: f64, speed_m_s: f64, dt_s: f64) {
        let a = self.config.vertical_acceleration_m_s2;
        let error = goal_z_m - self.target_z_m;
        let braking = braking_speed(error.abs(), a, dt_s);
        let goal_velocity = (error.signum() * braking).clamp(-speed_m_s, speed_m_s);
        let previous = self.target_z_velocity_m_s;
        let velocity = goal_velocity.clamp(previous - a * dt_s, previous + a * dt_s);
        self.target_z_m += velocity * dt_s;
        self.target_z_velocity_m_s = velocity;
    }

    /// The Cartesian target of the tool centre point and the gripper command of the lift task's
    /// phase (and of the stack task's pick).
    fn lift_target(&self, scene: &SceneState) -> (Vector3<f64>, f64) {
        let resting_z = self.scene.resting_z_m();
        let ahead = if scene.held {
            scene.block_position_m
        } else {
            self.scene
                .predict_on_table(&scene.block_position_m, self.config.lead_time_s)
        };
        let hover_z = resting_z + self.config.hover_height_m;
        let open = self.config.gripper_open;
        let closed = self.config.gripper_closed;
        match self.phase {
            Phase::Approach
            | Phase::Reopen
            | Phase::Push
            | Phase::Carry
            | Phase::Place
            | Phase::Release => (Vector3::new(ahead.x, ahead.y, hover_z), open),
            Phase::Descend => (Vector3::new(ahead.x, ahead.y, self.target_z_m), open),
            Phase::Close => (
                Vector3::new(ahead.x, ahead.y, scene.block_position_m.z),
                closed,
            ),
            Phase::Lift | Phase::Hold => (
                Vector3::new(self.lift_xy_m[0], self.lift_xy_m[1], self.target_z_m),
                closed,
            ),
        }
    }

    /// Moves the command toward `desired` within the velocity and acceleration limits: the command
    /// follows the desired point's own velocity, plus a correction no faster than it can brake from.
    fn track(
        &mut self,
        desired: &[f64; ACTION_DIM],
        previous_desired: &[f64; ACTION_DIM],
        dt_s: f64,
    ) {
        for d in 0..ACTION_DIM {
            let v_max = self.profile.max_velocity[d] * self.config.velocity_fraction;
            let a_max = self.profile.max_acceleration[d] * self.config.acceleration_fraction;
            let target_velocity = ((desired[d] - previous_desired[d]) / dt_s).clamp(-v_max, v_max);
            let error = desired[d] - self.command[d];
            let braking = braking_speed(error.abs(), a_max, dt_s);
            let correction = error.signum() * braking;
            let goal = (target_velocity + correction).clamp(-v_max, v_max);
            let previous = self.command_velocity[d];
            let velocity = goal.clamp(previous - a_max * dt_s, previous + a_max * dt_s);
            let next = (self.command[d] + velocity * dt_s)
                .clamp(self.profile.position_min[d], self.profile.position_max[d]);
            self.command_velocity[d] = (next - self.command[d]) / dt_s;
            self.command[d] = next;
        }
    }
}

/// The highest speed from which a command that moves `speed · dt_s` per step and slows by
/// `accel · dt_s` per step stops within `distance` (exactly on it when it brakes all the way): with
/// m = the most whole braking steps that fit, `distance / ((m + 1) dt) + accel · dt · m / 2`. For a
/// distance under one step this is `distance / dt` (arrive in one step); for long ones it approaches
/// the continuous `sqrt(2 · accel · distance)`. Following it gives the discrete time-optimal approach
/// with no overshoot.
pub fn braking_speed(distance: f64, accel: f64, dt_s: f64) -> f64 {
    if !(distance > 0.0 && accel > 0.0 && dt_s > 0.0) {
        return 0.0;
    }
    let step_m = accel * dt_s * dt_s;
    // Largest m with step · m (m + 1) / 2 <= distance.
    let m = ((-1.0 + (1.0 + 8.0 * distance / step_m).sqrt()) / 2.0).floor();
    distance / ((m + 1.0) * dt_s) + accel * dt_s * m / 2.0
}

#[cfg(test)]
mod task_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::TurntableScene;
    use std::time::Duration;

    fn expert() -> ScriptedExpert {
        ScriptedExpert::new(
            ExpertConfig::default(),
            SceneConfig::static_table(),
            PiperKinematics::piper(),
            abp_piper::profile(),
        )
        .unwrap()
    }

    /// Runs the expert's own `track` from rest at `start` toward `desired(k)` for `steps` ticks and
    /// returns the commands; checks the velocity and acceleration fractions on every step.
    fn run_track(
        start: [f64; ACTION_DIM],
        desired: impl Fn(usize) -> [f64; ACTION_DIM],
        steps: usize,
    ) -> Vec<[f64; ACTION_DIM]> {
        let mut e = expert();
        let dt_s = 1.0 / 30.0;
        e.command = start;
        e.command_velocity = [0.0; ACTION_DIM];
        let mut out = Vec::with_capacity(steps);
        for k in 0..steps {
            let (now, before) = (desired(k), desired(k.saturating_sub(1)));
            let v_before = e.command_velocity;
            e.track(&now, &before, dt_s);
            for (d, &v_prev) in v_before.iter().enumerate() {
                let v_max = e.profile.max_velocity[d] * e.config.velocity_fraction;
                let a_max = e.profile.max_acceleration[d] * e.config.acceleration_fraction;
                let v = e.command_velocity[d];
                assert!(
                    v.abs() <= v_max * (1.0 + 1e-12),
                    "step {k} dim {d}: {v} over {v_max}"
                );
                assert!(
                    (v - v_prev).abs() <= a_max * dt_s * (1.0 + 1e-12),
                    "step {k} dim {d}: velocity change {} over {}",
                    v - v_prev,
                    a_max * dt_s
                );
            }
            out.push(e.command);
        }
        out
    }

    #[test]
    fn tracking_reaches_a_still_target_without_overshoot() {
        // Each joint its own distance, from a fraction of a millimetre's worth to most of its range.
        let start = [0.0, 0.5, -0.5, 0.0, 0.0, 0.0, 0.0];
        let target = [1e-4, 2.5, -2.4, 0.3, -1.0, 2.0, 1.0];
        let commands = run_track(start, |_| target, 600);
        for d in 0..ACTION_DIM {
            let toward = (target[d] - start[d]).signum();
            for (k, c) in commands.iter().enumerate() {
                assert!(
                    (c[d] - target[d]) * toward <= 1e-9,
                    "dim {d} step {k}: overshoot to {} past {}",
                    c[d],
                    target[d]
                );
            }
            let last = commands[commands.len() - 1][d];
            assert!(
                (last - target[d]).abs() < 1e-9,
                "dim {d}: stopped at {last}"
            );
        }
    }

    #[test]
    fn tracking_follows_a_moving_target_and_settles_on_it() {
        // A target sweeping j1 at 0.5 rad/s (within 80 % of 3 rad/s) from 0.3 rad away: the command
        // catches up, then moves with it at its speed exactly one tick's motion ahead (a command
        // takes effect at the next tick, where the target will be by then).
        let speed_rad_s = 0.5;
        let desired = move |k: usize| {
            let mut q = [0.0; ACTION_DIM];
            q[0] = -1.5 + 0.3 + speed_rad_s * k as f64 / 30.0;
            q
        };
        let mut start = [0.0; ACTION_DIM];
        start[0] = -1.5;
        let commands = run_track(start, desired, 150);
        let tick_motion = speed_rad_s / 30.0;
        for (k, c) in commands.iter().enumerate().skip(60) {
            let ahead = c[0] - desired(k)[0];
            assert!(
                (ahead - tick_motion).abs() < 1e-9,
                "step {k}: {ahead} rad ahead of the target"
            );
            let speed = (c[0] - commands[k - 1][0]) * 30.0;
            assert!(
                (speed - speed_rad_s).abs() < 1e-9,
                "step {k}: {speed} rad/s"
            );
        }
    }

    #[test]
    fn braking_speed_is_exact_at_its_end_points() {
        let (accel, dt_s) = (4.0, 1.0 / 30.0);
        assert_eq!(braking_speed(0.0, accel, dt_s), 0.0);
        // Under one step's worth of braking distance: arrive in one step.
        let short = 0.5 * accel * dt_s * dt_s;
        assert!((braking_speed(short, accel, dt_s) - short / dt_s).abs() < 1e-15);
        // Close to the continuous bound sqrt(2 a d) for long distances.
        let long = braking_speed(2.0, accel, dt_s);
        assert!(long < 4.0 && long > 4.0 - accel * dt_s, "{long}");
    }

    #[test]
    fn phase_codes_are_distinct_and_stable() {
        let phases = [
            Phase::Approach,
            Phase::Descend,
            Phase::Close,
            Phase::Lift,
            Phase::Hold,
            Phase::Reopen,
        ];
        let codes: Vec<u8> = phases.iter().map(|p| p.code()).collect();
        assert_eq!(codes, [0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn first_action_holds_the_measured_position_then_moves_within_limits() {
        let mut expert = expert();
        let mut scene =
            TurntableScene::seeded(SceneConfig::static_table(), PiperKinematics::piper(), 0)
                .unwrap();
        let measured = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let s0 = scene.step(Duration::ZERO, &measured).unwrap();
        assert_eq!(expert.act(&measured, &s0).unwrap(), measured);
        let dt_s = 1.0 / 30.0;
        let s1 = scene
            .step(Duration::from_secs_f64(dt_s), &measured)
            .unwrap();
        let a1 = expert.act(&measured, &s1).unwrap();
        let profile = abp_piper::profile();
        let mut moved = false;
        for (d, a) in a1.iter().enumerate() {
            // From rest, one tick moves at most a * dt^2 (the acceleration limit binds first).
            let limit = profile.max_acceleration[d] * dt_s * dt_s;
            assert!(a.abs() <= limit + 1e-12, "dim {d}: {a}");
            moved |= *a != 0.0;
        }
        assert!(moved, "the expert starts toward the block");
        assert_eq!(expert.phase(), Phase::Approach);
        assert!(matches!(
            expert.act(&measured[..6], &s1),
            Err(ExpertError::Dimension {
                expected: 7,
                got: 6
            })
        ));
    }

    #[test]
    fn refuses_bad_settings() {
        let bad = ExpertConfig {
            velocity_fraction: 1.5,
            ..ExpertConfig::default()
        };
        let made = ScriptedExpert::new(
            bad,
            SceneConfig::static_table(),
            PiperKinematics::piper(),
            abp_piper::profile(),
        );
        assert!(matches!(made, Err(ExpertError::Config(_))));
        let mut profile = abp_piper::profile();
        profile.joint_names.pop();
        let made = ScriptedExpert::new(
            ExpertConfig::default(),
            SceneConfig::static_table(),
            PiperKinematics::piper(),
            profile,
        );
        assert!(matches!(made, Err(ExpertError::Dimension { .. })));
    }
}
