//! `abp-sim`: the turntable simulator's command line.
//!
//! - `abp-sim record --episodes N --out DIR [--turntable-rps 0.1] [--seed S] [--rate 30]` runs N
//!   scripted-expert episodes and writes them in the recording format `train/` reads (`meta.json` plus
//!   `episode_NNNNNN.csv`; see `abp_client::turntable::recording`).
//! - `abp-sim expert --episodes N [...]` only runs and scores the expert.
//!
//! Both show a progress bar and end with the success rate and completion times.

use std::path::PathBuf;
use std::process::ExitCode;

use abp_client::robot::RobotProfile;
use abp_client::turntable::episode::{
    DEFAULT_RATE_HZ, EPISODE_TIMEOUT_S, EpisodeConfig, EpisodeReport, Summary, run_expert_episode,
};
use abp_client::turntable::recording::{RecordingError, RecordingMeta, RecordingWriter};
use abp_client::turntable::scene::DYNAMIC_TURNTABLE_RPS;
use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

/// Progress bar layout.
const PROGRESS_TEMPLATE: &str =
    "{bar:40} {pos}/{len} episodes  {msg}  [{elapsed_precise}, eta {eta}]";

#[derive(Debug, Parser)]
#[command(
    name = "abp-sim",
    version,
    about = "Turntable simulator: record or evaluate scripted-expert episodes"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run expert episodes and write them for train/ (meta.json + episode_*.csv).
    Record(RecordArgs),
    /// Run expert episodes and print the success rate and completion times only.
    Expert(TaskArgs),
}

#[derive(Debug, Args)]
struct TaskArgs {
    /// Number of episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Turntable speed in revolutions per second (0.1 = the dynamic task, 0 = static).
    #[arg(long, default_value_t = DYNAMIC_TURNTABLE_RPS)]
    turntable_rps: f64,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Control rate, Hz.
    #[arg(long, default_value_t = DEFAULT_RATE_HZ)]
    rate: f64,
    /// Episode timeout, seconds.
    #[arg(long, default_value_t = EPISODE_TIMEOUT_S)]
    timeout_s: f64,
}

#[derive(Debug, Args)]
struct RecordArgs {
    #[command(flatten)]
    task: TaskArgs,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Write failed episodes too (by default only successes are recorded).
    #[arg(long)]
    keep_failures: bool,
    /// Replace episode files already in the output directory.
    #[arg(long)]
    overwrite: bool,
}

impl TaskArgs {
    fn config(&self) -> Result<EpisodeConfig> {
        let mut config = EpisodeConfig::with_rps(self.turntable_rps);
        config.rate_hz = self.rate;
        config.timeout_s = self.timeout_s;
        config.validate().context("invalid task settings")?;
        if self.episodes == 0 {
            bail!("--episodes must be at least 1");
        }
        Ok(config)
    }
}

fn progress_bar(len: usize) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    if let Ok(style) = ProgressStyle::with_template(PROGRESS_TEMPLATE) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// Runs the episodes of `task`, calling `sink` with each outcome; returns every episode's report.
fn run(
    task: &TaskArgs,
    config: &EpisodeConfig,
    mut sink: impl FnMut(&abp_client::turntable::episode::EpisodeOutcome) -> Result<()>,
) -> Result<Vec<EpisodeReport>> {
    let bar = progress_bar(task.episodes);
    let mut reports = Vec::with_capacity(task.episodes);
    for i in 0..task.episodes {
        let seed = task.seed.wrapping_add(i as u64);
        let outcome =
            run_expert_episode(config, seed).with_context(|| format!("episode seed {seed}"))?;
        if !outcome.report.success() {
            tracing::warn!(seed, end = ?outcome.report.end, "expert episode failed");
        }
        sink(&outcome)?;
        reports.push(outcome.report);
        let successes = reports.iter().filter(|r| r.success()).count();
        bar.set_message(format!("success {successes}/{}", reports.len()));
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(reports)
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run_cli(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One line: the error and its causes.
            eprintln!("abp-sim: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn run_cli(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Expert(task) => {
            let config = task.config()?;
            let reports = run(&task, &config, |_| Ok(()))?;
            println!(
                "expert on the turntable at {} rev/s, {} Hz",
                task.turntable_rps, task.rate
            );
            println!("{}", Summary::of(&reports));
        }
        Command::Record(args) => {
            let config = args.task.config()?;
            let names = RobotProfile::piper().joint_names;
            let meta = RecordingMeta::new(&config, &names, args.task.seed, args.keep_failures);
            let mut writer = RecordingWriter::create(&args.out, meta, args.overwrite).map_err(
                |err| match err {
                    RecordingError::NotEmpty(_) => {
                        anyhow!("{err} (--overwrite replaces them)")
                    }
                    other => anyhow::Error::new(other).context("cannot start the recording"),
                },
            )?;
            let keep_failures = args.keep_failures;
            let reports = run(&args.task, &config, |outcome| {
                if keep_failures || outcome.report.success() {
                    writer.write_episode(outcome)?;
                }
                Ok(())
            })?;
            let written = writer.written();
            let summary = Summary::of(&reports);
            let dir = writer.finish(summary.clone())?;
            println!(
                "recorded {written} episodes to {} (turntable {} rev/s, {} Hz)",
                dir.display(),
                args.task.turntable_rps,
                args.task.rate
            );
            println!("{summary}");
            if written == 0 {
                bail!("no episode was recorded: the expert failed every episode");
            }
        }
    }
    Ok(())
}
