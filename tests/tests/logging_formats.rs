//! One logging set-up for every binary (abp-logging): plain text without colour codes when stderr is
//! not a terminal, and one JSON object a line with `--log-format json`, the same fields everywhere.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_tests::{ServerProcess, oracle_model_dir};

/// The ANSI escape that starts a colour code.
const ESC: char = '\u{1b}';

/// A server's output with `args`, and its start-up warning about plaintext (a WARN every run logs).
async fn plaintext_warning(args: &[&str]) -> (String, String) {
    let mut server = ServerProcess::start(&oracle_model_dir(), args)
        .await
        .expect("server");
    let out = server.output();
    let warn = out
        .lines()
        .find(|l| l.contains("serving gRPC in PLAINTEXT"))
        .unwrap_or_else(|| panic!("no plaintext warning in:\n{out}"))
        .to_owned();
    (out, warn)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn text_logs_into_a_pipe_carry_no_colour_codes() {
    let (out, warn) = plaintext_warning(&[]).await;
    assert!(!out.contains(ESC), "colour codes in piped output:\n{out}");
    assert!(
        warn.contains(" WARN abp_server::app: serving gRPC in PLAINTEXT"),
        "{warn}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_logs_are_one_object_a_line_with_the_same_fields() {
    let (out, warn) = plaintext_warning(&["--log-format", "json"]).await;
    let v: serde_json::Value =
        serde_json::from_str(&warn).unwrap_or_else(|e| panic!("not JSON ({e}): {warn}"));
    assert_eq!(v["level"], "WARN");
    assert_eq!(v["target"], "abp_server::app");
    assert!(
        v["message"]
            .as_str()
            .is_some_and(|m| m.starts_with("serving gRPC in PLAINTEXT")),
        "{v}"
    );
    assert!(v["timestamp"].is_string(), "{v}");
    // Every log line is an object; the address lines the harness reads are plain stdout.
    for line in out.lines().filter(|l| l.starts_with('{')) {
        serde_json::from_str::<serde_json::Value>(line)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
    }
}
