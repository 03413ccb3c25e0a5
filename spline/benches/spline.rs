//! Speed of the per-chunk math at the paper's sizes (T = 40, N = 8, D = 7): the least-squares fit
//! (goal < 1 µs), CCR with 8..20 executed samples (goal < 2 µs) and single-point evaluation.

use std::hint::black_box;

use abp_spline::{BSplineBasis, CcrConfig, CcrSolver, ChunkFitter, Spline, ccr_refit};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::DMatrix;

const CHUNK_LEN: usize = 40;
const NUM_CONTROL_POINTS: usize = 8;
const DIMS: usize = 7;
const EXECUTED_SAMPLES: [usize; 4] = [8, 12, 16, 20];

fn basis() -> BSplineBasis {
    // Valid constants: the constructor cannot fail here.
    match BSplineBasis::for_chunk(3, NUM_CONTROL_POINTS, CHUNK_LEN) {
        Ok(basis) => basis,
        Err(e) => panic!("benchmark basis: {e}"),
    }
}

fn chunk() -> DMatrix<f64> {
    DMatrix::from_fn(CHUNK_LEN, DIMS, |k, d| {
        (0.11 * k as f64 + d as f64).sin() + 0.01 * ((k * 7 + d * 3) % 5) as f64
    })
}

fn bench_fit(c: &mut Criterion) {
    let Ok(fitter) = ChunkFitter::new(basis(), CHUNK_LEN) else {
        panic!("benchmark fitter");
    };
    let chunk = chunk();
    let mut out = DMatrix::zeros(NUM_CONTROL_POINTS, DIMS);
    c.bench_function("fit/T40_N8_D7/into", |b| {
        b.iter(|| fitter.fit_into(black_box(&chunk), &mut out))
    });
    c.bench_function("fit/T40_N8_D7/alloc", |b| {
        b.iter(|| fitter.fit(black_box(&chunk)))
    });
}

fn bench_ccr(c: &mut Criterion) {
    let basis = basis();
    let Ok(fitter) = ChunkFitter::new(basis.clone(), CHUNK_LEN) else {
        panic!("benchmark fitter");
    };
    let Ok(predicted) = fitter.fit(&chunk()) else {
        panic!("benchmark fit");
    };
    let dims: Vec<usize> = (0..DIMS).collect();
    let config = CcrConfig::default();
    let mut group = c.benchmark_group("ccr");
    for count in EXECUTED_SAMPLES {
        // Executed ticks at real u in [0, u_sw), u_sw = P + 2.6 steps of latency.
        let u_sw = 8.0 + 2.6;
        let us: Vec<f64> = (0..count).map(|m| u_sw * m as f64 / count as f64).collect();
        let history = DMatrix::from_fn(count, DIMS, |m, d| 0.05 * m as f64 - 0.2 * d as f64);
        let mut solver = CcrSolver::with_capacity(count, NUM_CONTROL_POINTS);
        let mut out = DMatrix::zeros(NUM_CONTROL_POINTS, DIMS);
        group.bench_with_input(BenchmarkId::new("solver_into", count), &count, |b, _| {
            b.iter(|| {
                solver.refit_into(
                    &basis,
                    black_box(&predicted),
                    black_box(&us),
                    black_box(&history),
                    &dims,
                    &config,
                    &mut out,
                )
            })
        });
        group.bench_with_input(BenchmarkId::new("ccr_refit", count), &count, |b, _| {
            b.iter(|| {
                ccr_refit(
                    &basis,
                    black_box(&predicted),
                    black_box(&us),
                    black_box(&history),
                    &dims,
                    &config,
                )
            })
        });
    }
    group.finish();
}

fn bench_eval(c: &mut Criterion) {
    let Ok(spline) = ChunkFitter::new(basis(), CHUNK_LEN).and_then(|f| f.fit_spline(&chunk()))
    else {
        panic!("benchmark spline");
    };
    let spline: Spline = spline;
    let mut out = [0.0; DIMS];
    c.bench_function("eval/position_D7", |b| {
        b.iter(|| spline.eval_into(black_box(17.3), &mut out))
    });
    c.bench_function("eval/acceleration_D7", |b| {
        b.iter(|| spline.derivative_into(black_box(17.3), 2, &mut out))
    });
}

criterion_group!(benches, bench_fit, bench_ccr, bench_eval);
criterion_main!(benches);
