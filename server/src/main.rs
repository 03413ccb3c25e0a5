//! `abp-server`: the ABPolicy gRPC policy server. See `abp_server` for the parts.

use std::io::IsTerminal as _;

use anyhow::Context as _;
use clap::Parser as _;

use abp_server::app;
use abp_server::config::{Cli, ServerConfig};

/// Log filter when `RUST_LOG` is unset: our info, ONNX Runtime's warnings only.
const DEFAULT_LOG_FILTER: &str = "info,ort=warn";

/// The chain of causes on one line, outermost first, skipping causes the message already quotes.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !line.contains(&text) {
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
    }
    line.replace('\n', " ")
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_LOG_FILTER)),
        )
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: log files and collectors get plain `key=value` lines.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("abp-server: error: {}", one_line(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let config = ServerConfig::from_cli(cli)?;
    let prepared = app::prepare(config)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("abp-io")
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(async {
        let signal = shutdown_signal()?;
        app::serve(prepared, signal)
            .await
            .map_err(anyhow::Error::from)
    })
}

/// Resolves on SIGTERM or SIGINT.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    Ok(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
    })
}
