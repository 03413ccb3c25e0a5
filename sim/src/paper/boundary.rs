//! Acceleration around chunk boundaries (the paper's Figure 3) from recorded tick series: at each
//! chunk switch, the commanded acceleration a few ticks before and after it, so a switch that jumps
//! shows as a spike at the boundary and a continuous one does not.
//!
//! The acceleration at tick i is the central second difference of the commanded value,
//! `(c[i+1] - 2 c[i] + c[i-1]) * rate²`, in units per s²; at each offset the profile is the mean over
//! switches of its largest magnitude over the measured dimensions (the joints: the gripper steps open
//! to closed in every mode alike). Offset 0 is the switch tick, the first tick commanded from the new
//! chunk; a jump there shows at offsets -1 and 0, the two second differences that straddle it. Only
//! switches with the whole window inside the run count.

use serde::{Deserialize, Serialize};

use crate::plot::TickSeries;

/// Ticks on each side of the switch in the profile.
pub const PROFILE_HALF_WINDOW_TICKS: usize = 4;

/// The mean acceleration magnitude at each tick offset from a chunk switch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoundaryProfile {
    /// Tick offsets from the switch, `-half..=half`.
    pub offsets: Vec<i64>,
    /// Mean over switches of the largest |acceleration| over the dimensions, units/s², per offset.
    pub mean_abs_acceleration: Vec<f64>,
    /// Switches averaged.
    pub switches: usize,
}

/// The profile of `runs` over the dimensions named in `dims` at control rate `rate_hz`, `half` ticks
/// on each side of every switch (a dimension a run lacks is skipped).
pub fn boundary_profile(
    runs: &[TickSeries],
    dims: &[&str],
    rate_hz: f64,
    half: usize,
) -> BoundaryProfile {
    let width = 2 * half + 1;
    let mut sums = vec![0.0; width];
    let mut switches = 0;
    let scale = rate_hz * rate_hz;
    for run in runs {
        let columns: Vec<&[f64]> = run
            .commanded
            .iter()
            .filter(|(name, _)| dims.contains(&name.as_str()))
            .map(|(_, values)| values.as_slice())
            .collect();
        let len = run.time_s.len();
        for &s in &run.switch_indices {
            // Every offset needs ticks s + k - 1 and s + k + 1.
            if s < half + 1 || s + half + 1 >= len || columns.is_empty() {
                continue;
            }
            for (slot, sum) in sums.iter_mut().enumerate() {
                let i = s + slot - half;
                let peak = columns
                    .iter()
                    .map(|c| ((c[i + 1] - 2.0 * c[i] + c[i - 1]) * scale).abs())
                    .fold(0.0, f64::max);
                *sum += peak;
            }
            switches += 1;
        }
    }
    BoundaryProfile {
        offsets: (0..width).map(|k| k as i64 - half as i64).collect(),
        mean_abs_acceleration: sums
            .into_iter()
            .map(|s| {
                if switches > 0 {
                    s / switches as f64
                } else {
                    0.0
                }
            })
            .collect(),
        switches,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(values: Vec<f64>, switches: Vec<usize>) -> TickSeries {
        TickSeries {
            time_s: (0..values.len()).map(|i| i as f64 / 10.0).collect(),
            commanded: vec![
                ("j1".to_owned(), values.clone()),
                ("gripper".to_owned(), vec![0.0; values.len()]),
            ],
            switch_indices: switches,
        }
    }

    #[test]
    fn a_step_at_the_switch_shows_at_the_two_straddling_offsets() {
        // j1 holds 0, then steps to 0.01 at tick 10, the switch: second differences +0.01 at tick 9
        // and -0.01 at tick 10, zero elsewhere; at 10 Hz that is 1 unit/s².
        let mut values = vec![0.0; 21];
        for v in &mut values[10..] {
            *v = 0.01;
        }
        let p = boundary_profile(&[series(values, vec![10])], &["j1"], 10.0, 2);
        assert_eq!(p.offsets, [-2, -1, 0, 1, 2]);
        assert_eq!(p.switches, 1);
        let expected = [0.0, 1.0, 1.0, 0.0, 0.0];
        for (got, want) in p.mean_abs_acceleration.iter().zip(expected) {
            assert!((got - want).abs() < 1e-12, "{:?}", p.mean_abs_acceleration);
        }
    }

    #[test]
    fn a_parabola_has_its_constant_acceleration_everywhere_and_switches_at_the_edges_are_skipped() {
        // c = 0.5 * a * t² with a = 3 units/s² at 10 Hz: every second difference is a * dt².
        let values: Vec<f64> = (0..30)
            .map(|i| 0.5 * 3.0 * (i as f64 / 10.0).powi(2))
            .collect();
        let p = boundary_profile(
            &[series(values, vec![1, 15, 28])],
            &["j1", "gripper"],
            10.0,
            3,
        );
        assert_eq!(p.switches, 1, "only the switch at 15 has its window inside");
        assert!(
            p.mean_abs_acceleration
                .iter()
                .all(|a| (a - 3.0).abs() < 1e-9)
        );
    }

    #[test]
    fn no_switch_no_profile() {
        let p = boundary_profile(&[series(vec![0.0; 5], vec![])], &["j1"], 30.0, 1);
        assert_eq!(p.switches, 0);
        assert_eq!(p.mean_abs_acceleration, [0.0, 0.0, 0.0]);
    }
}
