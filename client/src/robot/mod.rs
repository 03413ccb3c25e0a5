//! Robot drivers behind one small trait, so the control loop runs the same against the simulated arm
//! and the AgileX Piper over CAN.
//!
//! Actions and states use the deployment's units: the 6 joint angles in radians, then the gripper
//! aperture normalized to [0, 1].

pub mod piper;
pub mod sim;

use std::time::Duration;

/// Static facts about a robot that the control loop's safety layer enforces.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotProfile {
    /// Human-readable model name, e.g. "agilex-piper".
    pub name: String,
    /// One name per commanded dimension.
    pub joint_names: Vec<String>,
    /// Lowest allowed position per dimension (rad, or [0, 1] for the gripper).
    pub position_min: Vec<f64>,
    /// Highest allowed position per dimension.
    pub position_max: Vec<f64>,
    /// Largest allowed speed per dimension, units per second.
    pub max_velocity: Vec<f64>,
    /// Largest allowed acceleration per dimension, units per second squared.
    pub max_acceleration: Vec<f64>,
}

impl RobotProfile {
    /// Number of commanded dimensions.
    pub fn dof(&self) -> usize {
        self.joint_names.len()
    }

    /// The AgileX Piper: 6 joints with the SDK soft limits of `shared/docs/piper.md`, then the gripper
    /// (0..70 mm on the wire) as an aperture in [0, 1].
    pub fn piper() -> Self {
        const MAX_JOINT_SPEED_RAD_S: f64 = 3.0;
        const MAX_JOINT_ACCEL_RAD_S2: f64 = 5.0;
        const MAX_GRIPPER_SPEED_PER_S: f64 = 2.0;
        const MAX_GRIPPER_ACCEL_PER_S2: f64 = 10.0;
        let mut max_velocity = vec![MAX_JOINT_SPEED_RAD_S; 6];
        max_velocity.push(MAX_GRIPPER_SPEED_PER_S);
        let mut max_acceleration = vec![MAX_JOINT_ACCEL_RAD_S2; 6];
        max_acceleration.push(MAX_GRIPPER_ACCEL_PER_S2);
        #[allow(clippy::approx_constant)] // 3.14 is the vendor SDK's J2 soft limit, not pi
        Self {
            name: "agilex-piper".to_owned(),
            joint_names: ["j1", "j2", "j3", "j4", "j5", "j6", "gripper"]
                .map(str::to_owned)
                .to_vec(),
            position_min: vec![-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439, 0.0],
            position_max: vec![2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439, 1.0],
            max_velocity,
            max_acceleration,
        }
    }
}

/// Why a robot could not be brought up, read or commanded.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The hardware or its bus is not present on this host (e.g. no CAN interface).
    #[error("robot not available: {0}")]
    NotAvailable(String),
    /// Bring-up or a feedback wait did not finish in time.
    #[error("robot timed out: {0}")]
    Timeout(String),
    /// The robot reported a fault, or feedback stopped arriving; the arm has been stopped.
    #[error("robot fault: {0}")]
    Fault(String),
    /// A command was refused before it reached the robot (e.g. a target outside the joint limits).
    #[error("command refused: {0}")]
    Refused(String),
    /// A buffer passed in does not have the robot's number of dimensions.
    #[error("expected {expected} values, got {got}")]
    Dimension {
        /// The robot's number of dimensions.
        expected: usize,
        /// The length that was passed.
        got: usize,
    },
    /// An I/O error from the transport.
    #[error("robot I/O: {0}")]
    Io(#[from] std::io::Error),
}

/// A robot arm the control loop drives. Every method is called from the control thread only, once per
/// tick at most, and must not block longer than a small fraction of a tick.
///
/// `now` is the control loop's clock (time since the loop started), injected so that tests and
/// simulations can step time themselves.
pub trait Robot: Send {
    /// What the safety layer must enforce for this robot.
    fn profile(&self) -> &RobotProfile;

    /// Brings the robot up (enable, mode setting) and leaves it ready to take position commands. May block
    /// for a bounded time; called once before the loop starts.
    fn start(&mut self, now: Duration) -> Result<(), RobotError>;

    /// Writes the newest measured position of every dimension into `state`.
    fn read_state(&mut self, now: Duration, state: &mut [f64]) -> Result<(), RobotError>;

    /// Sends one position target for every dimension. Targets have already passed the safety layer.
    fn command(&mut self, now: Duration, target: &[f64]) -> Result<(), RobotError>;

    /// Leaves the robot in a safe state (holding still, or stopped) when the loop ends or fails.
    fn stop(&mut self, now: Duration) -> Result<(), RobotError>;
}
