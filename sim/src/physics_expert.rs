//! abp-world's scripted expert in the MuJoCo world as `abp-sim record | expert --world mujoco` run it:
//! each episode becomes the same [`EpisodeOutcome`] the kinematic world's episodes are (so the
//! recording, the summary and the safety-layer share need nothing new), with the frames of the
//! world's own cameras rendered from the state it published at each tick, JPEG-encoded as the
//! recordings store them. The frames are what `abp-sim eval --world mujoco` shows a policy: the same
//! cameras of the same world, rendering the same published states.
//!
//! Virtual time only: the episode steps the physics tick by tick with no clock, so the same seed
//! gives the same episode, frames included, bit for bit.

use abp_mujoco_world::MujocoWorld;
use abp_mujoco_world::expert::run_expert_episode_ticks;
use abp_world::episode::{
    EpisodeConfig, EpisodeEnd, EpisodeOutcome, EpisodeReport, EpisodeStep, derive_seed,
};
use abp_world::frames::encode_frame;
use abp_world::scene::{BLOCK_EXTRA_DIM, BLOCK_EXTRA_NAME};
use abp_world::task::GOAL_EXTRA_DIM;
use abp_world::world::{EpisodeSeeds, TaskOutcome, World, WorldCamera, WorldError};

/// The stream of [`derive_seed`] the arm's measurement noise of an episode comes from, as in
/// abp-world's expert episodes and in the evaluation: a seed draws the same noise in every command.
pub const ARM_NOISE_SEED_STREAM: u64 = 2;

/// The seeds of episode `seed`: the objects' start of abp-world's episode of that seed, and the arm
/// noise of the same stream.
pub fn episode_seeds(seed: u64) -> EpisodeSeeds {
    EpisodeSeeds {
        episode: seed,
        arm_noise: derive_seed(seed, ARM_NOISE_SEED_STREAM),
    }
}

/// The frames of the cameras the episodes are recorded with, and how they are encoded.
pub struct PhysicsFrames {
    cameras: Vec<Box<dyn WorldCamera>>,
    quality: u8,
    pixels: Vec<u8>,
}

impl std::fmt::Debug for PhysicsFrames {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names: Vec<&str> = self.cameras.iter().map(|c| c.name()).collect();
        f.debug_struct("PhysicsFrames")
            .field("cameras", &names)
            .field("quality", &self.quality)
            .finish_non_exhaustive()
    }
}

impl PhysicsFrames {
    /// `world`'s cameras `names` at `side` x `side` pixels, encoded as JPEG of `quality`.
    ///
    /// # Errors
    /// [`WorldError::NoCamera`] for a name the world has not, [`WorldError::Camera`] for a size it
    /// cannot render, [`WorldError::Render`] for a quality outside 1..=100.
    pub fn new(
        world: &MujocoWorld,
        names: &[String],
        side: u32,
        quality: u8,
    ) -> Result<Self, WorldError> {
        if !(1..=100).contains(&quality) {
            return Err(WorldError::Render(format!(
                "JPEG quality {quality} must be in 1..=100"
            )));
        }
        let cameras = names
            .iter()
            .map(|name| world.camera(name, side, side))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cameras,
            quality,
            pixels: Vec::new(),
        })
    }

    /// The cameras' names, in column order.
    pub fn names(&self) -> Vec<String> {
        self.cameras.iter().map(|c| c.name().to_owned()).collect()
    }
}

/// One expert episode in the MuJoCo world and, with `frames`, each camera's frame of each tick as
/// JPEG (`[camera][tick]`; empty without cameras).
#[derive(Debug, Clone, PartialEq)]
pub struct PhysicsEpisode {
    /// The episode as abp-world's recordings and summaries take it.
    pub outcome: EpisodeOutcome,
    /// The encoded frames, `[camera][tick]`.
    pub jpegs: Vec<Vec<Vec<u8>>>,
}

/// Runs the scripted expert of `config`'s task in `world` (built with the same `config`) on the
/// episode `seed` ([`episode_seeds`]), rendering `frames`' cameras at every tick.
///
/// # Errors
/// [`WorldError`] if the world cannot reset or step, refuses a command, or a frame cannot be
/// rendered or encoded.
pub fn run_physics_expert_episode(
    world: &mut MujocoWorld,
    config: &EpisodeConfig,
    seed: u64,
    mut frames: Option<&mut PhysicsFrames>,
) -> Result<PhysicsEpisode, WorldError> {
    let goal_name = config.scene.task.goal_extra_name();
    let max_ticks = (config.timeout_s * config.rate_hz).ceil() as usize;
    let mut steps = Vec::with_capacity(max_ticks);
    let cameras = frames.as_ref().map_or(0, |f| f.cameras.len());
    let mut jpegs: Vec<Vec<Vec<u8>>> = vec![Vec::with_capacity(max_ticks); cameras];
    let (run, ik_failures) =
        run_expert_episode_ticks(world, config, episode_seeds(seed), |tick| {
            let state = &tick.state;
            let extra = |name: &str| state.object(name).map(|o| o.extra);
            let block = extra(BLOCK_EXTRA_NAME).unwrap_or([0.0; BLOCK_EXTRA_DIM]);
            let goal: Option<[f32; GOAL_EXTRA_DIM]> =
                goal_name.map(|name| extra(name).unwrap_or_default());
            steps.push(EpisodeStep {
                time_s: state.time_s.unwrap_or_default(),
                state: tick.measured,
                action: tick.action,
                block,
                goal,
                phase: tick.phase,
                held: tick.held,
                success: state.outcome == TaskOutcome::Success,
            });
            if let Some(frames) = frames.as_deref_mut() {
                for (camera, out) in frames.cameras.iter_mut().zip(&mut jpegs) {
                    camera.render(state, &mut frames.pixels)?;
                    let mut jpeg = Vec::new();
                    encode_frame(
                        camera.name(),
                        &frames.pixels,
                        camera.width(),
                        camera.height(),
                        frames.quality,
                        &mut jpeg,
                    )
                    .map_err(|e| WorldError::Render(e.to_string()))?;
                    out.push(jpeg);
                }
            }
            Ok(())
        })?;
    let end = match run.outcome {
        TaskOutcome::Success => EpisodeEnd::Success,
        TaskOutcome::Collision => EpisodeEnd::Collision,
        TaskOutcome::Running => EpisodeEnd::Timeout,
    };
    let outcome = EpisodeOutcome {
        task: config.task(),
        report: EpisodeReport {
            seed,
            end,
            completion_time_s: run.completion_time_s,
            grasp_attempts: run.grasp_attempts,
            missed_grasps: run.missed_grasps,
            ik_failures,
            ticks: steps.len(),
        },
        steps,
    };
    Ok(PhysicsEpisode { outcome, jpegs })
}

#[cfg(test)]
mod tests {
    use super::*;
    use abp_mujoco_world::MujocoSettings;

    fn short_config() -> EpisodeConfig {
        let mut config = EpisodeConfig::with_rps(0.1);
        // A second of the approach: enough ticks to compare, short in a debug build.
        config.timeout_s = 1.0;
        config
    }

    #[test]
    fn an_episode_repeats_bit_for_bit_frames_included() {
        let config = short_config();
        let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
        let names = vec!["front".to_owned(), "side".to_owned()];
        let mut frames = PhysicsFrames::new(&world, &names, 32, 95).unwrap();
        let a = run_physics_expert_episode(&mut world, &config, 3, Some(&mut frames)).unwrap();
        let b = run_physics_expert_episode(&mut world, &config, 3, Some(&mut frames)).unwrap();
        assert_eq!(a, b);
        // 1 s at 30 Hz: ticks 0..=29, one frame per tick and camera.
        assert_eq!(a.outcome.steps.len(), 30);
        assert_eq!(a.outcome.report.end, EpisodeEnd::Timeout);
        assert!(a.jpegs.iter().all(|c| c.len() == 30));
        let other = run_physics_expert_episode(&mut world, &config, 4, None).unwrap();
        assert_ne!(other.outcome.steps, a.outcome.steps);
        assert!(other.jpegs.is_empty());
    }

    #[test]
    fn the_steps_carry_the_published_state_and_the_frames_render_it() {
        let config = short_config();
        let mut world = MujocoWorld::new(&config, &MujocoSettings::default()).unwrap();
        let names = vec!["front".to_owned()];
        let mut frames = PhysicsFrames::new(&world, &names, 24, 100).unwrap();
        let episode =
            run_physics_expert_episode(&mut world, &config, 0, Some(&mut frames)).unwrap();
        let steps = &episode.outcome.steps;
        for (k, step) in steps.iter().enumerate() {
            assert!((step.time_s - k as f64 / config.rate_hz).abs() < 1e-9);
        }
        // The block rides the turntable: its speed is omega times its radius from the centre.
        let c = config.scene.turntable_center_m;
        let omega = config.scene.omega_rad_s();
        let first = steps[0].block;
        let r = (f64::from(first[0]) - c[0]).hypot(f64::from(first[1]) - c[1]);
        let speed = f64::from(first[3]).hypot(f64::from(first[4]));
        assert!((speed - omega * r).abs() < 1e-5, "{speed} vs {}", omega * r);
        // The first command starts where the arm is (the expert's first action), within the
        // profile's limits (the noise can read a joint at rest just past its end).
        let profile = abp_piper::profile();
        for d in 0..steps[0].state.len() {
            let at_rest = steps[0].state[d].clamp(profile.position_min[d], profile.position_max[d]);
            assert_eq!(steps[0].action[d], at_rest, "dimension {d}");
        }
        // The last frame decodes to the world camera's picture of the last published state (JPEG
        // at quality 100: a few levels of codec loss at most).
        let state = world.monitor().latest();
        assert_eq!(state.time_s, Some(steps[steps.len() - 1].time_s));
        let mut rgb = Vec::new();
        world
            .camera("front", 24, 24)
            .unwrap()
            .render(&state, &mut rgb)
            .unwrap();
        let decoded = image::load_from_memory(episode.jpegs[0].last().unwrap())
            .unwrap()
            .to_rgb8();
        let mean_error = decoded
            .as_raw()
            .iter()
            .zip(&rgb)
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / rgb.len() as f64;
        assert!(mean_error < 3.0, "{mean_error}");
    }
}
