//! The crate's one error type: every fallible operation in `abp-spline` returns [`SplineError`].

use thiserror::Error;

/// Why a spline construction, fit, evaluation, refit or metric could not be computed.
///
/// Every variant names the offending quantity, so a caller can log the error as is.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SplineError {
    /// The degree is zero or above [`crate::basis::MAX_DEGREE`].
    #[error("spline degree {degree} is outside 1..={max}")]
    InvalidDegree {
        /// The requested degree.
        degree: usize,
        /// The largest supported degree.
        max: usize,
    },
    /// A clamped spline of degree p needs at least p + 1 control points.
    #[error("{num_control_points} control points are too few for degree {degree} (need at least {})", degree + 1)]
    TooFewControlPoints {
        /// The requested number of control points.
        num_control_points: usize,
        /// The requested degree.
        degree: usize,
    },
    /// The domain end must be finite and positive.
    #[error("spline domain end {domain_end} must be finite and > 0")]
    InvalidDomain {
        /// The requested domain end.
        domain_end: f64,
    },
    /// A matrix or slice has the wrong size.
    #[error("{what}: expected {expected}, got {actual}")]
    ShapeMismatch {
        /// Which input and which axis.
        what: &'static str,
        /// The size the operation needs.
        expected: usize,
        /// The size it was given.
        actual: usize,
    },
    /// An input (or a result) holds NaN or an infinity.
    #[error("{what} contains a non-finite value")]
    NonFinite {
        /// Which input or result.
        what: &'static str,
    },
    /// A sample position lies outside the spline domain `[0, domain_end]`.
    #[error("sample position u = {u} lies outside the spline domain [0, {domain_end}]")]
    OutOfDomain {
        /// The offending position.
        u: f64,
        /// The domain end.
        domain_end: f64,
    },
    /// A dimension index is not a column of the control points.
    #[error("dimension {dim} is out of range for {num_dims} action dimensions")]
    DimensionOutOfRange {
        /// The offending index.
        dim: usize,
        /// The number of action dimensions.
        num_dims: usize,
    },
    /// The number of CCR free control points is zero or exceeds the number of control points.
    #[error("CCR n_free = {n_free} must be in 1..={num_control_points}")]
    InvalidFreeCount {
        /// The requested number of free points.
        n_free: usize,
        /// The number of control points.
        num_control_points: usize,
    },
    /// The CCR penalty weight is negative or not finite.
    #[error("CCR last_point_weight = {weight} must be finite and >= 0")]
    InvalidWeight {
        /// The requested weight.
        weight: f64,
    },
    /// A least-squares problem has fewer usable samples than unknowns.
    #[error(
        "least squares is under-determined: {usable_samples} usable samples for {required} unknowns"
    )]
    Underdetermined {
        /// Samples that touch at least one unknown.
        usable_samples: usize,
        /// Samples needed at least.
        required: usize,
    },
    /// The samples do not pin down every unknown (the normal matrix is numerically singular).
    #[error(
        "least squares is rank deficient: unknown {unknown} is (nearly) a combination of the others \
         on these samples (relative pivot {relative_pivot:.3e})"
    )]
    RankDeficient {
        /// Index of the first unknown whose column adds (almost) nothing new.
        unknown: usize,
        /// Its Cholesky pivot relative to its diagonal entry (1 = independent, 0 = dependent).
        relative_pivot: f64,
    },
    /// A metric needs more samples than it was given.
    #[error("{what} needs at least {min} samples, got {len}")]
    TooShort {
        /// Which metric or input.
        what: &'static str,
        /// The samples needed at least.
        min: usize,
        /// The samples given.
        len: usize,
    },
    /// A metric or baseline parameter is out of range.
    #[error("{what} = {value} is out of range: {reason}")]
    InvalidParameter {
        /// The parameter name.
        what: &'static str,
        /// Its value.
        value: f64,
        /// What it must satisfy.
        reason: &'static str,
    },
}

impl SplineError {
    /// The first `(what, expected, actual)` size check that fails, as [`SplineError::ShapeMismatch`]:
    /// the one shape validation of every operation that takes several buffers.
    pub(crate) fn check_sizes(checks: &[(&'static str, usize, usize)]) -> Result<(), SplineError> {
        match checks
            .iter()
            .find(|(_, expected, actual)| expected != actual)
        {
            Some(&(what, expected, actual)) => Err(SplineError::ShapeMismatch {
                what,
                expected,
                actual,
            }),
            None => Ok(()),
        }
    }
}
