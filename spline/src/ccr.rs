//! Continuity-constrained refitting (CCR): re-anchor a predicted chunk to the actions really executed.
//!
//! Given the predicted control points `c_pred` (N x D) and M executed samples `x_m` at real positions
//! `u_m`, CCR re-solves the first `n_free` control points of each dimension in `refit_dims` and keeps
//! the other N - `n_free` as predicted. Per refitted dimension d it minimises
//!
//! ```text
//!   J(c_free) = Σ_m ( Σ_{i < n_free} B_i(u_m) c_i  +  Σ_{i >= n_free} B_i(u_m) c_pred,i  -  x_m,d )²
//!             + w · ( c_{n_free-1} - c_pred,n_free-1 )²
//! ```
//!
//! i.e. `||B_free c_free - (x - B_fixed c_fixed)||² + w ||c_last_free - c_pred,last_free||²`, with
//! `w = last_point_weight` (DESIGN.md default 0.05, as in the paper). `w = 0` is plain least squares;
//! as `w` grows the last free point is pinned to its prediction, which keeps the junction with the
//! unchanged tail of the chunk close to what the policy predicted. The minimiser solves the
//! `n_free x n_free` normal equations
//! `(B_freeᵀ B_free + w e eᵀ) c_free = B_freeᵀ (x - B_fixed c_fixed) + w c_pred,last e`
//! (e = the last free unit vector) by Cholesky; the matrix is the same for every dimension, so it is
//! factored once per call. It is solved in the equivalent correction form: with the prediction's
//! errors `e_m = x_m - pred(u_m)` and `δ = c_free - c_pred,free`,
//! `(B_freeᵀ B_free + w e eᵀ) δ = B_freeᵀ e`, so a history drawn from the prediction gives δ = 0.
//!
//! Conditioning: the Cholesky pivot of unknown i, divided by the diagonal entry `A_ii`, is
//! `1 - R²_i`, the part of free column i (in the normal-equation metric) not explained by the columns
//! before it. A relative pivot at or below [`RANK_RTOL`] is reported as [`SplineError::RankDeficient`]
//! rather than returning a solution dominated by rounding (e.g. every sample at the same `u`).

use nalgebra::DMatrix;

use crate::SplineError;
use crate::basis::{BSplineBasis, BasisValues, MAX_ORDER};

/// DESIGN.md default: the first four control points are re-solved.
pub const DEFAULT_N_FREE: usize = 4;

/// DESIGN.md default penalty weight on moving the last free control point.
pub const DEFAULT_LAST_POINT_WEIGHT: f64 = 0.05;

/// Refit dimensions solved together in one pass over the samples (they share the basis values).
const DIMS_PER_PASS: usize = 4;

/// Relative Cholesky pivot at or below which the refit counts as rank deficient.
pub const RANK_RTOL: f64 = 1e-10;

/// How CCR refits: how many leading control points are free and the penalty on the last of them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CcrConfig {
    /// The number of leading control points re-solved (1..=N); the rest keep their predicted values.
    pub n_free: usize,
    /// Weight `w >= 0` of `(c_last_free - c_pred_last_free)²` in the objective (0 = plain least squares).
    pub last_point_weight: f64,
}

impl Default for CcrConfig {
    fn default() -> Self {
        Self {
            n_free: DEFAULT_N_FREE,
            last_point_weight: DEFAULT_LAST_POINT_WEIGHT,
        }
    }
}

/// The refitted control points and how closely the refitted curve meets the executed history.
#[derive(Debug, Clone, PartialEq)]
pub struct CcrResult {
    /// N x D: refitted rows `0..n_free` in the refit dimensions, predicted values elsewhere.
    pub control_points: DMatrix<f64>,
    /// Root mean square of `curve(u_m) - x_m` over every sample and refit dimension (0 if there are none).
    pub rms_residual: f64,
    /// Largest `|curve(u_m) - x_m|` over every sample and refit dimension (0 if there are none).
    pub max_abs_residual: f64,
}

/// The residual statistics of a refit written in place by [`CcrSolver::refit_into`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CcrResiduals {
    /// As [`CcrResult::rms_residual`].
    pub rms_residual: f64,
    /// As [`CcrResult::max_abs_residual`].
    pub max_abs_residual: f64,
}

/// CCR with reusable workspace: after the first call with a given size, refits allocate nothing.
#[derive(Debug, Clone, Default)]
pub struct CcrSolver {
    /// Basis values at each executed sample.
    samples: Vec<BasisValues>,
    /// Row-major n_free x n_free normal matrix, overwritten by its Cholesky factor (lower triangle).
    normal: Vec<f64>,
    /// One N-entry block per dimension of a pass: right-hand sides, then the corrections δ.
    rhs: Vec<f64>,
    /// Reciprocals of the Cholesky factor's diagonal (so the solves multiply instead of divide).
    inverse_diagonal: Vec<f64>,
    /// The prediction errors `x_m - pred(u_m)` of a pass, the dimensions of a sample side by side.
    errors: Vec<f64>,
}

impl CcrSolver {
    /// An empty solver; its buffers grow on first use.
    pub fn new() -> Self {
        Self::default()
    }

    /// A solver whose buffers already fit `max_samples` samples for splines of up to
    /// `num_control_points` control points, so that even the first refit allocates nothing.
    pub fn with_capacity(max_samples: usize, num_control_points: usize) -> Self {
        Self {
            samples: Vec::with_capacity(max_samples),
            normal: Vec::with_capacity(num_control_points * num_control_points),
            rhs: Vec::with_capacity(num_control_points * DIMS_PER_PASS),
            inverse_diagonal: Vec::with_capacity(num_control_points),
            errors: Vec::with_capacity(max_samples * DIMS_PER_PASS),
        }
    }

    /// Refits and returns fresh control points (one allocation, for the result).
    ///
    /// # Errors
    /// As [`CcrSolver::refit_into`].
    pub fn refit(
        &mut self,
        basis: &BSplineBasis,
        predicted: &DMatrix<f64>,
        executed_u: &[f64],
        executed: &DMatrix<f64>,
        refit_dims: &[usize],
        config: &CcrConfig,
    ) -> Result<CcrResult, SplineError> {
        let mut control_points = DMatrix::zeros(predicted.nrows(), predicted.ncols());
        let residuals = self.refit_into(
            basis,
            predicted,
            executed_u,
            executed,
            refit_dims,
            config,
            &mut control_points,
        )?;
        Ok(CcrResult {
            control_points,
            rms_residual: residuals.rms_residual,
            max_abs_residual: residuals.max_abs_residual,
        })
    }

    /// Refits `predicted` (N x D) to the executed samples (`executed` M x D, row m at `executed_u[m]`)
    /// and writes the result into `out` (N x D). See the module docs for the objective.
    ///
    /// Columns of `executed` outside `refit_dims` are not read. With an empty `refit_dims` the result is
    /// the prediction and the residuals are 0. Allocates nothing once the buffers have grown to the
    /// sizes in use (see [`CcrSolver::with_capacity`]).
    ///
    /// If the shapes are wrong `out` is left untouched; on every other error it holds the prediction,
    /// so a caller can fall back to switching without refitting.
    ///
    /// # Errors
    /// - [`SplineError::ShapeMismatch`]: `predicted` is not N x D with D >= 1, `executed` is not M x D,
    ///   `executed_u` does not have M entries, or `out` is not N x D;
    /// - [`SplineError::InvalidFreeCount`], [`SplineError::InvalidWeight`]: bad `config`;
    /// - [`SplineError::DimensionOutOfRange`]: a refit dimension is not below D;
    /// - [`SplineError::NonFinite`]: NaN or infinity in the inputs used;
    /// - [`SplineError::OutOfDomain`]: an executed position outside `[0, domain_end]`;
    /// - [`SplineError::Underdetermined`]: fewer samples touching a free point than free points
    ///   (`n_free - 1` suffice when `w > 0`, which pins the last one);
    /// - [`SplineError::RankDeficient`]: enough samples, but they do not determine every free point.
    #[allow(clippy::too_many_arguments)] // mirrors ccr_refit plus the output buffer
    pub fn refit_into(
        &mut self,
        basis: &BSplineBasis,
        predicted: &DMatrix<f64>,
        executed_u: &[f64],
        executed: &DMatrix<f64>,
        refit_dims: &[usize],
        config: &CcrConfig,
        out: &mut DMatrix<f64>,
    ) -> Result<CcrResiduals, SplineError> {
        let n = basis.num_control_points();
        let dims = predicted.ncols();
        validate_shapes(basis, predicted, executed_u, executed, out)?;
        // From here on every error leaves `out` holding the prediction, a safe fallback.
        out.copy_from(predicted);
        let n_free = config.n_free;
        if n_free == 0 || n_free > n {
            return Err(SplineError::InvalidFreeCount {
                n_free,
                num_control_points: n,
            });
        }
        let weight = config.last_point_weight;
        if !(weight.is_finite() && weight >= 0.0) {
            return Err(SplineError::InvalidWeight { weight });
        }
        if let Some(&dim) = refit_dims.iter().find(|&&d| d >= dims) {
            return Err(SplineError::DimensionOutOfRange {
                dim,
                num_dims: dims,
            });
        }
        if predicted.as_slice().iter().any(|v| !v.is_finite()) {
            return Err(SplineError::NonFinite {
                what: "predicted control points",
            });
        }
        let samples_count = executed.nrows();
        if refit_dims.iter().any(|&d| {
            executed.as_slice()[d * samples_count..(d + 1) * samples_count]
                .iter()
                .any(|v| !v.is_finite())
        }) {
            return Err(SplineError::NonFinite {
                what: "executed samples",
            });
        }
        if refit_dims.is_empty() {
            return Ok(CcrResiduals {
                rms_residual: 0.0,
                max_abs_residual: 0.0,
            });
        }

        // Basis values at every sample, and how many samples touch a free point.
        let degree = basis.degree();
        self.samples.clear();
        let mut usable_samples = 0;
        for &u in executed_u {
            if !u.is_finite() {
                return Err(SplineError::NonFinite { what: "executed_u" });
            }
            if !(0.0..=basis.domain_end()).contains(&u) {
                return Err(SplineError::OutOfDomain {
                    u,
                    domain_end: basis.domain_end(),
                });
            }
            let values = basis.values_in_domain(u);
            let touches_free =
                (0..=degree).any(|j| values.first + j < n_free && values.values[j] != 0.0);
            usable_samples += usize::from(touches_free);
            self.samples.push(values);
        }
        let required = if weight > 0.0 { n_free - 1 } else { n_free };
        if usable_samples < required {
            return Err(SplineError::Underdetermined {
                usable_samples,
                required,
            });
        }

        // Normal matrix A = B_freeᵀ B_free + w e eᵀ (row-major, lower triangle used), then its Cholesky.
        self.normal.clear();
        self.normal.resize(n_free * n_free, 0.0);
        for sample in &self.samples {
            for (j, &bj) in sample.values[..=degree].iter().enumerate() {
                let row = sample.first + j;
                if row >= n_free {
                    break;
                }
                for (k, &bk) in sample.values[..=j].iter().enumerate() {
                    self.normal[row * n_free + sample.first + k] += bj * bk;
                }
            }
        }
        self.normal[n_free * n_free - 1] += weight;
        cholesky_in_place(&mut self.normal, n_free)?;
        self.inverse_diagonal.clear();
        self.inverse_diagonal
            .extend((0..n_free).map(|i| 1.0 / self.normal[i * n_free + i]));

        // Solve and score per refit dimension, with the basis loops unrolled for the degree.
        let problem = Problem {
            n,
            n_free,
            predicted: predicted.as_slice(),
            executed: executed.as_slice(),
            refit_dims,
        };
        let out_slice = out.as_mut_slice();
        let (sum_sq, max_abs) = match degree {
            1 => self.solve_dims::<2>(&problem, out_slice),
            2 => self.solve_dims::<3>(&problem, out_slice),
            3 => self.solve_dims::<4>(&problem, out_slice),
            4 => self.solve_dims::<5>(&problem, out_slice),
            5 => self.solve_dims::<6>(&problem, out_slice),
            6 => self.solve_dims::<7>(&problem, out_slice),
            _ => self.solve_dims::<MAX_ORDER>(&problem, out_slice),
        };
        let count = self.samples.len() * refit_dims.len();
        let rms_residual = if count == 0 {
            0.0
        } else {
            (sum_sq / count as f64).sqrt()
        };
        if !(rms_residual.is_finite() && out.as_slice().iter().all(|v| v.is_finite())) {
            out.copy_from(predicted);
            return Err(SplineError::NonFinite {
                what: "refitted control points",
            });
        }
        Ok(CcrResiduals {
            rms_residual,
            max_abs_residual: max_abs,
        })
    }

    /// Builds each refit dimension's right-hand side, solves it for the correction δ with the factored
    /// normal matrix, writes the free points into `out` (column-major N x D, already holding the
    /// prediction) and returns (Σ residual², max |residual|).
    ///
    /// Solving for δ = c_free - c_pred,free against the prediction's errors e_m = x_m - pred(u_m)
    /// gives the penalty a zero right-hand side and an exact history δ = 0 exactly. `ORDER` =
    /// degree + 1, so the loops over a sample's non-zero basis functions unroll; the dimensions go
    /// through in groups of up to [`DIMS_PER_PASS`], sharing each sample's basis values.
    fn solve_dims<const ORDER: usize>(
        &mut self,
        problem: &Problem<'_>,
        out: &mut [f64],
    ) -> (f64, f64) {
        let mut sum_sq = 0.0;
        let mut max_abs: f64 = 0.0;
        for group in problem.refit_dims.chunks(DIMS_PER_PASS) {
            let (s, m) = match *group {
                [a, b, c, d] => self.solve_group::<ORDER, 4>(problem, [a, b, c, d], out),
                [a, b, c] => self.solve_group::<ORDER, 3>(problem, [a, b, c], out),
                [a, b] => self.solve_group::<ORDER, 2>(problem, [a, b], out),
                [a] => self.solve_group::<ORDER, 1>(problem, [a], out),
                _ => unreachable!("chunks of at most DIMS_PER_PASS"),
            };
            sum_sq += s;
            max_abs = max_abs.max(m);
        }
        (sum_sq, max_abs)
    }

    /// [`CcrSolver::solve_dims`] for the `LANES` dimensions `dims` at once. `rhs` holds one
    /// N-entry block per lane (padded so the basis loops need no branch: the fixed points' slots are
    /// zeroed before the block is used as δ); `errors` holds the lanes of each sample side by side.
    #[allow(clippy::needless_range_loop)] // j and l index several fixed-size arrays in step
    fn solve_group<const ORDER: usize, const LANES: usize>(
        &mut self,
        problem: &Problem<'_>,
        dims: [usize; LANES],
        out: &mut [f64],
    ) -> (f64, f64) {
        let Problem {
            n,
            n_free,
            predicted,
            executed,
            ..
        } = *problem;
        let samples_count = self.samples.len();
        let predicted_cols = dims.map(|d| &predicted[d * n..(d + 1) * n]);
        let executed_cols = dims.map(|d| &executed[d * samples_count..(d + 1) * samples_count]);
        self.rhs.clear();
        self.rhs.resize(n * LANES, 0.0);
        self.errors.clear();
        self.errors.resize(samples_count * LANES, 0.0);

        for (m, (sample, errors)) in self
            .samples
            .iter()
            .zip(self.errors.chunks_exact_mut(LANES))
            .enumerate()
        {
            let first = sample.first;
            let values = fixed_array::<ORDER>(&sample.values);
            for l in 0..LANES {
                let points = fixed_array::<ORDER>(&predicted_cols[l][first..]);
                let mut prediction = 0.0;
                for j in 0..ORDER {
                    prediction += values[j] * points[j];
                }
                let e = executed_cols[l][m] - prediction;
                errors[l] = e;
                let rhs = fixed_array_mut::<ORDER>(&mut self.rhs[l * n + first..]);
                for j in 0..ORDER {
                    rhs[j] += values[j] * e;
                }
            }
        }

        for (l, &d) in dims.iter().enumerate() {
            let block = &mut self.rhs[l * n..(l + 1) * n];
            let (delta, unused) = block.split_at_mut(n_free);
            unused.fill(0.0);
            cholesky_solve_in_place(&self.normal, &self.inverse_diagonal, delta);
            let out_col = &mut out[d * n..(d + 1) * n];
            for ((c, p), dc) in out_col.iter_mut().zip(predicted_cols[l]).zip(delta.iter()) {
                *c = p + dc;
            }
        }

        let mut sum_sq = 0.0;
        let mut max_abs: f64 = 0.0;
        for (sample, errors) in self.samples.iter().zip(self.errors.chunks_exact(LANES)) {
            let first = sample.first;
            let values = fixed_array::<ORDER>(&sample.values);
            for l in 0..LANES {
                let delta = fixed_array::<ORDER>(&self.rhs[l * n + first..]);
                let mut correction = 0.0;
                for j in 0..ORDER {
                    correction += values[j] * delta[j];
                }
                let r = correction - errors[l];
                sum_sq += r * r;
                // Plain comparison (f64::max also orders NaN; a NaN result is rejected by the caller).
                if r.abs() > max_abs {
                    max_abs = r.abs();
                }
            }
        }
        (sum_sq, max_abs)
    }
}

/// CCR as one call (see the module docs for the objective): refits the first `config.n_free` control
/// points of `predicted` in the `refit_dims` columns to `executed` (M x D, row m at `executed_u[m]`).
/// Allocates a fresh workspace; a control loop should keep a [`CcrSolver`] instead.
///
/// # Errors
/// As [`CcrSolver::refit_into`].
pub fn ccr_refit(
    basis: &BSplineBasis,
    predicted: &DMatrix<f64>,
    executed_u: &[f64],
    executed: &DMatrix<f64>,
    refit_dims: &[usize],
    config: &CcrConfig,
) -> Result<CcrResult, SplineError> {
    CcrSolver::new().refit(basis, predicted, executed_u, executed, refit_dims, config)
}

/// The first `ORDER` entries of `values` as an array reference (the callers' slices always hold them:
/// a sample's basis functions `first..first + ORDER` are control points, so `first + ORDER <= N`).
fn fixed_array<const ORDER: usize>(values: &[f64]) -> &[f64; ORDER] {
    match values.first_chunk::<ORDER>() {
        Some(array) => array,
        None => unreachable!("basis span beyond the control points"),
    }
}

/// [`fixed_array`] for a mutable slice.
fn fixed_array_mut<const ORDER: usize>(values: &mut [f64]) -> &mut [f64; ORDER] {
    match values.first_chunk_mut::<ORDER>() {
        Some(array) => array,
        None => unreachable!("basis span beyond the control points"),
    }
}

/// The inputs of one refit that every dimension shares (column-major slices).
struct Problem<'a> {
    n: usize,
    n_free: usize,
    predicted: &'a [f64],
    executed: &'a [f64],
    refit_dims: &'a [usize],
}

fn validate_shapes(
    basis: &BSplineBasis,
    predicted: &DMatrix<f64>,
    executed_u: &[f64],
    executed: &DMatrix<f64>,
    out: &DMatrix<f64>,
) -> Result<(), SplineError> {
    let n = basis.num_control_points();
    let checks = [
        ("predicted control point rows", n, predicted.nrows()),
        (
            "predicted control point columns (at least)",
            1,
            predicted.ncols().min(1),
        ),
        (
            "executed sample rows (= executed_u length)",
            executed_u.len(),
            executed.nrows(),
        ),
        (
            "executed sample columns (action dimensions)",
            predicted.ncols(),
            executed.ncols(),
        ),
        ("output control point rows", n, out.nrows()),
        (
            "output control point columns",
            predicted.ncols(),
            out.ncols(),
        ),
    ];
    SplineError::check_sizes(&checks)
}

/// Overwrites the lower triangle of the row-major `size x size` matrix `a` with its Cholesky factor L
/// (A = L Lᵀ), checking every pivot against [`RANK_RTOL`] relative to the diagonal entry.
fn cholesky_in_place(a: &mut [f64], size: usize) -> Result<(), SplineError> {
    for i in 0..size {
        for j in 0..=i {
            let mut sum = a[i * size + j];
            for k in 0..j {
                sum -= a[i * size + k] * a[j * size + k];
            }
            if i == j {
                let diagonal = a[i * size + i];
                let relative_pivot = if diagonal > 0.0 { sum / diagonal } else { 0.0 };
                if relative_pivot <= RANK_RTOL {
                    return Err(SplineError::RankDeficient {
                        unknown: i,
                        relative_pivot,
                    });
                }
                a[i * size + i] = sum.sqrt();
            } else {
                a[i * size + j] = sum / a[j * size + j];
            }
        }
    }
    Ok(())
}

/// Solves L Lᵀ x = b in place, L being the lower triangle written by [`cholesky_in_place`] and
/// `inverse_diagonal` the reciprocals of its diagonal.
fn cholesky_solve_in_place(l: &[f64], inverse_diagonal: &[f64], b: &mut [f64]) {
    // The usual free-point counts get fully unrolled instances.
    match b.len() {
        2 => cholesky_solve_fixed::<2>(l, inverse_diagonal, b),
        3 => cholesky_solve_fixed::<3>(l, inverse_diagonal, b),
        4 => cholesky_solve_fixed::<4>(l, inverse_diagonal, b),
        5 => cholesky_solve_fixed::<5>(l, inverse_diagonal, b),
        6 => cholesky_solve_fixed::<6>(l, inverse_diagonal, b),
        _ => cholesky_solve_any(l, inverse_diagonal, b),
    }
}

/// [`cholesky_solve_in_place`] for any size.
fn cholesky_solve_any(l: &[f64], inverse_diagonal: &[f64], b: &mut [f64]) {
    let size = b.len();
    for i in 0..size {
        let row = &l[i * size..i * size + i];
        let sum = b[i] - row.iter().zip(&b[..i]).map(|(a, x)| a * x).sum::<f64>();
        b[i] = sum * inverse_diagonal[i];
    }
    for i in (0..size).rev() {
        let mut sum = b[i];
        for k in i + 1..size {
            sum -= l[k * size + i] * b[k];
        }
        b[i] = sum * inverse_diagonal[i];
    }
}

/// [`cholesky_solve_in_place`] for exactly `SIZE` unknowns.
fn cholesky_solve_fixed<const SIZE: usize>(l: &[f64], inverse_diagonal: &[f64], b: &mut [f64]) {
    let (Some(l), Some(inverse_diagonal), Some(b)) = (
        l.get(..SIZE * SIZE),
        inverse_diagonal.first_chunk::<SIZE>(),
        b.first_chunk_mut::<SIZE>(),
    ) else {
        cholesky_solve_any(l, inverse_diagonal, b);
        return;
    };
    let mut x = *b;
    for i in 0..SIZE {
        let mut sum = x[i];
        for k in 0..i {
            sum -= l[i * SIZE + k] * x[k];
        }
        x[i] = sum * inverse_diagonal[i];
    }
    for i in (0..SIZE).rev() {
        let mut sum = x[i];
        for k in i + 1..SIZE {
            sum -= l[k * SIZE + i] * x[k];
        }
        x[i] = sum * inverse_diagonal[i];
    }
    *b = x;
}
