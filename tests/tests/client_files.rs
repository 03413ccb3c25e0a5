//! Files the binaries read are regular files read with a bound (issue 27 item 3): `--extras-file
//! /dev/zero` (also as `ABP_CLIENT_EXTRAS_FILE`, even with `--print-config`) grew the client without
//! bound, and a FIFO as the extras or config file hung start-up forever with nothing logged. Each is
//! now refused at once with one line naming the file and what it is.
//!
//! Each child runs under `ulimit -v` so that a regression fails the test with an allocation error
//! instead of taking the host's memory, and is killed if it has not exited after [`HANG`] (a bound on
//! the hang defect, not a speed target).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// How long a refusal may take before the test calls it a hang.
const HANG: Duration = Duration::from_secs(60);
/// Address space each child may map, KiB (2 GiB: a debug binary needs well under it; the old
/// client reached 2.1 GB reading /dev/zero).
const CHILD_ADDRESS_SPACE_KIB: u64 = 2 << 20;

/// A binary of this workspace in the profile directory the tests were built in.
fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let deps = exe.parent().unwrap();
    let profile_dir = if deps.ends_with("deps") {
        deps.parent().unwrap()
    } else {
        deps
    };
    let bin = profile_dir.join(name);
    assert!(
        bin.is_file(),
        "{} not built: run `cargo build -p abp-client -p abp-server --bins`",
        bin.display()
    );
    bin
}

/// Runs `bin args` with `env` under the address-space limit; returns (exit success, stderr).
fn run_bounded(bin: &Path, args: &[&str], env: &[(&str, &str)]) -> (bool, String) {
    let mut child = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "ulimit -v {CHILD_ADDRESS_SPACE_KIB} && exec \"$0\" \"$@\""
        ))
        .arg(bin)
        .args(args)
        .envs(env.iter().copied())
        .env_remove("ABP_CLIENT_CONFIG")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > HANG {
            child.kill().unwrap();
            let _ = child.wait();
            panic!("{} {args:?} hung for {HANG:?}", bin.display());
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    (status.success(), stderr)
}

/// The one `abp-client: ` / `abp-server: ` line of a refusal, checked to be the only line on stderr.
fn one_line(stderr: &str, prefix: &str) -> String {
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    assert!(lines[0].starts_with(prefix), "{stderr}");
    lines[0].to_owned()
}

/// Environment variables given to a child.
type Env<'a> = &'a [(&'a str, &'a str)];

#[test]
fn client_print_config_refuses_an_extras_file_that_is_a_device_or_a_fifo_in_one_line() {
    let client = binary("abp-client");
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("extras.json");
    abp_files::testing::make_fifo(&fifo).unwrap();
    let fifo = fifo.to_str().unwrap();
    let base = ["run", "--print-config", "--server", "http://127.0.0.1:1"];
    let cases: [(&[&str], Env, String); 3] = [
        (
            &["--extras-file", "/dev/zero"],
            &[],
            "extras file: /dev/zero is a character device, not a regular file".to_owned(),
        ),
        (
            &[],
            &[("ABP_CLIENT_EXTRAS_FILE", "/dev/zero")],
            "extras file: /dev/zero is a character device, not a regular file".to_owned(),
        ),
        (
            &["--extras-file", fifo],
            &[],
            format!("extras file: {fifo} is a FIFO, not a regular file"),
        ),
    ];
    for (args, env, expected) in cases {
        let args = [&base[..], args].concat();
        let (ok, stderr) = run_bounded(&client, &args, env);
        assert!(!ok, "{args:?} {env:?}: {stderr}");
        let line = one_line(&stderr, "abp-client: ");
        println!("{line}");
        assert!(line.ends_with(&expected), "{args:?} {env:?}: {line}");
    }
}

#[test]
fn a_config_file_that_is_a_fifo_or_a_device_is_refused_by_client_and_server_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("settings.toml");
    abp_files::testing::make_fifo(&fifo).unwrap();
    let fifo = fifo.to_str().unwrap();
    let client = binary("abp-client");
    let server = binary("abp-server");
    for (config, what) in [(fifo, "a FIFO"), ("/dev/zero", "a character device")] {
        let expected = format!("config file: {config} is {what}, not a regular file");
        let (ok, stderr) =
            run_bounded(&client, &["run", "--print-config", "--config", config], &[]);
        assert!(!ok, "{stderr}");
        let line = one_line(&stderr, "abp-client: ");
        println!("{line}");
        assert!(line.ends_with(&expected), "{line}");

        let (ok, stderr) = run_bounded(&server, &["--print-config", "--config", config], &[]);
        assert!(!ok, "{stderr}");
        let line = one_line(&stderr, "abp-server: ");
        println!("{line}");
        assert!(line.ends_with(&expected), "{line}");
    }
}
