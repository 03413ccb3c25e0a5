//! The client refuses, before streaming, a model that does not fit: the real server's oracle needs a
//! 7-value `goal`; without one, or with the wrong size, `Session::start` fails with a message that
//! names the extra and the shape, and the `abp-client` binary exits with one clear line.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod client_common;

use std::process::Command;

use abp_client::control::ExecutionMode;
use abp_client::link::extras::{Extras, ExtrasSchedule};
use abp_client::merge::MergeMode;
use abp_client::{ClientError, Session};
use abp_tests::{ServerProcess, oracle_model_dir};
use client_common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refuses_a_model_the_extras_do_not_fit() {
    let server = ServerProcess::start(&oracle_model_dir(), &[])
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut config = session(
        &server.url(),
        MergeMode::Ccr,
        ExecutionMode::Async,
        1.0,
        &csv_in(dir.path(), "x"),
    );
    config.extras = ExtrasSchedule::new(Extras::new(), vec![]);
    let err = Session::start(config.clone(), sim(1)).await.err().unwrap();
    assert!(matches!(err, ClientError::Spec(_)), "{err}");
    assert!(
        err.to_string().contains("needs extra `goal` of shape [7]"),
        "{err}"
    );

    config.extras = ExtrasSchedule::new(Extras::from([("goal".to_owned(), vec![0.0; 6])]), vec![]);
    let err = Session::start(config, sim(1)).await.err().unwrap();
    assert!(err.to_string().contains("`goal` has 6 values"), "{err}");

    let out = Command::new(client_binary())
        .args([
            "run",
            "--server",
            &server.url(),
            "--duration",
            "1",
            "--goal",
            "0,0,0",
        ])
        .args(["--realtime-priority", "0", "--status-interval", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let line = stderr
        .lines()
        .find(|l| l.starts_with("abp-client: "))
        .unwrap();
    println!("{line}");
    assert!(
        line.contains("`goal` has 3 values") && line.contains("[7]"),
        "{line}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reports_an_unreachable_server_in_one_line() {
    // A port nothing listens on: bind, read the port, close.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let out = Command::new(client_binary())
        .args([
            "run",
            "--server",
            &format!("http://127.0.0.1:{port}"),
            "--duration",
            "1",
        ])
        .args([
            "--goal",
            &goal_arg(&GOAL_A),
            "--startup-timeout",
            "0.5",
            "--status-interval",
            "0",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let line = stderr
        .lines()
        .find(|l| l.starts_with("abp-client: "))
        .unwrap();
    println!("{line}");
    assert!(
        line.contains(&format!("127.0.0.1:{port}")) && line.contains("connect"),
        "{line}"
    );
}
