//! The trajectory metrics of abp-spline's `metrics` module (definitions there), on 1-D sample arrays.

use abp_spline::metrics;
use pyo3::prelude::*;

use crate::arrays::{Floats1, slice1};
use crate::error::to_py;

/// The fraction of adjacent step-velocity pairs of `samples` that change sign strictly, in [0, 1].
#[pyfunction]
fn velocity_zcr(samples: Floats1<'_>) -> PyResult<f64> {
    metrics::velocity_zcr(&slice1(&samples)).map_err(to_py)
}

/// `(sign changes, velocity pairs)` of `samples`: the counts behind `velocity_zcr`, for pooling.
#[pyfunction]
fn velocity_sign_changes(samples: Floats1<'_>) -> PyResult<(usize, usize)> {
    metrics::velocity_sign_changes(&slice1(&samples)).map_err(to_py)
}

/// The 95th percentile of |second difference| x rate_hz² of `samples` (units per s²).
#[pyfunction]
fn acceleration_p95(samples: Floats1<'_>, rate_hz: f64) -> PyResult<f64> {
    metrics::acceleration_p95(&slice1(&samples), rate_hz).map_err(to_py)
}

/// The `q`-th percentile (0..=100) with numpy's default linear interpolation.
#[pyfunction]
fn percentile(values: Floats1<'_>, q: f64) -> PyResult<f64> {
    let mut values = slice1(&values).into_owned();
    metrics::percentile(&mut values, q).map_err(to_py)
}

/// The mean absolute error between `x` and its reconstruction `x_hat`.
#[pyfunction]
fn mean_abs_error(x: Floats1<'_>, x_hat: Floats1<'_>) -> PyResult<f64> {
    metrics::mean_abs_error(&slice1(&x), &slice1(&x_hat)).map_err(to_py)
}

/// The SNR of a reconstruction in dB, `10 log10(Σx² / Σ(x - x̂)²)` (+inf when exact).
#[pyfunction]
fn snr_db(x: Floats1<'_>, x_hat: Floats1<'_>) -> PyResult<f64> {
    metrics::snr_db(&slice1(&x), &slice1(&x_hat)).map_err(to_py)
}

/// `|x[s+1] - 2 x[s] + x[s-1]|` at the switch sample s = `switch_index` (units per tick²).
#[pyfunction]
fn boundary_jump(samples: Floats1<'_>, switch_index: usize) -> PyResult<f64> {
    metrics::boundary_jump(&slice1(&samples), switch_index).map_err(to_py)
}

/// Adds the metric functions to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(velocity_zcr, m)?)?;
    m.add_function(wrap_pyfunction!(velocity_sign_changes, m)?)?;
    m.add_function(wrap_pyfunction!(acceleration_p95, m)?)?;
    m.add_function(wrap_pyfunction!(percentile, m)?)?;
    m.add_function(wrap_pyfunction!(mean_abs_error, m)?)?;
    m.add_function(wrap_pyfunction!(snr_db, m)?)?;
    m.add_function(wrap_pyfunction!(boundary_jump, m)?)?;
    Ok(())
}
