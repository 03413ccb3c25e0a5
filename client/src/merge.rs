//! How a new chunk takes over from the active one: `ccr` (default), `raw`, `fusion`, `ensemble`
//! (DESIGN.md, "Timing and CCR"). Runs on the policy link, never on the control thread.
//!
//! - `ccr`: the executed actions at ticks whose u lies in `[0, u_sw)` re-solve the first `n_free`
//!   control points by least squares (abp-spline's CCR) in the refit dimensions; the rest stay as
//!   predicted, and the chunk switches in directly.
//! - `raw`: the predicted chunk switches in directly.
//! - `fusion`: a linear cross-fade from the active plan to the new chunk over a window of steps.
//! - `ensemble`: ACT temporal ensembling, the weighted mean of every chunk that covers the tick, the
//!   older chunks weighted higher (`exp(-k i)`, i = 0 the oldest).

use std::sync::Arc;

use abp_spline::{BSplineBasis, CcrConfig, CcrSolver, Spline, SplineError};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::trajectory::{Blend, Plan, Trajectory};

/// ACT's default temporal-ensembling decay per chunk.
pub const DEFAULT_ENSEMBLE_DECAY: f64 = 0.01;
/// Default fusion cross-fade length in chunk steps.
pub const DEFAULT_FUSION_WINDOW_STEPS: f64 = 8.0;
/// Most chunks an ensemble keeps (the oldest beyond this is dropped).
pub const MAX_ENSEMBLE_CHUNKS: usize = 16;
/// Most plans a fusion chain keeps; deeper ones are cut (the scratch the tick reserves fits this).
pub const MAX_FUSION_DEPTH: usize = 8;

/// Merge mode, selected with `--merge`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "lowercase")]
pub enum MergeMode {
    /// Continuity-constrained refitting against executed history (the paper's method).
    #[default]
    Ccr,
    /// Switch to the predicted chunk directly.
    Raw,
    /// Cross-fade from the active plan to the new chunk.
    Fusion,
    /// ACT temporal ensembling.
    Ensemble,
}

impl MergeMode {
    /// The lowercase name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ccr => "ccr",
            Self::Raw => "raw",
            Self::Fusion => "fusion",
            Self::Ensemble => "ensemble",
        }
    }
}

/// Everything a merge needs besides the chunk itself.
#[derive(Debug, Clone, PartialEq)]
pub struct MergeSettings {
    /// The mode.
    pub mode: MergeMode,
    /// CCR free points and penalty weight.
    pub ccr: CcrConfig,
    /// Dimensions CCR refits (the model spec's `refit_dims`).
    pub refit_dims: Vec<usize>,
    /// Fusion cross-fade length in chunk steps.
    pub fusion_window_steps: f64,
    /// Ensemble decay k per chunk.
    pub ensemble_decay: f64,
}

/// Why a merge failed.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// The predicted control points do not fit the basis.
    #[error("chunk: {0}")]
    Spline(#[from] SplineError),
}

/// Executed samples in the CCR window: positions `u` and the commanded values (M x D).
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutedWindow {
    /// Chunk positions of the samples, ascending.
    pub u: Vec<f64>,
    /// M x D commanded values.
    pub values: DMatrix<f64>,
}

/// The indices of `sample_u` inside DESIGN.md's CCR window `[0, u_sw)`.
pub fn history_window(sample_u: &[f64], u_sw: f64) -> impl Iterator<Item = usize> + '_ {
    sample_u
        .iter()
        .enumerate()
        .filter(move |(_, u)| **u >= 0.0 && **u < u_sw)
        .map(|(i, _)| i)
}

/// What the merge did, for the link's counters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MergeOutcome {
    /// Switched in as predicted (`raw`, or fusion/ensemble which blend raw chunks).
    Predicted,
    /// CCR refitted the chunk; the residuals say how closely it meets the executed history.
    Refitted {
        /// RMS of curve minus executed samples.
        rms_residual: f64,
        /// Largest |curve minus executed sample|.
        max_abs_residual: f64,
    },
    /// CCR could not be solved on these samples; the predicted chunk was used instead.
    CcrFailed,
}

/// Builds plans from predicted chunks, keeping the CCR workspace between calls.
#[derive(Debug)]
pub struct Merger {
    settings: MergeSettings,
    basis: BSplineBasis,
    solver: CcrSolver,
}

/// Where a new chunk sits on the client clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// Request id of the response.
    pub id: u64,
    /// Reference time of the chunk (t_obs in async mode).
    pub t_ref: std::time::Duration,
    /// History steps P.
    pub history_steps: f64,
    /// Seconds per chunk step.
    pub step_s: f64,
    /// The tick the plan starts at.
    pub start_tick: u64,
    /// Chunk position of that tick.
    pub switch_u: f64,
    /// Sync request answered (0 in async mode).
    pub request_seq: u64,
}

impl Merger {
    /// A merger for chunks on `basis`.
    pub fn new(settings: MergeSettings, basis: BSplineBasis) -> Self {
        Self {
            settings,
            basis,
            solver: CcrSolver::new(),
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &MergeSettings {
        &self.settings
    }

    /// Builds the plan that replaces `previous` with the predicted control points (N x D).
    /// `executed` is the CCR window (samples with u in `[0, u_sw)`); only `ccr` reads it.
    ///
    /// # Errors
    /// [`MergeError::Spline`] if the control points do not fit the basis or hold non-finite values.
    pub fn build(
        &mut self,
        predicted: DMatrix<f64>,
        placement: Placement,
        executed: &ExecutedWindow,
        previous: Option<&Arc<Plan>>,
    ) -> Result<(Plan, MergeOutcome), MergeError> {
        let (control_points, outcome) = match self.settings.mode {
            MergeMode::Ccr => match self.solver.refit(
                &self.basis,
                &predicted,
                &executed.u,
                &executed.values,
                &self.settings.refit_dims,
                &self.settings.ccr,
            ) {
                Ok(result) => (
                    result.control_points,
                    MergeOutcome::Refitted {
                        rms_residual: result.rms_residual,
                        max_abs_residual: result.max_abs_residual,
                    },
                ),
                Err(_) => (predicted, MergeOutcome::CcrFailed),
            },
            MergeMode::Raw | MergeMode::Fusion | MergeMode::Ensemble => {
                (predicted, MergeOutcome::Predicted)
            }
        };
        let trajectory = Arc::new(Trajectory {
            id: placement.id,
            spline: Spline::new(self.basis.clone(), control_points)?,
            t_ref: placement.t_ref,
            history_steps: placement.history_steps,
            step_s: placement.step_s,
        });
        let blend = match (self.settings.mode, previous) {
            (MergeMode::Fusion, Some(previous)) => Blend::Fusion {
                previous: trim_fusion_chain(previous, MAX_FUSION_DEPTH - 1),
                window_steps: self.settings.fusion_window_steps,
            },
            (MergeMode::Ensemble, Some(previous)) => {
                self.ensemble_blend(previous, placement.switch_u, &trajectory)
            }
            _ => Blend::Replace,
        };
        Ok((
            Plan {
                id: placement.id,
                start_tick: placement.start_tick,
                request_seq: placement.request_seq,
                switch_u: placement.switch_u,
                trajectory,
                blend,
            },
            outcome,
        ))
    }

    /// ACT weights for the chunks still covering the switch: the oldest gets `exp(0) = 1`, each newer
    /// one `exp(-k)` times the one before.
    fn ensemble_blend(
        &self,
        previous: &Arc<Plan>,
        switch_u: f64,
        newest: &Arc<Trajectory>,
    ) -> Blend {
        // Members of the previous plan, newest first, that still cover the switch time.
        let switch_time = newest.t_ref
            + std::time::Duration::from_secs_f64(
                ((switch_u - newest.history_steps) * newest.step_s).max(0.0),
            );
        let mut members: Vec<Arc<Trajectory>> = Vec::with_capacity(MAX_ENSEMBLE_CHUNKS);
        members.push(Arc::clone(&previous.trajectory));
        if let Blend::Ensemble { older, .. } = &previous.blend {
            members.extend(older.iter().map(|(t, _)| Arc::clone(t)));
        }
        members.retain(|t| t.covers(t.u_at(switch_time)));
        members.truncate(MAX_ENSEMBLE_CHUNKS - 1);
        let count = members.len() + 1;
        let k = self.settings.ensemble_decay;
        // i = 0 is the oldest: member at depth d (0 = newest of the old ones) has i = count - 2 - d.
        let older = members
            .into_iter()
            .enumerate()
            .map(|(d, t)| (t, (-k * (count - 2 - d) as f64).exp()))
            .collect();
        Blend::Ensemble {
            newest_weight: (-k * (count - 1) as f64).exp(),
            older,
        }
    }
}

/// The previous plan with its fusion chain cut after `keep` levels: the deepest kept level becomes its
/// plain trajectory (it no longer reads older plans), so the chain and the tick's scratch stay bounded.
fn trim_fusion_chain(plan: &Arc<Plan>, keep: usize) -> Arc<Plan> {
    match &plan.blend {
        Blend::Fusion {
            previous,
            window_steps,
        } if keep > 1 => {
            let trimmed = trim_fusion_chain(previous, keep - 1);
            if Arc::ptr_eq(&trimmed, previous) {
                Arc::clone(plan)
            } else {
                Arc::new(Plan {
                    blend: Blend::Fusion {
                        previous: trimmed,
                        window_steps: *window_steps,
                    },
                    ..(**plan).clone()
                })
            }
        }
        Blend::Fusion { .. } => Arc::new(Plan {
            blend: Blend::Replace,
            ..(**plan).clone()
        }),
        _ => Arc::clone(plan),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::{PlanSample, chunk_u};
    use approx::assert_abs_diff_eq;
    use std::time::Duration;

    const P: f64 = 8.0;
    const DT: f64 = 1.0 / 30.0;

    fn settings(mode: MergeMode) -> MergeSettings {
        MergeSettings {
            mode,
            ccr: CcrConfig::default(),
            refit_dims: vec![0],
            fusion_window_steps: 4.0,
            ensemble_decay: 0.5,
        }
    }

    fn basis() -> BSplineBasis {
        BSplineBasis::for_chunk(3, 8, 40).unwrap()
    }

    /// The oracle's chunk in 2-D: c_i = s + (g - s) i / 7, dim 1 a gripper-like constant.
    fn oracle_points(s: f64, g: f64) -> DMatrix<f64> {
        DMatrix::from_fn(8, 2, |i, d| {
            if d == 0 {
                s + (g - s) * i as f64 / 7.0
            } else {
                0.5
            }
        })
    }

    fn placement(id: u64, t_ref: Duration, start_tick: u64, switch_u: f64) -> Placement {
        Placement {
            id,
            t_ref,
            history_steps: P,
            step_s: DT,
            start_tick,
            switch_u,
            request_seq: 0,
        }
    }

    /// Executed history: the arm held `value` at every integer u from 0 up to (not including) u_sw.
    fn held(value: f64, u_sw: f64) -> ExecutedWindow {
        let u: Vec<f64> = (0..).map(|k| k as f64).take_while(|u| *u < u_sw).collect();
        let values = DMatrix::from_fn(u.len(), 2, |_, d| if d == 0 { value } else { 0.9 });
        ExecutedWindow { u, values }
    }

    #[test]
    fn history_window_is_half_open_from_zero_to_u_sw() {
        let u = [-1.5, -0.1, 0.0, 3.2, 10.9, 11.3, 12.0];
        let idx: Vec<usize> = history_window(&u, 11.3).collect();
        assert_eq!(idx, vec![2, 3, 4]);
        // The window follows the real-valued u of each tick on the client clock.
        let t_obs = Duration::from_millis(1000);
        let ticks: Vec<f64> = (0..20)
            .map(|k| chunk_u(P, t_obs, DT, Duration::from_millis(800 + 33 * k)))
            .collect();
        let u_sw = chunk_u(P, t_obs, DT, Duration::from_millis(1100));
        let inside: Vec<usize> = history_window(&ticks, u_sw).collect();
        for (i, u) in ticks.iter().enumerate() {
            assert_eq!(
                inside.contains(&i),
                *u >= 0.0 && *u < u_sw,
                "tick {i} at u = {u}"
            );
        }
        assert_eq!(inside.first(), Some(&0)); // 800 ms is u = 2 >= 0
        assert_eq!(*inside.last().unwrap(), 9); // 1097 ms is u = 10.91 < 11
    }

    #[test]
    fn raw_keeps_the_prediction() {
        let mut m = Merger::new(settings(MergeMode::Raw), basis());
        let pred = oracle_points(0.0, 1.0);
        let (plan, outcome) = m
            .build(
                pred.clone(),
                placement(7, Duration::ZERO, 3, 11.0),
                &held(0.0, 11.0),
                None,
            )
            .unwrap();
        assert_eq!(outcome, MergeOutcome::Predicted);
        assert_eq!(plan.trajectory.spline.control_points(), &pred);
        assert!(matches!(plan.blend, Blend::Replace));
        assert_eq!((plan.id, plan.start_tick), (7, 3));
    }

    #[test]
    fn ccr_anchors_the_chunk_to_executed_history_and_keeps_the_tail() {
        let mut m = Merger::new(settings(MergeMode::Ccr), basis());
        let pred = oracle_points(0.0, 1.0);
        let u_sw = 11.3;
        let (plan, outcome) = m
            .build(
                pred.clone(),
                placement(1, Duration::ZERO, 0, u_sw),
                &held(0.0, u_sw),
                None,
            )
            .unwrap();
        let MergeOutcome::Refitted { rms_residual, .. } = outcome else {
            panic!("expected a refit, got {outcome:?}");
        };
        let cps = plan.trajectory.spline.control_points();
        // Tail (rows n_free..N) and the non-refit dimension are exactly as predicted.
        for i in 4..8 {
            assert_eq!(cps[(i, 0)], pred[(i, 0)]);
        }
        for i in 0..8 {
            assert_eq!(cps[(i, 1)], pred[(i, 1)]);
        }
        // The refitted curve passes close to the held samples; the raw one is 11.3/39 of the way off.
        let mut out = [0.0; 2];
        plan.trajectory.eval_into(u_sw - 0.3, &mut out).unwrap();
        let raw = Spline::new(basis(), pred).unwrap();
        let mut raw_out = [0.0; 2];
        raw.eval_into(u_sw - 0.3, &mut raw_out).unwrap();
        assert!(
            out[0].abs() < 0.15 * raw_out[0].abs(),
            "ccr {} vs raw {}",
            out[0],
            raw_out[0]
        );
        assert!(rms_residual < 0.05, "rms {rms_residual}");
    }

    #[test]
    fn ccr_falls_back_to_the_prediction_when_unsolvable() {
        let mut m = Merger::new(settings(MergeMode::Ccr), basis());
        let pred = oracle_points(0.0, 1.0);
        let empty = ExecutedWindow {
            u: vec![],
            values: DMatrix::zeros(0, 2),
        };
        let (plan, outcome) = m
            .build(
                pred.clone(),
                placement(1, Duration::ZERO, 0, 8.0),
                &empty,
                None,
            )
            .unwrap();
        assert_eq!(outcome, MergeOutcome::CcrFailed);
        assert_eq!(plan.trajectory.spline.control_points(), &pred);
    }

    #[test]
    fn fusion_starts_on_the_previous_plan_and_ends_on_the_new_one() {
        let mut m = Merger::new(settings(MergeMode::Fusion), basis());
        let empty = held(0.0, 0.0);
        let (first, _) = m
            .build(
                DMatrix::from_element(8, 2, 0.0),
                placement(1, Duration::ZERO, 0, P),
                &empty,
                None,
            )
            .unwrap();
        let first = Arc::new(first);
        let t_ref = Duration::from_millis(100);
        let switch_u = 10.0;
        let (second, _) = m
            .build(
                DMatrix::from_element(8, 2, 1.0),
                placement(2, t_ref, 5, switch_u),
                &empty,
                Some(&first),
            )
            .unwrap();
        let mut out = [0.0; 2];
        let mut scratch = [0.0; 2 * MAX_FUSION_DEPTH];
        let at = |u: f64| t_ref + Duration::from_secs_f64((u - P) * DT);
        second
            .sample_into(at(switch_u), &mut out, &mut scratch)
            .unwrap();
        assert_abs_diff_eq!(out[0], 0.0, epsilon = 1e-6);
        second
            .sample_into(at(switch_u + 2.0), &mut out, &mut scratch)
            .unwrap();
        assert_abs_diff_eq!(out[0], 0.5, epsilon = 1e-6);
        let s = second
            .sample_into(at(switch_u + 4.0), &mut out, &mut scratch)
            .unwrap();
        assert!(matches!(s, PlanSample::Active { .. }));
        assert_abs_diff_eq!(out[0], 1.0, epsilon = 1e-6);
    }

    #[test]
    fn ccr_is_the_identity_on_history_that_follows_the_prediction() {
        let mut m = Merger::new(settings(MergeMode::Ccr), basis());
        let pred = oracle_points(0.2, 0.9);
        let spline = Spline::new(basis(), pred.clone()).unwrap();
        let u: Vec<f64> = (0..12).map(|k| 0.37 + k as f64 * 0.93).collect();
        let values = spline.sample(&u).unwrap();
        let (plan, outcome) = m
            .build(
                pred.clone(),
                placement(1, Duration::ZERO, 0, 12.0),
                &ExecutedWindow { u, values },
                None,
            )
            .unwrap();
        let MergeOutcome::Refitted {
            max_abs_residual, ..
        } = outcome
        else {
            panic!("expected a refit, got {outcome:?}");
        };
        assert!(max_abs_residual < 1e-12, "residual {max_abs_residual}");
        let diff = (plan.trajectory.spline.control_points() - &pred)
            .abs()
            .max();
        assert!(diff < 1e-9, "control points moved by {diff}");
    }

    #[test]
    fn fusion_chain_stays_bounded() {
        let mut m = Merger::new(settings(MergeMode::Fusion), basis());
        let empty = held(0.0, 0.0);
        let mut plan: Option<Arc<Plan>> = None;
        for id in 0..(3 * MAX_FUSION_DEPTH as u64) {
            let (next, _) = m
                .build(
                    DMatrix::from_element(8, 2, id as f64),
                    placement(id, Duration::from_millis(10 * id), id, P),
                    &empty,
                    plan.as_ref(),
                )
                .unwrap();
            plan = Some(Arc::new(next));
        }
        assert_eq!(plan.unwrap().fusion_depth(), MAX_FUSION_DEPTH);
    }

    #[test]
    fn ensemble_weights_older_chunks_higher_and_drops_expired_ones() {
        let mut m = Merger::new(settings(MergeMode::Ensemble), basis());
        let empty = held(0.0, 0.0);
        let mut plan: Option<Arc<Plan>> = None;
        // Three chunks 100 ms apart with constant values 0, 3, 6.
        for (id, value) in [(1u64, 0.0), (2, 3.0), (3, 6.0)] {
            let t_ref = Duration::from_millis(100 * id);
            let (next, _) = m
                .build(
                    DMatrix::from_element(8, 2, value),
                    placement(id, t_ref, id, P + 3.0),
                    &empty,
                    plan.as_ref(),
                )
                .unwrap();
            plan = Some(Arc::new(next));
        }
        let plan = plan.unwrap();
        let Blend::Ensemble {
            newest_weight,
            older,
        } = &plan.blend
        else {
            panic!("expected an ensemble");
        };
        let k: f64 = 0.5;
        assert_abs_diff_eq!(*newest_weight, (-2.0 * k).exp(), epsilon = 1e-12);
        let weights: Vec<f64> = older.iter().map(|(_, w)| *w).collect();
        assert_eq!(weights.len(), 2);
        assert_abs_diff_eq!(weights[0], (-k).exp(), epsilon = 1e-12);
        assert_abs_diff_eq!(weights[1], 1.0, epsilon = 1e-12);
        let mut out = [0.0; 2];
        let mut scratch = [0.0; 2];
        plan.sample_into(Duration::from_millis(400), &mut out, &mut scratch)
            .unwrap();
        let w = [1.0, (-k).exp(), (-2.0 * k).exp()];
        assert_abs_diff_eq!(
            out[0],
            (3.0 * w[1] + 6.0 * w[2]) / (w[0] + w[1] + w[2]),
            epsilon = 1e-12
        );

        // A chunk arriving 2 s later finds every older chunk expired: it stands alone.
        let (late, _) = m
            .build(
                DMatrix::from_element(8, 2, 9.0),
                placement(4, Duration::from_millis(2400), 90, P + 3.0),
                &empty,
                Some(&plan),
            )
            .unwrap();
        let Blend::Ensemble {
            newest_weight,
            older,
        } = &late.blend
        else {
            panic!("expected an ensemble");
        };
        assert!(older.is_empty());
        assert_eq!(*newest_weight, 1.0);
    }
}
