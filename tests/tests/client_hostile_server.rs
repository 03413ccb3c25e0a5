//! The real `abp-client` binary against a hostile fake server on loopback (issue 10, items 4-6).
//!
//! Whatever the server sends, every recorded command stays inside the Piper's position, velocity
//! and acceleration limits (checked sample by sample from the CSV), and a run that did nothing
//! useful exits non-zero with a clear `error`:
//! - control points far outside the spec's action range are refused and counted;
//! - control points at the joint limits, reversing every few chunks, are driven without breaking
//!   any limit (the limiter brakes for the far limit in time);
//! - a stream that dies while the arm moves fast: the arm brakes at the acceleration limit, then holds;
//! - a server that sends its headers only with its first reply does not stall the client;
//! - a silent server fails the run loudly;
//! - a spec beyond the client's bounds is refused with one line, before anything is sized from it.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod client_common;

use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use abp_client::report::RunReport;
use abp_proto::domain::{CcrDefaults, ObservationSpec, PolicySpec, SplineSpec, TensorSpec};
use abp_proto::v1;
use abp_tests::fake_policy::{AnswerFn, FakeBehaviour, FakePolicyServer};
use client_common::*;

/// D, N, P, H, state history of the fake model (the oracle's shapes).
const D: usize = 7;
const N: usize = 8;
const P: usize = 8;
const H: usize = 32;
const STATE_HISTORY: usize = 8;

/// A spec of the oracle's shapes with the given action range.
fn spec(action_min: Vec<f32>, action_max: Vec<f32>) -> v1::PolicySpec {
    v1::PolicySpec::from(&PolicySpec {
        model_name: "hostile".into(),
        model_version: "6.6.6".into(),
        action_names: abp_piper::profile().joint_names,
        spline: SplineSpec {
            degree: 3,
            num_control_points: N,
            history_steps: P,
            horizon_steps: H,
            knots: SplineSpec::clamped_uniform_knots(3, N, P + H),
        },
        control_rate_hz: RATE_HZ,
        observation: ObservationSpec {
            state_dim: D,
            state_history: STATE_HISTORY,
            cameras: vec![],
            extras: vec![TensorSpec {
                name: "goal".into(),
                shape: vec![D],
            }],
        },
        refit_dims: (0..6).collect(),
        default_steps: 10,
        ccr: CcrDefaults {
            n_free: 4,
            last_point_weight: 0.05,
        },
        action_min,
        action_max,
        max_request_bytes: 1 << 20,
    })
}

/// The Piper's joint limits as the action range.
fn piper_range_spec() -> v1::PolicySpec {
    let p = abp_piper::profile();
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect();
    spec(f(&p.position_min), f(&p.position_max))
}

/// The newest state row of a request.
fn newest_state(req: &v1::PredictRequest) -> Vec<f32> {
    req.state[(STATE_HISTORY - 1) * D..].to_vec()
}

fn behaviour(spec: v1::PolicySpec, answer: AnswerFn) -> FakeBehaviour {
    FakeBehaviour {
        spec,
        answer,
        headers_with_first_reply: false,
        die_after_responses: None,
        advise: None,
    }
}

/// What a client run left behind.
struct Run {
    status: ExitStatus,
    stderr: String,
    report: RunReport,
    rows: Vec<Row>,
}

/// Runs `abp-client run --robot sim` against `url` for `duration_s` with `extra` flags.
async fn run_client(url: &str, duration_s: f64, extra: &[&str]) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let (csv, report_path, stderr_path) = (
        dir.path().join("run.csv"),
        dir.path().join("run.json"),
        dir.path().join("stderr.txt"),
    );
    let child = Command::new(client_binary())
        .args(["run", "--server", url, "--robot", "sim", "--sim-seed", "5"])
        .args(["--duration", &duration_s.to_string()])
        .args(["--goal", &goal_arg(&GOAL_A)])
        .args(["--realtime-priority", "0", "--status-interval", "0"])
        .args(extra)
        .arg("--record")
        .arg(&csv)
        .arg("--report")
        .arg(&report_path)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&stderr_path).unwrap())
        .spawn()
        .unwrap();
    let mut child = KillOnDrop(Some(child));
    let status = child.wait_exit(Instant::now()).await;
    let stderr = std::fs::read_to_string(&stderr_path).unwrap();
    let report: RunReport = serde_json::from_slice(
        &std::fs::read(&report_path)
            .unwrap_or_else(|e| panic!("no report ({e}); stderr:\n{stderr}")),
    )
    .unwrap();
    let rows = read_csv(&csv);
    print_report("hostile", &report);
    // stderr is a file here: one logging set-up, no colour codes outside a terminal.
    assert!(
        !stderr.contains('\u{1b}'),
        "colour codes in the log file:\n{stderr}"
    );
    Run {
        status,
        stderr,
        report,
        rows,
    }
}

/// The report's limit counters are zero and the CSV keeps every limit, tick by tick.
fn assert_within_limits(run: &Run) {
    let r = &run.report;
    assert_eq!(
        (
            r.position_limit_violations,
            r.velocity_limit_violations,
            r.acceleration_limit_violations
        ),
        (0, 0, 0)
    );
    assert_eq!(run.rows.len() as u64, r.ticks, "every tick recorded");
    check_rows_within_limits(&run.rows);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_range_control_points_are_refused_and_the_run_fails_loudly() {
    // The range is ±2; the answers are 1e6, 3.4e38 and a mere 2.9, in turn.
    let answer: AnswerFn = Arc::new(|_, n| {
        let v = [1e6, 3.4e38, 2.9][(n % 3) as usize];
        Some(vec![v; N * D])
    });
    let fake = FakePolicyServer::start(behaviour(spec(vec![-2.0; D], vec![2.0; D]), answer))
        .await
        .unwrap();
    let run = run_client(&fake.url(), 3.0, &[]).await;
    assert!(!run.status.success(), "a run without one plan exited 0");
    let r = &run.report;
    assert!(
        r.refused_out_of_range >= 3,
        "refused {}",
        r.refused_out_of_range
    );
    assert_eq!(r.refused_out_of_range, r.invalid_responses);
    assert_eq!((r.chunk_switches, r.inferences), (0, 0));
    let error = r.error.as_deref().unwrap();
    assert!(
        error.starts_with("no plan was ever executed")
            && error.contains(&format!(
                "({} out of the action range)",
                r.refused_out_of_range
            )),
        "{error}"
    );
    assert!(
        run.stderr.contains(
            "is outside the model's action range widened by 0.2 ranges, [-2.800000, 2.800000]"
        ),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr
            .contains("the run ended early: no plan was ever executed")
    );
    // The arm never moved from where it started.
    assert!(run.rows.iter().all(|row| row.cmd == run.rows[0].cmd));
    assert_within_limits(&run);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_points_at_the_joint_limits_keep_every_limit() {
    // Every chunk sits exactly at one end of every joint's range, flipping every 8 answers: the
    // limiter is asked for full speed from limit to limit, and must brake for the far one in time.
    let p = abp_piper::profile();
    let (lo, hi): (Vec<f32>, Vec<f32>) = (
        p.position_min.iter().map(|&x| x as f32).collect(),
        p.position_max.iter().map(|&x| x as f32).collect(),
    );
    let answer: AnswerFn = Arc::new(move |_, n| {
        let end = if (n / 8) % 2 == 0 { &hi } else { &lo };
        Some((0..N).flat_map(|_| end.iter().copied()).collect())
    });
    let fake = FakePolicyServer::start(behaviour(piper_range_spec(), answer))
        .await
        .unwrap();
    let run = run_client(&fake.url(), 4.0, &[]).await;
    assert!(run.status.success(), "stderr:\n{}", run.stderr);
    let r = &run.report;
    assert_eq!((r.invalid_responses, r.refused_out_of_range), (0, 0));
    assert!(r.chunk_switches >= 10 && r.limited_ticks > 30, "{r:?}");
    assert_within_limits(&run);
    // The arm really went for the limits: j1 covered most of its range.
    let j1: Vec<f64> = run.rows.iter().map(|row| row.cmd[0]).collect();
    let span =
        j1.iter().copied().fold(f64::MIN, f64::max) - j1.iter().copied().fold(f64::MAX, f64::min);
    assert!(span > 1.5, "j1 moved only {span} rad");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_that_dies_mid_motion_brakes_within_the_limits_then_holds() {
    // Each chunk ramps j1 away from the observed state at 1.5 rad/s; after 8 answers the server dies.
    const RAMP_RAD_S: f32 = 1.5;
    let p = abp_piper::profile();
    let (lo, hi) = (p.position_min[0] as f32, p.position_max[0] as f32);
    let answer: AnswerFn = Arc::new(move |req, _| {
        let s = newest_state(req);
        let last = (N - 1) as f32;
        let span_steps = (P + H - 1) as f32;
        Some(
            (0..N)
                .flat_map(|i| {
                    let u = i as f32 / last * span_steps;
                    let mut row = s.clone();
                    row[0] = (s[0] + RAMP_RAD_S * (u - P as f32) / RATE_HZ as f32).clamp(lo, hi);
                    row
                })
                .collect::<Vec<f32>>(),
        )
    });
    let mut b = behaviour(piper_range_spec(), answer);
    b.die_after_responses = Some(8);
    let fake = FakePolicyServer::start(b).await.unwrap();
    let run = run_client(&fake.url(), 4.0, &[]).await;
    assert!(
        fake.stats().streams.load(Ordering::Relaxed) >= 2,
        "the client never reconnected"
    );
    // Most of the run held without a plan: the run fails, saying so.
    assert!(!run.status.success());
    let error = run.report.error.as_deref().unwrap();
    assert!(
        error.starts_with("the link left the arm without a plan"),
        "{error}"
    );
    assert!(error.contains("last link failure: stream to"), "{error}");
    assert_within_limits(&run);

    let rows = &run.rows;
    let first_starved = rows
        .iter()
        .position(|r| r.starved)
        .expect("the arm never starved");
    let step = |i: usize| rows[i].cmd[0] - rows[i - 1].cmd[0];
    let speed_rad_s = step(first_starved - 1).abs() * RATE_HZ;
    println!("j1 at {speed_rad_s:.2} rad/s when the plan ran out");
    assert!(
        speed_rad_s > 1.0,
        "the arm was not moving fast: {speed_rad_s} rad/s"
    );
    // It brakes at no more than a_max (checked above) and is at rest after v / a_max + 1 ticks.
    let brake_ticks = (speed_rad_s / p.max_acceleration[0] * RATE_HZ).ceil() as usize + 1;
    let rest = first_starved + brake_ticks;
    assert!(step(first_starved).abs() > 0.0, "stopped dead in one tick");
    for r in &rows[rest..] {
        assert_eq!(r.cmd, rows[rest].cmd, "tick {} moved while holding", r.tick);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn headers_sent_only_with_the_first_reply_do_not_stall_the_client() {
    // The oracle's closed form, from a server that behaves like grpc-python.
    let answer: AnswerFn = Arc::new(|req, _| {
        let s = newest_state(req);
        let g = &req.extras.first()?.data;
        Some(
            (0..N)
                .flat_map(|i| {
                    let f = i as f32 / (N - 1) as f32;
                    s.iter()
                        .zip(g)
                        .map(move |(s, g)| s + (g - s) * f)
                        .collect::<Vec<_>>()
                })
                .collect(),
        )
    });
    let mut b = behaviour(spec(vec![-2.0; D], vec![2.0; D]), answer);
    b.headers_with_first_reply = true;
    let fake = FakePolicyServer::start(b).await.unwrap();
    let run = run_client(&fake.url(), 3.0, &[]).await;
    assert!(run.status.success(), "stderr:\n{}", run.stderr);
    let r = &run.report;
    assert_eq!(r.error, None);
    assert!(r.inferences >= 20 && r.chunk_switches >= 20, "{r:?}");
    assert_eq!((r.stream_breaks, r.reconnects), (0, 0));
    assert_within_limits(&run);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_server_fails_the_run_and_says_why() {
    let fake = FakePolicyServer::start(behaviour(
        spec(vec![-2.0; D], vec![2.0; D]),
        Arc::new(|_, _| None),
    ))
    .await
    .unwrap();
    let run = run_client(&fake.url(), 3.0, &[]).await;
    assert!(!run.status.success());
    assert!(
        fake.stats().requests.load(Ordering::Relaxed) >= 1,
        "nothing was sent"
    );
    let error = run.report.error.as_deref().unwrap();
    assert!(
        error.starts_with("no plan was ever executed") && error.contains("no response within"),
        "{error}"
    );
    // Every break is logged with its cause.
    let breaks = run.stderr.matches("broke: no response within").count() as u64;
    assert_eq!(breaks, run.report.stream_breaks, "stderr:\n{}", run.stderr);
    assert!(breaks >= 1);
    assert_within_limits(&run);
}

/// The one `abp-client:` line of a client run that must have failed.
fn the_one_refusal_line(out: &std::process::Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "stderr:\n{stderr}");
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("abp-client:"))
        .collect();
    assert_eq!(lines.len(), 1, "stderr:\n{stderr}");
    lines[0].to_owned()
}

/// Runs the client against a fake serving `wire` and expects a quick refusal naming `want`.
async fn assert_spec_refused(wire: v1::PolicySpec, want: &str) {
    let fake = FakePolicyServer::start(behaviour(wire, Arc::new(|_, _| None)))
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("run.json");
    let started = Instant::now();
    let out = Command::new(client_binary())
        .args([
            "run",
            "--server",
            &fake.url(),
            "--robot",
            "sim",
            "--duration",
            "3",
        ])
        .args(["--goal", &goal_arg(&GOAL_A), "--realtime-priority", "0"])
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    let elapsed = started.elapsed();
    let line = the_one_refusal_line(&out);
    assert!(line.contains(want), "{line}");
    // Refused at once, not after a frozen loop or a run.
    assert!(elapsed < Duration::from_secs(2), "took {elapsed:?}");
    assert!(
        !Path::new(&report).exists(),
        "a report was written for a refused model"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn specs_beyond_the_client_bounds_are_refused_with_one_line() {
    let mut huge = spec(vec![-2.0; D], vec![2.0; D]);
    huge.observation.as_mut().unwrap().state_history = 100_000_000;
    assert_spec_refused(
        huge,
        "observation.state_history = 100000000 is beyond this client's bound of 256",
    )
    .await;
    let mut fast = spec(vec![-2.0; D], vec![2.0; D]);
    fast.control_rate_hz = 1e300;
    assert_spec_refused(fast, "control_rate_hz = 1000000000000000").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ccr_defaults_that_would_make_every_refit_fall_back_are_refused_at_connect() {
    // Each used to run with every refit falling back to the raw chunk, exiting 0.
    let cases = [
        (
            4,
            f64::NAN,
            "ccr.last_point_weight = NaN must be a finite number in [0, 1e6]",
        ),
        (4, -1e308, "ccr.last_point_weight = -1e308 must be"),
        (
            4_000_000_000,
            0.05,
            "ccr.n_free = 4000000000 must be in 1..=8",
        ),
    ];
    for (n_free, last_point_weight, want) in cases {
        let mut wire = spec(vec![-2.0; D], vec![2.0; D]);
        wire.ccr = Some(v1::CcrDefaults {
            n_free,
            last_point_weight,
        });
        assert_spec_refused(wire, want).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_merge_n_free_beyond_the_model_is_refused_at_connect() {
    let fake = FakePolicyServer::start(behaviour(
        spec(vec![-2.0; D], vec![2.0; D]),
        Arc::new(|_, _| None),
    ))
    .await
    .unwrap();
    let out = Command::new(client_binary())
        .args(["run", "--server", &fake.url(), "--robot", "sim"])
        .args(["--duration", "2", "--goal", &goal_arg(&GOAL_A)])
        .args(["--realtime-priority", "0", "--merge-set", "n_free=9"])
        .output()
        .unwrap();
    let line = the_one_refusal_line(&out);
    assert!(
        line.contains("merge mode ccr: n_free = 9 exceeds the model's 8 control points"),
        "{line}"
    );
    // Refused after the spec, before any request.
    assert_eq!(fake.stats().requests.load(Ordering::Relaxed), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn huge_control_points_never_pass_whatever_margin_the_config_asks_for() {
    // 1e6 on a ±2 range. A margin of 1e308 used to widen the guard to infinity and let every
    // joint be driven into its limit; now the setting itself is refused before connecting.
    let answer: AnswerFn = Arc::new(|_, _| Some(vec![1e6; N * D]));
    let fake = FakePolicyServer::start(behaviour(spec(vec![-2.0; D], vec![2.0; D]), answer))
        .await
        .unwrap();
    let out = Command::new(client_binary())
        .args(["run", "--server", &fake.url(), "--robot", "sim"])
        .args(["--duration", "2", "--goal", &goal_arg(&GOAL_A)])
        .args(["--realtime-priority", "0", "--action-range-margin", "1e308"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "stderr:\n{stderr}");
    assert!(
        stderr.contains("action_range_margin = 1e308 must be in [0, 1] range widths"),
        "{stderr}"
    );
    assert_eq!(fake.stats().spec_calls.load(Ordering::Relaxed), 0);
    // At the widest margin allowed the guard still refuses them: the arm never moves.
    let run = run_client(&fake.url(), 2.0, &["--action-range-margin", "1"]).await;
    assert!(!run.status.success());
    let r = &run.report;
    assert!(r.refused_out_of_range >= 1, "{r:?}");
    assert_eq!(r.chunk_switches, 0);
    assert!(run.rows.iter().all(|row| row.cmd == run.rows[0].cmd));
    assert_within_limits(&run);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_action_range_far_beyond_the_robot_limits_is_refused_at_connect() {
    // +-1e30 widened by any margin lets 1e6 control points through to the limiter; refused.
    let wire = spec(vec![-1e30; D], vec![1e30; D]);
    assert_spec_refused(
        wire,
        "more than 10 range widths beyond the robot's limits [-2.6179, 2.6179]",
    )
    .await;
}
