//! Confidence intervals on success rates: a 20-episode cell at 17/20 is anything from 64 % to 95 %, and
//! a table that prints the rate alone invites reading noise as a difference.

/// Two-sided 95 % normal quantile.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval `(low, high)` for `successes` out of `trials` at normal quantile `z`
/// (`Z_95` for 95 %): unlike the normal approximation it stays inside [0, 1] and is not empty at 0/n or
/// n/n. `None` for no trials or more successes than trials.
pub fn wilson_interval(successes: usize, trials: usize, z: f64) -> Option<(f64, f64)> {
    if trials == 0 || successes > trials {
        return None;
    }
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    // At 0/n and n/n the bound is exactly 0 or 1; rounding must not push it past.
    let low = if successes == 0 { 0.0 } else { centre - half };
    let high = if successes == trials {
        1.0
    } else {
        centre + half
    };
    Some((low.max(0.0), high.min(1.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// scipy 1.17.1 `binomtest(k, n).proportion_ci(0.95, method="wilson")`.
    const SCIPY: [(usize, usize, f64, f64); 7] = [
        (19, 20, 0.763868806553258, 0.9911185511992047),
        (20, 20, 0.8388748419471808, 1.0),
        (0, 20, 0.0, 0.16112515805281935),
        (3, 20, 0.05236874589621662, 0.3604188647407569),
        (17, 20, 0.6395811352592431, 0.9476312541037835),
        (100, 100, 0.9630065017930143, 1.0),
        (50, 100, 0.4038315303659956, 0.5961684696340044),
    ];

    #[test]
    fn matches_scipy() {
        for (k, n, low, high) in SCIPY {
            let (l, h) = wilson_interval(k, n, Z_95).unwrap();
            assert!(
                (l - low).abs() < 1e-12 && (h - high).abs() < 1e-12,
                "{k}/{n}: ({l}, {h}) vs scipy ({low}, {high})"
            );
        }
    }

    #[test]
    fn no_trials_or_too_many_successes_have_no_interval() {
        assert_eq!(wilson_interval(0, 0, Z_95), None);
        assert_eq!(wilson_interval(3, 2, Z_95), None);
    }
}
