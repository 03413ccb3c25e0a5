//! `abp-repr`: the paper's Table 2 (representation accuracy) and Table 3 (smoothness) on real data.
//!
//! `abp-repr --data DIR [--cols A:B] [--chunk 40] [--ctrl 8] [--stride S | --samples K --seed X] [--json]`
//! reads `DIR/episode_*_action.npy` (or `.csv` with a header row; `frame_index` and `timestamp` columns
//! are ignored), cuts chunks of `--chunk` steps from the action columns `A..B` (half-open, after dropping
//! the index columns), and scores each representation of `abp_spline::repr` on them. Progress and the
//! summary go to stderr; the table (or the JSON object) to stdout.

mod dataset;

use std::path::PathBuf;
use std::time::Instant;

use abp_spline::DEFAULT_DEGREE;
use abp_spline::repr::{
    MethodScore, QUANTIZATION_BINS, ReprConfig, ReprReport, Smoothness, UniformQuantizer,
    evaluate_representations,
};
use anyhow::{Context, Result, bail, ensure};
use clap::Parser;
use nalgebra::DMatrix;
use serde::Serialize;
use tracing::info;

use dataset::{ChunkSelection, load_episodes, select_chunks};

/// Default control rate of the bundled data (LeRobot recorder at 30 Hz).
const DEFAULT_RATE_HZ: f64 = 30.0;

/// Reproduces the paper's representation accuracy (Table 2) and smoothness (Table 3) tables.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Log line format on stderr: `text` (colour only on a terminal) or `json` (one object a line).
    #[arg(long, value_enum, default_value_t)]
    log_format: abp_logging::LogFormat,
    /// Directory of episode_*_action.npy or episode_*_action.csv files.
    #[arg(long)]
    data: PathBuf,
    /// Action columns A:B (half-open, zero-based, after dropping frame_index/timestamp); default all.
    #[arg(long, value_parser = parse_cols)]
    cols: Option<(usize, usize)>,
    /// Steps per chunk T.
    #[arg(long, default_value_t = 40)]
    chunk: usize,
    /// Control points per chunk N.
    #[arg(long, default_value_t = 8)]
    ctrl: usize,
    /// Evaluate every chunk starting at a multiple of S in every episode [default: the chunk length].
    #[arg(long, conflicts_with = "samples")]
    stride: Option<usize>,
    /// Evaluate K chunks drawn uniformly at random (with replacement) instead of striding.
    #[arg(long)]
    samples: Option<usize>,
    /// Seed for --samples.
    #[arg(long, requires = "samples", default_value_t = 0)]
    seed: u64,
    /// Spline degree.
    #[arg(long, default_value_t = DEFAULT_DEGREE)]
    degree: usize,
    /// Control rate of the data in Hz (accelerations are reported in units/s²).
    #[arg(long, default_value_t = DEFAULT_RATE_HZ)]
    rate_hz: f64,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
}

fn parse_cols(text: &str) -> Result<(usize, usize), String> {
    let (a, b) = text
        .split_once(':')
        .ok_or_else(|| format!("expected A:B, got {text:?}"))?;
    let a: usize = a
        .trim()
        .parse()
        .map_err(|_| format!("bad start column {a:?}"))?;
    let b: usize = b
        .trim()
        .parse()
        .map_err(|_| format!("bad end column {b:?}"))?;
    if a >= b {
        return Err(format!("empty column range {a}:{b}"));
    }
    Ok((a, b))
}

#[derive(Serialize)]
struct JsonScore {
    mean_err: f64,
    snr_db: f64,
}

#[derive(Serialize)]
struct JsonMethods {
    bins256: JsonScore,
    dct8: JsonScore,
    bspline_discrete: JsonScore,
    bspline: JsonScore,
}

#[derive(Serialize)]
struct JsonSmoothness {
    zcr: f64,
    acc_p95: f64,
}

#[derive(Serialize)]
struct JsonSmoothnessTable {
    raw: JsonSmoothness,
    bspline: JsonSmoothness,
}

#[derive(Serialize)]
struct JsonReport {
    chunks: usize,
    methods: JsonMethods,
    smoothness: JsonSmoothnessTable,
}

impl From<MethodScore> for JsonScore {
    fn from(s: MethodScore) -> Self {
        Self {
            mean_err: s.mean_abs_error,
            snr_db: s.snr_db,
        }
    }
}

impl From<Smoothness> for JsonSmoothness {
    fn from(s: Smoothness) -> Self {
        Self {
            zcr: s.zcr,
            acc_p95: s.acc_p95,
        }
    }
}

impl From<&ReprReport> for JsonReport {
    fn from(r: &ReprReport) -> Self {
        Self {
            chunks: r.chunks,
            methods: JsonMethods {
                bins256: r.bins256.into(),
                dct8: r.dct8.into(),
                bspline_discrete: r.bspline_discrete.into(),
                bspline: r.bspline.into(),
            },
            smoothness: JsonSmoothnessTable {
                raw: r.raw_smoothness.into(),
                bspline: r.bspline_smoothness.into(),
            },
        }
    }
}

fn print_tables(report: &ReprReport, args: &Args, cols: (usize, usize)) {
    println!(
        "Representation accuracy (paper Table 2): {} chunks of {} steps, columns {}:{} ({} dims), \
         {} control points, degree {}",
        report.chunks,
        args.chunk,
        cols.0,
        cols.1,
        cols.1 - cols.0,
        args.ctrl,
        args.degree
    );
    println!("| method           | mean abs err | SNR (dB) |");
    println!("|------------------|--------------|----------|");
    for (name, score) in [
        ("bins256", report.bins256),
        ("dct8", report.dct8),
        ("bspline_discrete", report.bspline_discrete),
        ("bspline", report.bspline),
    ] {
        println!(
            "| {name:<16} | {:>12.6} | {:>8.2} |",
            score.mean_abs_error, score.snr_db
        );
    }
    println!();
    println!("Smoothness (paper Table 3) at {} Hz:", args.rate_hz);
    println!("| trajectory | velocity ZCR | p95 |acc| (units/s²) |");
    println!("|------------|--------------|----------------------|");
    for (name, s) in [
        ("raw", report.raw_smoothness),
        ("bspline", report.bspline_smoothness),
    ] {
        println!("| {name:<10} | {:>12.4} | {:>20.4} |", s.zcr, s.acc_p95);
    }
}

fn run(args: &Args) -> Result<()> {
    let started = Instant::now();
    ensure!(
        args.chunk >= 3,
        "--chunk {} is too short (need at least 3 steps)",
        args.chunk
    );
    ensure!(
        args.rate_hz.is_finite() && args.rate_hz > 0.0,
        "--rate-hz {} must be positive",
        args.rate_hz
    );
    if args.stride == Some(0) {
        bail!("--stride must be at least 1");
    }
    if args.samples == Some(0) {
        bail!("--samples must be at least 1");
    }
    let episodes = load_episodes(&args.data)?;
    let total_cols = episodes.first().map_or(0, |e| e.actions.ncols());
    let steps: usize = episodes.iter().map(|e| e.actions.nrows()).sum();
    let cols = args.cols.unwrap_or((0, total_cols));
    ensure!(
        cols.1 <= total_cols,
        "--cols {}:{} is out of range: the episodes have {total_cols} action columns",
        cols.0,
        cols.1
    );
    info!(
        episodes = episodes.len(),
        steps,
        columns = total_cols,
        dir = %args.data.display(),
        "loaded episodes"
    );
    let width = cols.1 - cols.0;
    let actions: Vec<DMatrix<f64>> = episodes
        .iter()
        .map(|e| e.actions.columns(cols.0, width).into_owned())
        .collect();

    let selection = match args.samples {
        Some(samples) => ChunkSelection::Random {
            samples,
            seed: args.seed,
        },
        None => ChunkSelection::Stride(args.stride.unwrap_or(args.chunk)),
    };
    let lengths: Vec<usize> = actions.iter().map(|a| a.nrows()).collect();
    let positions = select_chunks(&lengths, args.chunk, selection);
    ensure!(
        !positions.is_empty(),
        "no chunk of {} steps fits in any episode (longest has {} steps)",
        args.chunk,
        lengths.iter().max().copied().unwrap_or(0)
    );
    info!(chunks = positions.len(), ?selection, "evaluating chunks");
    let chunks: Vec<DMatrix<f64>> = positions
        .iter()
        .map(|&(e, start)| actions[e].rows(start, args.chunk).into_owned())
        .collect();

    let action_range = UniformQuantizer::from_data(&actions, QUANTIZATION_BINS)
        .context("computing the dataset's action range")?;
    let config = ReprConfig {
        degree: args.degree,
        num_control_points: args.ctrl,
        chunk_len: args.chunk,
        rate_hz: args.rate_hz,
    };
    let report = evaluate_representations(&chunks, &action_range, &config)
        .context("evaluating the representations")?;

    if args.json {
        let json = serde_json::to_string_pretty(&JsonReport::from(&report))
            .context("serializing the report")?;
        println!("{json}");
    } else {
        print_tables(&report, args, cols);
    }
    info!(
        chunks = report.chunks,
        episodes = episodes.len(),
        elapsed_ms = started.elapsed().as_millis() as u64,
        "done: bspline mean_err {:.3e}, SNR {:.2} dB",
        report.bspline.mean_abs_error,
        report.bspline.snr_db
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    abp_logging::init(args.log_format, "info");
    match run(&args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            abp_logging::fatal(&format!(
                "abp-repr: {}",
                abp_logging::error_chain(e.as_ref())
            ));
            std::process::ExitCode::FAILURE
        }
    }
}
