//! The server killed (SIGKILL) mid-run and restarted: the client, run in-process, holds the arm within
//! its limits while the server is gone, reconnects by itself when it is back, completes the run and
//! reaches the goal set after the restart. The client talks to a fixed proxy address, so the
//! restarted server (on a new port) sits behind the same address the client knows.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod client_common;

use std::time::Duration;

use abp_client::Session;
use abp_client::control::ExecutionMode;
use abp_client::merge::MergeMode;
use abp_tests::proxy::{FaultProxy, Latency};
use abp_tests::{ServerProcess, oracle_model_dir};
use client_common::*;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

const DURATION_S: f64 = 10.0;
const KILL_AT_S: f64 = 3.0;
/// How long the server stays dead before the restart begins.
const DOWN: Duration = Duration::from_millis(1500);
const GOAL_CHANGE_S: f64 = 6.0;

async fn wait_until(session: &Session, t_s: f64) {
    while session.now() < Duration::from_secs_f64(t_s) {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn survives_a_server_kill_and_restart() {
    let first = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let proxy = FaultProxy::start(first.grpc_addr(), Latency::ms(10, 2), 31)
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let csv = csv_in(dir.path(), "restart");
    let session = Session::start(
        session(
            &proxy.url(),
            MergeMode::Ccr,
            ExecutionMode::Async,
            DURATION_S,
            &csv,
        ),
        sim(8),
    )
    .await
    .unwrap();

    wait_until(&session, KILL_AT_S).await;
    let pid = i32::try_from(first.pid().unwrap()).unwrap();
    kill(Pid::from_raw(pid), Signal::SIGKILL).unwrap();
    let killed_at = session.now().as_secs_f64();
    drop(first); // reaps the dead process
    tokio::time::sleep(DOWN).await;
    let second = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    proxy.set_upstream(second.grpc_addr());
    let back_at = session.now().as_secs_f64();
    println!("server killed at {killed_at:.2} s, back at {back_at:.2} s");
    assert!(
        back_at < GOAL_CHANGE_S,
        "restart took too long for the test's timeline"
    );

    wait_until(&session, GOAL_CHANGE_S).await;
    session.set_extra("goal", GOAL_B.to_vec()).unwrap();
    let report = session.finish().await.unwrap();
    let rows = read_csv(&csv);
    print_report("restart", &report);
    assert_sound(&report, &rows, DURATION_S);

    // The server was down longer than a chunk lasts (1.03 s): the arm held.
    assert!(report.starved_ticks > 0);
    assert!(report.reconnects >= 1, "reconnects {}", report.reconnects);
    assert!(report.stream_breaks >= 1);
    assert!(
        report.connect_failures >= 1,
        "connects while the server was down must fail"
    );
    for w in rows.windows(2) {
        if w[0].starved && w[1].starved {
            assert_eq!(w[0].cmd, w[1].cmd, "tick {} moved while holding", w[1].tick);
        }
    }
    // Chunks arrived again after the restart, and no stale one was used.
    let served_after = rows
        .iter()
        .filter(|r| r.switched && r.time_s > back_at)
        .count();
    assert!(
        served_after >= 10,
        "only {served_after} chunks after the restart"
    );
    let err = joint_error(rows.last().unwrap(), &GOAL_B);
    println!("joint error at goal B {err:.4} rad");
    assert!(err < REACH_TOLERANCE_RAD, "goal B missed by {err}");
}
