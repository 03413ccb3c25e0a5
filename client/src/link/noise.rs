//! Which initial noise each request asks the server's sampler for.
//!
//! A flow-matching policy maps an observation and an initial noise to a chunk. With fresh noise per
//! request (the default, as the paper samples) two chunks asked a tick apart can come from different
//! modes, and async execution, which switches to a new chunk at nearly every tick, carries that
//! sample-to-sample spread straight into the commanded acceleration. Repeating one noise makes the
//! policy a smooth function of the observation alone: chunks asked a tick apart differ only as much
//! as the observations do. Measured in the MuJoCo world (docs/paper-results-mujoco.md): as smooth as
//! the server's `noise_scale` 0, but one fixed sample is biased, and it lifted less often (7/20
//! against 16/20 at scale 0 and 19/20 with fresh noise).

use serde::{Deserialize, Serialize};

/// The seed a repeating stream uses when no seed base is configured.
pub const REPEAT_DEFAULT_SEED: u64 = 0;

/// How the requests' noise is chosen (`noise`, `--noise`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum RequestNoise {
    /// New noise per request: `seed + id` with a seed base, server-chosen without one.
    #[default]
    Fresh,
    /// The same noise for every request: the seed base (or [`REPEAT_DEFAULT_SEED`]) as it is.
    Repeat,
}

impl RequestNoise {
    /// The seed request `id` is sent with, given the configured seed base.
    pub fn seed_for(self, base: Option<u64>, id: u64) -> Option<u64> {
        match self {
            Self::Fresh => base.map(|s| s.wrapping_add(id)),
            Self::Repeat => Some(base.unwrap_or(REPEAT_DEFAULT_SEED)),
        }
    }

    /// The lowercase name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Fresh => "fresh",
            Self::Repeat => "repeat",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresh_adds_the_request_id_and_leaves_an_unseeded_stream_to_the_server() {
        assert_eq!(RequestNoise::Fresh.seed_for(Some(10), 5), Some(15));
        assert_eq!(RequestNoise::Fresh.seed_for(Some(u64::MAX), 2), Some(1));
        assert_eq!(RequestNoise::Fresh.seed_for(None, 5), None);
    }

    #[test]
    fn repeat_sends_one_seed_for_every_request() {
        assert_eq!(RequestNoise::Repeat.seed_for(Some(10), 5), Some(10));
        assert_eq!(RequestNoise::Repeat.seed_for(Some(10), 6), Some(10));
        assert_eq!(
            RequestNoise::Repeat.seed_for(None, 7),
            Some(REPEAT_DEFAULT_SEED)
        );
    }
}
