//! `abp-sim anchor`: CCR anchored to the **measured** joints against CCR anchored to the **commanded**
//! ones (issue 29 item 7), the one experiment only a lagging arm can show. Both worlds' arms trail
//! their command (the kinematic world's simulated servo is a critically damped 4 Hz second-order
//! response; the MuJoCo world's position actuators lag it by about 35 ms), so the executed history
//! the paper refits against is not where the arm is.
//!
//! Each cell is one world and one anchor (`[merge] anchor` of the client's CCR), a served policy in
//! virtual time, async + CCR, on a fixed simulated round trip, every episode's ticks recorded. A cell
//! reports the success rate with its 95 % Wilson interval, the client's boundary jump (commanded and
//! planned), the tracking error and the share of ticks the safety layer limited.
//!
//! Tracking error, per tick k >= 1 and per arm joint (the gripper left out: under physics it stalls
//! on the block by design): `|measured[k] - commanded[k - 1]|`, the distance between where the arm is
//! when tick k reads it and the last command it was given; the RMS and the 95th percentile (nearest
//! rank) are over every (tick, joint) sample of every episode of the cell.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use super::plan::{DEFAULT_SEED, TABLE1_ROUND_TRIP_MS};
use super::report::per_s2;
use crate::eval::{EvalConfig, EvalSummary, run_eval};
use crate::latency::{LatencyModel, RoundTrip};
use crate::plot::GRIPPER_NAME;
use abp_client::merge::ccr::CcrSettings;
use abp_client::merge::{CcrAnchor, MergeSettings};
use abp_world::scene::DYNAMIC_TURNTABLE_RPS;

/// The JSON results in the output folder.
pub const ANCHOR_JSON: &str = "anchor.json";
/// The Markdown table in the output folder.
pub const ANCHOR_MD: &str = "anchor.md";

/// Column prefix of the commanded joints in a tick CSV (`abp_client::recorder::header`).
const COMMAND_PREFIX: &str = "cmd_";
/// Column prefix of the measured joints in a tick CSV.
const MEASURED_PREFIX: &str = "meas_";
/// The percentile of the tracking error reported beside its RMS.
const TRACKING_PERCENTILE: f64 = 0.95;

/// Settings of `abp-sim anchor`.
#[derive(Debug, Clone, clap::Args)]
pub struct AnchorArgs {
    /// Server of the policy (e.g. `abp-server --model models/turntable`).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Worlds to compare in (names of `abp_sim::worlds::WORLDS`), comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = ["kinematic".to_owned(), "mujoco".to_owned()])]
    worlds: Vec<String>,
    /// Episodes per cell (world x anchor).
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// First seed of every cell (the same seeds for both anchors).
    #[arg(long, default_value_t = DEFAULT_SEED)]
    seed: u64,
    /// Turntable speed, rev/s (0.1 = the dynamic task).
    #[arg(long, default_value_t = DYNAMIC_TURNTABLE_RPS)]
    turntable_rps: f64,
    /// Simulated round trip of every request, ms (Table 1's by default).
    #[arg(long, default_value_t = TABLE1_ROUND_TRIP_MS)]
    round_trip_ms: f64,
    /// Output folder: anchor.md, anchor.json, `ticks/<cell>/episode_SEED.csv`.
    #[arg(long, default_value = "out/anchor")]
    out: PathBuf,
}

/// Tracking error of a set of episodes, rad.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TrackingError {
    /// (tick, joint) samples.
    pub samples: usize,
    /// Root mean square of `|measured[k] - commanded[k - 1]|`, rad.
    pub rms_rad: f64,
    /// Its 95th percentile (nearest rank), rad.
    pub p95_rad: f64,
    /// Its largest value, rad.
    pub max_rad: f64,
}

impl TrackingError {
    /// The figures of `errors` (absolute values, rad; NaN figures when empty).
    pub fn of(mut errors: Vec<f64>) -> Self {
        if errors.is_empty() {
            return Self {
                samples: 0,
                rms_rad: f64::NAN,
                p95_rad: f64::NAN,
                max_rad: f64::NAN,
            };
        }
        errors.sort_by(f64::total_cmp);
        let n = errors.len();
        let rank = ((TRACKING_PERCENTILE * n as f64).ceil() as usize).clamp(1, n);
        Self {
            samples: n,
            rms_rad: (errors.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt(),
            p95_rad: errors[rank - 1],
            max_rad: errors[n - 1],
        }
    }
}

/// The per-sample tracking errors of one recorded episode: `|measured[k] - commanded[k - 1]|` for
/// every tick k >= 1 and every joint with both columns other than the gripper, appended to `out`.
///
/// # Errors
/// A file that cannot be read, a CSV without the columns, or a value that is not a number.
pub fn tracking_errors_of_csv(path: &Path, out: &mut Vec<f64>) -> Result<()> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header = reader
        .headers()
        .with_context(|| format!("reading the header of {}", path.display()))?
        .clone();
    let pairs: Vec<(usize, usize)> = header
        .iter()
        .enumerate()
        .filter_map(|(i, h)| h.strip_prefix(COMMAND_PREFIX).map(|name| (name, i)))
        .filter(|(name, _)| *name != GRIPPER_NAME)
        .filter_map(|(name, cmd)| {
            let meas = header
                .iter()
                .position(|h| h.strip_prefix(MEASURED_PREFIX) == Some(name))?;
            Some((cmd, meas))
        })
        .collect();
    if pairs.is_empty() {
        bail!(
            "{}: no joint with both `{COMMAND_PREFIX}` and `{MEASURED_PREFIX}` columns",
            path.display()
        );
    }
    let mut previous: Option<Vec<f64>> = None;
    for (row_index, row) in reader.records().enumerate() {
        let row = row.with_context(|| format!("reading {}", path.display()))?;
        let number = |col: usize| -> Result<f64> {
            let text = row.get(col).unwrap_or_default();
            text.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .with_context(|| {
                    format!(
                        "{} row {}: `{text}` is not a finite number",
                        path.display(),
                        row_index + 2
                    )
                })
        };
        let commanded = pairs
            .iter()
            .map(|&(cmd, _)| number(cmd))
            .collect::<Result<Vec<f64>>>()?;
        if let Some(prev) = &previous {
            for (&(_, meas), last_command) in pairs.iter().zip(prev) {
                out.push((number(meas)? - last_command).abs());
            }
        }
        previous = Some(commanded);
    }
    Ok(())
}

/// What one cell measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorCell {
    /// The world.
    pub world: String,
    /// CCR's anchor.
    pub anchor: CcrAnchor,
    /// Served model and version.
    pub model: String,
    /// Modelled round trip, ms.
    pub round_trip_ms: f64,
    /// Turntable speed, rev/s.
    pub turntable_rps: f64,
    /// First seed.
    pub seed: u64,
    /// The evaluation's figures (success, boundary jumps, limited ticks).
    pub summary: EvalSummary,
    /// Tracking error over every episode.
    pub tracking: TrackingError,
    /// Chunks CCR could not refit (fell back to the prediction), all episodes.
    pub ccr_fallbacks: u64,
    /// Scene time simulated, s.
    pub simulated_s: f64,
    /// Wall time of the cell, s.
    pub wall_s: f64,
}

impl AnchorCell {
    /// The cell's id (`world/anchor`).
    pub fn id(&self) -> String {
        format!("{}/{}", self.world, self.anchor)
    }
}

/// The evaluation settings of one cell.
fn cell_config(args: &AnchorArgs, world: &str, anchor: CcrAnchor) -> Result<EvalConfig> {
    let mut config = EvalConfig::new(&args.server, args.episodes, args.turntable_rps);
    config.world = world.to_owned();
    config.seed = args.seed;
    config.merge = MergeSettings::Ccr(CcrSettings {
        anchor,
        ..CcrSettings::default()
    });
    let round_trip = Duration::try_from_secs_f64(args.round_trip_ms / 1e3)
        .map_err(|e| anyhow::anyhow!("--round-trip-ms {}: {e}", args.round_trip_ms))?;
    config.network = Some(LatencyModel::new(RoundTrip::Fixed(round_trip)));
    Ok(config)
}

/// Runs one cell, its tick CSVs under `ticks_dir`.
async fn run_cell(
    args: &AnchorArgs,
    world: &str,
    anchor: CcrAnchor,
    ticks_dir: &Path,
    on_episode: impl FnMut(&crate::eval::EvalEpisode),
) -> Result<AnchorCell> {
    let config = cell_config(args, world, anchor)?;
    let dir = ticks_dir.join(format!("{world}_{anchor}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let started = Instant::now();
    let report = run_eval(
        &config,
        |_, seed| Some(dir.join(format!("episode_{seed}.csv"))),
        on_episode,
    )
    .await
    .with_context(|| format!("{world}/{anchor}"))?;
    let wall_s = started.elapsed().as_secs_f64();
    let mut errors = Vec::new();
    for path in report.episodes.iter().filter_map(|e| e.ticks_csv.as_ref()) {
        tracking_errors_of_csv(path, &mut errors)?;
    }
    Ok(AnchorCell {
        world: world.to_owned(),
        anchor,
        model: format!(
            "{} {}",
            report.settings.model, report.settings.model_version
        ),
        round_trip_ms: args.round_trip_ms,
        turntable_rps: args.turntable_rps,
        seed: args.seed,
        tracking: TrackingError::of(errors),
        ccr_fallbacks: report.episodes.iter().map(|e| e.run.ccr_fallbacks).sum(),
        simulated_s: report.episodes.iter().map(|e| e.run.duration_s).sum(),
        summary: report.summary,
        wall_s,
    })
}

/// The Markdown table of `cells`, one row each.
pub fn markdown_table(cells: &[AnchorCell]) -> String {
    let mut out = String::from(
        "| world | CCR anchor | success (95 % CI) | boundary jump mean / max (rad/s², commanded) | \
         planned jump mean (rad/s²) | tracking error RMS / p95 (mrad) | limited ticks | CCR fallbacks |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for c in cells {
        let s = &c.summary;
        out.push_str(&format!(
            "| {} | {} | {}/{} ({:.0}-{:.0} %) | {:.2} / {:.2} | {:.2} | {:.2} / {:.2} | {:.1} % | {} |\n",
            c.world,
            c.anchor,
            s.successes,
            s.episodes,
            100.0 * s.success_ci95.0,
            100.0 * s.success_ci95.1,
            per_s2(s.boundary_jump_mean),
            per_s2(s.boundary_jump_max),
            per_s2(s.planned_boundary_jump_mean),
            1e3 * c.tracking.rms_rad,
            1e3 * c.tracking.p95_rad,
            100.0 * s.limited.share(),
            c.ccr_fallbacks,
        ));
    }
    out
}

/// Whether two 95 % intervals overlap (then the runs do not tell the success rates apart).
fn overlap(a: (f64, f64), b: (f64, f64)) -> bool {
    a.0 <= b.1 && b.0 <= a.1
}

/// One line per world comparing its two anchors, measured against commanded.
pub fn comparisons(cells: &[AnchorCell]) -> Vec<String> {
    let mut lines = Vec::new();
    let worlds: Vec<&str> = {
        let mut w: Vec<&str> = cells.iter().map(|c| c.world.as_str()).collect();
        w.dedup();
        w
    };
    for world in worlds {
        let find = |anchor| {
            cells
                .iter()
                .find(|c| c.world == world && c.anchor == anchor)
        };
        let (Some(cmd), Some(meas)) = (find(CcrAnchor::Commanded), find(CcrAnchor::Measured))
        else {
            continue;
        };
        let (a, b) = (&meas.summary, &cmd.summary);
        lines.push(format!(
            "- {world}: measured vs commanded: success {}/{} vs {}/{} ({}); commanded boundary jump \
             mean {:.2} vs {:.2} rad/s²; tracking RMS {:.2} vs {:.2} mrad, p95 {:.2} vs {:.2} mrad; \
             limited ticks {:.1} % vs {:.1} %.",
            a.successes,
            a.episodes,
            b.successes,
            b.episodes,
            if overlap(a.success_ci95, b.success_ci95) {
                "the 95 % intervals overlap: not told apart"
            } else {
                "the 95 % intervals do not overlap"
            },
            per_s2(a.boundary_jump_mean),
            per_s2(b.boundary_jump_mean),
            1e3 * meas.tracking.rms_rad,
            1e3 * cmd.tracking.rms_rad,
            1e3 * meas.tracking.p95_rad,
            1e3 * cmd.tracking.p95_rad,
            100.0 * a.limited.share(),
            100.0 * b.limited.share(),
        ));
    }
    lines
}

/// Runs the command: every world with both anchors, one after the other; prints the table and
/// writes `anchor.md` and `anchor.json` to the output folder.
///
/// # Errors
/// Bad settings, a cell that fails, a tick CSV that cannot be read back, a file that cannot be
/// written, or commands that left a position or velocity limit.
pub fn run(args: &AnchorArgs) -> Result<()> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.worlds.is_empty() {
        bail!("--worlds names no world");
    }
    let known = crate::worlds::world_names();
    if let Some(unknown) = args.worlds.iter().find(|w| !known.contains(&w.as_str())) {
        bail!("--worlds: no world `{unknown}`; the worlds are {known:?}");
    }
    // Settings are checked before anything runs.
    for world in &args.worlds {
        cell_config(args, world, CcrAnchor::Measured)?
            .episode_config()
            .map_err(|e| anyhow::anyhow!(e))?;
    }
    let ticks_dir = args.out.join("ticks");
    std::fs::create_dir_all(&ticks_dir)
        .with_context(|| format!("creating {}", ticks_dir.display()))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("abp-anchor")
        .build()
        .context("starting the tokio runtime")?;
    let started = Instant::now();
    let mut cells = Vec::new();
    for world in &args.worlds {
        for anchor in [CcrAnchor::Commanded, CcrAnchor::Measured] {
            let mut done = 0usize;
            let mut successes = 0usize;
            let cell = runtime.block_on(run_cell(args, world, anchor, &ticks_dir, |e| {
                done += 1;
                successes += usize::from(e.success());
                // Rewritten in place; not a line of its own, so not written in JSON.
                if !abp_logging::is_json() {
                    eprint!("\r  {world}/{anchor}: {successes}/{done} episodes succeeded");
                }
            }))?;
            if !abp_logging::is_json() {
                eprintln!();
            }
            println!(
                "  {}: {}/{} ({:.0}-{:.0} %), {:.0} s simulated in {:.0} s",
                cell.id(),
                cell.summary.successes,
                cell.summary.episodes,
                100.0 * cell.summary.success_ci95.0,
                100.0 * cell.summary.success_ci95.1,
                cell.simulated_s,
                cell.wall_s
            );
            cells.push(cell);
        }
    }
    let model = cells.first().map(|c| c.model.clone()).unwrap_or_default();
    let mut md = format!(
        "## CCR anchored to the measured joints vs the commanded ones\n\n\
         The client's CCR refits each new chunk's first control points against its executed-history \
         ring; `[merge] anchor` (client README) chooses what the ring holds: the joints each tick \
         **commanded** (the default, the paper's CCR) or the joints it **measured** at the tick's start. \
         The arm lags its command (the kinematic world's simulated servo, a critically damped 4 Hz \
         response; the MuJoCo world's position actuators, about 35 ms), so the two differ. Tracking error: \
         `|measured[k] - commanded[k-1]|` over every tick and arm joint (gripper left out), RMS and 95th \
         percentile. Boundary jumps are the client's (second difference at each switch, over the refit \
         joints, rad/s²). Made by `abp-sim anchor --worlds {} --round-trip-ms {} --episodes {}`.\n\n\
         Policy {model}, async + CCR, virtual time, {} ms round trip, turntable {} rev/s, {} episodes a \
         cell from seed {} (the same seeds for both anchors), {:.0} s wall.\n\n",
        args.worlds.join(","),
        args.round_trip_ms,
        args.episodes,
        args.round_trip_ms,
        args.turntable_rps,
        args.episodes,
        args.seed,
        started.elapsed().as_secs_f64()
    );
    md.push_str(&markdown_table(&cells));
    md.push('\n');
    for line in comparisons(&cells) {
        md.push_str(&line);
        md.push('\n');
    }
    println!("\n{md}");
    let json_path = args.out.join(ANCHOR_JSON);
    std::fs::write(&json_path, serde_json::to_string_pretty(&cells)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    let md_path = args.out.join(ANCHOR_MD);
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    println!("anchor: {} and {}", md_path.display(), json_path.display());
    let violations: u64 = cells.iter().map(|c| c.summary.limit_violations).sum();
    if violations > 0 {
        bail!("{violations} commands left a position or velocity limit");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_error_pairs_each_measurement_with_the_previous_command() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ticks.csv");
        // j1 commanded 0.1 k, measured 0.1 k - 0.01 (k >= 1): tick k against command k - 1 is
        // 0.09 every tick. j2 measured exactly the previous command: 0. The gripper (measured -5
        // against 1) is left out.
        let mut text =
            String::from("tick,time_s,cmd_j1,cmd_j2,cmd_gripper,meas_j1,meas_j2,meas_gripper\n");
        for k in 0..4 {
            let cmd = 0.1 * f64::from(k);
            let meas = if k == 0 { 0.0 } else { cmd - 0.01 };
            let meas_j2 = 0.5 * f64::from((k - 1).max(0));
            let cmd_j2 = 0.5 * f64::from(k);
            text.push_str(&format!(
                "{k},{},{cmd},{cmd_j2},1,{meas},{meas_j2},{}\n",
                f64::from(k) / 30.0,
                -5.0
            ));
        }
        std::fs::write(&path, text).unwrap();
        let mut errors = Vec::new();
        tracking_errors_of_csv(&path, &mut errors).unwrap();
        assert_eq!(errors.len(), 6, "3 ticks x 2 joints");
        for pair in errors.chunks(2) {
            assert!((pair[0] - 0.09).abs() < 1e-12, "{errors:?}");
            assert_eq!(pair[1], 0.0);
        }
        let t = TrackingError::of(errors);
        assert_eq!(t.samples, 6);
        // RMS of three 0.09 and three 0: 0.09 / sqrt(2); p95 nearest rank (6th of 6) = 0.09.
        assert!((t.rms_rad - 0.09 / 2f64.sqrt()).abs() < 1e-12);
        assert!((t.p95_rad - 0.09).abs() < 1e-12);
        assert!((t.max_rad - 0.09).abs() < 1e-12);
    }

    #[test]
    fn the_percentile_is_the_nearest_rank() {
        // 1..=100: p95 is the 95th value; RMS sqrt(sum k² / 100) = sqrt(3383.5).
        let t = TrackingError::of((1..=100).map(f64::from).collect());
        assert_eq!(t.p95_rad, 95.0);
        assert!((t.rms_rad - 3383.5f64.sqrt()).abs() < 1e-9);
        let empty = TrackingError::of(Vec::new());
        assert_eq!(empty.samples, 0);
        assert!(empty.rms_rad.is_nan());
    }

    #[test]
    fn a_csv_without_the_columns_or_with_a_bad_number_is_refused_in_one_line() {
        let dir = tempfile::tempdir().unwrap();
        let no_meas = dir.path().join("a.csv");
        std::fs::write(&no_meas, "tick,cmd_j1\n0,0.1\n").unwrap();
        let e = tracking_errors_of_csv(&no_meas, &mut Vec::new()).unwrap_err();
        assert!(e.to_string().contains("no joint with both"), "{e}");
        let nan = dir.path().join("b.csv");
        std::fs::write(&nan, "tick,cmd_j1,meas_j1\n0,0.1,0.1\n1,NaN,0.1\n").unwrap();
        let e = tracking_errors_of_csv(&nan, &mut Vec::new()).unwrap_err();
        assert!(
            e.to_string()
                .contains("row 3: `NaN` is not a finite number"),
            "{e}"
        );
        let missing = dir.path().join("missing.csv");
        assert!(tracking_errors_of_csv(&missing, &mut Vec::new()).is_err());
    }
}
