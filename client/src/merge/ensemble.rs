//! `ensemble`: ACT temporal ensembling. The tick runs the weighted mean of every chunk that still
//! covers it, the older chunks weighted higher (`exp(-k i)`, i = 0 the oldest).

use std::sync::Arc;
use std::time::Duration;

use abp_spline::SplineError;
use serde::{Deserialize, Serialize};

use super::{MergeStrategy, ModelMergeDefaults, RegisteredMode};
use crate::control::ExecutionMode;
use crate::trajectory::{Blend, Plan, Trajectory};

/// ACT's default temporal-ensembling decay per chunk.
pub const DEFAULT_ENSEMBLE_DECAY: f64 = 0.01;
/// Most chunks an ensemble keeps (the oldest beyond this is dropped).
pub const MAX_ENSEMBLE_CHUNKS: usize = 16;
/// Largest decay `k`: every weight `exp(-k i)` over the [`MAX_ENSEMBLE_CHUNKS`] members stays a
/// normal positive number (`exp(-150)`), so the weighted mean never divides by zero.
pub const MAX_ENSEMBLE_DECAY: f64 = 10.0;

/// Ensemble's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleSettings {
    /// Decay k per chunk (ACT's `exp(-k i)` weights; 0 weighs every chunk the same).
    pub decay: f64,
}

impl Default for EnsembleSettings {
    fn default() -> Self {
        Self {
            decay: DEFAULT_ENSEMBLE_DECAY,
        }
    }
}

/// The `ensemble` strategy.
#[derive(Debug)]
pub struct Ensemble {
    decay: f64,
}

impl MergeStrategy for Ensemble {
    /// ACT weights for the chunks still covering the switch: the oldest gets `exp(0) = 1`, each newer
    /// one `exp(-k)` times the one before.
    fn blend(
        &self,
        previous: Option<&Arc<Plan>>,
        newest: &Arc<Trajectory>,
        switch_u: f64,
    ) -> Option<Arc<dyn Blend>> {
        let previous = previous?;
        // Members of the previous plan, newest first, that still cover the switch time.
        let switch_time = newest.t_ref
            + Duration::from_secs_f64(((switch_u - newest.history_steps) * newest.step_s).max(0.0));
        let mut members: Vec<Arc<Trajectory>> = Vec::with_capacity(MAX_ENSEMBLE_CHUNKS);
        members.push(Arc::clone(&previous.trajectory));
        if let Some(ensemble) = previous.blend_as::<EnsembleBlend>() {
            members.extend(ensemble.older.iter().map(|(t, _)| Arc::clone(t)));
        }
        members.retain(|t| t.covers(t.u_at(switch_time)));
        members.truncate(MAX_ENSEMBLE_CHUNKS - 1);
        let count = members.len() + 1;
        let k = self.decay;
        // i = 0 is the oldest: member at depth d (0 = newest of the old ones) has i = count - 2 - d.
        let older = members
            .into_iter()
            .enumerate()
            .map(|(d, t)| (t, (-k * (count - 2 - d) as f64).exp()))
            .collect();
        Some(Arc::new(EnsembleBlend {
            newest_weight: (-k * (count - 1) as f64).exp(),
            older,
        }))
    }
}

impl RegisteredMode for Ensemble {
    type Settings = EnsembleSettings;

    fn supports(mode: ExecutionMode) -> bool {
        mode == ExecutionMode::Async
    }

    fn validate(settings: &EnsembleSettings) -> Result<(), String> {
        let k = settings.decay;
        if k.is_finite() && (0.0..=MAX_ENSEMBLE_DECAY).contains(&k) {
            Ok(())
        } else {
            Err(format!(
                "decay = {k} must be a finite number in [0, {MAX_ENSEMBLE_DECAY}]"
            ))
        }
    }

    fn new(settings: &EnsembleSettings, _: &ModelMergeDefaults) -> Self {
        Self {
            decay: settings.decay,
        }
    }
}

/// The tick side: the weighted mean of the newest trajectory and every older one that still covers
/// the tick.
#[derive(Debug)]
pub struct EnsembleBlend {
    /// Weight of the newest trajectory.
    pub newest_weight: f64,
    /// Older trajectories, newest first, with their weights.
    pub older: Vec<(Arc<Trajectory>, f64)>,
}

impl Blend for EnsembleBlend {
    fn apply(
        &self,
        _plan: &Plan,
        t: Duration,
        _u: f64,
        out: &mut [f64],
        scratch: &mut [f64],
    ) -> Result<(), SplineError> {
        let dim = out.len();
        if scratch.len() < dim {
            return Ok(());
        }
        let mine = &mut scratch[..dim];
        let mut weight_sum = self.newest_weight;
        for o in out.iter_mut() {
            *o *= self.newest_weight;
        }
        for (trajectory, weight) in &self.older {
            let u_old = trajectory.u_at(t);
            if !trajectory.covers(u_old) {
                continue;
            }
            trajectory.eval_into(u_old, mine)?;
            for (o, m) in out.iter_mut().zip(mine.iter()) {
                *o += weight * m;
            }
            weight_sum += weight;
        }
        if weight_sum > 0.0 {
            for o in out.iter_mut() {
                *o /= weight_sum;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::merge::tests::{DT, P, held, model, placement};
    use crate::merge::{MergeSettings, Merger};
    use crate::trajectory::tests::constant;
    use approx::assert_abs_diff_eq;
    use nalgebra::DMatrix;

    fn ensemble_of(plan: &Plan) -> &EnsembleBlend {
        plan.blend_as::<EnsembleBlend>().expect("an ensemble blend")
    }

    #[test]
    fn ensemble_weights_older_chunks_higher_and_drops_expired_ones() {
        let mut m = Merger::new(
            MergeSettings::Ensemble(EnsembleSettings { decay: 0.5 }),
            &model(),
        );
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
        let EnsembleBlend {
            newest_weight,
            older,
        } = ensemble_of(&plan);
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
        let EnsembleBlend {
            newest_weight,
            older,
        } = ensemble_of(&late);
        assert!(older.is_empty());
        assert_eq!(*newest_weight, 1.0);
    }

    #[test]
    fn ensemble_weights_every_chunk_that_covers_the_tick() {
        // ACT: weights exp(-k i), i = 0 the oldest. Three chunks 0, 1, 2 of constant value 0, 3, 6.
        let k: f64 = 0.5;
        let t0 = Duration::from_secs(1);
        let chunk = |id: u64, v: f64, dt_ms: u64| {
            Arc::new(constant(id, v, t0 + Duration::from_millis(dt_ms)))
        };
        let plan = Plan {
            id: 3,
            start_tick: 0,
            request_seq: 0,
            switch_u: P,
            trajectory: chunk(3, 6.0, 200),
            blend: Some(Arc::new(EnsembleBlend {
                newest_weight: (-2.0 * k).exp(),
                older: vec![(chunk(2, 3.0, 100), (-k).exp()), (chunk(1, 0.0, 0), 1.0)],
            })),
        };
        let mut out = [0.0];
        let mut scratch = [0.0; 1];
        let t = t0 + Duration::from_millis(300);
        plan.sample_into(t, &mut out, &mut scratch).unwrap();
        let w = [1.0, (-k).exp(), (-2.0 * k).exp()];
        let expected = (w[1] * 3.0 + w[2] * 6.0) / (w[0] + w[1] + w[2]);
        assert_abs_diff_eq!(out[0], expected, epsilon = 1e-12);
        // Once the oldest chunk has run out, only the two newer ones count.
        let t = t0 + Duration::from_secs_f64(31.5 * DT);
        plan.sample_into(t, &mut out, &mut scratch).unwrap();
        let expected = (w[1] * 3.0 + w[2] * 6.0) / (w[1] + w[2]);
        assert_abs_diff_eq!(out[0], expected, epsilon = 1e-12);
    }

    #[test]
    fn a_decay_whose_weights_could_underflow_is_refused() {
        // At the bound the smallest weight, exp(-10 * 15), is a normal positive number.
        let smallest = (-MAX_ENSEMBLE_DECAY * (MAX_ENSEMBLE_CHUNKS - 1) as f64).exp();
        assert!(smallest.is_normal() && smallest > 0.0, "{smallest}");
        let ok = EnsembleSettings {
            decay: MAX_ENSEMBLE_DECAY,
        };
        assert_eq!(Ensemble::validate(&ok), Ok(()));
        for decay in [1e300, 10.5, -0.1, f64::NAN] {
            let e = Ensemble::validate(&EnsembleSettings { decay }).unwrap_err();
            assert!(e.ends_with("must be a finite number in [0, 10]"), "{e}");
        }
        // 1e300 would make every weight but the oldest's exactly 0.
        assert_eq!((-1e300_f64).exp(), 0.0);
    }
}
