//! The real `abp-client` binary with `--robot piper-sim` (the Piper driver, with its bring-up, checks
//! and watchdog, on a simulated Piper stepped in real time) against the oracle server: the run
//! completes, every command stays inside the limits, the arm reaches the goal, and the driver stands it
//! down at the end (rest move, quick stop) before the process exits successfully.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod client_common;

use std::process::Command;
use std::time::Instant;

use abp_tests::{ServerProcess, oracle_model_dir};
use client_common::*;

const DURATION_S: f64 = 4.0;
/// How close the measured joints must be to the goal at the end of the run, rad (the simulated Piper
/// has no noise; the oracle's chunk reaches the goal within a chunk span).
const END_TOLERANCE_RAD: f64 = 0.005;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn piper_sim_completes_a_run_and_reaches_the_goal() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (csv, report_path) = (dir.path().join("run.csv"), dir.path().join("run.json"));
    let child = Command::new(client_binary())
        .args(["run", "--server", &server.url(), "--robot", "piper-sim"])
        .args([
            "--duration",
            &DURATION_S.to_string(),
            "--goal",
            &goal_arg(&GOAL_A),
        ])
        .args(["--realtime-priority", "0", "--status-interval", "0"])
        .arg("--record")
        .arg(&csv)
        .arg("--report")
        .arg(&report_path)
        .spawn()
        .unwrap();
    let mut child = KillOnDrop(Some(child));
    let started = Instant::now();
    let status = child.wait_exit(started).await;
    assert!(status.success(), "abp-client exited with {status}");

    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    let get = |k: &str| {
        report[k]
            .as_u64()
            .unwrap_or_else(|| panic!("report has no {k}"))
    };
    assert!(
        report["error"].is_null(),
        "run ended early: {}",
        report["error"]
    );
    let expected_ticks = (DURATION_S * RATE_HZ).round() as u64;
    assert_eq!(get("ticks") + get("missed_deadlines"), expected_ticks);
    assert_eq!(get("position_limit_violations"), 0);
    assert_eq!(get("velocity_limit_violations"), 0);
    assert!(get("inferences") > 0);
    let rows = read_csv(&csv);
    assert_eq!(rows.len() as u64, get("ticks"), "every tick recorded");
    check_rows_within_limits(&rows);
    // The simulated Piper powers on at zero; the first tick holds it there.
    assert!(rows[0].waiting, "the first tick waits for the first plan");
    assert!(
        rows[0].meas[..6].iter().all(|q| q.abs() < 1e-5),
        "{:?}",
        rows[0].meas
    );
    let last = rows.last().unwrap();
    let error = joint_error(last, &GOAL_A);
    println!(
        "piper-sim: {} ticks, {} inferences, end joint error {error:.5} rad",
        get("ticks"),
        get("inferences")
    );
    assert!(error < END_TOLERANCE_RAD, "end joint error {error} rad");
}
