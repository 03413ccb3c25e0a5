//! Clamped uniform B-spline bases: the knot vector of DESIGN.md, Cox–de Boor evaluation of the basis
//! functions and their derivatives at any real `u`, and design matrices.

use std::sync::Arc;

use nalgebra::DMatrix;

use crate::SplineError;

/// The highest supported degree (stack buffers for the basis values are sized from it).
pub const MAX_DEGREE: usize = 7;

/// The number of non-zero basis functions at a point for the highest degree.
pub const MAX_ORDER: usize = MAX_DEGREE + 1;

/// The degree DESIGN.md uses (cubic).
pub const DEFAULT_DEGREE: usize = 3;

/// The non-zero basis functions (or one of their derivatives) at one `u`.
///
/// For degree p exactly p + 1 consecutive basis functions can be non-zero at a point: `values[j]` is
/// the value of basis function `first + j` for `j` in `0..=degree`; the entries above `degree` are zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BasisValues {
    /// Index of the first non-zero basis function (= control point index).
    pub first: usize,
    /// The values of basis functions `first..=first + degree` (the rest are zero).
    pub values: [f64; MAX_ORDER],
}

/// A clamped uniform B-spline basis of a given degree with N basis functions over `u` in `[0, domain_end]`.
///
/// Knots (DESIGN.md, "Spline conventions"): the breakpoints are `linspace(0, domain_end, N - p + 1)`,
/// and each end knot is repeated so that it has multiplicity p + 1, giving N + p + 1 knots. This is the
/// knot vector that scipy's `make_lsq_spline` is given in the reference computation, and evaluation
/// matches scipy's `BSpline` at every `u` in the domain, the end point included (where the curve equals
/// the last control point). Positions outside the domain are clamped to it: the spline is never
/// extrapolated. Cloning is cheap (the knots are shared).
#[derive(Debug, Clone, PartialEq)]
pub struct BSplineBasis {
    degree: usize,
    num_control_points: usize,
    domain_end: f64,
    knots: Arc<[f64]>,
    /// Segments per unit of u, `(N - p) / domain_end`, for the direct span lookup.
    inverse_step: f64,
    /// Reciprocal knot differences of Cox–de Boor, per span: the u-independent denominators
    /// `knots[s + r + 1] - knots[s + 1 + r - j]` for j in 1..=p, r in 0..j, so evaluation never divides.
    inverse_differences: Arc<[f64]>,
}

/// Index of the (j, r) denominator within one span's block of reciprocal knot differences.
const fn triangle_index(j: usize, r: usize) -> usize {
    j * (j - 1) / 2 + r
}

impl BSplineBasis {
    /// Builds the clamped uniform basis of `degree` with `num_control_points` functions on `[0, domain_end]`.
    ///
    /// # Errors
    /// [`SplineError::InvalidDegree`] for degree 0 or above [`MAX_DEGREE`],
    /// [`SplineError::TooFewControlPoints`] for fewer than degree + 1 points,
    /// [`SplineError::InvalidDomain`] unless `domain_end` is finite and positive.
    pub fn clamped_uniform(
        degree: usize,
        num_control_points: usize,
        domain_end: f64,
    ) -> Result<Self, SplineError> {
        if degree == 0 || degree > MAX_DEGREE {
            return Err(SplineError::InvalidDegree {
                degree,
                max: MAX_DEGREE,
            });
        }
        if num_control_points < degree + 1 {
            return Err(SplineError::TooFewControlPoints {
                num_control_points,
                degree,
            });
        }
        if !(domain_end.is_finite() && domain_end > 0.0) {
            return Err(SplineError::InvalidDomain { domain_end });
        }
        // Same arithmetic as numpy.linspace: start + i * (stop - start) / div, last point set to stop.
        let segments = num_control_points - degree;
        let step = domain_end / segments as f64;
        let mut knots = Vec::with_capacity(num_control_points + degree + 1);
        knots.extend(std::iter::repeat_n(0.0, degree + 1));
        knots.extend((1..segments).map(|i| i as f64 * step));
        knots.extend(std::iter::repeat_n(domain_end, degree + 1));
        let block = triangle_index(degree + 1, 0);
        let mut inverse_differences = vec![0.0; (num_control_points - degree) * block];
        for span in degree..num_control_points {
            for j in 1..=degree {
                for r in 0..j {
                    // Positive: the interval contains the non-empty span [knots[span], knots[span + 1]].
                    let difference = knots[span + r + 1] - knots[span + 1 + r - j];
                    inverse_differences[(span - degree) * block + triangle_index(j, r)] =
                        1.0 / difference;
                }
            }
        }
        Ok(Self {
            degree,
            num_control_points,
            domain_end,
            knots: knots.into(),
            inverse_step: segments as f64 / domain_end,
            inverse_differences: inverse_differences.into(),
        })
    }

    /// The basis for a chunk of `chunk_len` steps: domain `[0, chunk_len - 1]` (one unit of `u` per step).
    ///
    /// # Errors
    /// As [`BSplineBasis::clamped_uniform`]; a chunk shorter than 2 steps has an empty domain.
    pub fn for_chunk(
        degree: usize,
        num_control_points: usize,
        chunk_len: usize,
    ) -> Result<Self, SplineError> {
        Self::clamped_uniform(
            degree,
            num_control_points,
            chunk_len.saturating_sub(1) as f64,
        )
    }

    /// The full knot vector (N + degree + 1 entries, non-decreasing).
    pub fn knots(&self) -> &[f64] {
        &self.knots
    }

    /// The polynomial degree p.
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// The number of basis functions (= control points) N.
    pub fn num_control_points(&self) -> usize {
        self.num_control_points
    }

    /// The end of the domain `[0, domain_end]`.
    pub fn domain_end(&self) -> f64 {
        self.domain_end
    }

    /// Clamps `u` into the domain (NaN stays NaN).
    pub fn clamp_u(&self, u: f64) -> f64 {
        u.clamp(0.0, self.domain_end)
    }

    /// The knot span index k with `knots[k] <= u < knots[k + 1]`, in `degree..N`; the domain end maps
    /// to the last non-empty span, as in scipy. `u` must already be clamped and not NaN.
    fn span(&self, u: f64) -> usize {
        let knots = &self.knots;
        let (p, n) = (self.degree, self.num_control_points);
        if u >= knots[n] {
            return n - 1;
        }
        // The breakpoints are uniform: guess the span directly, then correct the rounding (at most a
        // step either way) against the stored knots, so the answer is exactly the knot search's.
        let guess = (u * self.inverse_step) as usize; // saturating: u >= 0 here
        let mut span = (p + guess).min(n - 1);
        while span > p && u < knots[span] {
            span -= 1;
        }
        while span < n - 1 && u >= knots[span + 1] {
            span += 1;
        }
        span
    }

    /// The basis values at a finite `u` already inside the domain (CCR validates its positions once).
    pub(crate) fn values_in_domain(&self, u: f64) -> BasisValues {
        let span = self.span(u);
        BasisValues {
            first: span - self.degree,
            values: self.values_at_span(span, u),
        }
    }

    /// The non-zero basis functions' `order`-th derivative with respect to `u` at `u` (clamped into the
    /// domain). Order 0 gives the values; orders above the degree give zeros. Allocates nothing.
    ///
    /// # Errors
    /// [`SplineError::NonFinite`] if `u` is NaN.
    pub fn evaluate(&self, u: f64, order: usize) -> Result<BasisValues, SplineError> {
        if u.is_nan() {
            return Err(SplineError::NonFinite { what: "u" });
        }
        let u = self.clamp_u(u);
        let span = self.span(u);
        let first = span - self.degree;
        let values = if order == 0 {
            self.values_at_span(span, u)
        } else if order <= self.degree {
            self.derivatives_at_span(span, u, order)[order]
        } else {
            [0.0; MAX_ORDER]
        };
        Ok(BasisValues { first, values })
    }

    /// Cox–de Boor (Piegl & Tiller, The NURBS Book, algorithm A2.2): the values of basis functions
    /// `span - p ..= span` at `u`, with the denominators' reciprocals precomputed.
    fn values_at_span(&self, span: usize, u: f64) -> [f64; MAX_ORDER] {
        // One instance per degree, so that the triangular loops unroll completely.
        match self.degree {
            1 => self.values_at_span_fixed::<1>(span, u),
            2 => self.values_at_span_fixed::<2>(span, u),
            3 => self.values_at_span_fixed::<3>(span, u),
            4 => self.values_at_span_fixed::<4>(span, u),
            5 => self.values_at_span_fixed::<5>(span, u),
            6 => self.values_at_span_fixed::<6>(span, u),
            _ => self.values_at_span_fixed::<MAX_DEGREE>(span, u),
        }
    }

    /// [`BSplineBasis::values_at_span`] for degree `P` (= `self.degree`).
    fn values_at_span_fixed<const P: usize>(&self, span: usize, u: f64) -> [f64; MAX_ORDER] {
        let block = triangle_index(P + 1, 0);
        // knots[span + 1 - P ..= span + P], re-indexed from 0: knot span + i - P + 1 is local[i].
        let local = &self.knots[span + 1 - P..span + P + 1];
        let inverse = &self.inverse_differences[(span - P) * block..(span - P + 1) * block];
        let mut values = [0.0; MAX_ORDER];
        let mut left = [0.0; MAX_ORDER];
        let mut right = [0.0; MAX_ORDER];
        values[0] = 1.0;
        for j in 1..=P {
            left[j] = u - local[P - j];
            right[j] = local[P + j - 1] - u;
            let mut saved = 0.0;
            for r in 0..j {
                // values[r] / (right[r + 1] + left[j - r]), the sum being a knot difference.
                let temp = values[r] * inverse[triangle_index(j, r)];
                values[r] = saved + right[r + 1] * temp;
                saved = left[j - r] * temp;
            }
            values[j] = saved;
        }
        values
    }

    /// Cox–de Boor with derivatives (Piegl & Tiller, The NURBS Book, algorithm A2.3): row k of the result
    /// holds the k-th derivatives of basis functions `span - p ..= span`, for k in `0..=max_order`.
    fn derivatives_at_span(
        &self,
        span: usize,
        u: f64,
        max_order: usize,
    ) -> [[f64; MAX_ORDER]; MAX_ORDER] {
        let p = self.degree;
        let knots = &self.knots;
        // ndu: upper triangle holds basis functions of rising degree, lower triangle knot differences.
        let mut ndu = [[0.0; MAX_ORDER]; MAX_ORDER];
        let mut left = [0.0; MAX_ORDER];
        let mut right = [0.0; MAX_ORDER];
        ndu[0][0] = 1.0;
        for j in 1..=p {
            left[j] = u - knots[span + 1 - j];
            right[j] = knots[span + j] - u;
            let mut saved = 0.0;
            for r in 0..j {
                ndu[j][r] = right[r + 1] + left[j - r];
                let temp = ndu[r][j - 1] / ndu[j][r];
                ndu[r][j] = saved + right[r + 1] * temp;
                saved = left[j - r] * temp;
            }
            ndu[j][j] = saved;
        }
        let mut ders = [[0.0; MAX_ORDER]; MAX_ORDER];
        for j in 0..=p {
            ders[0][j] = ndu[j][p];
        }
        let mut a = [[0.0; MAX_ORDER]; 2];
        for r in 0..=p {
            let (mut s1, mut s2) = (0usize, 1usize);
            a[0][0] = 1.0;
            for k in 1..=max_order {
                let mut d = 0.0;
                let pk = p - k;
                if r >= k {
                    let rk = r - k;
                    a[s2][0] = a[s1][0] / ndu[pk + 1][rk];
                    d = a[s2][0] * ndu[rk][pk];
                }
                // j runs over 1..=j2 where the terms exist: rk + j >= 0 and r + j - k <= pk.
                let j1 = if r + 1 >= k { 1 } else { k - r };
                let j2 = if r <= pk + 1 { k - 1 } else { p - r };
                for j in j1..=j2 {
                    let rkj = r + j - k;
                    a[s2][j] = (a[s1][j] - a[s1][j - 1]) / ndu[pk + 1][rkj];
                    d += a[s2][j] * ndu[rkj][pk];
                }
                if r <= pk {
                    a[s2][k] = -a[s1][k - 1] / ndu[pk + 1][r];
                    d += a[s2][k] * ndu[r][pk];
                }
                ders[k][r] = d;
                std::mem::swap(&mut s1, &mut s2);
            }
        }
        let mut factor = p as f64;
        for (k, row) in ders.iter_mut().enumerate().take(max_order + 1).skip(1) {
            for value in row.iter_mut().take(p + 1) {
                *value *= factor;
            }
            factor *= (p - k) as f64;
        }
        ders
    }

    /// The M x N design matrix: entry (m, i) is basis function i at `us[m]` (clamped into the domain).
    /// A NaN position gives a row of NaN.
    pub fn design_matrix(&self, us: &[f64]) -> DMatrix<f64> {
        self.derivative_design_matrix(us, 0)
    }

    /// The M x N matrix of the basis functions' `order`-th derivatives at `us` (clamped into the domain).
    /// A NaN position gives a row of NaN.
    pub fn derivative_design_matrix(&self, us: &[f64], order: usize) -> DMatrix<f64> {
        let mut matrix = DMatrix::zeros(us.len(), self.num_control_points);
        for (m, &u) in us.iter().enumerate() {
            match self.evaluate(u, order) {
                Ok(basis) => {
                    for j in 0..=self.degree {
                        matrix[(m, basis.first + j)] = basis.values[j];
                    }
                }
                Err(_) => matrix.row_mut(m).fill(f64::NAN),
            }
        }
        matrix
    }
}
