//! The push expert: the scripted expert's phases for the push task, worked out in the turntable's
//! frame, where the block and the zone stand still between pushes.
//!
//! **Approach** (closed fingers, hovering above the pre-push point: behind the block on the line from
//! the zone through it, the push disc [`PushExpertConfig::clearance_m`] clear of the block),
//! **descend** there to push height, **push** (a push point moves along the line toward the block at
//! up to [`PushExpertConfig::speed_m_s`], aimed [`PushExpertConfig::depth_m`] inside the contact
//! distance so the lagging tool keeps pushing; the line is re-aimed through the block every tick, so a
//! block that slid sideways is pushed back onto it), **hold** (after success: rise to the hover height
//! with the turntable). A push that loses the block (it is no longer ahead of the tool) starts over at
//! the approach (with [`PushExpertConfig::rise_after_loss`], after **reopen**: rising straight up
//! from where the tool is to the hover height first). Every target point is turned with the table to
//! where it will be one lead time ahead, as the lift expert predicts the block.

use nalgebra::Vector3;

use super::{Phase, ScriptedExpert, braking_speed};
use crate::scene::{Outcome, SceneState};

/// Largest angle between the push direction and the direction from the tool to the block at which
/// the push goes on, radians (past it the tool no longer pushes the block toward the zone).
const MAX_PUSH_ANGLE_RAD: f64 = std::f64::consts::FRAC_PI_3;

/// Settings of the push expert.
#[derive(Debug, Clone, PartialEq)]
pub struct PushExpertConfig {
    /// Gap between the push disc and the block's footprint at the pre-push point, metres.
    pub clearance_m: f64,
    /// How far inside the contact distance the push point aims, metres: more than the arm's lag at
    /// the push speed, so the measured tool keeps reaching the block.
    pub depth_m: f64,
    /// Top speed of the push point in the turntable's frame, m/s.
    pub speed_m_s: f64,
    /// Acceleration of the push point, m/s² (it starts and stops smoothly).
    pub acceleration_m_s2: f64,
    /// Height of the tool centre point above the block's centre while pushing, metres (0: the
    /// fingertips, 1 cm past it, are 1 cm above the turntable).
    pub height_above_centre_m: f64,
    /// Block-to-zone distance under which the push direction is no longer re-aimed, metres.
    pub aim_freeze_m: f64,
    /// After a push that lost the block, rise straight up to the hover height (phase reopen)
    /// before approaching again, rather than making for the pre-push point at once. Off by default:
    /// the kinematic world's recordings were made without it (off, the expert acts exactly as
    /// before). The MuJoCo world turns it on (`abp_mujoco_world::expert::physics_expert_config`):
    /// there the fingers' straight path up and sideways from beside the block caught it and swept
    /// it off the platform, or drove the arm into the table.
    pub rise_after_loss: bool,
}

impl Default for PushExpertConfig {
    fn default() -> Self {
        Self {
            clearance_m: 0.02,
            depth_m: 0.01,
            speed_m_s: 0.05,
            acceleration_m_s2: 0.5,
            height_above_centre_m: 0.0,
            aim_freeze_m: 0.005,
            rise_after_loss: false,
        }
    }
}

impl PushExpertConfig {
    /// The settings' names and values that must be positive.
    pub(super) fn positive(&self) -> [(&'static str, f64); 5] {
        [
            ("push.clearance_m", self.clearance_m),
            ("push.depth_m", self.depth_m),
            ("push.speed_m_s", self.speed_m_s),
            ("push.acceleration_m_s2", self.acceleration_m_s2),
            ("push.aim_freeze_m", self.aim_freeze_m),
        ]
    }
}

impl ScriptedExpert {
    /// Phase transitions of the push task, and the push point's motion.
    pub(super) fn update_push_phase(&mut self, scene: &SceneState, dt_s: f64) {
        if scene.outcome == Outcome::Success && self.phase != Phase::Hold {
            self.phase = Phase::Hold;
            self.push_velocity_m_s = [0.0; 2];
        }
        let Some(goal) = scene.goal else {
            return;
        };
        let t = scene.time_s;
        let block = self.scene.predict_on_table(&scene.block_position_m, -t);
        let zone = self.scene.predict_on_table(&goal.position_m, -t);
        let (to_zone_x, to_zone_y) = (zone.x - block.x, zone.y - block.y);
        let to_zone = to_zone_x.hypot(to_zone_y);
        if to_zone > self.config.push.aim_freeze_m {
            self.push_dir = [to_zone_x / to_zone, to_zone_y / to_zone];
        }
        let u = self.push_dir;
        let contact = self.scene.push_contact_m();
        let behind = contact + self.config.push.clearance_m;
        let start = [block.x - u[0] * behind, block.y - u[1] * behind];
        let tcp = scene.tcp_position_m;
        let push_z = self.push_z_m();
        let hover_z = self.scene.resting_z_m() + self.config.hover_height_m;
        match self.phase {
            Phase::Approach => {
                self.push_start_m = start;
                let above = self
                    .scene
                    .predict_on_table(&Vector3::new(start[0], start[1], hover_z), t);
                if (tcp - above).norm() <= self.config.approach_tolerance_m
                    && scene.gripper_aperture < self.scene.contact_aperture()
                {
                    self.phase = Phase::Descend;
                    self.target_z_m = hover_z;
                    self.target_z_velocity_m_s = 0.0;
                }
            }
            Phase::Descend => {
                self.push_start_m = start;
                self.move_target_z(push_z, self.config.descend_speed_m_s, dt_s);
                let at = self
                    .scene
                    .predict_on_table(&Vector3::new(start[0], start[1], push_z), t);
                if (tcp.z - push_z).abs() <= self.config.close_tolerance_z_m
                    && (tcp.xy() - at.xy()).norm() <= self.config.approach_tolerance_m
                {
                    self.phase = Phase::Push;
                    self.push_point_m = start;
                    self.push_velocity_m_s = [0.0; 2];
                }
            }
            Phase::Push => {
                let tool = self.scene.predict_on_table(&tcp, -t);
                let (ahead_x, ahead_y) = (block.x - tool.x, block.y - tool.y);
                let ahead = ahead_x.hypot(ahead_y);
                let lost = ahead > contact + 2.0 * self.config.push.clearance_m
                    || ahead_x * u[0] + ahead_y * u[1] < MAX_PUSH_ANGLE_RAD.cos() * ahead;
                if lost && self.config.push.rise_after_loss {
                    self.phase = Phase::Reopen;
                    self.push_point_m = [tool.x, tool.y];
                    self.push_velocity_m_s = [0.0; 2];
                    self.target_z_m = tcp.z;
                    self.target_z_velocity_m_s = 0.0;
                } else if lost {
                    self.phase = Phase::Approach;
                } else {
                    let reach = contact - self.config.push.depth_m;
                    let aim = [block.x - u[0] * reach, block.y - u[1] * reach];
                    self.move_push_point(aim, dt_s);
                }
            }
            Phase::Reopen => {
                // Rise above where the push was lost, turning with the table, then approach.
                self.move_target_z(hover_z, self.config.lift_speed_m_s, dt_s);
                if (self.target_z_m - hover_z).abs() <= self.config.close_tolerance_z_m {
                    self.phase = Phase::Approach;
                }
            }
            Phase::Hold => {
                self.move_target_z(hover_z, self.config.lift_speed_m_s, dt_s);
            }
            Phase::Close | Phase::Lift | Phase::Carry | Phase::Place | Phase::Release => {
                self.phase = Phase::Approach
            }
        }
    }

    /// The tool centre point's target and the gripper command of the push task's phase.
    pub(super) fn push_target(&self, scene: &SceneState) -> (Vector3<f64>, f64) {
        let ahead_s = scene.time_s + self.config.lead_time_s;
        let hover_z = self.scene.resting_z_m() + self.config.hover_height_m;
        let closed = self.config.gripper_closed;
        let on_table = |xy: [f64; 2], z: f64| {
            self.scene
                .predict_on_table(&Vector3::new(xy[0], xy[1], z), ahead_s)
        };
        match self.phase {
            Phase::Descend => (on_table(self.push_start_m, self.target_z_m), closed),
            Phase::Push | Phase::Hold | Phase::Reopen => {
                (on_table(self.push_point_m, self.target_z_m), closed)
            }
            _ => (on_table(self.push_start_m, hover_z), closed),
        }
    }

    /// Height of the tool centre point while pushing, metres.
    fn push_z_m(&self) -> f64 {
        self.scene.resting_z_m() + self.config.push.height_above_centre_m
    }

    /// Moves the push point (turntable frame) toward `aim` at up to the push speed, speeding up and
    /// braking at the push acceleration so it arrives at rest.
    fn move_push_point(&mut self, aim: [f64; 2], dt_s: f64) {
        let a = self.config.push.acceleration_m_s2;
        let (ex, ey) = (aim[0] - self.push_point_m[0], aim[1] - self.push_point_m[1]);
        let distance = ex.hypot(ey);
        let speed = braking_speed(distance, a, dt_s).min(self.config.push.speed_m_s);
        let goal = if distance > 0.0 {
            [ex / distance * speed, ey / distance * speed]
        } else {
            [0.0; 2]
        };
        let v = self.push_velocity_m_s;
        let (dvx, dvy) = (goal[0] - v[0], goal[1] - v[1]);
        let change = dvx.hypot(dvy);
        let most = a * dt_s;
        let v = if change > most {
            [v[0] + dvx * most / change, v[1] + dvy * most / change]
        } else {
            goal
        };
        self.push_velocity_m_s = v;
        self.push_point_m = [
            self.push_point_m[0] + v[0] * dt_s,
            self.push_point_m[1] + v[1] * dt_s,
        ];
    }
}
