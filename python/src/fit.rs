//! `ChunkFitter`: the least-squares fit of sampled chunks to control points (scipy's `make_lsq_spline`
//! on `u = 0..T-1`), batched over any leading axes, through abp-spline's precomputed pseudo-inverse.

use abp_spline::ChunkFitter as RustFitter;
use numpy::{PyArray2, PyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::arrays::{FloatsN, from_matrix, from_vec, slice_c};
use crate::basis::Basis;
use crate::error::{shape_error, to_py, to_py_at};

/// Batches at least this many values are fitted with the GIL released (other Python threads run).
const DETACH_VALUES: usize = 1 << 14;

/// Fits chunks of `chunk_len` actions sampled at `u = 0, 1, ..., chunk_len - 1` to a basis.
#[pyclass(module = "abpolicy._native", name = "ChunkFitter", frozen)]
pub struct ChunkFitter {
    inner: RustFitter,
}

#[pymethods]
impl ChunkFitter {
    /// Precomputes the solve; raises `SplineError` if `chunk_len` is below N, its last step lies past
    /// the basis domain, or the samples do not determine every control point.
    #[new]
    #[pyo3(signature = (basis, chunk_len))]
    fn new(basis: &Basis, chunk_len: usize) -> PyResult<Self> {
        RustFitter::new(basis.inner.clone(), chunk_len)
            .map(|inner| Self { inner })
            .map_err(to_py)
    }

    /// The fitter of the chunk basis `Basis.for_chunk(degree, num_control_points, chunk_len)`.
    #[staticmethod]
    #[pyo3(signature = (degree, num_control_points, chunk_len))]
    fn for_chunk(degree: usize, num_control_points: usize, chunk_len: usize) -> PyResult<Self> {
        let basis = abp_spline::BSplineBasis::for_chunk(degree, num_control_points, chunk_len)
            .map_err(to_py)?;
        RustFitter::new(basis, chunk_len)
            .map(|inner| Self { inner })
            .map_err(to_py)
    }

    /// The basis the fitter fits to.
    #[getter]
    fn basis(&self) -> Basis {
        Basis {
            inner: self.inner.basis().clone(),
        }
    }

    /// The number of actions T in a chunk.
    #[getter]
    fn chunk_len(&self) -> usize {
        self.inner.chunk_len()
    }

    /// The N x T matrix that maps a chunk to its control points (a new array).
    #[getter]
    fn pseudo_inverse<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        from_matrix(py, self.inner.pseudo_inverse())
    }

    /// Control points `[..., N, D]` of the least-squares fit of chunks `[..., T, D]` (row k of a chunk
    /// is the action at step k). Raises `SplineError` for a wrong shape or a non-finite value, naming
    /// the chunk of the batch.
    fn fit<'py>(
        &self,
        py: Python<'py>,
        chunks: FloatsN<'py>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let shape = chunks.shape().to_vec();
        let t = self.inner.chunk_len();
        let n = self.inner.basis().num_control_points();
        let (dims, steps) = match shape.as_slice() {
            [.., steps, dims] => (*dims, *steps),
            _ => {
                return Err(shape_error(format!(
                    "chunks must have shape [..., {t}, D], got {shape:?}"
                )));
            }
        };
        if steps != t || dims == 0 {
            return Err(shape_error(format!(
                "chunks must have shape [..., {t}, D] with D >= 1, got {shape:?}"
            )));
        }
        let values = slice_c(&chunks);
        let batch = values.len() / (t * dims);
        let mut out = vec![0.0; batch * n * dims];
        let fit_all = |out: &mut [f64]| -> Result<(), (usize, abp_spline::SplineError)> {
            for (b, (chunk, points)) in values
                .chunks_exact(t * dims)
                .zip(out.chunks_exact_mut(n * dims))
                .enumerate()
            {
                self.inner
                    .fit_row_major_into(chunk, dims, points)
                    .map_err(|err| (b, err))?;
            }
            Ok(())
        };
        let result = if values.len() >= DETACH_VALUES {
            py.detach(|| fit_all(&mut out))
        } else {
            fit_all(&mut out)
        };
        result.map_err(|(b, err)| to_py_at(err, &format!("chunk {b} of the batch")))?;
        let mut out_shape = shape;
        let rank = out_shape.len();
        out_shape[rank - 2] = n;
        from_vec(py, out_shape, out)
    }

    fn __repr__(&self) -> String {
        let basis = self.inner.basis();
        format!(
            "ChunkFitter(degree={}, num_control_points={}, chunk_len={})",
            basis.degree(),
            basis.num_control_points(),
            self.inner.chunk_len()
        )
    }
}
