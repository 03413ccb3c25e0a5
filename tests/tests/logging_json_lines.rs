//! `--log-format json` means every stderr line of every binary is one JSON object (issue 31 item 5):
//! the client's banner, periodic status and "report written" lines, the load tester's, and the last
//! line before a non-zero exit of each binary, also when the failure comes before the configuration
//! was read. Each process here runs with separate stdout and stderr pipes, and every stderr line is
//! parsed; stdout keeps its documented plain lines (bound addresses, reports, tables).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::io::{BufRead as _, BufReader, Read as _};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use abp_tests::oracle_model_dir;

/// A bound on any one process here; far above what each needs (a few seconds).
const HANG: Duration = Duration::from_secs(90);
/// The client's run: long enough for several status lines at [`STATUS_INTERVAL_S`].
const CLIENT_RUN_S: &str = "2";
/// The client's status interval, seconds.
const STATUS_INTERVAL_S: &str = "0.5";
/// Stdout lines kept for [`Split::stdout_after`]; the binaries print a handful.
const STDOUT_LINES_KEPT: usize = 256;
/// The client's `(D = 7 ...)` goal for the oracle model: any reachable joint set.
const GOAL: &str = "0.4,0.8,-0.6,0.3,0.2,-0.3,0.0";

/// A binary of this workspace in the profile directory the tests were built in.
fn binary(name: &str) -> PathBuf {
    abp_tests::workspace_binary(name).unwrap_or_else(|e| panic!("{e}"))
}

/// A spawned binary with its stdout lines streamed and its stderr read whole at exit.
struct Split {
    child: Child,
    stdout: mpsc::Receiver<String>,
    stderr: mpsc::Receiver<String>,
}

impl Split {
    fn spawn(cmd: &mut Command) -> Self {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (out_tx, stdout) = mpsc::sync_channel(STDOUT_LINES_KEPT);
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                // Past the bound a line is dropped, never blocking the process on a full pipe.
                let _ = out_tx.try_send(line);
            }
        });
        let (err_tx, stderr) = mpsc::sync_channel(1);
        let mut err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = err.read_to_string(&mut text);
            let _ = err_tx.send(text);
        });
        Self {
            child,
            stdout,
            stderr,
        }
    }

    /// The first stdout line starting with `prefix`, the rest of it.
    fn stdout_after(&self, prefix: &str) -> String {
        let deadline = Instant::now() + HANG;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = self
                .stdout
                .recv_timeout(left)
                .unwrap_or_else(|e| panic!("no `{prefix}` line on stdout: {e}"));
            if let Some(rest) = line.strip_prefix(prefix) {
                return rest.trim().to_owned();
            }
        }
    }

    /// Waits for the exit (killing the process past [`HANG`]) and returns its status and stderr.
    fn wait(&mut self) -> (ExitStatus, String) {
        let deadline = Instant::now() + HANG;
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            if Instant::now() > deadline {
                self.child.kill().unwrap();
                let _ = self.child.wait();
                panic!("still running after {HANG:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stderr = self.stderr.recv_timeout(HANG).unwrap();
        (status, stderr)
    }
}

impl Drop for Split {
    /// A test that fails midway leaves no process behind.
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Every stderr line parsed as a JSON object with the fields every record carries.
fn records(stderr: &str) -> Vec<serde_json::Value> {
    assert!(!stderr.trim().is_empty(), "nothing on stderr");
    stderr
        .lines()
        .map(|line| {
            let v: serde_json::Value = serde_json::from_str(line)
                .unwrap_or_else(|e| panic!("not one JSON object ({e}): {line:?}\n{stderr}"));
            assert!(v.is_object(), "{line}");
            for field in ["timestamp", "level", "target", "message"] {
                assert!(v[field].is_string(), "no {field} in {line}");
            }
            v
        })
        .collect()
}

/// The operator records of `kind`.
fn of_kind<'a>(records: &'a [serde_json::Value], kind: &str) -> Vec<&'a serde_json::Value> {
    records
        .iter()
        .filter(|r| r["target"] == abp_logging::OPERATOR_TARGET && r["kind"] == kind)
        .collect()
}

/// The last record of a refused start: ERROR, kind fatal, from `binary`, its message `prefix...`.
fn assert_fatal_last(records: &[serde_json::Value], binary: &str, prefix: &str) {
    let last = records.last().unwrap();
    assert_eq!(last["level"], "ERROR", "{last}");
    assert_eq!(last["kind"], "fatal", "{last}");
    assert_eq!(last["binary"], binary, "{last}");
    let message = last["message"].as_str().unwrap();
    assert!(message.starts_with(prefix), "{message}");
}

fn server(args: &[&str]) -> Command {
    let mut cmd = Command::new(binary("abp-server"));
    cmd.args(args).env_remove("RUST_LOG");
    cmd
}

#[test]
fn a_server_and_a_client_run_write_only_json_on_stderr_through_a_clean_shutdown() {
    let model = oracle_model_dir();
    let mut srv = Split::spawn(server(&["--log-format", "json", "--plaintext"]).args([
        "--model".as_ref(),
        model.as_os_str(),
        "--listen".as_ref(),
        "127.0.0.1:0".as_ref(),
        "--metrics".as_ref(),
        "127.0.0.1:0".as_ref(),
    ]));
    let addr = srv.stdout_after(abp_tests::GRPC_ADDR_PREFIX);
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("report.json");
    let mut client = Split::spawn(
        Command::new(binary("abp-client"))
            .args(["--log-format", "json", "run", "--robot", "sim"])
            .args(["--server", &format!("http://{addr}")])
            .args(["--duration", CLIENT_RUN_S, "--goal", GOAL])
            .args(["--status-interval", STATUS_INTERVAL_S])
            .arg("--report")
            .arg(&report)
            .env_remove("RUST_LOG"),
    );
    let (status, stderr) = client.wait();
    assert!(status.success(), "client: {status}\n{stderr}");
    let client_records = records(&stderr);
    let banner = of_kind(&client_records, "banner");
    assert_eq!(banner.len(), 1, "{stderr}");
    assert!(
        banner[0]["message"]
            .as_str()
            .unwrap()
            .starts_with("abp-client: "),
        "{}",
        banner[0]
    );
    assert_eq!(banner[0]["binary"], "abp-client");
    // 2 s at 0.5 s: the ticker's first tick is immediate, so 4 or 5 lines, never fewer than 3.
    let status_lines = of_kind(&client_records, "status").len();
    assert!((3..=6).contains(&status_lines), "{status_lines}: {stderr}");
    let written = of_kind(&client_records, "report");
    assert_eq!(written.len(), 1, "{stderr}");
    assert!(
        written[0]["message"]
            .as_str()
            .unwrap()
            .ends_with(&report.display().to_string()),
        "{}",
        written[0]
    );
    assert!(report.is_file());

    // SIGTERM: the drain's records are JSON too, and the exit is clean.
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(i32::try_from(srv.child.id()).unwrap()),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let (status, stderr) = srv.wait();
    assert!(status.success(), "server: {status}\n{stderr}");
    let server_records = records(&stderr);
    assert!(
        server_records.iter().any(|r| r["level"] == "WARN"
            && r["message"]
                .as_str()
                .unwrap()
                .starts_with("serving gRPC in PLAINTEXT")),
        "{stderr}"
    );
    assert!(
        server_records.iter().all(|r| r["level"] != "ERROR"),
        "{stderr}"
    );
}

#[test]
fn refused_starts_end_with_one_json_error_record() {
    let dir = tempfile::tempdir().unwrap();
    let bad_toml = dir.path().join("server.toml");
    std::fs::write(&bad_toml, "listen = [not toml").unwrap();
    let bad_toml = bad_toml.to_str().unwrap();

    // A model that is not there: refused after the settings were read.
    let (status, stderr) = Split::spawn(&mut server(&[
        "--log-format",
        "json",
        "--plaintext",
        "--model",
        "/nonexistent/model",
    ]))
    .wait();
    assert!(!status.success());
    assert_fatal_last(&records(&stderr), "abp-server", "abp-server: error: ");

    // A config file that does not parse: refused before the settings (and so the format) were read;
    // the flag and the environment variable still choose JSON.
    for (args, env) in [
        (vec!["--log-format", "json", "--config", bad_toml], None),
        (
            vec!["--config", bad_toml],
            Some(("ABP_SERVER_LOG_FORMAT", "json")),
        ),
        (vec!["--log-format=json", "--config", bad_toml], None),
    ] {
        let mut cmd = server(&args);
        if let Some((k, v)) = env {
            cmd.env(k, v);
        }
        let (status, stderr) = Split::spawn(&mut cmd).wait();
        assert!(!status.success(), "{args:?}");
        let records = records(&stderr);
        assert_eq!(records.len(), 1, "{args:?}: {stderr}");
        assert_fatal_last(&records, "abp-server", "abp-server: error: ");
    }
    // Without either, the same failure is the plain line it always was.
    let (_, stderr) = Split::spawn(&mut server(&["--config", bad_toml])).wait();
    assert!(stderr.starts_with("abp-server: error: "), "{stderr}");
    assert!(serde_json::from_str::<serde_json::Value>(stderr.trim()).is_err());

    // The client: an extras file that is a device.
    let (status, stderr) = Split::spawn(
        Command::new(binary("abp-client"))
            .args(["--log-format", "json", "run", "--robot", "sim"])
            .args([
                "--server",
                "http://127.0.0.1:1",
                "--extras-file",
                "/dev/zero",
            ])
            .env_remove("RUST_LOG"),
    )
    .wait();
    assert!(!status.success());
    assert_fatal_last(&records(&stderr), "abp-client", "abp-client: ");

    // The load tester: no server listening, so no robot ever gets a chunk.
    let (status, stderr) = Split::spawn(
        Command::new(binary("abp-loadtest"))
            .args(["--log-format", "json", "--server", "http://127.0.0.1:1"])
            .args(["--robots", "1", "--duration", "1", "--startup-timeout", "1"])
            .env_remove("RUST_LOG"),
    )
    .wait();
    assert!(!status.success());
    assert_fatal_last(&records(&stderr), "abp-loadtest", "abp-loadtest: ");
}
