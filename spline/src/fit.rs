//! [`ChunkFitter`]: least-squares fit of a T x D chunk to N x D control points through a precomputed
//! pseudo-inverse, so that each fit is one N x T by T x D product.

use nalgebra::DMatrix;

use crate::SplineError;
use crate::basis::BSplineBasis;
use crate::curve::Spline;

/// Singular values below this fraction of the largest make the design matrix count as rank deficient.
const DESIGN_RANK_RTOL: f64 = 1e-12;

/// Fits chunks of `chunk_len` actions sampled at `u = first_step, first_step + 1, ...,
/// first_step + chunk_len - 1` (`first_step` 0 unless built with [`ChunkFitter::with_first_step`]) to a
/// spline basis.
///
/// The fit minimises `||B c - y||²` per dimension, B being the T x N design matrix at the integer steps:
/// the same problem as scipy's `make_lsq_spline(first_step + arange(T), y, knots, degree)`. The pseudo-inverse
/// `(BᵀB)⁻¹Bᵀ` is computed once (SVD) in [`ChunkFitter::new`].
#[derive(Debug, Clone)]
pub struct ChunkFitter {
    basis: BSplineBasis,
    first_step: usize,
    chunk_len: usize,
    /// N x T, column-major: column t holds the weights of sample t on every control point.
    pseudo_inverse: DMatrix<f64>,
}

impl ChunkFitter {
    /// Precomputes the least-squares solve for chunks of `chunk_len` steps.
    ///
    /// # Errors
    /// [`SplineError::Underdetermined`] if `chunk_len` is below N (fewer samples than unknowns);
    /// [`SplineError::OutOfDomain`] if the last step `chunk_len - 1` lies past the basis domain;
    /// [`SplineError::RankDeficient`] if the samples do not determine every control point.
    pub fn new(basis: BSplineBasis, chunk_len: usize) -> Result<Self, SplineError> {
        Self::with_first_step(basis, 0, chunk_len)
    }

    /// Precomputes the least-squares solve for chunks of `chunk_len` steps whose first action lies at
    /// `u = first_step`: a chunk that covers only part of the domain, such as a policy's raw action
    /// chunk that starts at the observation (`u = P`) or a step after it. The samples must still
    /// determine every control point.
    ///
    /// # Errors
    /// As [`ChunkFitter::new`], the last step being `first_step + chunk_len - 1`.
    pub fn with_first_step(
        basis: BSplineBasis,
        first_step: usize,
        chunk_len: usize,
    ) -> Result<Self, SplineError> {
        let n = basis.num_control_points();
        if chunk_len < n {
            return Err(SplineError::Underdetermined {
                usable_samples: chunk_len,
                required: n,
            });
        }
        let last_u = (first_step + chunk_len - 1) as f64;
        if last_u > basis.domain_end() {
            return Err(SplineError::OutOfDomain {
                u: last_u,
                domain_end: basis.domain_end(),
            });
        }
        let us: Vec<f64> = (first_step..first_step + chunk_len)
            .map(|k| k as f64)
            .collect();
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
            first_step,
            chunk_len,
            pseudo_inverse,
        })
    }

    /// The step `u` of a chunk's first action (0 for [`ChunkFitter::new`]).
    pub fn first_step(&self) -> usize {
        self.first_step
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
        // out[:, d] = Σ_t pinv[:, t] · y[t, d]; pinv, chunk and out columns are contiguous
        // (column-major). Common sizes use a kernel whose accumulators stay in registers.
        let pinv = self.pseudo_inverse.as_slice();
        let rows = self.chunk_len;
        for (col, y) in out
            .as_mut_slice()
            .chunks_exact_mut(n)
            .zip(chunk.as_slice().chunks_exact(rows))
        {
            match n {
                4 => accumulate_fixed::<4>(pinv, y, col),
                5 => accumulate_fixed::<5>(pinv, y, col),
                6 => accumulate_fixed::<6>(pinv, y, col),
                7 => accumulate_fixed::<7>(pinv, y, col),
                8 => accumulate_fixed::<8>(pinv, y, col),
                10 => accumulate_fixed::<10>(pinv, y, col),
                12 => accumulate_fixed::<12>(pinv, y, col),
                16 => accumulate_fixed::<16>(pinv, y, col),
                _ => accumulate(pinv, y, col),
            }
        }
        // A NaN or infinite sample always reaches the output (its weights are never all zero).
        if out.iter().any(|v| !v.is_finite()) {
            return Err(SplineError::NonFinite { what: "chunk" });
        }
        Ok(())
    }

    /// Fits a chunk stored row-major (T x `dims`, row k = action at step k, as on the wire and in numpy)
    /// into a row-major N x `dims` buffer; allocates nothing and copies nothing. The same least-squares
    /// solution as [`ChunkFitter::fit`], for callers whose data is not a column-major matrix (the Python
    /// bindings fit numpy batches in place).
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if `dims` is 0, `chunk` does not hold T x `dims` values or `out`
    /// does not hold N x `dims`; [`SplineError::NonFinite`] if the chunk holds NaN or an infinity (`out`
    /// is then unspecified).
    pub fn fit_row_major_into(
        &self,
        chunk: &[f64],
        dims: usize,
        out: &mut [f64],
    ) -> Result<(), SplineError> {
        let n = self.basis.num_control_points();
        if dims == 0 {
            return Err(SplineError::ShapeMismatch {
                what: "action dimensions (at least)",
                expected: 1,
                actual: 0,
            });
        }
        let checks = [
            (
                "row-major chunk values (steps x dims)",
                self.chunk_len * dims,
                chunk.len(),
            ),
            (
                "row-major output values (control points x dims)",
                n * dims,
                out.len(),
            ),
        ];
        SplineError::check_sizes(&checks)?;
        // out[i, :] = Σ_t pinv[i, t] · y[t, :]; pinv column t holds sample t's weights on every point.
        out.fill(0.0);
        let pinv = self.pseudo_inverse.as_slice();
        for (weights, y_t) in pinv.chunks_exact(n).zip(chunk.chunks_exact(dims)) {
            for (w, out_row) in weights.iter().zip(out.chunks_exact_mut(dims)) {
                for (c, y) in out_row.iter_mut().zip(y_t) {
                    *c += w * y;
                }
            }
        }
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

/// `out = Σ_t pinv[:, t] · y[t]` for any number of control points.
fn accumulate(pinv: &[f64], y: &[f64], out: &mut [f64]) {
    out.fill(0.0);
    for (weights, y_t) in pinv.chunks_exact(out.len()).zip(y) {
        for (c, w) in out.iter_mut().zip(weights) {
            *c += w * y_t;
        }
    }
}

/// [`accumulate`] for exactly `N` control points: the accumulators live in registers.
fn accumulate_fixed<const N: usize>(pinv: &[f64], y: &[f64], out: &mut [f64]) {
    let mut acc = [0.0; N];
    for (weights, y_t) in pinv.chunks_exact(N).zip(y) {
        for i in 0..N {
            acc[i] += weights[i] * y_t;
        }
    }
    out.copy_from_slice(&acc);
}
