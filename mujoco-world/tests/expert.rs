//! abp-world's scripted experts in the MuJoCo world, with the two settings fitted to its arm and
//! contacts (`physics_expert_config`): the lift expert lifts the block from the dynamic turntable,
//! seeds 0..4 (each about 3.5 s of physics; the grasp is friction between the finger pads and the
//! block's faces, the lift the world's rule: held by both fingers, 5 cm up), and a push that loses
//! the block rises before it pushes again.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a failed test should fail loudly

use abp_mujoco_world::expert::{
    physics_expert_config, run_expert_episode, run_expert_episode_ticks,
};
use abp_mujoco_world::{MujocoSettings, MujocoWorld};
use abp_world::episode::{EpisodeConfig, derive_seed};
use abp_world::expert::{ExpertConfig, Phase};
use abp_world::scene::{BLOCK_EXTRA_NAME, DYNAMIC_TURNTABLE_RPS};
use abp_world::task::Task;
use abp_world::world::{EpisodeSeeds, TaskOutcome, World};

#[test]
fn the_scripted_expert_lifts_the_block_from_the_turning_table() {
    let config = EpisodeConfig::with_rps(DYNAMIC_TURNTABLE_RPS);
    let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    for seed in 0..5 {
        let seeds = EpisodeSeeds {
            episode: seed,
            arm_noise: seed,
        };
        let run = run_expert_episode(&mut world, &config, seeds).unwrap();
        assert_eq!(run.outcome, TaskOutcome::Success, "seed {seed}: {run:?}");
        assert_eq!(run.grasp_attempts, 1, "seed {seed}: {run:?}");
        let done = run.completion_time_s.unwrap();
        assert!(
            done > 1.0 && done < config.timeout_s,
            "seed {seed}: {run:?}"
        );
        // It stops the post-success time after success.
        assert!((run.simulated_s - done - config.post_success_s).abs() < 1.5 / config.rate_hz);
    }
}

#[test]
fn the_expert_leads_by_the_servos_lag_and_rises_after_a_lost_push() {
    let config = EpisodeConfig::with_task(Task::Push, DYNAMIC_TURNTABLE_RPS);
    let world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    // scripts/make_piper_mjcf.py: kp 400, kv 14 on joints 1-3 and kp 40, kv 1.4 on the wrist, both
    // kv / kp = 35 ms.
    assert!((world.servo_lag_s() - 14.0 / 400.0).abs() < 1e-12);
    let kinematic = ExpertConfig::default();
    let physics = physics_expert_config(&kinematic, &world, 30.0);
    // 35 ms less half a 30 Hz tick.
    assert!((physics.lead_time_s - (0.035 - 0.5 / 30.0)).abs() < 1e-12);
    assert!(physics.push.rise_after_loss && !kinematic.push.rise_after_loss);
    let mut unchanged = physics.clone();
    unchanged.lead_time_s = kinematic.lead_time_s;
    unchanged.push.rise_after_loss = false;
    assert_eq!(unchanged, kinematic);
}

#[test]
fn a_push_that_loses_the_block_rises_and_pushes_it_into_the_zone() {
    // Episode 2 of `abp-sim expert --world mujoco --task push` (arm noise of stream 2): the fingers'
    // friction drags the block off the push line, the push loses it, rises straight up (reopen)
    // and pushes again; approaching at once swept the block off the platform.
    let config = EpisodeConfig::with_task(Task::Push, DYNAMIC_TURNTABLE_RPS);
    let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    let seeds = EpisodeSeeds {
        episode: 2,
        arm_noise: derive_seed(2, 2),
    };
    let mut phases: Vec<Phase> = Vec::new();
    let mut lowest_while_rising = f64::INFINITY;
    let (run, _) = run_expert_episode_ticks(&mut world, &config, seeds, |tick| {
        if phases.last() != Some(&tick.phase) {
            phases.push(tick.phase);
        }
        if tick.phase == Phase::Reopen {
            let block = tick.state.object(BLOCK_EXTRA_NAME).unwrap().extra;
            lowest_while_rising = lowest_while_rising.min(f64::from(block[2]));
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(run.outcome, TaskOutcome::Success, "{run:?} {phases:?}");
    use Phase::{Approach, Descend, Hold, Push, Reopen};
    assert_eq!(
        phases,
        [
            Approach, Descend, Push, Reopen, Approach, Descend, Push, Hold
        ]
    );
    // The block stayed on the platform while the fingers rose beside it (resting height, not the
    // table's 15 mm lower).
    assert!(
        (lowest_while_rising - config.scene.resting_z_m()).abs() < 0.002,
        "{lowest_while_rising}"
    );
}

/// The DART noise `abp-sim record --action-noise` records the MuJoCo lifts with (sim/README.md).
const LIFT_NOISE: &str = "joints=0.01,tau=0.5";

/// Whether the expert went from closing straight to reopening (a missed grasp) in `phases`.
fn reopened_from_close(phases: &[Phase]) -> bool {
    phases
        .windows(2)
        .any(|w| w == [Phase::Close, Phase::Reopen])
}

#[test]
fn under_action_noise_the_lift_expert_misses_reopens_and_grasps_again() {
    // Seeds 60..79 of `abp-sim record --world mujoco --action-noise joints=0.01,tau=0.5`: in
    // episode 64 the noise moves the tool off the block while the gripper closes, the fingers close
    // on nothing, the miss is counted (MissedGrasps), the expert reopens, rises and grasps again;
    // every episode succeeds.
    let mut config = EpisodeConfig::with_rps(DYNAMIC_TURNTABLE_RPS);
    config.action_noise = Some(LIFT_NOISE.parse().unwrap());
    let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    let (mut successes, mut recovered) = (0, 0);
    for seed in 60..80 {
        let seeds = EpisodeSeeds {
            episode: seed,
            arm_noise: derive_seed(seed, 2),
        };
        let mut phases: Vec<Phase> = Vec::new();
        let mut lifted_after_miss = false;
        let mut noisy_ticks = 0;
        let (run, _) = run_expert_episode_ticks(&mut world, &config, seeds, |tick| {
            let missed_before = reopened_from_close(&phases);
            if phases.last() != Some(&tick.phase) {
                phases.push(tick.phase);
            }
            if missed_before && tick.phase == Phase::Lift && tick.held {
                lifted_after_miss = true;
            }
            if tick.executed != tick.action {
                noisy_ticks += 1;
            }
            Ok(())
        })
        .unwrap();
        // The arm is sent the noisy command on every tick but the first.
        assert_eq!(noisy_ticks, run.ticks - 1, "seed {seed}");
        let missed = reopened_from_close(&phases);
        assert_eq!(missed, run.missed_grasps > 0, "seed {seed}: {phases:?}");
        let success = run.outcome == TaskOutcome::Success;
        successes += usize::from(success);
        recovered += usize::from(missed && lifted_after_miss && success);
    }
    assert!(successes >= 19, "{successes}/20");
    assert!(recovered >= 1, "{recovered}");
}

#[test]
fn with_forced_misses_every_lift_misses_reopens_and_grasps_again() {
    // `miss=1`: every episode's first close is made with the tool 40 mm to the side of the
    // expert's command (abp_world::expert::noise). Seeds 60..69, dynamic table: the fingers close
    // on nothing, the runner counts the miss, the expert reopens, and the second grasp lifts.
    let spec = format!("{LIFT_NOISE},miss=1");
    let mut config = EpisodeConfig::with_rps(DYNAMIC_TURNTABLE_RPS);
    config.action_noise = Some(spec.parse().unwrap());
    let without_miss = LIFT_NOISE.parse().unwrap();
    let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    let mut successes = 0;
    for seed in 60..70 {
        let seeds = EpisodeSeeds {
            episode: seed,
            arm_noise: derive_seed(seed, 2),
        };
        // The same episode's noise without the miss, rebuilt from the clean commands: until the
        // first close the executed commands are the same.
        let mut reference = abp_world::expert::noise::NoisyCommand::new(
            &without_miss,
            world.profile().clone(),
            1.0 / config.rate_hz,
            abp_world::expert::noise::noise_seed(seed),
        );
        let mut phases: Vec<Phase> = Vec::new();
        let mut lifted_after_miss = false;
        let mut before_close = true;
        let (run, _) = run_expert_episode_ticks(&mut world, &config, seeds, |tick| {
            let missed_before = reopened_from_close(&phases);
            if phases.last() != Some(&tick.phase) {
                phases.push(tick.phase);
            }
            before_close &= tick.phase != Phase::Close;
            let expected = reference.execute(&tick.action, tick.phase);
            if before_close {
                assert_eq!(tick.executed, expected, "seed {seed}");
            }
            if missed_before && tick.phase == Phase::Lift && tick.held {
                lifted_after_miss = true;
            }
            Ok(())
        })
        .unwrap();
        assert!(run.missed_grasps >= 1, "seed {seed}: {phases:?}");
        let first_close = phases.iter().position(|p| *p == Phase::Close).unwrap();
        assert_eq!(
            phases[first_close + 1],
            Phase::Reopen,
            "seed {seed}: {phases:?}"
        );
        let success = run.outcome == TaskOutcome::Success;
        assert!(!success || lifted_after_miss, "seed {seed}: {phases:?}");
        successes += usize::from(success);
    }
    assert!(successes >= 9, "{successes}/10");
}
