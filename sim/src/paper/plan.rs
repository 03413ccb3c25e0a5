//! What `abp-sim paper` runs: the cells of every table and figure, each one evaluation in virtual time
//! (a policy, a task variant, an execution and a merge mode, a simulated network, seeds).
//!
//! The settings of each group, and why:
//! - **Table 1** (and Table 3, computed from the same episodes): the three ways of the paper's Table 1
//!   on each task (lift, push, stack), dynamic and static turntable, round trip 15 ms (the loopback median of the real-time
//!   runs), so the result is about how chunks are executed, not about the network.
//! - **Table 4**, **Figure 3** and **Figure 4** (the lift task): async on the dynamic turntable with a 150 ms round trip,
//!   so that a chunk runs about 4.5 ticks before the next one takes over: the boundaries lie apart and the
//!   history a new chunk must continue is several ticks long. At 15 ms every tick is a boundary.
//! - **Latency** and **inference rate** (beyond the paper): the lift ABPolicy, async and sync, on the
//!   dynamic turntable, against a fixed round trip 0..600 ms, and against the most chunks per second the
//!   policy answers (round trip 15 ms).

use std::fmt;
use std::str::FromStr;

use abp_client::control::ExecutionMode;
use abp_client::merge::fusion::FusionSettings;
use abp_client::merge::{MergeMode, MergeSettings};
use serde::{Deserialize, Serialize};

use abp_world::scene::DYNAMIC_TURNTABLE_RPS;
use abp_world::task::Task;

/// Round trip of Table 1, ms (the loopback median of the real-time runs in the README).
pub const TABLE1_ROUND_TRIP_MS: f64 = 15.0;
/// Round trip of Table 4 and Figures 3 and 4, ms (see the module documentation).
pub const BOUNDARY_ROUND_TRIP_MS: f64 = 150.0;
/// Fusion windows of Figure 4, chunk steps.
pub const FUSION_WINDOWS_STEPS: [f64; 4] = [2.0, 4.0, 8.0, 16.0];
/// Round trips of the latency figure, ms.
pub const LATENCY_SWEEP_MS: [f64; 7] = [0.0, 100.0, 200.0, 300.0, 400.0, 500.0, 600.0];
/// Most chunks per second of the inference-rate figure.
pub const INFERENCE_RATES_HZ: [f64; 7] = [30.0, 15.0, 10.0, 5.0, 3.0, 2.0, 1.0];
/// Episodes of each Figure 3 cell whose ticks are recorded for the boundary profile.
pub const RECORDED_EPISODES: usize = 10;
/// First episode seed (block starts the training recordings never used: they used 0..199, 1000..1199).
pub const DEFAULT_SEED: u64 = 5000;
/// The world `make paper` runs in unless told otherwise (a name of `crate::worlds::WORLDS`).
pub const KINEMATIC_WORLD: &str = "kinematic";

/// A policy `make paper` evaluates: one committed model package, served by its own `abp-server`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// ABPolicy: a cubic B-spline chunk of 8 control points with BiAP history (P = 8), executed with
    /// CCR (`models/turntable`).
    Abpolicy,
    /// The BiAP ablation: the same model trained without history in its targets (P = 0)
    /// (`models/turntable-p0`).
    AbpolicyP0,
    /// The DP-style baseline: the same encoder and flow model on raw action chunks, one action per
    /// step, executed as they come (`models/turntable-raw`).
    RawAction,
}

impl Policy {
    /// The name on the command line (`--server NAME=URL`) and in the results.
    pub fn name(self) -> &'static str {
        match self {
            Self::Abpolicy => "abpolicy",
            Self::AbpolicyP0 => "abpolicy-p0",
            Self::RawAction => "raw-action",
        }
    }

    /// Every policy, in the order of the tables.
    pub const ALL: [Policy; 3] = [Policy::Abpolicy, Policy::AbpolicyP0, Policy::RawAction];

    /// The committed model package of this policy for `task` in `world`, its folder under `models/`.
    /// The kinematic world's packages observe the objects' poses and are named by the task:
    /// `turntable` (the lift task keeps the demo's name), `push`, `stack`; another world's are pixel
    /// policies trained on its own recordings, `<world>-<task>-vision` (`mujoco-lift-vision`).
    /// Either with `-p0` or `-raw` after.
    pub fn package(self, world: &str, task: Task) -> String {
        let suffix = match self {
            Self::Abpolicy => "",
            Self::AbpolicyP0 => "-p0",
            Self::RawAction => "-raw",
        };
        if world == KINEMATIC_WORLD {
            let stem = match task {
                Task::Lift => "turntable",
                Task::Push => "push",
                Task::Stack => "stack",
            };
            format!("{stem}{suffix}")
        } else {
            format!("{world}-{task}-vision{suffix}")
        }
    }
}

impl FromStr for Policy {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|p| p.name()).collect();
                format!("unknown policy `{s}`; the policies are {names:?}")
            })
    }
}

impl fmt::Display for Policy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The table or figure a cell belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Group {
    /// Table 1 (success, completion time) and Table 3 (smoothness) from the same episodes.
    Table1,
    /// Table 4 (BiAP ablation) and Figure 3 (acceleration around boundaries).
    Table4,
    /// Figure 4 (fusion window against CCR).
    Fusion,
    /// Success against round trip.
    Latency,
    /// Success against the policy's inference rate.
    InferenceRate,
}

impl Group {
    /// Every group, in run order.
    pub const ALL: [Group; 5] = [
        Group::Table1,
        Group::Table4,
        Group::Fusion,
        Group::Latency,
        Group::InferenceRate,
    ];

    /// The name on the command line (`--only`) and in the results.
    pub fn name(self) -> &'static str {
        match self {
            Self::Table1 => "table1",
            Self::Table4 => "table4",
            Self::Fusion => "fusion",
            Self::Latency => "latency",
            Self::InferenceRate => "inference-rate",
        }
    }
}

impl FromStr for Group {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|g| g.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|g| g.name()).collect();
                format!("unknown group `{s}`; the groups are {names:?}")
            })
    }
}

/// One evaluation of the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// Unique id, e.g. `table1/dynamic/abpolicy/async/ccr` (the key of the drift check).
    pub id: String,
    /// Its table or figure.
    pub group: Group,
    /// The world the episodes run in (a name of `crate::worlds::WORLDS`).
    pub world: String,
    /// The task.
    pub task: Task,
    /// The policy.
    pub policy: Policy,
    /// Turntable speed, rev/s.
    pub turntable_rps: f64,
    /// Execution mode.
    pub mode: ExecutionMode,
    /// Merge mode and its settings.
    pub merge: MergeSettings,
    /// The simulated network's fixed round trip, ms.
    pub round_trip_ms: f64,
    /// Most chunks per second the policy answers (`None`: as fast as the round trip allows).
    pub inference_rate_hz: Option<f64>,
    /// Episodes (seeds `seed..seed + episodes`).
    pub episodes: usize,
    /// First seed.
    pub seed: u64,
    /// Episodes whose tick CSVs are recorded (Figure 3).
    pub recorded_episodes: usize,
}

impl Cell {
    /// `dynamic` or `static`.
    pub fn variant(&self) -> &'static str {
        if self.turntable_rps == 0.0 {
            "static"
        } else {
            "dynamic"
        }
    }

    /// The model package it evaluates (its folder under `models/`, the key of its server).
    pub fn package(&self) -> String {
        self.policy.package(&self.world, self.task)
    }

    /// The fusion window, for a fusion cell.
    pub fn fusion_window_steps(&self) -> Option<f64> {
        match &self.merge {
            MergeSettings::Fusion(s) => Some(s.window_steps),
            _ => None,
        }
    }
}

/// How many episodes, from which seed, which groups.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanSettings {
    /// Episodes of each table cell (Tables 1, 3, 4; the issue asks for 100).
    pub table_episodes: usize,
    /// Episodes of each figure cell (Figure 4 and the two curves).
    pub figure_episodes: usize,
    /// First seed of every cell (all cells see the same block starts).
    pub seed: u64,
    /// The groups to run (all by default).
    pub groups: Vec<Group>,
    /// The tasks of Table 1 (all by default; the other groups run the lift task).
    pub tasks: Vec<Task>,
    /// The world every cell runs in (the kinematic world by default).
    pub world: String,
    /// The policies the world has packages of (all by default): a cell of another policy is left
    /// out, so a world with only some of the packages runs the comparisons it can make.
    pub policies: Vec<Policy>,
}

impl Default for PlanSettings {
    fn default() -> Self {
        Self {
            table_episodes: 100,
            figure_episodes: 100,
            seed: DEFAULT_SEED,
            groups: Group::ALL.to_vec(),
            tasks: Task::ALL.to_vec(),
            world: KINEMATIC_WORLD.to_owned(),
            policies: Policy::ALL.to_vec(),
        }
    }
}

fn merge_name(merge: &MergeSettings) -> String {
    match merge {
        MergeSettings::Fusion(s) => format!("fusion{}", s.window_steps),
        other => other.mode().as_str().to_owned(),
    }
}

/// The cell `base` with its id and episode count filled in from `settings`.
fn finish(mut cell: Cell, settings: &PlanSettings) -> Cell {
    cell.episodes = match cell.group {
        Group::Table1 | Group::Table4 => settings.table_episodes,
        Group::Fusion | Group::Latency | Group::InferenceRate => settings.figure_episodes,
    };
    cell.seed = settings.seed;
    cell.recorded_episodes = cell.recorded_episodes.min(cell.episodes);
    let mut id = format!(
        "{}/{}/{}/{}/{}/{}",
        cell.group.name(),
        cell.task,
        cell.variant(),
        cell.policy,
        cell.mode.as_str(),
        merge_name(&cell.merge)
    );
    match cell.group {
        Group::Latency => id.push_str(&format!("/{}ms", cell.round_trip_ms)),
        Group::InferenceRate => {
            id.push_str(&format!("/{}hz", cell.inference_rate_hz.unwrap_or(0.0)));
        }
        _ => {}
    }
    cell.id = id;
    cell
}

/// Builds the cells of `settings` (in run order, ids unique).
pub fn plan(settings: &PlanSettings) -> Vec<Cell> {
    let ccr = MergeSettings::defaults_for(MergeMode::Ccr);
    let raw = MergeSettings::defaults_for(MergeMode::Raw);
    // Every group varies this: ABPolicy async + CCR on the dynamic lift task.
    let base = |group: Group, round_trip_ms: f64| Cell {
        id: String::new(),
        group,
        world: settings.world.clone(),
        task: Task::Lift,
        policy: Policy::Abpolicy,
        turntable_rps: DYNAMIC_TURNTABLE_RPS,
        mode: ExecutionMode::Async,
        merge: ccr.clone(),
        round_trip_ms,
        inference_rate_hz: None,
        episodes: 0,
        seed: 0,
        recorded_episodes: 0,
    };
    let mut cells = Vec::new();
    for &group in &settings.groups {
        match group {
            Group::Table1 => {
                for &task in &settings.tasks {
                    for turntable_rps in [DYNAMIC_TURNTABLE_RPS, 0.0] {
                        for (policy, mode, merge) in [
                            (Policy::RawAction, ExecutionMode::Sync, &raw),
                            (Policy::Abpolicy, ExecutionMode::Sync, &ccr),
                            (Policy::Abpolicy, ExecutionMode::Async, &ccr),
                        ] {
                            cells.push(Cell {
                                task,
                                policy,
                                turntable_rps,
                                mode,
                                merge: merge.clone(),
                                ..base(group, TABLE1_ROUND_TRIP_MS)
                            });
                        }
                    }
                }
            }
            Group::Table4 => {
                for policy in [Policy::AbpolicyP0, Policy::Abpolicy] {
                    for merge in [&raw, &ccr] {
                        cells.push(Cell {
                            policy,
                            merge: merge.clone(),
                            recorded_episodes: RECORDED_EPISODES,
                            ..base(group, BOUNDARY_ROUND_TRIP_MS)
                        });
                    }
                }
            }
            Group::Fusion => {
                for window_steps in FUSION_WINDOWS_STEPS {
                    cells.push(Cell {
                        merge: MergeSettings::Fusion(FusionSettings { window_steps }),
                        ..base(group, BOUNDARY_ROUND_TRIP_MS)
                    });
                }
                cells.push(base(group, BOUNDARY_ROUND_TRIP_MS));
            }
            Group::Latency => {
                for mode in [ExecutionMode::Async, ExecutionMode::Sync] {
                    for ms in LATENCY_SWEEP_MS {
                        cells.push(Cell {
                            mode,
                            ..base(group, ms)
                        });
                    }
                }
            }
            Group::InferenceRate => {
                for mode in [ExecutionMode::Async, ExecutionMode::Sync] {
                    for hz in INFERENCE_RATES_HZ {
                        cells.push(Cell {
                            mode,
                            inference_rate_hz: Some(hz),
                            ..base(group, TABLE1_ROUND_TRIP_MS)
                        });
                    }
                }
            }
        }
    }
    cells
        .into_iter()
        .filter(|c| settings.policies.contains(&c.policy))
        .map(|c| finish(c, settings))
        .collect()
}

/// The model packages `cells` need, each once, in name order.
pub fn packages_of(cells: &[Cell]) -> Vec<String> {
    let mut names: Vec<String> = cells.iter().map(Cell::package).collect();
    names.sort_unstable();
    names.dedup();
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_full_plan_has_every_cell_once() {
        let cells = plan(&PlanSettings::default());
        // Table 1: 3 tasks x 2 variants x 3 ways; Table 4: 2 policies x 2 merges; fusion: 4 windows + CCR;
        // latency and inference rate: 2 modes x 7 points each.
        assert_eq!(cells.len(), 18 + 4 + 5 + 14 + 14);
        let mut ids: Vec<&str> = cells.iter().map(|c| c.id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), cells.len(), "ids are unique");
        assert!(ids.contains(&"table1/stack/static/raw-action/sync/raw"));
        assert!(ids.contains(&"table4/lift/dynamic/abpolicy-p0/async/ccr"));
        assert!(ids.contains(&"fusion/lift/dynamic/abpolicy/async/fusion16"));
        assert!(ids.contains(&"latency/lift/dynamic/abpolicy/sync/ccr/600ms"));
        assert!(ids.contains(&"inference-rate/lift/dynamic/abpolicy/async/ccr/1hz"));
        let episodes = |g: Group| cells.iter().find(|c| c.group == g).unwrap().episodes;
        assert_eq!(episodes(Group::Table1), 100);
        assert_eq!(episodes(Group::Latency), 100);
        assert!(cells.iter().all(|c| c.seed == DEFAULT_SEED));
        assert_eq!(
            cells.iter().map(|c| c.recorded_episodes).sum::<usize>(),
            4 * RECORDED_EPISODES
        );
        assert_eq!(
            packages_of(&cells),
            [
                "push",
                "push-raw",
                "stack",
                "stack-raw",
                "turntable",
                "turntable-p0",
                "turntable-raw"
            ]
        );
    }

    #[test]
    fn a_subset_of_groups_plans_only_those() {
        let settings = PlanSettings {
            table_episodes: 3,
            figure_episodes: 2,
            groups: vec![Group::Fusion],
            ..PlanSettings::default()
        };
        let cells = plan(&settings);
        assert_eq!(cells.len(), 5);
        assert!(
            cells
                .iter()
                .all(|c| c.episodes == 2 && c.policy == Policy::Abpolicy)
        );
        assert_eq!(
            cells
                .iter()
                .filter_map(Cell::fusion_window_steps)
                .collect::<Vec<_>>(),
            FUSION_WINDOWS_STEPS
        );
    }

    #[test]
    fn names_parse_back_and_unknown_names_are_refused() {
        for g in Group::ALL {
            assert_eq!(g.name().parse::<Group>(), Ok(g));
        }
        for p in Policy::ALL {
            assert_eq!(p.name().parse::<Policy>(), Ok(p));
        }
        assert_eq!(
            Policy::AbpolicyP0.package(KINEMATIC_WORLD, Task::Lift),
            "turntable-p0"
        );
        assert_eq!(
            Policy::RawAction.package(KINEMATIC_WORLD, Task::Stack),
            "stack-raw"
        );
        assert_eq!(
            Policy::RawAction.package("mujoco", Task::Lift),
            "mujoco-lift-vision-raw"
        );
        assert!("table2".parse::<Group>().unwrap_err().contains("table4"));
        assert!("dp".parse::<Policy>().unwrap_err().contains("raw-action"));
    }

    #[test]
    fn a_world_with_some_packages_plans_the_cells_it_can_run() {
        // The MuJoCo world's run (scripts/paper.sh, WORLD=mujoco): the lift task, ABPolicy and the
        // raw-action baseline, no P = 0 ablation.
        let settings = PlanSettings {
            groups: vec![Group::Table1, Group::Table4],
            tasks: vec![Task::Lift],
            world: "mujoco".to_owned(),
            policies: vec![Policy::Abpolicy, Policy::RawAction],
            ..PlanSettings::default()
        };
        let cells = plan(&settings);
        // Table 1: 2 variants x 3 ways; Table 4: ABPolicy before and after refitting.
        assert_eq!(cells.len(), 6 + 2);
        assert!(cells.iter().all(|c| c.world == "mujoco"));
        assert!(cells.iter().all(|c| c.policy != Policy::AbpolicyP0));
        assert_eq!(
            packages_of(&cells),
            ["mujoco-lift-vision", "mujoco-lift-vision-raw"]
        );
        assert_eq!(
            cells.iter().map(|c| c.recorded_episodes).sum::<usize>(),
            2 * RECORDED_EPISODES
        );
    }
}
