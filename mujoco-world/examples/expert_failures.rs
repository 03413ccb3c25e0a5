//! Why abp-world's scripted experts fail in the MuJoCo world: runs the expert of one task on a range
//! of seeds (the seeds `abp-sim expert --world mujoco` runs: the episode's objects of seed `s`, the
//! arm noise of `derive_seed(s, 2)`) and prints one line per episode that did not succeed, with what
//! the ticks show (how it ended and in which phase, the phases it went through, how often a push
//! lost the block, how close the block came to its goal, how high it rose and where it ended: 15 mm
//! below its resting height is on the table, off the platform; the tool's height at the end), then
//! a count of the classes. With `TRACE=SEED` it also prints every tick of that episode in the
//! turntable's frame (mm from its centre): phase, held, block, block yaw, tool centre point (the
//! kinematics of the measured joints), goal, aperture.
//!
//! `cargo run --release -p abp-mujoco-world --example expert_failures -- TASK RPS [FIRST [COUNT]]`
//! (TASK lift, push or stack; RPS 0.1 dynamic, 0 static; seeds 0..100 by default). The figures and
//! failure classes it gave: `README.md`, the expert paragraph.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a diagnostic that cannot run should stop loudly

use std::collections::BTreeMap;

use abp_mujoco_world::expert::run_expert_episode_ticks;
use abp_mujoco_world::{MujocoSettings, MujocoWorld};
use abp_world::episode::{EpisodeConfig, derive_seed};
use abp_world::expert::Phase;
use abp_world::kinematics::PiperKinematics;
use abp_world::scene::BLOCK_EXTRA_NAME;
use abp_world::task::Task;
use abp_world::world::{EpisodeSeeds, TaskOutcome};
use nalgebra::Vector3;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let task: Task = args.first().map_or("push", String::as_str).parse().unwrap();
    let rps: f64 = args.get(1).map_or(Ok(0.1), |s| s.parse()).unwrap();
    let first: u64 = args.get(2).map_or(Ok(0), |s| s.parse()).unwrap();
    let count: u64 = args.get(3).map_or(Ok(100), |s| s.parse()).unwrap();
    let config = EpisodeConfig::with_task(task, rps);
    let scene = &config.scene;
    let rest_z = scene.resting_z_m();
    let surface_z = scene.turntable_center_m[2];
    let trace: Option<u64> = std::env::var("TRACE").ok().and_then(|s| s.parse().ok());
    let kin = PiperKinematics::piper();
    let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
    let mut classes: BTreeMap<String, u32> = BTreeMap::new();
    let mut successes = 0;
    for seed in first..first + count {
        let seeds = EpisodeSeeds {
            episode: seed,
            arm_noise: derive_seed(seed, 2),
        };
        let mut phases: Vec<Phase> = Vec::new();
        let mut restarts = 0u32;
        let mut min_goal_m = f64::INFINITY;
        let mut max_lift_m = f64::NEG_INFINITY;
        let mut last = None;
        let (run, _) = run_expert_episode_ticks(&mut world, &config, seeds, |tick| {
            if phases.last() != Some(&tick.phase) {
                if phases.last() == Some(&Phase::Push) && tick.phase != Phase::Hold {
                    restarts += 1;
                }
                phases.push(tick.phase);
            }
            let block = tick.state.object(BLOCK_EXTRA_NAME).unwrap().extra;
            let b = [0, 1, 2].map(|i| f64::from(block[i]));
            let goal = task
                .goal_extra_name()
                .and_then(|n| tick.state.object(n))
                .map(|o| [0, 1, 2].map(|i| f64::from(o.extra[i])));
            if let Some(g) = goal {
                min_goal_m = min_goal_m.min((b[0] - g[0]).hypot(b[1] - g[1]));
            }
            max_lift_m = max_lift_m.max(b[2] - rest_z);
            let t = tick.state.time_s.unwrap_or(0.0);
            if trace == Some(seed) {
                let mut q = [0.0; 6];
                q.copy_from_slice(&tick.measured[..6]);
                let p = kin.tool_pose(&q).position_m;
                let table = |x: [f64; 3]| {
                    let v = scene.predict_on_table(&Vector3::new(x[0], x[1], x[2]), -t);
                    let c = scene.turntable_center_m;
                    [(v.x - c[0]) * 1e3, (v.y - c[1]) * 1e3, (x[2] - rest_z) * 1e3]
                };
                let tb = table(b);
                let tt = table([p.x, p.y, p.z]);
                let tg = goal.map_or([0.0; 3], table);
                let yaw = tick.state.object(BLOCK_EXTRA_NAME).unwrap().yaw_rad - scene.omega_rad_s() * t;
                println!(
                    "{t:5.2} {:?} held {} block {:6.1} {:6.1} {:5.1} yaw {:6.1} tcp {:6.1} {:6.1} {:5.1} goal {:6.1} {:6.1} ap {:.2}",
                    tick.phase, tick.held as u8, tb[0], tb[1], tb[2], yaw.to_degrees(), tt[0], tt[1], tt[2], tg[0], tg[1], tick.measured[6]
                );
            }
            last = Some((b, goal, t));
            Ok(())
        })
        .unwrap();
        let tcp = world.scene_state().tcp_position_m;
        if run.outcome == TaskOutcome::Success {
            successes += 1;
            continue;
        }
        let (b, goal, t) = last.unwrap();
        let off = goal.map_or(f64::NAN, |g| (b[0] - g[0]).hypot(b[1] - g[1]));
        let end = match run.outcome {
            TaskOutcome::Collision if tcp.z < surface_z => "collision(tcp below the turntable)",
            TaskOutcome::Collision => "collision(arm contact)",
            _ => "timeout",
        };
        let last_phase = phases.last().copied().unwrap_or(Phase::Approach);
        let class = format!("{end} in {last_phase:?}");
        *classes.entry(class.clone()).or_default() += 1;
        let trail: Vec<String> = phases.iter().map(|p| format!("{p:?}")).collect();
        let trail = if trail.len() > 14 {
            format!(
                "{} .. {}",
                trail[..6].join(">"),
                trail[trail.len() - 6..].join(">")
            )
        } else {
            trail.join(">")
        };
        println!(
            "seed {seed:3}: {class}; t {t:.2} s, grasps {}, push restarts {restarts}, \
             block off goal {:.1} mm (closest {:.1}), block z {:+.1} mm (highest {:+.1}), \
             tcp z above surface {:.1} mm; {trail}",
            run.grasp_attempts,
            off * 1e3,
            min_goal_m * 1e3,
            (b[2] - rest_z) * 1e3,
            max_lift_m * 1e3,
            (tcp.z - surface_z) * 1e3,
        );
    }
    println!(
        "{task:?} at {rps} rev/s, seeds {first}..{}: {successes}/{count} succeeded",
        first + count
    );
    for (class, n) in classes {
        println!("  {n:3}  {class}");
    }
}
