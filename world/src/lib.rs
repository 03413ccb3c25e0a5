//! The simulated worlds: the simulated Piper lifting, pushing or stacking a block on a turntable, a
//! scripted expert per task that solves it, the renderer of the task's cameras, and recordings of its
//! episodes for `train/`. The evaluation of served policies (`abp-sim`) runs a world through the
//! [`world::World`] trait; this crate knows nothing of the client or of plotting.
//!
//! The scene follows the paper's dynamic tasks: a 40 mm block on a turntable 27 cm in front of the arm,
//! turning at one revolution per 10 s ([`scene::DYNAMIC_TURNTABLE_RPS`]), or standing still for the
//! static tasks. Three tasks ([`task::Task`]), each dynamic or static, each failing on a collision or
//! after 15 s ([`episode::EPISODE_TIMEOUT_S`]):
//! - **lift**: success is lifting the block 5 cm ([`scene::LIFT_SUCCESS_M`]);
//! - **push**: push the block with the closed fingers into a target zone, a 3 cm disc fixed on the
//!   platform ([`scene::push`]); success is the block's centre within the zone;
//! - **stack**: place the block on a second block fixed on the platform ([`scene::stack`]); success is
//!   the block released resting on it (centres within 1.5 cm).
//!
//! The completion time is the scene time of the first tick at which success holds. Measured expert
//! success on seeds 0..99 (`abp-sim record --task T --episodes 100 --turntable-rps R --out DIR`):
//! 100/100 for every task in both variants (README, "Tasks").
//!
//! Modules, one job each:
//! - [`task`]: the [`task::Task`] enum (lift, push, stack), its names and its goal extra;
//! - [`kinematics`]: Piper forward kinematics (modified DH) and damped-least-squares IK with the tool
//!   pointing down;
//! - [`scene`]: the block and turntable in closed form, grasp, release, collision and success, stepped
//!   from the measured joints; the push task's zone and contact model and the stack task's base block
//!   and landing rule in its submodules, the objects' random starts in [`scene::layout`];
//! - [`expert`]: the scripted expert (approach, descend, close, lift; push; pick, carry, place,
//!   release) within the joint, velocity and acceleration limits of [`abp_piper::profile`];
//! - [`episode`]: one episode on the simulated arm ([`abp_robot::sim::SimArm`]) at a fixed rate,
//!   and the summary over many;
//! - [`recording`]: `meta.json` + `episode_*.csv` in the format `abp_train.data.load_sim_recordings`
//!   reads; the `abp-sim` binary writes them;
//! - [`robot`]: [`robot::TurntableRobot`], any arm driver with the scene stepped on each state read,
//!   and its lock-free [`robot::SceneMonitor`], for running the task under the real control loop;
//! - [`world`]: the [`world::World`] trait, what a world gives an evaluation (reset to an episode, step,
//!   apply the commanded joints, the measured joints, the objects' poses, the task outcome, camera
//!   frames), and [`world::WorldRobot`], any world as the session's robot;
//! - [`kinematic`]: [`kinematic::KinematicWorld`], the turntable scene in closed form around the
//!   simulated arm, as a [`world::World`];
//! - [`render`]: a deterministic software renderer of the scene (table, turntable, block, arm and
//!   gripper) as the task's two fixed third-person cameras see it, RGB8 on the CPU; `abp-sim render`
//!   writes PNGs of an expert episode.
//! - [`frames`]: the rendered frames of recorded episodes (`abp-sim record --cameras front,side`), JPEG
//!   per tick and camera, read by `train/` as the episode's images;
//! - [`camera`]: a world's cameras as a `sim` camera source ([`camera::SimCamera`], an `abp-camera`
//!   source), so a vision policy sees the task through the client's camera path; `abp-sim eval` gives a
//!   model with cameras named `front` and `side` these views at the model's size.
//!
//! Observation and action: the state is the arm's measured 6 joints (rad) and gripper aperture [0, 1];
//! the action is the commanded 6 joints and aperture; the block reaches the policy as the extra tensor
//! `block` of shape `[6]` ([`scene::BLOCK_EXTRA_NAME`]): position x, y, z in metres then velocity in m/s,
//! in the arm base frame. The velocity is there because a state history alone cannot tell the policy
//! where a turning block is going (extras carry one time step, not a history). Push and stack add their
//! goal in the same layout: `target` (the zone's centre) and `base` (the base block's centre), shape
//! `[6]` ([`task::Task::goal_extra_name`], [`scene::TurntableScene::goal_extra`]).
//!
//! # Driving the scene from the control loop (policy evaluation)
//! The scene needs nothing but the measured state and the loop's clock, so `abp-client` with a trained
//! policy runs the same task by stepping a [`scene::TurntableScene`] once per tick, after reading the
//! state and before building the observation:
//! ```text
//! let mut scene = episode::episode_scene(&EpisodeConfig::with_rps(0.1), seed)?;  // the expert's block
//! each tick (now = time since the loop started):
//!     robot.read_state(now, &mut state)?;
//!     scene.step(now, &state)?;                           // block motion, grasp, success
//!     extras["block"] = scene.block_extra();              // [f32; 6], shape [6]
//!     ... policy / trajectory / safety -> robot.command(now, &target) ...
//!     if scene.success() || now >= timeout { end the episode }
//! afterwards: scene.success(), scene.completion_time_s(), scene.outcome()
//! ```
//! [`robot::TurntableRobot`] packages exactly that for the existing session: pass
//! `Box::new(TurntableRobot::new(sim_arm, scene).0)` as the session's robot, start the session with
//! `block` in its base extras (`monitor.latest().block`, the pose at t = 0), and each tick period call
//! `session.set_extra("block", monitor.latest().block.to_vec())` and stop on
//! `monitor.latest().outcome != Outcome::Running` or the timeout. [`episode::run_episode_with`] is the
//! reference loop (the expert in place of the policy). [`kinematic::KinematicWorld`] wraps the same
//! robot as a [`world::World`], which is how `abp-sim eval` runs it (`abp_world::world::WorldRobot`
//! as the session's robot, the extras and the outcome from `World::monitor`).

pub mod camera;
pub mod camera_view;
pub mod episode;
pub mod expert;
pub mod frame_strip;
pub mod frames;
pub mod kinematic;
pub mod kinematics;
pub mod recording;
pub mod render;
pub mod robot;
pub mod scene;
pub mod seed;
pub mod task;
pub mod world;
