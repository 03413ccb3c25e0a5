//! [`Spline`]: a basis plus an N x D matrix of control points, evaluated (with derivatives) at any real u.

use nalgebra::DMatrix;

use crate::SplineError;
use crate::basis::BSplineBasis;

/// A D-dimensional clamped B-spline curve: one column of control points per action dimension.
///
/// `control_points` is N x D (row = control point, column = action dimension), as on the wire.
/// Positions are chunk steps (`u = k` is the k-th action of the chunk); derivatives are with respect to
/// `u`, i.e. per step: multiply the `order`-th derivative by `rate_hz^order` for units per second^order.
#[derive(Debug, Clone, PartialEq)]
pub struct Spline {
    basis: BSplineBasis,
    control_points: DMatrix<f64>,
}

impl Spline {
    /// Pairs a basis with its control points.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] unless there is one row per basis function and at least one column;
    /// [`SplineError::NonFinite`] if a control point is NaN or infinite.
    pub fn new(basis: BSplineBasis, control_points: DMatrix<f64>) -> Result<Self, SplineError> {
        if control_points.nrows() != basis.num_control_points() {
            return Err(SplineError::ShapeMismatch {
                what: "control point rows",
                expected: basis.num_control_points(),
                actual: control_points.nrows(),
            });
        }
        if control_points.ncols() == 0 {
            return Err(SplineError::ShapeMismatch {
                what: "control point columns (at least)",
                expected: 1,
                actual: 0,
            });
        }
        if control_points.iter().any(|v| !v.is_finite()) {
            return Err(SplineError::NonFinite {
                what: "control points",
            });
        }
        Ok(Self {
            basis,
            control_points,
        })
    }

    /// The basis the curve is built on.
    pub fn basis(&self) -> &BSplineBasis {
        &self.basis
    }

    /// The N x D control points.
    pub fn control_points(&self) -> &DMatrix<f64> {
        &self.control_points
    }

    /// Takes the control points out of the curve.
    pub fn into_control_points(self) -> DMatrix<f64> {
        self.control_points
    }

    /// The number of action dimensions D.
    pub fn dim(&self) -> usize {
        self.control_points.ncols()
    }

    /// Writes the curve's position at `u` (clamped into the domain: never extrapolated) into `out`
    /// (length D). Allocates nothing.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if `out.len() != D`; [`SplineError::NonFinite`] if `u` is NaN.
    pub fn eval_into(&self, u: f64, out: &mut [f64]) -> Result<(), SplineError> {
        self.derivative_into(u, 0, out)
    }

    /// Writes the `order`-th derivative with respect to `u` at `u` (clamped into the domain) into `out`
    /// (length D); order 0 is the position, 1 the velocity and 2 the acceleration, per step^order.
    /// Orders above the degree are zero. Allocates nothing.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if `out.len() != D`; [`SplineError::NonFinite`] if `u` is NaN.
    pub fn derivative_into(
        &self,
        u: f64,
        order: usize,
        out: &mut [f64],
    ) -> Result<(), SplineError> {
        if out.len() != self.dim() {
            return Err(SplineError::ShapeMismatch {
                what: "output length (action dimensions)",
                expected: self.dim(),
                actual: out.len(),
            });
        }
        let basis = self.basis.evaluate(u, order)?;
        let terms = self.basis.degree() + 1;
        for (d, slot) in out.iter_mut().enumerate() {
            let column = self.control_points.column(d);
            *slot = basis.values[..terms]
                .iter()
                .enumerate()
                .map(|(j, b)| b * column[basis.first + j])
                .sum();
        }
        Ok(())
    }

    /// The positions at every `us[m]`, as an M x D matrix (row m at `us[m]`).
    ///
    /// # Errors
    /// [`SplineError::NonFinite`] if a position is NaN.
    pub fn sample(&self, us: &[f64]) -> Result<DMatrix<f64>, SplineError> {
        self.sample_derivative(us, 0)
    }

    /// The `order`-th derivatives at every `us[m]`, as an M x D matrix.
    ///
    /// # Errors
    /// [`SplineError::NonFinite`] if a position is NaN.
    pub fn sample_derivative(&self, us: &[f64], order: usize) -> Result<DMatrix<f64>, SplineError> {
        let mut samples = DMatrix::zeros(us.len(), self.dim());
        let mut row = vec![0.0; self.dim()];
        for (m, &u) in us.iter().enumerate() {
            self.derivative_into(u, order, &mut row)?;
            for (d, value) in row.iter().enumerate() {
                samples[(m, d)] = *value;
            }
        }
        Ok(samples)
    }

    /// The curve at the integer steps `0..chunk_len` (one row per step), i.e. the chunk it represents.
    ///
    /// # Errors
    /// None in practice (the positions are finite); the `Result` mirrors [`Spline::sample`].
    pub fn sample_steps(&self, chunk_len: usize) -> Result<DMatrix<f64>, SplineError> {
        let us: Vec<f64> = (0..chunk_len).map(|k| k as f64).collect();
        self.sample(&us)
    }
}
