//! `abp-proxy`: the in-process fault proxy of the end-to-end tests ([`abp_tests::proxy`]) as a
//! process, for soak runs that put a network with latency and outages between robots and a server
//! that is restarted under them.
//!
//! It prints `listening on ADDR` on stdout once it accepts connections, then reads one command a line
//! on stdin and answers each with one line on stdout (`ok ...` or `error ...`):
//! - `outage freeze|drop|off`: a silent network (bytes held, connections kept), a resetting one
//!   (connections closed, new ones refused), or traffic again;
//! - `latency BASE_MS JITTER_MS`: each direction's delay from now on (`BASE ± JITTER`, uniform);
//! - `stats`: the counters as one JSON object;
//! - `quit`, or the end of stdin (the parent went away): the proxy exits.
//!
//! A line longer than [`MAX_LINE_BYTES`] is answered `error: line too long` (the rest of it is read
//! and dropped, never held) and one that is not UTF-8 `error: not UTF-8`; the proxy goes on with
//! the next line.

use std::io::{BufRead, Write};
use std::net::SocketAddr;
use std::sync::atomic::Ordering;

use abp_tests::proxy::{Direction, FaultProxy, Latency, Outage};
use anyhow::Context;
use clap::Parser;
use tokio::sync::mpsc;

/// Commands queued from the stdin thread to the proxy.
const COMMAND_QUEUE: usize = 16;
/// Longest command line read, bytes (a longer one is refused).
const MAX_LINE_BYTES: usize = 256;

/// One line of stdin, as the stdin thread hands it to the proxy.
#[derive(Debug, PartialEq, Eq)]
enum Line {
    /// A command (without its line end).
    Text(String),
    /// Longer than [`MAX_LINE_BYTES`]: dropped as it was read.
    TooLong,
    /// Not UTF-8.
    NotUtf8,
}

/// The next line of `input` (`None` at its end), holding at most `max_bytes` of it: the rest of a
/// longer line is consumed and dropped, so an unterminated line of any length takes bounded memory.
/// A trailing `\r` is removed, as `BufRead::lines` does.
fn next_line(input: &mut impl BufRead, max_bytes: usize) -> std::io::Result<Option<Line>> {
    let mut line = Vec::new();
    let mut too_long = false;
    let mut any = false;
    loop {
        let buf = match input.fill_buf() {
            Ok(buf) => buf,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if buf.is_empty() {
            if !any {
                return Ok(None);
            }
            break;
        }
        any = true;
        let (chunk, used, end) = match buf.iter().position(|&b| b == b'\n') {
            Some(i) => (&buf[..i], i + 1, true),
            None => (buf, buf.len(), false),
        };
        if !too_long {
            if line.len() + chunk.len() > max_bytes + 1 {
                // One byte over (a `\r` before the line end) is still decided below.
                too_long = true;
                line = Vec::new();
            } else {
                line.extend_from_slice(chunk);
            }
        }
        input.consume(used);
        if end {
            break;
        }
    }
    if line.last() == Some(&b'\r') {
        line.pop();
    }
    if too_long || line.len() > max_bytes {
        return Ok(Some(Line::TooLong));
    }
    Ok(Some(match String::from_utf8(line) {
        Ok(text) => Line::Text(text),
        Err(_) => Line::NotUtf8,
    }))
}

/// A TCP proxy with latency, jitter and outages, controlled over stdin.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Address to listen on (port 0: any free port; the address is printed).
    #[arg(long, default_value = "127.0.0.1:0")]
    listen: SocketAddr,
    /// Where every connection is forwarded (e.g. the policy server's gRPC port).
    #[arg(long)]
    upstream: SocketAddr,
    /// Added delay each way, ms.
    #[arg(long, default_value_t = 0)]
    latency_ms: u64,
    /// Half-width of the uniform jitter each way, ms.
    #[arg(long, default_value_t = 0)]
    jitter_ms: u64,
    /// Seed of the jitter.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("abp-proxy: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("abp-proxy")
        .build()
        .context("starting the tokio runtime")?;
    runtime.block_on(serve(args))
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

async fn serve(args: Args) -> anyhow::Result<()> {
    let latency = Latency::ms(args.latency_ms, args.jitter_ms);
    let proxy = FaultProxy::start_on(args.listen, args.upstream, latency, args.seed)
        .await
        .with_context(|| format!("listening on {}", args.listen))?;
    say(&format!("listening on {}", proxy.addr()));
    let (tx, mut rx) = mpsc::channel::<Line>(COMMAND_QUEUE);
    // Blocking stdin on its own thread; the end of stdin (or a read error) ends the proxy.
    std::thread::Builder::new()
        .name("abp-proxy-stdin".to_owned())
        .spawn(move || {
            let mut stdin = std::io::stdin().lock();
            while let Ok(Some(line)) = next_line(&mut stdin, MAX_LINE_BYTES) {
                if tx.blocking_send(line).is_err() {
                    break;
                }
            }
        })
        .context("starting the stdin thread")?;
    while let Some(line) = rx.recv().await {
        let line = match line {
            Line::Text(text) => text,
            Line::TooLong => {
                say(&format!(
                    "error: line too long (more than {MAX_LINE_BYTES} bytes)"
                ));
                continue;
            }
            Line::NotUtf8 => {
                say("error: not UTF-8");
                continue;
            }
        };
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            [] => {}
            ["quit"] => break,
            ["outage", state] => {
                let outage = match *state {
                    "freeze" => Outage::Freeze,
                    "drop" => Outage::Drop,
                    "off" => Outage::Off,
                    other => {
                        say(&format!(
                            "error: outage {other}: expected freeze, drop or off"
                        ));
                        continue;
                    }
                };
                proxy.set_outage(outage);
                say(&format!("ok outage {state}"));
            }
            ["latency", base, jitter] => match (base.parse::<u64>(), jitter.parse::<u64>()) {
                (Ok(b), Ok(j)) => {
                    proxy.set_latency(Direction::Upstream, Latency::ms(b, j));
                    proxy.set_latency(Direction::Downstream, Latency::ms(b, j));
                    say(&format!("ok latency {b} {j}"));
                }
                _ => say("error: latency BASE_MS JITTER_MS (whole milliseconds)"),
            },
            ["stats"] => {
                let s = proxy.stats();
                say(&format!(
                    "ok {{\"connections\":{},\"refused\":{},\"bytes_up\":{},\"bytes_down\":{}}}",
                    s.connections.load(Ordering::Relaxed),
                    s.refused.load(Ordering::Relaxed),
                    s.bytes_up.load(Ordering::Relaxed),
                    s.bytes_down.load(Ordering::Relaxed)
                ));
            }
            _ => say(&format!(
                "error: unknown command {line:?} (outage freeze|drop|off, latency BASE JITTER, stats, quit)"
            )),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lines(input: &[u8], max_bytes: usize, capacity: usize) -> Vec<Line> {
        let mut reader = std::io::BufReader::with_capacity(capacity, input);
        let mut out = Vec::new();
        while let Some(line) = next_line(&mut reader, max_bytes).unwrap() {
            out.push(line);
        }
        out
    }

    #[test]
    fn lines_over_the_bound_and_invalid_utf8_are_reported_and_the_next_line_read() {
        let text = |s: &str| Line::Text(s.to_owned());
        let mut input = b"stats\r\n".to_vec();
        input.extend(vec![b'x'; 10_000]);
        input.extend(b"\n\xff\xfe\nquit\n\n12345678\n123456789\nlast");
        // Whatever the buffer size, the same lines come out.
        for capacity in [1, 3, 8, 64, 8192] {
            assert_eq!(
                lines(&input, 8, capacity),
                [
                    text("stats"),
                    Line::TooLong,
                    Line::NotUtf8,
                    text("quit"),
                    text(""),
                    text("12345678"),
                    Line::TooLong,
                    text("last"),
                ],
                "buffer of {capacity} bytes"
            );
        }
        assert_eq!(lines(b"", 8, 8), []);
        assert_eq!(lines(b"12345678\r\n", 8, 2), [text("12345678")]);
    }
}
