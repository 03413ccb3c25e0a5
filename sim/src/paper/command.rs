//! The `abp-sim paper` command: plan, run every cell against its policy's server with a progress bar,
//! write `results.json`, the figures and `report.md`, and check the result against the committed one.
//!
//! It exits non-zero when a cell drifted outside the committed 95 % interval (`--compare`), when every
//! episode of a cell ended on a fault, or when any command left a position or velocity limit: a run
//! whose numbers cannot be trusted is loud.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};

use super::drift::compare;
use super::plan::{DEFAULT_SEED, Group, KINEMATIC_WORLD, PlanSettings, Policy, packages_of, plan};
use super::report::write_report;
use super::run::{PaperResults, run_cells};
use super::write_figures;
use abp_world::task::Task;

/// The folder of the kinematic world's figures beside `report.md` (and beside `docs/paper-results.md`).
pub const FIGURES_DIR: &str = "paper-figures";

/// The folder of `world`'s figures beside its report: [`FIGURES_DIR`] for the kinematic world,
/// `paper-figures-<world>` for another, so the two worlds' figures can sit side by side in `docs/`.
pub fn figures_dir(world: &str) -> String {
    if world == KINEMATIC_WORLD {
        FIGURES_DIR.to_owned()
    } else {
        format!("{FIGURES_DIR}-{world}")
    }
}
/// The results file in the output folder.
pub const RESULTS_JSON: &str = "results.json";
/// The report in the output folder.
pub const REPORT_MD: &str = "report.md";

/// Settings of `abp-sim paper`.
#[derive(Debug, clap::Args)]
pub struct PaperArgs {
    /// The server of each model package the plan needs, PACKAGE=URL, the package named by its folder
    /// under models/ (the kinematic world's turntable, turntable-p0, turntable-raw, push, push-raw,
    /// stack, stack-raw; the MuJoCo world's mujoco-lift-vision, mujoco-lift-vision-raw); repeat the
    /// flag.
    #[arg(long = "server", value_parser = parse_server, required = true)]
    servers: Vec<(String, String)>,
    /// Output folder: report.md, results.json, paper-figures/ (paper-figures-WORLD/ in another world),
    /// ticks/.
    #[arg(long, default_value = "out/paper")]
    out: PathBuf,
    /// Episodes of each table cell.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Episodes of each figure point.
    #[arg(long, default_value_t = 100)]
    figure_episodes: usize,
    /// First seed of every cell.
    #[arg(long, default_value_t = DEFAULT_SEED)]
    seed: u64,
    /// Only these groups, comma-separated (table1, table4, fusion, latency, inference-rate).
    #[arg(long, value_delimiter = ',')]
    only: Vec<Group>,
    /// The tasks of Table 1, comma-separated (lift, push, stack).
    #[arg(long, value_delimiter = ',', default_values_t = Task::ALL)]
    tasks: Vec<Task>,
    /// The world every cell runs in (a name of `abp_sim::worlds::WORLDS`); the packages are the
    /// world's (`Policy::package`: `mujoco-lift-vision` and its `-raw` baseline in `mujoco`).
    #[arg(long, default_value = KINEMATIC_WORLD)]
    world: String,
    /// The policies the world has packages of, comma-separated (abpolicy, abpolicy-p0, raw-action):
    /// the cells of the others are left out.
    #[arg(long, value_delimiter = ',', default_values_t = Policy::ALL)]
    policies: Vec<Policy>,
    /// Cells run at once.
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Committed results to check against (docs/paper-results.json): exit non-zero if a cell's
    /// success rate moved outside the committed 95 % interval.
    #[arg(long)]
    compare: Option<PathBuf>,
}

/// `PACKAGE=URL`.
fn parse_server(text: &str) -> Result<(String, String), String> {
    let (name, url) = text
        .split_once('=')
        .ok_or_else(|| format!("`{text}` is not PACKAGE=URL"))?;
    if name.is_empty() || name.contains('/') {
        return Err(format!(
            "`{text}`: the package is its folder name under models/"
        ));
    }
    if url.is_empty() {
        return Err(format!("`{text}` has no URL"));
    }
    Ok((name.to_owned(), url.to_owned()))
}

/// Runs the command.
///
/// # Errors
/// Bad settings, a cell that fails, a file that cannot be written, drift, faults or limit violations.
pub fn run(args: &PaperArgs) -> Result<()> {
    let settings = PlanSettings {
        table_episodes: args.episodes,
        figure_episodes: args.figure_episodes,
        seed: args.seed,
        groups: if args.only.is_empty() {
            Group::ALL.to_vec()
        } else {
            args.only.clone()
        },
        tasks: args.tasks.clone(),
        world: args.world.clone(),
        policies: args.policies.clone(),
    };
    if settings.table_episodes == 0 || settings.figure_episodes == 0 {
        bail!("--episodes and --figure-episodes must be at least 1");
    }
    let worlds = crate::worlds::world_names();
    if !worlds.contains(&args.world.as_str()) {
        bail!(
            "--world: no world `{}`; the worlds are {worlds:?}",
            args.world
        );
    }
    if settings.policies.is_empty() {
        bail!("--policies names no policy");
    }
    let committed: Option<PaperResults> = args
        .compare
        .as_ref()
        .map(|path| {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading the committed results {}", path.display()))?;
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
        })
        .transpose()?;
    let cells = plan(&settings);
    let servers: BTreeMap<String, String> = args.servers.iter().cloned().collect();
    for package in packages_of(&cells) {
        if !servers.contains_key(&package) {
            bail!("the plan needs a server for models/{package}: add --server {package}=URL");
        }
    }
    let figures_name = figures_dir(&args.world);
    let figures_dir = args.out.join(&figures_name);
    let ticks_dir = args.out.join("ticks");
    for dir in [&args.out, &figures_dir, &ticks_dir] {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let total: usize = cells.iter().map(|c| c.episodes).sum();
    println!(
        "paper: {} cells, {total} episodes in virtual time, {} at a time",
        cells.len(),
        args.jobs
    );
    let bar = ProgressBar::new(total as u64);
    if abp_logging::is_json() {
        // Every stderr line is a JSON record in this format; a bar is not one.
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes  {msg}  [{elapsed_precise}, eta {eta}]",
        )
        .context("progress bar template")?,
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("abp-paper")
        .build()
        .context("starting the tokio runtime")?;
    let started = Instant::now();
    let episode_bar = bar.clone();
    let cell_bar = bar.clone();
    let results = runtime
        .block_on(run_cells(
            &cells,
            &servers,
            &ticks_dir,
            args.jobs,
            move |_| episode_bar.inc(1),
            |c| {
                // Printed above the bar on a terminal, as plain lines in a log.
                cell_bar.suspend(|| {
                    println!(
                        "  {}: {}/{} ({:.0}-{:.0} %), {:.0} s simulated in {:.0} s",
                        c.id,
                        c.summary.successes,
                        c.summary.episodes,
                        100.0 * c.summary.success_ci95.0,
                        100.0 * c.summary.success_ci95.1,
                        c.simulated_s,
                        c.wall_s
                    )
                });
                cell_bar.set_message(c.id.clone());
            },
        ))
        .context("paper run")?;
    bar.finish_and_clear();
    let results = PaperResults {
        table_episodes: settings.table_episodes,
        figure_episodes: settings.figure_episodes,
        cells: results,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let json = args.out.join(RESULTS_JSON);
    std::fs::write(&json, serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let figures = write_figures(&results, &figures_dir)?;
    let drift = committed.as_ref().map(|c| compare(&results, c));
    let report = args.out.join(REPORT_MD);
    std::fs::write(
        &report,
        write_report(&results, &figures_name, drift.as_ref()),
    )
    .with_context(|| format!("writing {}", report.display()))?;
    println!(
        "paper: {} cells in {:.0} s; {}, {} and {} figures in {}",
        results.cells.len(),
        results.wall_s,
        report.display(),
        json.display(),
        figures.len(),
        figures_dir.display()
    );
    let faulted: Vec<&str> = results
        .cells
        .iter()
        .filter(|c| c.summary.errors == c.summary.episodes)
        .map(|c| c.id.as_str())
        .collect();
    if !faulted.is_empty() {
        bail!("every episode ended on a fault in {faulted:?} (see the run reports)");
    }
    let violations: u64 = results
        .cells
        .iter()
        .map(|c| c.summary.limit_violations)
        .sum();
    if violations > 0 {
        bail!("{violations} commands left a position or velocity limit");
    }
    if let Some(drift) = drift {
        print!("{drift}");
        let moved = drift.drifted().count();
        if moved > 0 {
            bail!(
                "{moved} cells moved outside the committed 95 % interval ({}); if the change is meant, \
                 rerun without the check to replace them (COMPARE=0 make paper)",
                args.compare
                    .as_ref()
                    .map_or(String::new(), |p| p.display().to_string())
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn servers_parse_as_package_equals_url() {
        assert_eq!(
            parse_server("push-raw=http://127.0.0.1:5").unwrap(),
            ("push-raw".to_owned(), "http://127.0.0.1:5".to_owned())
        );
        assert!(
            parse_server("turntable")
                .unwrap_err()
                .contains("PACKAGE=URL")
        );
        assert!(parse_server("turntable=").unwrap_err().contains("no URL"));
        assert!(
            parse_server("models/push=http://x")
                .unwrap_err()
                .contains("folder name")
        );
    }

    fn args(compare: &std::path::Path, out: &std::path::Path) -> PaperArgs {
        PaperArgs {
            servers: vec![("turntable".to_owned(), "http://127.0.0.1:1".to_owned())],
            out: out.to_owned(),
            episodes: 1,
            figure_episodes: 1,
            seed: DEFAULT_SEED,
            only: vec![Group::Fusion],
            tasks: vec![Task::Lift],
            world: KINEMATIC_WORLD.to_owned(),
            policies: Policy::ALL.to_vec(),
            jobs: 1,
            compare: Some(compare.to_owned()),
        }
    }

    #[test]
    fn a_hostile_committed_results_file_is_refused_before_anything_runs() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        for (name, text) in [
            ("garbage.json", "\u{0}\u{ff} not json".to_owned()),
            ("wrong.json", r#"{"cells": "all of them"}"#.to_owned()),
            (
                "nan.json",
                r#"{"table_episodes": 1, "figure_episodes": 1, "cells": [], "wall_s": NaN}"#
                    .to_owned(),
            ),
            ("deep.json", "[".repeat(100_000)),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, text).unwrap();
            let e = format!("{:#}", run(&args(&path, &out)).unwrap_err());
            assert!(e.contains("parsing") && e.contains(name), "{name}: {e}");
        }
        let missing = dir.path().join("missing.json");
        let e = format!("{:#}", run(&args(&missing, &out)).unwrap_err());
        assert!(e.contains("reading the committed results"), "{e}");
        assert!(!out.exists(), "nothing was written before the check");
    }
}
