//! Plausible value ranges of what goes into and comes out of the model, from the package's statistics.
//!
//! A finite but absurd input (a state of -3.4e38 passes every finiteness check) can drive a model to
//! non-finite or wild outputs. Two checks keep one robot from failing another:
//! - inputs: each state value, and each extra value whose range the package records, must lie within
//!   its `[min, max]` from `policy.json` widened by `margin` ranges on either side; otherwise the
//!   request is refused with INVALID_ARGUMENT naming the field, index, value and allowed range, before
//!   it can join a batch;
//! - outputs: each request's control points must be finite and within the action range widened the
//!   same way; a request whose rows break this fails alone (the batcher checks request by request).
//!
//! `margin = 0` disables the range checks (finiteness of the outputs is always checked).

use abp_proto::ApiError;

use crate::validate::ValidRequest;

/// An extra's name and the `(min, max)` per value `policy.json` records for it, if any.
pub type ExtraRange = (String, Option<(Vec<f32>, Vec<f32>)>);

/// Default widening of every range, in multiples of the range's width on each side.
pub const DEFAULT_RANGE_MARGIN: f64 = 10.0;

/// One allowed interval per value.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    /// Recorded interval per value (before widening), for messages.
    recorded: Vec<(f32, f32)>,
    /// Allowed interval per value (widened).
    allowed: Vec<(f32, f32)>,
}

impl Bounds {
    /// `min`/`max` per value widened by `margin` ranges on each side (same lengths; `max > min`
    /// is the package loader's check).
    pub fn widened(min: &[f32], max: &[f32], margin: f64) -> Self {
        let recorded: Vec<(f32, f32)> = min.iter().copied().zip(max.iter().copied()).collect();
        let allowed = recorded
            .iter()
            .map(|&(lo, hi)| {
                let width = f64::from(hi) - f64::from(lo);
                (
                    (f64::from(lo) - margin * width) as f32,
                    (f64::from(hi) + margin * width) as f32,
                )
            })
            .collect();
        Bounds { recorded, allowed }
    }

    /// Number of values per row.
    pub fn len(&self) -> usize {
        self.allowed.len()
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.allowed.is_empty()
    }

    /// The first value of `values` (rows of [`Bounds::len`] values) outside its allowed interval,
    /// as (flat index, value, allowed interval, recorded interval). NaN counts as outside.
    pub fn first_outside(&self, values: &[f32]) -> Option<Outside> {
        let dim = self.len().max(1);
        values.iter().enumerate().find_map(|(i, &v)| {
            let (lo, hi) = self.allowed[i % dim];
            // `!(a <= v && v <= b)` also catches NaN.
            (!(lo <= v && v <= hi)).then(|| Outside {
                index: i,
                value: v,
                allowed: (lo, hi),
                recorded: self.recorded[i % dim],
            })
        })
    }
}

/// A value outside its allowed interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outside {
    /// Flat index in the checked slice.
    pub index: usize,
    /// The value.
    pub value: f32,
    /// The allowed interval (recorded range widened by the margin).
    pub allowed: (f32, f32),
    /// The range recorded in `policy.json`.
    pub recorded: (f32, f32),
}

/// The input checks of one package: the state per dimension, and each extra with a recorded range.
#[derive(Debug, Clone, PartialEq)]
pub struct InputRanges {
    /// Ranges widened by this many widths (for messages).
    margin: f64,
    /// State bounds per state dimension; `None`: check disabled.
    state: Option<Bounds>,
    /// Per extra in spec order: its name and bounds per value, `None` when the package records no
    /// range or the check is disabled.
    extras: Vec<(String, Option<Bounds>)>,
}

impl InputRanges {
    /// Checks of `state_min/max` and each extra's optional `(min, max)` (named, in spec order),
    /// widened by `margin` ranges; `margin == 0` disables them.
    pub fn new(state_min: &[f32], state_max: &[f32], extras: &[ExtraRange], margin: f64) -> Self {
        let enabled = margin > 0.0;
        InputRanges {
            margin,
            state: enabled.then(|| Bounds::widened(state_min, state_max, margin)),
            extras: extras
                .iter()
                .map(|(name, r)| {
                    let bounds = r
                        .as_ref()
                        .filter(|_| enabled)
                        .map(|(lo, hi)| Bounds::widened(lo, hi, margin));
                    (name.clone(), bounds)
                })
                .collect(),
        }
    }

    /// Refuses a validated request with any state or extra value outside its range.
    pub fn check(&self, request: &ValidRequest) -> Result<(), ApiError> {
        self.check_state(&request.state)?;
        for (i, data) in request.extras.iter().enumerate() {
            self.check_extra(i, data)?;
        }
        Ok(())
    }

    /// Refuses a state history (rows of `state_dim`, oldest first) with a value outside its range.
    pub fn check_state(&self, state: &[f32]) -> Result<(), ApiError> {
        let Some(bounds) = &self.state else {
            return Ok(());
        };
        match bounds.first_outside(state) {
            None => Ok(()),
            Some(o) => {
                let dim = bounds.len().max(1);
                Err(ApiError::invalid(
                    format!("state[{}]", o.index),
                    format!(
                        "value {} (row {}, dimension {}) is outside the allowed range {} ({})",
                        o.value,
                        o.index / dim,
                        o.index % dim,
                        show(o.allowed),
                        self.explain(o.recorded)
                    ),
                ))
            }
        }
    }

    /// Refuses extra number `index` (spec order) with a value outside its range.
    pub fn check_extra(&self, index: usize, data: &[f32]) -> Result<(), ApiError> {
        let Some((name, Some(bounds))) = self.extras.get(index) else {
            return Ok(());
        };
        match bounds.first_outside(data) {
            None => Ok(()),
            Some(o) => Err(ApiError::invalid(
                format!("extras[{name}].data[{}]", o.index),
                format!(
                    "value {} is outside the allowed range {} ({})",
                    o.value,
                    show(o.allowed),
                    self.explain(o.recorded)
                ),
            )),
        }
    }

    fn explain(&self, recorded: (f32, f32)) -> String {
        format!(
            "policy.json range {} widened by {} ranges each side; --range-margin",
            show(recorded),
            self.margin
        )
    }
}

/// The output check of one package: every control point finite, and inside the action range widened
/// by the margin unless that check is disabled.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputRanges {
    margin: f64,
    /// Per action dimension; `None`: only finiteness is checked.
    actions: Option<Bounds>,
    action_dim: usize,
}

impl OutputRanges {
    /// The check for `action_min/max` widened by `margin` ranges (`0`: finiteness only).
    pub fn new(action_min: &[f32], action_max: &[f32], margin: f64) -> Self {
        OutputRanges {
            margin,
            actions: (margin > 0.0).then(|| Bounds::widened(action_min, action_max, margin)),
            action_dim: action_min.len().max(1),
        }
    }

    /// Finiteness only, for `action_dim` dimensions.
    pub fn finite_only(action_dim: usize) -> Self {
        OutputRanges {
            margin: 0.0,
            actions: None,
            action_dim: action_dim.max(1),
        }
    }

    /// Checks one request's control points (N x D, row-major); the error names only indices of
    /// this request.
    pub fn check(&self, points: &[f32]) -> Result<(), ApiError> {
        let d = self.action_dim;
        if let Some(i) = points.iter().position(|c| !c.is_finite()) {
            return Err(ApiError::Internal(format!(
                "the model produced a non-finite control point {} (point {}, dimension {}) for this request",
                points[i],
                i / d,
                i % d
            )));
        }
        let Some(bounds) = &self.actions else {
            return Ok(());
        };
        match bounds.first_outside(points) {
            None => Ok(()),
            Some(o) => Err(ApiError::Internal(format!(
                "the model produced control point {} (point {}, dimension {}) outside the allowed action range {} (policy.json range {} widened by {} ranges each side) for this request",
                o.value,
                o.index / d,
                o.index % d,
                show(o.allowed),
                show(o.recorded),
                self.margin
            ))),
        }
    }
}

fn show((lo, hi): (f32, f32)) -> String {
    format!("[{lo}, {hi}]")
}

#[cfg(test)]
mod tests {

    use super::*;

    #[test]
    fn widening_is_margin_times_the_width_on_each_side() {
        // [-2, 2] is 4 wide: 10 ranges each side allow [-42, 42].
        let b = Bounds::widened(&[-2.0, 0.0], &[2.0, 1.0], 10.0);
        assert_eq!(b.allowed, vec![(-42.0, 42.0), (-10.0, 11.0)]);
        assert_eq!(b.first_outside(&[42.0, 11.0, -42.0, -10.0]), None);
        let o = b.first_outside(&[0.0, 0.0, 0.0, 11.5]).unwrap();
        assert_eq!((o.index, o.value, o.allowed), (3, 11.5, (-10.0, 11.0)));
        assert_eq!(b.first_outside(&[f32::NAN, 0.0]).unwrap().index, 0);
    }

    #[test]
    fn state_refusals_name_row_dimension_value_and_range() {
        let r = InputRanges::new(&[-2.0, -2.0], &[2.0, 2.0], &[], 10.0);
        assert!(r.check_state(&[41.9, -41.9, 0.0, 0.0]).is_ok());
        let err = r.check_state(&[0.0, 0.0, 0.0, -3.4e38]).unwrap_err();
        assert_eq!(
            err,
            ApiError::invalid(
                "state[3]",
                "value -340000000000000000000000000000000000000 (row 1, dimension 1) is outside the \
                 allowed range [-42, 42] (policy.json range [-2, 2] widened by 10 ranges each side; \
                 --range-margin)"
            )
        );
    }

    #[test]
    fn extras_are_checked_only_where_a_range_is_recorded() {
        let r = InputRanges::new(
            &[0.0],
            &[1.0],
            &[
                ("free".into(), None),
                ("block".into(), Some((vec![0.0, 0.0], vec![1.0, 2.0]))),
            ],
            1.0,
        );
        assert!(r.check_extra(0, &[1e30]).is_ok());
        assert!(r.check_extra(1, &[2.0, 4.0]).is_ok());
        let err = r.check_extra(1, &[0.0, 4.5]).unwrap_err();
        assert!(
            matches!(&err, ApiError::InvalidArgument { field, .. } if field == "extras[block].data[1]"),
            "{err:?}"
        );
    }

    #[test]
    fn a_zero_margin_disables_the_input_checks() {
        let r = InputRanges::new(
            &[0.0],
            &[1.0],
            &[("x".into(), Some((vec![0.0], vec![1.0])))],
            0.0,
        );
        assert!(r.check_state(&[3.0e38]).is_ok());
        assert!(r.check_extra(0, &[-3.0e38]).is_ok());
    }

    #[test]
    fn outputs_must_be_finite_and_in_the_widened_action_range() {
        let r = OutputRanges::new(&[-1.0, -1.0], &[1.0, 1.0], 10.0);
        assert!(r.check(&[21.0, -21.0, 0.0, 0.0]).is_ok());
        let err = r.check(&[0.0, 0.0, 0.0, f32::INFINITY]).unwrap_err();
        assert_eq!(
            err,
            ApiError::Internal(
                "the model produced a non-finite control point inf (point 1, dimension 1) for this request"
                    .into()
            )
        );
        let err = r.check(&[0.0, 0.0, 21.5, 0.0]).unwrap_err().to_string();
        assert!(err.contains("point 1, dimension 0"), "{err}");
        // Finiteness is checked even with the range check off.
        let off = OutputRanges::new(&[-1.0], &[1.0], 0.0);
        assert!(off.check(&[1e30]).is_ok());
        assert!(off.check(&[f32::NAN]).is_err());
    }
}
