//! Placement of responses on the client clock: switch tick, u_sw, stale drops, the CCR window.

use std::sync::atomic::AtomicU64;

use super::*;
use crate::merge::MergeMode;
use crate::merge::fusion::FusionBlend;
use crate::spec::oracle_wire_spec;
use crate::trajectory::chunk_u;
use abp_robot::clock::ManualClock;
use approx::assert_abs_diff_eq;

const PERIOD_S: f64 = 1.0 / 30.0;

type Rig = (Link, Arc<ArcSwapOption<Plan>>, Arc<ExecutedHistory>);

fn link(mode: MergeMode, exec: ExecutionMode) -> Rig {
    let (link, plans, history, _obs_tx) = link_with_observations(mode, exec);
    (link, plans, history)
}

fn link_with_observations(
    mode: MergeMode,
    exec: ExecutionMode,
) -> (
    Link,
    Arc<ArcSwapOption<Plan>>,
    Arc<ExecutedHistory>,
    watch::Sender<Observation>,
) {
    link_with_spec(mode, exec, oracle_wire_spec())
}

/// The oracle's spec with chunks that start at their observation (P = 0, H = 40: the same knots),
/// as an imported LeRobot package's do; CCR re-solves 2 points, as the importer writes.
fn p0_wire_spec() -> v1::PolicySpec {
    let mut wire = oracle_wire_spec();
    let spline = wire.spline.as_mut().unwrap();
    spline.history_steps = 0;
    spline.horizon_steps = 40;
    wire.ccr.as_mut().unwrap().n_free = 2;
    wire
}

fn link_with_spec(
    mode: MergeMode,
    exec: ExecutionMode,
    wire: v1::PolicySpec,
) -> (
    Link,
    Arc<ArcSwapOption<Plan>>,
    Arc<ExecutedHistory>,
    watch::Sender<Observation>,
) {
    let spec = ModelSpec::from_wire(wire).unwrap();
    let plans = Arc::new(ArcSwapOption::empty());
    let history = Arc::new(ExecutedHistory::new(256, 7));
    let (obs_tx, obs_rx) = watch::channel(Observation::empty(8, 7));
    let (_ov_tx, ov_rx) = watch::channel(Extras::new());
    let ctx = LinkContext {
        plans: Arc::clone(&plans),
        history: Arc::clone(&history),
        observations: obs_rx,
        extras: ExtrasSchedule::default(),
        extras_overrides: ov_rx,
        images: super::images::ImageFeed::none(),
        clock: Arc::new(ManualClock::new(Duration::ZERO)),
        shared: Arc::new(LinkShared::new()),
        servers: Arc::new(transport::ServerPool::plaintext("http://127.0.0.1:1").unwrap()),
    };
    let config = LinkConfig {
        server: "http://127.0.0.1:1".into(),
        mode: exec,
        merge: MergeSettings::defaults_for(mode),
        period_s: PERIOD_S,
        seed: None,
        noise: noise::RequestNoise::Fresh,
        steps: None,
        backoff_initial: BACKOFF_INITIAL,
        backoff_max: BACKOFF_MAX,
        action_range_margin: DEFAULT_ACTION_RANGE_MARGIN,
        server_pacing: true,
    };
    (
        Link::new(config, spec, ctx).unwrap(),
        plans,
        history,
        obs_tx,
    )
}

fn tick_time(k: u64) -> Duration {
    Duration::from_secs_f64(k as f64 * PERIOD_S)
}

fn run_ticks(history: &ExecutedHistory, ticks: std::ops::Range<u64>, value: f64) {
    for k in ticks {
        history.begin_tick(k);
        history.push(k, tick_time(k), &[value; 7]);
    }
}

fn oracle_chunk(s: f64, g: f64) -> DMatrix<f64> {
    DMatrix::from_fn(8, 7, |i, _| s + (g - s) * i as f64 / 7.0)
}

fn sent(id: u64, t_obs: Duration) -> InFlight {
    InFlight {
        id,
        t_obs,
        t_sent: t_obs,
        sync_request: 0,
    }
}

#[test]
fn places_the_chunk_at_the_next_tick_with_the_exact_u_sw() {
    let (mut link, plans, history) = link(MergeMode::Raw, ExecutionMode::Async);
    run_ticks(&history, 0..20, 0.2);
    // Observation at tick 14; the response lands after tick 19 ran.
    let t_obs = tick_time(14) + Duration::from_micros(130);
    link.place(oracle_chunk(0.2, 0.6), sent(3, t_obs));
    let plan = plans.load_full().unwrap();
    assert_eq!(plan.start_tick, 20);
    assert_eq!(plan.id, 3);
    let expected = 8.0 + (tick_time(20).as_secs_f64() - t_obs.as_secs_f64()) * 30.0;
    assert_abs_diff_eq!(plan.switch_u, expected, epsilon = 1e-6);
    assert_eq!(
        link.ctx.shared.counters.inferences.load(Ordering::Relaxed),
        1
    );
}

#[test]
fn drops_and_counts_a_stale_response() {
    let (mut link, plans, history) = link(MergeMode::Ccr, ExecutionMode::Async);
    run_ticks(&history, 0..60, 0.0);
    // u_sw = 8 + (60 - 28) = 40 > 39: stale. One tick more recent is still usable (u_sw = 39).
    link.place(oracle_chunk(0.0, 1.0), sent(1, tick_time(28)));
    assert!(plans.load().is_none());
    assert_eq!(
        link.ctx
            .shared
            .counters
            .stale_responses
            .load(Ordering::Relaxed),
        1
    );
    link.place(oracle_chunk(0.0, 1.0), sent(2, tick_time(29)));
    assert_eq!(plans.load_full().unwrap().id, 2);
}

#[test]
fn ccr_window_takes_ticks_in_0_to_u_sw_and_pads_before_the_first_tick() {
    let (mut link, _plans, history) = link(MergeMode::Ccr, ExecutionMode::Async);
    run_ticks(&history, 0..5, 0.3);
    let t_obs = tick_time(1);
    history.snapshot(256, &mut link.snapshot);
    let u_sw = chunk_u(8.0, t_obs, 1.0 / 30.0, tick_time(5));
    let window = link.executed_window(t_obs, u_sw, Duration::from_secs_f64(PERIOD_S));
    // Ticks 0..4 are at u = 7..11; u_sw = 12. Padding adds u = 0..6 (the arm held before tick 0).
    let expected: Vec<f64> = (0..12).map(f64::from).collect();
    assert_eq!(window.u.len(), expected.len(), "{:?}", window.u);
    for (u, e) in window.u.iter().zip(&expected) {
        assert_abs_diff_eq!(*u, *e, epsilon = 1e-6);
    }
    assert!(window.values.iter().all(|&v| v == 0.3));
}

#[test]
fn ccr_plan_continues_from_the_executed_history() {
    let (mut link, plans, history) = link(MergeMode::Ccr, ExecutionMode::Async);
    run_ticks(&history, 0..30, 0.25);
    let t_obs = tick_time(26);
    link.place(oracle_chunk(0.25, 1.0), sent(1, t_obs));
    let plan = plans.load_full().unwrap();
    let mut out = [0.0; 7];
    let mut scratch = [0.0; 7 * 8];
    plan.sample_into(tick_time(30), &mut out, &mut scratch)
        .unwrap();
    // Raw starts about 0.27 above the held 0.25; CCR starts far closer to it (the penalty on the last
    // free point keeps it from meeting a long hold exactly).
    let raw_offset = 0.27;
    assert!(
        (out[0] - 0.25).abs() < 0.25 * raw_offset,
        "ccr start {}",
        out[0]
    );
    // The gripper (dim 6) is not refitted: it follows the prediction.
    let raw = abp_spline::Spline::new(link.spec.basis().unwrap(), oracle_chunk(0.25, 1.0)).unwrap();
    let mut raw_out = [0.0; 7];
    raw.eval_into(plan.trajectory.u_at(tick_time(30)), &mut raw_out)
        .unwrap();
    assert_abs_diff_eq!(out[6], raw_out[6], epsilon = 1e-12);
}

#[test]
fn retires_plans_only_once_nobody_else_holds_them() {
    let (mut link, plans, history) = link(MergeMode::Raw, ExecutionMode::Async);
    run_ticks(&history, 0..10, 0.0);
    link.place(oracle_chunk(0.0, 1.0), sent(1, tick_time(9)));
    // The tick holds plan 1 (as the controller's `current` would).
    let held_by_tick = plans.load_full().unwrap();
    link.place(oracle_chunk(0.0, 1.0), sent(2, tick_time(9)));
    assert_eq!(link.retired.len(), 1, "plan 1 is still held by the tick");
    drop(held_by_tick);
    link.place(oracle_chunk(0.0, 1.0), sent(3, tick_time(9)));
    // Plan 1 freed (only the link held it), plan 2 (never adopted) freed too.
    assert!(link.retired.is_empty());
}

#[test]
fn sync_places_the_chunk_start_at_the_switch_tick() {
    let (mut link, plans, history) = link(MergeMode::Raw, ExecutionMode::Sync);
    run_ticks(&history, 0..12, 0.0);
    link.place(
        oracle_chunk(0.0, 1.0),
        InFlight {
            id: 4,
            t_obs: tick_time(2),
            t_sent: tick_time(2),
            sync_request: 2,
        },
    );
    let plan = plans.load_full().unwrap();
    assert_eq!(plan.request_seq, 2);
    assert_abs_diff_eq!(plan.switch_u, 8.0, epsilon = 1e-9);
    assert_eq!(
        plan.trajectory.t_ref,
        tick_time(11) + Duration::from_secs_f64(PERIOD_S)
    );
}

#[test]
fn sync_ccr_with_p0_starts_the_chunk_where_the_arm_waited() {
    let (mut link, plans, history, _obs) =
        link_with_spec(MergeMode::Ccr, ExecutionMode::Sync, p0_wire_spec());
    run_ticks(&history, 0..12, 0.25);
    // The policy's chunk starts 0.35 away from where the arm holds.
    link.place(
        oracle_chunk(0.6, 1.0),
        InFlight {
            id: 5,
            t_obs: tick_time(11),
            t_sent: tick_time(11),
            sync_request: 3,
        },
    );
    let plan = plans.load_full().unwrap();
    assert_abs_diff_eq!(plan.switch_u, 0.0, epsilon = 1e-12);
    let counters = &link.ctx.shared.counters;
    assert_eq!(counters.ccr_fallbacks.load(Ordering::Relaxed), 0);
    let mut out = [0.0; 7];
    let mut scratch = [0.0; 7 * 8];
    plan.sample_into(tick_time(12), &mut out, &mut scratch)
        .unwrap();
    // One sample, two free points, the second held by its penalty: the refit meets the sample exactly.
    for &v in &out[..6] {
        assert_abs_diff_eq!(v, 0.25, epsilon = 1e-9);
    }
    // The gripper is not refitted: it starts where the policy put it.
    let raw = abp_spline::Spline::new(link.spec.basis().unwrap(), oracle_chunk(0.6, 1.0)).unwrap();
    let mut raw_out = [0.0; 7];
    raw.eval_into(0.0, &mut raw_out).unwrap();
    assert_abs_diff_eq!(out[6], raw_out[6], epsilon = 1e-12);
    assert!(
        (raw_out[0] - 0.25).abs() > 0.3,
        "the raw chunk starts at {}",
        raw_out[0]
    );
}

#[tokio::test]
async fn sync_asks_again_for_a_chunk_that_produced_no_plan() {
    let (mut link, _plans, _history, obs_tx) =
        link_with_observations(MergeMode::Raw, ExecutionMode::Sync);
    let shutdown = CancellationToken::new();
    obs_tx.send_modify(|o| {
        o.tick = 4;
        o.sync_request = 1;
    });
    let first = link.next_observation(&shutdown).await.unwrap();
    assert_eq!(first.sync_request, 1);
    // The same request is not sent twice while it is in flight...
    obs_tx.send_modify(|o| o.tick = 5);
    let again =
        tokio::time::timeout(Duration::from_millis(50), link.next_observation(&shutdown)).await;
    assert!(again.is_err(), "request 1 sent twice");
    // ...but after it produced no plan (refused, dropped), the newest observation for it goes out again.
    link.forget_sync_request(sent(first.tick, first.t_obs).with_sync(1));
    let resent = link.next_observation(&shutdown).await.unwrap();
    assert_eq!((resent.sync_request, resent.tick), (1, 5));
}

#[tokio::test]
async fn async_sends_each_tick_at_most_once() {
    let (mut link, _plans, _history, obs_tx) =
        link_with_observations(MergeMode::Ccr, ExecutionMode::Async);
    let shutdown = CancellationToken::new();
    obs_tx.send_modify(|o| o.tick = 10);
    assert_eq!(link.next_observation(&shutdown).await.unwrap().tick, 10);
    let again =
        tokio::time::timeout(Duration::from_millis(50), link.next_observation(&shutdown)).await;
    assert!(again.is_err(), "tick 10 sent twice");
    obs_tx.send_modify(|o| o.tick = 12);
    assert_eq!(link.next_observation(&shutdown).await.unwrap().tick, 12);
    // The control loop gone: the link stops waiting.
    drop(obs_tx);
    assert!(link.next_observation(&shutdown).await.is_none());
}

impl InFlight {
    fn with_sync(mut self, seq: u64) -> Self {
        self.sync_request = seq;
        self
    }
}

fn fusion_of(plan: &Plan) -> &FusionBlend {
    plan.blend_as::<FusionBlend>().expect("a fusion blend")
}

#[test]
fn fusion_fades_from_the_plan_the_tick_runs_not_from_a_superseded_one() {
    let (mut link, plans, history) = link(MergeMode::Fusion, ExecutionMode::Async);
    run_ticks(&history, 0..10, 0.0);
    link.place(oracle_chunk(0.0, 1.0), sent(1, tick_time(9)));
    let a = plans.load_full().unwrap();
    assert_eq!(a.start_tick, 10);
    run_ticks(&history, 10..12, 0.0); // plan A is due and runs from tick 10
    link.place(oracle_chunk(0.0, 2.0), sent(2, tick_time(11)));
    let b = plans.load_full().unwrap();
    assert_eq!(b.start_tick, 12);
    let previous = &fusion_of(&b).previous;
    assert!(Arc::ptr_eq(previous, &a), "B fades from A, which runs");
    // C arrives before tick 12: B never ran, so C fades from A as well.
    link.place(oracle_chunk(0.0, 3.0), sent(3, tick_time(11)));
    let c = plans.load_full().unwrap();
    let previous = &fusion_of(&c).previous;
    assert!(
        Arc::ptr_eq(previous, &a),
        "C fades from A, not from the superseded B"
    );
}

#[test]
fn counts_a_chunk_on_time_only_within_the_limit() {
    let (mut link, _plans, history) = link(MergeMode::Raw, ExecutionMode::Async);
    let now = tick_time(20);
    link.ctx.clock = Arc::new(ManualClock::new(now));
    link.ctx.shared = Arc::new(LinkShared::with_on_time_limit(Duration::from_millis(100)));
    assert_eq!(
        link.ctx.shared.on_time_limit(),
        Some(Duration::from_millis(100))
    );
    assert_eq!(LinkShared::new().on_time_limit(), None);
    run_ticks(&history, 0..20, 0.0);
    let response = |id| {
        v1::PredictResponse::from(abp_proto::domain::Chunk {
            request_id: id,
            control_points: abp_proto::domain::ControlPoints {
                num_points: 8,
                action_dim: 7,
                data: vec![0.0; 56],
            },
            model_version: "t".into(),
            timings: Default::default(),
        })
    };
    let sent_at = |id, ago: Duration| InFlight {
        id,
        t_obs: now - ago,
        t_sent: now - ago,
        sync_request: 0,
    };
    // A round trip of exactly the limit is on time; 1 µs more is taken over but late.
    let on_time = link.handle_response(response(1), sent_at(1, Duration::from_millis(100)));
    assert!(matches!(on_time, Ok(Served::Plan)));
    let late = link.handle_response(response(2), sent_at(2, Duration::from_micros(100_001)));
    assert!(matches!(late, Ok(Served::Plan)));
    let c = &link.ctx.shared.counters;
    assert_eq!(c.inferences.load(Ordering::Relaxed), 2);
    assert_eq!(c.plans_on_time.load(Ordering::Relaxed), 1);
}

#[test]
fn every_request_is_answered_abandoned_or_in_flight() {
    let (mut link, _plans, history) = link(MergeMode::Ccr, ExecutionMode::Async);
    run_ticks(&history, 0..20, 0.0);
    let counters = &Arc::clone(&link.ctx.shared).counters;
    let in_flight = |c: &LinkCounters| c.in_flight_since_us.load(Ordering::Relaxed);
    let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
    // Sent at 0.5 s, answered with an in-band refusal: a response, nothing in flight.
    counters.sent(Duration::from_millis(500));
    assert_eq!(in_flight(counters), 500_001);
    let refusal = v1::PredictResponse {
        request_id: 1,
        result: Some(v1::predict_response::Result::Error(v1::PredictError {
            code: tonic::Code::ResourceExhausted as i32,
            message: "queue full".into(),
        })),
        ..Default::default()
    };
    assert!(matches!(
        link.handle_response(refusal, sent(1, Duration::from_millis(500))),
        Ok(Served::Refused)
    ));
    assert_eq!((load(&counters.responses), in_flight(counters)), (1, 0));
    // Nothing in flight: ending the session abandons nothing.
    counters.abandon();
    assert_eq!(load(&counters.abandoned_requests), 0);
    // Sent, then the session ends first: abandoned once, not twice.
    counters.sent(Duration::ZERO);
    assert_eq!(
        in_flight(counters),
        1,
        "a request sent at time 0 is still in flight"
    );
    counters.abandon();
    counters.abandon();
    assert_eq!(
        (load(&counters.abandoned_requests), in_flight(counters)),
        (1, 0)
    );
}
