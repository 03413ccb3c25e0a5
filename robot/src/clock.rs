//! The control loop's clock, injected so that tests and simulations step time themselves.
//!
//! Every time in the client is a [`Duration`] since the clock's epoch (the session start). The real
//! clock is `CLOCK_MONOTONIC`; observations are stamped with it and nothing else ever matters (the
//! server's clock is never read).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_gettime, clock_nanosleep};

/// A monotonic time source with absolute-deadline sleeping.
pub trait Clock: Send + Sync {
    /// Time since the clock's epoch.
    fn now(&self) -> Duration;

    /// Blocks the calling thread until `now() >= deadline` (returns at once if it already is).
    fn sleep_until(&self, deadline: Duration);
}

/// `CLOCK_MONOTONIC`, sleeping with `clock_nanosleep(TIMER_ABSTIME)` so that a late wake-up never
/// shifts later deadlines (no drift, unlike a relative `sleep(period - elapsed)`).
#[derive(Debug)]
pub struct MonotonicClock {
    epoch: Instant,
    /// The same instant as `epoch` on `CLOCK_MONOTONIC`, for absolute sleeps; `None` if the kernel
    /// refused to read the clock (then sleeps fall back to relative `std::thread::sleep`).
    epoch_ts: Option<TimeSpec>,
}

impl MonotonicClock {
    /// A clock whose epoch is now.
    pub fn new() -> Self {
        // `Instant` is CLOCK_MONOTONIC on Linux; both are read back to back.
        let epoch_ts = clock_gettime(ClockId::CLOCK_MONOTONIC).ok();
        let epoch = Instant::now();
        Self { epoch, epoch_ts }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    fn sleep_until(&self, deadline: Duration) {
        if let Some(epoch_ts) = self.epoch_ts {
            let target = epoch_ts + TimeSpec::from_duration(deadline);
            loop {
                match clock_nanosleep(
                    ClockId::CLOCK_MONOTONIC,
                    ClockNanosleepFlags::TIMER_ABSTIME,
                    &target,
                ) {
                    Ok(_) => return,
                    Err(nix::errno::Errno::EINTR) => continue,
                    Err(_) => break,
                }
            }
        }
        let now = self.now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        }
    }
}

/// A clock that only moves when told to: `sleep_until` jumps straight to the deadline. Shared between
/// threads (all methods take `&self`).
#[derive(Debug, Default)]
pub struct ManualClock {
    now_ns: AtomicU64,
}

impl ManualClock {
    /// A manual clock at `start`.
    pub fn new(start: Duration) -> Self {
        Self {
            now_ns: AtomicU64::new(duration_to_ns(start)),
        }
    }

    /// Moves the clock to `t` (never backwards: an earlier `t` is ignored).
    pub fn set(&self, t: Duration) {
        self.now_ns.fetch_max(duration_to_ns(t), Ordering::AcqRel);
    }

    /// Moves the clock forward by `dt`.
    pub fn advance(&self, dt: Duration) {
        self.now_ns.fetch_add(duration_to_ns(dt), Ordering::AcqRel);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.now_ns.load(Ordering::Acquire))
    }

    fn sleep_until(&self, deadline: Duration) {
        self.set(deadline);
    }
}

/// Nanoseconds of `d`, saturating at `u64::MAX` (about 584 years).
pub fn duration_to_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_jumps_to_deadlines_and_never_goes_back() {
        let clock = ManualClock::new(Duration::from_millis(5));
        clock.sleep_until(Duration::from_millis(40));
        assert_eq!(clock.now(), Duration::from_millis(40));
        clock.sleep_until(Duration::from_millis(10));
        assert_eq!(clock.now(), Duration::from_millis(40));
        clock.advance(Duration::from_micros(250));
        assert_eq!(clock.now(), Duration::from_micros(40_250));
    }

    #[test]
    fn monotonic_clock_sleeps_to_an_absolute_deadline() {
        let clock = MonotonicClock::new();
        let deadline = clock.now() + Duration::from_millis(3);
        clock.sleep_until(deadline);
        assert!(clock.now() >= deadline);
        // A deadline in the past returns at once and time keeps moving forward.
        let before = clock.now();
        clock.sleep_until(Duration::ZERO);
        assert!(clock.now() >= before);
    }
}
