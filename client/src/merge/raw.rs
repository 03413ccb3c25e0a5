//! `raw`: the predicted chunk switches in directly, as the model produced it.

use serde::{Deserialize, Serialize};

use super::{MergeStrategy, ModelMergeDefaults, RegisteredMode};

/// `raw` has no settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSettings {}

/// The `raw` strategy: every default of [`MergeStrategy`] (control points as predicted, no blend).
#[derive(Debug)]
pub struct Raw;

impl MergeStrategy for Raw {}

impl RegisteredMode for Raw {
    type Settings = RawSettings;

    fn new(_: &RawSettings, _: &ModelMergeDefaults) -> Self {
        Raw
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::merge::MergeOutcome;
    use crate::merge::tests::{held, model, oracle_points, placement};
    use crate::merge::{MergeSettings, Merger};
    use std::time::Duration;

    #[test]
    fn raw_keeps_the_prediction() {
        let mut m = Merger::new(MergeSettings::Raw(RawSettings {}), &model());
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
        assert!(plan.blend.is_none());
        assert_eq!((plan.id, plan.start_tick), (7, 3));
    }
}
