//! `abp-proxy` reads its stdin commands with a bound (issue 27 item 6): it used to gather an
//! unterminated line of any length before its 256-byte check (500 MB were read), and exited silently
//! on bytes that are not UTF-8. Now an over-long line is dropped as it is read and answered
//! `error: line too long`, invalid UTF-8 is answered `error: not UTF-8`, and the next good command is
//! obeyed.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::Duration;

/// How long an answer may take before the test calls the proxy stuck (a bound on a defect, not a
/// speed target).
const ANSWER_WAIT: Duration = Duration::from_secs(60);
/// The unterminated line sent: 64 MiB, far over the 256-byte command bound.
const LONG_LINE_BYTES: usize = 64 << 20;
/// Most the proxy's peak RSS may be after reading that line, KiB (its own footprint is a few MiB;
/// holding the line would be over 64 MiB).
const MAX_PEAK_RSS_KIB: u64 = 32 << 10;

/// The next stdout line of the proxy.
fn answer(lines: &Receiver<String>) -> String {
    lines
        .recv_timeout(ANSWER_WAIT)
        .expect("the proxy did not answer (it exited or stopped reading)")
}

/// The peak resident set of process `pid`, KiB (`VmHWM` of /proc/PID/status).
fn peak_rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .unwrap()
        .to_owned();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn long_lines_and_invalid_utf8_are_answered_and_the_next_command_is_obeyed() {
    // The proxy connects upstream only when a client connects; none does here.
    let mut child = Command::new(env!("CARGO_BIN_EXE_abp-proxy"))
        .args(["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, lines) = sync_channel(16);
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    assert!(answer(&lines).starts_with("listening on 127.0.0.1:"));
    let mut stdin = child.stdin.take().unwrap();

    // 64 MiB without a line end, written in pieces, then the line end.
    let piece = vec![b'x'; 1 << 20];
    for _ in 0..LONG_LINE_BYTES / piece.len() {
        stdin.write_all(&piece).unwrap();
    }
    stdin.write_all(b"\n").unwrap();
    stdin.flush().unwrap();
    assert_eq!(answer(&lines), "error: line too long (more than 256 bytes)");
    let peak = peak_rss_kib(child.id());
    println!("abp-proxy peak RSS after a {LONG_LINE_BYTES}-byte line: {peak} KiB");
    assert!(peak < MAX_PEAK_RSS_KIB, "peak RSS {peak} KiB");

    stdin.write_all(b"latency \xff\xfe 1\n").unwrap();
    stdin.write_all(b"latency 5 1\n").unwrap();
    stdin.flush().unwrap();
    assert_eq!(answer(&lines), "error: not UTF-8");
    assert_eq!(answer(&lines), "ok latency 5 1");

    stdin.write_all(b"stats\n").unwrap();
    stdin.flush().unwrap();
    let stats = answer(&lines);
    assert!(stats.starts_with("ok {\"connections\":0,"), "{stats}");

    stdin.write_all(b"quit\n").unwrap();
    stdin.flush().unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
}
