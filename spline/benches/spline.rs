//! Speed of the per-chunk math at the paper's sizes (T = 40, N = 8, D = 7): the least-squares fit
//! (goal < 1 µs), CCR with 8..20 executed samples (goal < 2 µs) and single-point evaluation.
//!
//! Every benchmark runs twice: under criterion's wall clock (`wall/...`) and under this thread's CPU
//! time (`cpu/...`, `clock_gettime(CLOCK_THREAD_CPUTIME_ID)`), which does not count the time the
//! benchmark thread waits while other processes hold the cores of a shared machine.

// The CPU-time clock is one libc call; `clock_gettime` only writes the timespec it is given.
#![allow(unsafe_code)]

use std::hint::black_box;

use abp_spline::{BSplineBasis, CcrConfig, CcrSolver, ChunkFitter, Spline, ccr_refit};
use criterion::measurement::{Measurement, ValueFormatter, WallTime};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nalgebra::DMatrix;

/// The wall clock, whose nanosecond formatter the CPU-time measurement reuses.
static WALL_TIME: WallTime = WallTime;

/// Nanoseconds per second.
const NANOS_PER_SEC: u64 = 1_000_000_000;

/// This thread's CPU time in nanoseconds, if the clock is available.
fn thread_cpu_ns() -> Option<u64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return None;
    }
    let secs = u64::try_from(ts.tv_sec).ok()?;
    let nanos = u64::try_from(ts.tv_nsec).ok()?;
    Some(secs * NANOS_PER_SEC + nanos)
}

/// Criterion measurement of the benchmark thread's CPU time (nanoseconds).
struct ThreadCpuTime;

impl Measurement for ThreadCpuTime {
    type Intermediate = u64;
    type Value = u64;

    fn start(&self) -> u64 {
        thread_cpu_ns().unwrap_or(0)
    }

    fn end(&self, start: u64) -> u64 {
        thread_cpu_ns().unwrap_or(0).saturating_sub(start)
    }

    fn add(&self, a: &u64, b: &u64) -> u64 {
        a + b
    }

    fn zero(&self) -> u64 {
        0
    }

    fn to_f64(&self, value: &u64) -> f64 {
        *value as f64
    }

    fn formatter(&self) -> &dyn ValueFormatter {
        WALL_TIME.formatter()
    }
}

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

fn bench_fit<M: Measurement + 'static>(c: &mut Criterion<M>, clock: &str) {
    let Ok(fitter) = ChunkFitter::new(basis(), CHUNK_LEN) else {
        panic!("benchmark fitter");
    };
    let chunk = chunk();
    let mut out = DMatrix::zeros(NUM_CONTROL_POINTS, DIMS);
    c.bench_function(&format!("{clock}/fit/T40_N8_D7/into"), |b| {
        b.iter(|| fitter.fit_into(black_box(&chunk), &mut out))
    });
    c.bench_function(&format!("{clock}/fit/T40_N8_D7/alloc"), |b| {
        b.iter(|| fitter.fit(black_box(&chunk)))
    });
}

fn bench_ccr<M: Measurement + 'static>(c: &mut Criterion<M>, clock: &str) {
    let basis = basis();
    let Ok(fitter) = ChunkFitter::new(basis.clone(), CHUNK_LEN) else {
        panic!("benchmark fitter");
    };
    let Ok(predicted) = fitter.fit(&chunk()) else {
        panic!("benchmark fit");
    };
    let dims: Vec<usize> = (0..DIMS).collect();
    let config = CcrConfig::default();
    let mut group = c.benchmark_group(format!("{clock}/ccr"));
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

fn bench_eval<M: Measurement + 'static>(c: &mut Criterion<M>, clock: &str) {
    let Ok(spline) = ChunkFitter::new(basis(), CHUNK_LEN).and_then(|f| f.fit_spline(&chunk()))
    else {
        panic!("benchmark spline");
    };
    let spline: Spline = spline;
    let mut out = [0.0; DIMS];
    c.bench_function(&format!("{clock}/eval/position_D7"), |b| {
        b.iter(|| spline.eval_into(black_box(17.3), &mut out))
    });
    c.bench_function(&format!("{clock}/eval/acceleration_D7"), |b| {
        b.iter(|| spline.derivative_into(black_box(17.3), 2, &mut out))
    });
}

fn wall_clock(c: &mut Criterion) {
    bench_fit(c, "wall");
    bench_ccr(c, "wall");
    bench_eval(c, "wall");
}

fn cpu_time(c: &mut Criterion<ThreadCpuTime>) {
    if thread_cpu_ns().is_none() {
        eprintln!("no thread CPU-time clock here: skipping the cpu/ benchmarks");
        return;
    }
    bench_fit(c, "cpu");
    bench_ccr(c, "cpu");
    bench_eval(c, "cpu");
}

criterion_group!(wall, wall_clock);
criterion_group! {
    name = cpu;
    config = Criterion::default().with_measurement(ThreadCpuTime);
    targets = cpu_time
}
criterion_main!(wall, cpu);
