//! `abpolicy._native`: the Rust `abp-spline` crate as a Python extension module.
//!
//! Python users get the very spline math the runtime runs (the server's packages, the client's CCR, the
//! simulator's metrics) instead of a re-implementation: the clamped uniform knots, basis evaluation with
//! derivatives at any real `u`, the least-squares chunk fit, spline evaluation, CCR and the trajectory
//! metrics. Arrays are numpy `float64`, row-major as on the wire (control points N x D, row = point);
//! inputs of another dtype are converted once, contiguous float64 inputs are read in place, and results
//! are numpy arrays that take over the Rust buffers without a copy. Every `abp_spline::SplineError`
//! becomes an `abpolicy.SplineError` (a `ValueError`) carrying the Rust message.
//!
//! Modules, one Python concept each:
//! - [`basis`]: `Basis` (knots, basis values and derivatives);
//! - [`fit`]: `ChunkFitter` (batched least-squares fit of chunks);
//! - [`curve`]: `Spline` (evaluation and derivatives of N x D control points);
//! - [`ccr`]: `ccr_refit` and `CcrResult`;
//! - [`metrics`]: the trajectory metrics;
//! - [`arrays`], [`error`]: numpy conversion and the exception type.

use pyo3::prelude::*;

pub mod arrays;
pub mod basis;
pub mod ccr;
pub mod curve;
pub mod error;
pub mod fit;
pub mod metrics;

/// The extension module: registers the classes, functions, constants and the exception.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("SplineError", m.py().get_type::<error::SplineError>())?;
    m.add("DEFAULT_DEGREE", abp_spline::DEFAULT_DEGREE)?;
    m.add("MAX_DEGREE", abp_spline::MAX_DEGREE)?;
    m.add("DEFAULT_N_FREE", abp_spline::ccr::DEFAULT_N_FREE)?;
    m.add(
        "DEFAULT_LAST_POINT_WEIGHT",
        abp_spline::ccr::DEFAULT_LAST_POINT_WEIGHT,
    )?;
    m.add("RANK_RTOL", abp_spline::ccr::RANK_RTOL)?;
    m.add(
        "ACCELERATION_PERCENTILE",
        abp_spline::metrics::ACCELERATION_PERCENTILE,
    )?;
    m.add_class::<basis::Basis>()?;
    m.add_class::<fit::ChunkFitter>()?;
    m.add_class::<curve::Spline>()?;
    m.add_class::<ccr::CcrResult>()?;
    m.add_function(wrap_pyfunction!(ccr::ccr_refit, m)?)?;
    metrics::register(m)?;
    Ok(())
}
