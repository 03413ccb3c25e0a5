//! Tick-level tests on a manual clock with the simulated arm.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use abp_spline::{BSplineBasis, Spline};
use approx::assert_abs_diff_eq;
use arc_swap::ArcSwapOption;
use nalgebra::DMatrix;
use tokio::sync::watch;

use super::*;
use crate::history::CcrAnchor;
use crate::history::{ExecutedHistory, HistorySnapshot};
use crate::observation::Observation;
use crate::trajectory::{Plan, Trajectory};
use abp_robot::clock::ManualClock;
use abp_robot::sim::{SimArm, SimConfig};

const RATE_HZ: f64 = 30.0;
const P: f64 = 8.0;
const DOF: usize = 7;

struct Rig {
    controller: Controller,
    plans: Arc<ArcSwapOption<Plan>>,
    history: Arc<ExecutedHistory>,
    observations: watch::Receiver<Observation>,
    records: rtrb::Consumer<record::TickRecord>,
    live: Arc<LiveStats>,
}

fn rig(mode: ExecutionMode) -> Rig {
    rig_anchored(mode, CcrAnchor::Commanded)
}

/// [`rig`] with the executed-history ring recording `anchor`.
fn rig_anchored(mode: ExecutionMode, anchor: CcrAnchor) -> Rig {
    let sim = SimArm::new(
        abp_piper::profile(),
        SimConfig {
            joint_noise_rad: 0.0,
            gripper_noise: 0.0,
            initial_position: Some(vec![0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3]),
            ..SimConfig::default()
        },
    )
    .unwrap();
    rig_with(Box::new(sim), mode, anchor)
}

/// A controller over `robot` with the test's rate, history and horizon.
fn rig_on(robot: Box<dyn abp_robot::Robot>, mode: ExecutionMode) -> Rig {
    rig_with(robot, mode, CcrAnchor::Commanded)
}

/// [`rig_on`] with the executed-history ring recording `anchor`.
fn rig_with(robot: Box<dyn abp_robot::Robot>, mode: ExecutionMode, anchor: CcrAnchor) -> Rig {
    let plans = Arc::new(ArcSwapOption::empty());
    let history = Arc::new(ExecutedHistory::new(64, DOF));
    let (tx, rx) = watch::channel(Observation::empty(8, DOF));
    let (producer, consumer) = rtrb::RingBuffer::new(1024);
    let live = Arc::new(LiveStats::default());
    let controller = Controller::new(
        robot,
        ControllerConfig {
            period_s: 1.0 / RATE_HZ,
            mode,
            state_history: 8,
            history_steps: P,
            execute_horizon: 4,
            anchor,
        },
        ControllerLinks {
            plans: Arc::clone(&plans),
            history: Arc::clone(&history),
            observations: tx,
            records: Some(producer),
            live: Arc::clone(&live),
        },
    )
    .unwrap();
    Rig {
        controller,
        plans,
        history,
        observations: rx,
        records: consumer,
        live,
    }
}

fn tick_time(k: u64) -> Duration {
    Duration::from_nanos((k as f64 * 1e9 / RATE_HZ).round() as u64)
}

fn timing() -> TickTiming {
    TickTiming {
        wake_late: Duration::ZERO,
        period: None,
        prev_compute: None,
    }
}

/// A plan whose every dimension follows `start + slope * (u - P)` (linear control points are exact).
fn linear_plan(
    id: u64,
    start_tick: u64,
    t_obs: Duration,
    start: &[f64],
    slope: f64,
    seq: u64,
) -> Plan {
    let basis = BSplineBasis::for_chunk(3, 8, 40).unwrap();
    let knots = basis.knots().to_vec();
    let cps = DMatrix::from_fn(8, DOF, |i, d| {
        let greville = (knots[i + 1] + knots[i + 2] + knots[i + 3]) / 3.0;
        start[d] + slope * (greville - P)
    });
    Plan {
        id,
        start_tick,
        request_seq: seq,
        switch_u: P,
        trajectory: Arc::new(Trajectory {
            id,
            spline: Spline::new(basis, cps).unwrap(),
            t_ref: t_obs,
            history_steps: P,
            step_s: 1.0 / RATE_HZ,
        }),
        blend: None,
    }
}

fn drain(records: &mut rtrb::Consumer<record::TickRecord>) -> Vec<record::TickRecord> {
    let mut out = Vec::new();
    while let Ok(r) = records.pop() {
        out.push(r);
    }
    out
}

#[test]
fn holds_the_start_pose_until_a_plan_arrives_and_publishes_repeated_first_states() {
    let mut r = rig(ExecutionMode::Async);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    for k in 0..3 {
        r.controller.tick(k, tick_time(k), timing()).unwrap();
    }
    let recs = drain(&mut r.records);
    assert_eq!(recs.len(), 3);
    for rec in &recs {
        assert!(rec.flags.waiting_first_plan);
        assert_eq!(&rec.commanded[..DOF], &[0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3]);
        assert!(rec.u.is_nan());
    }
    assert_eq!(r.live.startup_hold_ticks.load(Ordering::Relaxed), 3);
    let obs = r.observations.borrow().clone();
    assert_eq!(obs.tick, 2);
    assert_eq!(obs.t_obs, tick_time(2));
    // 8 states of 7, all the (held) start pose: never zeros.
    assert_eq!(obs.state.len(), 8 * DOF);
    for row in obs.state.chunks(DOF) {
        assert_eq!(row, &[0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3]);
    }
    assert_eq!(obs.sync_request, 0);
}

#[test]
fn takes_over_at_the_planned_tick_at_the_real_valued_u() {
    let mut r = rig(ExecutionMode::Async);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    let start = [0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3];
    // Observation captured 1.5 ticks before tick 0's time reference: t_obs = tick 2 - 50 ms.
    let t_obs = tick_time(2) - Duration::from_millis(50);
    r.plans
        .store(Some(Arc::new(linear_plan(42, 3, t_obs, &start, 0.001, 0))));
    for k in 0..6 {
        r.controller.tick(k, tick_time(k), timing()).unwrap();
    }
    let recs = drain(&mut r.records);
    for rec in &recs[..3] {
        assert_eq!(
            rec.trajectory_id, 0,
            "tick {} must not use a plan due at tick 3",
            rec.tick
        );
    }
    assert!(recs[3].flags.switched && !recs[3].flags.late_switch);
    assert_eq!(recs[3].trajectory_id, 42);
    let expected_u = P + (tick_time(3).as_secs_f64() - t_obs.as_secs_f64()) * RATE_HZ;
    assert_abs_diff_eq!(recs[3].u, expected_u, epsilon = 1e-6);
    assert_abs_diff_eq!(recs[3].u, 8.0 + 2.5, epsilon = 1e-6);
    assert_abs_diff_eq!(recs[4].u - recs[3].u, 1.0, epsilon = 1e-6);
    // The plan's action at u, within the velocity limit (a 0.001 rad/step ramp passes unchanged).
    assert_abs_diff_eq!(
        recs[5].planned[0],
        0.1 + 0.001 * (recs[5].u - P),
        epsilon = 1e-9
    );
    assert_eq!(r.live.chunk_switches.load(Ordering::Relaxed), 1);
    // The executed-history ring holds exactly what was commanded.
    let mut snap = HistorySnapshot::default();
    r.history.snapshot(100, &mut snap);
    assert_eq!(snap.len(), 6);
    for (i, rec) in recs.iter().enumerate() {
        assert_eq!(snap.row(i, DOF), &rec.commanded[..DOF]);
        assert_eq!(snap.meta[i].tick, rec.tick);
    }
}

#[test]
fn a_plan_due_in_the_past_is_taken_late_and_counted() {
    let mut r = rig(ExecutionMode::Async);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    r.controller.tick(0, tick_time(0), timing()).unwrap();
    r.controller.tick(1, tick_time(1), timing()).unwrap();
    r.plans.store(Some(Arc::new(linear_plan(
        5,
        1,
        Duration::ZERO,
        &[0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3],
        0.0,
        0,
    ))));
    r.controller.tick(2, tick_time(2), timing()).unwrap();
    let recs = drain(&mut r.records);
    assert!(recs[2].flags.switched && recs[2].flags.late_switch);
    assert_eq!(r.live.late_switches.load(Ordering::Relaxed), 1);
}

#[test]
fn starves_by_holding_the_last_command_exactly() {
    let mut r = rig(ExecutionMode::Async);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    let start = [0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3];
    r.plans.store(Some(Arc::new(linear_plan(
        1,
        0,
        Duration::ZERO,
        &start,
        0.001,
        0,
    ))));
    // The chunk covers u up to 39: 31 steps after t_obs = 0; run 40 ticks.
    for k in 0..40 {
        r.controller.tick(k, tick_time(k), timing()).unwrap();
    }
    let recs = drain(&mut r.records);
    let last_active = recs.iter().rposition(|rec| !rec.flags.starved).unwrap();
    assert_eq!(last_active, 31);
    for rec in &recs[32..] {
        assert!(rec.flags.starved);
        assert_eq!(
            rec.commanded, recs[31].commanded,
            "tick {} must hold",
            rec.tick
        );
    }
    assert_eq!(r.live.starved_ticks.load(Ordering::Relaxed), 8);
}

#[test]
fn sync_waits_executes_the_horizon_then_asks_again() {
    let mut r = rig(ExecutionMode::Sync);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    let start = [0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3];
    r.controller.tick(0, tick_time(0), timing()).unwrap();
    assert_eq!(r.observations.borrow().sync_request, 1);
    // A plan for another request is ignored; the one for request 1 is taken at once, at u = P.
    r.plans.store(Some(Arc::new(linear_plan(
        9,
        0,
        Duration::ZERO,
        &start,
        0.002,
        7,
    ))));
    r.controller.tick(1, tick_time(1), timing()).unwrap();
    r.plans.store(Some(Arc::new(linear_plan(
        10,
        0,
        Duration::ZERO,
        &start,
        0.002,
        1,
    ))));
    for k in 2..9 {
        r.controller.tick(k, tick_time(k), timing()).unwrap();
    }
    let recs = drain(&mut r.records);
    assert!(recs[0].flags.waiting_first_plan && recs[1].flags.waiting_first_plan);
    assert!(recs[2].flags.switched);
    // Four executed steps at u = P, P+1, P+2, P+3, then waiting for request 2.
    for (i, rec) in recs[2..6].iter().enumerate() {
        assert_abs_diff_eq!(rec.u, P + i as f64, epsilon = 1e-6);
        assert!(!rec.flags.sync_wait);
    }
    for rec in &recs[6..] {
        assert!(rec.flags.sync_wait);
        assert_eq!(rec.commanded, recs[5].commanded);
    }
    assert_eq!(r.observations.borrow().sync_request, 2);
    assert_eq!(r.live.sync_wait_ticks.load(Ordering::Relaxed), 3);
}

#[test]
fn loop_runs_exact_ticks_on_absolute_deadlines() {
    let mut r = rig(ExecutionMode::Async);
    let clock = ManualClock::new(Duration::from_millis(7));
    let stop = AtomicBool::new(false);
    let config = LoopConfig {
        rate_hz: RATE_HZ,
        duration: Some(Duration::from_secs(2)),
        realtime_priority: None,
    };
    let (result, ticks) = run_loop(&mut r.controller, &clock, &config, &stop, &r.live);
    result.unwrap();
    assert_eq!(ticks, 60);
    assert_eq!(r.live.missed_deadlines.load(Ordering::Relaxed), 0);
    let recs = drain(&mut r.records);
    assert_eq!(recs.len(), 60);
    for (k, rec) in recs.iter().enumerate() {
        assert_eq!(rec.tick, k as u64);
        assert_abs_diff_eq!(rec.time_s, 0.007 + k as f64 / RATE_HZ, epsilon = 1e-9);
        assert_eq!(rec.wake_late_s, 0.0);
    }
}

/// Counts heap allocations and frees made on this thread (`abp-alloc-count`).
#[global_allocator]
static ALLOCATOR: abp_alloc_count::Counting = abp_alloc_count::Counting;

#[test]
fn anchored_to_measured_the_history_holds_the_joints_read_not_the_commands() {
    let mut r = rig_anchored(ExecutionMode::Async, CcrAnchor::Measured);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    let start = [0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3];
    // A 0.004 rad/step ramp from tick 0: the simulated arm (4 Hz, critically damped) trails it.
    r.plans.store(Some(Arc::new(linear_plan(
        7,
        0,
        tick_time(0),
        &start,
        0.004,
        0,
    ))));
    for k in 0..12 {
        r.controller.tick(k, tick_time(k), timing()).unwrap();
    }
    let recs = drain(&mut r.records);
    let mut snap = HistorySnapshot::default();
    r.history.snapshot(100, &mut snap);
    assert_eq!(snap.len(), 12);
    for (i, rec) in recs.iter().enumerate() {
        assert_eq!(snap.row(i, DOF), &rec.measured[..DOF], "tick {}", rec.tick);
        assert_eq!(snap.meta[i].tick, rec.tick);
    }
    // The arm lags: a critically damped 4 Hz servo trails a ramp of v = 0.12 rad/s by 2 v / w_n
    // = 0.0095 rad once settled (w_n = 8 pi rad/s; by tick 11, w_n t = 9.2, it has), so the ring
    // holds something the commanded anchor would not.
    let last = recs.last().unwrap();
    assert_abs_diff_eq!(last.commanded[0] - start[0], 0.004 * 11.0, epsilon = 1e-9);
    let lag = last.commanded[0] - last.measured[0];
    let settled_lag = 2.0 * 0.004 * RATE_HZ / (8.0 * std::f64::consts::PI);
    assert!(
        lag > 0.9 * settled_lag,
        "lag {lag} (measured {} commanded {})",
        last.measured[0],
        last.commanded[0]
    );
}

#[test]
fn a_tick_neither_allocates_nor_frees_even_when_switching_plans() {
    for anchor in [CcrAnchor::Commanded, CcrAnchor::Measured] {
        ticks_allocate_nothing(anchor);
    }
}

fn ticks_allocate_nothing(anchor: CcrAnchor) {
    let mut r = rig_anchored(ExecutionMode::Async, anchor);
    r.controller.robot_mut().start(Duration::ZERO).unwrap();
    let start = [0.1, 0.5, -0.5, 0.0, 0.2, 0.0, 0.3];
    // Warm-up: the first ArcSwap load on a thread sets up its debt slot.
    r.controller.tick(0, tick_time(0), timing()).unwrap();
    let mut kept = Vec::new();
    for k in 1..40u64 {
        let plan = Arc::new(linear_plan(k, k, tick_time(k), &start, 0.0005, 0));
        // The test keeps every plan alive, as the link does, so a switch only moves reference counts.
        kept.push(Arc::clone(&plan));
        r.plans.store(Some(plan));
        let n = abp_alloc_count::allocations_in(|| {
            r.controller.tick(k, tick_time(k), timing()).unwrap()
        });
        assert_eq!(n, 0, "tick {k} ({anchor}) allocated or freed {n} times");
    }
    assert_eq!(r.live.chunk_switches.load(Ordering::Relaxed), 39);
}

/// A robot whose tick `slow_tick` takes `stall` of (manual) time, to overrun deadlines.
struct SlowRobot {
    inner: SimArm,
    clock: Arc<ManualClock>,
    reads: u64,
    slow_tick: u64,
    stall: Duration,
}

impl abp_robot::Robot for SlowRobot {
    fn profile(&self) -> &abp_robot::RobotProfile {
        self.inner.profile()
    }
    fn start(&mut self, now: Duration) -> Result<(), abp_robot::RobotError> {
        self.inner.start(now)
    }
    fn read_state(
        &mut self,
        now: Duration,
        state: &mut [f64],
    ) -> Result<(), abp_robot::RobotError> {
        if self.reads == self.slow_tick {
            self.clock.advance(self.stall);
        }
        self.reads += 1;
        self.inner.read_state(now, state)
    }
    fn command(&mut self, now: Duration, target: &[f64]) -> Result<(), abp_robot::RobotError> {
        self.inner.command(now, target)
    }
    fn stop(&mut self, now: Duration) -> Result<(), abp_robot::RobotError> {
        self.inner.stop(now)
    }
}

#[test]
fn an_overrun_skips_the_deadlines_it_missed_and_counts_them() {
    let clock = Arc::new(ManualClock::new(Duration::ZERO));
    let robot = SlowRobot {
        inner: SimArm::new(abp_piper::profile(), SimConfig::default()).unwrap(),
        clock: Arc::clone(&clock),
        reads: 0,
        slow_tick: 10,
        // 2.5 periods: deadlines 11 and 12 pass during tick 10's work.
        stall: Duration::from_secs_f64(2.5 / RATE_HZ),
    };
    let mut r = rig_on(Box::new(robot), ExecutionMode::Async);
    let config = LoopConfig {
        rate_hz: RATE_HZ,
        duration: Some(Duration::from_secs(1)),
        realtime_priority: None,
    };
    let stop = AtomicBool::new(false);
    let (result, ticks) = run_loop(&mut r.controller, clock.as_ref(), &config, &stop, &r.live);
    result.unwrap();
    // Tick 10's work ended 2.5 periods after its deadline, past deadline 12: deadline 11 is skipped
    // (missed) and tick 12 runs at once, half a period late; tick 13 is on time again.
    assert_eq!(r.live.missed_deadlines.load(Ordering::Relaxed), 1);
    assert_eq!(ticks, 29);
    let recs = drain(&mut r.records);
    let indices: Vec<u64> = recs.iter().map(|r| r.tick).collect();
    assert_eq!(&indices[9..13], &[9, 10, 12, 13]);
    assert_abs_diff_eq!(recs[11].wake_late_s, 0.5 / RATE_HZ, epsilon = 1e-6);
    assert_eq!(recs[12].wake_late_s, 0.0);
}

mod piper_loop {
    //! The control loop over the real Piper driver on the simulated arm, in simulated time.
    use super::*;
    use abp_piper::codec::{ArmStatusCode, Command as PiperCommand, MotionAction};
    use abp_piper::sim::{SimClock, SimConfig as PiperSimConfig, SimSetup};
    use abp_piper::{PiperConfig, PiperRobot};
    use abp_robot::clock::Clock;

    const START_Q_RAD: [f64; 6] = [0.1, 0.5, -0.5, 0.0, 0.2, 0.0];

    /// [`SimClock`] that switches a collision status on once time reaches `fault_at`.
    struct FaultAt {
        clock: Arc<SimClock>,
        fault_at: Option<Duration>,
    }

    impl Clock for FaultAt {
        fn now(&self) -> Duration {
            self.clock.now()
        }

        fn sleep_until(&self, deadline: Duration) {
            self.clock.sleep_until(deadline);
            if self.fault_at.is_some_and(|t| deadline >= t) {
                self.clock.sim().faults.status_override = Some(ArmStatusCode::Collision);
            }
        }
    }

    /// Runs the loop for 1 s with no plan; returns the outcome, the tick records and the arm's clock.
    fn run(
        fault_at: Option<Duration>,
    ) -> (
        Result<(), abp_robot::RobotError>,
        u64,
        Vec<record::TickRecord>,
        Arc<SimClock>,
    ) {
        let setup = SimSetup::new(PiperSimConfig {
            initial_q_rad: START_Q_RAD,
            ..PiperSimConfig::default()
        });
        let clock = Arc::clone(&setup.clock);
        let mut config = PiperConfig::new("sim-can0");
        // Simulated time: nothing polls the watchdog; the command log is the check instead.
        config.watchdog.run_thread = false;
        // Stop with a quick stop only, so every joint command in the log is a tick's.
        config.rest_pose_rad = None;
        let robot = PiperRobot::with_bus(setup.bus, config, clock.clone()).unwrap();
        let mut r = rig_on(Box::new(robot), ExecutionMode::Async);
        let loop_config = LoopConfig {
            rate_hz: RATE_HZ,
            duration: Some(Duration::from_secs(1)),
            realtime_priority: None,
        };
        let loop_clock = FaultAt {
            clock: Arc::clone(&clock),
            fault_at,
        };
        let stop = AtomicBool::new(false);
        let (result, ticks) =
            run_loop(&mut r.controller, &loop_clock, &loop_config, &stop, &r.live);
        (result, ticks, drain(&mut r.records), clock)
    }

    /// From `start()` on, the loop commands the arm every tick, holding the measured start pose while
    /// no plan has arrived.
    #[test]
    fn commanded_every_tick_holding_the_start_pose_before_the_first_plan() {
        let (result, ticks, recs, clock) = run(None);
        result.unwrap();
        assert_eq!(ticks, 30);
        assert_eq!(recs.len(), 30);
        for rec in &recs {
            assert!(rec.flags.waiting_first_plan, "tick {}", rec.tick);
            for (k, (cmd, q)) in rec.commanded[..6].iter().zip(START_Q_RAD).enumerate() {
                // The measured pose comes back in 0.001° steps.
                assert!(
                    (cmd - q).abs() < 1e-5,
                    "tick {} j{}: {cmd} vs {q}",
                    rec.tick,
                    k + 1
                );
            }
        }
        // The arm reads a frame at its next 1 ms step; the last tick's is still on the bus when the
        // loop quick-stops, so ticks 0..=28 are checked in the arm's log.
        let step = PiperSimConfig::default().step;
        let sim = clock.sim();
        let start_mdeg = START_Q_RAD.map(|q| (q.to_degrees() * 1000.0).round() as i32);
        for rec in &recs[..29] {
            let t = Duration::from_secs_f64(rec.time_s);
            let pair = sim
                .commands()
                .find_map(|(at, c)| match c {
                    PiperCommand::Joints(0, pair) if *at >= t && *at <= t + 2 * step => Some(*pair),
                    _ => None,
                })
                .unwrap_or_else(|| panic!("tick {} sent no joint command", rec.tick));
            assert_eq!(
                (pair.first_mdeg, pair.second_mdeg),
                (start_mdeg[0], start_mdeg[1]),
                "tick {}",
                rec.tick
            );
        }
        for (q, q0) in sim.joints_rad().iter().zip(START_Q_RAD) {
            assert!((q - q0).abs() < 1e-5, "the arm moved: {q} vs {q0}");
        }
    }

    /// A fault reported by the arm mid-run ends the loop with that fault, and the arm is quick-stopped.
    #[test]
    fn a_fault_ends_the_run_with_a_quick_stop() {
        let fault_at = Duration::from_millis(500);
        let (result, ticks, recs, clock) = run(Some(fault_at));
        let err = result.unwrap_err();
        assert!(
            matches!(err, abp_robot::RobotError::Fault { .. }),
            "{err:?}"
        );
        assert!(
            err.to_string().to_lowercase().contains("collision"),
            "{err}"
        );
        // The fault switches on after the first tick at or past `fault_at` has slept; that tick still
        // runs, the next one reads the status and ends the loop.
        assert_eq!(recs.len() as u64, ticks);
        let last_s = recs.last().unwrap().time_s;
        let period_s = 1.0 / RATE_HZ;
        assert!(
            last_s >= fault_at.as_secs_f64() && last_s < fault_at.as_secs_f64() + period_s,
            "last tick at {last_s} s"
        );
        // Let the arm read what the stop sent.
        clock.advance(Duration::from_millis(5));
        let sim = clock.sim();
        assert!(
            sim.commands().any(|(at, c)| *at >= fault_at
                && matches!(c, PiperCommand::MotionCtrl1(m) if m.action == MotionAction::QuickStop)),
            "no quick stop after the fault"
        );
    }
}
