//! `abpolicy.SplineError`: every `abp_spline::SplineError` reaches Python as this `ValueError` subclass,
//! with the Rust message (which names the offending quantity), so callers can catch spline failures apart
//! from other errors and still treat them as bad values.

use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

create_exception!(
    abpolicy,
    SplineError,
    PyValueError,
    "A spline construction, fit, evaluation, refit or metric that cannot be computed; the message says why."
);

/// Converts a Rust spline error into the Python exception with the same message.
pub fn to_py(err: abp_spline::SplineError) -> PyErr {
    SplineError::new_err(err.to_string())
}

/// Converts a Rust spline error into the Python exception, prefixing where it happened (e.g. which
/// chunk of a batch).
pub fn to_py_at(err: abp_spline::SplineError, context: &str) -> PyErr {
    SplineError::new_err(format!("{context}: {err}"))
}

/// A `SplineError` for a shape problem found before the Rust call (e.g. a batch of the wrong rank).
pub fn shape_error(message: String) -> PyErr {
    SplineError::new_err(message)
}
