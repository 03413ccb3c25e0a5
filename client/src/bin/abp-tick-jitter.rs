//! `abp-tick-jitter`: measures the control loop's tick period error at a fixed rate.
//!
//! With `--server URL` it runs a full client session (simulated Piper, policy link, CCR, recorder)
//! against that server, the goal alternating every few seconds so the arm keeps moving; without it,
//! the bare loop (tick, simulated arm, no link). Prints p50/p99/max of |tick interval - period| and of
//! the wake-up latency after each deadline, in microseconds.
//!
//! `cargo run --release -p abp-client --bin abp-tick-jitter -- --rate 30 --duration 60 --server http://127.0.0.1:50051`

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use abp_client::control::{
    Controller, ControllerConfig, ControllerLinks, ExecutionMode, LiveStats, LoopConfig, run_loop,
    setup_realtime,
};
use abp_client::history::ExecutedHistory;
use abp_client::link::extras::{Extras, ExtrasSchedule, ScheduledExtras};
use abp_client::motion::MotionStats;
use abp_client::observation::Observation;
use abp_client::recorder::{RecorderConfig, spawn_recorder};
use abp_client::report::Percentiles;
use abp_client::{SessionBuilder, SessionConfig};
use abp_robot::Robot;
use abp_robot::clock::MonotonicClock;
use abp_robot::sim::{SimArm, SimConfig};
use anyhow::Context;
use arc_swap::ArcSwapOption;
use clap::Parser;

/// Seconds between goal changes in a session run.
const GOAL_PERIOD_S: f64 = 4.0;
/// The two goals a session run alternates between (6 joints and the gripper).
const GOALS: [[f32; 7]; 2] = [
    [0.4, 0.8, -0.6, 0.3, 0.2, -0.3, 0.2],
    [-0.3, 1.3, -1.0, -0.2, -0.3, 0.4, 0.6],
];

/// Tick period error of the control loop.
#[derive(Debug, Parser)]
#[command(name = "abp-tick-jitter", version, about)]
struct Args {
    /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
    #[arg(long, value_enum, default_value_t)]
    log_format: abp_logging::LogFormat,
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    rate: f64,
    /// Measurement length, s.
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// Run a full session against this server (otherwise the bare loop).
    #[arg(long)]
    server: Option<String>,
    /// SCHED_FIFO priority, 0 = normal priority.
    #[arg(long, default_value_t = 80)]
    realtime_priority: u8,
    /// Print the figures as one JSON object.
    #[arg(long)]
    json: bool,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    abp_logging::init(args.log_format, "warn");
    match run(&args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            abp_logging::fatal(&format!(
                "abp-tick-jitter: {}",
                abp_logging::error_chain(e.as_ref())
            ));
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let priority = (args.realtime_priority > 0).then_some(args.realtime_priority);
    let (period_error, wake_late, compute, ticks, realtime) = match &args.server {
        Some(url) => session_run(args, url, priority)?,
        None => bare_run(args, priority)?,
    };
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "mode": if args.server.is_some() { "session" } else { "bare" },
                "rate_hz": args.rate, "duration_s": args.duration, "ticks": ticks, "realtime": realtime,
                "period_error_us": period_error, "wake_latency_us": wake_late, "tick_compute_us": compute,
            })
        );
    } else {
        println!(
            "abp-tick-jitter ({}, {} Hz, {} s, {ticks} ticks, {realtime}): period error p50/p99/max {:.1}/{:.1}/{:.1} us; \
             wake latency p50/p99/max {:.1}/{:.1}/{:.1} us; tick work p99 {:.1} us",
            if args.server.is_some() {
                "session"
            } else {
                "bare loop"
            },
            args.rate,
            args.duration,
            period_error.p50,
            period_error.p99,
            period_error.max,
            wake_late.p50,
            wake_late.p99,
            wake_late.max,
            compute.p99,
        );
    }
    Ok(())
}

type Figures = (Percentiles, Percentiles, Percentiles, u64, String);

fn session_run(args: &Args, url: &str, priority: Option<u8>) -> anyhow::Result<Figures> {
    let changes = (1..)
        .map(|i| i as f64 * GOAL_PERIOD_S)
        .take_while(|t| *t < args.duration)
        .enumerate()
        .map(|(i, t)| ScheduledExtras {
            at: Duration::from_secs_f64(t),
            values: Extras::from([("goal".to_owned(), GOALS[(i + 1) % 2].to_vec())]),
        })
        .collect();
    let config = SessionConfig {
        server: url.to_owned(),
        rate_hz: args.rate,
        mode: ExecutionMode::Async,
        duration: Some(Duration::from_secs_f64(args.duration)),
        extras: ExtrasSchedule::new(
            Extras::from([("goal".to_owned(), GOALS[0].to_vec())]),
            changes,
        ),
        realtime_priority: priority,
        ..SessionConfig::default()
    };
    let robot = Box::new(SimArm::new(abp_piper::profile(), SimConfig::default())?);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let report = runtime.block_on(async {
        let session = SessionBuilder::new(config).robot(robot).start().await?;
        anyhow::Ok(session.finish().await?)
    })?;
    abp_logging::operator_line(abp_logging::LineKind::Report, &report.summary());
    Ok((
        report.tick_period_error_us,
        report.wake_latency_us,
        report.tick_compute_us,
        report.ticks,
        format!("{:?}", report.realtime),
    ))
}

fn bare_run(args: &Args, priority: Option<u8>) -> anyhow::Result<Figures> {
    let robot = Box::new(SimArm::new(abp_piper::profile(), SimConfig::default())?);
    let profile = robot.profile().clone();
    let dof = 7;
    let (obs_tx, _obs_rx) = tokio::sync::watch::channel(Observation::empty(8, dof));
    let (producer, consumer) = rtrb::RingBuffer::new(1024);
    let live = Arc::new(LiveStats::default());
    let mut controller = Controller::new(
        robot,
        ControllerConfig {
            period_s: 1.0 / args.rate,
            mode: ExecutionMode::Async,
            state_history: 8,
            history_steps: 8.0,
            execute_horizon: 16,
            anchor: abp_client::merge::CcrAnchor::Commanded,
        },
        ControllerLinks {
            plans: Arc::new(ArcSwapOption::empty()),
            history: Arc::new(ExecutedHistory::new(256, dof)),
            observations: obs_tx,
            records: Some(producer),
            live: Arc::clone(&live),
        },
    )?;
    let stop_recorder = Arc::new(AtomicBool::new(false));
    let recorder = spawn_recorder(
        consumer,
        RecorderConfig {
            csv: None,
            names: (0..dof).map(|d| format!("d{d}")).collect(),
            period_s: 1.0 / args.rate,
            telemetry: None,
            metrics: Arc::default(),
            motion: MotionStats::new(&profile, &[], args.rate),
        },
        Arc::clone(&stop_recorder),
    )?;
    let config = LoopConfig {
        rate_hz: args.rate,
        duration: Some(Duration::from_secs_f64(args.duration)),
        realtime_priority: priority,
    };
    let loop_thread = std::thread::Builder::new()
        .name("abp-control".to_owned())
        .spawn(move || {
            let realtime = setup_realtime(config.realtime_priority);
            let clock = MonotonicClock::new();
            let stop = AtomicBool::new(false);
            let (result, ticks) = run_loop(&mut controller, &clock, &config, &stop, &live);
            (result, ticks, realtime)
        })?;
    let (result, ticks, realtime) = loop_thread
        .join()
        .map_err(|_| anyhow::anyhow!("control thread panicked"))?;
    result.context("control loop")?;
    stop_recorder.store(true, std::sync::atomic::Ordering::Release);
    let recording = recorder
        .join()
        .map_err(|_| anyhow::anyhow!("recorder panicked"))??;
    Ok((
        Percentiles::ns_to_us(&recording.period_error_ns),
        Percentiles::ns_to_us(&recording.wake_late_ns),
        Percentiles::ns_to_us(&recording.compute_ns),
        ticks,
        format!("{realtime:?}"),
    ))
}
