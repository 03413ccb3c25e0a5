//! One mock robot: the real control tick and the real policy link, wired as every session is
//! ([`SessionBuilder::assemble`]), with an arm that reaches every command at once, ticked by a tokio
//! interval instead of a real-time thread.
//!
//! These are not real-time arms: a tick that wakes late (a busy runtime) is simply late, and ticks it
//! overran are skipped. That is what a load test needs (many robots, cheap), and the link, the merge
//! and the starvation accounting are exactly the production code.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::time::MissedTickBehavior;
use tokio_util::sync::CancellationToken;

use abp_client::control::{ExecutionMode, LiveStats, TickTiming};
use abp_client::link::LinkShared;
use abp_client::link::extras::{Extras, ExtrasSchedule};
use abp_client::link::images::ImageTelemetry;
use abp_client::link::transport::ServerPool;
use abp_client::merge::{MergeMode, MergeSettings};
use abp_client::session::Assembled;
use abp_client::spec::ModelSpec;
use abp_client::{SessionBuilder, SessionConfig};
use abp_robot::clock::Clock;
use abp_robot::{Robot, RobotError, RobotProfile};

use crate::frames::FrameLibrary;

/// An arm that is exactly where it was last told to be (no dynamics, no noise): costs nothing per tick.
#[derive(Debug, Clone)]
pub struct MockArm {
    profile: RobotProfile,
    position: Vec<f64>,
}

impl MockArm {
    /// A mock with `profile`, starting at `start` (clamped into the position limits).
    pub fn new(profile: RobotProfile, start: &[f64]) -> Self {
        let position = (0..profile.dof())
            .map(|i| {
                start
                    .get(i)
                    .copied()
                    .unwrap_or(0.0)
                    .clamp(profile.position_min[i], profile.position_max[i])
            })
            .collect();
        Self { profile, position }
    }
}

impl Robot for MockArm {
    fn profile(&self) -> &RobotProfile {
        &self.profile
    }

    fn start(&mut self, _now: Duration) -> Result<(), RobotError> {
        Ok(())
    }

    fn read_state(&mut self, _now: Duration, state: &mut [f64]) -> Result<(), RobotError> {
        if state.len() != self.position.len() {
            return Err(RobotError::Dimension {
                expected: self.position.len(),
                got: state.len(),
            });
        }
        state.copy_from_slice(&self.position);
        Ok(())
    }

    fn command(&mut self, _now: Duration, target: &[f64]) -> Result<(), RobotError> {
        if target.len() != self.position.len() {
            return Err(RobotError::Dimension {
                expected: self.position.len(),
                got: target.len(),
            });
        }
        self.position.copy_from_slice(target);
        Ok(())
    }

    fn stop(&mut self, _now: Duration) -> Result<(), RobotError> {
        Ok(())
    }
}

/// What one mock robot's tick task measures beside the link's counters.
#[derive(Debug, Default)]
pub struct TickStats {
    /// Longest run of consecutive starved ticks.
    pub longest_starved_run_ticks: AtomicU64,
    /// Client time of the last tick that saw a new chunk arrive, µs (0: none yet).
    pub last_inference_us: AtomicU64,
    /// Longest run of consecutive ticks with no usable chunk (the plan ran out, or none came yet)
    /// since the load test last reset it to 0 (at the start of its measured window).
    pub window_longest_unserved_run_ticks: AtomicU64,
}

/// A running mock robot.
pub struct MockRobot {
    /// The tick's counters (ticks, starved ticks, switches).
    pub live: Arc<LiveStats>,
    /// The link's counters and histograms.
    pub link: Arc<LinkShared>,
    /// What the tick task measures.
    pub ticks: Arc<TickStats>,
    /// The images the link sent (counts and bytes per camera) and the observations it held back for
    /// an image too old.
    pub images: Arc<ImageTelemetry>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

/// Everything the robots of one load test share.
#[derive(Clone)]
pub struct RobotSettings {
    /// The served spec (checked to fit [`abp_piper::profile`]).
    pub spec: ModelSpec,
    /// The replicas.
    pub servers: Arc<ServerPool>,
    /// Extras each observation carries.
    pub extras: Extras,
    /// Tick rate, Hz.
    pub rate_hz: f64,
    /// Round-trip budget: a chunk counts as served (`plans_on_time`) only within it.
    pub budget: Duration,
    /// Merge mode.
    pub merge: MergeMode,
    /// Honour the server's advised interval between requests (server-advised pacing).
    pub server_pacing: bool,
    /// Link settings template (the server name, backoff).
    pub backoff_initial: Duration,
    /// Longest reconnect delay.
    pub backoff_max: Duration,
    /// The shared clock.
    pub clock: Arc<dyn Clock>,
    /// The camera frames every robot sends ([`crate::frames`]).
    pub frames: Arc<FrameLibrary>,
}

impl MockRobot {
    /// Starts robot `index` after `delay` (its tick phase), on the current tokio runtime, wired by
    /// [`SessionBuilder::assemble`].
    ///
    /// # Errors
    /// [`abp_client::ClientError`] if the controller or the link cannot be built (a spec that does not
    /// fit, a setting the session refuses).
    pub async fn spawn(
        index: usize,
        delay: Duration,
        settings: &RobotSettings,
        shutdown: &CancellationToken,
    ) -> Result<Self, abp_client::ClientError> {
        let config = SessionConfig {
            server: format!("{} (robot {index})", settings.servers.describe()),
            rate_hz: settings.rate_hz,
            mode: ExecutionMode::Async,
            merge: MergeSettings::defaults_for(settings.merge),
            extras: ExtrasSchedule::new(settings.extras.clone(), vec![]),
            seed: Some(index as u64 * 1_000_003),
            backoff_initial: settings.backoff_initial,
            backoff_max: settings.backoff_max,
            image_encoding: settings.frames.encoding().output(),
            server_pacing: settings.server_pacing,
            ..SessionConfig::default()
        };
        let period_s = 1.0 / settings.rate_hz;
        // The frames are encoded here, before the robot ticks, off the runtime's worker threads; each
        // camera then plays its pool at the tick rate on the client's own capture thread.
        let library = Arc::clone(&settings.frames);
        let frame_period = Duration::from_secs_f64(period_s);
        let cameras = tokio::task::spawn_blocking(move || library.sources_for(index, frame_period))
            .await
            .map_err(|e| abp_client::ClientError::Config(format!("frames: {e}")))?
            .map_err(|e| abp_client::ClientError::Config(e.to_string()))?;
        let arm = MockArm::new(abp_piper::profile(), &[0.0; 7]);
        // The session's own wiring, with the spec fetched once for all the robots, their one clock,
        // no recorder thread per robot, and the tick run here rather than on a control thread.
        let parts = SessionBuilder::new(config)
            .servers(Arc::clone(&settings.servers))
            .spec(settings.spec.clone())
            .clock(Arc::clone(&settings.clock))
            .robot(Box::new(arm))
            .cameras(cameras)
            .record(false)
            .on_time_limit(settings.budget)
            .assemble()
            .await?;
        let Assembled {
            mut controller,
            link,
            plans: plan_probe,
            live,
            link_shared,
            images,
            ..
        } = parts;
        let tick_stats = Arc::new(TickStats::default());
        let clock = Arc::clone(&settings.clock);
        let stop = shutdown.clone();
        let stats = Arc::clone(&tick_stats);
        let tick_live = Arc::clone(&live);
        let tick_link = Arc::clone(&link_shared);
        let link_stop = shutdown.child_token();
        let link_task_stop = link_stop.clone();
        let tick_task = tokio::spawn(async move {
            tokio::select! {
                () = stop.cancelled() => return,
                () = tokio::time::sleep(delay) => {}
            }
            let link_task = tokio::spawn(link.run(None, link_task_stop));
            let period = Duration::from_secs_f64(period_s);
            let mut interval = tokio::time::interval(period);
            interval.set_missed_tick_behavior(MissedTickBehavior::Skip);
            let t0 = clock.now();
            let mut last_k: Option<u64> = None;
            let mut prev_wake: Option<Duration> = None;
            let mut run: u64 = 0;
            let mut unserved_run: u64 = 0;
            let mut seen_inferences = 0;
            loop {
                tokio::select! {
                    () = stop.cancelled() => break,
                    _ = interval.tick() => {}
                }
                let now = clock.now();
                let elapsed = now.saturating_sub(t0).as_secs_f64();
                let k = ((elapsed / period_s).round() as u64).max(last_k.map_or(0, |k| k + 1));
                let starved_before = tick_live.starved_ticks.load(Ordering::Relaxed);
                let timing = TickTiming {
                    wake_late: Duration::ZERO,
                    period: prev_wake.map(|p| now.saturating_sub(p)),
                    prev_compute: None,
                };
                if let Err(e) = controller.tick(k, now, timing) {
                    tracing::error!("mock robot {index}: {e}");
                    break;
                }
                last_k = Some(k);
                prev_wake = Some(now);
                let starved = tick_live.starved_ticks.load(Ordering::Relaxed) > starved_before;
                if starved {
                    run += 1;
                    stats
                        .longest_starved_run_ticks
                        .fetch_max(run, Ordering::Relaxed);
                } else {
                    run = 0;
                }
                if starved || plan_probe.load().is_none() {
                    unserved_run += 1;
                    stats
                        .window_longest_unserved_run_ticks
                        .fetch_max(unserved_run, Ordering::Relaxed);
                } else {
                    unserved_run = 0;
                }
                let inferences = tick_link.counters.inferences.load(Ordering::Relaxed);
                if inferences != seen_inferences {
                    seen_inferences = inferences;
                    stats
                        .last_inference_us
                        .store(now.as_micros() as u64, Ordering::Relaxed);
                }
            }
            link_stop.cancel();
            drop(controller); // closes the observation channel: the link ends too
            let _ = link_task.await;
        });
        Ok(Self {
            live,
            link: link_shared,
            ticks: tick_stats,
            images,
            tasks: vec![tick_task],
        })
    }

    /// Waits for the robot's tasks to end (after the shutdown token is cancelled).
    pub async fn join(&mut self) {
        for task in self.tasks.drain(..) {
            let _ = task.await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mock_arm_is_where_it_was_told_and_starts_inside_its_limits() {
        let mut arm = MockArm::new(abp_piper::profile(), &[0.1, -1.0, 0.5, 0.0, 0.0, 0.0, 0.5]);
        let mut state = [0.0; 7];
        arm.read_state(Duration::ZERO, &mut state).unwrap();
        // j2 has min 0, j3 max 0: clamped.
        assert_eq!(state, [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5]);
        let target = [0.2, 0.3, -0.4, 0.5, 0.6, 0.7, 0.8];
        arm.command(Duration::ZERO, &target).unwrap();
        arm.read_state(Duration::ZERO, &mut state).unwrap();
        assert_eq!(state, target);
        assert!(arm.command(Duration::ZERO, &[0.0; 3]).is_err());
    }
}
