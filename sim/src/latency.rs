//! The simulated network of a virtual-time evaluation: how long each request's round trip takes
//! (fixed, normal with jitter, or replayed from a trace of measured round trips) and when the link is
//! out. Draws come from a seeded ChaCha8 stream, so an episode's round trips are the same on every run.

use std::path::Path;
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Where round trips come from.
#[derive(Debug, Clone, PartialEq)]
pub enum RoundTrip {
    /// Every round trip takes this long.
    Fixed(Duration),
    /// Normal with this mean and standard deviation, clamped at 0.
    Normal {
        /// Mean.
        mean: Duration,
        /// Standard deviation.
        sd: Duration,
    },
    /// The round trips of a trace, in order, starting over at its end.
    Trace(Vec<Duration>),
}

/// A window during which no request is answered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outage {
    /// Start, on the session clock.
    pub start: Duration,
    /// End (exclusive).
    pub end: Duration,
}

/// The network model of an evaluation: round trips and outages.
#[derive(Debug, Clone, PartialEq)]
pub struct LatencyModel {
    /// Round trips.
    pub round_trip: RoundTrip,
    /// Outages, on the session clock of every episode.
    pub outages: Vec<Outage>,
}

/// Why a latency spec was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LatencyError {
    /// The spec does not parse or is out of range.
    #[error("latency `{spec}`: {why}")]
    Spec {
        /// The spec as given.
        spec: String,
        /// What is wrong.
        why: String,
    },
}

/// Longest round trip a model may give (a request older than this is stale on any chunk anyway).
pub const MAX_ROUND_TRIP: Duration = Duration::from_secs(10);

impl LatencyModel {
    /// A model without outages.
    pub fn new(round_trip: RoundTrip) -> Self {
        Self {
            round_trip,
            outages: Vec::new(),
        }
    }

    /// Parses `fixed:MS`, `normal:MEAN_MS,SD_MS` or `trace:FILE` (one round trip in ms per line; `#`
    /// comments and blank lines skipped).
    ///
    /// # Errors
    /// [`LatencyError::Spec`] naming what is wrong: an unknown kind, a number that does not parse, is
    /// negative, not finite or above [`MAX_ROUND_TRIP`], an unreadable or empty trace.
    pub fn parse_round_trip(spec: &str) -> Result<RoundTrip, LatencyError> {
        let err = |why: String| LatencyError::Spec {
            spec: spec.to_owned(),
            why,
        };
        let (kind, args) = spec
            .split_once(':')
            .ok_or_else(|| err("expected fixed:MS, normal:MEAN,SD or trace:FILE".to_owned()))?;
        match kind {
            "fixed" => Ok(RoundTrip::Fixed(ms(args).map_err(err)?)),
            "normal" => {
                let (mean, sd) = args
                    .split_once(',')
                    .ok_or_else(|| err("normal needs MEAN_MS,SD_MS".to_owned()))?;
                Ok(RoundTrip::Normal {
                    mean: ms(mean).map_err(err)?,
                    sd: ms(sd).map_err(err)?,
                })
            }
            "trace" => {
                let text = std::fs::read_to_string(Path::new(args))
                    .map_err(|e| err(format!("cannot read {args}: {e}")))?;
                let trace = text
                    .lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !l.starts_with('#'))
                    .enumerate()
                    .map(|(i, l)| ms(l).map_err(|why| err(format!("line {}: {why}", i + 1))))
                    .collect::<Result<Vec<_>, _>>()?;
                if trace.is_empty() {
                    return Err(err(format!("{args} holds no round trip")));
                }
                Ok(RoundTrip::Trace(trace))
            }
            other => Err(err(format!(
                "unknown kind `{other}` (fixed, normal or trace)"
            ))),
        }
    }

    /// Parses an outage `START-END` in seconds of the session clock (e.g. `1.0-1.5`).
    ///
    /// # Errors
    /// [`LatencyError::Spec`] for a malformed, negative or empty window.
    pub fn parse_outage(spec: &str) -> Result<Outage, LatencyError> {
        let err = |why: &str| LatencyError::Spec {
            spec: spec.to_owned(),
            why: why.to_owned(),
        };
        let (a, b) = spec
            .split_once('-')
            .ok_or_else(|| err("expected START-END in seconds"))?;
        let secs = |s: &str| {
            s.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0 && *v < 1e6)
                .map(Duration::from_secs_f64)
        };
        let (start, end) = (
            secs(a).ok_or_else(|| err("bad start"))?,
            secs(b).ok_or_else(|| err("bad end"))?,
        );
        if end <= start {
            return Err(err("the end must come after the start"));
        }
        Ok(Outage { start, end })
    }

    /// The network of one episode, its draws seeded by `seed`.
    pub fn episode(&self, seed: u64) -> EpisodeNetwork<'_> {
        EpisodeNetwork {
            model: self,
            rng: ChaCha8Rng::seed_from_u64(seed),
            next_trace: 0,
        }
    }
}

/// `ms` as a duration, checked.
fn ms(s: &str) -> Result<Duration, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{}` is not a number of milliseconds", s.trim()))?;
    if !(v.is_finite() && v >= 0.0) {
        return Err(format!("{v} ms must be a finite number >= 0"));
    }
    let d = Duration::from_secs_f64(v / 1e3);
    if d > MAX_ROUND_TRIP {
        return Err(format!("{v} ms is above the {MAX_ROUND_TRIP:?} limit"));
    }
    Ok(d)
}

/// The network as one episode sees it.
#[derive(Debug)]
pub struct EpisodeNetwork<'a> {
    model: &'a LatencyModel,
    rng: ChaCha8Rng,
    next_trace: usize,
}

impl EpisodeNetwork<'_> {
    /// The next request's round trip.
    pub fn round_trip(&mut self) -> Duration {
        match &self.model.round_trip {
            RoundTrip::Fixed(d) => *d,
            RoundTrip::Normal { mean, sd } => {
                let drawn = Normal::new(mean.as_secs_f64(), sd.as_secs_f64())
                    .map_or(mean.as_secs_f64(), |n| n.sample(&mut self.rng));
                Duration::from_secs_f64(drawn.clamp(0.0, MAX_ROUND_TRIP.as_secs_f64()))
            }
            RoundTrip::Trace(trace) => {
                let d = trace[self.next_trace % trace.len()];
                self.next_trace += 1;
                d
            }
        }
    }

    /// The outage a request sent at `sent` and answered at `arrival` runs into, if any.
    pub fn outage_between(&self, sent: Duration, arrival: Duration) -> Option<Outage> {
        self.model
            .outages
            .iter()
            .copied()
            .find(|o| o.start <= arrival && sent < o.end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: fn(u64) -> Duration = Duration::from_millis;

    #[test]
    fn parses_fixed_normal_and_traces() {
        assert_eq!(
            LatencyModel::parse_round_trip("fixed:50").unwrap(),
            RoundTrip::Fixed(MS(50))
        );
        assert_eq!(
            LatencyModel::parse_round_trip("normal:80,20").unwrap(),
            RoundTrip::Normal {
                mean: MS(80),
                sd: MS(20)
            }
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rtt.txt");
        std::fs::write(&path, "# measured\n12.5\n\n30\n").unwrap();
        assert_eq!(
            LatencyModel::parse_round_trip(&format!("trace:{}", path.display())).unwrap(),
            RoundTrip::Trace(vec![Duration::from_micros(12_500), MS(30)])
        );
    }

    #[test]
    fn refuses_bad_specs_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.txt");
        std::fs::write(&empty, "# nothing\n").unwrap();
        let bad = dir.path().join("bad.txt");
        std::fs::write(&bad, "10\nfast\n").unwrap();
        for (spec, want) in [
            ("50".to_owned(), "expected fixed"),
            ("fixed:-1".to_owned(), ">= 0"),
            ("fixed:NaN".to_owned(), "finite"),
            ("fixed:1e9".to_owned(), "limit"),
            ("normal:5".to_owned(), "MEAN_MS,SD_MS"),
            ("gamma:5".to_owned(), "unknown kind"),
            ("trace:/nonexistent".to_owned(), "cannot read"),
            (format!("trace:{}", empty.display()), "no round trip"),
            (format!("trace:{}", bad.display()), "line 2"),
        ] {
            let e = LatencyModel::parse_round_trip(&spec)
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{spec}: {e}");
        }
        for spec in ["1.5", "2-1", "a-2", "-1-2", "1-inf"] {
            assert!(LatencyModel::parse_outage(spec).is_err(), "{spec}");
        }
        assert_eq!(
            LatencyModel::parse_outage("1-1.5").unwrap(),
            Outage {
                start: MS(1000),
                end: MS(1500)
            }
        );
    }

    #[test]
    fn draws_repeat_per_seed_and_traces_cycle() {
        let normal = LatencyModel::new(RoundTrip::Normal {
            mean: MS(80),
            sd: MS(20),
        });
        let draws = |seed| {
            let mut n = normal.episode(seed);
            (0..200).map(|_| n.round_trip()).collect::<Vec<_>>()
        };
        assert_eq!(draws(7), draws(7));
        assert_ne!(draws(7), draws(8));
        let d = draws(7);
        let mean = d.iter().map(Duration::as_secs_f64).sum::<f64>() / d.len() as f64;
        // 200 draws of sd 20 ms: the mean's standard error is 1.4 ms.
        assert!((mean - 0.080).abs() < 0.006, "{mean}");
        let trace = LatencyModel::new(RoundTrip::Trace(vec![MS(1), MS(2)]));
        let mut n = trace.episode(0);
        let got: Vec<_> = (0..5).map(|_| n.round_trip()).collect();
        assert_eq!(got, [MS(1), MS(2), MS(1), MS(2), MS(1)]);
    }

    #[test]
    fn a_request_overlapping_an_outage_is_lost() {
        let mut model = LatencyModel::new(RoundTrip::Fixed(MS(50)));
        model.outages.push(Outage {
            start: MS(1000),
            end: MS(1500),
        });
        let n = model.episode(0);
        assert_eq!(n.outage_between(MS(900), MS(950)), None);
        assert!(n.outage_between(MS(960), MS(1010)).is_some()); // answered inside
        assert!(n.outage_between(MS(1200), MS(1250)).is_some()); // sent inside
        assert_eq!(n.outage_between(MS(1500), MS(1550)), None); // the end is exclusive
    }
}
