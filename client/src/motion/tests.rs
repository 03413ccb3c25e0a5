//! The streaming figures against their batch definitions over the whole series
//! (`abp_spline::metrics`, the reference that is checked against numpy, and the plain formulas).

use super::*;
use abp_spline::metrics;

const RATE: f64 = 30.0;

/// A run of `n` ticks on 3 dimensions: smooth motion, jitter, held stretches (stop-and-go), switches
/// with jumps, and planned values that differ from the commanded ones.
struct Run {
    commanded: Vec<Vec<f64>>,
    planned: Vec<Vec<f64>>,
    measured: Vec<Vec<f64>>,
    switches: Vec<usize>,
    time_s: Vec<f64>,
}

fn run(n: usize) -> Run {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut r = Run {
        commanded: vec![Vec::new(); 3],
        planned: vec![Vec::new(); 3],
        measured: vec![Vec::new(); 3],
        switches: Vec::new(),
        time_s: Vec::new(),
    };
    let mut offset = 0.0;
    for k in 0..n {
        if k % 37 == 5 {
            r.switches.push(k);
            offset += 0.01 * noise();
        }
        let held = (k / 50) % 4 == 3 && k % 50 < 6;
        for d in 0..3 {
            let x = if held && k > 0 {
                r.commanded[d][k - 1]
            } else {
                (0.3 * k as f64 / RATE * (d + 1) as f64).sin() + offset + 1e-3 * noise()
            };
            r.commanded[d].push(x);
            r.planned[d].push(x + 1e-4 * noise());
            r.measured[d].push(x - 1e-3);
        }
        r.time_s.push(0.5 + k as f64 / RATE);
    }
    r
}

fn feed(stats: &mut MotionStats, r: &Run) {
    for k in 0..r.time_s.len() {
        let mut rec = TickRecord::empty(3);
        rec.time_s = r.time_s[k];
        rec.flags.switched = r.switches.contains(&k);
        for d in 0..3 {
            rec.commanded[d] = r.commanded[d][k];
            rec.planned[d] = r.planned[d][k];
            rec.measured[d] = r.measured[d][k];
        }
        stats.add(&rec);
    }
}

fn limits() -> RobotProfile {
    RobotProfile {
        name: "test".to_owned(),
        joint_names: vec!["a".to_owned(), "b".to_owned(), "c".to_owned()],
        position_min: vec![-0.9, -2.0, -2.0],
        position_max: vec![0.9, 2.0, 2.0],
        max_velocity: vec![0.5, 10.0, 10.0],
        max_acceleration: vec![2.0, 1e3, 1e3],
    }
}

fn batch_jumps(series: &[Vec<f64>], dims: &[usize], switches: &[usize]) -> JumpStats {
    let values: Vec<f64> = switches
        .iter()
        .filter_map(|&s| {
            dims.iter()
                .filter_map(|&d| metrics::boundary_jump(&series[d], s).ok())
                .reduce(f64::max)
        })
        .collect();
    if values.is_empty() {
        return JumpStats::default();
    }
    JumpStats {
        count: values.len(),
        mean: values.iter().sum::<f64>() / values.len() as f64,
        max: values.iter().copied().fold(0.0, f64::max),
    }
}

#[test]
fn every_figure_equals_its_definition_over_the_whole_run() {
    let r = run(1500);
    let lim = limits();
    let jump_dims = [0, 1, 7];
    let mut stats = MotionStats::new(&lim, &jump_dims, RATE);
    feed(&mut stats, &r);
    let f = stats.figures();
    assert_eq!(stats.samples(), 1500);

    for d in 0..3 {
        let x = &r.commanded[d];
        assert_eq!(f.velocity_zcr[d], Some(metrics::velocity_zcr(x).unwrap()));
        assert_eq!(
            f.acceleration_p95[d],
            Some(metrics::acceleration_p95(x, RATE).unwrap())
        );
        let v = x
            .windows(2)
            .map(|w| (w[1] - w[0]).abs() * RATE)
            .fold(0.0, f64::max);
        assert_eq!(f.max_velocity[d], Some(v));
        let a = x
            .windows(3)
            .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs() * RATE * RATE)
            .fold(0.0, f64::max);
        assert_eq!(f.max_acceleration[d], Some(a));
        assert_eq!(
            f.boundary_jump_max[d],
            batch_jumps(&r.commanded, &[d], &r.switches).max
        );
        assert_eq!(f.final_commanded[d], *x.last().unwrap());
        assert_eq!(f.final_measured[d], *r.measured[d].last().unwrap());
    }
    assert_eq!(
        f.boundary_jump,
        batch_jumps(&r.commanded, &[0, 1], &r.switches)
    );
    assert_eq!(
        f.planned_boundary_jump,
        batch_jumps(&r.planned, &[0, 1], &r.switches)
    );
    assert!(f.boundary_jump.count > 30, "{:?}", f.boundary_jump);

    let slack = 1.0 + LIMIT_CHECK_SLACK;
    let mut position = 0;
    let mut velocity = 0;
    let mut acceleration = 0;
    for (d, x) in r.commanded.iter().enumerate() {
        position += x
            .iter()
            .filter(|v| **v < lim.position_min[d] || **v > lim.position_max[d])
            .count() as u64;
        let v_max = lim.max_velocity[d] / RATE * slack;
        velocity += x.windows(2).filter(|w| (w[1] - w[0]).abs() > v_max).count() as u64;
        let a_max = lim.max_acceleration[d] / (RATE * RATE) * slack;
        acceleration += x
            .windows(3)
            .filter(|w| (w[2] - 2.0 * w[1] + w[0]).abs() > a_max)
            .count() as u64;
    }
    // The limits of dimension 0 are tight enough to be hit, those of the others are not.
    assert!(position > 0 && velocity > 0 && acceleration > 0);
    assert_eq!(f.position_limit_violations, position);
    assert_eq!(f.velocity_limit_violations, velocity);
    assert_eq!(f.acceleration_limit_violations, acceleration);

    let n = r.time_s.len();
    let still: Vec<bool> = (0..n)
        .map(|i| i > 0 && r.commanded.iter().all(|x| x[i] == x[i - 1]))
        .collect();
    let first_switch = r.switches[0];
    let mut pauses = 0;
    let mut run_len = 0;
    for (i, s) in still.iter().enumerate() {
        if *s {
            run_len += 1;
        } else {
            if run_len >= 2 && i > first_switch {
                pauses += 1;
            }
            run_len = 0;
        }
    }
    assert!(pauses >= 5, "{pauses}");
    assert_eq!(f.still_ticks, still.iter().filter(|s| **s).count() as u64);
    assert_eq!(f.stop_and_go_pauses, pauses);
    assert_eq!(f.duration_s, r.time_s[n - 1] - r.time_s[0] + 1.0 / RATE);
}

#[test]
fn the_percentile_covers_the_newest_window_and_memory_stays_fixed() {
    let r = run(2000);
    let mut stats = MotionStats::with_window(&limits(), &[0], RATE, 300);
    let capacity: Vec<usize> = stats
        .dims
        .iter()
        .map(|d| d.accelerations.capacity())
        .collect();
    assert!(
        capacity.iter().all(|&c| (300..600).contains(&c)),
        "{capacity:?}"
    );
    feed(&mut stats, &r);
    // The buffers never grew: the memory is what the start allocated.
    assert_eq!(
        stats
            .dims
            .iter()
            .map(|d| d.accelerations.capacity())
            .collect::<Vec<_>>(),
        capacity
    );
    let f = stats.figures();
    for d in 0..3 {
        let mut all = Vec::new();
        metrics::abs_accelerations_into(&r.commanded[d], RATE, &mut all).unwrap();
        assert_eq!(stats.dims[d].accelerations.len(), 300);
        let mut newest = all[all.len() - 300..].to_vec();
        assert_eq!(
            f.acceleration_p95[d],
            Some(metrics::percentile(&mut newest, 95.0).unwrap())
        );
        // The other figures still cover the whole run.
        assert_eq!(
            f.velocity_zcr[d],
            Some(metrics::velocity_zcr(&r.commanded[d]).unwrap())
        );
    }
}

#[test]
fn short_and_non_finite_runs_leave_the_smoothness_figures_out() {
    let lim = RobotProfile {
        position_min: vec![f64::NEG_INFINITY; 3],
        position_max: vec![f64::INFINITY; 3],
        max_velocity: vec![f64::INFINITY; 3],
        max_acceleration: vec![f64::INFINITY; 3],
        ..limits()
    };
    let r = run(2);
    let mut stats = MotionStats::new(&lim, &[0], RATE);
    feed(&mut stats, &r);
    let f = stats.figures();
    assert_eq!(f.velocity_zcr, vec![None; 3]);
    assert_eq!(f.acceleration_p95, vec![None; 3]);
    assert!(f.max_velocity.iter().all(Option::is_some));
    assert_eq!(f.max_acceleration, vec![None; 3]);

    let empty = MotionStats::new(&lim, &[0], RATE).figures();
    assert_eq!(empty.duration_s, 0.0);
    assert!(empty.final_commanded.iter().all(|v| v.is_nan()));
    assert_eq!(empty.max_velocity, vec![None; 3]);

    let mut r = run(100);
    r.commanded[1][41] = f64::NAN;
    let mut stats = MotionStats::new(&lim, &[0, 1], RATE);
    feed(&mut stats, &r);
    let f = stats.figures();
    assert!(f.velocity_zcr[0].is_some() && f.velocity_zcr[2].is_some());
    assert_eq!(f.velocity_zcr[1], None);
    assert_eq!(f.acceleration_p95[1], None);
    // A switch next to the NaN still counts on the finite dimension.
    assert_eq!(
        f.boundary_jump,
        batch_jumps(&r.commanded, &[0, 1], &r.switches)
    );
}
