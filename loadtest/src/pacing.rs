//! Server-advised pacing in the load test: whether the mock robots honour the interval the server
//! advises (as `abp-client` does by default), and the chunk rate a paced robot must be served at.
//!
//! Without pacing a robot demands a chunk every tick (`rule`); a paced robot asks only as often
//! as the server advises, so its demand is `--demand-rate` chunks per second instead (3 by
//! default: async + CCR kept its success on the turntable down to 3 chunks/s), judged with the
//! same starvation and round-trip rules. `--ignore-advice` runs the unpaced baseline.

use abp_client::ClientError;

/// Default chunks per second a paced robot must be served.
pub const DEFAULT_PACED_DEMAND_HZ: f64 = 3.0;

/// The pacing flags of `abp-loadtest`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct PacingArgs {
    /// Mock robots ignore the server's advised interval (the unpaced baseline: a request every
    /// tick whatever the server advises; demand one chunk per tick).
    #[arg(long)]
    pub ignore_advice: bool,
    /// Chunks per second each robot must be served for a run to hold (default: a chunk every tick
    /// with --ignore-advice, else 3).
    #[arg(long = "demand-rate", value_name = "HZ")]
    pub demand_rate_hz: Option<f64>,
}

/// How the robots pace and what they demand.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PacingSettings {
    /// The robots ignore the server's advice.
    pub ignore_advice: bool,
    /// Chunks per second each robot demands (`None`: one per tick).
    pub demand_rate_hz: Option<f64>,
}

impl PacingSettings {
    /// The honoured-advice settings with the paced default demand.
    pub fn paced() -> Self {
        Self {
            ignore_advice: false,
            demand_rate_hz: Some(DEFAULT_PACED_DEMAND_HZ),
        }
    }

    /// Chunks per second each robot demands at tick rate `rate_hz`.
    pub fn demand_hz(&self, rate_hz: f64) -> f64 {
        self.demand_rate_hz.unwrap_or(rate_hz).min(rate_hz)
    }
}

impl PacingArgs {
    /// The settings, the demand rate checked against the tick rate `rate_hz`.
    ///
    /// # Errors
    /// [`ClientError::Config`] naming `--demand-rate`.
    pub fn settings(&self, rate_hz: f64) -> Result<PacingSettings, ClientError> {
        let demand = match self.demand_rate_hz {
            Some(hz) if hz.is_finite() && hz > 0.0 && hz <= rate_hz => Some(hz),
            Some(hz) => {
                return Err(ClientError::Config(format!(
                    "--demand-rate {hz} must be in (0, {rate_hz}] (the tick rate)"
                )));
            }
            None if self.ignore_advice => None,
            None => Some(DEFAULT_PACED_DEMAND_HZ.min(rate_hz)),
        };
        Ok(PacingSettings {
            ignore_advice: self.ignore_advice,
            demand_rate_hz: demand,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(ignore_advice: bool, demand_rate_hz: Option<f64>) -> PacingArgs {
        PacingArgs {
            ignore_advice,
            demand_rate_hz,
        }
    }

    #[test]
    fn paced_robots_demand_three_chunks_a_second_and_unpaced_ones_a_tick() {
        let paced = args(false, None).settings(30.0).unwrap();
        assert_eq!(paced, PacingSettings::paced());
        assert_eq!(paced.demand_hz(30.0), 3.0);
        let unpaced = args(true, None).settings(30.0).unwrap();
        assert_eq!(unpaced.demand_rate_hz, None);
        assert_eq!(unpaced.demand_hz(30.0), 30.0);
        assert_eq!(
            args(true, Some(5.0))
                .settings(30.0)
                .unwrap()
                .demand_hz(30.0),
            5.0
        );
    }

    #[test]
    fn a_demand_rate_outside_the_tick_rate_is_refused() {
        for hz in [0.0, -1.0, 31.0, f64::NAN, f64::INFINITY] {
            let e = args(false, Some(hz))
                .settings(30.0)
                .unwrap_err()
                .to_string();
            assert!(e.contains("--demand-rate") && e.contains("(0, 30]"), "{e}");
        }
    }
}
