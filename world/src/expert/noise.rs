//! DART-style noise on the scripted expert's executed commands (Laskey et al. 2017, "DART: Noise
//! Injection for Robust Imitation Learning"): while an episode is recorded, the arm is sent the
//! expert's command plus noise, and the recording's action columns keep the expert's clean command.
//! The recordings then visit the states a slightly wrong policy reaches (a grasp closed a few mm off
//! the block) and show the expert's correction from them (reopening after the missed grasp and
//! grasping again), which clean recordings, where the expert almost never misses, never show.
//!
//! **The noise** ([`ActionNoise`]): per action dimension an Ornstein-Uhlenbeck process sampled at the
//! control period `dt`, `n_0 = 0`, `n_k = a n_{k-1} + σ sqrt(1 - a²) ε_k` with `a = exp(-dt / τ)` and
//! `ε_k` standard normal: zero mean, `Var(n_k) = σ² (1 - a^{2k})` (σ² once settled, a few `τ` in),
//! correlation `a^L` at a lag of `L` ticks. Temporally correlated on purpose: white noise at 30 Hz is
//! averaged away by the servos and never moves the tool far enough to miss; a correlation time of a
//! few tenths of a second offsets the tool for as long as a grasp takes. It starts at zero so the
//! episode's first command is, as without noise, where the arm is.
//!
//! **The limits** ([`NoisyCommand`]): the noisy target is clamped into the profile's position range
//! and then tracked the way the expert tracks its own IK solutions (follow the target's step, plus a
//! correction no larger than the arm can brake from, [`super::braking_speed`]), within
//! [`EXECUTED_LIMIT_FRACTION`] of the profile's velocity and acceleration limits and never so fast
//! that braking could not stop it inside the position range (the client's safety layer's rule;
//! without it a command racing a target that stops at a range's end is cut short there): the executed
//! command is one the client's safety layer would pass unchanged. The expert's own command already
//! keeps to 80 % of the velocity and half the acceleration limits, which leaves the noise the rest.
//!
//! **Missed grasps on purpose** ([`ActionNoiseSpec::miss_probability`], `miss=P`): the noise
//! above, small enough that the arm keeps clear of collisions, almost never moves the fingers far
//! enough off the block for a grasp to miss (4 of 400 dynamic MuJoCo lifts at 0.01 rad), so the
//! recordings hardly show the expert's recovery from one. With probability `P` per episode, the
//! episode's first grasp is made to miss: from the tick the expert starts closing ([`Phase::Close`])
//! until it has reopened ([`Phase::Reopen`] over), the executed arm command is the expert's moved
//! sideways by exactly `miss_offset` metres ([`DEFAULT_MISS_OFFSET_M`]) in the horizontal plane,
//! across the fingers' closing axis (the flange's x axis; the fingers slide along its y axis), to
//! one side or the other at random, with the tool still pointing down (the offset tool position
//! solved by [`PiperKinematics::solve_tool_down`] from the clean command's joints; the executed
//! command follows that target within the limits below, a few ticks behind); the executed gripper
//! stays as open as it was until the executed tool is [`MISS_REACHED_FRACTION`] of the way there,
//! so the fingers close beside the block, not on its edge. (Any task whose expert closes on the
//! block: the lift, the stack's pick.) Then the offset is removed (the expert, reopened, is approaching
//! again), and the expert's clean commands, which the recording keeps, show the close on nothing,
//! the reopen and rise, and the regrasp. Outside those phases, and in the other episodes, the
//! executed command is as without `miss`. The gate needs no measurement the expert does not have:
//! the expert's phase is passed to [`NoisyCommand::execute`] by the loop that runs it. Closing
//! starts only once the measured tool is within the expert's close tolerance of the block, which is
//! why the offset starts at the close and not during the descent: offset from the descent's start,
//! the tool would never come within the tolerance and the expert would descend forever.
//!
//! **Seeds**: an episode's noise comes from [`noise_seed`] of its seed (its own stream of
//! [`crate::seed::derive_seed`]): the same seed gives the same noise, so the same recording. The
//! missed-grasp draw (whether, and to which side) comes from its own generator, seeded by
//! [`miss_seed`] of the noise seed, so `miss=` leaves the Ornstein-Uhlenbeck noise unchanged.

use std::fmt;
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

use super::{ACTION_DIM, Phase, braking_speed};
use crate::kinematics::{IkConfig, NUM_JOINTS, PiperKinematics};
use abp_robot::RobotProfile;

/// The stream of [`crate::seed::derive_seed`] an episode's action noise comes from (1 is the
/// block's start, 2 the arm's measurement noise).
pub const ACTION_NOISE_SEED_STREAM: u64 = 3;

/// The share of the profile's velocity and acceleration limits the executed (noisy) command keeps
/// to: a margin under the limits the client's safety layer enforces, so rounding never trips it.
pub const EXECUTED_LIMIT_FRACTION: f64 = 0.95;

/// The seed of episode `seed`'s action noise.
pub fn noise_seed(seed: u64) -> u64 {
    crate::seed::derive_seed(seed, ACTION_NOISE_SEED_STREAM)
}

/// The stream of [`crate::seed::derive_seed`], applied to an episode's [`noise_seed`], that its
/// missed-grasp draw comes from ([`ActionNoiseSpec::miss_probability`]).
pub const MISS_SEED_STREAM: u64 = 1;

/// The seed of the missed-grasp draw of the episode whose noise seed is `noise_seed`.
pub fn miss_seed(noise_seed: u64) -> u64 {
    crate::seed::derive_seed(noise_seed, MISS_SEED_STREAM)
}

/// The sideways offset of a forced missed grasp that a spec without `miss_offset=` gets, metres:
/// the 40 mm block's half width, plus a finger's half width (about 10 mm) and margin, so that the
/// fingers close beside the block whatever its yaw (its half diagonal is 28 mm).
pub const DEFAULT_MISS_OFFSET_M: f64 = 0.04;

/// The largest `miss_offset=` accepted, metres: an offset beyond it is no near miss.
pub const MAX_MISS_OFFSET_M: f64 = 0.1;

/// The share of a forced missed grasp's offset the executed tool must have moved sideways from the
/// clean command's before its gripper is let close (the executed command follows the offset target
/// within the arm's limits, a few ticks behind).
pub const MISS_REACHED_FRACTION: f64 = 0.9;

/// The settings of the action noise: the stationary standard deviation of each dimension and the
/// correlation time shared by all, and the forced missed grasps. Written
/// `joints=STD[:STD...],gripper=STD,tau=SECONDS,miss=P,miss_offset=METRES` (one joint value for all
/// six joints, or six; every key optional): e.g. `joints=0.02,tau=0.5` or
/// `joints=0.01,tau=0.5,miss=0.3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ActionNoiseSpec {
    /// Stationary standard deviation of each joint's noise, rad (j1..j6).
    pub joint_std_rad: [f64; NUM_JOINTS],
    /// Stationary standard deviation of the gripper aperture's noise (aperture in [0, 1]).
    pub gripper_std: f64,
    /// Correlation time τ, seconds: the correlation at a lag of t seconds is `exp(-t / τ)`.
    pub correlation_time_s: f64,
    /// Probability, per episode, that its first grasp is made to miss (see the module
    /// documentation); 0, the default, never.
    pub miss_probability: f64,
    /// Sideways offset of the executed tool position while a forced miss closes, metres.
    pub miss_offset_m: f64,
}

/// The correlation time a spec without `tau=` gets, seconds.
pub const DEFAULT_CORRELATION_TIME_S: f64 = 0.5;

impl ActionNoiseSpec {
    /// The standard deviations in action order: the six joints, then the gripper.
    pub fn std(&self) -> [f64; ACTION_DIM] {
        let mut out = [0.0; ACTION_DIM];
        out[..NUM_JOINTS].copy_from_slice(&self.joint_std_rad);
        out[NUM_JOINTS] = self.gripper_std;
        out
    }

    /// The one-tick correlation `a = exp(-dt / τ)` at the period `dt_s`.
    pub fn decay(&self, dt_s: f64) -> f64 {
        (-dt_s / self.correlation_time_s).exp()
    }

    fn validate(&self) -> Result<(), NoiseSpecError> {
        for v in self.std() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(NoiseSpecError::Value(format!(
                    "standard deviation {v} must be finite and >= 0"
                )));
            }
        }
        if !(self.correlation_time_s.is_finite() && self.correlation_time_s > 0.0) {
            return Err(NoiseSpecError::Value(format!(
                "tau = {} must be > 0 seconds",
                self.correlation_time_s
            )));
        }
        if !(0.0..=1.0).contains(&self.miss_probability) {
            return Err(NoiseSpecError::Value(format!(
                "miss = {} must be a probability in [0, 1]",
                self.miss_probability
            )));
        }
        if !(self.miss_offset_m > 0.0 && self.miss_offset_m <= MAX_MISS_OFFSET_M) {
            return Err(NoiseSpecError::Value(format!(
                "miss_offset = {} must be in (0, {MAX_MISS_OFFSET_M}] metres",
                self.miss_offset_m
            )));
        }
        Ok(())
    }
}

/// Why an action-noise spec did not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NoiseSpecError {
    /// A part is not `key=value` with a known key.
    #[error(
        "`{0}`: expected joints=STD[:STD x6], gripper=STD, tau=SECONDS, miss=P or miss_offset=METRES, comma-separated"
    )]
    Part(String),
    /// A value is not a number, or out of range.
    #[error("{0}")]
    Value(String),
}

impl FromStr for ActionNoiseSpec {
    type Err = NoiseSpecError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let number = |key: &str, v: &str| {
            v.trim()
                .parse::<f64>()
                .map_err(|_| NoiseSpecError::Value(format!("{key}: `{v}` is not a number")))
        };
        let mut spec = Self {
            joint_std_rad: [0.0; NUM_JOINTS],
            gripper_std: 0.0,
            correlation_time_s: DEFAULT_CORRELATION_TIME_S,
            miss_probability: 0.0,
            miss_offset_m: DEFAULT_MISS_OFFSET_M,
        };
        for part in s.split(',').filter(|p| !p.trim().is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| NoiseSpecError::Part(part.to_owned()))?;
            match key.trim() {
                "joints" => {
                    let values = value
                        .split(':')
                        .map(|v| number("joints", v))
                        .collect::<Result<Vec<_>, _>>()?;
                    spec.joint_std_rad = match values[..] {
                        [one] => [one; NUM_JOINTS],
                        _ => values.try_into().map_err(|v: Vec<f64>| {
                            NoiseSpecError::Value(format!(
                                "joints: {} values, expected 1 or {NUM_JOINTS}",
                                v.len()
                            ))
                        })?,
                    };
                }
                "gripper" => spec.gripper_std = number("gripper", value)?,
                "tau" => spec.correlation_time_s = number("tau", value)?,
                "miss" => spec.miss_probability = number("miss", value)?,
                "miss_offset" => spec.miss_offset_m = number("miss_offset", value)?,
                _ => return Err(NoiseSpecError::Part(part.to_owned())),
            }
        }
        spec.validate()?;
        Ok(spec)
    }
}

impl fmt::Display for ActionNoiseSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let j = &self.joint_std_rad;
        if j.iter().all(|v| *v == j[0]) {
            write!(f, "joints={}", j[0])?;
        } else {
            let parts: Vec<String> = j.iter().map(f64::to_string).collect();
            write!(f, "joints={}", parts.join(":"))?;
        }
        write!(
            f,
            ",gripper={},tau={}",
            self.gripper_std, self.correlation_time_s
        )?;
        // Without forced misses the spec reads as before the key existed.
        if self.miss_probability > 0.0 {
            write!(
                f,
                ",miss={},miss_offset={}",
                self.miss_probability, self.miss_offset_m
            )?;
        }
        Ok(())
    }
}

/// The Ornstein-Uhlenbeck noise of one episode (see the module documentation), one value per action
/// dimension and tick.
#[derive(Debug, Clone)]
pub struct ActionNoise {
    std: [f64; ACTION_DIM],
    decay: f64,
    value: [f64; ACTION_DIM],
    started: bool,
    rng: ChaCha8Rng,
}

impl ActionNoise {
    /// The noise of `spec` at the period `dt_s`, drawn from `seed`.
    pub fn new(spec: &ActionNoiseSpec, dt_s: f64, seed: u64) -> Self {
        Self {
            std: spec.std(),
            decay: spec.decay(dt_s),
            value: [0.0; ACTION_DIM],
            started: false,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The next tick's noise: zero on the first call, then one Ornstein-Uhlenbeck step per call.
    pub fn next_value(&mut self) -> [f64; ACTION_DIM] {
        if !self.started {
            self.started = true;
            return self.value;
        }
        let kick = (1.0 - self.decay * self.decay).sqrt();
        for (n, s) in self.value.iter_mut().zip(self.std) {
            let e: f64 = StandardNormal.sample(&mut self.rng);
            *n = self.decay * *n + s * kick * e;
        }
        self.value
    }
}

/// Where an episode's forced missed grasp stands ([`ActionNoiseSpec::miss_probability`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissState {
    /// No forced miss in this episode.
    None,
    /// Drawn; the expert has not started closing yet.
    Pending,
    /// The expert is closing or reopening; the executed arm is offset.
    Active,
    /// Over: the expert has reopened; the executed commands are as without `miss`.
    Done,
}

/// The forced missed grasp of one episode (see the module documentation).
#[derive(Debug, Clone)]
struct MissOffset {
    state: MissState,
    /// The signed sideways offset, metres (the sign is the side).
    offset_m: f64,
    kinematics: PiperKinematics,
    ik: IkConfig,
    /// The executed gripper while the arm has not reached the offset yet (`None` once it has).
    held_gripper: Option<f64>,
}

impl MissOffset {
    /// The miss of `spec` drawn from `seed` ([`miss_seed`]).
    fn draw(spec: &ActionNoiseSpec, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let u: f64 = rng.random();
        let side: bool = rng.random();
        let drawn = spec.miss_probability > 0.0 && u < spec.miss_probability;
        Self {
            state: if drawn {
                MissState::Pending
            } else {
                MissState::None
            },
            offset_m: if side {
                spec.miss_offset_m
            } else {
                -spec.miss_offset_m
            },
            kinematics: PiperKinematics::piper(),
            ik: IkConfig::default(),
            held_gripper: None,
        }
    }

    /// Advances the state with the expert in `phase`; `last_gripper` is the last executed aperture.
    fn update(&mut self, phase: Phase, last_gripper: Option<f64>) {
        match self.state {
            MissState::Pending if phase == Phase::Close => {
                self.state = MissState::Active;
                self.held_gripper = last_gripper;
            }
            MissState::Active if !matches!(phase, Phase::Close | Phase::Reopen) => {
                self.state = MissState::Done;
                self.held_gripper = None;
            }
            _ => {}
        }
    }

    /// `clean` with its arm joints moved so that the tool, still pointing down, is
    /// [`Self::offset_m`] sideways of `clean`'s across the fingers' closing axis; `None` when the IK
    /// does not converge (the tick then goes without the offset).
    fn offset(&self, clean: &[f64; ACTION_DIM]) -> Option<[f64; ACTION_DIM]> {
        let mut q = [0.0; NUM_JOINTS];
        q.copy_from_slice(&clean[..NUM_JOINTS]);
        let flange = self.kinematics.base_from_flange(&q);
        let across = nalgebra::Vector3::new(flange[(0, 0)], flange[(1, 0)], 0.0);
        let across = across.try_normalize(1e-9)?;
        let target = self.kinematics.tool_pose(&q).position_m + across * self.offset_m;
        let solution = self
            .kinematics
            .solve_tool_down(&target, &q, &self.ik)
            .ok()?;
        let mut out = *clean;
        out[..NUM_JOINTS].copy_from_slice(&solution.q_rad);
        Some(out)
    }

    /// Whether the tool of the executed command `executed` is sideways of `clean`'s by at least
    /// [`MISS_REACHED_FRACTION`] of the offset, on the offset's side.
    fn reached(&self, executed: &[f64; ACTION_DIM], clean: &[f64; ACTION_DIM]) -> bool {
        let joints = |c: &[f64; ACTION_DIM]| {
            let mut q = [0.0; NUM_JOINTS];
            q.copy_from_slice(&c[..NUM_JOINTS]);
            q
        };
        let (qe, qc) = (joints(executed), joints(clean));
        let flange = self.kinematics.base_from_flange(&qc);
        let Some(across) =
            nalgebra::Vector3::new(flange[(0, 0)], flange[(1, 0)], 0.0).try_normalize(1e-9)
        else {
            return true;
        };
        let moved = (self.kinematics.tool_pose(&qe).position_m
            - self.kinematics.tool_pose(&qc).position_m)
            .dot(&across);
        moved * self.offset_m.signum() >= MISS_REACHED_FRACTION * self.offset_m.abs()
    }
}

/// The executed commands of one noisy episode: each tick the expert's clean command plus the
/// episode's [`ActionNoise`] (and, with `miss=`, its forced missed grasp), kept inside the arm's
/// limits (see the module documentation).
#[derive(Debug, Clone)]
pub struct NoisyCommand {
    noise: ActionNoise,
    miss: MissOffset,
    profile: RobotProfile,
    dt_s: f64,
    /// The last executed command and its step, and the last (clamped) noisy target.
    last: Option<([f64; ACTION_DIM], [f64; ACTION_DIM], [f64; ACTION_DIM])>,
}

impl NoisyCommand {
    /// The executed commands of the episode with noise seed `seed` ([`noise_seed`]) for an arm of
    /// `profile` (7 dimensions, as the expert's) at the period `dt_s`.
    pub fn new(spec: &ActionNoiseSpec, profile: RobotProfile, dt_s: f64, seed: u64) -> Self {
        Self {
            noise: ActionNoise::new(spec, dt_s, seed),
            miss: MissOffset::draw(spec, miss_seed(seed)),
            profile,
            dt_s,
            last: None,
        }
    }

    /// Where the episode's forced missed grasp stands ([`MissState::None`] without one).
    pub fn miss_state(&self) -> MissState {
        self.miss.state
    }

    /// The signed sideways offset of the episode's forced missed grasp, metres (its magnitude is
    /// the spec's `miss_offset`; meaningful only when [`Self::miss_state`] is not
    /// [`MissState::None`]).
    pub fn miss_offset_m(&self) -> f64 {
        self.miss.offset_m
    }

    /// The command to send this tick for the expert's clean command `clean`, chosen by the expert
    /// in `phase`: on the first tick `clean` itself (inside the position limits), then `clean` (moved
    /// sideways while a forced miss is active) plus the noise, tracked within
    /// [`EXECUTED_LIMIT_FRACTION`] of the profile's velocity and acceleration limits.
    pub fn execute(&mut self, clean: &[f64; ACTION_DIM], phase: Phase) -> [f64; ACTION_DIM] {
        let noise = self.noise.next_value();
        self.miss
            .update(phase, self.last.map(|(x, _, _)| x[NUM_JOINTS]));
        let mut base = *clean;
        let active = self.miss.state == MissState::Active;
        if active && let Some(offset) = self.miss.offset(clean) {
            base = offset;
        }
        let p = &self.profile;
        let mut target = [0.0; ACTION_DIM];
        for d in 0..ACTION_DIM {
            target[d] = (base[d] + noise[d]).clamp(p.position_min[d], p.position_max[d]);
        }
        if active && let Some(held) = self.miss.held_gripper {
            // The fingers close only once the executed tool is most of the way to the offset.
            let reached = self
                .last
                .is_some_and(|(x, _, _)| self.miss.reached(&x, clean));
            if reached {
                self.miss.held_gripper = None;
            } else {
                target[NUM_JOINTS] = target[NUM_JOINTS].max(held);
            }
        }
        let Some((x, step, previous_target)) = self.last else {
            self.last = Some((target, [0.0; ACTION_DIM], target));
            return target;
        };
        let dt = self.dt_s;
        let mut next = x;
        let mut next_step = step;
        for d in 0..ACTION_DIM {
            let s_max = p.max_velocity[d] * EXECUTED_LIMIT_FRACTION * dt;
            let a_max = p.max_acceleration[d] * EXECUTED_LIMIT_FRACTION;
            let ds_max = a_max * dt * dt;
            let follow = (target[d] - previous_target[d]).clamp(-s_max, s_max);
            let error = target[d] - x[d];
            let correction = error.signum() * braking_speed(error.abs(), a_max, dt) * dt;
            // Braking-aware, as the client's safety layer: never a step from which braking by
            // a_max would not stop inside the position range.
            let (lo, hi) = (p.position_min[d], p.position_max[d]);
            let upper = (step[d] + ds_max)
                .min(s_max)
                .min(braking_speed(hi - x[d], a_max, dt) * dt);
            let lower = (step[d] - ds_max)
                .max(-s_max)
                .max(-braking_speed(x[d] - lo, a_max, dt) * dt);
            let want = follow + correction;
            let s = if lower > upper {
                // Only rounding gets here: brake as hard as allowed.
                step[d] - step[d].clamp(-ds_max, ds_max)
            } else {
                want.clamp(lower, upper)
            };
            next[d] = (x[d] + s).clamp(lo, hi);
            next_step[d] = next[d] - x[d];
        }
        self.last = Some((next, next_step, target));
        next
    }
}

#[cfg(test)]
mod tests;
