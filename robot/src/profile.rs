//! What a robot is: its dimensions and the limits the safety layer enforces on every command.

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
