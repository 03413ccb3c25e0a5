//! `ccr_refit`: continuity-constrained refitting of a chunk's leading control points to the actions
//! really executed (DESIGN.md "Timing and CCR"; the objective is in abp-spline's `ccr` module docs).

use abp_spline::{CcrConfig, CcrSolver};
use numpy::PyArray2;
use pyo3::prelude::*;

use crate::arrays::{Floats1, Floats2, from_matrix, matrix, slice1};
use crate::basis::Basis;
use crate::error::to_py;

/// The refitted control points and how closely the refitted curve meets the executed history.
#[pyclass(module = "abpolicy._native", name = "CcrResult", frozen)]
pub struct CcrResult {
    control_points: nalgebra::DMatrix<f64>,
    /// Root mean square of `curve(u_m) - x_m` over every sample and refit dimension (0 without any).
    #[pyo3(get)]
    rms_residual: f64,
    /// Largest `|curve(u_m) - x_m|` over every sample and refit dimension (0 without any).
    #[pyo3(get)]
    max_abs_residual: f64,
}

#[pymethods]
impl CcrResult {
    /// N x D: refitted rows `0..n_free` in the refit dimensions, predicted values elsewhere.
    #[getter]
    fn control_points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        from_matrix(py, &self.control_points)
    }

    fn __repr__(&self) -> String {
        format!(
            "CcrResult(rms_residual={:e}, max_abs_residual={:e})",
            self.rms_residual, self.max_abs_residual
        )
    }
}

/// Re-solves the first `n_free` control points of `predicted` (N x D) in the `refit_dims` columns (all
/// columns when None) so the curve meets `executed` (M x D, row m executed at `executed_u[m]`), the
/// other points kept as predicted; `last_point_weight` penalises moving the last free point.
///
/// Raises `SplineError` for wrong shapes, a bad `n_free` or weight, a dimension out of range, NaN,
/// a position outside the domain, or samples that do not determine the free points.
#[pyfunction]
#[pyo3(signature = (
    basis,
    predicted,
    executed_u,
    executed,
    *,
    n_free = abp_spline::ccr::DEFAULT_N_FREE,
    last_point_weight = abp_spline::ccr::DEFAULT_LAST_POINT_WEIGHT,
    refit_dims = None,
))]
#[allow(clippy::too_many_arguments)] // the Python keyword signature of the paper's CCR settings
pub fn ccr_refit(
    basis: &Basis,
    predicted: Floats2<'_>,
    executed_u: Floats1<'_>,
    executed: Floats2<'_>,
    n_free: usize,
    last_point_weight: f64,
    refit_dims: Option<Vec<usize>>,
) -> PyResult<CcrResult> {
    let predicted = matrix(&predicted);
    let executed = matrix(&executed);
    let refit_dims = refit_dims.unwrap_or_else(|| (0..predicted.ncols()).collect());
    let config = CcrConfig {
        n_free,
        last_point_weight,
    };
    let result = CcrSolver::new()
        .refit(
            &basis.inner,
            &predicted,
            &slice1(&executed_u),
            &executed,
            &refit_dims,
            &config,
        )
        .map_err(to_py)?;
    Ok(CcrResult {
        control_points: result.control_points,
        rms_residual: result.rms_residual,
        max_abs_residual: result.max_abs_residual,
    })
}
