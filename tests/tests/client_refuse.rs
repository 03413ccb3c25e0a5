//! The client refuses, before streaming, a model that does not fit: the real server's oracle needs a
//! 7-value `goal`; without one, or with the wrong size, `SessionBuilder::start` fails with a message
//! that names the extra and the shape, and the `abp-client` binary exits with one clear line.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

mod client_common;

use std::process::Command;

use abp_client::control::ExecutionMode;
use abp_client::link::extras::{Extras, ExtrasSchedule};
use abp_client::merge::MergeMode;
use abp_client::{ClientError, SessionBuilder};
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
    let err = SessionBuilder::new(config.clone())
        .robot(sim(1))
        .start()
        .await
        .err()
        .unwrap();
    assert!(matches!(err, ClientError::Spec(_)), "{err}");
    assert!(
        err.to_string().contains("needs extra `goal` of shape [7]"),
        "{err}"
    );

    config.extras = ExtrasSchedule::new(Extras::from([("goal".to_owned(), vec![0.0; 6])]), vec![]);
    let err = SessionBuilder::new(config)
        .robot(sim(1))
        .start()
        .await
        .err()
        .unwrap();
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

/// Flags, environment, and what the one line of the refusal says.
type RefusalCase = (
    &'static [&'static str],
    &'static [(&'static str, &'static str)],
    &'static str,
);

/// The `abp-client:` lines of a run's stderr.
fn client_lines(stderr: &[u8]) -> Vec<String> {
    String::from_utf8_lossy(stderr)
        .lines()
        .filter(|l| l.starts_with("abp-client: "))
        .map(str::to_owned)
        .collect()
}

/// A fake policy server serving the oracle's spec that never answers (a run that got that far would
/// fail for want of plans; the tests below check it never gets there).
async fn silent_oracle() -> abp_tests::fake_policy::FakePolicyServer {
    abp_tests::fake_policy::FakePolicyServer::start(abp_tests::fake_policy::FakeBehaviour {
        spec: abp_client::spec::oracle_wire_spec(),
        answer: std::sync::Arc::new(|_, _| None),
        headers_with_first_reply: false,
        die_after_responses: None,
        advise: None,
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn print_config_fails_on_the_values_the_run_refuses_and_the_run_refuses_them_before_connecting()
 {
    let fake = silent_oracle().await;
    // (flags, environment, what the one line says)
    let cases: &[RefusalCase] = &[
        (
            &["--rate", "1e-300"],
            &[],
            "rate_hz = 1e-300 must be in [1, 1000] Hz",
        ),
        (
            &["--rate", "NaN"],
            &[],
            "rate_hz = NaN must be in [1, 1000] Hz",
        ),
        (
            &["--action-range-margin=-1"],
            &[],
            "action_range_margin = -1 must be in [0, 1]",
        ),
        (
            &["--action-range-margin", "1e308"],
            &[],
            "action_range_margin = 1e308 must be in [0, 1]",
        ),
        (
            &["--max-link-down-share", "2"],
            &[],
            "max_link_down_share = 2 must be in [0, 1]",
        ),
        (
            &["--status-interval", "1e-9"],
            &[],
            "status_interval_s = 1e-9 must be 0 (off)",
        ),
        (
            &["--status-interval", "NaN"],
            &[],
            "status_interval_s = NaN",
        ),
        (
            &["--execute-horizon", "0"],
            &[],
            "execute_horizon = 0 must be in 1..=4096",
        ),
        (
            &["--merge-set", "last_point_weight=nan"],
            &[],
            "last_point_weight = NaN",
        ),
        (
            &["--merge-set", "n_free=4000000000"],
            &[],
            "n_free = 4000000000 must be in 1..=256",
        ),
        (
            &[],
            &[("ABP_CLIENT_BACKOFF_INITIAL_MS", "0")],
            "backoff_initial_ms = 0",
        ),
        (&[], &[("ABP_CLIENT_RATE_HZ", "100000")], "rate_hz = 100000"),
    ];
    for (flags, env, want) in cases {
        for print in [true, false] {
            let mut cmd = Command::new(client_binary());
            cmd.args(["run", "--server", &fake.url(), "--robot", "sim"])
                .args(["--duration", "1", "--goal", &goal_arg(&GOAL_A)])
                .args(["--realtime-priority", "0"])
                .args(*flags)
                .envs(env.iter().copied());
            if print {
                cmd.arg("--print-config");
            }
            let out = cmd.output().unwrap();
            let lines = client_lines(&out.stderr);
            assert!(
                !out.status.success(),
                "{flags:?} {env:?} print {print}: exit 0"
            );
            assert_eq!(lines.len(), 1, "{flags:?} print {print}: {lines:?}");
            assert!(
                lines[0].contains(want),
                "{}\n  does not contain: {want}",
                lines[0]
            );
        }
    }
    // The run refused every one before asking the server for its model.
    assert_eq!(
        fake.stats()
            .spec_calls
            .load(std::sync::atomic::Ordering::Relaxed),
        0
    );

    // An empty server list: the one line names it, with or without --print-config.
    for print in [true, false] {
        let mut cmd = Command::new(client_binary());
        cmd.args(["run", "--server", "", "--goal", &goal_arg(&GOAL_A)]);
        if print {
            cmd.arg("--print-config");
        }
        let out = cmd.output().unwrap();
        let lines = client_lines(&out.stderr);
        assert!(!out.status.success());
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(
            lines[0].contains("give 1 to 256 comma-separated server URLs"),
            "{}",
            lines[0]
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unwritable_record_and_report_paths_are_refused_before_the_arm_runs() {
    let fake = silent_oracle().await;
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-dir").join("run.json");
    let cases = [
        (
            "--report",
            missing.clone(),
            "report",
            "No such file or directory",
        ),
        (
            "--record",
            dir.path().to_owned(),
            "record",
            "Is a directory",
        ),
    ];
    for (flag, path, what, cause) in cases {
        let out = Command::new(client_binary())
            .args(["run", "--server", &fake.url(), "--robot", "sim"])
            .args(["--duration", "1", "--goal", &goal_arg(&GOAL_A)])
            .args(["--realtime-priority", "0", "--status-interval", "0"])
            .arg(flag)
            .arg(&path)
            .output()
            .unwrap();
        let lines = client_lines(&out.stderr);
        assert!(!out.status.success());
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(
            lines[0].contains(&format!("{what} {}: cannot be written: ", path.display()))
                && lines[0].contains(cause),
            "{}",
            lines[0]
        );
    }
    // Refused before the server was asked for its model, so before any tick.
    assert_eq!(
        fake.stats()
            .spec_calls
            .load(std::sync::atomic::Ordering::Relaxed),
        0
    );
    assert!(!missing.exists());
}
