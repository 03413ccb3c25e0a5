//! What the renderer draws: the scene's moving parts at one instant ([`SceneView`]), and the views of
//! a recorded expert episode ([`episode_views`]).

use crate::episode::EpisodeStep;
use crate::kinematics::NUM_JOINTS;
use crate::scene::SceneConfig;

/// The scene's moving parts at one instant: everything a camera frame depends on that changes during
/// an episode (the fixed geometry comes from the [`SceneConfig`] the renderer was built with).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneView {
    /// The arm's joint angles, radians (what the arm's links are drawn from).
    pub joints_rad: [f64; NUM_JOINTS],
    /// Gripper aperture, 0 closed .. 1 open (`GRIPPER_MAX_OPENING_M` between the fingers); values
    /// outside are clamped.
    pub gripper_aperture: f64,
    /// Block centre, base frame, metres.
    pub block_position_m: [f64; 3],
    /// Block yaw about base +z, radians.
    pub block_yaw_rad: f64,
    /// Turntable angle about base +z, radians: the direction of its radial marking from base +x.
    pub turntable_angle_rad: f64,
}

impl SceneView {
    /// Whether every value is finite (the renderer refuses the rest).
    pub fn is_finite(&self) -> bool {
        self.joints_rad
            .iter()
            .chain(&self.block_position_m)
            .chain([
                &self.gripper_aperture,
                &self.block_yaw_rad,
                &self.turntable_angle_rad,
            ])
            .all(|v| v.is_finite())
    }
}

/// The view of every step of an expert episode run in `config`'s scene: the measured joints and
/// aperture, the block's position, the turntable at `2π·rps·t`, and the block's yaw following the
/// convention of [`crate::robot::SceneSnapshot`]: on the turntable, its polar angle about the centre
/// (it turns with the table); held, the yaw it had when it was picked up.
pub fn episode_views(config: &SceneConfig, steps: &[EpisodeStep]) -> Vec<SceneView> {
    let centre = config.turntable_center_m;
    let mut held_yaw: Option<f64> = None;
    steps
        .iter()
        .map(|step| {
            let block = step.block.map(f64::from);
            let polar = (block[1] - centre[1]).atan2(block[0] - centre[0]);
            let block_yaw_rad = if step.held {
                *held_yaw.get_or_insert(polar)
            } else {
                held_yaw = None;
                polar
            };
            let mut joints_rad = [0.0; NUM_JOINTS];
            joints_rad.copy_from_slice(&step.state[..NUM_JOINTS]);
            SceneView {
                joints_rad,
                gripper_aperture: step.state[NUM_JOINTS],
                block_position_m: [block[0], block[1], block[2]],
                block_yaw_rad,
                turntable_angle_rad: config.omega_rad_s() * step.time_s,
            }
        })
        .collect()
}
