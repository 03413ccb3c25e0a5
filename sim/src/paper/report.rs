//! `report.md` of a paper run: every table with its 95 % intervals, the figures, and for each result how
//! it compares with the paper's claim, decided from the numbers (so a regenerated report says honestly
//! where a claim does not reproduce here).
//!
//! The paper's claims are checked as the paper states them (direction and rough size); this repository
//! does not hold the paper's own numbers, so the report compares with the claims, not with its digits.
//! A success claim "A beats B" holds when A's 95 % interval lies above B's, is "in the claimed direction,
//! within noise" when A's rate is higher but the intervals overlap, a tie when equal, and does not
//! reproduce otherwise.

use std::collections::BTreeMap;
use std::fmt::Write;

use super::drift::Drift;
use super::plan::{
    BOUNDARY_ROUND_TRIP_MS, FUSION_WINDOWS_STEPS, Group, KINEMATIC_WORLD, Policy,
    RECORDED_EPISODES, TABLE1_ROUND_TRIP_MS,
};
use super::run::{CellResult, PaperResults};
use crate::limited::LIMITED_SHARE_GOAL;
use abp_world::episode::DEFAULT_RATE_HZ;
use abp_world::task::Task;

/// File names of the figures, in the figure folder.
pub const FIGURE3_PNG: &str = "fig3_boundary_acceleration.png";
/// Figure 4.
pub const FIGURE4_PNG: &str = "fig4_fusion_window.png";
/// Success against round trip.
pub const LATENCY_PNG: &str = "success_vs_round_trip.png";
/// Success against inference rate.
pub const INFERENCE_RATE_PNG: &str = "success_vs_inference_rate.png";

/// The joints, the dimensions of the smoothness tables.
const JOINTS: [&str; 6] = ["j1", "j2", "j3", "j4", "j5", "j6"];

/// Rad/tick² to rad/s² at the control rate.
pub(crate) fn per_s2(per_tick2: f64) -> f64 {
    per_tick2 * DEFAULT_RATE_HZ * DEFAULT_RATE_HZ
}

/// `s/n (lo-hi %)`.
fn success(c: &CellResult) -> String {
    let s = &c.summary;
    format!(
        "{}/{} ({:.0}–{:.0} %)",
        s.successes,
        s.episodes,
        100.0 * s.success_ci95.0,
        100.0 * s.success_ci95.1
    )
}

/// `collisions / timeouts` (and faults, if any).
fn failures(c: &CellResult) -> String {
    let s = &c.summary;
    if s.errors > 0 {
        format!("{} / {} (+{} faults)", s.collisions, s.timeouts, s.errors)
    } else {
        format!("{} / {}", s.collisions, s.timeouts)
    }
}

fn rate(c: &CellResult) -> f64 {
    c.summary.successes as f64 / c.summary.episodes.max(1) as f64
}

/// The verdict on "`a` succeeds more often than `b`".
pub fn verdict_more_success(a: &CellResult, b: &CellResult) -> &'static str {
    let (ra, rb) = (rate(a), rate(b));
    if a.summary.success_ci95.0 > b.summary.success_ci95.1 {
        "holds (the 95 % intervals are apart)"
    } else if ra > rb {
        "in the claimed direction, within noise (the intervals overlap)"
    } else if ra == rb {
        "a tie here"
    } else if b.summary.success_ci95.0 > a.summary.success_ci95.1 {
        "does not reproduce: reversed here, intervals apart"
    } else {
        "does not reproduce here (reversed, within noise)"
    }
}

/// The verdict on "`lower` is below `higher`" for a figure without an interval, with the ratio.
pub fn verdict_lower(lower: f64, higher: f64) -> String {
    if !(lower.is_finite() && higher.is_finite()) {
        "not measured".to_owned()
    } else if lower < higher {
        format!(
            "holds ({:.2}x lower)",
            higher / lower.max(f64::MIN_POSITIVE)
        )
    } else if lower == higher {
        "a tie here".to_owned()
    } else {
        format!(
            "does not reproduce here ({:.2}x higher)",
            lower / higher.max(f64::MIN_POSITIVE)
        )
    }
}

fn mean_over_joints(map: &BTreeMap<String, f64>) -> f64 {
    let values: Vec<f64> = JOINTS.iter().filter_map(|j| map.get(*j).copied()).collect();
    if values.is_empty() {
        f64::NAN
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    }
}

fn joints_row(map: &BTreeMap<String, f64>, digits: usize) -> String {
    JOINTS
        .iter()
        .map(|j| {
            map.get(*j)
                .map_or("–".to_owned(), |v| format!("{v:.digits$}"))
        })
        .collect::<Vec<_>>()
        .join(" | ")
}

fn method_name(c: &CellResult) -> String {
    match (c.policy, c.merge.as_str()) {
        (Policy::RawAction, _) => format!("DP-style raw actions, {}", c.mode),
        (Policy::Abpolicy, "ccr") => format!("ABPolicy, {} + CCR", c.mode),
        (Policy::AbpolicyP0, "ccr") => format!("ABPolicy P = 0, {} + CCR", c.mode),
        (p, m) => format!("{p}, {} + {m}", c.mode),
    }
}

/// The share of ticks the client's safety layer limited, `12.3 %` ([`crate::limited`]); `–` for a
/// cell without ticks counted (results written before the share was reported).
fn limited(c: &CellResult) -> String {
    if c.summary.limited.ticks == 0 {
        "–".to_owned()
    } else {
        format!("{:.1} %", 100.0 * c.summary.limited.share())
    }
}

/// Under a Table 3 claim: whether the safety layer shaped the two runs it compares. Above the goal
/// ([`LIMITED_SHARE_GOAL`]) the figures are read on the limiter's output as much as on the policies'.
fn limiter_caveat(a: &CellResult, b: &CellResult) -> String {
    if a.summary.limited.ticks == 0 || b.summary.limited.ticks == 0 {
        return "  How often the safety layer limited these runs was not measured.".to_owned();
    }
    let (sa, sb) = (a.summary.limited.share(), b.summary.limited.share());
    let over = sa >= LIMITED_SHARE_GOAL || sb >= LIMITED_SHARE_GOAL;
    format!(
        "  The safety layer limited {} and {} of their ticks: {}.",
        limited(a),
        limited(b),
        if over {
            format!(
                "at or over the {:.0} % goal, so these figures describe the limiter's output as much as \
                 the policies'",
                100.0 * LIMITED_SHARE_GOAL
            )
        } else {
            "under the goal, so the figures are the policies' own".to_owned()
        }
    )
}

fn secs(v: Option<f64>) -> String {
    v.map_or("–".to_owned(), |s| format!("{s:.2} s"))
}

/// The kinematic world's introduction: how the numbers were made and its policies.
fn write_kinematic_intro(out: &mut String, r: &PaperResults) {
    let _ = writeln!(
        out,
        "# The paper's closed-loop results in simulation (`make paper`)\n\n\
         Every number below was measured by `make paper` (`scripts/paper.sh`, which runs `abp-sim paper`) in \
         **virtual time**: the turntable, the simulated Piper, the client's control loop and the network run \
         on a simulated clock, while each request is answered by the real `abp-server` on the committed \
         model package (sim/README.md, \"Real time or virtual time\"). Same settings, same numbers: the run \
         is deterministic. {} episodes per table cell, {} per figure point, seeds from {} (block starts the \
         training data never used). The interval after each success count is its 95 % Wilson interval. \
         Tasks (15 s each): *lift* the block 5 cm off the turntable, *push* it into a 3 cm target zone on \
         the platform, *stack* it on a second block; dynamic = 0.1 rev/s, static = still, the objects drawn \
         in the paper's 20 x 20 cm region (lift: on its 3-8 cm ring of the turntable). Table 4 and the \
         figures run the lift task. This run took {:.0} s of wall time. The same experiments where \
         physics is real (the MuJoCo world) are in `docs/paper-results-mujoco.md`.\n",
        r.table_episodes,
        r.figure_episodes,
        r.cells.first().map_or(0, |c| c.seed),
        r.wall_s
    );
    let _ = writeln!(
        out,
        "The policies (each package's README has its training command and time):\n\n\
         | policy | package | chunk | trained on |\n|---|---|---|---|\n\
         | ABPolicy | `models/turntable`, `models/push`, `models/stack` | cubic B-spline, 8 control points, P = 8 history + H = 32 steps (BiAP) | 400 expert episodes of the task (200 dynamic, 200 static), joint state + the objects' poses |\n\
         | ABPolicy P = 0 | `models/turntable-p0` | the same, no history in the targets (P = 0, H = 32) | the same episodes, config, seed |\n\
         | DP-style raw actions | `models/turntable-raw`, `models/push-raw`, `models/stack-raw` | 40 raw actions (a degree-1 spline with one point per step), P = 8 + H = 32 | the same episodes, config, seed |\n\n\
         All three share the encoder, the flow-matching DiT, the data and the schedule; they differ only in the \
         chunk's representation. The raw-action policy runs its chunks as they come (`--merge raw`): no \
         refitting.\n"
    );
}

/// The introduction of a run in another world (the MuJoCo world's pixel policies, `make paper
/// WORLD=mujoco`): how the numbers were made there and its policies.
fn write_world_intro(out: &mut String, r: &PaperResults, world: &str) {
    let _ = writeln!(
        out,
        "# The paper's closed-loop results where physics is real: the `{world}` world (`make paper WORLD={world}`)\n\n\
         Every number below was measured by `make paper WORLD={world}` (`scripts/paper.sh`, which runs \
         `abp-sim paper --world {world}`) in **virtual time**: the physics (the simulated Piper's position \
         actuators, the block a free body held by friction, the turntable a driven hinge), the client's control \
         loop, its camera path and the network run on a simulated clock, while each request is answered by the \
         real `abp-server` on the committed model package. Same settings, same numbers: the run is \
         deterministic. {} episodes per table cell, seeds from {} (block starts the training recordings \
         never used). The interval after each success count is its 95 % Wilson interval. The lift task \
         (15 s): the block 5 cm off the turntable; dynamic = 0.1 rev/s, static = still. This run took {:.0} s \
         of wall time. The kinematic world's tables are in `docs/paper-results.md`.\n",
        r.table_episodes,
        r.cells.first().map_or(0, |c| c.seed),
        r.wall_s
    );
    let package = |policy: Policy| {
        r.cells
            .iter()
            .find(|c| c.policy == policy)
            .map_or("–".to_owned(), |c| {
                format!("`models/{}`", policy.package(world, c.task))
            })
    };
    let _ = writeln!(
        out,
        "The policies (each package's README has its training command and time): pixel policies, the two \
         96 x 96 cameras (front, side) and the joint state only, no object pose.\n\n\
         | policy | package | chunk | trained on |\n|---|---|---|---|\n\
         | ABPolicy | {} | cubic B-spline, 8 control points, P = 8 history + H = 32 steps (BiAP) | the scripted expert's lifts in this world, with both cameras (the package's README says which) |\n\
         | DP-style raw actions | {} | 40 raw actions (a degree-1 spline with one point per step), P = 8 + H = 32 | the same episodes, config, seed |\n\n\
         Both share the camera encoder, the flow-matching DiT, the data and the schedule; they differ only in \
         the chunk's representation. The raw-action policy runs its chunks as they come (`--merge raw`): no \
         refitting. No P = 0 ablation was trained for this world, so Table 4 has the BiAP row only.\n",
        package(Policy::Abpolicy),
        package(Policy::RawAction)
    );
}

/// Writes the report of `results`; figures are linked as `figures/<name>`, `drift` (if compared)
/// closes it.
pub fn write_report(results: &PaperResults, figures: &str, drift: Option<&Drift>) -> String {
    let mut out = String::new();
    let r = results;
    let cells = |g: Group| r.cells.iter().filter(move |c| c.group == g);
    let find = |id: &str| r.cell(id);
    let world = r
        .cells
        .first()
        .map_or(KINEMATIC_WORLD, |c| c.world.as_str());
    if world == KINEMATIC_WORLD {
        write_kinematic_intro(&mut out, r);
    } else {
        write_world_intro(&mut out, r, world);
    }

    if cells(Group::Table1).next().is_some() {
        // Table 1.
        let _ = writeln!(
            out,
            "## Table 1: success and completion time\n\nRound trip {TABLE1_ROUND_TRIP_MS} ms (the loopback \
             median of the real-time runs). Sync executes 16 steps (half the horizon) and then waits for the next \
             chunk; async keeps moving and switches to each chunk when it arrives. *Limited*: the share of ticks \
             whose command the client's safety layer changed (a guard should rarely act; the goal is under 5 %).\n\n\
             | task | turntable | method | success | failures: collision / timeout | completion time mean / p95 | chunk switches | sync waits (ticks) | limited |\n|---|---|---|---|---|---|---|---|---|"
        );
        for c in cells(Group::Table1) {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} / {} | {} | {} | {} |",
                c.task,
                c.variant,
                method_name(c),
                success(c),
                failures(c),
                secs(c.summary.completion_time_mean_s),
                secs(c.summary.completion_time_p95_s),
                c.summary.chunk_switches,
                c.summary.sync_wait_ticks,
                limited(c)
            );
        }
        let mut tasks: Vec<Task> = cells(Group::Table1).map(|c| c.task).collect();
        tasks.dedup();
        let t1 = |task: Task, variant: &str, policy: &str, mode: &str, merge: &str| {
            find(&format!("table1/{task}/{variant}/{policy}/{mode}/{merge}"))
        };
        let mut claims = String::new();
        for &task in &tasks {
            if let (Some(a), Some(s)) = (
                t1(task, "dynamic", "abpolicy", "async", "ccr"),
                t1(task, "dynamic", "abpolicy", "sync", "ccr"),
            ) {
                let _ = writeln!(
                    claims,
                    "- {task}: *async beats sync on the moving table* (the paper's main claim): {} vs {}: {}.",
                    success(a),
                    success(s),
                    verdict_more_success(a, s)
                );
            }
            for variant in ["dynamic", "static"] {
                if let (Some(a), Some(d)) = (
                    t1(task, variant, "abpolicy", "sync", "ccr"),
                    t1(task, variant, "raw-action", "sync", "raw"),
                ) {
                    let _ = writeln!(
                        claims,
                        "- {task}: *ABPolicy beats the DP-style baseline, both sync* ({variant}): {} vs {}: {}.",
                        success(a),
                        success(d),
                        verdict_more_success(a, d)
                    );
                }
            }
            if let (Some(a), Some(s)) = (
                t1(task, "static", "abpolicy", "async", "ccr"),
                t1(task, "static", "abpolicy", "sync", "ccr"),
            ) {
                let _ = writeln!(
                    claims,
                    "- {task}: *async finishes the static task sooner*: completion time {} async vs {} sync: {}.",
                    secs(a.summary.completion_time_mean_s),
                    secs(s.summary.completion_time_mean_s),
                    verdict_lower(
                        a.summary.completion_time_mean_s.unwrap_or(f64::NAN),
                        s.summary.completion_time_mean_s.unwrap_or(f64::NAN)
                    )
                );
            }
        }
        if !claims.is_empty() {
            let _ = writeln!(out, "\nAgainst the paper:\n\n{claims}");
        }

        // Table 3.
        let _ = writeln!(
            out,
            "## Table 3 in closed loop: smoothness of the executed trajectories\n\nThe commanded joint \
             trajectories of the Table 1 episodes (after the safety layer): velocity zero-crossing rate \
             (share of ticks at which a joint's velocity changes sign) and 95th percentile |acceleration| \
             (rad/s²), mean over episodes, per joint. *Limited*: the share of those ticks the safety layer \
             changed; where it is high, the figures describe the limiter (its 5 rad/s² acceleration bound) \
             more than the policy.\n\n\
             | task | turntable | method | ZCR j1 | j2 | j3 | j4 | j5 | j6 | mean | p95 \\|a\\| j1 | j2 | j3 | j4 | j5 | j6 | mean | limited |\n\
             |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for c in cells(Group::Table1) {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {:.3} | {} | {:.2} | {} |",
                c.task,
                c.variant,
                method_name(c),
                joints_row(&c.summary.velocity_zcr, 3),
                mean_over_joints(&c.summary.velocity_zcr),
                joints_row(&c.summary.acceleration_p95, 2),
                mean_over_joints(&c.summary.acceleration_p95),
                limited(c)
            );
        }
        let mut claims = String::new();
        for (&task, variant) in tasks.iter().flat_map(|t| [(t, "dynamic"), (t, "static")]) {
            if let (Some(b), Some(d)) = (
                t1(task, variant, "abpolicy", "sync", "ccr"),
                t1(task, variant, "raw-action", "sync", "raw"),
            ) {
                let _ = writeln!(
                    claims,
                    "- {task}: *the B-spline policy moves more smoothly than the raw-action one* ({variant}, both sync): \
                     ZCR {:.3} vs {:.3}: {}; p95 |a| {:.2} vs {:.2} rad/s²: {}.",
                    mean_over_joints(&b.summary.velocity_zcr),
                    mean_over_joints(&d.summary.velocity_zcr),
                    verdict_lower(
                        mean_over_joints(&b.summary.velocity_zcr),
                        mean_over_joints(&d.summary.velocity_zcr)
                    ),
                    mean_over_joints(&b.summary.acceleration_p95),
                    mean_over_joints(&d.summary.acceleration_p95),
                    verdict_lower(
                        mean_over_joints(&b.summary.acceleration_p95),
                        mean_over_joints(&d.summary.acceleration_p95)
                    )
                );
                let _ = writeln!(claims, "{}", limiter_caveat(b, d));
            }
        }
        if !claims.is_empty() {
            let _ = writeln!(
                out,
                "\nAgainst the paper (its Table 3 measures the same two figures on the policies' outputs):\n\n{claims}\n\
                 Sync stands still between chunks, which lowers both figures for every policy alike; the \
                 B-spline vs raw comparison is therefore made within the same execution mode."
            );
        }
    }
    if cells(Group::Table4).next().is_some() {
        // Table 4.
        let _ = writeln!(
            out,
            "\n## Table 4: the BiAP ablation (history in the targets)\n\nAsync on the dynamic turntable with a \
             {BOUNDARY_ROUND_TRIP_MS} ms round trip, so each chunk runs about 4.5 ticks before the next takes over. \
             *Before refitting*: the chunk switched in as predicted (`--merge raw`); *after refitting*: CCR \
             re-solves its first 4 control points against the executed history (`--merge ccr`). Boundary jump: \
             the change of the commanded acceleration across a switch (largest joint), as commanded after the \
             safety layer, whose acceleration limit (5 rad/s²) bounds each tick's step; *planned* is the same \
             before the safety layer.\n\n\
             | policy | success before refitting (collision / timeout) | success after refitting (collision / timeout) | boundary jump before: mean / max (rad/s²) | planned | after: mean / max | planned |\n\
             |---|---|---|---|---|---|---|"
        );
        let t4 = |policy: &str, merge: &str| {
            find(&format!("table4/lift/dynamic/{policy}/async/{merge}"))
        };
        for (policy, label) in [
            ("abpolicy-p0", "without history (P = 0)"),
            ("abpolicy", "with history (P = 8, BiAP)"),
        ] {
            if let (Some(before), Some(after)) = (t4(policy, "raw"), t4(policy, "ccr")) {
                let _ = writeln!(
                    out,
                    "| {label} | {} ({}) | {} ({}) | {:.2} / {:.2} | {:.2} | {:.2} / {:.2} | {:.2} |",
                    success(before),
                    failures(before),
                    success(after),
                    failures(after),
                    per_s2(before.summary.boundary_jump_mean),
                    per_s2(before.summary.boundary_jump_max),
                    per_s2(before.summary.planned_boundary_jump_mean),
                    per_s2(after.summary.boundary_jump_mean),
                    per_s2(after.summary.boundary_jump_max),
                    per_s2(after.summary.planned_boundary_jump_mean),
                );
            }
        }
        if let (Some(p0_raw), Some(p8_raw), Some(p0_ccr), Some(p8_ccr)) = (
            t4("abpolicy-p0", "raw"),
            t4("abpolicy", "raw"),
            t4("abpolicy-p0", "ccr"),
            t4("abpolicy", "ccr"),
        ) {
            let _ = writeln!(
                out,
                "\nAgainst the paper:\n\n\
                 - *History in the targets lowers the jump before refitting*: planned jump {:.2} (P = 8) vs {:.2} rad/s² (P = 0): {}.\n\
                 - *Refitting lowers the jump*: P = 8 planned jump {:.2} after vs {:.2} before: {}; P = 0 {:.2} vs {:.2}: {}.\n\
                 - *BiAP helps success*: P = 8 {} vs P = 0 {} (after refitting): {}.",
                per_s2(p8_raw.summary.planned_boundary_jump_mean),
                per_s2(p0_raw.summary.planned_boundary_jump_mean),
                verdict_lower(
                    p8_raw.summary.planned_boundary_jump_mean,
                    p0_raw.summary.planned_boundary_jump_mean
                ),
                per_s2(p8_ccr.summary.planned_boundary_jump_mean),
                per_s2(p8_raw.summary.planned_boundary_jump_mean),
                verdict_lower(
                    p8_ccr.summary.planned_boundary_jump_mean,
                    p8_raw.summary.planned_boundary_jump_mean
                ),
                per_s2(p0_ccr.summary.planned_boundary_jump_mean),
                per_s2(p0_raw.summary.planned_boundary_jump_mean),
                verdict_lower(
                    p0_ccr.summary.planned_boundary_jump_mean,
                    p0_raw.summary.planned_boundary_jump_mean
                ),
                success(p8_ccr),
                success(p0_ccr),
                verdict_more_success(p8_ccr, p0_ccr)
            );
        }
    }
    if cells(Group::Table4).next().is_some() {
        // Figure 3.
        let _ = writeln!(
            out,
            "\n## Figure 3: acceleration around chunk boundaries, raw switching vs CCR\n\n\
             ![acceleration around chunk boundaries]({figures}/{FIGURE3_PNG})\n\n\
             The ABPolicy cells of Table 4 (the first {RECORDED_EPISODES} episodes' commanded ticks): at each \
             tick offset from a switch, the mean over switches of the largest joint |acceleration| (central \
             second difference). A jump at the switch shows at offsets -1 and 0.\n"
        );
        let profiles: Vec<&CellResult> = cells(Group::Table4)
            .filter(|c| c.boundary.is_some() && c.policy == Policy::Abpolicy)
            .collect();
        if let Some(first) = profiles.first().and_then(|c| c.boundary.as_ref()) {
            let header: Vec<String> = first.offsets.iter().map(|o| format!("{o:+}")).collect();
            let _ = writeln!(
                out,
                "| merge | switches | {} |\n|---|---|{}",
                header.join(" | "),
                "---|".repeat(header.len())
            );
            for c in &profiles {
                if let Some(p) = &c.boundary {
                    let values: Vec<String> = p
                        .mean_abs_acceleration
                        .iter()
                        .map(|a| format!("{a:.2}"))
                        .collect();
                    let _ = writeln!(
                        out,
                        "| {} | {} | {} |",
                        c.merge,
                        p.switches,
                        values.join(" | ")
                    );
                }
            }
            let peak = |c: &CellResult| {
                c.boundary.as_ref().map_or(f64::NAN, |p| {
                    p.offsets
                        .iter()
                        .zip(&p.mean_abs_acceleration)
                        .filter(|(o, _)| **o == -1 || **o == 0)
                        .map(|(_, a)| *a)
                        .fold(0.0, f64::max)
                })
            };
            if let (Some(raw), Some(ccr)) = (
                profiles.iter().find(|c| c.merge == "raw"),
                profiles.iter().find(|c| c.merge == "ccr"),
            ) {
                let _ = writeln!(
                    out,
                    "\nAgainst the paper: *CCR removes the acceleration spike of raw switching*: peak at the \
                     boundary {:.2} (CCR) vs {:.2} rad/s² (raw): {}.",
                    peak(ccr),
                    peak(raw),
                    verdict_lower(peak(ccr), peak(raw))
                );
            }
        }
    }
    // Figure 4.
    let fusion: Vec<&CellResult> = cells(Group::Fusion).collect();
    if !fusion.is_empty() {
        let _ = writeln!(
            out,
            "\n## Figure 4: weighted fusion against its smoothing window, vs CCR\n\n\
             ![boundary acceleration against fusion window]({figures}/{FIGURE4_PNG})\n\n\
             ABPolicy async, dynamic, {BOUNDARY_ROUND_TRIP_MS} ms round trip, {} episodes per point: weighted \
             fusion blends the old chunk into the new over a window of {FUSION_WINDOWS_STEPS:?} steps.\n\n\
             | merge | window (steps) | success | collision / timeout | boundary jump mean / max (rad/s²) | planned mean |\n|---|---|---|---|---|---|",
            r.figure_episodes
        );
        for c in &fusion {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {:.2} / {:.2} | {:.2} |",
                c.merge,
                c.fusion_window_steps
                    .map_or("–".to_owned(), |w| format!("{w}")),
                success(c),
                failures(c),
                per_s2(c.summary.boundary_jump_mean),
                per_s2(c.summary.boundary_jump_max),
                per_s2(c.summary.planned_boundary_jump_mean)
            );
        }
        if let Some(ccr) = fusion.iter().find(|c| c.merge == "ccr") {
            let best = fusion
                .iter()
                .filter(|c| c.merge == "fusion")
                .min_by(|a, b| {
                    a.summary
                        .planned_boundary_jump_mean
                        .total_cmp(&b.summary.planned_boundary_jump_mean)
                });
            if let Some(best) = best {
                let _ = writeln!(
                    out,
                    "\nAgainst the paper: *CCR is smoother at the boundary than fusion at any window*: CCR {:.2} vs \
                     the best fusion window ({} steps) {:.2} rad/s² planned: {}.",
                    per_s2(ccr.summary.planned_boundary_jump_mean),
                    best.fusion_window_steps.unwrap_or(f64::NAN),
                    per_s2(best.summary.planned_boundary_jump_mean),
                    verdict_lower(
                        ccr.summary.planned_boundary_jump_mean,
                        best.summary.planned_boundary_jump_mean
                    )
                );
            }
        }
    }
    // Beyond the paper.
    for (group, title, png, x) in [
        (
            Group::Latency,
            "Success against round-trip latency",
            LATENCY_PNG,
            "round trip",
        ),
        (
            Group::InferenceRate,
            "Success against inference rate",
            INFERENCE_RATE_PNG,
            "chunks per second at most",
        ),
    ] {
        let list: Vec<&CellResult> = cells(group).collect();
        if list.is_empty() {
            continue;
        }
        let _ = writeln!(
            out,
            "\n## Beyond the paper: {}\n\n![{}]({figures}/{png})\n\n\
             ABPolicy, dynamic turntable, {} episodes per point.{}\n\n\
             | mode | {x} | success | collision / timeout | completion time mean | starved ticks | limited |\n|---|---|---|---|---|---|---|",
            title.to_lowercase(),
            title.to_lowercase(),
            r.figure_episodes,
            if group == Group::InferenceRate {
                format!(
                    " Round trip {TABLE1_ROUND_TRIP_MS} ms; the policy answers at most this many chunks per \
                     second (a slower model or a shared GPU), so a request goes out no sooner than \
                     1/rate after the previous one."
                )
            } else {
                String::new()
            }
        );
        for c in list {
            let xv = if group == Group::Latency {
                format!("{} ms", c.round_trip_ms)
            } else {
                format!("{} Hz", c.inference_rate_hz.unwrap_or(f64::NAN))
            };
            let _ = writeln!(
                out,
                "| {} | {xv} | {} | {} | {} | {} | {} |",
                c.mode,
                success(c),
                failures(c),
                secs(c.summary.completion_time_mean_s),
                c.summary.starved_ticks,
                limited(c)
            );
        }
    }

    let simulated: f64 = r.cells.iter().map(|c| c.simulated_s).sum();
    let wall: f64 = r.cells.iter().map(|c| c.wall_s).sum();
    let violations: u64 = r.cells.iter().map(|c| c.summary.limit_violations).sum();
    let _ = writeln!(
        out,
        "\n## The run\n\n{} cells, {} episodes, {:.0} s simulated in {:.0} s of cell wall time ({:.1}x real \
         time per cell on average); commands outside a position or velocity limit in all episodes: {violations}.",
        r.cells.len(),
        r.cells.iter().map(|c| c.summary.episodes).sum::<usize>(),
        simulated,
        wall,
        simulated / wall.max(f64::MIN_POSITIVE)
    );
    if let Some(drift) = drift {
        let _ = writeln!(out, "\n```\n{drift}```");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper::run::tests::result_with;

    #[test]
    fn verdicts_follow_the_intervals() {
        let a = result_with("a", 95, 100);
        let b = result_with("b", 60, 100);
        let c = result_with("c", 90, 100);
        assert!(verdict_more_success(&a, &b).starts_with("holds"));
        assert!(verdict_more_success(&a, &c).starts_with("in the claimed direction"));
        assert_eq!(verdict_more_success(&a, &a), "a tie here");
        assert!(verdict_more_success(&c, &a).contains("within noise"));
        assert!(verdict_more_success(&b, &a).contains("intervals apart"));
        assert_eq!(verdict_lower(1.0, 2.0), "holds (2.00x lower)");
        assert_eq!(
            verdict_lower(3.0, 1.5),
            "does not reproduce here (2.00x higher)"
        );
        assert_eq!(verdict_lower(f64::NAN, 1.0), "not measured");
    }

    #[test]
    fn the_report_has_every_section_of_the_cells_it_got() {
        let mut cells = vec![
            result_with("table1/lift/dynamic/abpolicy/async/ccr", 98, 100),
            result_with("table1/lift/dynamic/abpolicy/sync/ccr", 40, 100),
        ];
        cells[0].group = Group::Table1;
        cells[1].group = Group::Table1;
        cells[1].mode = "sync".to_owned();
        cells[1].summary.limited = crate::limited::LimitedShare {
            ticks: 800,
            limited_ticks: 36,
            ..Default::default()
        };
        let results = PaperResults {
            table_episodes: 100,
            figure_episodes: 40,
            cells,
            wall_s: 12.0,
        };
        let text = write_report(&results, "figs", None);
        assert!(text.contains("## Table 1"));
        assert!(
            text.contains("| dynamic | ABPolicy, sync + CCR | 40/100 (31–50 %)"),
            "{text}"
        );
        // The share of limited ticks closes the rows of Tables 1 and 3: 36 of 800 ticks is 4.5 %.
        let rows: Vec<&str> = text
            .lines()
            .filter(|l| l.starts_with("| lift | dynamic | ABPolicy, sync + CCR"))
            .collect();
        assert_eq!(rows.len(), 2, "{text}");
        assert!(rows.iter().all(|r| r.ends_with("| 4.5 % |")), "{rows:?}");
        assert!(text.contains("| sync waits (ticks) | limited |"));
        // Table 3's claim names how much the limiter shaped the runs it compares.
        let (mut b, mut d) = (
            result_with("table1/lift/dynamic/abpolicy/sync/ccr", 90, 100),
            result_with("table1/lift/dynamic/raw-action/sync/raw", 60, 100),
        );
        b.summary.limited.ticks = 1000;
        b.summary.limited.limited_ticks = 12;
        d.summary.limited.ticks = 1000;
        d.summary.limited.limited_ticks = 49;
        assert_eq!(
            limiter_caveat(&b, &d),
            "  The safety layer limited 1.2 % and 4.9 % of their ticks: under the goal, so the figures are the policies' own."
        );
        d.summary.limited.limited_ticks = 50;
        assert!(
            limiter_caveat(&b, &d)
                .contains("1.2 % and 5.0 % of their ticks: at or over the 5 % goal")
        );
        d.summary.limited = Default::default();
        assert!(limiter_caveat(&b, &d).contains("not measured"));
        assert_eq!(limited(&d), "–");
        assert!(text.contains("lift: *async beats sync on the moving table*"));
        assert!(text.contains("holds (the 95 % intervals are apart)"));
        assert!(
            !text.contains("Success against round-trip"),
            "no latency cells, no section"
        );
        assert!(
            text.contains("`models/turntable-p0`"),
            "the kinematic world's policies"
        );
    }

    #[test]
    fn another_worlds_report_names_its_world_and_its_packages() {
        let mut cells = vec![
            result_with("table1/lift/dynamic/abpolicy/async/ccr", 17, 20),
            result_with("table1/lift/dynamic/raw-action/sync/raw", 5, 20),
        ];
        cells[1].policy = Policy::RawAction;
        for c in &mut cells {
            c.world = "mujoco".to_owned();
        }
        let results = PaperResults {
            table_episodes: 20,
            figure_episodes: 20,
            cells,
            wall_s: 3.0,
        };
        let text = write_report(&results, "paper-figures-mujoco", None);
        assert!(
            text.starts_with(
                "# The paper's closed-loop results where physics is real: the `mujoco` world"
            ),
            "{text}"
        );
        assert!(text.contains("`abp-sim paper --world mujoco`"));
        assert!(
            text.contains("| ABPolicy | `models/mujoco-lift-vision` |"),
            "{text}"
        );
        assert!(
            text.contains("| DP-style raw actions | `models/mujoco-lift-vision-raw` |"),
            "{text}"
        );
        assert!(!text.contains("turntable-p0"), "{text}");
        assert!(text.contains("20 episodes per table cell"));
        // Only the sections of the groups it ran.
        assert!(text.contains("## Table 1") && text.contains("## Table 3"));
        for absent in ["## Table 4", "## Figure 3", "## Figure 4"] {
            assert!(!text.contains(absent), "{absent}: {text}");
        }
    }
}
