//! `abp-loadtest`: many mock robots in one process against policy servers, reporting throughput,
//! latency and failovers, or searching for the largest fleet that holds a round-trip budget.

use abp_loadtest::args::{LoadtestArgs, run_command};
use clap::Parser;

/// `abp-loadtest`: mock robots against ABPolicy servers.
#[derive(Debug, Parser)]
#[command(name = "abp-loadtest", version, about)]
struct Cli {
    #[command(flatten)]
    args: LoadtestArgs,
    /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
    #[arg(long, value_enum, default_value_t)]
    log_format: abp_logging::LogFormat,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    abp_logging::init(cli.log_format, "info");
    match run_command(&cli.args) {
        Ok(code) => code,
        Err(e) => {
            abp_logging::fatal(&format!("abp-loadtest: {}", abp_logging::error_chain(&e)));
            std::process::ExitCode::FAILURE
        }
    }
}
