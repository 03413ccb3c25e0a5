//! `abp-client piper check`: a first connection to the arm. Brings it up, reads the firmware version,
//! the firmware's joint limits and the state, then stands down with a quick stop. It commands no motion:
//! the arm holds where it is throughout.

use std::fmt;
use std::time::Duration;

use super::PiperConfig;
use super::codec::{ArmStatus, LowSpeedFeedback, NUM_JOINTS};
use super::driver::{FeedbackAges, FirmwareJointLimits, PiperRobot};
use super::kinematics::{FlangePose, flange_pose};
use abp_robot::{Robot, RobotError};

/// What `piper check` found.
#[derive(Debug, Clone, PartialEq)]
pub struct PiperCheckReport {
    /// The CAN interface.
    pub interface: String,
    /// How long the bring-up took.
    pub bring_up: Duration,
    /// The firmware version string, if the arm answered 0x4AF.
    pub firmware: Option<String>,
    /// The firmware's limits per joint (`None` where the query went unanswered).
    pub limits: [Option<FirmwareJointLimits>; NUM_JOINTS],
    /// The driver's soft limits (rad), for comparison.
    pub soft_limits_rad: [(f64, f64); NUM_JOINTS],
    /// Measured joint angles, rad.
    pub joints_rad: [f64; NUM_JOINTS],
    /// The flange pose at the measured angles (forward kinematics).
    pub flange: Option<FlangePose>,
    /// Measured gripper opening, mm (`None` without a gripper).
    pub gripper_mm: Option<f64>,
    /// The last 0x2A1 status.
    pub status: Option<ArmStatus>,
    /// The last low-speed frame of each motor (voltage, temperatures, status).
    pub motors: [Option<LowSpeedFeedback>; NUM_JOINTS],
    /// Feedback frames per second while the check ran.
    pub feedback_rate_hz: f64,
    /// Feedback ages just before standing down.
    pub ages: FeedbackAges,
    /// Soft limits that lie outside the firmware's (the firmware would refuse such targets).
    pub warnings: Vec<String>,
}

fn age_ms(age: Option<Duration>) -> String {
    age.map_or_else(
        || "never".to_owned(),
        |a| format!("{:.1} ms", a.as_secs_f64() * 1e3),
    )
}

impl fmt::Display for PiperCheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "Piper on {}: up in {} ms",
            self.interface,
            self.bring_up.as_millis()
        )?;
        writeln!(
            f,
            "firmware: {}",
            self.firmware.as_deref().unwrap_or("(no reply to 0x4AF)")
        )?;
        if let Some(s) = &self.status {
            writeln!(
                f,
                "status: {} (control mode {}, move mode {})",
                s.status, s.ctrl_mode, s.move_mode
            )?;
        }
        writeln!(
            f,
            "joint  position(rad)  firmware limits(rad)   soft limits(rad)     max speed  max accel     V     driver/motor °C"
        )?;
        for k in 0..NUM_JOINTS {
            let (fw, speed, accel) = match self.limits[k] {
                Some(l) => (
                    format!("[{:+.4}, {:+.4}]", l.min_rad, l.max_rad),
                    format!("{:.2} rad/s", l.max_speed_rad_s),
                    l.max_accel_rad_s2
                        .map_or_else(|| "-".to_owned(), |a| format!("{a:.2} rad/s²")),
                ),
                None => ("(no reply)".to_owned(), "-".to_owned(), "-".to_owned()),
            };
            let (lo, hi) = self.soft_limits_rad[k];
            let (volts, temps) = match self.motors[k] {
                Some(m) => (
                    format!("{:.1}", f64::from(m.voltage_dv) / 10.0),
                    format!("{}/{}", m.driver_temp_c, m.motor_temp_c),
                ),
                None => ("-".to_owned(), "-".to_owned()),
            };
            writeln!(
                f,
                "j{}     {:+.4}        {:<22} [{lo:+.4}, {hi:+.4}]  {speed:<10} {accel:<13} {volts:<5} {temps}",
                k + 1,
                self.joints_rad[k],
                fw
            )?;
        }
        if let Some(pose) = &self.flange {
            let p = pose.position_mm;
            let (r, pt, y) = pose.rpy_rad();
            writeln!(
                f,
                "flange: ({:.1}, {:.1}, {:.1}) mm, rpy ({:.1}, {:.1}, {:.1})°",
                p.x,
                p.y,
                p.z,
                r.to_degrees(),
                pt.to_degrees(),
                y.to_degrees()
            )?;
        }
        if let Some(mm) = self.gripper_mm {
            writeln!(f, "gripper: {mm:.3} mm")?;
        }
        writeln!(
            f,
            "feedback: {:.0} frames/s; ages: status {}, joints {}, gripper {}, drivers {}",
            self.feedback_rate_hz,
            age_ms(self.ages.status),
            age_ms(self.ages.joints),
            age_ms(self.ages.gripper),
            age_ms(self.ages.low_speed)
        )?;
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        write!(f, "stood down: quick stop sent (0x150 0x01)")
    }
}

/// Opens the interface in `config` and runs [`check_robot`] (with the watchdog off: the check streams
/// no commands and the arm holds on its own).
pub fn check(config: &PiperConfig) -> Result<PiperCheckReport, RobotError> {
    let mut config = config.clone();
    config.watchdog.enabled = false;
    let mut robot = PiperRobot::open(&config)?;
    check_robot(&mut robot)
}

/// How long the check listens to measure the feedback rate.
pub const RATE_WINDOW: Duration = Duration::from_millis(250);

/// The check on an opened driver: bring-up, firmware version, limits, state, then a quick stop (sent
/// even when a query failed).
pub fn check_robot(robot: &mut PiperRobot) -> Result<PiperCheckReport, RobotError> {
    let t0 = robot.clock_now();
    // A failed bring-up stands the arm down itself.
    robot.start(t0)?;
    // The check streams no commands; the arm holds where bring-up left it.
    robot.watchdog().disarm();
    let bring_up = robot.clock_now() - t0;
    let gathered = gather(robot, bring_up);
    let stood = robot.quick_stop();
    let report = gathered?;
    stood?;
    Ok(report)
}

fn gather(robot: &mut PiperRobot, bring_up: Duration) -> Result<PiperCheckReport, RobotError> {
    let firmware = match robot.query_firmware() {
        Ok(v) => Some(v),
        Err(e) => {
            tracing::warn!(error = %e, "firmware version query unanswered");
            None
        }
    };
    let limits = robot.query_limits()?;
    let frames = robot.listen(RATE_WINDOW)?;
    let feedback_rate_hz = frames as f64 / RATE_WINDOW.as_secs_f64();
    robot.poll()?;
    let cfg = robot.config().clone();
    let soft_limits_rad: [(f64, f64); NUM_JOINTS] =
        std::array::from_fn(|k| (cfg.joint_min_rad[k], cfg.joint_max_rad[k]));
    let mut warnings = Vec::new();
    // The firmware stores limits in 0.1 degree; allow that rounding.
    let slack_rad = 0.05f64.to_radians();
    for k in 0..NUM_JOINTS {
        if let Some(l) = limits[k] {
            let (lo, hi) = soft_limits_rad[k];
            if lo < l.min_rad - slack_rad || hi > l.max_rad + slack_rad {
                warnings.push(format!(
                    "j{} soft limits [{lo:.4}, {hi:.4}] rad exceed the firmware's [{:.4}, {:.4}] rad",
                    k + 1,
                    l.min_rad,
                    l.max_rad
                ));
            }
        } else {
            warnings.push(format!("j{}: no limit reply (0x473)", k + 1));
        }
    }
    let est = robot.estimate();
    let measured = est.joints_rad();
    let joints_rad = measured.unwrap_or([f64::NAN; NUM_JOINTS]);
    let flange = measured.as_ref().map(flange_pose);
    let gripper_mm = if cfg.gripper {
        est.gripper
            .as_ref()
            .map(|g| f64::from(g.value.position_um) / 1000.0)
    } else {
        None
    };
    Ok(PiperCheckReport {
        interface: robot.interface().to_owned(),
        bring_up,
        firmware,
        limits,
        soft_limits_rad,
        joints_rad,
        flange,
        gripper_mm,
        status: est.status.map(|s| s.value),
        motors: est.low_speed.map(|m| m.map(|m| m.value)),
        feedback_rate_hz,
        ages: robot.feedback_ages(),
        warnings,
    })
}
