//! Pure encoders and decoders for every AgileX Piper CAN frame the driver uses (`shared/docs/piper.md`).
//!
//! Nothing here does I/O: each command and feedback message is a small struct with `encode` (to a
//! [`RawFrame`]) and `decode` (from one), so the codec can be tested against the vendor SDK's golden frames
//! and round-tripped exhaustively. Every multi-byte field is big-endian, signed fields two's complement,
//! every frame 8 bytes with unused bytes zero.
//!
//! Angles travel in 0.001 degree. Commands convert radians with a configurable factor ([`AngleFactor`]:
//! true pi by default, the published deployment's `180000 / 3.14` available) rounded half-to-even like the
//! vendor SDK; feedback is always read with true pi, as the deployment does.

use std::f64::consts::PI;

/// 0x150 motion control 1: quick stop / reset.
pub const ID_MOTION_CTRL_1: u16 = 0x150;
/// 0x151 motion control 2: control mode, move mode, speed rate.
pub const ID_MOTION_CTRL_2: u16 = 0x151;
/// 0x155 joint targets J1, J2.
pub const ID_JOINT_CTRL_12: u16 = 0x155;
/// 0x156 joint targets J3, J4.
pub const ID_JOINT_CTRL_34: u16 = 0x156;
/// 0x157 joint targets J5, J6.
pub const ID_JOINT_CTRL_56: u16 = 0x157;
/// 0x159 gripper target.
pub const ID_GRIPPER_CTRL: u16 = 0x159;
/// 0x470 master/slave (teach/follower) configuration.
pub const ID_MASTER_SLAVE: u16 = 0x470;
/// 0x471 motor enable/disable.
pub const ID_MOTOR_ENABLE: u16 = 0x471;
/// 0x472 per-motor parameter query.
pub const ID_PARAM_QUERY: u16 = 0x472;
/// 0x473 reply: angle limits and maximum speed of one motor.
pub const ID_MOTOR_LIMITS: u16 = 0x473;
/// 0x47C reply: maximum acceleration of one motor.
pub const ID_MOTOR_MAX_ACCEL: u16 = 0x47C;
/// 0x4AF firmware version query (host -> arm) and its reply (arm -> host).
pub const ID_FIRMWARE: u16 = 0x4AF;
/// 0x2A1 arm status feedback.
pub const ID_ARM_STATUS: u16 = 0x2A1;
/// 0x2A5 joint feedback J1, J2.
pub const ID_JOINT_FB_12: u16 = 0x2A5;
/// 0x2A6 joint feedback J3, J4.
pub const ID_JOINT_FB_34: u16 = 0x2A6;
/// 0x2A7 joint feedback J5, J6.
pub const ID_JOINT_FB_56: u16 = 0x2A7;
/// 0x2A8 gripper feedback.
pub const ID_GRIPPER_FB: u16 = 0x2A8;
/// 0x251 high-speed driver feedback of motor 1 (motor n is `0x250 + n`).
pub const ID_HIGH_SPEED_BASE: u16 = 0x250;
/// 0x261 low-speed driver feedback of motor 1 (motor n is `0x260 + n`).
pub const ID_LOW_SPEED_BASE: u16 = 0x260;

/// Joint command frame IDs in joint-pair order (J1/J2, J3/J4, J5/J6).
pub const JOINT_CTRL_IDS: [u16; 3] = [ID_JOINT_CTRL_12, ID_JOINT_CTRL_34, ID_JOINT_CTRL_56];
/// Joint feedback frame IDs in joint-pair order.
pub const JOINT_FB_IDS: [u16; 3] = [ID_JOINT_FB_12, ID_JOINT_FB_34, ID_JOINT_FB_56];

/// Number of arm joints (and of joint motor drivers).
pub const NUM_JOINTS: usize = 6;
/// Gripper travel on the wire: 70 mm in 0.001 mm.
pub const GRIPPER_MAX_UM: i32 = 70_000;
/// Largest gripper effort the firmware accepts, 0.001 N·m.
pub const GRIPPER_MAX_EFFORT_MNM: u16 = 5_000;
/// 0x470 B0 value that makes the arm a motion-output (follower) arm.
pub const ROLE_FOLLOWER: u8 = 0xFC;
/// 0x159 B7 value that sets the gripper's current position as zero.
pub const GRIPPER_SET_ZERO: u8 = 0xAE;
/// Largest speed rate 0x151 accepts, percent.
pub const MAX_SPEED_RATE_PCT: u8 = 100;

/// 0.001 degree per radian with true pi: the default for commands and the only factor for feedback.
pub const MDEG_PER_RAD_TRUE_PI: f64 = 180_000.0 / PI;
/// 0.001 degree per radian as the published deployment computes it (`1000 * 180 / 3.14`).
pub const MDEG_PER_RAD_DEPLOYMENT_314: f64 = 57_324.840_764;

/// Why a frame could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// The frame carries another message than the decoder reads.
    #[error("frame id 0x{got:03X} is not {expected}")]
    WrongId {
        /// What the decoder reads.
        expected: &'static str,
        /// The frame's identifier.
        got: u16,
    },
    /// A field holds a value the protocol does not define.
    #[error("{field}: value {value} is not defined by the Piper protocol")]
    BadField {
        /// Which field.
        field: &'static str,
        /// The raw value.
        value: i64,
    },
    /// A physical value cannot be put on the wire (not finite, or outside the field's range).
    #[error("{field}: {value} cannot be encoded ({why})")]
    OutOfRange {
        /// Which field.
        field: &'static str,
        /// The value passed.
        value: f64,
        /// Why it does not fit.
        why: &'static str,
    },
}

/// One classic CAN frame as the Piper uses it: standard 11-bit id, always 8 data bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RawFrame {
    /// Standard (11-bit) identifier.
    pub id: u16,
    /// The 8 payload bytes.
    pub data: [u8; 8],
}

impl RawFrame {
    /// A frame with the given id and payload.
    pub const fn new(id: u16, data: [u8; 8]) -> Self {
        Self { id, data }
    }

    fn expect_id(&self, id: u16, expected: &'static str) -> Result<(), CodecError> {
        if self.id == id {
            Ok(())
        } else {
            Err(CodecError::WrongId {
                expected,
                got: self.id,
            })
        }
    }

    fn i32_at(&self, at: usize) -> i32 {
        i32::from_be_bytes([
            self.data[at],
            self.data[at + 1],
            self.data[at + 2],
            self.data[at + 3],
        ])
    }

    fn u16_at(&self, at: usize) -> u16 {
        u16::from_be_bytes([self.data[at], self.data[at + 1]])
    }

    fn i16_at(&self, at: usize) -> i16 {
        i16::from_be_bytes([self.data[at], self.data[at + 1]])
    }
}

impl std::fmt::Display for RawFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "0x{:03X} [", self.id)?;
        for (i, b) in self.data.iter().enumerate() {
            if i > 0 {
                f.write_str(" ")?;
            }
            write!(f, "{b:02X}")?;
        }
        f.write_str("]")
    }
}

/// The radians-to-0.001-degree factor used for joint commands.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum AngleFactor {
    /// `180000 / pi`: exact, and consistent with how feedback is read. The default.
    #[default]
    TruePi,
    /// `1000 * 180 / 3.14 = 57324.840764`, as the published deployment commands the arm. Targets then land
    /// about 0.05 % further out than commanded (feedback is read with true pi).
    Deployment314,
}

impl AngleFactor {
    /// 0.001 degree per radian.
    pub fn mdeg_per_rad(self) -> f64 {
        match self {
            Self::TruePi => MDEG_PER_RAD_TRUE_PI,
            Self::Deployment314 => MDEG_PER_RAD_DEPLOYMENT_314,
        }
    }
}

impl std::str::FromStr for AngleFactor {
    type Err = String;

    /// `true-pi` (or `pi`) and `deployment-314` (or `3.14`), for a command-line flag.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "true-pi" | "pi" => Ok(Self::TruePi),
            "deployment-314" | "3.14" => Ok(Self::Deployment314),
            other => Err(format!(
                "unknown angle factor {other:?} (expected true-pi or deployment-314)"
            )),
        }
    }
}

/// Rounds a finite value half-to-even into an `i32` wire field, refusing NaN, infinities and overflow.
fn round_to_i32(field: &'static str, value: f64) -> Result<i32, CodecError> {
    if !value.is_finite() {
        return Err(CodecError::OutOfRange {
            field,
            value,
            why: "not finite",
        });
    }
    let rounded = value.round_ties_even();
    if rounded < f64::from(i32::MIN) || rounded > f64::from(i32::MAX) {
        return Err(CodecError::OutOfRange {
            field,
            value,
            why: "outside the 32-bit field",
        });
    }
    // In range and integral after the checks above, so the cast is exact.
    Ok(rounded as i32)
}

/// Radians to 0.001 degree with the given factor, rounded half-to-even (bit-exact with the vendor SDK).
pub fn rad_to_mdeg(angle_rad: f64, factor: AngleFactor) -> Result<i32, CodecError> {
    round_to_i32("joint angle", angle_rad * factor.mdeg_per_rad())
}

/// 0.001 degree feedback to radians (always true pi).
pub fn mdeg_to_rad(angle_mdeg: i32) -> f64 {
    f64::from(angle_mdeg) / MDEG_PER_RAD_TRUE_PI
}

/// Gripper aperture in [0, 1] to the wire position (0.001 mm, 0..70000), rounded half-to-even.
pub fn aperture_to_um(aperture: f64) -> Result<i32, CodecError> {
    if !(0.0..=1.0).contains(&aperture) {
        return Err(CodecError::OutOfRange {
            field: "gripper aperture",
            value: aperture,
            why: "outside [0, 1]",
        });
    }
    round_to_i32("gripper aperture", aperture * f64::from(GRIPPER_MAX_UM))
}

/// Wire gripper position (0.001 mm) to an aperture (1 = 70 mm open; not clamped).
pub fn um_to_aperture(position_um: i32) -> f64 {
    f64::from(position_um) / f64::from(GRIPPER_MAX_UM)
}

/// Action of 0x150 motion control 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionAction {
    /// 0x00: nothing.
    None,
    /// 0x01: quick stop, a damped descent.
    QuickStop,
    /// 0x02: resume/reset; cuts power, the arm drops.
    Reset,
}

/// 0x150 motion control 1 (quick stop / reset).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotionCtrl1 {
    /// What the arm should do.
    pub action: MotionAction,
}

impl MotionCtrl1 {
    /// The frame.
    pub fn encode(&self) -> RawFrame {
        let b0 = match self.action {
            MotionAction::None => 0x00,
            MotionAction::QuickStop => 0x01,
            MotionAction::Reset => 0x02,
        };
        RawFrame::new(ID_MOTION_CTRL_1, [b0, 0, 0, 0, 0, 0, 0, 0])
    }

    /// Reads a 0x150 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_MOTION_CTRL_1, "0x150 motion control 1")?;
        let action = match frame.data[0] {
            0x00 => MotionAction::None,
            0x01 => MotionAction::QuickStop,
            0x02 => MotionAction::Reset,
            other => {
                return Err(CodecError::BadField {
                    field: "0x150 B0 action",
                    value: other.into(),
                });
            }
        };
        Ok(Self { action })
    }
}

/// 0x151 B0 control mode: commands over CAN.
pub const CTRL_MODE_CAN: u8 = 0x01;
/// 0x151 B1 / 0x2A1 B2 move mode: joint space (MOVE J).
pub const MOVE_MODE_JOINT: u8 = 0x01;
/// 0x151 B3: position-velocity mode.
pub const MIT_MODE_POSITION_VELOCITY: u8 = 0x00;

/// 0x151 B5 installation position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Installation {
    /// 0x00: leave as configured.
    #[default]
    Unchanged,
    /// 0x01: horizontal (upright) mount.
    Horizontal,
    /// 0x02: side mount, left.
    SideLeft,
    /// 0x03: side mount, right.
    SideRight,
}

impl Installation {
    fn to_byte(self) -> u8 {
        match self {
            Self::Unchanged => 0x00,
            Self::Horizontal => 0x01,
            Self::SideLeft => 0x02,
            Self::SideRight => 0x03,
        }
    }

    fn from_byte(b: u8) -> Result<Self, CodecError> {
        Ok(match b {
            0x00 => Self::Unchanged,
            0x01 => Self::Horizontal,
            0x02 => Self::SideLeft,
            0x03 => Self::SideRight,
            other => {
                return Err(CodecError::BadField {
                    field: "0x151 B5 installation",
                    value: other.into(),
                });
            }
        })
    }
}

/// 0x151 motion control 2: control mode, move mode and speed rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotionCtrl2 {
    /// B0 control mode ([`CTRL_MODE_CAN`]).
    pub ctrl_mode: u8,
    /// B1 move mode ([`MOVE_MODE_JOINT`]).
    pub move_mode: u8,
    /// B2 speed rate, 0..=100 %.
    pub speed_rate_pct: u8,
    /// B3 ([`MIT_MODE_POSITION_VELOCITY`]).
    pub mit_mode: u8,
    /// B5 installation position.
    pub installation: Installation,
}

impl MotionCtrl2 {
    /// CAN control, joint moves, position-velocity mode, installation unchanged, at `speed_rate_pct`.
    pub fn can_joint(speed_rate_pct: u8) -> Result<Self, CodecError> {
        if speed_rate_pct > MAX_SPEED_RATE_PCT {
            return Err(CodecError::BadField {
                field: "0x151 B2 speed rate (0..=100 %)",
                value: speed_rate_pct.into(),
            });
        }
        Ok(Self {
            ctrl_mode: CTRL_MODE_CAN,
            move_mode: MOVE_MODE_JOINT,
            speed_rate_pct,
            mit_mode: MIT_MODE_POSITION_VELOCITY,
            installation: Installation::Unchanged,
        })
    }

    /// The frame.
    pub fn encode(&self) -> RawFrame {
        RawFrame::new(
            ID_MOTION_CTRL_2,
            [
                self.ctrl_mode,
                self.move_mode,
                self.speed_rate_pct,
                self.mit_mode,
                0,
                self.installation.to_byte(),
                0,
                0,
            ],
        )
    }

    /// Reads a 0x151 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_MOTION_CTRL_2, "0x151 motion control 2")?;
        let d = frame.data;
        if d[2] > MAX_SPEED_RATE_PCT {
            return Err(CodecError::BadField {
                field: "0x151 B2 speed rate (0..=100 %)",
                value: d[2].into(),
            });
        }
        Ok(Self {
            ctrl_mode: d[0],
            move_mode: d[1],
            speed_rate_pct: d[2],
            mit_mode: d[3],
            installation: Installation::from_byte(d[5])?,
        })
    }
}

/// Two joint angles in 0.001 degree: the payload of 0x155..0x157 (targets) and 0x2A5..0x2A7 (feedback).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JointPair {
    /// The lower-numbered joint of the pair (J1, J3 or J5).
    pub first_mdeg: i32,
    /// The higher-numbered joint (J2, J4 or J6).
    pub second_mdeg: i32,
}

impl JointPair {
    /// The frame with the given id (one of [`JOINT_CTRL_IDS`] or [`JOINT_FB_IDS`]).
    pub fn encode(&self, id: u16) -> RawFrame {
        let mut data = [0u8; 8];
        data[..4].copy_from_slice(&self.first_mdeg.to_be_bytes());
        data[4..].copy_from_slice(&self.second_mdeg.to_be_bytes());
        RawFrame::new(id, data)
    }

    /// Reads the payload of a joint frame; the caller has matched the id.
    pub fn decode_payload(frame: &RawFrame) -> Self {
        Self {
            first_mdeg: frame.i32_at(0),
            second_mdeg: frame.i32_at(4),
        }
    }
}

/// Which pair (0, 1, 2) a joint command frame id addresses.
pub fn joint_ctrl_pair_index(id: u16) -> Option<usize> {
    JOINT_CTRL_IDS.iter().position(|&x| x == id)
}

/// Which pair (0, 1, 2) a joint feedback frame id carries.
pub fn joint_fb_pair_index(id: u16) -> Option<usize> {
    JOINT_FB_IDS.iter().position(|&x| x == id)
}

/// A full joint target, already in 0.001 degree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JointTargets {
    /// J1..J6 in 0.001 degree.
    pub mdeg: [i32; NUM_JOINTS],
}

impl JointTargets {
    /// Converts radians with `factor` (half-to-even), refusing non-finite values.
    pub fn from_rad(q_rad: &[f64; NUM_JOINTS], factor: AngleFactor) -> Result<Self, CodecError> {
        let mut mdeg = [0i32; NUM_JOINTS];
        for (out, &q) in mdeg.iter_mut().zip(q_rad) {
            *out = rad_to_mdeg(q, factor)?;
        }
        Ok(Self { mdeg })
    }

    /// The three frames 0x155, 0x156, 0x157, in that order.
    pub fn encode(&self) -> [RawFrame; 3] {
        [0, 1, 2].map(|pair| {
            JointPair {
                first_mdeg: self.mdeg[2 * pair],
                second_mdeg: self.mdeg[2 * pair + 1],
            }
            .encode(JOINT_CTRL_IDS[pair])
        })
    }
}

/// 0x159 B6: what the gripper driver should do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripperMode {
    /// 0x00: disable.
    Disable,
    /// 0x01: enable.
    Enable,
    /// 0x02: disable and clear errors.
    DisableClearError,
    /// 0x03: enable and clear errors.
    EnableClearError,
}

impl GripperMode {
    fn to_byte(self) -> u8 {
        match self {
            Self::Disable => 0x00,
            Self::Enable => 0x01,
            Self::DisableClearError => 0x02,
            Self::EnableClearError => 0x03,
        }
    }

    fn from_byte(b: u8) -> Result<Self, CodecError> {
        Ok(match b {
            0x00 => Self::Disable,
            0x01 => Self::Enable,
            0x02 => Self::DisableClearError,
            0x03 => Self::EnableClearError,
            other => {
                return Err(CodecError::BadField {
                    field: "0x159 B6 gripper mode",
                    value: other.into(),
                });
            }
        })
    }

    /// Whether the gripper ends up enabled.
    pub fn enables(self) -> bool {
        matches!(self, Self::Enable | Self::EnableClearError)
    }
}

/// 0x159 gripper command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GripperCommand {
    /// Target opening, 0.001 mm (0..=70000).
    pub position_um: i32,
    /// Effort, 0.001 N·m (0..=5000).
    pub effort_mnm: u16,
    /// Enable / disable / clear errors.
    pub mode: GripperMode,
    /// Set the current position as zero (B7 = 0xAE).
    pub set_zero: bool,
}

impl GripperCommand {
    /// The frame; refuses an effort above 5000 (5 N·m).
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        if self.effort_mnm > GRIPPER_MAX_EFFORT_MNM {
            return Err(CodecError::OutOfRange {
                field: "gripper effort (0.001 N·m)",
                value: f64::from(self.effort_mnm),
                why: "above 5000",
            });
        }
        let mut data = [0u8; 8];
        data[..4].copy_from_slice(&self.position_um.to_be_bytes());
        data[4..6].copy_from_slice(&self.effort_mnm.to_be_bytes());
        data[6] = self.mode.to_byte();
        data[7] = if self.set_zero { GRIPPER_SET_ZERO } else { 0 };
        Ok(RawFrame::new(ID_GRIPPER_CTRL, data))
    }

    /// Reads a 0x159 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_GRIPPER_CTRL, "0x159 gripper command")?;
        let set_zero = match frame.data[7] {
            0 => false,
            GRIPPER_SET_ZERO => true,
            other => {
                return Err(CodecError::BadField {
                    field: "0x159 B7 set zero",
                    value: other.into(),
                });
            }
        };
        Ok(Self {
            position_um: frame.i32_at(0),
            effort_mnm: frame.u16_at(4),
            mode: GripperMode::from_byte(frame.data[6])?,
            set_zero,
        })
    }
}

/// Motor selector of 0x471 and 0x472.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotorSelect {
    /// One joint motor, 1..=6.
    One(u8),
    /// All motors (7).
    All,
}

impl MotorSelect {
    const ALL: u8 = 7;

    fn to_byte(self) -> u8 {
        match self {
            Self::One(n) => n,
            Self::All => Self::ALL,
        }
    }

    fn from_byte(b: u8) -> Result<Self, CodecError> {
        match b {
            1..=6 => Ok(Self::One(b)),
            Self::ALL => Ok(Self::All),
            other => Err(CodecError::BadField {
                field: "motor number (1..=6, 7 = all)",
                value: other.into(),
            }),
        }
    }

    /// Whether the selector addresses motor `n` (1..=6).
    pub fn includes(self, n: u8) -> bool {
        match self {
            Self::One(m) => m == n,
            Self::All => true,
        }
    }
}

/// 0x471 motor enable / disable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotorEnable {
    /// Which motor(s).
    pub motor: MotorSelect,
    /// true: enable (0x02); false: disable (0x01), which cuts power at once.
    pub enable: bool,
}

impl MotorEnable {
    /// The frame; refuses a motor number outside 1..=6.
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        let b0 = self.motor.to_byte();
        MotorSelect::from_byte(b0)?;
        let b1 = if self.enable { 0x02 } else { 0x01 };
        Ok(RawFrame::new(ID_MOTOR_ENABLE, [b0, b1, 0, 0, 0, 0, 0, 0]))
    }

    /// Reads a 0x471 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_MOTOR_ENABLE, "0x471 motor enable")?;
        let motor = MotorSelect::from_byte(frame.data[0])?;
        let enable = match frame.data[1] {
            0x01 => false,
            0x02 => true,
            other => {
                return Err(CodecError::BadField {
                    field: "0x471 B1 enable flag",
                    value: other.into(),
                });
            }
        };
        Ok(Self { motor, enable })
    }
}

/// 0x470 master/slave configuration; the driver only ever sends the follower role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MasterSlaveConfig {
    /// B0 role ([`ROLE_FOLLOWER`] = motion-output arm).
    pub role: u8,
}

impl MasterSlaveConfig {
    /// The follower (motion-output) configuration.
    pub const FOLLOWER: Self = Self {
        role: ROLE_FOLLOWER,
    };

    /// The frame.
    pub fn encode(&self) -> RawFrame {
        RawFrame::new(ID_MASTER_SLAVE, [self.role, 0, 0, 0, 0, 0, 0, 0])
    }

    /// Reads a 0x470 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_MASTER_SLAVE, "0x470 master/slave config")?;
        Ok(Self {
            role: frame.data[0],
        })
    }
}

/// What a 0x472 query asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamQueryKind {
    /// 0x01: angle limits and maximum speed, answered on 0x473.
    AngleLimitsMaxSpeed,
    /// 0x02: maximum acceleration, answered on 0x47C.
    MaxAcceleration,
}

/// 0x472 per-motor parameter query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamQuery {
    /// Motor 1..=6.
    pub motor: u8,
    /// What to read.
    pub kind: ParamQueryKind,
}

impl ParamQuery {
    /// The frame; refuses a motor number outside 1..=6.
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        if !(1..=6).contains(&self.motor) {
            return Err(CodecError::BadField {
                field: "0x472 B0 motor (1..=6)",
                value: self.motor.into(),
            });
        }
        let b1 = match self.kind {
            ParamQueryKind::AngleLimitsMaxSpeed => 0x01,
            ParamQueryKind::MaxAcceleration => 0x02,
        };
        Ok(RawFrame::new(
            ID_PARAM_QUERY,
            [self.motor, b1, 0, 0, 0, 0, 0, 0],
        ))
    }

    /// Reads a 0x472 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_PARAM_QUERY, "0x472 parameter query")?;
        let motor = frame.data[0];
        if !(1..=6).contains(&motor) {
            return Err(CodecError::BadField {
                field: "0x472 B0 motor (1..=6)",
                value: motor.into(),
            });
        }
        let kind = match frame.data[1] {
            0x01 => ParamQueryKind::AngleLimitsMaxSpeed,
            0x02 => ParamQueryKind::MaxAcceleration,
            other => {
                return Err(CodecError::BadField {
                    field: "0x472 B1 query kind",
                    value: other.into(),
                });
            }
        };
        Ok(Self { motor, kind })
    }
}

/// The 0x4AF firmware version request (`01 00 00 00 00 00 00 00`).
pub fn firmware_query() -> RawFrame {
    RawFrame::new(ID_FIRMWARE, [0x01, 0, 0, 0, 0, 0, 0, 0])
}

/// Prefix of the firmware version string in 0x4AF replies.
pub const FIRMWARE_PREFIX: &[u8] = b"S-V";
/// Longest firmware version string the driver keeps.
pub const FIRMWARE_VERSION_MAX_LEN: usize = 16;

/// Finds the firmware version ("S-V...") in the concatenated payloads of 0x4AF replies: from the
/// prefix up to the first byte that is not printable ASCII, at most [`FIRMWARE_VERSION_MAX_LEN`] chars.
pub fn parse_firmware_version(bytes: &[u8]) -> Option<String> {
    let start = bytes
        .windows(FIRMWARE_PREFIX.len())
        .position(|w| w == FIRMWARE_PREFIX)?;
    let version: String = bytes[start..]
        .iter()
        .take(FIRMWARE_VERSION_MAX_LEN)
        .take_while(|b| b.is_ascii_graphic())
        .map(|&b| char::from(b))
        .collect();
    Some(version)
}

/// 0x2A1 B1 arm status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmStatusCode {
    /// 0: normal.
    Normal,
    /// 1: emergency stop (also after a quick stop).
    EmergencyStop,
    /// 4: a target angle was over a limit; the arm stays stuck until reset.
    TargetAngleOverLimit,
    /// 5: joint communication error.
    JointCommsError,
    /// 7: collision.
    Collision,
    /// 9: joint abnormal.
    JointAbnormal,
    /// Any other code: a fault the protocol notes do not name.
    OtherFault(u8),
}

impl ArmStatusCode {
    /// From the wire byte.
    pub fn from_byte(b: u8) -> Self {
        match b {
            0 => Self::Normal,
            1 => Self::EmergencyStop,
            4 => Self::TargetAngleOverLimit,
            5 => Self::JointCommsError,
            7 => Self::Collision,
            9 => Self::JointAbnormal,
            other => Self::OtherFault(other),
        }
    }

    /// The wire byte.
    pub fn to_byte(self) -> u8 {
        match self {
            Self::Normal => 0,
            Self::EmergencyStop => 1,
            Self::TargetAngleOverLimit => 4,
            Self::JointCommsError => 5,
            Self::Collision => 7,
            Self::JointAbnormal => 9,
            Self::OtherFault(b) => b,
        }
    }
}

impl std::fmt::Display for ArmStatusCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Normal => f.write_str("0 (normal)"),
            Self::EmergencyStop => f.write_str("1 (emergency stop)"),
            Self::TargetAngleOverLimit => f.write_str("4 (target angle over limit)"),
            Self::JointCommsError => f.write_str("5 (joint communication error)"),
            Self::Collision => f.write_str("7 (collision)"),
            Self::JointAbnormal => f.write_str("9 (joint abnormal)"),
            Self::OtherFault(b) => write!(f, "{b} (fault)"),
        }
    }
}

/// 0x2A1 arm status feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArmStatus {
    /// B0 control mode (1 = CAN).
    pub ctrl_mode: u8,
    /// B1 arm status.
    pub status: ArmStatusCode,
    /// B2 move mode (1 = joint).
    pub move_mode: u8,
    /// B3 teach status.
    pub teach_status: u8,
    /// B4 motion status (0 = target reached).
    pub motion_status: u8,
    /// B5 trajectory number.
    pub trajectory_num: u8,
    /// B6 bits 0..5: joint 1..6 over its angle limit.
    pub angle_limit_mask: u8,
    /// B7 bits 0..5: joint 1..6 communication error.
    pub comms_error_mask: u8,
}

impl ArmStatus {
    /// The frame (as the arm sends it; used by the simulator).
    pub fn encode(&self) -> RawFrame {
        RawFrame::new(
            ID_ARM_STATUS,
            [
                self.ctrl_mode,
                self.status.to_byte(),
                self.move_mode,
                self.teach_status,
                self.motion_status,
                self.trajectory_num,
                self.angle_limit_mask,
                self.comms_error_mask,
            ],
        )
    }

    /// Reads a 0x2A1 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_ARM_STATUS, "0x2A1 arm status")?;
        let d = frame.data;
        Ok(Self {
            ctrl_mode: d[0],
            status: ArmStatusCode::from_byte(d[1]),
            move_mode: d[2],
            teach_status: d[3],
            motion_status: d[4],
            trajectory_num: d[5],
            angle_limit_mask: d[6],
            comms_error_mask: d[7],
        })
    }
}

/// 0x2A8 B6 gripper status bits.
pub mod gripper_bits {
    /// Bit 0: undervoltage.
    pub const UNDERVOLTAGE: u8 = 1 << 0;
    /// Bit 1: motor over-temperature.
    pub const MOTOR_OVER_TEMP: u8 = 1 << 1;
    /// Bit 2: overcurrent.
    pub const OVERCURRENT: u8 = 1 << 2;
    /// Bit 3: driver over-temperature.
    pub const DRIVER_OVER_TEMP: u8 = 1 << 3;
    /// Bit 4: sensor fault.
    pub const SENSOR_FAULT: u8 = 1 << 4;
    /// Bit 5: driver error.
    pub const DRIVER_ERROR: u8 = 1 << 5;
    /// Bit 6: enabled.
    pub const ENABLED: u8 = 1 << 6;
    /// Bit 7: homed.
    pub const HOMED: u8 = 1 << 7;
    /// Every fault bit (0..5).
    pub const FAULTS: u8 = 0x3F;
    /// Fault bit names, bit 0 first.
    pub const FAULT_NAMES: [&str; 6] = [
        "undervoltage",
        "motor over-temperature",
        "overcurrent",
        "driver over-temperature",
        "sensor fault",
        "driver error",
    ];
}

/// 0x2A8 gripper feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GripperFeedback {
    /// Opening, 0.001 mm.
    pub position_um: i32,
    /// Effort, 0.001 N·m.
    pub effort_mnm: i16,
    /// B6 status bits ([`gripper_bits`]).
    pub status: u8,
}

impl GripperFeedback {
    /// The frame (as the arm sends it).
    pub fn encode(&self) -> RawFrame {
        let mut data = [0u8; 8];
        data[..4].copy_from_slice(&self.position_um.to_be_bytes());
        data[4..6].copy_from_slice(&self.effort_mnm.to_be_bytes());
        data[6] = self.status;
        RawFrame::new(ID_GRIPPER_FB, data)
    }

    /// Reads a 0x2A8 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_GRIPPER_FB, "0x2A8 gripper feedback")?;
        Ok(Self {
            position_um: frame.i32_at(0),
            effort_mnm: frame.i16_at(4),
            status: frame.data[6],
        })
    }

    /// Whether bit 6 (enabled) is set.
    pub fn enabled(&self) -> bool {
        self.status & gripper_bits::ENABLED != 0
    }

    /// The fault bits (0..5) that are set.
    pub fn faults(&self) -> u8 {
        self.status & gripper_bits::FAULTS
    }
}

/// Low-speed driver feedback B5 status bits.
pub mod driver_bits {
    /// Bit 6: the motor is enabled.
    pub const ENABLED: u8 = 1 << 6;
    /// Every fault bit (all but bit 6).
    pub const FAULTS: u8 = !ENABLED;
    /// Name of each bit, bit 0 first (bit 6 is the enabled flag).
    pub const NAMES: [&str; 8] = [
        "undervoltage",
        "over-temperature",
        "overcurrent",
        "driver over-temperature",
        "collision protection",
        "driver error",
        "enabled",
        "stall",
    ];
}

/// 0x261..0x266 low-speed driver feedback of one motor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LowSpeedFeedback {
    /// Motor 1..=6 (from the frame id).
    pub motor: u8,
    /// Supply voltage, 0.1 V.
    pub voltage_dv: u16,
    /// Driver temperature, °C.
    pub driver_temp_c: i16,
    /// Motor temperature, °C.
    pub motor_temp_c: i8,
    /// B5 status bits ([`driver_bits`]).
    pub status: u8,
    /// Bus current, 0.001 A.
    pub bus_current_ma: u16,
}

impl LowSpeedFeedback {
    /// The frame (as the arm sends it); refuses a motor outside 1..=6.
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        let id = motor_id(ID_LOW_SPEED_BASE, self.motor)?;
        let mut data = [0u8; 8];
        data[..2].copy_from_slice(&self.voltage_dv.to_be_bytes());
        data[2..4].copy_from_slice(&self.driver_temp_c.to_be_bytes());
        data[4] = self.motor_temp_c.to_be_bytes()[0];
        data[5] = self.status;
        data[6..].copy_from_slice(&self.bus_current_ma.to_be_bytes());
        Ok(RawFrame::new(id, data))
    }

    /// Reads a 0x261..0x266 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        let motor = motor_of(frame, ID_LOW_SPEED_BASE, "0x261..0x266 low-speed feedback")?;
        Ok(Self {
            motor,
            voltage_dv: frame.u16_at(0),
            driver_temp_c: frame.i16_at(2),
            motor_temp_c: i8::from_be_bytes([frame.data[4]]),
            status: frame.data[5],
            bus_current_ma: frame.u16_at(6),
        })
    }

    /// Whether bit 6 (enabled) is set.
    pub fn enabled(&self) -> bool {
        self.status & driver_bits::ENABLED != 0
    }

    /// The fault bits that are set.
    pub fn faults(&self) -> u8 {
        self.status & driver_bits::FAULTS
    }
}

/// 0x251..0x256 high-speed driver feedback of one motor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HighSpeedFeedback {
    /// Motor 1..=6 (from the frame id).
    pub motor: u8,
    /// Speed, 0.001 rad/s.
    pub speed_mrad_s: i16,
    /// Current, 0.001 A.
    pub current_ma: i16,
    /// Motor position as the driver reports it (raw).
    pub position_raw: i32,
}

impl HighSpeedFeedback {
    /// The frame (as the arm sends it); refuses a motor outside 1..=6.
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        let id = motor_id(ID_HIGH_SPEED_BASE, self.motor)?;
        let mut data = [0u8; 8];
        data[..2].copy_from_slice(&self.speed_mrad_s.to_be_bytes());
        data[2..4].copy_from_slice(&self.current_ma.to_be_bytes());
        data[4..].copy_from_slice(&self.position_raw.to_be_bytes());
        Ok(RawFrame::new(id, data))
    }

    /// Reads a 0x251..0x256 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        let motor = motor_of(
            frame,
            ID_HIGH_SPEED_BASE,
            "0x251..0x256 high-speed feedback",
        )?;
        Ok(Self {
            motor,
            speed_mrad_s: frame.i16_at(0),
            current_ma: frame.i16_at(2),
            position_raw: frame.i32_at(4),
        })
    }
}

/// 0x473 reply: the firmware's angle limits and maximum speed of one motor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotorLimits {
    /// Motor 1..=6.
    pub motor: u8,
    /// Upper angle limit, 0.1 degree.
    pub max_angle_ddeg: i16,
    /// Lower angle limit, 0.1 degree.
    pub min_angle_ddeg: i16,
    /// Maximum joint speed, 0.001 rad/s.
    pub max_speed_mrad_s: u16,
}

impl MotorLimits {
    /// The frame (as the arm sends it).
    pub fn encode(&self) -> RawFrame {
        let mut data = [0u8; 8];
        data[0] = self.motor;
        data[1..3].copy_from_slice(&self.max_angle_ddeg.to_be_bytes());
        data[3..5].copy_from_slice(&self.min_angle_ddeg.to_be_bytes());
        data[5..7].copy_from_slice(&self.max_speed_mrad_s.to_be_bytes());
        RawFrame::new(ID_MOTOR_LIMITS, data)
    }

    /// Reads a 0x473 frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_MOTOR_LIMITS, "0x473 motor limits")?;
        Ok(Self {
            motor: frame.data[0],
            max_angle_ddeg: frame.i16_at(1),
            min_angle_ddeg: frame.i16_at(3),
            max_speed_mrad_s: frame.u16_at(5),
        })
    }

    /// Lower limit in radians.
    pub fn min_rad(&self) -> f64 {
        f64::from(self.min_angle_ddeg).to_radians() / 10.0
    }

    /// Upper limit in radians.
    pub fn max_rad(&self) -> f64 {
        f64::from(self.max_angle_ddeg).to_radians() / 10.0
    }

    /// Maximum speed in rad/s.
    pub fn max_speed_rad_s(&self) -> f64 {
        f64::from(self.max_speed_mrad_s) / 1000.0
    }
}

/// 0x47C reply: the firmware's maximum acceleration of one motor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotorMaxAccel {
    /// Motor 1..=6.
    pub motor: u8,
    /// Maximum acceleration, 0.001 rad/s².
    pub max_accel_mrad_s2: u16,
}

impl MotorMaxAccel {
    /// The frame (as the arm sends it).
    pub fn encode(&self) -> RawFrame {
        let mut data = [0u8; 8];
        data[0] = self.motor;
        data[1..3].copy_from_slice(&self.max_accel_mrad_s2.to_be_bytes());
        RawFrame::new(ID_MOTOR_MAX_ACCEL, data)
    }

    /// Reads a 0x47C frame.
    pub fn decode(frame: &RawFrame) -> Result<Self, CodecError> {
        frame.expect_id(ID_MOTOR_MAX_ACCEL, "0x47C motor max acceleration")?;
        Ok(Self {
            motor: frame.data[0],
            max_accel_mrad_s2: frame.u16_at(1),
        })
    }

    /// Maximum acceleration in rad/s².
    pub fn max_accel_rad_s2(&self) -> f64 {
        f64::from(self.max_accel_mrad_s2) / 1000.0
    }
}

fn motor_id(base: u16, motor: u8) -> Result<u16, CodecError> {
    if (1..=6).contains(&motor) {
        Ok(base + u16::from(motor))
    } else {
        Err(CodecError::BadField {
            field: "motor number (1..=6)",
            value: motor.into(),
        })
    }
}

fn motor_of(frame: &RawFrame, base: u16, expected: &'static str) -> Result<u8, CodecError> {
    match frame.id.checked_sub(base) {
        Some(n @ 1..=6) => Ok(n as u8),
        _ => Err(CodecError::WrongId {
            expected,
            got: frame.id,
        }),
    }
}

/// Every frame the arm sends that the driver reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feedback {
    /// 0x2A1.
    Status(ArmStatus),
    /// 0x2A5..0x2A7: pair index 0..=2 and the two angles.
    Joints(usize, JointPair),
    /// 0x2A8.
    Gripper(GripperFeedback),
    /// 0x261..0x266.
    LowSpeed(LowSpeedFeedback),
    /// 0x251..0x256.
    HighSpeed(HighSpeedFeedback),
    /// 0x473.
    MotorLimits(MotorLimits),
    /// 0x47C.
    MotorMaxAccel(MotorMaxAccel),
    /// 0x4AF: 8 bytes of the firmware version reply.
    Firmware([u8; 8]),
}

impl Feedback {
    /// Reads any feedback frame; `Ok(None)` for an id the driver does not read (e.g. end pose frames).
    pub fn decode(frame: &RawFrame) -> Result<Option<Self>, CodecError> {
        let id = frame.id;
        Ok(Some(match id {
            ID_ARM_STATUS => Self::Status(ArmStatus::decode(frame)?),
            ID_GRIPPER_FB => Self::Gripper(GripperFeedback::decode(frame)?),
            ID_MOTOR_LIMITS => Self::MotorLimits(MotorLimits::decode(frame)?),
            ID_MOTOR_MAX_ACCEL => Self::MotorMaxAccel(MotorMaxAccel::decode(frame)?),
            ID_FIRMWARE => Self::Firmware(frame.data),
            0x251..=0x256 => Self::HighSpeed(HighSpeedFeedback::decode(frame)?),
            0x261..=0x266 => Self::LowSpeed(LowSpeedFeedback::decode(frame)?),
            _ => match joint_fb_pair_index(id) {
                Some(pair) => Self::Joints(pair, JointPair::decode_payload(frame)),
                None => return Ok(None),
            },
        }))
    }

    /// The frame (as the arm sends it).
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        Ok(match self {
            Self::Status(s) => s.encode(),
            Self::Joints(pair, j) => {
                let id = JOINT_FB_IDS.get(*pair).ok_or(CodecError::BadField {
                    field: "joint feedback pair (0..=2)",
                    value: *pair as i64,
                })?;
                j.encode(*id)
            }
            Self::Gripper(g) => g.encode(),
            Self::LowSpeed(l) => l.encode()?,
            Self::HighSpeed(h) => h.encode()?,
            Self::MotorLimits(m) => m.encode(),
            Self::MotorMaxAccel(m) => m.encode(),
            Self::Firmware(bytes) => RawFrame::new(ID_FIRMWARE, *bytes),
        })
    }
}

/// Every frame the host sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// 0x150.
    MotionCtrl1(MotionCtrl1),
    /// 0x151.
    MotionCtrl2(MotionCtrl2),
    /// 0x155..0x157: pair index 0..=2 and the two angles.
    Joints(usize, JointPair),
    /// 0x159.
    Gripper(GripperCommand),
    /// 0x470.
    MasterSlave(MasterSlaveConfig),
    /// 0x471.
    MotorEnable(MotorEnable),
    /// 0x472.
    ParamQuery(ParamQuery),
    /// 0x4AF with B0 = 0x01.
    FirmwareQuery,
}

impl Command {
    /// Reads any command frame (the simulator's side); `Ok(None)` for an id that is not a command.
    pub fn decode(frame: &RawFrame) -> Result<Option<Self>, CodecError> {
        Ok(Some(match frame.id {
            ID_MOTION_CTRL_1 => Self::MotionCtrl1(MotionCtrl1::decode(frame)?),
            ID_MOTION_CTRL_2 => Self::MotionCtrl2(MotionCtrl2::decode(frame)?),
            ID_GRIPPER_CTRL => Self::Gripper(GripperCommand::decode(frame)?),
            ID_MASTER_SLAVE => Self::MasterSlave(MasterSlaveConfig::decode(frame)?),
            ID_MOTOR_ENABLE => Self::MotorEnable(MotorEnable::decode(frame)?),
            ID_PARAM_QUERY => Self::ParamQuery(ParamQuery::decode(frame)?),
            ID_FIRMWARE if frame.data == firmware_query().data => Self::FirmwareQuery,
            id => match joint_ctrl_pair_index(id) {
                Some(pair) => Self::Joints(pair, JointPair::decode_payload(frame)),
                None => return Ok(None),
            },
        }))
    }

    /// The frame.
    pub fn encode(&self) -> Result<RawFrame, CodecError> {
        Ok(match self {
            Self::MotionCtrl1(c) => c.encode(),
            Self::MotionCtrl2(c) => c.encode(),
            Self::Joints(pair, j) => {
                let id = JOINT_CTRL_IDS.get(*pair).ok_or(CodecError::BadField {
                    field: "joint command pair (0..=2)",
                    value: *pair as i64,
                })?;
                j.encode(*id)
            }
            Self::Gripper(g) => g.encode()?,
            Self::MasterSlave(m) => m.encode(),
            Self::MotorEnable(m) => m.encode()?,
            Self::ParamQuery(q) => q.encode()?,
            Self::FirmwareQuery => firmware_query(),
        })
    }
}

#[cfg(test)]
mod tests {
    // Tests may unwrap: a failure is the assertion.

    use super::*;
    use proptest::prelude::*;

    fn hex(s: &str) -> [u8; 8] {
        let v: Vec<u8> = s
            .split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect();
        v.try_into().unwrap()
    }

    const GOLDEN_Q: [f64; 6] = [0.2, 0.2, -0.2, 0.3, -0.2, 0.5];

    #[test]
    fn golden_joints_deployment_314() {
        let t = JointTargets::from_rad(&GOLDEN_Q, AngleFactor::Deployment314).unwrap();
        assert_eq!(t.mdeg, [11465, 11465, -11465, 17197, -11465, 28662]);
        let [a, b, c] = t.encode();
        assert_eq!(a, RawFrame::new(0x155, hex("00 00 2C C9 00 00 2C C9")));
        assert_eq!(b, RawFrame::new(0x156, hex("FF FF D3 37 00 00 43 2D")));
        assert_eq!(c, RawFrame::new(0x157, hex("FF FF D3 37 00 00 6F F6")));
    }

    #[test]
    fn golden_joints_true_pi() {
        let t = JointTargets::from_rad(&GOLDEN_Q, AngleFactor::TruePi).unwrap();
        assert_eq!(t.mdeg, [11459, 11459, -11459, 17189, -11459, 28648]);
        let [a, b, c] = t.encode();
        assert_eq!(a, RawFrame::new(0x155, hex("00 00 2C C3 00 00 2C C3")));
        assert_eq!(b, RawFrame::new(0x156, hex("FF FF D3 3D 00 00 43 25")));
        assert_eq!(c, RawFrame::new(0x157, hex("FF FF D3 3D 00 00 6F E8")));
    }

    #[test]
    fn default_factor_is_true_pi() {
        assert_eq!(AngleFactor::default(), AngleFactor::TruePi);
        assert_eq!(AngleFactor::Deployment314.mdeg_per_rad(), 57_324.840_764);
        assert!((AngleFactor::TruePi.mdeg_per_rad() - 57_295.779_513_082_32).abs() < 1e-9);
    }

    #[test]
    fn angle_factor_parses_from_flags() {
        assert_eq!("true-pi".parse::<AngleFactor>(), Ok(AngleFactor::TruePi));
        assert_eq!(
            "3.14".parse::<AngleFactor>(),
            Ok(AngleFactor::Deployment314)
        );
        assert!("57324".parse::<AngleFactor>().is_err());
    }

    #[test]
    fn rounding_is_half_to_even() {
        // 0.5 and 2.5 and -1.5 thousandths of a degree: ties go to the even integer.
        let f = AngleFactor::TruePi;
        let per = f.mdeg_per_rad();
        assert_eq!(rad_to_mdeg(0.5 / per, f).unwrap(), 0);
        assert_eq!(rad_to_mdeg(1.5 / per, f).unwrap(), 2);
        assert_eq!(rad_to_mdeg(2.5 / per, f).unwrap(), 2);
        assert_eq!(rad_to_mdeg(-1.5 / per, f).unwrap(), -2);
        assert_eq!(rad_to_mdeg(-2.5 / per, f).unwrap(), -2);
        assert_eq!(aperture_to_um(0.5 / 70_000.0).unwrap(), 0);
        assert_eq!(aperture_to_um(1.5 / 70_000.0).unwrap(), 2);
    }

    #[test]
    fn non_finite_and_huge_angles_are_refused() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e6] {
            let err = rad_to_mdeg(bad, AngleFactor::TruePi).unwrap_err();
            assert!(matches!(err, CodecError::OutOfRange { .. }), "{bad}: {err}");
        }
        assert!(aperture_to_um(1.0001).is_err());
        assert!(aperture_to_um(-0.0001).is_err());
        assert!(aperture_to_um(f64::NAN).is_err());
    }

    #[test]
    fn golden_gripper_command() {
        let g = GripperCommand {
            position_um: aperture_to_um(0.5).unwrap(),
            effort_mnm: 600,
            mode: GripperMode::Enable,
            set_zero: false,
        };
        assert_eq!(
            g.encode().unwrap(),
            RawFrame::new(0x159, hex("00 00 88 B8 02 58 01 00"))
        );
        let too_hard = GripperCommand {
            effort_mnm: 5001,
            ..g
        };
        assert!(too_hard.encode().is_err());
    }

    #[test]
    fn golden_mode_enable_stop() {
        assert_eq!(
            MotionCtrl2::can_joint(50).unwrap().encode(),
            RawFrame::new(0x151, hex("01 01 32 00 00 00 00 00"))
        );
        assert!(MotionCtrl2::can_joint(101).is_err());
        assert_eq!(
            MotorEnable {
                motor: MotorSelect::All,
                enable: true
            }
            .encode()
            .unwrap(),
            RawFrame::new(0x471, hex("07 02 00 00 00 00 00 00"))
        );
        assert_eq!(
            MotionCtrl1 {
                action: MotionAction::QuickStop
            }
            .encode(),
            RawFrame::new(0x150, hex("01 00 00 00 00 00 00 00"))
        );
        assert_eq!(
            MotionCtrl1 {
                action: MotionAction::Reset
            }
            .encode(),
            RawFrame::new(0x150, hex("02 00 00 00 00 00 00 00"))
        );
        assert_eq!(
            MasterSlaveConfig::FOLLOWER.encode(),
            RawFrame::new(0x470, hex("FC 00 00 00 00 00 00 00"))
        );
        assert_eq!(
            firmware_query(),
            RawFrame::new(0x4AF, hex("01 00 00 00 00 00 00 00"))
        );
        assert_eq!(
            ParamQuery {
                motor: 3,
                kind: ParamQueryKind::MaxAcceleration
            }
            .encode()
            .unwrap(),
            RawFrame::new(0x472, hex("03 02 00 00 00 00 00 00"))
        );
    }

    #[test]
    fn golden_joint_feedback_decode() {
        let f = RawFrame::new(0x2A5, hex("00 00 4E 20 FF FF B1 E0"));
        let Some(Feedback::Joints(0, pair)) = Feedback::decode(&f).unwrap() else {
            panic!("0x2A5 must decode as joint pair 0");
        };
        assert_eq!(pair.first_mdeg, 20_000);
        assert_eq!(pair.second_mdeg, -20_000);
        assert!((mdeg_to_rad(pair.first_mdeg) - 20f64.to_radians()).abs() < 1e-12);
        assert!((mdeg_to_rad(pair.second_mdeg) + 20f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn golden_gripper_feedback_decode() {
        let f = RawFrame::new(0x2A8, hex("00 00 88 B8 FE 0C 40 00"));
        let g = GripperFeedback::decode(&f).unwrap();
        assert_eq!(g.position_um, 35_000);
        assert_eq!(g.effort_mnm, -500);
        assert!(g.enabled());
        assert_eq!(g.faults(), 0);
        assert_eq!(um_to_aperture(g.position_um), 0.5);
    }

    #[test]
    fn status_and_driver_bits_decode() {
        let s = ArmStatus::decode(&RawFrame::new(0x2A1, hex("01 04 01 00 01 00 02 20"))).unwrap();
        assert_eq!(s.ctrl_mode, 1);
        assert_eq!(s.status, ArmStatusCode::TargetAngleOverLimit);
        assert_eq!(s.move_mode, 1);
        assert_eq!(s.motion_status, 1);
        assert_eq!(s.angle_limit_mask, 0b10); // joint 2
        assert_eq!(s.comms_error_mask, 0b10_0000); // joint 6
        assert_eq!(ArmStatusCode::from_byte(3), ArmStatusCode::OtherFault(3));

        let l = LowSpeedFeedback::decode(&RawFrame::new(0x263, hex("01 E0 00 2A D8 44 04 D2")))
            .unwrap();
        assert_eq!(l.motor, 3);
        assert_eq!(l.voltage_dv, 480);
        assert_eq!(l.driver_temp_c, 42);
        assert_eq!(l.motor_temp_c, -40);
        assert!(l.enabled());
        assert_eq!(l.faults(), 0b100); // overcurrent
        assert_eq!(l.bus_current_ma, 1234);

        let h = HighSpeedFeedback::decode(&RawFrame::new(0x256, hex("FF 9C 01 F4 00 01 00 00")))
            .unwrap();
        assert_eq!(h.motor, 6);
        assert_eq!(h.speed_mrad_s, -100);
        assert_eq!(h.current_ma, 500);
        assert_eq!(h.position_raw, 65_536);
        assert!(LowSpeedFeedback::decode(&RawFrame::new(0x267, [0; 8])).is_err());
        assert!(HighSpeedFeedback::decode(&RawFrame::new(0x250, [0; 8])).is_err());
    }

    #[test]
    fn limits_replies_decode_in_si() {
        // J2: 0 .. 180.0 degrees, 3.0 rad/s.
        let m = MotorLimits::decode(&RawFrame::new(0x473, hex("02 07 08 00 00 0B B8 00"))).unwrap();
        assert_eq!(m.motor, 2);
        assert_eq!(m.max_angle_ddeg, 1800);
        assert_eq!(m.min_angle_ddeg, 0);
        assert!((m.max_rad() - PI).abs() < 1e-12);
        assert_eq!(m.max_speed_rad_s(), 3.0);
        let a =
            MotorMaxAccel::decode(&RawFrame::new(0x47C, hex("05 13 88 00 00 00 00 00"))).unwrap();
        assert_eq!(a.motor, 5);
        assert_eq!(a.max_accel_rad_s2(), 5.0);
    }

    #[test]
    fn firmware_version_is_found_in_reply_bytes() {
        assert_eq!(
            parse_firmware_version(b"S-V1.6-3").as_deref(),
            Some("S-V1.6-3")
        );
        assert_eq!(
            parse_firmware_version(b"\x00\x00S-V1.5-2\x00\x00").as_deref(),
            Some("S-V1.5-2")
        );
        assert_eq!(parse_firmware_version(b"\x01\x02V1.6"), None);
    }

    #[test]
    fn decoders_refuse_wrong_ids_and_undefined_values() {
        let f = RawFrame::new(0x2A1, [0; 8]);
        assert_eq!(
            GripperFeedback::decode(&f).unwrap_err(),
            CodecError::WrongId {
                expected: "0x2A8 gripper feedback",
                got: 0x2A1
            }
        );
        assert!(
            MotionCtrl1::decode(&RawFrame::new(0x150, hex("03 00 00 00 00 00 00 00"))).is_err()
        );
        assert!(
            MotorEnable::decode(&RawFrame::new(0x471, hex("08 02 00 00 00 00 00 00"))).is_err()
        );
        assert!(
            MotorEnable::decode(&RawFrame::new(0x471, hex("07 03 00 00 00 00 00 00"))).is_err()
        );
        assert!(
            GripperCommand::decode(&RawFrame::new(0x159, hex("00 00 00 00 00 00 04 00"))).is_err()
        );
        assert_eq!(
            Feedback::decode(&RawFrame::new(0x2A2, [0; 8])).unwrap(),
            None
        );
        assert_eq!(
            Command::decode(&RawFrame::new(0x2A5, [0; 8])).unwrap(),
            None
        );
    }

    #[test]
    fn display_shows_id_and_bytes() {
        let f = RawFrame::new(0x151, hex("01 01 32 00 00 00 00 00"));
        assert_eq!(f.to_string(), "0x151 [01 01 32 00 00 00 00 00]");
    }

    fn arb_gripper_mode() -> impl Strategy<Value = GripperMode> {
        prop_oneof![
            Just(GripperMode::Disable),
            Just(GripperMode::Enable),
            Just(GripperMode::DisableClearError),
            Just(GripperMode::EnableClearError),
        ]
    }

    fn arb_installation() -> impl Strategy<Value = Installation> {
        prop_oneof![
            Just(Installation::Unchanged),
            Just(Installation::Horizontal),
            Just(Installation::SideLeft),
            Just(Installation::SideRight),
        ]
    }

    fn arb_command() -> impl Strategy<Value = Command> {
        prop_oneof![
            prop_oneof![
                Just(MotionAction::None),
                Just(MotionAction::QuickStop),
                Just(MotionAction::Reset)
            ]
            .prop_map(|action| Command::MotionCtrl1(MotionCtrl1 { action })),
            (
                any::<u8>(),
                any::<u8>(),
                0u8..=100,
                any::<u8>(),
                arb_installation()
            )
                .prop_map(
                    |(ctrl_mode, move_mode, speed_rate_pct, mit_mode, installation)| {
                        Command::MotionCtrl2(MotionCtrl2 {
                            ctrl_mode,
                            move_mode,
                            speed_rate_pct,
                            mit_mode,
                            installation,
                        })
                    }
                ),
            (0usize..3, any::<i32>(), any::<i32>()).prop_map(|(p, a, b)| Command::Joints(
                p,
                JointPair {
                    first_mdeg: a,
                    second_mdeg: b
                }
            )),
            (any::<i32>(), 0u16..=5000, arb_gripper_mode(), any::<bool>()).prop_map(
                |(position_um, effort_mnm, mode, set_zero)| Command::Gripper(GripperCommand {
                    position_um,
                    effort_mnm,
                    mode,
                    set_zero
                })
            ),
            any::<u8>().prop_map(|role| Command::MasterSlave(MasterSlaveConfig { role })),
            (
                prop_oneof![(1u8..=6).prop_map(MotorSelect::One), Just(MotorSelect::All)],
                any::<bool>()
            )
                .prop_map(|(motor, enable)| Command::MotorEnable(MotorEnable { motor, enable })),
            (1u8..=6, any::<bool>()).prop_map(|(motor, acc)| Command::ParamQuery(ParamQuery {
                motor,
                kind: if acc {
                    ParamQueryKind::MaxAcceleration
                } else {
                    ParamQueryKind::AngleLimitsMaxSpeed
                }
            })),
            Just(Command::FirmwareQuery),
        ]
    }

    fn arb_feedback() -> impl Strategy<Value = Feedback> {
        prop_oneof![
            any::<[u8; 8]>().prop_map(|d| Feedback::Status(
                ArmStatus::decode(&RawFrame::new(ID_ARM_STATUS, d)).unwrap()
            )),
            (0usize..3, any::<i32>(), any::<i32>()).prop_map(|(p, a, b)| Feedback::Joints(
                p,
                JointPair {
                    first_mdeg: a,
                    second_mdeg: b
                }
            )),
            (any::<i32>(), any::<i16>(), any::<u8>()).prop_map(
                |(position_um, effort_mnm, status)| {
                    Feedback::Gripper(GripperFeedback {
                        position_um,
                        effort_mnm,
                        status,
                    })
                }
            ),
            (
                1u8..=6,
                any::<u16>(),
                any::<i16>(),
                any::<i8>(),
                any::<u8>(),
                any::<u16>()
            )
                .prop_map(
                    |(motor, voltage_dv, driver_temp_c, motor_temp_c, status, bus_current_ma)| {
                        Feedback::LowSpeed(LowSpeedFeedback {
                            motor,
                            voltage_dv,
                            driver_temp_c,
                            motor_temp_c,
                            status,
                            bus_current_ma,
                        })
                    }
                ),
            (1u8..=6, any::<i16>(), any::<i16>(), any::<i32>()).prop_map(
                |(motor, speed_mrad_s, current_ma, position_raw)| {
                    Feedback::HighSpeed(HighSpeedFeedback {
                        motor,
                        speed_mrad_s,
                        current_ma,
                        position_raw,
                    })
                }
            ),
            (any::<u8>(), any::<i16>(), any::<i16>(), any::<u16>()).prop_map(
                |(motor, max_angle_ddeg, min_angle_ddeg, max_speed_mrad_s)| {
                    Feedback::MotorLimits(MotorLimits {
                        motor,
                        max_angle_ddeg,
                        min_angle_ddeg,
                        max_speed_mrad_s,
                    })
                }
            ),
            (any::<u8>(), any::<u16>()).prop_map(|(motor, max_accel_mrad_s2)| {
                Feedback::MotorMaxAccel(MotorMaxAccel {
                    motor,
                    max_accel_mrad_s2,
                })
            }),
            any::<[u8; 8]>().prop_map(Feedback::Firmware),
        ]
    }

    proptest! {
        #[test]
        fn every_command_round_trips(cmd in arb_command()) {
            let frame = cmd.encode().unwrap();
            prop_assert_eq!(Command::decode(&frame).unwrap(), Some(cmd));
        }

        #[test]
        fn every_feedback_round_trips(fb in arb_feedback()) {
            let frame = fb.encode().unwrap();
            prop_assert_eq!(Feedback::decode(&frame).unwrap(), Some(fb));
        }

        #[test]
        fn any_feedback_bytes_decode_and_reencode_exactly(
            id in prop_oneof![Just(ID_ARM_STATUS), Just(ID_JOINT_FB_12), Just(ID_JOINT_FB_56),
                              0x251u16..=0x256, 0x261u16..=0x266, Just(ID_FIRMWARE)],
            data in any::<[u8; 8]>(),
        ) {
            // Every byte of these frames is meaningful, so decode is lossless on arbitrary input.
            let frame = RawFrame::new(id, data);
            let fb = Feedback::decode(&frame).unwrap().unwrap();
            prop_assert_eq!(fb.encode().unwrap(), frame);
        }

        #[test]
        fn angle_encoding_is_within_half_a_unit(q in -3.2f64..3.2, deployment in any::<bool>()) {
            let factor = if deployment { AngleFactor::Deployment314 } else { AngleFactor::TruePi };
            let mdeg = rad_to_mdeg(q, factor).unwrap();
            prop_assert!((f64::from(mdeg) - q * factor.mdeg_per_rad()).abs() <= 0.5);
            // With true pi, feedback decoding inverts the command to within 0.0005 degree.
            if !deployment {
                prop_assert!((mdeg_to_rad(mdeg) - q).abs() <= 0.5 / MDEG_PER_RAD_TRUE_PI + 1e-15);
            }
        }
    }
}
