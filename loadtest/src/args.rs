//! The flags of `abp-loadtest` (the TLS and token flags are `abp-client run`'s own), and the command
//! itself: resolve the flags, start the runtime, show progress, print the table, write the JSON.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use clap::Args;

use super::report::{CapacityStep, LoadReport};
use super::scrape::MetricsUrl;
use super::snapshot::Snapshot;
use super::{
    DEFAULT_WARMUP, LiveView, LoadConfig, MAX_ROBOTS, SnapshotSink, find_capacity,
    run_load_with_snapshots,
};
use abp_client::ClientError;
use abp_client::link::extras::{Extras, parse_named, parse_values};
use abp_client::link::transport_flags::TransportArgs;
use abp_client::merge::MergeMode;
use abp_client::session::DEFAULT_STARTUP_TIMEOUT;

/// Default run length of one load test (or of each capacity step), s.
pub const DEFAULT_DURATION_S: f64 = 10.0;
/// Default period of `--snapshots`, s.
pub const DEFAULT_SNAPSHOT_EVERY_S: f64 = 10.0;
/// Default largest robot count `--find-capacity` tries.
pub const DEFAULT_MAX_ROBOTS: usize = 1024;

/// Flags of `abp-loadtest`.
#[derive(Debug, Clone, Args)]
pub struct LoadtestArgs {
    /// Policy servers: comma-separated URLs (a host name is expanded to all its addresses).
    #[arg(long)]
    pub server: String,
    /// Mock robots (with --find-capacity: the first count tried).
    #[arg(long, default_value_t = 8)]
    pub robots: usize,
    /// Length of the measured window, s, after the ramp and the warm-up (with --find-capacity: of
    /// each step).
    #[arg(long = "duration", default_value_t = DEFAULT_DURATION_S)]
    pub duration_s: f64,
    /// Time between the ramp's end and the measured window, s (sessions up, first chunks in).
    #[arg(long = "warmup", default_value_t = DEFAULT_WARMUP.as_secs_f64())]
    pub warmup_s: f64,
    /// The server's Prometheus endpoint (`http://HOST:PORT[/metrics]` or `HOST:PORT`), read at the
    /// window's start and end for the server's CPU use; without it the CPU is reported as unknown.
    #[arg(long)]
    pub metrics: Option<String>,
    /// Tick rate of every robot, Hz.
    #[arg(long = "rate", default_value_t = abp_client::config::DEFAULT_RATE_HZ)]
    pub rate_hz: f64,
    /// Start the robots evenly over this many seconds (0: all within one tick period).
    #[arg(long = "ramp", default_value_t = 0.0)]
    pub ramp_s: f64,
    /// How each chunk takes over.
    #[arg(long, value_enum, default_value_t = MergeMode::Ccr)]
    pub merge: MergeMode,
    /// Goal sent as the model's `goal` extra (default: a fixed reachable pose).
    #[arg(long, allow_hyphen_values = true)]
    pub goal: Option<String>,
    /// Any extra tensor: NAME=V,V,...; repeatable (missing extras are zeros).
    #[arg(long = "extra", allow_hyphen_values = true)]
    pub extra: Vec<String>,
    /// Camera frames of a model with cameras: `generated` (deterministic, different per robot and
    /// frame, encoded once up front) or a replay directory of .jpg/.png files (`DIR/<camera>/` when it
    /// exists, else `DIR`), resized to the spec's camera size.
    #[arg(long, default_value = "generated")]
    pub frames: super::frames::FramesArg,
    /// How the frames go on the wire: JPEG (the client's default, quality 90) or raw RGB8 (no decode
    /// on the server; a JPEG run minus an RGB8 run is the decode's cost).
    #[arg(long, value_enum, default_value_t = super::frames::FrameEncoding::Jpeg)]
    pub frame_encoding: super::frames::FrameEncoding,
    /// Write the report (or the capacity search) to this JSON file.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Append a JSON line of the robots' counters (requests, responses, abandoned, in flight, breaks,
    /// timeouts, starved ticks, errors) and of the round trips since the previous line to this file
    /// every --snapshot-every seconds (a single run only).
    #[arg(long)]
    pub snapshots: Option<PathBuf>,
    /// Period of --snapshots, s.
    #[arg(long = "snapshot-every", default_value_t = DEFAULT_SNAPSHOT_EVERY_S)]
    pub snapshot_every_s: f64,
    /// Ramp the robot count until a run no longer holds (99 % of the demanded requests served within
    /// the budget, no robot starved longer than one chunk); report the largest that holds.
    #[arg(long)]
    pub find_capacity: bool,
    /// Round-trip budget, ms (default: (H - 1) / rate / 2 from the served spec: a chunk lasts two
    /// round trips with one request in flight).
    #[arg(long)]
    pub budget_ms: Option<f64>,
    /// Largest robot count --find-capacity tries.
    #[arg(long, default_value_t = DEFAULT_MAX_ROBOTS)]
    pub max_robots: usize,
    /// How long to wait for the servers at start-up, s.
    #[arg(long = "startup-timeout", default_value_t = DEFAULT_STARTUP_TIMEOUT.as_secs_f64())]
    pub startup_timeout_s: f64,
    /// TLS and token.
    #[command(flatten)]
    pub transport: TransportArgs,
    /// Server-advised pacing.
    #[command(flatten)]
    pub pacing: crate::pacing::PacingArgs,
}

fn seconds(what: &str, s: f64) -> Result<Duration, ClientError> {
    Duration::try_from_secs_f64(s).map_err(|_| {
        ClientError::Config(format!(
            "{what} = {s} must be a non-negative number of seconds"
        ))
    })
}

impl LoadtestArgs {
    /// The run settings.
    ///
    /// # Errors
    /// [`ClientError::Config`] naming the bad flag.
    pub fn config(&self) -> Result<LoadConfig, ClientError> {
        let mut extras = Extras::new();
        for text in &self.extra {
            let (name, values) =
                parse_named(text).map_err(|e| ClientError::Config(format!("--extra: {e}")))?;
            extras.insert(name, values);
        }
        if let Some(goal) = &self.goal {
            let values =
                parse_values(goal).map_err(|e| ClientError::Config(format!("--goal: {e}")))?;
            extras.insert(abp_client::config::GOAL_EXTRA.to_owned(), values);
        }
        let budget = match self.budget_ms {
            Some(ms) if ms.is_finite() && ms > 0.0 => Some(Duration::from_secs_f64(ms / 1e3)),
            Some(ms) => return Err(ClientError::Config(format!("--budget-ms {ms} must be > 0"))),
            None => None,
        };
        if self.robots == 0 || self.robots > MAX_ROBOTS {
            return Err(ClientError::Config(format!(
                "--robots must be 1..={MAX_ROBOTS}"
            )));
        }
        Ok(LoadConfig {
            robots: self.robots,
            duration: seconds("--duration", self.duration_s)?,
            rate_hz: self.rate_hz,
            ramp: seconds("--ramp", self.ramp_s)?,
            merge: self.merge,
            pacing: self.pacing.settings(self.rate_hz)?,
            extras,
            budget,
            startup_timeout: seconds("--startup-timeout", self.startup_timeout_s)?,
            warmup: seconds("--warmup", self.warmup_s)?,
            metrics: self
                .metrics
                .as_deref()
                .map(MetricsUrl::parse)
                .transpose()
                .map_err(|e| ClientError::Config(format!("--metrics: {e}")))?,
            frames: self.frames.clone(),
            frame_encoding: self.frame_encoding,
        })
    }
}

/// Why the command failed.
#[derive(Debug, thiserror::Error)]
pub enum LoadtestError {
    /// The run could not start.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The runtime, the report file or the snapshot file failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done (`writing PATH`).
        what: String,
        /// The OS's (or, for a snapshot line, the encoder's) cause.
        #[source]
        source: std::io::Error,
    },
    /// The report could not be encoded.
    #[error("encoding the report: {0}")]
    Encode(#[source] serde_json::Error),
}

fn progress_bar() -> indicatif::ProgressBar {
    // In JSON every stderr line is a record; a bar is not one.
    if !std::io::stderr().is_terminal() || abp_logging::is_json() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(1000);
    if let Ok(style) = indicatif::ProgressStyle::with_template("{bar:30} {msg}") {
        bar.set_style(style);
    }
    bar
}

fn show(bar: &indicatif::ProgressBar, v: &LiveView) {
    bar.set_position((1000.0 * v.elapsed_s / v.total_s.max(1e-9)).min(1000.0) as u64);
    bar.set_message(format!(
        "{:5.1}/{:.0} s {} robots {:4} up {:4}  requests {:7}  rtt p99 {:7.1} ms  errors {}  failovers {}  starved {}",
        v.elapsed_s, v.total_s, if v.measuring { "measuring" } else { "warming up" }, v.robots_started, v.connected, v.requests, v.round_trip_p99_ms, v.errors, v.failovers, v.starved_ticks
    ));
}

/// Runs `abp-loadtest`: exit status 0 when the run held (or the capacity search finished), 1
/// when a single run did not hold.
///
/// # Errors
/// [`LoadtestError`] if the run could not start or the report could not be written.
pub fn run_command(args: &LoadtestArgs) -> Result<std::process::ExitCode, LoadtestError> {
    let config = args.config()?;
    let servers = Arc::new(args.transport.pool(&args.server)?);
    // Every core: the robots' links decode, merge (CCR) and tick on these workers.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("abp-loadtest")
        .build()
        .map_err(|source| LoadtestError::Io {
            what: "starting the tokio runtime".to_owned(),
            source,
        })?;
    let bar = progress_bar();
    let mut on_progress = |v: &LiveView| show(&bar, v);
    let (json, held) = if args.find_capacity {
        let capacity = runtime.block_on(find_capacity(
            servers,
            &config,
            args.max_robots,
            &mut on_progress,
            |s: &CapacityStep| {
                let line = s.line();
                // A hidden bar (stderr is not a terminal) prints nothing.
                if bar.is_hidden() {
                    abp_logging::operator_line(abp_logging::LineKind::Status, &line);
                } else {
                    bar.println(line);
                }
            },
        ))?;
        bar.finish_and_clear();
        if let Some(best) = &capacity.best {
            println!("{}", best.table());
        }
        println!("{}", capacity.steps_table());
        let first_limit = match (capacity.first_limit, capacity.first_limit_at_robots) {
            (Some(limit), Some(n)) => {
                format!("; first limit reached: {} at {n} robots", limit.name())
            }
            _ => String::new(),
        };
        println!(
            "capacity: {} robots served at {} % or more of their {} Hz demand within {:.1} ms{}{}",
            capacity.capacity_robots,
            super::rule::MIN_SERVED_PERCENT,
            config.pacing.demand_hz(config.rate_hz),
            capacity.budget_ms,
            first_limit,
            if capacity.capped {
                " (the largest count tried; raise --max-robots)"
            } else {
                ""
            }
        );
        (serde_json::to_string_pretty(&capacity), true)
    } else {
        let mut writer = match &args.snapshots {
            Some(path) => Some(std::io::BufWriter::new(
                std::fs::File::create(path).map_err(|source| LoadtestError::Io {
                    what: format!("creating {}", path.display()),
                    source,
                })?,
            )),
            None => None,
        };
        let every = seconds("--snapshot-every", args.snapshot_every_s)?;
        if writer.is_some() && every.is_zero() {
            return Err(ClientError::Config("--snapshot-every must be > 0".to_owned()).into());
        }
        let mut write_error: Option<std::io::Error> = None;
        let mut on_snapshot = |s: &Snapshot| {
            if let Some(w) = writer.as_mut() {
                let written = serde_json::to_string(s)
                    .map_err(std::io::Error::from)
                    .and_then(|line| writeln!(w, "{line}"))
                    .and_then(|()| w.flush());
                if let Err(e) = written {
                    write_error.get_or_insert(e);
                }
            }
        };
        let sink = args
            .snapshots
            .is_some()
            .then_some((every, &mut on_snapshot as SnapshotSink<'_>));
        let report: LoadReport = runtime.block_on(run_load_with_snapshots(
            servers,
            &config,
            &mut on_progress,
            async {},
            sink,
        ))?;
        if let (Some(path), Some(e)) = (&args.snapshots, write_error) {
            return Err(LoadtestError::Io {
                what: format!("writing {}", path.display()),
                source: e,
            });
        }
        bar.finish_and_clear();
        println!("{}", report.table());
        (serde_json::to_string_pretty(&report), report.holds)
    };
    if let Some(path) = &args.report {
        let json = json.map_err(LoadtestError::Encode)?;
        std::fs::write(path, json).map_err(|source| LoadtestError::Io {
            what: format!("writing {}", path.display()),
            source,
        })?;
        abp_logging::operator_line(
            abp_logging::LineKind::Report,
            &format!("abp-loadtest: report written to {}", path.display()),
        );
    }
    Ok(if held {
        std::process::ExitCode::SUCCESS
    } else {
        abp_logging::fatal("abp-loadtest: the run did not hold (the table above says which limit)");
        std::process::ExitCode::FAILURE
    })
}
