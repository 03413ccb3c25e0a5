//! `Basis`: the clamped uniform B-spline basis of DESIGN.md ("Spline conventions"), its knots and the
//! values and derivatives of its basis functions at any real `u`.

use abp_spline::BSplineBasis;
use numpy::{IntoPyArray, PyArray1, PyArrayDyn};
use pyo3::prelude::*;

use crate::arrays::{FloatsN, map_u};
use crate::error::to_py;

/// A clamped uniform B-spline basis of `degree` with `num_control_points` functions on
/// `[0, domain_end]`: breakpoints `linspace(0, domain_end, N - p + 1)`, end knots of multiplicity
/// p + 1 (scipy's `make_lsq_spline` knot vector). Positions outside the domain are clamped into it.
#[pyclass(module = "abpolicy._native", name = "Basis", frozen, eq)]
#[derive(Debug, Clone, PartialEq)]
pub struct Basis {
    /// The Rust basis (cheap to clone: the knots are shared).
    pub inner: BSplineBasis,
}

#[pymethods]
impl Basis {
    /// Builds the basis; raises `SplineError` for a degree outside 1..=MAX_DEGREE, fewer than
    /// degree + 1 points, or a domain end that is not finite and positive.
    #[new]
    #[pyo3(signature = (degree, num_control_points, domain_end))]
    fn new(degree: usize, num_control_points: usize, domain_end: f64) -> PyResult<Self> {
        BSplineBasis::clamped_uniform(degree, num_control_points, domain_end)
            .map(|inner| Self { inner })
            .map_err(to_py)
    }

    /// The basis of a chunk of `chunk_len` steps: domain `[0, chunk_len - 1]`, one unit of `u` per step.
    #[staticmethod]
    #[pyo3(signature = (degree, num_control_points, chunk_len))]
    fn for_chunk(degree: usize, num_control_points: usize, chunk_len: usize) -> PyResult<Self> {
        BSplineBasis::for_chunk(degree, num_control_points, chunk_len)
            .map(|inner| Self { inner })
            .map_err(to_py)
    }

    /// The polynomial degree p.
    #[getter]
    fn degree(&self) -> usize {
        self.inner.degree()
    }

    /// The number of basis functions (control points) N.
    #[getter]
    fn num_control_points(&self) -> usize {
        self.inner.num_control_points()
    }

    /// The end of the domain `[0, domain_end]`.
    #[getter]
    fn domain_end(&self) -> f64 {
        self.inner.domain_end()
    }

    /// The knot vector (N + p + 1 values), a new array.
    #[getter]
    fn knots<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.inner.knots().to_vec().into_pyarray(py)
    }

    /// The `order`-th derivative (0 = values) of every basis function at each `u`: shape
    /// `u.shape + (N,)`. `u` is clamped into the domain; orders above the degree give zeros; NaN raises.
    #[pyo3(signature = (u, order = 0))]
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        u: FloatsN<'py>,
        order: usize,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let terms = self.inner.degree() + 1;
        map_u(py, &u, self.inner.num_control_points(), |u, row| {
            let values = self.inner.evaluate(u, order).map_err(to_py)?;
            row[values.first..values.first + terms].copy_from_slice(&values.values[..terms]);
            Ok(())
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "Basis(degree={}, num_control_points={}, domain_end={})",
            self.inner.degree(),
            self.inner.num_control_points(),
            self.inner.domain_end()
        )
    }
}
