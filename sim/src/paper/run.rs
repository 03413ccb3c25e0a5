//! Running the plan: each cell is one virtual-time evaluation against the server of its policy; cells
//! run `jobs` at a time (each on its own seeds, so the order they finish in changes nothing), and the
//! results are gathered in plan order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::task::JoinSet;

use super::boundary::{BoundaryProfile, PROFILE_HALF_WINDOW_TICKS, boundary_profile};
use super::plan::{Cell, Group, KINEMATIC_WORLD, Policy};
use crate::eval::{EvalConfig, EvalEpisode, EvalError, EvalSummary, run_eval};
use crate::latency::{LatencyModel, RoundTrip};
use crate::plot::{GRIPPER_NAME, TickSeries};
use abp_world::task::Task;

/// What one cell measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    /// The cell's id.
    pub id: String,
    /// Its table or figure.
    pub group: Group,
    /// The world the episodes ran in (results from before worlds were named ran in the kinematic one).
    #[serde(default = "kinematic_world")]
    pub world: String,
    /// The task.
    pub task: Task,
    /// The policy.
    pub policy: Policy,
    /// Served model name and version.
    pub model: String,
    /// Served model version.
    pub model_version: String,
    /// `dynamic` or `static`.
    pub variant: String,
    /// Turntable speed, rev/s.
    pub turntable_rps: f64,
    /// Execution mode.
    pub mode: String,
    /// Merge mode.
    pub merge: String,
    /// Fusion window, chunk steps (fusion cells).
    pub fusion_window_steps: Option<f64>,
    /// Modelled round trip, ms.
    pub round_trip_ms: f64,
    /// Most chunks per second (inference-rate cells).
    pub inference_rate_hz: Option<f64>,
    /// First seed.
    pub seed: u64,
    /// The evaluation's figures.
    pub summary: EvalSummary,
    /// Acceleration around the boundaries of the recorded episodes (Figure 3 cells).
    pub boundary: Option<BoundaryProfile>,
    /// Scene time simulated, s.
    pub simulated_s: f64,
    /// Wall time the cell took, s (the only figure that depends on the machine).
    pub wall_s: f64,
}

/// The world of a result that names none.
fn kinematic_world() -> String {
    KINEMATIC_WORLD.to_owned()
}

/// Everything a paper run measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PaperResults {
    /// Episodes of each table cell.
    pub table_episodes: usize,
    /// Episodes of each figure cell.
    pub figure_episodes: usize,
    /// Every cell, in plan order.
    pub cells: Vec<CellResult>,
    /// Wall time of the run, s.
    pub wall_s: f64,
}

impl PaperResults {
    /// The cell with `id`.
    pub fn cell(&self, id: &str) -> Option<&CellResult> {
        self.cells.iter().find(|c| c.id == id)
    }
}

/// Where the tick CSVs of `cell` go under `ticks_dir`.
fn ticks_dir_of(ticks_dir: &Path, cell: &Cell) -> PathBuf {
    ticks_dir.join(cell.id.replace('/', "_"))
}

/// The evaluation settings of `cell` against `server`.
///
/// # Errors
/// [`EvalError::Config`] for a round trip or rate the simulated network cannot model.
pub fn eval_config(cell: &Cell, server: &str) -> Result<EvalConfig, EvalError> {
    let mut config = EvalConfig::new(server, cell.episodes, cell.turntable_rps);
    config.world.clone_from(&cell.world);
    config.task = cell.task;
    config.seed = cell.seed;
    config.mode = cell.mode;
    config.merge = cell.merge.clone();
    let round_trip = Duration::try_from_secs_f64(cell.round_trip_ms / 1e3).map_err(|e| {
        EvalError::Config(format!(
            "{}: round trip {} ms: {e}",
            cell.id, cell.round_trip_ms
        ))
    })?;
    config.network = Some(LatencyModel::new(RoundTrip::Fixed(round_trip)));
    config.request_interval = match cell.inference_rate_hz {
        Some(hz) if hz.is_finite() && hz > 0.0 => Some(Duration::from_secs_f64(1.0 / hz)),
        Some(hz) => {
            return Err(EvalError::Config(format!(
                "{}: inference rate {hz} Hz must be a positive number",
                cell.id
            )));
        }
        None => None,
    };
    Ok(config)
}

/// Runs one cell; `on_episode` sees each finished episode.
///
/// # Errors
/// As [`run_eval`]; [`EvalError::Config`] if a recorded tick CSV cannot be read back.
pub async fn run_cell(
    cell: &Cell,
    server: &str,
    ticks_dir: &Path,
    on_episode: impl FnMut(&EvalEpisode),
) -> Result<CellResult, EvalError> {
    let config = eval_config(cell, server)?;
    let dir = ticks_dir_of(ticks_dir, cell);
    if cell.recorded_episodes > 0 {
        std::fs::create_dir_all(&dir)
            .map_err(|e| EvalError::Config(format!("creating {}: {e}", dir.display())))?;
    }
    let recorded = cell.recorded_episodes;
    let started = Instant::now();
    let report = run_eval(
        &config,
        |i, seed| (i < recorded).then(|| dir.join(format!("episode_{seed}.csv"))),
        on_episode,
    )
    .await?;
    let wall_s = started.elapsed().as_secs_f64();
    let boundary = if recorded > 0 {
        let mut runs = Vec::with_capacity(recorded);
        for path in report.episodes.iter().filter_map(|e| e.ticks_csv.as_ref()) {
            runs.push(TickSeries::from_csv(path).map_err(|e| EvalError::Config(e.to_string()))?);
        }
        let dims: Vec<String> = runs
            .first()
            .map(|r| {
                r.commanded
                    .iter()
                    .map(|(n, _)| n.clone())
                    .filter(|n| n != GRIPPER_NAME)
                    .collect()
            })
            .unwrap_or_default();
        let dims: Vec<&str> = dims.iter().map(String::as_str).collect();
        Some(boundary_profile(
            &runs,
            &dims,
            config.rate_hz,
            PROFILE_HALF_WINDOW_TICKS,
        ))
    } else {
        None
    };
    Ok(CellResult {
        id: cell.id.clone(),
        group: cell.group,
        world: cell.world.clone(),
        task: cell.task,
        policy: cell.policy,
        model: report.settings.model.clone(),
        model_version: report.settings.model_version.clone(),
        variant: cell.variant().to_owned(),
        turntable_rps: cell.turntable_rps,
        mode: cell.mode.as_str().to_owned(),
        merge: cell.merge.mode().as_str().to_owned(),
        fusion_window_steps: cell.fusion_window_steps(),
        round_trip_ms: cell.round_trip_ms,
        inference_rate_hz: cell.inference_rate_hz,
        seed: cell.seed,
        simulated_s: report.episodes.iter().map(|e| e.run.duration_s).sum(),
        summary: report.summary,
        boundary,
        wall_s,
    })
}

/// Runs every cell against the server of its model package in `servers` (package name to URL), `jobs`
/// cells at a time; `on_episode`
/// sees each finished episode (any cell), `on_cell` each finished cell. The results are in plan order.
///
/// # Errors
/// [`EvalError::Config`] for a package without a server or `jobs` of 0; the first failing cell's error.
pub async fn run_cells(
    cells: &[Cell],
    servers: &BTreeMap<String, String>,
    ticks_dir: &Path,
    jobs: usize,
    on_episode: impl FnMut(&EvalEpisode) + Clone + Send + 'static,
    mut on_cell: impl FnMut(&CellResult),
) -> Result<Vec<CellResult>, EvalError> {
    if jobs == 0 {
        return Err(EvalError::Config("jobs must be at least 1".to_owned()));
    }
    for cell in cells {
        let package = cell.package();
        if !servers.contains_key(&package) {
            return Err(EvalError::Config(format!(
                "cell {} needs a server for models/{package} (--server {package}=URL)",
                cell.id
            )));
        }
    }
    let mut results: Vec<Option<CellResult>> = vec![None; cells.len()];
    let mut running = JoinSet::new();
    let mut next = 0;
    loop {
        while running.len() < jobs && next < cells.len() {
            let cell = cells[next].clone();
            let server = servers[&cell.package()].clone();
            let dir = ticks_dir.to_owned();
            let on_episode = on_episode.clone();
            let index = next;
            running.spawn(async move {
                let result = run_cell(&cell, &server, &dir, on_episode).await;
                (index, result)
            });
            next += 1;
        }
        let Some(joined) = running.join_next().await else {
            break;
        };
        let (index, result) =
            joined.map_err(|e| EvalError::Config(format!("a cell's task failed: {e}")))?;
        let result = result?;
        on_cell(&result);
        results[index] = Some(result);
    }
    Ok(results.into_iter().flatten().collect())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::confidence::{Z_95, wilson_interval};

    /// A table-1 cell result named `id` with `successes` of `episodes` and every other figure empty.
    pub(crate) fn result_with(id: &str, successes: usize, episodes: usize) -> CellResult {
        let mut summary = EvalSummary::of(&[]);
        summary.episodes = episodes;
        summary.successes = successes;
        summary.success_rate = successes as f64 / episodes as f64;
        summary.success_ci95 = wilson_interval(successes, episodes, Z_95).unwrap();
        summary.round_trip_p50_ms = 15.0;
        CellResult {
            id: id.to_owned(),
            group: Group::Table1,
            world: KINEMATIC_WORLD.to_owned(),
            task: Task::Lift,
            policy: Policy::Abpolicy,
            model: "turntable".to_owned(),
            model_version: "0.1.0".to_owned(),
            variant: "dynamic".to_owned(),
            turntable_rps: 0.1,
            mode: "async".to_owned(),
            merge: "ccr".to_owned(),
            fusion_window_steps: None,
            round_trip_ms: 15.0,
            inference_rate_hz: None,
            seed: 5000,
            summary,
            boundary: None,
            simulated_s: 1.0,
            wall_s: 1.0,
        }
    }

    #[test]
    fn results_survive_a_round_trip_through_json() {
        let results = PaperResults {
            table_episodes: 100,
            figure_episodes: 40,
            cells: vec![result_with("a", 3, 4)],
            wall_s: 2.0,
        };
        // Exact, floats included (serde_json's float_roundtrip).
        let text = serde_json::to_string(&results).unwrap();
        let back: PaperResults = serde_json::from_str(&text).unwrap();
        assert_eq!(back, results);
    }

    #[test]
    fn a_result_that_names_no_world_ran_in_the_kinematic_one() {
        // docs/paper-results.json was written before cells named their world; the drift check reads it.
        let mut value = serde_json::to_value(result_with("a", 3, 4)).unwrap();
        value.as_object_mut().unwrap().remove("world");
        let back: CellResult = serde_json::from_value(value).unwrap();
        assert_eq!(back.world, "kinematic");
    }

    #[test]
    fn a_cell_without_its_server_is_refused_before_anything_runs() {
        let cells = super::super::plan::plan(&super::super::plan::PlanSettings {
            groups: vec![Group::Table4],
            ..Default::default()
        });
        let servers = BTreeMap::from([("turntable".to_owned(), "http://127.0.0.1:1".to_owned())]);
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let e = rt
            .block_on(run_cells(
                &cells,
                &servers,
                Path::new("."),
                1,
                |_| {},
                |_| {},
            ))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("needs a server for models/turntable-p0 (--server turntable-p0=URL)"),
            "{e}"
        );
    }
}
