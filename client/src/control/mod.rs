//! The fixed-rate control loop on its own OS thread.
//!
//! - [`controller`]: one tick ([`Controller::tick`]), a plain struct a test can step;
//! - [`record`]: the fixed-size per-tick record handed to the recorder;
//! - this module: the thread that sleeps to absolute deadlines (`t0 + k / rate`, so lateness never
//!   accumulates), optionally under `SCHED_FIFO`, skips deadlines it has overrun by a full period
//!   (counted as missed), and leaves the robot in its safe state when it ends.

pub mod controller;
pub mod record;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};

pub use controller::{Controller, ControllerConfig, ControllerLinks, LiveStats, TickTiming};

use abp_robot::RobotError;
use abp_robot::clock::{Clock, duration_to_ns};

/// Timer slack requested for the control thread (the Linux default is 50 µs).
pub const CONTROL_TIMER_SLACK_NS: u64 = 1_000;

/// Execution mode, selected with `--mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionMode {
    /// Inference runs while the arm moves; each chunk is merged into the running one.
    #[default]
    Async,
    /// The arm waits for each chunk, executes `execute_horizon` steps, then asks again.
    Sync,
}

impl ExecutionMode {
    /// The lowercase name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Async => "async",
            Self::Sync => "sync",
        }
    }
}

/// Settings of the loop thread.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Tick rate, Hz.
    pub rate_hz: f64,
    /// Stop after this long (`None`: until told to stop).
    pub duration: Option<Duration>,
    /// `SCHED_FIFO` priority to ask for (1..=99), `None` to stay at normal priority.
    pub realtime_priority: Option<u8>,
}

/// Whether real-time scheduling was granted.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "status", content = "detail")]
pub enum RealtimeStatus {
    /// Not asked for.
    NotRequested,
    /// Running under `SCHED_FIFO` at this priority.
    Fifo(u8),
    /// Refused by the host; the reason.
    Refused(String),
}

/// How the loop ended.
#[derive(Debug)]
pub struct LoopOutcome {
    /// `Err` if the robot failed (the loop then stopped it).
    pub result: Result<(), RobotError>,
    /// Ticks executed.
    pub ticks: u64,
    /// Real-time scheduling status.
    pub realtime: RealtimeStatus,
}

/// Asks for `SCHED_FIFO` at `priority` for the calling thread and lowers its timer slack; logs the
/// outcome once (this runs before the first tick, never inside one).
pub fn setup_realtime(priority: Option<u8>) -> RealtimeStatus {
    if let Err(e) = nix::sys::prctl::set_timerslack(CONTROL_TIMER_SLACK_NS as _) {
        tracing::debug!("could not lower the control thread's timer slack: {e}");
    }
    let Some(priority) = priority else {
        tracing::info!("control thread at normal priority (real-time scheduling not requested)");
        return RealtimeStatus::NotRequested;
    };
    use thread_priority::unix::{
        RealtimeThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy,
        thread_native_id,
    };
    let value = match thread_priority::ThreadPriorityValue::try_from(priority) {
        Ok(v) => v,
        Err(e) => {
            let reason = format!("priority {priority} is invalid: {e}");
            tracing::warn!("SCHED_FIFO not used: {reason}");
            return RealtimeStatus::Refused(reason);
        }
    };
    match set_thread_priority_and_policy(
        thread_native_id(),
        thread_priority::ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    ) {
        Ok(()) => {
            tracing::info!("control thread running under SCHED_FIFO priority {priority}");
            RealtimeStatus::Fifo(priority)
        }
        Err(e) => {
            let reason = format!("{e:?}");
            tracing::warn!(
                "SCHED_FIFO priority {priority} refused by the host ({reason}); the control loop runs at \
                 normal priority (grant CAP_SYS_NICE or an rtprio limit to enable it)"
            );
            RealtimeStatus::Refused(reason)
        }
    }
}

/// Runs the loop on the calling thread until `stop` is set, the duration is over, or the robot fails;
/// starts the robot first and stops it last.
pub fn run_loop(
    controller: &mut Controller,
    clock: &dyn Clock,
    config: &LoopConfig,
    stop: &AtomicBool,
    live: &LiveStats,
) -> (Result<(), RobotError>, u64) {
    let period_ns = (1e9 / config.rate_hz).round() as u64;
    let rate_hz = config.rate_hz;
    let total_ticks = config
        .duration
        .map(|d| (d.as_secs_f64() * config.rate_hz).round() as u64);
    if let Err(e) = controller.robot_mut().start(clock.now()) {
        return (Err(e), 0);
    }
    let start = clock.now();
    // Deadline k at start + k / rate, rounded to the nanosecond (no accumulated rounding drift).
    let deadline_of =
        |k: u64| start + Duration::from_nanos((k as f64 * 1e9 / rate_hz).round() as u64);
    let mut k: u64 = 0;
    let mut ticks: u64 = 0;
    let mut prev_wake: Option<Duration> = None;
    let mut prev_compute: Option<Duration> = None;
    let mut result = Ok(());
    while !stop.load(Ordering::Acquire) && total_ticks.is_none_or(|n| k < n) {
        let deadline = deadline_of(k);
        clock.sleep_until(deadline);
        let now = clock.now();
        let timing = TickTiming {
            wake_late: now.saturating_sub(deadline),
            period: prev_wake.map(|p| now.saturating_sub(p)),
            prev_compute,
        };
        if let Err(e) = controller.tick(k, now, timing) {
            result = Err(e);
            break;
        }
        ticks += 1;
        let done = clock.now();
        prev_compute = Some(done.saturating_sub(now));
        prev_wake = Some(now);
        // Overran the next deadline by a full period or more: skip to the latest passed deadline.
        let next = k + 1;
        let passed = duration_to_ns(done.saturating_sub(start)) / period_ns.max(1);
        if passed > next {
            live.missed_deadlines
                .fetch_add(passed - next, Ordering::Relaxed);
            k = passed;
        } else {
            k = next;
        }
    }
    if let Err(e) = controller.robot_mut().stop(clock.now()) {
        tracing::error!("robot stop failed: {e}");
        if result.is_ok() {
            result = Err(e);
        }
    }
    (result, ticks)
}

/// Spawns the control thread: real-time setup, then [`run_loop`]; the outcome is sent on `done`.
///
/// # Errors
/// If the OS refuses to create the thread.
pub fn spawn_control_thread(
    mut controller: Controller,
    clock: Arc<dyn Clock>,
    config: LoopConfig,
    stop: Arc<AtomicBool>,
    live: Arc<LiveStats>,
    done: tokio::sync::oneshot::Sender<LoopOutcome>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("abp-control".to_owned())
        .spawn(move || {
            let realtime = setup_realtime(config.realtime_priority);
            let (result, ticks) = run_loop(&mut controller, clock.as_ref(), &config, &stop, &live);
            // The receiver may be gone when the session was dropped; nothing else to tell then.
            let _ = done.send(LoopOutcome {
                result,
                ticks,
                realtime,
            });
        })
}

#[cfg(test)]
mod tests;
