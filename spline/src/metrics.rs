//! Trajectory metrics, on plain slices of one dimension's samples at a fixed rate.
//!
//! Definitions (x_k are the samples of one action dimension at consecutive ticks, dt = 1 / rate_hz):
//! - **velocity zero-crossing rate** ([`velocity_zcr`]): with step velocities v_k = x_{k+1} - x_k
//!   (k = 0..n-2), the fraction of adjacent velocity pairs that change sign strictly,
//!   `#{k : v_k · v_{k+1} < 0} / (n - 2)`. A pair with a zero velocity does not count. It measures
//!   jitter: a smooth motion reverses direction rarely, a noisy one at almost every tick.
//! - **95th percentile of |acceleration|** ([`acceleration_p95`]): the accelerations are the second
//!   differences a_k = (x_{k+2} - 2 x_{k+1} + x_k) · rate_hz² (units per s², k = 0..n-3); the percentile
//!   interpolates linearly between order statistics (numpy's default, [`percentile`]).
//! - **mean absolute error** ([`mean_abs_error`]): `Σ|x - x̂| / n`.
//! - **SNR in dB** ([`snr_db`]): `10 · log10(Σ x² / Σ (x - x̂)²)`, +∞ for an exact reconstruction.
//! - **boundary jump** ([`boundary_jump`]): at a chunk switch where sample s is the first one commanded
//!   from the new trajectory, `|x_{s+1} - 2 x_s + x_{s-1}|`, the second difference at the switch tick, in
//!   units per tick² (multiply by rate_hz² for units per s²). A seamless switch leaves it at the level of
//!   the trajectory's own curvature; a jump of size J in position shows up as about J.
//!
//! [`ErrorAccumulator`] pools MAE and SNR over many chunks and dimensions (sums first, one ratio last).

use crate::SplineError;

/// The percentile that [`acceleration_p95`] reports.
pub const ACCELERATION_PERCENTILE: f64 = 95.0;

fn check_len(what: &'static str, len: usize, min: usize) -> Result<(), SplineError> {
    if len < min {
        return Err(SplineError::TooShort { what, min, len });
    }
    Ok(())
}

fn check_finite(what: &'static str, values: &[f64]) -> Result<(), SplineError> {
    if values.iter().any(|v| !v.is_finite()) {
        return Err(SplineError::NonFinite { what });
    }
    Ok(())
}

fn check_rate(rate_hz: f64) -> Result<(), SplineError> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(SplineError::InvalidParameter {
            what: "rate_hz",
            value: rate_hz,
            reason: "must be finite and > 0",
        });
    }
    Ok(())
}

/// The number of strict sign changes between adjacent step velocities, and the number of pairs.
///
/// # Errors
/// [`SplineError::TooShort`] below 3 samples; [`SplineError::NonFinite`] on NaN or infinity.
pub fn velocity_sign_changes(samples: &[f64]) -> Result<(usize, usize), SplineError> {
    check_len("velocity zero-crossing rate", samples.len(), 3)?;
    check_finite("samples", samples)?;
    let changes = samples
        .windows(3)
        .filter(|w| (w[1] - w[0]) * (w[2] - w[1]) < 0.0)
        .count();
    Ok((changes, samples.len() - 2))
}

/// The velocity zero-crossing rate of one dimension's samples (see the module docs), in `[0, 1]`.
///
/// # Errors
/// [`SplineError::TooShort`] below 3 samples; [`SplineError::NonFinite`] on NaN or infinity.
pub fn velocity_zcr(samples: &[f64]) -> Result<f64, SplineError> {
    let (changes, pairs) = velocity_sign_changes(samples)?;
    Ok(changes as f64 / pairs as f64)
}

/// Appends `|a_k|` (units per s²) for every interior sample to `out`, for pooling across chunks.
///
/// # Errors
/// [`SplineError::TooShort`] below 3 samples; [`SplineError::NonFinite`] on NaN or infinity;
/// [`SplineError::InvalidParameter`] unless `rate_hz` is finite and positive.
pub fn abs_accelerations_into(
    samples: &[f64],
    rate_hz: f64,
    out: &mut Vec<f64>,
) -> Result<(), SplineError> {
    check_len("acceleration", samples.len(), 3)?;
    check_finite("samples", samples)?;
    check_rate(rate_hz)?;
    let scale = rate_hz * rate_hz;
    out.extend(
        samples
            .windows(3)
            .map(|w| ((w[2] - 2.0 * w[1] + w[0]) * scale).abs()),
    );
    Ok(())
}

/// The 95th percentile of |acceleration| of one dimension's samples at `rate_hz`, in units per s².
///
/// # Errors
/// As [`abs_accelerations_into`].
pub fn acceleration_p95(samples: &[f64], rate_hz: f64) -> Result<f64, SplineError> {
    let mut accelerations = Vec::with_capacity(samples.len().saturating_sub(2));
    abs_accelerations_into(samples, rate_hz, &mut accelerations)?;
    percentile(&mut accelerations, ACCELERATION_PERCENTILE)
}

/// The `q`-th percentile (0..=100) with linear interpolation between order statistics, as numpy's
/// default `percentile`: position `h = (n - 1) q / 100`, value `x_⌊h⌋ + (h - ⌊h⌋)(x_⌊h⌋+1 - x_⌊h⌋)`.
/// Sorts `values` in place.
///
/// # Errors
/// [`SplineError::TooShort`] on an empty slice; [`SplineError::NonFinite`] on NaN or infinity;
/// [`SplineError::InvalidParameter`] unless `q` is in `[0, 100]`.
pub fn percentile(values: &mut [f64], q: f64) -> Result<f64, SplineError> {
    check_len("percentile", values.len(), 1)?;
    check_finite("values", values)?;
    if !(0.0..=100.0).contains(&q) {
        return Err(SplineError::InvalidParameter {
            what: "percentile",
            value: q,
            reason: "must be in [0, 100]",
        });
    }
    values.sort_unstable_by(f64::total_cmp);
    let position = (values.len() - 1) as f64 * q / 100.0;
    let lower = position.floor() as usize;
    let upper = (lower + 1).min(values.len() - 1);
    let fraction = position - lower as f64;
    Ok(values[lower] + fraction * (values[upper] - values[lower]))
}

fn check_pair(x: &[f64], x_hat: &[f64]) -> Result<(), SplineError> {
    if x.len() != x_hat.len() {
        return Err(SplineError::ShapeMismatch {
            what: "reconstruction length",
            expected: x.len(),
            actual: x_hat.len(),
        });
    }
    check_len("reconstruction error", x.len(), 1)?;
    check_finite("signal", x)?;
    check_finite("reconstruction", x_hat)
}

/// The mean absolute error between a signal `x` and its reconstruction `x_hat`.
///
/// # Errors
/// [`SplineError::ShapeMismatch`] on different lengths, [`SplineError::TooShort`] when empty,
/// [`SplineError::NonFinite`] on NaN or infinity.
pub fn mean_abs_error(x: &[f64], x_hat: &[f64]) -> Result<f64, SplineError> {
    let mut acc = ErrorAccumulator::default();
    acc.add(x, x_hat)?;
    Ok(acc.mean_abs_error())
}

/// The SNR of a reconstruction in dB, `10 log10(Σx² / Σ(x - x̂)²)`; +∞ when it is exact.
///
/// # Errors
/// As [`mean_abs_error`].
pub fn snr_db(x: &[f64], x_hat: &[f64]) -> Result<f64, SplineError> {
    let mut acc = ErrorAccumulator::default();
    acc.add(x, x_hat)?;
    Ok(acc.snr_db())
}

/// The second difference at the switch tick, `|x_{s+1} - 2 x_s + x_{s-1}|` (units per tick²), where
/// `switch_index` s is the first sample commanded from the new trajectory.
///
/// # Errors
/// [`SplineError::InvalidParameter`] unless `1 <= s <= len - 2`; [`SplineError::NonFinite`] if one of
/// the three samples is NaN or infinite.
pub fn boundary_jump(samples: &[f64], switch_index: usize) -> Result<f64, SplineError> {
    if switch_index == 0 || switch_index + 1 >= samples.len() {
        return Err(SplineError::InvalidParameter {
            what: "switch_index",
            value: switch_index as f64,
            reason: "needs one sample before and one after it",
        });
    }
    let window = &samples[switch_index - 1..=switch_index + 1];
    check_finite("samples around the switch", window)?;
    Ok((window[2] - 2.0 * window[1] + window[0]).abs())
}

/// Pools the absolute error, the signal energy and the error energy over many reconstructions, so
/// that a dataset's MAE and SNR are taken over every value at once.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorAccumulator {
    sum_abs_error: f64,
    sum_sq_signal: f64,
    sum_sq_error: f64,
    count: usize,
}

impl ErrorAccumulator {
    /// Adds one reconstruction.
    ///
    /// # Errors
    /// As [`mean_abs_error`]; nothing is added on error.
    pub fn add(&mut self, x: &[f64], x_hat: &[f64]) -> Result<(), SplineError> {
        check_pair(x, x_hat)?;
        for (a, b) in x.iter().zip(x_hat) {
            let e = a - b;
            self.sum_abs_error += e.abs();
            self.sum_sq_signal += a * a;
            self.sum_sq_error += e * e;
        }
        self.count += x.len();
        Ok(())
    }

    /// The number of values added.
    pub fn count(&self) -> usize {
        self.count
    }

    /// The mean absolute error over every value added (NaN if none).
    pub fn mean_abs_error(&self) -> f64 {
        self.sum_abs_error / self.count as f64
    }

    /// The SNR in dB over every value added (+∞ if the error is zero, NaN if nothing was added).
    pub fn snr_db(&self) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        10.0 * (self.sum_sq_signal / self.sum_sq_error).log10()
    }
}

#[cfg(test)]
mod tests {
    // Test code: unexpected errors should fail loudly.

    use super::*;

    #[test]
    fn zcr_counts_strict_velocity_sign_changes() {
        // Velocities: +1, -1, +1, 0, -1 -> pairs (+,-) (-,+) (+,0) (0,-): 2 changes of 4 pairs.
        let x = [0.0, 1.0, 0.0, 1.0, 1.0, 0.0];
        assert_eq!(velocity_sign_changes(&x).unwrap(), (2, 4));
        assert_eq!(velocity_zcr(&x).unwrap(), 0.5);
        let ramp: Vec<f64> = (0..10).map(|k| (k * k) as f64).collect();
        assert_eq!(velocity_zcr(&ramp).unwrap(), 0.0);
        assert!(matches!(
            velocity_zcr(&[1.0, 2.0]),
            Err(SplineError::TooShort { .. })
        ));
        assert!(matches!(
            velocity_zcr(&[1.0, f64::NAN, 2.0]),
            Err(SplineError::NonFinite { .. })
        ));
    }

    #[test]
    fn acceleration_is_second_difference_times_rate_squared() {
        // x = k² / 2 has second difference 1 per tick², i.e. rate² per s².
        let x: Vec<f64> = (0..20).map(|k| 0.5 * (k * k) as f64).collect();
        let p95 = acceleration_p95(&x, 30.0).unwrap();
        assert!((p95 - 900.0).abs() < 1e-9);
        assert!(acceleration_p95(&x, 0.0).is_err());
    }

    #[test]
    fn percentile_interpolates_like_numpy() {
        // numpy.percentile([1, 2, 3, 4, 10], 95) = 8.8 (h = 3.8).
        let mut v = [10.0, 2.0, 4.0, 1.0, 3.0];
        assert!((percentile(&mut v, 95.0).unwrap() - 8.8).abs() < 1e-12);
        assert_eq!(percentile(&mut v, 0.0).unwrap(), 1.0);
        assert_eq!(percentile(&mut v, 100.0).unwrap(), 10.0);
        assert_eq!(percentile(&mut [7.0], 95.0).unwrap(), 7.0);
        assert!(percentile(&mut [], 95.0).is_err());
        assert!(percentile(&mut v, 101.0).is_err());
    }

    #[test]
    fn mae_and_snr_follow_their_definitions() {
        let x = [1.0, -2.0, 3.0, 0.5];
        let x_hat = [1.1, -2.0, 2.8, 0.5];
        assert!((mean_abs_error(&x, &x_hat).unwrap() - 0.075).abs() < 1e-12);
        // Σx² = 14.25, Σe² = 0.05 -> 10 log10(285).
        let expected = 10.0 * 285.0_f64.log10();
        assert!((snr_db(&x, &x_hat).unwrap() - expected).abs() < 1e-9);
        assert_eq!(snr_db(&x, &x).unwrap(), f64::INFINITY);
        assert!(matches!(
            mean_abs_error(&x, &x_hat[..3]),
            Err(SplineError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            snr_db(&[], &[]),
            Err(SplineError::TooShort { .. })
        ));
    }

    #[test]
    fn accumulator_pools_sums_before_the_ratio() {
        let mut acc = ErrorAccumulator::default();
        acc.add(&[1.0, 1.0], &[1.0, 0.0]).unwrap();
        acc.add(&[3.0], &[3.0]).unwrap();
        assert_eq!(acc.count(), 3);
        assert!((acc.mean_abs_error() - 1.0 / 3.0).abs() < 1e-12);
        assert!((acc.snr_db() - 10.0 * 11.0_f64.log10()).abs() < 1e-12);
        assert!(acc.add(&[1.0], &[f64::NAN]).is_err());
        assert_eq!(acc.count(), 3);
    }

    #[test]
    fn boundary_jump_sees_a_position_step() {
        // A ramp with a 0.3 jump at index 5 (first sample of the new trajectory).
        let mut x: Vec<f64> = (0..10).map(|k| 0.1 * k as f64).collect();
        assert!(boundary_jump(&x, 5).unwrap() < 1e-12);
        for v in &mut x[5..] {
            *v += 0.3;
        }
        assert!((boundary_jump(&x, 5).unwrap() - 0.3).abs() < 1e-12);
        assert!(boundary_jump(&x, 0).is_err());
        assert!(boundary_jump(&x, 9).is_err());
    }
}
