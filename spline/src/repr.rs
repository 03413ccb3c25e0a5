//! The paper's representation baselines (Table 2) and the smoothness comparison (Table 3).
//!
//! Each method turns a T x D chunk of actions into a compact code and back; the error of the round trip
//! is scored with [`crate::metrics`]:
//! - `bins256` ([`UniformQuantizer`]): every action value quantized to one of 256 uniform bins per
//!   dimension over the dataset's min..max of that dimension, reconstructed at the bin centre;
//! - `dct8` ([`DctTruncation`]): the first 8 coefficients of the orthonormal DCT-II of each dimension
//!   (scipy's `dct(type=2, norm="ortho")`), the rest set to zero, inverted;
//! - `bspline_discrete`: the least-squares B-spline control points quantized to 256 bins per dimension
//!   over the control points' own min..max across every evaluated chunk, then evaluated at the steps;
//! - `bspline`: the least-squares B-spline (N control points), evaluated at the steps.
//!
//! Aggregates over the evaluated chunks ([`evaluate_representations`]):
//! - `mean_err` is the mean of `|x - x̂|` over every chunk, step and dimension, and `snr_db` is
//!   `10 log10(Σx² / Σ(x - x̂)²)` with both sums over every chunk, step and dimension;
//! - smoothness compares `raw`, the chunk's own actions, with `bspline`, the fitted curve sampled at the
//!   same integer steps `u = 0..T-1`: `zcr` is the velocity zero-crossing rate averaged over every
//!   (chunk, dimension) pair and `acc_p95` the 95th percentile of |second difference| · rate² over every
//!   chunk, interior step and dimension, in action units per s².

use nalgebra::DMatrix;

use crate::basis::BSplineBasis;
use crate::fit::ChunkFitter;
use crate::metrics::{
    ACCELERATION_PERCENTILE, ErrorAccumulator, abs_accelerations_into, percentile,
    velocity_sign_changes,
};
use crate::{Spline, SplineError};

/// Bins per dimension of the quantized baselines.
pub const QUANTIZATION_BINS: usize = 256;

/// DCT-II coefficients kept per dimension.
pub const DCT_COEFFICIENTS: usize = 8;

/// Uniform scalar quantization per dimension: `bins` equal bins over `[min_d, max_d]`, reconstructed
/// at the bin centre. Values outside the range fall in the end bins; a dimension with `min_d == max_d`
/// reconstructs every value as `min_d`.
#[derive(Debug, Clone, PartialEq)]
pub struct UniformQuantizer {
    min: Vec<f64>,
    max: Vec<f64>,
    bins: usize,
}

impl UniformQuantizer {
    /// A quantizer with the given per-dimension ranges.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if `min` and `max` differ in length; [`SplineError::NonFinite`]
    /// on NaN or infinite bounds; [`SplineError::InvalidParameter`] if `bins` is 0 or `min_d > max_d`.
    pub fn new(min: Vec<f64>, max: Vec<f64>, bins: usize) -> Result<Self, SplineError> {
        if min.len() != max.len() {
            return Err(SplineError::ShapeMismatch {
                what: "quantizer max length",
                expected: min.len(),
                actual: max.len(),
            });
        }
        if min.iter().chain(&max).any(|v| !v.is_finite()) {
            return Err(SplineError::NonFinite {
                what: "quantizer range",
            });
        }
        if bins == 0 {
            return Err(SplineError::InvalidParameter {
                what: "bins",
                value: 0.0,
                reason: "must be at least 1",
            });
        }
        if let Some((lo, _)) = min.iter().zip(&max).find(|(lo, hi)| lo > hi) {
            return Err(SplineError::InvalidParameter {
                what: "quantizer min",
                value: *lo,
                reason: "must not exceed max",
            });
        }
        Ok(Self { min, max, bins })
    }

    /// A quantizer over the per-column min..max of every matrix given (all with the same columns).
    ///
    /// # Errors
    /// [`SplineError::TooShort`] if there are no rows at all; [`SplineError::ShapeMismatch`] if the
    /// column counts differ; otherwise as [`UniformQuantizer::new`].
    pub fn from_data<'a>(
        matrices: impl IntoIterator<Item = &'a DMatrix<f64>>,
        bins: usize,
    ) -> Result<Self, SplineError> {
        let mut min: Vec<f64> = Vec::new();
        let mut max: Vec<f64> = Vec::new();
        let mut rows = 0;
        for m in matrices {
            if m.nrows() == 0 {
                continue;
            }
            if rows == 0 {
                min = vec![f64::INFINITY; m.ncols()];
                max = vec![f64::NEG_INFINITY; m.ncols()];
            } else if m.ncols() != min.len() {
                return Err(SplineError::ShapeMismatch {
                    what: "quantizer data columns",
                    expected: min.len(),
                    actual: m.ncols(),
                });
            }
            for (d, column) in m.column_iter().enumerate() {
                min[d] = min[d].min(column.min());
                max[d] = max[d].max(column.max());
            }
            rows += m.nrows();
        }
        if rows == 0 {
            return Err(SplineError::TooShort {
                what: "quantizer range data",
                min: 1,
                len: 0,
            });
        }
        Self::new(min, max, bins)
    }

    /// The number of dimensions.
    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// The bin index of `value` in dimension `dim` (`0..bins`).
    pub fn index(&self, dim: usize, value: f64) -> usize {
        let (lo, hi) = (self.min[dim], self.max[dim]);
        if hi <= lo {
            return 0;
        }
        let width = (hi - lo) / self.bins as f64;
        let raw = ((value - lo) / width).floor();
        // Saturating float-to-int conversion; the top edge (value == max) belongs to the last bin.
        (raw.max(0.0) as usize).min(self.bins - 1)
    }

    /// The centre of bin `index` in dimension `dim`.
    pub fn centre(&self, dim: usize, index: usize) -> f64 {
        let (lo, hi) = (self.min[dim], self.max[dim]);
        if hi <= lo {
            return lo;
        }
        let width = (hi - lo) / self.bins as f64;
        lo + (index as f64 + 0.5) * width
    }

    /// Quantizes every entry of `values` (column d in dimension d) and returns the reconstruction.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if `values` does not have one column per dimension.
    pub fn reconstruct(&self, values: &DMatrix<f64>) -> Result<DMatrix<f64>, SplineError> {
        if values.ncols() != self.dim() {
            return Err(SplineError::ShapeMismatch {
                what: "quantized columns",
                expected: self.dim(),
                actual: values.ncols(),
            });
        }
        Ok(DMatrix::from_fn(values.nrows(), values.ncols(), |r, d| {
            self.centre(d, self.index(d, values[(r, d)]))
        }))
    }
}

/// Truncated orthonormal DCT-II: keeps the first K coefficients of each column of a T-step chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct DctTruncation {
    /// T x K: column k is the k-th orthonormal DCT-II basis vector.
    basis: DMatrix<f64>,
}

impl DctTruncation {
    /// The first `coefficients` DCT-II basis vectors of length `len`:
    /// `C[n, k] = s_k cos(π k (2n + 1) / (2T))`, `s_0 = sqrt(1/T)`, `s_k = sqrt(2/T)`.
    ///
    /// # Errors
    /// [`SplineError::InvalidParameter`] unless `1 <= coefficients <= len`.
    pub fn new(len: usize, coefficients: usize) -> Result<Self, SplineError> {
        if coefficients == 0 || coefficients > len {
            return Err(SplineError::InvalidParameter {
                what: "DCT coefficients",
                value: coefficients as f64,
                reason: "must be in 1..=chunk length",
            });
        }
        let t = len as f64;
        let basis = DMatrix::from_fn(len, coefficients, |n, k| {
            let scale = if k == 0 {
                (1.0 / t).sqrt()
            } else {
                (2.0 / t).sqrt()
            };
            scale * (std::f64::consts::PI * k as f64 * (2 * n + 1) as f64 / (2.0 * t)).cos()
        });
        Ok(Self { basis })
    }

    /// The K x D coefficients of a T x D chunk.
    ///
    /// # Errors
    /// [`SplineError::ShapeMismatch`] if the chunk does not have T rows.
    pub fn coefficients(&self, chunk: &DMatrix<f64>) -> Result<DMatrix<f64>, SplineError> {
        if chunk.nrows() != self.basis.nrows() {
            return Err(SplineError::ShapeMismatch {
                what: "DCT chunk rows",
                expected: self.basis.nrows(),
                actual: chunk.nrows(),
            });
        }
        Ok(self.basis.tr_mul(chunk))
    }

    /// The chunk rebuilt from its first K coefficients.
    ///
    /// # Errors
    /// As [`DctTruncation::coefficients`].
    pub fn reconstruct(&self, chunk: &DMatrix<f64>) -> Result<DMatrix<f64>, SplineError> {
        Ok(&self.basis * self.coefficients(chunk)?)
    }
}

/// The spline and sampling parameters of a representation benchmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReprConfig {
    /// Spline degree (3).
    pub degree: usize,
    /// Control points per chunk N (8).
    pub num_control_points: usize,
    /// Steps per chunk T (40).
    pub chunk_len: usize,
    /// Control rate, for accelerations in units per s² (30 Hz).
    pub rate_hz: f64,
}

/// One method's reconstruction accuracy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MethodScore {
    /// Mean absolute error over every chunk, step and dimension (action units).
    pub mean_abs_error: f64,
    /// Pooled SNR in dB.
    pub snr_db: f64,
}

/// One trajectory family's smoothness.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothness {
    /// Mean velocity zero-crossing rate over every (chunk, dimension).
    pub zcr: f64,
    /// 95th percentile of |acceleration| in action units per s².
    pub acc_p95: f64,
}

/// Tables 2 and 3 for one set of chunks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReprReport {
    /// The number of chunks evaluated.
    pub chunks: usize,
    /// 256-bin quantization of the actions.
    pub bins256: MethodScore,
    /// First 8 DCT-II coefficients.
    pub dct8: MethodScore,
    /// B-spline with 256-bin quantized control points.
    pub bspline_discrete: MethodScore,
    /// Continuous B-spline.
    pub bspline: MethodScore,
    /// Smoothness of the raw actions.
    pub raw_smoothness: Smoothness,
    /// Smoothness of the fitted B-spline sampled at the steps.
    pub bspline_smoothness: Smoothness,
}

/// Accumulates the smoothness of many T x D trajectories.
#[derive(Debug, Default)]
struct SmoothnessAccumulator {
    sign_changes: usize,
    pairs: usize,
    abs_accelerations: Vec<f64>,
}

impl SmoothnessAccumulator {
    fn add(&mut self, trajectory: &DMatrix<f64>, rate_hz: f64) -> Result<(), SplineError> {
        for column in trajectory.column_iter() {
            let samples = column.as_slice();
            let (changes, pairs) = velocity_sign_changes(samples)?;
            self.sign_changes += changes;
            self.pairs += pairs;
            abs_accelerations_into(samples, rate_hz, &mut self.abs_accelerations)?;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<Smoothness, SplineError> {
        Ok(Smoothness {
            zcr: self.sign_changes as f64 / self.pairs as f64,
            acc_p95: percentile(&mut self.abs_accelerations, ACCELERATION_PERCENTILE)?,
        })
    }
}

fn score(acc: &ErrorAccumulator) -> MethodScore {
    MethodScore {
        mean_abs_error: acc.mean_abs_error(),
        snr_db: acc.snr_db(),
    }
}

/// Runs every baseline on `chunks` (each T x D) and scores them (see the module docs).
/// `action_range` is the quantizer over the dataset's per-dimension min..max (for `bins256`).
///
/// # Errors
/// [`SplineError::TooShort`] without chunks; [`SplineError::ShapeMismatch`] if a chunk is not T x D;
/// [`SplineError::NonFinite`] on NaN or infinite actions; spline construction errors from `config`.
pub fn evaluate_representations(
    chunks: &[DMatrix<f64>],
    action_range: &UniformQuantizer,
    config: &ReprConfig,
) -> Result<ReprReport, SplineError> {
    if chunks.is_empty() {
        return Err(SplineError::TooShort {
            what: "representation benchmark chunks",
            min: 1,
            len: 0,
        });
    }
    let basis =
        BSplineBasis::for_chunk(config.degree, config.num_control_points, config.chunk_len)?;
    let fitter = ChunkFitter::new(basis.clone(), config.chunk_len)?;
    let dct = DctTruncation::new(config.chunk_len, DCT_COEFFICIENTS)?;
    let design = basis.design_matrix(&(0..config.chunk_len).map(|k| k as f64).collect::<Vec<_>>());

    // First pass: fits (the control point quantizer needs their range over every chunk).
    let control_points = chunks
        .iter()
        .map(|chunk| {
            if chunk.ncols() != action_range.dim() {
                return Err(SplineError::ShapeMismatch {
                    what: "chunk columns",
                    expected: action_range.dim(),
                    actual: chunk.ncols(),
                });
            }
            fitter.fit(chunk)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let control_range = UniformQuantizer::from_data(&control_points, QUANTIZATION_BINS)?;

    let mut bins = ErrorAccumulator::default();
    let mut dct8 = ErrorAccumulator::default();
    let mut discrete = ErrorAccumulator::default();
    let mut continuous = ErrorAccumulator::default();
    let mut raw_smoothness = SmoothnessAccumulator::default();
    let mut spline_smoothness = SmoothnessAccumulator::default();
    for (chunk, points) in chunks.iter().zip(&control_points) {
        let x = chunk.as_slice();
        bins.add(x, action_range.reconstruct(chunk)?.as_slice())?;
        dct8.add(x, dct.reconstruct(chunk)?.as_slice())?;
        let quantized = Spline::new(basis.clone(), control_range.reconstruct(points)?)?;
        discrete.add(x, (&design * quantized.control_points()).as_slice())?;
        let curve = &design * points;
        continuous.add(x, curve.as_slice())?;
        raw_smoothness.add(chunk, config.rate_hz)?;
        spline_smoothness.add(&curve, config.rate_hz)?;
    }
    Ok(ReprReport {
        chunks: chunks.len(),
        bins256: score(&bins),
        dct8: score(&dct8),
        bspline_discrete: score(&discrete),
        bspline: score(&continuous),
        raw_smoothness: raw_smoothness.finish()?,
        bspline_smoothness: spline_smoothness.finish()?,
    })
}

#[cfg(test)]
mod tests {
    // Test code: unexpected errors should fail loudly.

    use super::*;

    #[test]
    fn quantizer_reconstructs_at_bin_centres() {
        let q = UniformQuantizer::new(vec![0.0, 5.0], vec![2.56, 5.0], 256).unwrap();
        // Width 0.01: 0.014 lies in bin 1 (centre 0.015); the top edge falls in the last bin.
        assert_eq!(q.index(0, 0.014), 1);
        assert!((q.centre(0, 1) - 0.015).abs() < 1e-12);
        assert_eq!(q.index(0, 2.56), 255);
        assert_eq!(q.index(0, -3.0), 0);
        assert_eq!(q.index(0, 9.0), 255);
        // A constant dimension reconstructs exactly.
        assert_eq!(q.centre(1, q.index(1, 5.0)), 5.0);
        let m = DMatrix::from_row_slice(2, 2, &[0.014, 5.0, 1.0, 5.0]);
        let r = q.reconstruct(&m).unwrap();
        assert!((r[(0, 0)] - 0.015).abs() < 1e-12 && (r[(1, 0)] - 1.005).abs() < 1e-12);
        // The worst-case error is half a bin.
        let err = (0..1000)
            .map(|i| {
                let v = 2.56 * i as f64 / 999.0;
                (q.centre(0, q.index(0, v)) - v).abs()
            })
            .fold(0.0, f64::max);
        assert!(err <= 0.005 + 1e-12);
        assert!(UniformQuantizer::new(vec![1.0], vec![0.0], 256).is_err());
    }

    #[test]
    fn dct_basis_is_orthonormal_and_keeps_low_frequencies() {
        let dct = DctTruncation::new(40, 8).unwrap();
        let gram = dct.basis.tr_mul(&dct.basis);
        assert!((gram - DMatrix::<f64>::identity(8, 8)).abs().max() < 1e-12);
        // A signal made of the kept basis vectors comes back exactly.
        let signal = &dct.basis * DMatrix::from_fn(8, 2, |k, d| (k + d) as f64 - 3.0);
        let back = dct.reconstruct(&signal).unwrap();
        assert!((back - &signal).abs().max() < 1e-12);
        assert!(DctTruncation::new(4, 8).is_err());
    }

    #[test]
    fn a_cubic_chunk_is_exact_for_the_continuous_spline() {
        let config = ReprConfig {
            degree: 3,
            num_control_points: 8,
            chunk_len: 40,
            rate_hz: 30.0,
        };
        let chunk = DMatrix::from_fn(40, 2, |k, d| {
            let u = k as f64 / 39.0;
            0.5 * u * u * u - u + d as f64
        });
        let range = UniformQuantizer::from_data([&chunk], 256).unwrap();
        let report = evaluate_representations(&[chunk], &range, &config).unwrap();
        assert_eq!(report.chunks, 1);
        assert!(report.bspline.mean_abs_error < 1e-12);
        assert!(report.bspline.snr_db > 200.0);
        assert!(report.bspline_discrete.mean_abs_error > report.bspline.mean_abs_error);
        assert!(report.bins256.mean_abs_error > 0.0 && report.dct8.mean_abs_error > 0.0);
        // The velocity 1.5 u² - 1 changes sign once per dimension: 1 of the 38 velocity pairs.
        assert_eq!(report.raw_smoothness.zcr, 1.0 / 38.0);
        assert_eq!(report.bspline_smoothness.zcr, 1.0 / 38.0);
        assert!((report.raw_smoothness.acc_p95 - report.bspline_smoothness.acc_p95).abs() < 1e-6);
        assert!(evaluate_representations(&[], &range, &config).is_err());
    }
}
