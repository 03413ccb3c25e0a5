//! The command watchdog the Piper firmware lacks: if the control loop stops ticking, stop the arm.
//!
//! The arm holds its last target forever when commands stop (piper.md: there is no firmware watchdog).
//! [`Watchdog`] is shared between the driver (which kicks it on every command) and a
//! [`WatchdogThread`] on its own bus handle that polls it. After `hold_after` without a command it
//! re-sends the last joint target and the mode frame (so the arm holds a complete, known target even if
//! the loop died halfway through a tick) and trips; after a further `quick_stop_after` it sends the quick
//! stop (a damped descent). Once tripped, the driver refuses to go on until it is recovered.
//! [`Watchdog::poll`] is the whole policy and takes the time as an argument, so tests drive it directly.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU8, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use super::bus::{BusError, CanBus};
use super::codec::{JointTargets, MotionAction, MotionCtrl1, MotionCtrl2, NUM_JOINTS};
use abp_robot::clock::{Clock, duration_to_ns};

/// When the watchdog acts.
#[derive(Debug, Clone, PartialEq)]
pub struct WatchdogConfig {
    /// Whether the driver arms a watchdog at all.
    pub enabled: bool,
    /// Time without a command after which the arm is held and the watchdog trips (200 ms: 6 ticks at
    /// 30 Hz).
    pub hold_after: Duration,
    /// Further time after the hold before the quick stop; `None` holds forever.
    pub quick_stop_after: Option<Duration>,
    /// Run the watchdog on its own thread (the real arm); tests poll it by hand instead.
    pub run_thread: bool,
    /// How often the thread polls.
    pub poll_period: Duration,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            hold_after: Duration::from_millis(200),
            quick_stop_after: Some(Duration::from_secs(2)),
            run_thread: true,
            poll_period: Duration::from_millis(10),
        }
    }
}

/// What a poll found or did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogAction {
    /// Not armed (before bring-up or after a stop).
    Disarmed,
    /// Commands are arriving in time.
    Healthy,
    /// This poll sent the hold.
    Held,
    /// This poll sent the quick stop.
    QuickStopped,
    /// Already tripped earlier; nothing more to send now.
    AlreadyTripped,
}

/// How far a tripped watchdog went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TripStage {
    /// The arm holds its last target.
    Held,
    /// The quick stop was sent too.
    QuickStopped,
}

const STAGE_OK: u8 = 0;
const STAGE_HELD: u8 = 1;
const STAGE_QUICK_STOPPED: u8 = 2;

#[derive(Debug)]
struct Shared {
    armed: AtomicBool,
    last_kick_ns: AtomicU64,
    stage: AtomicU8,
    tripped_silence_ns: AtomicU64,
    hold_mdeg: [AtomicI32; NUM_JOINTS],
}

/// The watchdog's shared state; clones share it.
#[derive(Debug, Clone)]
pub struct Watchdog {
    shared: Arc<Shared>,
    config: WatchdogConfig,
    mode: MotionCtrl2,
}

impl Watchdog {
    /// A disarmed watchdog; `mode` is the 0x151 frame re-sent with the hold.
    pub fn new(config: WatchdogConfig, mode: MotionCtrl2) -> Self {
        Self {
            shared: Arc::new(Shared {
                armed: AtomicBool::new(false),
                last_kick_ns: AtomicU64::new(0),
                stage: AtomicU8::new(STAGE_OK),
                tripped_silence_ns: AtomicU64::new(0),
                hold_mdeg: std::array::from_fn(|_| AtomicI32::new(0)),
            }),
            config,
            mode,
        }
    }

    /// Its configuration.
    pub fn config(&self) -> &WatchdogConfig {
        &self.config
    }

    /// Arms it at `now`, holding `hold` if it fires before the first command.
    pub fn arm(&self, now: Duration, hold: &JointTargets) {
        self.shared.stage.store(STAGE_OK, Ordering::Release);
        self.kick(now, hold);
        self.shared
            .armed
            .store(self.config.enabled, Ordering::Release);
    }

    /// Records a command sent at `now` with joint targets `targets`.
    pub fn kick(&self, now: Duration, targets: &JointTargets) {
        for (slot, &mdeg) in self.shared.hold_mdeg.iter().zip(&targets.mdeg) {
            slot.store(mdeg, Ordering::Relaxed);
        }
        self.shared
            .last_kick_ns
            .store(duration_to_ns(now), Ordering::Release);
    }

    /// Stops watching (after a stop, or before a recovery).
    pub fn disarm(&self) {
        self.shared.armed.store(false, Ordering::Release);
    }

    /// Whether it is armed.
    pub fn is_armed(&self) -> bool {
        self.shared.armed.load(Ordering::Acquire)
    }

    /// If it tripped: how far it went and how long commands had been missing when it did.
    pub fn tripped(&self) -> Option<(TripStage, Duration)> {
        let silence = Duration::from_nanos(self.shared.tripped_silence_ns.load(Ordering::Acquire));
        match self.shared.stage.load(Ordering::Acquire) {
            STAGE_HELD => Some((TripStage::Held, silence)),
            STAGE_QUICK_STOPPED => Some((TripStage::QuickStopped, silence)),
            _ => None,
        }
    }

    /// Clears a trip (the driver calls this when it recovers).
    pub fn reset(&self) {
        self.shared.stage.store(STAGE_OK, Ordering::Release);
    }

    fn hold_targets(&self) -> JointTargets {
        JointTargets {
            mdeg: std::array::from_fn(|k| self.shared.hold_mdeg[k].load(Ordering::Relaxed)),
        }
    }

    /// Checks the time since the last command at `now` and sends the hold or the quick stop on `bus` when
    /// they are due. This is everything the watchdog thread does.
    pub fn poll(&self, now: Duration, bus: &mut dyn CanBus) -> Result<WatchdogAction, BusError> {
        if !self.is_armed() {
            return Ok(WatchdogAction::Disarmed);
        }
        let last = Duration::from_nanos(self.shared.last_kick_ns.load(Ordering::Acquire));
        let silence = now.saturating_sub(last);
        let stage = self.shared.stage.load(Ordering::Acquire);
        if stage == STAGE_OK {
            if silence < self.config.hold_after {
                return Ok(WatchdogAction::Healthy);
            }
            // Only one poller wins the trip (the thread and the driver may both poll).
            if self
                .shared
                .stage
                .compare_exchange(STAGE_OK, STAGE_HELD, Ordering::AcqRel, Ordering::Acquire)
                .is_err()
            {
                return Ok(WatchdogAction::AlreadyTripped);
            }
            self.shared
                .tripped_silence_ns
                .store(duration_to_ns(silence), Ordering::Release);
            tracing::error!(
                silence_ms = silence.as_millis() as u64,
                limit_ms = self.config.hold_after.as_millis() as u64,
                "watchdog: no command from the control loop; holding the arm at its last target"
            );
            for frame in self.hold_targets().encode() {
                bus.send(&frame)?;
            }
            bus.send(&self.mode.encode())?;
            return Ok(WatchdogAction::Held);
        }
        if stage == STAGE_HELD
            && let Some(after) = self.config.quick_stop_after
            && silence >= self.config.hold_after + after
            && self
                .shared
                .stage
                .compare_exchange(
                    STAGE_HELD,
                    STAGE_QUICK_STOPPED,
                    Ordering::AcqRel,
                    Ordering::Acquire,
                )
                .is_ok()
        {
            tracing::error!(
                silence_ms = silence.as_millis() as u64,
                "watchdog: control loop still silent; quick stop"
            );
            bus.send(
                &MotionCtrl1 {
                    action: MotionAction::QuickStop,
                }
                .encode(),
            )?;
            return Ok(WatchdogAction::QuickStopped);
        }
        Ok(WatchdogAction::AlreadyTripped)
    }
}

/// The watchdog polled on its own thread, sending on its own bus handle.
#[derive(Debug)]
pub struct WatchdogThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl WatchdogThread {
    /// Starts polling `watchdog` every `poll_period` (of real time) against `clock`.
    pub fn spawn(
        watchdog: Watchdog,
        mut bus: Box<dyn CanBus>,
        clock: Arc<dyn Clock>,
    ) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let stop_flag = Arc::clone(&stop);
        let period = watchdog.config().poll_period;
        let handle = std::thread::Builder::new()
            .name("piper-watchdog".to_owned())
            .spawn(move || {
                while !stop_flag.load(Ordering::Acquire) {
                    if let Err(e) = watchdog.poll(clock.now(), bus.as_mut()) {
                        tracing::error!(error = %e, "watchdog could not reach the arm");
                    }
                    std::thread::park_timeout(period);
                }
            })?;
        Ok(Self {
            stop,
            handle: Some(handle),
        })
    }

    /// Stops the thread and waits for it.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(handle) = self.handle.take() {
            handle.thread().unpark();
            if handle.join().is_err() {
                tracing::error!("watchdog thread panicked");
            }
        }
    }
}

impl Drop for WatchdogThread {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    // Tests may unwrap: a failure is the assertion.

    use super::*;
    use crate::bus::MemoryBus;
    use crate::codec::{Command, JointPair};
    use abp_robot::clock::ManualClock;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    fn received(dev: &mut MemoryBus) -> Vec<Command> {
        let mut out = Vec::new();
        while let Some(f) = dev.recv(Duration::ZERO).unwrap() {
            out.push(Command::decode(&f).unwrap().unwrap());
        }
        out
    }

    fn targets() -> JointTargets {
        JointTargets {
            mdeg: [1, 2, 3, 4, 5, 6],
        }
    }

    #[test]
    fn holds_then_quick_stops_when_kicks_stop() {
        let (mut host, mut dev) = MemoryBus::pair("mem0", 64);
        let wd = Watchdog::new(
            WatchdogConfig::default(),
            MotionCtrl2::can_joint(50).unwrap(),
        );
        assert_eq!(wd.poll(ms(0), &mut host).unwrap(), WatchdogAction::Disarmed);
        wd.arm(ms(0), &targets());
        for t in (33..=330).step_by(33) {
            wd.kick(ms(t), &targets());
            assert_eq!(
                wd.poll(ms(t + 20), &mut host).unwrap(),
                WatchdogAction::Healthy
            );
        }
        assert!(received(&mut dev).is_empty());
        // Last kick at 330 ms: healthy until 529, held at 530.
        assert_eq!(
            wd.poll(ms(529), &mut host).unwrap(),
            WatchdogAction::Healthy
        );
        assert_eq!(wd.poll(ms(530), &mut host).unwrap(), WatchdogAction::Held);
        assert_eq!(wd.tripped(), Some((TripStage::Held, ms(200))));
        let sent = received(&mut dev);
        assert_eq!(
            sent,
            vec![
                Command::Joints(
                    0,
                    JointPair {
                        first_mdeg: 1,
                        second_mdeg: 2
                    }
                ),
                Command::Joints(
                    1,
                    JointPair {
                        first_mdeg: 3,
                        second_mdeg: 4
                    }
                ),
                Command::Joints(
                    2,
                    JointPair {
                        first_mdeg: 5,
                        second_mdeg: 6
                    }
                ),
                Command::MotionCtrl2(MotionCtrl2::can_joint(50).unwrap()),
            ]
        );
        assert_eq!(
            wd.poll(ms(2529), &mut host).unwrap(),
            WatchdogAction::AlreadyTripped
        );
        assert_eq!(
            wd.poll(ms(2530), &mut host).unwrap(),
            WatchdogAction::QuickStopped
        );
        assert_eq!(
            received(&mut dev),
            vec![Command::MotionCtrl1(MotionCtrl1 {
                action: MotionAction::QuickStop
            })]
        );
        assert_eq!(wd.tripped().unwrap().0, TripStage::QuickStopped);
        assert_eq!(
            wd.poll(ms(9000), &mut host).unwrap(),
            WatchdogAction::AlreadyTripped
        );
        assert!(received(&mut dev).is_empty());
        wd.disarm();
        assert_eq!(
            wd.poll(ms(9001), &mut host).unwrap(),
            WatchdogAction::Disarmed
        );
    }

    #[test]
    fn a_disabled_watchdog_never_arms() {
        let (mut host, _dev) = MemoryBus::pair("mem0", 8);
        let cfg = WatchdogConfig {
            enabled: false,
            ..WatchdogConfig::default()
        };
        let wd = Watchdog::new(cfg, MotionCtrl2::can_joint(50).unwrap());
        wd.arm(ms(0), &targets());
        assert_eq!(
            wd.poll(ms(10_000), &mut host).unwrap(),
            WatchdogAction::Disarmed
        );
    }

    #[test]
    fn the_thread_fires_on_its_own_handle() {
        let (host, mut dev) = MemoryBus::pair("mem0", 64);
        let clock = Arc::new(ManualClock::new(Duration::ZERO));
        let cfg = WatchdogConfig {
            poll_period: ms(1),
            quick_stop_after: None,
            ..WatchdogConfig::default()
        };
        let wd = Watchdog::new(cfg, MotionCtrl2::can_joint(50).unwrap());
        wd.arm(ms(0), &targets());
        let mut thread =
            WatchdogThread::spawn(wd.clone(), host.try_clone().unwrap(), clock.clone()).unwrap();
        // Simulated time jumps past the limit; the thread sees it at its next poll. The wait below is a
        // generous upper bound on thread scheduling, not a timing assertion.
        clock.set(ms(250));
        let first = dev.recv(Duration::from_secs(10)).unwrap();
        thread.shutdown();
        assert_eq!(
            first.map(|f| Command::decode(&f).unwrap().unwrap()),
            Some(Command::Joints(
                0,
                JointPair {
                    first_mdeg: 1,
                    second_mdeg: 2
                }
            ))
        );
        assert_eq!(wd.tripped(), Some((TripStage::Held, ms(250))));
    }
}
