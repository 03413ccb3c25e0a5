//! `Spline`: N x D control points on a basis, evaluated with derivatives at any real `u`.

use abp_spline::Spline as RustSpline;
use numpy::{PyArray2, PyArrayDyn};
use pyo3::prelude::*;

use crate::arrays::{Floats2, FloatsN, from_matrix, map_u, matrix};
use crate::basis::Basis;
use crate::error::to_py;

/// A D-dimensional clamped B-spline curve: control points N x D (row = point), positions in chunk steps.
///
/// Derivatives are with respect to `u` (per step): multiply the `order`-th by `rate_hz ** order` for
/// units per second to that order. Positions outside the domain are clamped: never extrapolated.
#[pyclass(module = "abpolicy._native", name = "Spline", frozen)]
pub struct Spline {
    inner: RustSpline,
}

#[pymethods]
impl Spline {
    /// Pairs a basis with N x D control points; raises `SplineError` for a wrong row count, zero
    /// columns or a non-finite point.
    #[new]
    #[pyo3(signature = (basis, control_points))]
    fn new(basis: &Basis, control_points: Floats2<'_>) -> PyResult<Self> {
        RustSpline::new(basis.inner.clone(), matrix(&control_points))
            .map(|inner| Self { inner })
            .map_err(to_py)
    }

    /// The basis the curve is built on.
    #[getter]
    fn basis(&self) -> Basis {
        Basis {
            inner: self.inner.basis().clone(),
        }
    }

    /// The N x D control points (a new array).
    #[getter]
    fn control_points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        from_matrix(py, self.inner.control_points())
    }

    /// The number of action dimensions D.
    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    /// The `order`-th derivative with respect to `u` (0 = position) at each `u`: shape
    /// `u.shape + (D,)`. NaN raises `SplineError`.
    #[pyo3(signature = (u, order = 0))]
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        u: FloatsN<'py>,
        order: usize,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        map_u(py, &u, self.inner.dim(), |u, row| {
            self.inner.derivative_into(u, order, row).map_err(to_py)
        })
    }

    /// `evaluate(u, order)`: a spline is called like a function of `u`.
    #[pyo3(signature = (u, order = 0))]
    fn __call__<'py>(
        &self,
        py: Python<'py>,
        u: FloatsN<'py>,
        order: usize,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        self.evaluate(py, u, order)
    }

    fn __repr__(&self) -> String {
        let basis = self.inner.basis();
        format!(
            "Spline(degree={}, num_control_points={}, dim={}, domain_end={})",
            basis.degree(),
            basis.num_control_points(),
            self.inner.dim(),
            basis.domain_end()
        )
    }
}
