use super::*;
use crate::episode::{EpisodeConfig, run_episode_with};
use abp_robot::sim::{SimArm, SimConfig};
use abp_robot::{Robot, RobotError};
use std::time::Duration;

const DT: f64 = 1.0 / 30.0;

fn spec() -> ActionNoiseSpec {
    "joints=0.01:0.02:0.03:0.04:0.05:0.06,gripper=0.07,tau=0.4"
        .parse()
        .unwrap()
}

#[test]
fn the_spec_parses_and_prints_back() {
    let s = spec();
    assert_eq!(s.joint_std_rad, [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]);
    assert_eq!(s.gripper_std, 0.07);
    assert_eq!(s.correlation_time_s, 0.4);
    assert_eq!(s.to_string().parse::<ActionNoiseSpec>().unwrap(), s);
    let one: ActionNoiseSpec = "joints=0.02".parse().unwrap();
    assert_eq!(one.joint_std_rad, [0.02; NUM_JOINTS]);
    assert_eq!(one.gripper_std, 0.0);
    assert_eq!(one.correlation_time_s, DEFAULT_CORRELATION_TIME_S);
    assert_eq!(one.to_string(), "joints=0.02,gripper=0,tau=0.5");
    for bad in [
        "joints=0.1:0.2",
        "joints=x",
        "tau=0",
        "gripper=-1",
        "speed=3",
        "joints",
    ] {
        assert!(bad.parse::<ActionNoiseSpec>().is_err(), "{bad}");
    }
}

/// Over many independent episodes, each dimension's noise at tick k has the closed-form variance
/// `σ² (1 - a^{2k})` and the covariance between ticks k and k + L is `a^L Var(n_k)`.
#[test]
fn the_noise_has_the_ou_variance_and_correlation() {
    let s = spec();
    let a = (-DT / s.correlation_time_s).exp();
    let std = s.std();
    let (k, lag) = (6_usize, 9_usize);
    let runs = 20_000;
    let mut sum_kk = [0.0; ACTION_DIM];
    let mut sum_kl = [0.0; ACTION_DIM];
    let mut sum_late = [0.0; ACTION_DIM];
    for run in 0..runs {
        let mut noise = ActionNoise::new(&s, DT, noise_seed(run));
        let values: Vec<[f64; ACTION_DIM]> = (0..=200).map(|_| noise.next_value()).collect();
        assert_eq!(values[0], [0.0; ACTION_DIM]);
        for d in 0..ACTION_DIM {
            sum_kk[d] += values[k][d] * values[k][d];
            sum_kl[d] += values[k][d] * values[k + lag][d];
            sum_late[d] += values[200][d] * values[200][d];
        }
    }
    for d in 0..ACTION_DIM {
        let var_k = std[d] * std[d] * (1.0 - a.powi(2 * k as i32));
        let cov = a.powi(lag as i32) * var_k;
        let n = runs as f64;
        // Sample variance of a normal: relative standard error sqrt(2 / n) = 1 %; 4 of them.
        let got = sum_kk[d] / n;
        assert!(
            (got / var_k - 1.0).abs() < 0.04,
            "dim {d}: var {got} vs {var_k}"
        );
        let got = sum_kl[d] / n;
        // The covariance's standard error is at most sqrt((1 + ρ²) / n) Var: 4 of them.
        assert!(
            (got - cov).abs() < 4.0 * var_k * (2.0 / n).sqrt(),
            "dim {d}: cov {got} vs {cov}"
        );
        // 200 ticks = 6.7 s = 17 τ: settled at σ².
        let settled = sum_late[d] / n;
        let var = std[d] * std[d];
        assert!(
            (settled / var - 1.0).abs() < 0.04,
            "dim {d}: {settled} vs {var}"
        );
    }
}

#[test]
fn the_same_seed_draws_the_same_noise() {
    let s = spec();
    let draw = |seed| {
        let mut noise = ActionNoise::new(&s, DT, seed);
        (0..50).map(|_| noise.next_value()).collect::<Vec<_>>()
    };
    assert_eq!(draw(noise_seed(7)), draw(noise_seed(7)));
    assert_ne!(draw(noise_seed(7)), draw(noise_seed(8)));
}

/// The executed commands of a noisy kinematic episode: what the arm was sent, tick by tick.
struct Logged {
    arm: SimArm,
    sent: Vec<Vec<f64>>,
}

impl Robot for Logged {
    fn profile(&self) -> &abp_robot::RobotProfile {
        self.arm.profile()
    }
    fn start(&mut self, now: Duration) -> Result<(), RobotError> {
        self.arm.start(now)
    }
    fn read_state(&mut self, now: Duration, out: &mut [f64]) -> Result<(), RobotError> {
        self.arm.read_state(now, out)
    }
    fn command(&mut self, now: Duration, target: &[f64]) -> Result<(), RobotError> {
        self.sent.push(target.to_vec());
        self.arm.command(now, target)
    }
    fn stop(&mut self, now: Duration) -> Result<(), RobotError> {
        self.arm.stop(now)
    }
}

fn logged_episode(
    noise: Option<ActionNoiseSpec>,
    seed: u64,
) -> (crate::episode::EpisodeOutcome, Vec<Vec<f64>>) {
    let mut config = EpisodeConfig::with_rps(0.1);
    config.action_noise = noise;
    let arm_config = SimConfig {
        seed: crate::seed::derive_seed(seed, 2),
        ..config.arm.clone()
    };
    let mut robot = Logged {
        arm: SimArm::new(abp_piper::profile(), arm_config).unwrap(),
        sent: Vec::new(),
    };
    let outcome = run_episode_with(&mut robot, &config, seed).unwrap();
    (outcome, robot.sent)
}

/// The recorded actions are the expert's clean commands: replaying the episode's recorded states
/// and scene through a fresh expert reproduces them, while the arm was sent the commands plus the
/// episode's noise, and those stay inside the profile's position, velocity and acceleration limits.
#[test]
fn a_noisy_episode_records_the_clean_command_and_sends_a_limited_noisy_one() {
    let s: ActionNoiseSpec = "joints=0.02,gripper=0.05,tau=0.5".parse().unwrap();
    let (outcome, sent) = logged_episode(Some(s), 3);
    let steps = &outcome.steps;
    assert_eq!(sent.len(), steps.len());
    // The executed command is the clean one plus the noise the episode's seed draws, up to the
    // limiter: rebuild it from the recorded (clean) actions alone.
    let profile = abp_piper::profile();
    let mut rebuilt = NoisyCommand::new(&s, profile.clone(), DT, noise_seed(3));
    let mut differs = 0;
    for (step, sent) in steps.iter().zip(&sent) {
        let executed = rebuilt.execute(&step.action, step.phase);
        assert_eq!(&executed[..], &sent[..]);
        if executed != step.action {
            differs += 1;
        }
    }
    // The noise moves every tick but the first.
    assert_eq!(differs, steps.len() - 1);
    assert_eq!(&sent[0][..], &steps[0].action[..]);
    // Limits: positions inside the range, steps within v·dt, changes of step within a·dt².
    let mut step = [0.0; ACTION_DIM];
    for k in 1..sent.len() {
        for d in 0..ACTION_DIM {
            let x = sent[k][d];
            assert!(x >= profile.position_min[d] && x <= profile.position_max[d]);
            let s_k = x - sent[k - 1][d];
            assert!(s_k.abs() <= profile.max_velocity[d] * DT * EXECUTED_LIMIT_FRACTION + 1e-12);
            let change = s_k - step[d];
            assert!(
                change.abs()
                    <= profile.max_acceleration[d] * DT * DT * EXECUTED_LIMIT_FRACTION + 1e-12,
                "tick {k} dim {d}: {change}"
            );
            step[d] = s_k;
        }
    }
    // The clean labels: without noise the sent commands are the recorded actions themselves.
    let (clean, sent_clean) = logged_episode(None, 3);
    for (step, sent) in clean.steps.iter().zip(&sent_clean) {
        assert_eq!(&step.action[..], &sent[..]);
    }
    // With noise the arm went elsewhere: the recorded states differ from the clean episode's.
    assert_ne!(clean.steps[20].state, steps[20].state);
}

/// A tool-down command at `p` (the gripper at `gripper`), from the kinematics' IK.
fn tool_down(p: [f64; 3], gripper: f64) -> [f64; ACTION_DIM] {
    let kin = PiperKinematics::piper();
    let mut seed = super::super::WORKING_SEED_RAD;
    seed[0] = p[1].atan2(p[0]);
    let q = kin
        .solve_tool_down(&nalgebra::Vector3::from(p), &seed, &IkConfig::default())
        .unwrap()
        .q_rad;
    let mut out = [gripper; ACTION_DIM];
    out[..NUM_JOINTS].copy_from_slice(&q);
    out
}

/// The tool centre point and the flange's x and y axes of `command`'s joints.
fn tool_frame(
    command: &[f64; ACTION_DIM],
) -> (nalgebra::Vector3<f64>, [nalgebra::Vector3<f64>; 2]) {
    let kin = PiperKinematics::piper();
    let mut q = [0.0; NUM_JOINTS];
    q.copy_from_slice(&command[..NUM_JOINTS]);
    let f = kin.base_from_flange(&q);
    let axis = |c: usize| nalgebra::Vector3::new(f[(0, c)], f[(1, c)], f[(2, c)]);
    (kin.tool_pose(&q).position_m, [axis(0), axis(1)])
}

/// The clean and executed commands of a forced miss (`miss=1,miss_offset=0.03`, no other noise)
/// for a clean command holding the tool still above the turntable, at a resting block's centre
/// height, through the phases Approach, Close, Reopen, Approach; with the phases.
fn forced_miss_run(seed: u64) -> Vec<([f64; ACTION_DIM], [f64; ACTION_DIM], Phase)> {
    let spec: ActionNoiseSpec = "miss=1,miss_offset=0.03".parse().unwrap();
    let mut noisy = NoisyCommand::new(&spec, abp_piper::profile(), DT, seed);
    assert_eq!(noisy.miss_state(), MissState::Pending);
    let phases = [
        (Phase::Approach, 20),
        (Phase::Close, 60),
        (Phase::Reopen, 30),
        (Phase::Approach, 60),
    ];
    let mut out = Vec::new();
    for (phase, ticks) in phases {
        for _ in 0..ticks {
            let gripper = if phase == Phase::Close { 0.1 } else { 0.9 };
            let clean = tool_down([0.30, 0.05, -0.02], gripper);
            out.push((clean, noisy.execute(&clean, phase), phase));
        }
    }
    assert_eq!(noisy.miss_state(), MissState::Done);
    out
}

#[test]
fn a_forced_miss_offsets_the_tool_sideways_by_exactly_the_spec_while_closing_and_reopening() {
    let profile = abp_piper::profile();
    for seed in 0..4 {
        let run = forced_miss_run(noise_seed(seed));
        let mut released_at = None;
        for (k, (clean, executed, phase)) in run.iter().enumerate() {
            let (c, [_, fingers]) = tool_frame(clean);
            let (e, _) = tool_frame(executed);
            let d = e - c;
            match (k, phase) {
                // Before the close, and once the offset is gone again: the clean command.
                (0..20, _) | (150.., _) => {
                    for (x, y) in executed.iter().zip(clean) {
                        assert!((x - y).abs() < 1e-9, "tick {k}: {executed:?} vs {clean:?}");
                    }
                }
                // Settled in the close and the reopen: exactly 30 mm sideways, across the fingers'
                // closing axis, at the same height.
                (50..110, _) => {
                    assert!(
                        (d.norm() - 0.03).abs() < 1e-4,
                        "tick {k}: |d| = {}",
                        d.norm()
                    );
                    assert!(d.z.abs() < 1e-4, "tick {k}: dz = {}", d.z);
                    assert!(d.dot(&fingers).abs() < 1e-4, "tick {k}: along the fingers");
                }
                _ => {}
            }
            // The executed gripper stays open until the tool is 90 % of the way there.
            if *phase == Phase::Close && released_at.is_none() && executed[NUM_JOINTS] < 0.9 - 1e-12
            {
                released_at = Some(k);
                let (previous, _) = tool_frame(&run[k - 1].1);
                assert!((previous - c).norm() >= MISS_REACHED_FRACTION * 0.03 - 1e-4);
            }
            if (20..50).contains(&k) && released_at.is_none() {
                assert!(executed[NUM_JOINTS] >= 0.9 - 1e-12);
            }
        }
        let released_at = released_at.expect("the gripper closes");
        assert!((21..50).contains(&released_at), "released at {released_at}");
        assert!(
            run[79].1[NUM_JOINTS] < 0.1 + 1e-9,
            "closed by the end of Close"
        );
        // Both ways round, inside the limits.
        let executed: Vec<_> = run.iter().map(|(_, e, _)| *e).collect();
        assert_within_limits(&executed, &profile);
    }
}

/// Every step of `executed` within [`EXECUTED_LIMIT_FRACTION`] of `profile`'s velocity and
/// acceleration limits, every command inside its position range.
#[allow(clippy::needless_range_loop)] // d indexes the commands and the profile's limits alike
fn assert_within_limits(executed: &[[f64; ACTION_DIM]], profile: &RobotProfile) {
    for w in executed.windows(3) {
        for d in 0..ACTION_DIM {
            let (s0, s1) = (w[1][d] - w[0][d], w[2][d] - w[1][d]);
            let v = profile.max_velocity[d] * EXECUTED_LIMIT_FRACTION * DT;
            let a = profile.max_acceleration[d] * EXECUTED_LIMIT_FRACTION * DT * DT;
            assert!(s1.abs() <= v + 1e-12, "dim {d}: step {s1} > {v}");
            assert!(
                (s1 - s0).abs() <= a + 1e-12,
                "dim {d}: step change {} > {a}",
                s1 - s0
            );
            assert!(w[2][d] >= profile.position_min[d] && w[2][d] <= profile.position_max[d]);
        }
    }
}

/// `miss=P` makes a share `P` of the episodes miss (binomial, within 4 standard deviations over
/// 2000 seeds), to either side about equally, and `miss=0` none; the spec round-trips.
#[test]
fn the_miss_draw_is_per_episode_with_the_spec_probability() {
    let spec: ActionNoiseSpec = "joints=0.01,miss=0.3".parse().unwrap();
    assert_eq!(spec.miss_probability, 0.3);
    assert_eq!(spec.miss_offset_m, DEFAULT_MISS_OFFSET_M);
    assert_eq!(
        spec.to_string(),
        "joints=0.01,gripper=0,tau=0.5,miss=0.3,miss_offset=0.04"
    );
    assert_eq!(spec.to_string().parse::<ActionNoiseSpec>().unwrap(), spec);
    for bad in [
        "miss=1.5",
        "miss=-0.1",
        "miss_offset=0",
        "miss_offset=0.2",
        "miss=x",
    ] {
        assert!(bad.parse::<ActionNoiseSpec>().is_err(), "{bad}");
    }
    let n = 2000;
    let (mut drawn, mut positive) = (0, 0);
    for seed in 0..n {
        let noisy = NoisyCommand::new(&spec, abp_piper::profile(), DT, noise_seed(seed));
        match noisy.miss_state() {
            MissState::Pending => {
                drawn += 1;
                assert_eq!(noisy.miss_offset_m().abs(), 0.04);
                if noisy.miss_offset_m() > 0.0 {
                    positive += 1;
                }
            }
            other => assert_eq!(other, MissState::None),
        }
        let off: ActionNoiseSpec = "joints=0.01".parse().unwrap();
        let clean = NoisyCommand::new(&off, abp_piper::profile(), DT, noise_seed(seed));
        assert_eq!(clean.miss_state(), MissState::None);
    }
    let (mean, sd) = (0.3 * n as f64, (0.3 * 0.7 * n as f64).sqrt());
    assert!((drawn as f64 - mean).abs() < 4.0 * sd, "{drawn} of {n}");
    let half = drawn as f64 / 2.0;
    assert!((positive as f64 - half).abs() < 4.0 * (drawn as f64 / 4.0).sqrt());
}

/// `miss=` leaves the Ornstein-Uhlenbeck noise as it was: before the close, the executed commands
/// with and without it are the same.
#[test]
fn the_miss_draw_leaves_the_ou_noise_unchanged() {
    let with: ActionNoiseSpec = "joints=0.02,gripper=0.05,miss=1".parse().unwrap();
    let without: ActionNoiseSpec = "joints=0.02,gripper=0.05".parse().unwrap();
    let profile = abp_piper::profile();
    let mut a = NoisyCommand::new(&with, profile.clone(), DT, noise_seed(9));
    let mut b = NoisyCommand::new(&without, profile, DT, noise_seed(9));
    let clean = tool_down([0.30, 0.05, -0.02], 0.9);
    for _ in 0..90 {
        assert_eq!(
            a.execute(&clean, Phase::Descend),
            b.execute(&clean, Phase::Descend)
        );
    }
}
