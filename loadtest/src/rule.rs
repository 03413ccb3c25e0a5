//! When a run holds, and which limit it reached when it does not: pure functions of a run's counts,
//! so that the rule is tested with exact numbers and the report only quotes it.
//!
//! **Demanded.** A mock robot ticks at `rate` and publishes one observation per tick; its link sends the
//! newest observation as soon as nothing is in flight (one request in flight, never the same tick
//! twice). So a robot at 30 Hz demands exactly one request per tick period of the measured window:
//! `demanded = floor(window_s * rate_hz)` per robot, whatever the server does. A round trip longer
//! than a tick period therefore costs demand: the robot could not send at the ticks it spent waiting,
//! which is exactly what a fleet that wants a fresh chunk every tick loses. Robots that honour the
//! server's advised interval (`crate::pacing`) demand `floor(window_s * demand_rate_hz)` instead
//! (3 chunks per second by default): they degrade by rate, and are judged by the same rules.
//!
//! **Served.** A request answered with a chunk that the robot took over, within the round-trip budget
//! (counted by the link as `plans_on_time`), during the measured window; capped at the robot's demand
//! (a request sent just before the window and answered inside it would otherwise count twice).
//!
//! **Starved.** A tick with no usable chunk (the active one ran out, or none came yet); no robot may
//! starve for longer than one chunk's horizon (H steps).
//!
//! **Holds** when `served >= 99 % of demanded` and no robot starved longer than one chunk. Refusals,
//! errors and late answers do not fail a run by themselves: they fail it when they cost service.

use serde::Serialize;

/// Served requests per demanded request a run must reach to hold, in per cent (integer arithmetic:
/// `served * 100 >= demanded * 99`).
pub const MIN_SERVED_PERCENT: u64 = 99;
/// Server CPU use, as a fraction of its cores, from which the server counts as saturated. Below 1
/// because busy workers still leave idle gaps between batches (the batcher hands over, gRPC threads
/// wait on the network), so a server at 90 % has no headroom left for more robots.
pub const CPU_SATURATED_FRACTION: f64 = 0.9;

/// A limit a run reached, in the order [`limits_reached`] reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Limit {
    /// The server's admission queue refused (RESOURCE_EXHAUSTED) at least 1 % of the demand.
    Queue,
    /// The server's cores (or, on a shared host, the host's cores) were saturated.
    Cpu,
    /// At least 1 % of the demand was answered over the round-trip budget, or a robot starved
    /// longer than one chunk.
    Budget,
    /// None of the above, with the CPU known: round trips over one tick period, with idle cores
    /// (e.g. one request's inference takes longer than a tick on the worker it runs on).
    Latency,
    /// None of the above, and the server's CPU use is unknown (no `--metrics`): CPU or latency.
    Unknown,
}

impl Limit {
    /// The name the report uses.
    pub fn name(self) -> &'static str {
        match self {
            Limit::Queue => "queue",
            Limit::Cpu => "cpu",
            Limit::Budget => "budget",
            Limit::Latency => "latency",
            Limit::Unknown => "unknown",
        }
    }
}

/// CPU use over the measured window.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CpuUse {
    /// The server's cores busy: delta of its `process_cpu_seconds_total` over the wall time between
    /// the two scrapes.
    pub server_cores_busy: f64,
    /// Cores the server may use (its `abp_cpu_cores`), if it says.
    pub server_cores: Option<f64>,
    /// The load tester's own cores busy over the window (getrusage).
    pub loadtest_cores_busy: f64,
    /// Whether the server runs on the load tester's host (its metrics address is loopback): the two
    /// then share the host's cores.
    pub shared_host: bool,
    /// The load tester's host cores.
    pub host_cores: f64,
    /// The load tester's host busy over the window, all processes (`/proc/stat`), as a fraction of
    /// its cores; `None` where unknown.
    pub host_busy_fraction: Option<f64>,
}

impl CpuUse {
    /// The server's cores busy as a fraction of its cores, if it says how many it has.
    pub fn server_fraction(&self) -> Option<f64> {
        self.server_cores
            .filter(|&c| c > 0.0)
            .map(|c| self.server_cores_busy / c)
    }

    /// Whether the CPU was the limit: the server's cores at [`CPU_SATURATED_FRACTION`] or more, or,
    /// on a shared host, the host at that fraction: server and load tester together, or all its
    /// processes (other work on the host takes the server's cores just the same).
    pub fn saturated(&self) -> bool {
        let server = self
            .server_fraction()
            .is_some_and(|f| f >= CPU_SATURATED_FRACTION);
        let ours = self.host_cores > 0.0
            && (self.server_cores_busy + self.loadtest_cores_busy) / self.host_cores
                >= CPU_SATURATED_FRACTION;
        let all = self
            .host_busy_fraction
            .is_some_and(|f| f >= CPU_SATURATED_FRACTION);
        server || (self.shared_host && (ours || all))
    }
}

/// The counts of one run's measured window that the rule looks at.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WindowCounts {
    /// Requests demanded, all robots (one per tick period each).
    pub demanded: u64,
    /// Requests served: chunks taken over within the budget, capped at each robot's demand.
    pub served: u64,
    /// Requests refused with RESOURCE_EXHAUSTED (the server's queue was full).
    pub refused: u64,
    /// Chunks taken over with a round trip over the budget.
    pub over_budget: u64,
    /// Longest run of starved ticks of any robot.
    pub longest_starved_ticks: u64,
    /// The longest run of starved ticks allowed: one chunk's horizon in ticks.
    pub max_starved_ticks: u64,
    /// CPU use (`None`: unknown).
    pub cpu: Option<CpuUse>,
}

/// Whether `served` is at least [`MIN_SERVED_PERCENT`] of `demanded` (exactly: no rounding); nothing
/// demanded never holds.
pub fn enough_served(served: u64, demanded: u64) -> bool {
    demanded > 0
        && u128::from(served) * 100 >= u128::from(demanded) * u128::from(MIN_SERVED_PERCENT)
}

/// At least 1 % of `demanded` (the share that alone breaks [`MIN_SERVED_PERCENT`]).
fn one_percent_of(count: u64, demanded: u64) -> bool {
    u128::from(count) * 100 >= u128::from(demanded) * u128::from(100 - MIN_SERVED_PERCENT)
        && count > 0
}

/// The verdict on one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// Whether the run held.
    pub holds: bool,
    /// The limits reached, in [`Limit`] order (empty when it held).
    pub limits: Vec<Limit>,
    /// Why it did not hold, in words (empty when it held).
    pub failed_because: Vec<String>,
}

/// The limits a run that did not hold reached, in [`Limit`] order; always at least one
/// ([`Limit::Latency`] or [`Limit::Unknown`] when no other applies).
pub fn limits_reached(c: &WindowCounts) -> Vec<Limit> {
    let mut limits = Vec::new();
    if one_percent_of(c.refused, c.demanded) {
        limits.push(Limit::Queue);
    }
    if c.cpu.is_some_and(|cpu| cpu.saturated()) {
        limits.push(Limit::Cpu);
    }
    if one_percent_of(c.over_budget, c.demanded) || c.longest_starved_ticks > c.max_starved_ticks {
        limits.push(Limit::Budget);
    }
    if limits.is_empty() {
        limits.push(if c.cpu.is_some() {
            Limit::Latency
        } else {
            Limit::Unknown
        });
    }
    limits
}

/// Applies the rule to a run's window.
pub fn judge(c: &WindowCounts) -> Verdict {
    let mut failed = Vec::new();
    if !enough_served(c.served, c.demanded) {
        failed.push(format!(
            "served {} of {} demanded ({:.2} % < {MIN_SERVED_PERCENT} %)",
            c.served,
            c.demanded,
            percent(c.served, c.demanded)
        ));
    }
    if c.longest_starved_ticks > c.max_starved_ticks {
        failed.push(format!(
            "a robot starved {} ticks > one chunk ({} ticks)",
            c.longest_starved_ticks, c.max_starved_ticks
        ));
    }
    let holds = failed.is_empty();
    Verdict {
        holds,
        limits: if holds { Vec::new() } else { limits_reached(c) },
        failed_because: failed,
    }
}

/// `part / whole` in per cent (0 when nothing was demanded).
pub fn percent(part: u64, whole: u64) -> f64 {
    if whole == 0 {
        0.0
    } else {
        100.0 * part as f64 / whole as f64
    }
}

/// One chunk's horizon in ticks at `rate_hz`: `H` steps of `step_s` each, rounded down (a starved run
/// longer than this outlasted a whole chunk).
pub fn chunk_ticks(horizon_steps: usize, step_s: f64, rate_hz: f64) -> u64 {
    // The small epsilon keeps 32 steps at 30 Hz from becoming 31.999... ticks.
    (horizon_steps as f64 * step_s * rate_hz + 1e-9).floor() as u64
}

/// A robot's demand over a window of `window_s` seconds at `rate_hz`: one request per whole tick period.
pub fn demanded_per_robot(window_s: f64, rate_hz: f64) -> u64 {
    (window_s * rate_hz + 1e-9).floor().max(0.0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counts(served: u64, demanded: u64) -> WindowCounts {
        WindowCounts {
            demanded,
            served,
            max_starved_ticks: 32,
            ..WindowCounts::default()
        }
    }

    fn cpu(server_busy: f64, cores: f64) -> CpuUse {
        CpuUse {
            server_cores_busy: server_busy,
            server_cores: Some(cores),
            loadtest_cores_busy: 0.0,
            shared_host: false,
            host_cores: cores,
            host_busy_fraction: None,
        }
    }

    #[test]
    fn ninety_nine_per_cent_served_holds_and_98_9_does_not() {
        assert!(judge(&counts(990, 1000)).holds);
        assert!(judge(&counts(1000, 1000)).holds);
        let v = judge(&counts(989, 1000));
        assert!(!v.holds);
        assert_eq!(
            v.failed_because,
            ["served 989 of 1000 demanded (98.90 % < 99 %)"]
        );
        // Exact, no float rounding: 99 of 100 holds, 9899 of 10000 does not.
        assert!(enough_served(99, 100));
        assert!(!enough_served(9_899, 10_000));
        assert!(enough_served(9_900, 10_000));
        // Nothing demanded (no robot ran in the window) is not a run that held.
        assert!(!enough_served(0, 0));
    }

    #[test]
    fn a_starvation_one_tick_longer_than_a_chunk_fails() {
        let at = |ticks| WindowCounts {
            longest_starved_ticks: ticks,
            ..counts(1000, 1000)
        };
        assert!(judge(&at(32)).holds);
        let v = judge(&at(33));
        assert!(!v.holds);
        assert_eq!(
            v.failed_because,
            ["a robot starved 33 ticks > one chunk (32 ticks)"]
        );
        assert_eq!(v.limits, [Limit::Budget]);
        // The oracle's chunk: H = 32 steps at 30 Hz, ticked at 30 Hz, is 32 ticks; at 60 Hz, 64.
        assert_eq!(chunk_ticks(32, 1.0 / 30.0, 30.0), 32);
        assert_eq!(chunk_ticks(32, 1.0 / 30.0, 60.0), 64);
    }

    #[test]
    fn a_few_refusals_do_not_fail_a_run_that_served_99_per_cent() {
        // The case: 3 refusals in 27,000 requests with the CPU half idle.
        let c = WindowCounts {
            refused: 3,
            cpu: Some(cpu(1.0, 2.0)),
            ..counts(26_990, 27_000)
        };
        let v = judge(&c);
        assert!(v.holds, "{v:?}");
        assert!(v.limits.is_empty());
    }

    #[test]
    fn the_limits_are_classified_in_order() {
        let failing = counts(900, 1000);
        // Refusals of 1 % of the demand or more: the queue.
        let queue = WindowCounts {
            refused: 10,
            cpu: Some(cpu(1.0, 2.0)),
            ..failing
        };
        assert_eq!(judge(&queue).limits, [Limit::Queue]);
        // 9 refusals in 1000 are under 1 %: not the queue; idle CPU, nothing late: latency.
        let latency = WindowCounts {
            refused: 9,
            ..queue
        };
        assert_eq!(judge(&latency).limits, [Limit::Latency]);
        // The same without CPU figures: unknown, not invented.
        let unknown = WindowCounts {
            cpu: None,
            ..latency
        };
        assert_eq!(judge(&unknown).limits, [Limit::Unknown]);
        // Server cores at 90 %: the CPU; at 89 %, not.
        let saturated = WindowCounts {
            cpu: Some(cpu(1.8, 2.0)),
            ..failing
        };
        assert_eq!(judge(&saturated).limits, [Limit::Cpu]);
        let not_quite = WindowCounts {
            cpu: Some(cpu(1.78, 2.0)),
            ..failing
        };
        assert_eq!(judge(&not_quite).limits, [Limit::Latency]);
        // Late answers of 1 % of the demand: the budget.
        let late = WindowCounts {
            over_budget: 10,
            cpu: Some(cpu(0.5, 2.0)),
            ..failing
        };
        assert_eq!(judge(&late).limits, [Limit::Budget]);
        // All three at once, in order.
        let all = WindowCounts {
            refused: 50,
            over_budget: 50,
            cpu: Some(cpu(2.0, 2.0)),
            ..failing
        };
        assert_eq!(
            judge(&all).limits,
            [Limit::Queue, Limit::Cpu, Limit::Budget]
        );
        // A run that holds reached no limit, even with a saturated CPU.
        let busy_but_fine = WindowCounts {
            cpu: Some(cpu(2.0, 2.0)),
            ..counts(1000, 1000)
        };
        assert!(judge(&busy_but_fine).limits.is_empty());
    }

    #[test]
    fn a_shared_host_counts_the_load_tester_too() {
        let shared = CpuUse {
            server_cores_busy: 1.2,
            server_cores: Some(2.0),
            loadtest_cores_busy: 0.7,
            shared_host: true,
            host_cores: 2.0,
            host_busy_fraction: None,
        };
        assert_eq!(shared.server_fraction(), Some(0.6));
        assert!(shared.saturated());
        assert!(
            !CpuUse {
                shared_host: false,
                ..shared
            }
            .saturated()
        );
        // Cores unknown: the fraction is unknown, and only the shared-host test can say saturated.
        let no_cores = CpuUse {
            server_cores: None,
            shared_host: false,
            ..shared
        };
        assert_eq!(no_cores.server_fraction(), None);
        assert!(!no_cores.saturated());
        // Other processes on a shared host: saturated at 90 % of the host, whatever ours use.
        let crowded = CpuUse {
            server_cores_busy: 0.4,
            loadtest_cores_busy: 0.4,
            host_busy_fraction: Some(0.9),
            ..shared
        };
        assert!(crowded.saturated());
        assert!(
            !CpuUse {
                host_busy_fraction: Some(0.89),
                ..crowded
            }
            .saturated()
        );
        // On another host, the load tester's host being busy says nothing about the server.
        assert!(
            !CpuUse {
                shared_host: false,
                ..crowded
            }
            .saturated()
        );
    }

    #[test]
    fn demand_is_one_request_per_whole_tick_period() {
        assert_eq!(demanded_per_robot(6.0, 30.0), 180);
        assert_eq!(demanded_per_robot(6.03, 30.0), 180);
        assert_eq!(demanded_per_robot(6.034, 30.0), 181);
        assert_eq!(demanded_per_robot(0.0, 30.0), 0);
        assert_eq!(percent(0, 0), 0.0);
        assert_eq!(percent(1, 4), 25.0);
    }
}
