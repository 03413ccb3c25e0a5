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
    let (tx, mut rx) = mpsc::channel::<String>(COMMAND_QUEUE);
    // Blocking stdin on its own thread; the end of stdin ends the proxy.
    std::thread::Builder::new()
        .name("abp-proxy-stdin".to_owned())
        .spawn(move || {
            for line in std::io::stdin().lock().lines() {
                let Ok(line) = line else { break };
                if tx.blocking_send(line).is_err() {
                    break;
                }
            }
        })
        .context("starting the stdin thread")?;
    while let Some(line) = rx.recv().await {
        if line.len() > MAX_LINE_BYTES {
            say("error: command too long");
            continue;
        }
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
