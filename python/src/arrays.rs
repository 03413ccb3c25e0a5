//! numpy conversions shared by the bindings: float64 inputs read in place where the layout allows, and
//! Rust buffers handed to numpy without a copy.

use std::borrow::Cow;

use nalgebra::DMatrix;
use numpy::ndarray::{Array2, ArrayD, IxDyn};
use numpy::{
    AllowTypeChange, IntoPyArray, PyArray2, PyArrayDyn, PyArrayLike1, PyArrayLike2, PyArrayLikeDyn,
    PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::error::shape_error;

/// Any 1-D array-like as float64 (converted only when it is not float64 already).
pub type Floats1<'py> = PyArrayLike1<'py, f64, AllowTypeChange>;
/// Any 2-D array-like as float64.
pub type Floats2<'py> = PyArrayLike2<'py, f64, AllowTypeChange>;
/// Any array-like of any rank (a scalar is rank 0) as float64.
pub type FloatsN<'py> = PyArrayLikeDyn<'py, f64, AllowTypeChange>;

/// The values of a 1-D array: borrowed when contiguous, copied otherwise (a strided view).
pub fn slice1<'a>(array: &'a PyReadonlyArray1<'_, f64>) -> Cow<'a, [f64]> {
    match array.as_slice() {
        Ok(values) => Cow::Borrowed(values),
        Err(_) => Cow::Owned(array.as_array().to_vec()),
    }
}

/// The values of an array in C (row-major) order: borrowed when C-contiguous, copied otherwise.
pub fn slice_c<'a>(array: &'a PyReadonlyArrayDyn<'_, f64>) -> Cow<'a, [f64]> {
    match array.as_slice() {
        Ok(values) if array.is_c_contiguous() => Cow::Borrowed(values),
        _ => Cow::Owned(array.as_array().iter().copied().collect()),
    }
}

/// A 2-D array as a column-major nalgebra matrix (one copy: the matrix owns its storage).
pub fn matrix(array: &PyReadonlyArray2<'_, f64>) -> DMatrix<f64> {
    let view = array.as_array();
    let (rows, cols) = view.dim();
    DMatrix::from_fn(rows, cols, |r, c| view[[r, c]])
}

/// A matrix as a new row-major numpy array.
pub fn from_matrix<'py>(py: Python<'py>, matrix: &DMatrix<f64>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn(matrix.shape(), |(r, c)| matrix[(r, c)]).into_pyarray(py)
}

/// A row-major buffer as a numpy array of `shape`, without copying the buffer.
pub fn from_vec<'py>(
    py: Python<'py>,
    shape: Vec<usize>,
    values: Vec<f64>,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    ArrayD::from_shape_vec(IxDyn(&shape), values)
        .map(|array| array.into_pyarray(py))
        .map_err(|err| shape_error(format!("result shape {shape:?}: {err}")))
}

/// Applies `row(u, out)` at every `u` of `us` (any shape), each writing `width` values, and returns the
/// results as an array of shape `us.shape + (width,)`: the shared form of the basis and spline
/// evaluations.
pub fn map_u<'py>(
    py: Python<'py>,
    us: &FloatsN<'py>,
    width: usize,
    mut row: impl FnMut(f64, &mut [f64]) -> PyResult<()>,
) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let mut shape = us.shape().to_vec();
    let values = slice_c(us);
    let mut out = vec![0.0; values.len() * width];
    for (slot, &u) in out.chunks_exact_mut(width).zip(values.iter()) {
        row(u, slot)?;
    }
    shape.push(width);
    from_vec(py, shape, out)
}
