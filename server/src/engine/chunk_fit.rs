//! The fit step of a raw-chunk package: each request's raw action chunk (normalized, as the chunk
//! graph returns it) is denormalized and fitted by least squares onto the spec's B-spline through the
//! pseudo-inverse precomputed at load (`abp_spline::ChunkFitter`), and the residual of the fit (RMS
//! and largest, in action units) is measured against the design matrix, also precomputed. Buffers are
//! sized once; a fit allocates nothing.

use abp_spline::ChunkFitter;

use crate::package::raw_chunk::RawChunk;
use crate::sampler::MinMax;

/// How far a fitted spline is from the chunk it was fitted to, in action units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FitResidual {
    /// Root mean square of `spline(u_j)[d] - chunk[j][d]` over every action j and dimension d.
    pub rms: f64,
    /// Largest `|spline(u_j)[d] - chunk[j][d]|`.
    pub max_abs: f64,
}

impl FitResidual {
    /// Whether both figures are finite (a chunk holding NaN or an infinity gives NaN).
    pub fn is_finite(&self) -> bool {
        self.rms.is_finite() && self.max_abs.is_finite()
    }
}

/// One worker's fit of raw chunks onto the spline.
#[derive(Debug, Clone)]
pub struct ChunkFit {
    fitter: ChunkFitter,
    /// The basis at the chunk's positions, chunk_steps x N, row-major.
    design: Vec<f64>,
    chunk_steps: usize,
    num_points: usize,
    action_dim: usize,
    /// One chunk in action units, chunk_steps x D row-major.
    chunk: Vec<f64>,
    /// One request's control points, N x D row-major.
    points: Vec<f64>,
}

impl ChunkFit {
    /// Prepares the fit of `raw`'s chunks of `action_dim` columns.
    pub fn new(raw: &RawChunk, action_dim: usize) -> Self {
        let fitter = raw.fitter.clone();
        let n = fitter.basis().num_control_points();
        let us: Vec<f64> = (0..raw.chunk_steps)
            .map(|j| (raw.first_step + j) as f64)
            .collect();
        let matrix = fitter.basis().design_matrix(&us);
        let design = (0..raw.chunk_steps)
            .flat_map(|j| (0..n).map(move |i| (j, i)))
            .map(|(j, i)| matrix[(j, i)])
            .collect();
        ChunkFit {
            fitter,
            design,
            chunk_steps: raw.chunk_steps,
            num_points: n,
            action_dim,
            chunk: vec![0.0; raw.chunk_steps * action_dim],
            points: vec![0.0; n * action_dim],
        }
    }

    /// Values of one chunk (chunk_steps x D).
    pub fn chunk_len(&self) -> usize {
        self.chunk_steps * self.action_dim
    }

    /// Values of one request's control points (N x D).
    pub fn points_len(&self) -> usize {
        self.num_points * self.action_dim
    }

    /// Fits one chunk given in normalized units (`chunk_len()` values, row-major) and writes its
    /// `points_len()` control points in action units into `out`. A chunk holding NaN or an infinity
    /// (or values whose fit overflows) gives NaN control points and a NaN residual, which the output
    /// check then refuses for this request alone. A slice of the wrong size does the same.
    pub fn fit(&mut self, normalized: &[f32], norm: &MinMax, out: &mut [f32]) -> FitResidual {
        let nan = FitResidual {
            rms: f64::NAN,
            max_abs: f64::NAN,
        };
        let d = self.action_dim;
        if normalized.len() != self.chunk.len() || out.len() != self.points.len() || d == 0 {
            out.fill(f32::NAN);
            return nan;
        }
        // Denormalize in f64 with the sampler's formula: (x + 1) / 2 * (max - min) + min.
        for (row_in, row) in normalized
            .chunks_exact(d)
            .zip(self.chunk.chunks_exact_mut(d))
        {
            for (((y, &x), &lo), &hi) in row.iter_mut().zip(row_in).zip(norm.min()).zip(norm.max())
            {
                let (lo, hi) = (f64::from(lo), f64::from(hi));
                *y = (f64::from(x) + 1.0) * 0.5 * (hi - lo) + lo;
            }
        }
        if self
            .fitter
            .fit_row_major_into(&self.chunk, d, &mut self.points)
            .is_err()
        {
            out.fill(f32::NAN);
            return nan;
        }
        for (o, &p) in out.iter_mut().zip(&self.points) {
            *o = p as f32;
        }
        self.residual()
    }

    /// The residual of the last fit: the spline at the chunk's positions against the chunk.
    fn residual(&self) -> FitResidual {
        let (n, d) = (self.num_points, self.action_dim);
        let mut sum_sq = 0.0;
        let mut max_abs: f64 = 0.0;
        for (weights, row) in self.design.chunks_exact(n).zip(self.chunk.chunks_exact(d)) {
            for (dim, &y) in row.iter().enumerate() {
                let fitted: f64 = weights
                    .iter()
                    .enumerate()
                    .map(|(i, w)| w * self.points[i * d + dim])
                    .sum();
                let r = fitted - y;
                sum_sq += r * r;
                max_abs = max_abs.max(r.abs());
            }
        }
        FitResidual {
            rms: (sum_sq / self.chunk.len() as f64).sqrt(),
            max_abs,
        }
    }
}

#[cfg(test)]
mod tests {

    use super::*;
    use crate::package::raw_chunk::{FitJson, RawChunkJson};
    use abp_proto::domain::SplineSpec;

    fn raw(first: i64, steps: usize) -> RawChunk {
        let spline = SplineSpec {
            degree: 3,
            num_control_points: 8,
            history_steps: 1,
            horizon_steps: 31,
            knots: Vec::new(),
        };
        let json = RawChunkJson {
            chunk_steps: steps,
            rate_hz: 30.0,
            start_steps: first,
            noise: None,
            fit: FitJson {
                max_rms: 0.0,
                max_abs: 0.0,
            },
        };
        RawChunk::from_json(&json, &spline, 30.0).unwrap()
    }

    fn unit_norm() -> MinMax {
        MinMax::try_new(vec![-1.0; 2], vec![1.0; 2], 2).unwrap()
    }

    #[test]
    fn a_straight_line_is_fitted_exactly_with_points_on_the_greville_abscissae() {
        // A line a(u) = 0.01 u - 0.2 (dimension 0) and 0.3 (dimension 1), sampled at u = 1..=30: its
        // control points are the line at the Greville abscissae (mean of three knots), a closed form.
        let mut fit = ChunkFit::new(&raw(0, 30), 2);
        let chunk: Vec<f32> = (1..=30)
            .flat_map(|u| [0.01 * u as f32 - 0.2, 0.3])
            .collect();
        let mut out = vec![0.0; 16];
        let r = fit.fit(&chunk, &unit_norm(), &mut out);
        assert!(r.rms < 1e-7 && r.max_abs < 1e-7, "{r:?}");
        let knots = SplineSpec::clamped_uniform_knots(3, 8, 32);
        for i in 0..8 {
            let greville = (knots[i + 1] + knots[i + 2] + knots[i + 3]) / 3.0;
            let want = 0.01 * greville - 0.2;
            assert!(
                (f64::from(out[2 * i]) - want).abs() < 1e-6,
                "{i}: {} vs {want}",
                out[2 * i]
            );
            assert!((out[2 * i + 1] - 0.3).abs() < 1e-6);
        }
    }

    #[test]
    fn residuals_are_measured_in_action_units() {
        // An alternating chunk of +-0.5 normalized on a range of width 8 is +-2 in action units. The
        // spline cannot follow it, and the RMS over the chunk cannot exceed the chunk's own RMS (2):
        // least squares never does worse than the zero spline.
        let mut fit = ChunkFit::new(&raw(0, 30), 2);
        let norm = MinMax::try_new(vec![-4.0; 2], vec![4.0; 2], 2).unwrap();
        let chunk: Vec<f32> = (0..30)
            .flat_map(|j| if j % 2 == 0 { [0.5, 0.5] } else { [-0.5, -0.5] })
            .collect();
        let mut out = vec![0.0; 16];
        let r = fit.fit(&chunk, &norm, &mut out);
        assert!(r.rms > 1.5 && r.rms <= 2.0, "{r:?}");
        assert!(r.max_abs >= r.rms, "{r:?}");
    }

    #[test]
    fn a_non_finite_chunk_or_a_wrong_size_gives_nan_points_and_residual() {
        let mut fit = ChunkFit::new(&raw(0, 30), 2);
        let mut chunk = vec![0.0f32; 60];
        chunk[17] = f32::NAN;
        let mut out = vec![0.0; 16];
        assert!(!fit.fit(&chunk, &unit_norm(), &mut out).is_finite());
        assert!(out.iter().all(|v| v.is_nan()));
        let mut out = vec![0.0; 16];
        assert!(!fit.fit(&chunk[..58], &unit_norm(), &mut out).is_finite());
        assert!(out.iter().all(|v| v.is_nan()));
    }
}
