//! Safety limits applied to every command before it reaches the robot: joint position limits, then
//! per-tick velocity and acceleration limits from the robot profile.
//!
//! The limiter works on the commanded sequence itself: with tick period `dt`, the step
//! `x_k - x_{k-1}` stays within `±v_max·dt` and changes by at most `a_max·dt²` from one tick to the
//! next, and `x_k` stays inside `[min, max]`. A non-finite target is never sent: the last command is
//! held instead. Holding (the starved queue, sync waits) is the safe state by definition and bypasses
//! the acceleration limit: a position-controlled arm stops on its own at a held target.

use crate::robot::RobotProfile;

/// Per-tick limits derived from a [`RobotProfile`] and the loop period.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyLimits {
    /// Lowest position per dimension.
    pub position_min: Vec<f64>,
    /// Highest position per dimension.
    pub position_max: Vec<f64>,
    /// Largest step per tick (`v_max · dt`).
    pub max_step: Vec<f64>,
    /// Largest change of step per tick (`a_max · dt²`).
    pub max_step_change: Vec<f64>,
}

impl SafetyLimits {
    /// The limits of `profile` at a loop period of `period_s` seconds.
    pub fn from_profile(profile: &RobotProfile, period_s: f64) -> Self {
        Self {
            position_min: profile.position_min.clone(),
            position_max: profile.position_max.clone(),
            max_step: profile.max_velocity.iter().map(|v| v * period_s).collect(),
            max_step_change: profile
                .max_acceleration
                .iter()
                .map(|a| a * period_s * period_s)
                .collect(),
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.position_min.len()
    }
}

/// Which limits a command hit (all false: passed unchanged).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SafetyFlags {
    /// A target lay outside the joint limits.
    pub position_clamped: bool,
    /// A step exceeded the velocity limit.
    pub velocity_limited: bool,
    /// A step change exceeded the acceleration limit.
    pub acceleration_limited: bool,
    /// A target was NaN or infinite; the last command was held in that dimension.
    pub non_finite: bool,
}

impl SafetyFlags {
    /// Whether any limit acted.
    pub fn any(self) -> bool {
        self.position_clamped
            || self.velocity_limited
            || self.acceleration_limited
            || self.non_finite
    }
}

/// The stateful limiter: remembers the last command and its step. Allocation-free after construction.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    limits: SafetyLimits,
    last: Vec<f64>,
    last_step: Vec<f64>,
}

impl SafetyFilter {
    /// A limiter starting from rest at `start` (clamped into the position limits).
    pub fn new(limits: SafetyLimits, start: &[f64]) -> Self {
        let dim = limits.dim();
        let mut filter = Self {
            limits,
            last: vec![0.0; dim],
            last_step: vec![0.0; dim],
        };
        filter.reset(start);
        filter
    }

    /// Restarts from rest at `start` (clamped into the limits; non-finite values become the range's middle).
    pub fn reset(&mut self, start: &[f64]) {
        for d in 0..self.limits.dim() {
            let (lo, hi) = (self.limits.position_min[d], self.limits.position_max[d]);
            let v = start.get(d).copied().unwrap_or(f64::NAN);
            self.last[d] = if v.is_finite() {
                v.clamp(lo, hi)
            } else {
                0.5 * (lo + hi)
            };
            self.last_step[d] = 0.0;
        }
    }

    /// The last command sent.
    pub fn last(&self) -> &[f64] {
        &self.last
    }

    /// The limits in force.
    pub fn limits(&self) -> &SafetyLimits {
        &self.limits
    }

    /// Limits `target` into `out` and remembers it as the new last command.
    pub fn limit(&mut self, target: &[f64], out: &mut [f64]) -> SafetyFlags {
        let mut flags = SafetyFlags::default();
        let l = &self.limits;
        for d in 0..l.dim().min(out.len()) {
            let mut x = target.get(d).copied().unwrap_or(f64::NAN);
            if !x.is_finite() {
                flags.non_finite = true;
                x = self.last[d];
            }
            if x < l.position_min[d] || x > l.position_max[d] {
                flags.position_clamped = true;
                x = x.clamp(l.position_min[d], l.position_max[d]);
            }
            let mut step = x - self.last[d];
            let (lo, hi) = (
                self.last_step[d] - l.max_step_change[d],
                self.last_step[d] + l.max_step_change[d],
            );
            if step < lo || step > hi {
                flags.acceleration_limited = true;
                step = step.clamp(lo, hi);
            }
            if step.abs() > l.max_step[d] {
                flags.velocity_limited = true;
                step = step.clamp(-l.max_step[d], l.max_step[d]);
            }
            // Braking from a limited step can still carry past a joint limit: stop at the limit.
            let next = (self.last[d] + step).clamp(l.position_min[d], l.position_max[d]);
            self.last_step[d] = next - self.last[d];
            self.last[d] = next;
            out[d] = next;
        }
        flags
    }

    /// Writes the last command into `out` and records that the arm is now holding (step 0).
    pub fn hold(&mut self, out: &mut [f64]) {
        for (d, o) in out.iter_mut().enumerate().take(self.last.len()) {
            *o = self.last[d];
            self.last_step[d] = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    fn limits() -> SafetyLimits {
        // One joint in [-1, 1], v_max 3 per s, a_max 30 per s² at dt = 0.1: step 0.3, step change 0.3.
        SafetyLimits {
            position_min: vec![-1.0],
            position_max: vec![1.0],
            max_step: vec![0.3],
            max_step_change: vec![0.3],
        }
    }

    #[test]
    #[allow(clippy::approx_constant)] // 3.14 is the vendor SDK's J2 soft limit, not pi
    fn derives_per_tick_limits_from_the_profile() {
        let l = SafetyLimits::from_profile(&RobotProfile::piper(), 1.0 / 30.0);
        assert_eq!(l.dim(), 7);
        assert_abs_diff_eq!(l.max_step[0], 3.0 / 30.0, epsilon = 1e-15);
        assert_abs_diff_eq!(l.max_step_change[0], 5.0 / 900.0, epsilon = 1e-15);
        assert_eq!(l.position_max[1], 3.14);
    }

    #[test]
    fn passes_a_gentle_command_unchanged() {
        let mut f = SafetyFilter::new(limits(), &[0.0]);
        let mut out = [0.0];
        let flags = f.limit(&[0.2], &mut out);
        assert_eq!(out, [0.2]);
        assert!(!flags.any());
    }

    #[test]
    fn limits_acceleration_then_velocity() {
        let mut f = SafetyFilter::new(limits(), &[-1.0]);
        let mut out = [0.0];
        // A jump to +1: steps ramp 0.3 (accel-limited from rest), then capped at 0.3 (velocity).
        let f1 = f.limit(&[1.0], &mut out);
        assert_abs_diff_eq!(out[0], -0.7, epsilon = 1e-12);
        assert!(f1.acceleration_limited);
        let f2 = f.limit(&[1.0], &mut out);
        assert_abs_diff_eq!(out[0], -0.4, epsilon = 1e-12);
        assert!(f2.velocity_limited);
        // Reversing at once is limited to a step change of 0.3: step 0.3 -> 0.0.
        let f3 = f.limit(&[-1.0], &mut out);
        assert_abs_diff_eq!(out[0], -0.4, epsilon = 1e-12);
        assert!(f3.acceleration_limited);
    }

    #[test]
    fn clamps_to_joint_limits_and_holds_on_nan() {
        let mut f = SafetyFilter::new(limits(), &[0.95]);
        let mut out = [0.0];
        let flags = f.limit(&[5.0], &mut out);
        assert!(flags.position_clamped);
        assert_abs_diff_eq!(out[0], 1.0, epsilon = 1e-12);
        let flags = f.limit(&[f64::NAN], &mut out);
        assert!(flags.non_finite);
        assert_abs_diff_eq!(out[0], 1.0, epsilon = 1e-12);
        // A start outside the limits is clamped too.
        f.reset(&[-3.0]);
        assert_eq!(f.last(), &[-1.0]);
    }

    #[test]
    fn hold_repeats_the_last_command_and_stops() {
        let mut f = SafetyFilter::new(limits(), &[0.0]);
        let mut out = [0.0];
        f.limit(&[0.2], &mut out);
        f.hold(&mut out);
        assert_eq!(out, [0.2]);
        // After a hold the next step starts from rest: at most one step change.
        f.limit(&[1.0], &mut out);
        assert_abs_diff_eq!(out[0], 0.5, epsilon = 1e-12);
    }
}
