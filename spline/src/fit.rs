//! [`ChunkFitter`]: least-squares fit of a T x D chunk to N x D control points through a precomputed
//! pseudo-inverse, so that each fit is one N x T by T x D product.

use nalgebra::DMatrix;

use crate::SplineError;
use crate::basis::BSplineBasis;
use crate::curve::Spline;

/// Singular values below this fraction of the largest make the design matrix count as rank deficient.
const DESIGN_RANK_RTOL: f64 = 1e-12;

/// Fits chunks of `chunk_len` actions sampled at `u = 0, 1, ..., chunk_len - 1` to a spline basis.
///
/// The fit minimises `||B c - y||²` per dimension, B being the T x N design matrix at the integer steps:
/// the same problem as scipy's `make_lsq_spline(arange(T), y, knots, degree)`. The pseudo-inverse
/// `(BᵀB)⁻¹Bᵀ` is computed once (SVD) in [`ChunkFitter::new`].
#[derive(Debug, Clone)]
pub struct ChunkFitter {
    basis: BSplineBasis,
    chunk_len: usize,
    /// N x T, column-major: column t holds the weights of sample t on every control point.
    pseudo_inverse: DMatrix<f64>,
}

impl ChunkFitter {
    /// Precomputes the least-squares solve for chunks of `chunk_len` steps.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if `chunk_len` is below N (fewer samples than unknowns);
    /// [`SplineError::OutOfDomain`] if the last step `chunk_len - 1` lies past the basis domain;
    /// [`SplineError::RankDeficient`] if the samples do not determine every control point.
    pub fn new(basis: BSplineBasis, chunk_len: usize) -> Result<Self, SplineError> {
        let n = basis.num_control_points();
        if chunk_len < n {
            return Err(SplineError::Underdetermined {
                usable_samples: chunk_len,
                required: n,
            });
        }
        let last_u = (chunk_len - 1) as f64;
        if last_u > basis.domain_end() {
            return Err(SplineError::OutOfDomain {
                u: last_u,
                domain_end: basis.domain_end(),
            });
        }
        let us: Vec<f64> = (0..chunk_len).map(|k| k as f64).collect();
        let design = basis.design_matrix(&us);
        let svd = design.svd(true, true);
        let largest = svd.singular_values.max();
        let smallest = svd.singular_values.min();
        if smallest <= DESIGN_RANK_RTOL * largest {
            return Err(SplineError::RankDeficient {
                unknown: svd.singular_values.imin(),
                relative_pivot: smallest / largest,
            });
        }
        let pseudo_inverse = svd
            .pseudo_inverse(0.0)
            .map_err(|_| SplineError::NonFinite {
                what: "design matrix SVD",
            })?;
        Ok(Self {
            basis,
            chunk_len,
            pseudo_inverse,
        })
    }

    /// The basis the fitter fits to.
    pub fn basis(&self) -> &BSplineBasis {
        &self.basis
    }

    /// The number of actions T in a chunk.
    pub fn chunk_len(&self) -> usize {
        self.chunk_len
    }

    /// The N x T matrix that maps a chunk to its control points.
    pub fn pseudo_inverse(&self) -> &DMatrix<f64> {
        &self.pseudo_inverse
    }

    /// Fits a T x D chunk (row k = action at step k) and returns the N x D control points.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if the chunk does not have T rows;
    /// [`SplineError::NonFinite`] if it holds NaN or an infinity.
    pub fn fit(&self, chunk: &DMatrix<f64>) -> Result<DMatrix<f64>, SplineError> {
        let mut control_points = DMatrix::zeros(self.basis.num_control_points(), chunk.ncols());
        self.fit_into(chunk, &mut control_points)?;
        Ok(control_points)
    }

    /// Fits a T x D chunk into a preallocated N x D matrix; allocates nothing.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if the chunk does not have T rows or `out` is not N x D;
    /// [`SplineError::NonFinite`] if the chunk holds NaN or an infinity (`out` is then unspecified).
    pub fn fit_into(
        &self,
        chunk: &DMatrix<f64>,
        out: &mut DMatrix<f64>,
    ) -> Result<(), SplineError> {
        let n = self.basis.num_control_points();
        if chunk.nrows() != self.chunk_len {
            return Err(SplineError::ShapeMismatch {
                what: "chunk rows (steps)",
                expected: self.chunk_len,
                actual: chunk.nrows(),
            });
        }
        if out.nrows() != n || out.ncols() != chunk.ncols() {
            return Err(SplineError::ShapeMismatch {
                what: "output control point rows x columns",
                expected: n * chunk.ncols(),
                actual: out.nrows() * out.ncols(),
            });
        }
        // out[:, d] = Σ_t pinv[:, t] · y[t, d]; pinv columns and out columns are contiguous (column-major).
        let pinv = self.pseudo_inverse.as_slice();
        for (d, col) in out.as_mut_slice().chunks_exact_mut(n).enumerate() {
            let y = chunk.column(d);
            col.fill(0.0);
            for (weights, y_t) in pinv.chunks_exact(n).zip(y.iter()) {
                for (c, w) in col.iter_mut().zip(weights) {
                    *c += w * y_t;
                }
            }
        }
        // A NaN or infinite sample always reaches the output (its weights are never all zero).
        if out.iter().any(|v| !v.is_finite()) {
            return Err(SplineError::NonFinite { what: "chunk" });
        }
        Ok(())
    }

    /// Fits a chunk and wraps the result as a [`Spline`].
    ///
    /// # Errors
    /// As [`ChunkFitter::fit`].
    pub fn fit_spline(&self, chunk: &DMatrix<f64>) -> Result<Spline, SplineError> {
        Spline::new(self.basis.clone(), self.fit(chunk)?)
    }
}
