//! [`MujocoWorld`]: the MJCF scene in MuJoCo physics as an [`abp_world::world::World`].
//!
//! Time: the world steps in fixed sub-steps of the model's timestep (2 ms in `piper_scene.xml`) up
//! to the control clock's `now` (sub-step k ends at k times the step, counted in integer nanoseconds,
//! so two runs on the same clock take the same steps), then recomputes positions and contacts
//! (`mj_forward`) so what it publishes is the state at the last step. Nothing reads a wall clock, and
//! MuJoCo steps single-threaded: a virtual-time run repeats bit for bit.
//!
//! The arm: `apply` sets the six position actuators' controls (the commanded joints, rad, clamped to
//! the profile's limits) and the gripper's (the aperture in [0, 1] times the scene's full opening,
//! metres); the measured joints are the joints' positions and the fingers' summed opening over the
//! full opening, plus the simulated arm's seeded measurement noise ([`SimConfig`]'s standard
//! deviations), so a state reads as the kinematic world's. The rest of [`SimConfig`] (the kinematic
//! arm's tracking response and start) does not apply: the servos, their lag and limits are the model's,
//! and the arm starts at rest.
//!
//! The episode: [`World::reset`] starts the block where the kinematic world's episode of the same seed
//! starts it (the same draw, [`abp_world::episode::episode_scene`]), resting on the turntable and
//! moving with it, the turntable at angle 0 turning at the task's speed (its velocity servo's control),
//! the arm at rest (all joints 0, the gripper closed). Push places the target zone and stack the base
//! block where that episode has them; the other tasks leave them parked where the model has them.
//! The task's rules are [`crate::rules`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use abp_robot::sim::SimConfig;
use abp_robot::{RobotError, RobotProfile};
use abp_world::episode::{EpisodeConfig, episode_scene};
use abp_world::kinematic::{KinematicWorld, TURNTABLE_OBJECT_NAME};
use abp_world::scene::{BLOCK_EXTRA_NAME, GoalState, Outcome, SceneState};
use abp_world::task::Task;
use abp_world::world::{
    EpisodeSeeds, OBJECT_EXTRA_DIM, ObjectPose, TaskOutcome, World, WorldCamera, WorldError,
    WorldMonitor, WorldState,
};
use arc_swap::ArcSwap;
use mujoco_rs::prelude::{MjData, MjModel, MjtWarning};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::error::MujocoError;
use crate::model::{SceneBindings, default_model_path, load_model};
use crate::render::{MujocoCameraSettings, RenderQuality, open_world_camera};
use crate::rules::{Contacts, TaskTracker, contacts_of};

/// The arm's joints plus the gripper: the profile's dimensions.
pub const ACTION_DIM: usize = 7;

/// What draws the MuJoCo world's cameras ([`World::camera`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CameraRenderer {
    /// abp-world's software rasterizer fed with this world's state (the arm from the measured
    /// joints, the block and the turntable from their simulated poses): the kinematic world's
    /// pictures of the physics, the cheapest on a CPU.
    #[default]
    Raster,
    /// MuJoCo's own offscreen renderer (EGL; llvmpipe on a machine without a GPU) at this
    /// quality: the model's materials and lights.
    Mujoco(RenderQuality),
}

/// Settings of the MuJoCo world beyond the episode's.
#[derive(Debug, Clone, PartialEq)]
pub struct MujocoSettings {
    /// The MJCF scene ([`default_model_path`] by default).
    pub model_path: PathBuf,
    /// What draws the cameras (the rasterizer by default).
    pub renderer: CameraRenderer,
}

impl Default for MujocoSettings {
    fn default() -> Self {
        Self {
            model_path: default_model_path(),
            renderer: CameraRenderer::default(),
        }
    }
}

/// The Piper, the turntable and the block in MuJoCo.
pub struct MujocoWorld {
    config: EpisodeConfig,
    path: PathBuf,
    data: MjData<Box<MjModel>>,
    /// A copy of the model, edited at each reset (the goal's place) and swapped in.
    spare: Option<Box<MjModel>>,
    bind: SceneBindings,
    profile: RobotProfile,
    /// The kinematic world of the same settings, for its cameras only: they render any state that
    /// has the `block` and `turntable` objects and the measured joints, as this world's do.
    cameras: KinematicWorld,
    renderer: CameraRenderer,
    step_ns: u64,
    steps: u64,
    started: bool,
    rng: ChaCha8Rng,
    noise: [Option<Normal<f64>>; ACTION_DIM],
    tracker: TaskTracker,
    contacts: Contacts,
    latest: Arc<ArcSwap<WorldState>>,
}

impl std::fmt::Debug for MujocoWorld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MujocoWorld")
            .field("model", &self.path)
            .field("task", &self.config.scene.task)
            .field("latest", &**self.latest.load())
            .finish_non_exhaustive()
    }
}

/// A MuJoCo error as the world's (the episode cannot be set up).
fn episode_error(e: MujocoError) -> WorldError {
    WorldError::Episode(Box::new(e))
}

impl MujocoWorld {
    /// The world of `config`'s task in the scene of `settings`, at the episode of seed 0 until
    /// [`World::reset`].
    ///
    /// # Errors
    /// [`WorldError::Episode`] carrying a [`MujocoError`] for a model that cannot be read, loaded,
    /// has a non-finite number or lacks what the world binds; as [`World::reset`] otherwise.
    pub fn new(config: &EpisodeConfig, settings: &MujocoSettings) -> Result<Self, WorldError> {
        config
            .validate()
            .map_err(|e| WorldError::Episode(Box::new(e)))?;
        let path = settings.model_path.clone();
        let model = load_model(&path).map_err(episode_error)?;
        let bind = SceneBindings::bind(&model, &path).map_err(episode_error)?;
        let step_ns = (model.opt().timestep * 1e9).round() as u64;
        if step_ns == 0 {
            return Err(episode_error(MujocoError::Contract {
                path,
                what: "timestep is under a nanosecond".to_owned(),
            }));
        }
        let allocation = || episode_error(MujocoError::Allocation { path: path.clone() });
        let spare = Box::new(model.clone());
        let data = MjData::try_new(Box::new(model)).map_err(|_| allocation())?;
        let noise = noise_of(&config.arm)?;
        let mut world = Self {
            config: config.clone(),
            path,
            data,
            spare: Some(spare),
            bind,
            profile: abp_piper::profile(),
            cameras: KinematicWorld::new(config)?,
            renderer: settings.renderer,
            step_ns,
            steps: 0,
            started: false,
            rng: ChaCha8Rng::seed_from_u64(0),
            noise,
            tracker: TaskTracker::new(config),
            contacts: Contacts::default(),
            latest: Arc::new(ArcSwap::from_pointee(WorldState::new(
                None,
                &[0.0; ACTION_DIM],
                TaskOutcome::Running,
            ))),
        };
        world.reset(EpisodeSeeds {
            episode: 0,
            arm_noise: 0,
        })?;
        Ok(world)
    }

    /// As [`MujocoWorld::new`] with the default settings, boxed for the evaluation's table of worlds.
    ///
    /// # Errors
    /// As [`MujocoWorld::new`].
    pub fn open(config: &EpisodeConfig) -> Result<Box<dyn World>, WorldError> {
        Ok(Box::new(Self::new(config, &MujocoSettings::default())?))
    }

    /// The model file this world loaded.
    pub fn model_path(&self) -> &Path {
        &self.path
    }

    /// The physics sub-step, the model's timestep.
    pub fn substep(&self) -> Duration {
        Duration::from_nanos(self.step_ns)
    }

    /// Physics sub-steps taken since the episode's reset.
    pub fn substeps(&self) -> u64 {
        self.steps
    }

    /// The turntable's angle, rad (from the hinge: physics, not a formula).
    pub fn turntable_angle_rad(&self) -> f64 {
        self.data.qpos()[self.bind.turntable.qpos]
    }

    /// How far the arm's joints lag behind a commanded ramp, seconds: the largest `kv / kp` of the
    /// six joint position servos (a servo `kp (q_cmd - q) - kv q'` follows a ramp `kv / kp` behind
    /// it once settled), read from the loaded model. The expert leads its targets by this, see
    /// [`crate::expert::physics_expert_config`].
    pub fn servo_lag_s(&self) -> f64 {
        let model = self.data.model();
        let (gain, bias) = (model.actuator_gainprm(), model.actuator_biasprm());
        self.bind
            .arm_actuators
            .iter()
            .filter_map(|&a| {
                let (kp, kv) = (gain[a][0], -bias[a][2]);
                (kp > 0.0 && kv.is_finite()).then(|| (kv / kp).max(0.0))
            })
            .fold(0.0, f64::max)
    }

    /// The newest step as the kinematic scene's state, what abp-world's scripted experts act on: the
    /// block, the tool centre point and the goal from the physics, held and stacked from the contacts
    /// (a missed grasp is not told apart from a slip here: `missed_grasps` stays 0).
    pub fn scene_state(&self) -> SceneState {
        let state = **self.latest.load();
        let vector = |e: &[f32; OBJECT_EXTRA_DIM], from: usize| {
            Vector3::new(
                f64::from(e[from]),
                f64::from(e[from + 1]),
                f64::from(e[from + 2]),
            )
        };
        let block = state
            .object(BLOCK_EXTRA_NAME)
            .map_or([0.0; OBJECT_EXTRA_DIM], |o| o.extra);
        let goal = self
            .config
            .scene
            .task
            .goal_extra_name()
            .and_then(|name| state.object(name))
            .map(|o| GoalState {
                position_m: vector(&o.extra, 0),
                velocity_m_s: vector(&o.extra, 3),
            });
        let tcp = self.data.site_xpos()[self.bind.tcp_site];
        let aperture = state.measured().get(ACTION_DIM - 1).copied().unwrap_or(0.0);
        SceneState {
            time_s: state.time_s.unwrap_or(0.0),
            block_position_m: vector(&block, 0),
            block_velocity_m_s: vector(&block, 3),
            tcp_position_m: Vector3::new(tcp[0], tcp[1], tcp[2]),
            gripper_aperture: aperture,
            held: self.contacts.held(),
            grasp_attempts: state.grasp_attempts,
            missed_grasps: 0,
            outcome: match state.outcome {
                TaskOutcome::Running => Outcome::Running,
                TaskOutcome::Success => Outcome::Success,
                TaskOutcome::Collision => Outcome::Collision,
            },
            goal,
            stacked: self.contacts.block_base && !self.contacts.fingers_touch(),
        }
    }

    /// Steps the physics to `now` (whole sub-steps), then recomputes positions and contacts.
    fn advance(&mut self, now: Duration) -> Result<(), WorldError> {
        let target = u64::try_from(now.as_nanos() / u128::from(self.step_ns)).unwrap_or(u64::MAX);
        while self.steps < target {
            self.data.step();
            self.steps += 1;
        }
        self.data.forward();
        let warnings = self.data.warning();
        for (kind, what) in [
            (MjtWarning::mjWARN_BADQACC, "acceleration not finite"),
            (MjtWarning::mjWARN_BADQVEL, "velocity not finite"),
            (MjtWarning::mjWARN_BADQPOS, "position not finite"),
        ] {
            if warnings[kind as usize].number > 0 {
                return Err(WorldError::Robot(RobotError::Fault {
                    joint: None,
                    code: None,
                    what: "MuJoCo world".to_owned(),
                    cause: Some(Arc::new(MujocoError::Diverged {
                        time_s: self.data.time(),
                        what: what.to_owned(),
                    })),
                }));
            }
        }
        Ok(())
    }

    /// The noise-free measured joints: arm positions, then the aperture.
    fn true_measured(&self) -> [f64; ACTION_DIM] {
        let qpos = self.data.qpos();
        let mut m = [0.0; ACTION_DIM];
        for (v, j) in m.iter_mut().zip(&self.bind.arm_joints) {
            *v = qpos[j.qpos];
        }
        let opening: f64 = self.bind.fingers.iter().map(|j| qpos[j.qpos]).sum();
        m[ACTION_DIM - 1] = opening / self.config.scene.gripper_max_opening_m;
        m
    }

    /// The state after the newest step, with the task's rules applied.
    fn state(&mut self, now: Duration, measured: &[f64]) -> WorldState {
        let contacts = contacts_of(&self.data, &self.bind);
        self.contacts = contacts;
        let time_s = now.as_secs_f64();
        let block = self.block_pose();
        let tcp = self.data.site_xpos()[self.bind.tcp_site];
        let goal = self.goal_pose();
        let outcome = self.tracker.update(
            time_s,
            &contacts,
            tcp,
            [0, 1, 2].map(|i| f64::from(block.extra[i])),
            goal.map(|g| [0, 1, 2].map(|i| f64::from(g.extra[i]))),
        );
        let mut state = WorldState::new(Some(time_s), measured, outcome).with_object(block);
        if let Some(goal) = goal {
            state = state.with_object(goal);
        }
        let c = self.config.scene.turntable_center_m.map(|v| v as f32);
        state = state.with_object(ObjectPose {
            name: TURNTABLE_OBJECT_NAME,
            extra: [c[0], c[1], c[2], 0.0, 0.0, 0.0],
            yaw_rad: self.turntable_angle_rad(),
        });
        state.completion_time_s = self.tracker.completion_time_s();
        state.grasp_attempts = self.tracker.grasp_attempts();
        state
    }

    /// The block's position and velocity (base frame) and its yaw.
    fn block_pose(&self) -> ObjectPose {
        let j = self.bind.block_joint;
        let q = &self.data.qpos()[j.qpos..j.qpos + 7];
        let v = &self.data.qvel()[j.dof..j.dof + 3];
        let (w, x, y, z) = (q[3], q[4], q[5], q[6]);
        ObjectPose {
            name: BLOCK_EXTRA_NAME,
            extra: [q[0], q[1], q[2], v[0], v[1], v[2]].map(|v| v as f32),
            yaw_rad: (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)),
        }
    }

    /// The task's second object: the target zone's centre (push) or the base block's (stack), moving
    /// with the turntable.
    fn goal_pose(&self) -> Option<ObjectPose> {
        let name = self.config.scene.task.goal_extra_name()?;
        let p = match self.config.scene.task {
            Task::Push => self.data.site_xpos()[self.bind.target_zone_site?],
            Task::Stack => self.data.xpos()[self.bind.base_block_body?],
            Task::Lift => return None,
        };
        let c = self.config.scene.turntable_center_m;
        let omega = self.data.qvel()[self.bind.turntable.dof];
        let v = [-omega * (p[1] - c[1]), omega * (p[0] - c[0]), 0.0];
        let mut extra = [0.0; OBJECT_EXTRA_DIM];
        for (e, x) in extra.iter_mut().zip(p.iter().chain(&v)) {
            *e = *x as f32;
        }
        Some(ObjectPose {
            name,
            extra,
            yaw_rad: 0.0,
        })
    }

    /// Places the episode's objects and the arm, and sets the turntable turning.
    fn place(&mut self, seeds: EpisodeSeeds) -> Result<(), WorldError> {
        let scene = &self.config.scene;
        let kinematic = episode_scene(&self.config, seeds.episode)
            .map_err(|e| WorldError::Episode(Box::new(e)))?;
        let start = kinematic.block_extra();
        let goal = kinematic.goal_position_at(0.0);
        let c = scene.turntable_center_m;
        let omega = scene.omega_rad_s();
        let task = scene.task;
        let bind = self.bind.clone();
        // The second object, in the turntable body's frame (angle 0 at t = 0), edited in the spare
        // copy of the model and swapped in.
        if let Some(mut model) = self.spare.take() {
            let turntable_pos = model.body_pos()[bind.turntable_body];
            // Push places the zone, stack the base block; the other tasks leave them parked where
            // the model has them (out of sight and reach).
            if let (Some(site), Task::Push, Some(g)) = (bind.target_zone_site, task, goal) {
                model.site_pos_mut()[site] = [
                    g.x - turntable_pos[0],
                    g.y - turntable_pos[1],
                    g.z - turntable_pos[2],
                ];
            }
            if let (Some(body), Task::Stack, Some(g)) = (bind.base_block_body, task, goal) {
                model.body_pos_mut()[body] = [
                    g.x - turntable_pos[0],
                    g.y - turntable_pos[1],
                    g.z - turntable_pos[2],
                ];
            }
            // The same model edited: its layout always matches.
            self.spare = self.data.try_swap_model(model).ok();
        }
        self.data.reset();
        let (x, y) = (f64::from(start[0]), f64::from(start[1]));
        let z = scene.resting_z_m();
        let yaw = (y - c[1]).atan2(x - c[0]);
        let j = bind.block_joint;
        let qpos = self.data.qpos_mut();
        qpos[j.qpos..j.qpos + 7].copy_from_slice(&[
            x,
            y,
            z,
            (0.5 * yaw).cos(),
            0.0,
            0.0,
            (0.5 * yaw).sin(),
        ]);
        for a in bind.arm_joints.iter().chain(&bind.fingers) {
            qpos[a.qpos] = 0.0;
        }
        qpos[bind.turntable.qpos] = 0.0;
        let qvel = self.data.qvel_mut();
        // Riding on the platform: omega x r, and turning with it.
        qvel[j.dof..j.dof + 6].copy_from_slice(&[
            -omega * (y - c[1]),
            omega * (x - c[0]),
            0.0,
            0.0,
            0.0,
            omega,
        ]);
        qvel[bind.turntable.dof] = omega;
        let ctrl = self.data.ctrl_mut();
        ctrl.fill(0.0);
        ctrl[bind.turntable_actuator] = omega;
        self.data.forward();
        Ok(())
    }

    /// Publishes `state` for the monitor.
    fn publish(&self, state: WorldState) {
        self.latest.store(Arc::new(state));
    }
}

/// The measurement noise of `arm`'s standard deviations, per dimension (`None`: none).
fn noise_of(arm: &SimConfig) -> Result<[Option<Normal<f64>>; ACTION_DIM], WorldError> {
    let mut noise = [None; ACTION_DIM];
    for (d, n) in noise.iter_mut().enumerate() {
        let std = if d + 1 == ACTION_DIM {
            arm.gripper_noise
        } else {
            arm.joint_noise_rad
        };
        if !(std.is_finite() && std >= 0.0) {
            return Err(WorldError::Robot(RobotError::refused(format!(
                "measurement noise {std} must be finite and >= 0"
            ))));
        }
        if std > 0.0 {
            *n = Normal::new(0.0, std).ok();
        }
    }
    Ok(noise)
}

impl World for MujocoWorld {
    fn profile(&self) -> &RobotProfile {
        &self.profile
    }

    fn reset(&mut self, seeds: EpisodeSeeds) -> Result<(), WorldError> {
        self.place(seeds)?;
        self.steps = 0;
        self.started = false;
        self.rng = ChaCha8Rng::seed_from_u64(seeds.arm_noise);
        self.tracker = TaskTracker::new(&self.config);
        let mut state = self.state(Duration::ZERO, &self.true_measured());
        state.time_s = None;
        // A new slot: monitors taken before the reset keep the episode they were taken in.
        self.latest = Arc::new(ArcSwap::from_pointee(state));
        Ok(())
    }

    fn start(&mut self, now: Duration) -> Result<(), WorldError> {
        self.advance(now)?;
        self.started = true;
        Ok(())
    }

    fn step_to(&mut self, now: Duration, measured: &mut [f64]) -> Result<(), WorldError> {
        if measured.len() != ACTION_DIM {
            return Err(WorldError::Robot(RobotError::Dimension {
                expected: ACTION_DIM,
                got: measured.len(),
            }));
        }
        self.advance(now)?;
        let truth = self.true_measured();
        for ((m, t), noise) in measured.iter_mut().zip(truth).zip(&self.noise) {
            *m = t + noise.map_or(0.0, |n| n.sample(&mut self.rng));
        }
        let state = self.state(now, measured);
        self.publish(state);
        Ok(())
    }

    fn apply(&mut self, now: Duration, commanded: &[f64]) -> Result<(), WorldError> {
        if commanded.len() != ACTION_DIM {
            return Err(WorldError::Robot(RobotError::Dimension {
                expected: ACTION_DIM,
                got: commanded.len(),
            }));
        }
        if !self.started {
            return Err(WorldError::Robot(RobotError::refused(
                "the MuJoCo world was not started".to_owned(),
            )));
        }
        if let Some((d, t)) = commanded.iter().enumerate().find(|(_, t)| !t.is_finite()) {
            return Err(WorldError::Robot(RobotError::refused(format!(
                "target of {} = {t} is not finite",
                self.profile.joint_names[d]
            ))));
        }
        self.advance(now)?;
        let p = &self.profile;
        let mut clamped = [0.0; ACTION_DIM];
        for (d, (c, t)) in clamped.iter_mut().zip(commanded).enumerate() {
            *c = t.clamp(p.position_min[d], p.position_max[d]);
        }
        let opening = clamped[ACTION_DIM - 1] * self.config.scene.gripper_max_opening_m;
        let (arm, gripper) = (self.bind.arm_actuators, self.bind.gripper_actuator);
        let [lo, hi] = self.data.model().actuator_ctrlrange()[gripper];
        let ctrl = self.data.ctrl_mut();
        for (a, t) in arm.iter().zip(&clamped) {
            ctrl[*a] = *t;
        }
        ctrl[gripper] = opening.clamp(lo.min(hi), hi.max(lo));
        Ok(())
    }

    fn stop(&mut self, now: Duration) -> Result<(), WorldError> {
        self.advance(now)?;
        // Hold where the arm is.
        let truth = self.true_measured();
        let opening = truth[ACTION_DIM - 1] * self.config.scene.gripper_max_opening_m;
        let (arm, gripper) = (self.bind.arm_actuators, self.bind.gripper_actuator);
        let ctrl = self.data.ctrl_mut();
        for (a, t) in arm.iter().zip(&truth) {
            ctrl[*a] = *t;
        }
        ctrl[gripper] = opening;
        self.started = false;
        Ok(())
    }

    fn monitor(&self) -> WorldMonitor {
        let latest = Arc::clone(&self.latest);
        WorldMonitor::new(move || **latest.load())
    }

    fn extra_names(&self) -> Vec<&'static str> {
        self.cameras.extra_names()
    }

    fn camera_names(&self) -> Vec<String> {
        self.cameras.camera_names()
    }

    fn camera(
        &self,
        name: &str,
        width: u32,
        height: u32,
    ) -> Result<Box<dyn WorldCamera>, WorldError> {
        match self.renderer {
            CameraRenderer::Raster => self.cameras.camera(name, width, height),
            CameraRenderer::Mujoco(quality) => {
                let settings = MujocoCameraSettings {
                    model_path: self.path.clone(),
                    turntable_rps: self.config.scene.turntable_rps,
                    goal: self.config.scene.task.goal_extra_name(),
                    quality,
                    ..MujocoCameraSettings::default()
                };
                open_world_camera(&settings, name, width, height)
            }
        }
    }
}
