//! A simulated AgileX Piper on the in-memory bus, answering like the arm, in simulated time.
//!
//! [`SimPiper`] owns the device end of a [`MemoryBus`] and is stepped by [`SimPiper::advance_to`]: each
//! 1 ms step it reads the commands that arrived, moves the joints toward their targets (rate-limited by
//! the speed rate), and sends the feedback that is due (status, joints, gripper and high-speed driver
//! frames every 5 ms = 200 Hz; low-speed driver frames every 10 ms). It keeps the arm's state machine:
//! teach (master) arms are silent until set to follower, motors enable after a delay and report bit 6,
//! a target past a firmware limit sets status 4 and leaves the arm stuck until reset, a quick stop sets
//! the e-stop status, a reset switches the motors off 0.7 s later. [`SimFaults`] injects failures.
//! Simplifications: joints move at a constant rate-limited speed (no dynamics), and a quick stop
//! holds the joints instead of the arm's damped descent.
//!
//! [`SimClock`] ties it to the driver: a clock whose `sleep_until` steps the arm to the deadline, so the
//! driver's bring-up waits run in simulated time and tests stay deterministic. [`RealtimeSim`] instead
//! steps the arm on its own thread against a running clock, to run the real driver without hardware.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use super::bus::{CanBus, MEMORY_BUS_DEFAULT_CAPACITY, MemoryBus};
use super::codec::{
    self, ArmStatus, ArmStatusCode, CTRL_MODE_CAN, Command, Feedback, GripperCommand,
    GripperFeedback, HighSpeedFeedback, JointPair, LowSpeedFeedback, MOVE_MODE_JOINT, MotionAction,
    MotorLimits, MotorMaxAccel, NUM_JOINTS, ParamQueryKind, ROLE_FOLLOWER, RawFrame, driver_bits,
    gripper_bits,
};
use abp_robot::clock::Clock;

/// The firmware's joint limits in 0.1 degree (the SDK's defaults), J1..J6, (min, max).
pub const FIRMWARE_LIMITS_DDEG: [(i16, i16); NUM_JOINTS] = [
    (-1500, 1500),
    (0, 1800),
    (-1700, 0),
    (-1000, 1000),
    (-700, 700),
    (-1200, 1200),
];

/// How the simulated arm behaves.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// Simulation step.
    pub step: Duration,
    /// Period of the status, joint, gripper and high-speed frames (5 ms = 200 Hz).
    pub feedback_period: Duration,
    /// Period of the low-speed driver frames.
    pub low_speed_period: Duration,
    /// Time from an enable request to a motor reporting enabled.
    pub enable_delay: Duration,
    /// Time from a reset to the motors switching off (about 0.7 s on the arm).
    pub reset_power_off_delay: Duration,
    /// Joint speed at a 100 % speed rate, rad/s.
    pub max_joint_speed_rad_s: f64,
    /// Gripper speed, 0.001 mm per second.
    pub gripper_speed_um_s: f64,
    /// Firmware joint limits, 0.1 degree.
    pub limits_ddeg: [(i16, i16); NUM_JOINTS],
    /// Maximum acceleration each motor reports on 0x47C, 0.001 rad/s².
    pub max_accel_mrad_s2: u16,
    /// Joint angles at power-on, rad.
    pub initial_q_rad: [f64; NUM_JOINTS],
    /// Gripper opening at power-on, 0.001 mm.
    pub initial_gripper_um: i32,
    /// Starts as a teach (master) arm: silent, ignoring commands until 0x470 0xFC.
    pub starts_as_teach_arm: bool,
    /// Starts in the e-stop state (as after an earlier quick stop).
    pub starts_estopped: bool,
    /// The version string answered on 0x4AF.
    pub firmware: String,
    /// Commands the log keeps (oldest dropped first).
    pub command_log_capacity: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            step: Duration::from_millis(1),
            feedback_period: Duration::from_millis(5),
            low_speed_period: Duration::from_millis(10),
            enable_delay: Duration::from_millis(30),
            reset_power_off_delay: Duration::from_millis(700),
            max_joint_speed_rad_s: 3.0,
            gripper_speed_um_s: 100_000.0,
            limits_ddeg: FIRMWARE_LIMITS_DDEG,
            max_accel_mrad_s2: 5_000,
            initial_q_rad: [0.0; NUM_JOINTS],
            initial_gripper_um: 0,
            starts_as_teach_arm: false,
            starts_estopped: false,
            firmware: "S-V1.6-3".to_owned(),
            command_log_capacity: 65_536,
        }
    }
}

/// Failures a test can switch on at any time.
#[derive(Debug, Clone, Default)]
pub struct SimFaults {
    /// The arm sends nothing at all (power lost, or a wrong bitrate).
    pub silent: bool,
    /// Bit n-1 set: motor n never reports enabled.
    pub refuse_enable_mask: u8,
    /// Forces the 0x2A1 arm status (e.g. collision).
    pub status_override: Option<ArmStatusCode>,
    /// Extra fault bits OR-ed into each motor's low-speed B5 status.
    pub motor_fault_bits: [u8; NUM_JOINTS],
    /// Extra fault bits OR-ed into the gripper's B6 status.
    pub gripper_fault_bits: u8,
    /// Bit n-1 set: joint n's feedback frames (the pair that carries it) stop.
    pub mute_joint_pair_mask: u8,
}

/// The simulated arm.
#[derive(Debug)]
pub struct SimPiper {
    bus: MemoryBus,
    config: SimConfig,
    /// Fault injection hooks.
    pub faults: SimFaults,
    now: Duration,
    next_feedback: Duration,
    next_low_speed: Duration,
    teach_arm: bool,
    ctrl_mode: u8,
    move_mode: u8,
    speed_rate_pct: u8,
    status: ArmStatusCode,
    angle_limit_mask: u8,
    q_mdeg: [f64; NUM_JOINTS],
    speed_mrad_s: [f64; NUM_JOINTS],
    target_mdeg: [f64; NUM_JOINTS],
    enabled: [bool; NUM_JOINTS],
    enable_at: [Option<Duration>; NUM_JOINTS],
    power_off_at: Option<Duration>,
    gripper_um: f64,
    gripper_target_um: f64,
    gripper_effort_mnm: i16,
    gripper_enabled: bool,
    log: VecDeque<(Duration, Command)>,
    undecodable: u64,
}

impl SimPiper {
    /// A powered-on arm on the device end `bus`, at time zero.
    pub fn new(bus: MemoryBus, config: SimConfig) -> Self {
        let q_mdeg = config
            .initial_q_rad
            .map(|q| q * codec::MDEG_PER_RAD_TRUE_PI);
        Self {
            bus,
            faults: SimFaults::default(),
            now: Duration::ZERO,
            next_feedback: config.feedback_period,
            next_low_speed: config.low_speed_period,
            teach_arm: config.starts_as_teach_arm,
            ctrl_mode: 0,
            move_mode: 0,
            speed_rate_pct: 0,
            status: if config.starts_estopped {
                ArmStatusCode::EmergencyStop
            } else {
                ArmStatusCode::Normal
            },
            angle_limit_mask: 0,
            q_mdeg,
            speed_mrad_s: [0.0; NUM_JOINTS],
            target_mdeg: q_mdeg,
            enabled: [false; NUM_JOINTS],
            enable_at: [None; NUM_JOINTS],
            power_off_at: None,
            gripper_um: f64::from(config.initial_gripper_um),
            gripper_target_um: f64::from(config.initial_gripper_um),
            gripper_effort_mnm: 0,
            gripper_enabled: false,
            log: VecDeque::new(),
            undecodable: 0,
            config,
        }
    }

    /// Simulated time.
    pub fn now(&self) -> Duration {
        self.now
    }

    /// Moves simulated time to `t` without stepping (as if the arm had been powered on at `t`), so a
    /// simulation can join a clock that is already running; earlier times are ignored.
    pub fn skip_to(&mut self, t: Duration) {
        if t > self.now {
            self.next_feedback += t - self.now;
            self.next_low_speed += t - self.now;
            self.now = t;
        }
    }

    /// Steps the arm to `t`: commands are read and feedback sent at every step on the way.
    pub fn advance_to(&mut self, t: Duration) {
        while self.now < t {
            let dt = self.config.step.min(t - self.now);
            self.now += dt;
            self.read_commands();
            self.update(dt);
            self.send_due_feedback();
        }
    }

    /// Joint angles, rad.
    pub fn joints_rad(&self) -> [f64; NUM_JOINTS] {
        self.q_mdeg.map(|q| q / codec::MDEG_PER_RAD_TRUE_PI)
    }

    /// Current joint targets, rad.
    pub fn targets_rad(&self) -> [f64; NUM_JOINTS] {
        self.target_mdeg.map(|q| q / codec::MDEG_PER_RAD_TRUE_PI)
    }

    /// Which motors are enabled.
    pub fn motors_enabled(&self) -> [bool; NUM_JOINTS] {
        self.enabled
    }

    /// Whether the gripper is enabled.
    pub fn gripper_enabled(&self) -> bool {
        self.gripper_enabled
    }

    /// Gripper opening, 0.001 mm.
    pub fn gripper_um(&self) -> f64 {
        self.gripper_um
    }

    /// The arm status as it would report it.
    pub fn status(&self) -> ArmStatusCode {
        self.faults.status_override.unwrap_or(self.status)
    }

    /// Control mode (1 = CAN) and move mode (1 = joint).
    pub fn modes(&self) -> (u8, u8) {
        (self.ctrl_mode, self.move_mode)
    }

    /// Whether the arm is still a silent teach arm.
    pub fn is_teach_arm(&self) -> bool {
        self.teach_arm
    }

    /// Every command received, with the time it was read.
    pub fn commands(&self) -> impl Iterator<Item = &(Duration, Command)> {
        self.log.iter()
    }

    /// Commands received at or after `since`.
    pub fn commands_since(&self, since: Duration) -> Vec<Command> {
        self.log
            .iter()
            .filter(|(t, _)| *t >= since)
            .map(|(_, c)| *c)
            .collect()
    }

    /// Frames that arrived but were not a valid command.
    pub fn undecodable(&self) -> u64 {
        self.undecodable
    }

    fn read_commands(&mut self) {
        loop {
            let frame = match self.bus.recv(Duration::ZERO) {
                Ok(Some(frame)) => frame,
                // Bus-off or empty: nothing to read this step.
                Ok(None) | Err(_) => return,
            };
            match Command::decode(&frame) {
                Ok(Some(cmd)) => {
                    if self.log.len() >= self.config.command_log_capacity {
                        self.log.pop_front();
                    }
                    self.log.push_back((self.now, cmd));
                    self.apply(cmd);
                }
                Ok(None) | Err(_) => self.undecodable += 1,
            }
        }
    }

    fn all_enabled(&self) -> bool {
        self.enabled.iter().all(|&e| e)
    }

    fn accepts_motion(&self) -> bool {
        self.status() == ArmStatusCode::Normal
            && self.ctrl_mode == CTRL_MODE_CAN
            && self.move_mode == MOVE_MODE_JOINT
            && self.all_enabled()
    }

    fn apply(&mut self, cmd: Command) {
        if self.teach_arm {
            if let Command::MasterSlave(m) = cmd
                && m.role == ROLE_FOLLOWER
            {
                self.teach_arm = false;
            }
            return;
        }
        match cmd {
            Command::MotionCtrl1(m) => match m.action {
                MotionAction::None => {}
                MotionAction::QuickStop => {
                    self.status = ArmStatusCode::EmergencyStop;
                    self.target_mdeg = self.q_mdeg;
                }
                MotionAction::Reset => {
                    self.status = ArmStatusCode::Normal;
                    self.angle_limit_mask = 0;
                    self.ctrl_mode = 0;
                    self.target_mdeg = self.q_mdeg;
                    self.power_off_at = Some(self.now + self.config.reset_power_off_delay);
                }
            },
            Command::MotionCtrl2(m) => {
                self.ctrl_mode = m.ctrl_mode;
                self.move_mode = m.move_mode;
                self.speed_rate_pct = m.speed_rate_pct;
            }
            Command::Joints(pair, j) => {
                if !self.accepts_motion() {
                    return;
                }
                for (k, mdeg) in [(2 * pair, j.first_mdeg), (2 * pair + 1, j.second_mdeg)] {
                    let (lo, hi) = self.config.limits_ddeg[k];
                    let mdeg = f64::from(mdeg);
                    if mdeg < f64::from(lo) * 100.0 || mdeg > f64::from(hi) * 100.0 {
                        self.status = ArmStatusCode::TargetAngleOverLimit;
                        self.angle_limit_mask |= 1 << k;
                        self.target_mdeg = self.q_mdeg;
                        return;
                    }
                    self.target_mdeg[k] = mdeg;
                }
            }
            Command::Gripper(g) => self.apply_gripper(g),
            Command::MasterSlave(_) => {}
            Command::MotorEnable(m) => {
                for n in 1..=NUM_JOINTS as u8 {
                    if !m.motor.includes(n) {
                        continue;
                    }
                    let k = usize::from(n - 1);
                    if m.enable {
                        let refused = self.faults.refuse_enable_mask & (1 << k) != 0;
                        if !self.enabled[k] && self.enable_at[k].is_none() && !refused {
                            self.enable_at[k] = Some(self.now + self.config.enable_delay);
                        }
                    } else {
                        self.enabled[k] = false;
                        self.enable_at[k] = None;
                    }
                }
                if m.enable {
                    self.power_off_at = None;
                }
            }
            Command::ParamQuery(q) => {
                let k = usize::from(q.motor - 1);
                let reply = match q.kind {
                    ParamQueryKind::AngleLimitsMaxSpeed => MotorLimits {
                        motor: q.motor,
                        max_angle_ddeg: self.config.limits_ddeg[k].1,
                        min_angle_ddeg: self.config.limits_ddeg[k].0,
                        max_speed_mrad_s: (self.config.max_joint_speed_rad_s * 1000.0) as u16,
                    }
                    .encode(),
                    ParamQueryKind::MaxAcceleration => MotorMaxAccel {
                        motor: q.motor,
                        max_accel_mrad_s2: self.config.max_accel_mrad_s2,
                    }
                    .encode(),
                };
                self.emit(reply);
            }
            Command::FirmwareQuery => {
                let mut data = [0u8; 8];
                for (d, b) in data.iter_mut().zip(self.config.firmware.bytes()) {
                    *d = b;
                }
                self.emit(RawFrame::new(codec::ID_FIRMWARE, data));
            }
        }
    }

    fn apply_gripper(&mut self, g: GripperCommand) {
        use codec::GripperMode::{Disable, DisableClearError, Enable, EnableClearError};
        if matches!(g.mode, DisableClearError | EnableClearError) {
            self.faults.gripper_fault_bits = 0;
        }
        match g.mode {
            Disable | DisableClearError => self.gripper_enabled = false,
            Enable | EnableClearError => {
                self.gripper_enabled = true;
                let max = f64::from(codec::GRIPPER_MAX_UM);
                self.gripper_target_um = f64::from(g.position_um).clamp(0.0, max);
                self.gripper_effort_mnm = i16::try_from(g.effort_mnm).unwrap_or(i16::MAX);
            }
        }
    }

    fn update(&mut self, dt: Duration) {
        let now = self.now;
        for k in 0..NUM_JOINTS {
            if let Some(at) = self.enable_at[k]
                && now >= at
            {
                self.enabled[k] = true;
                self.enable_at[k] = None;
            }
        }
        if let Some(at) = self.power_off_at
            && now >= at
        {
            self.enabled = [false; NUM_JOINTS];
            self.enable_at = [None; NUM_JOINTS];
            self.gripper_enabled = false;
            self.power_off_at = None;
        }
        let dt_s = dt.as_secs_f64();
        let moving = self.status() == ArmStatusCode::Normal && self.all_enabled();
        let max_step_mdeg = self.config.max_joint_speed_rad_s * f64::from(self.speed_rate_pct)
            / 100.0
            * codec::MDEG_PER_RAD_TRUE_PI
            * dt_s;
        for k in 0..NUM_JOINTS {
            let before = self.q_mdeg[k];
            if moving {
                let err = self.target_mdeg[k] - self.q_mdeg[k];
                self.q_mdeg[k] += err.clamp(-max_step_mdeg, max_step_mdeg);
            }
            self.speed_mrad_s[k] =
                (self.q_mdeg[k] - before) / codec::MDEG_PER_RAD_TRUE_PI * 1000.0 / dt_s.max(1e-9);
        }
        if self.gripper_enabled {
            let step = self.config.gripper_speed_um_s * dt_s;
            let err = self.gripper_target_um - self.gripper_um;
            self.gripper_um += err.clamp(-step, step);
        }
    }

    fn emit(&mut self, frame: RawFrame) {
        if self.faults.silent || self.teach_arm {
            return;
        }
        // A bus-off or cut wire loses the frame, as on the real bus.
        let _ = self.bus.send(&frame);
    }

    fn emit_feedback(&mut self, fb: Feedback) {
        if let Ok(frame) = fb.encode() {
            self.emit(frame);
        }
    }

    fn send_due_feedback(&mut self) {
        if self.now >= self.next_feedback {
            self.next_feedback += self.config.feedback_period;
            self.send_high_rate();
        }
        if self.now >= self.next_low_speed {
            self.next_low_speed += self.config.low_speed_period;
            self.send_low_speed();
        }
    }

    fn send_high_rate(&mut self) {
        let reached = self
            .q_mdeg
            .iter()
            .zip(&self.target_mdeg)
            .all(|(q, t)| (q - t).abs() < 1.0);
        let status = ArmStatus {
            ctrl_mode: self.ctrl_mode,
            status: self.status(),
            move_mode: self.move_mode,
            teach_status: 0,
            motion_status: u8::from(!reached),
            trajectory_num: 0,
            angle_limit_mask: self.angle_limit_mask,
            comms_error_mask: 0,
        };
        self.emit_feedback(Feedback::Status(status));
        let q = self.q_mdeg.map(|x| x.round_ties_even() as i32);
        for pair in 0..3 {
            let muted = self.faults.mute_joint_pair_mask & (0b11 << (2 * pair)) != 0;
            if !muted {
                self.emit_feedback(Feedback::Joints(
                    pair,
                    JointPair {
                        first_mdeg: q[2 * pair],
                        second_mdeg: q[2 * pair + 1],
                    },
                ));
            }
        }
        let gripper = GripperFeedback {
            position_um: self.gripper_um.round_ties_even() as i32,
            effort_mnm: if self.gripper_enabled {
                self.gripper_effort_mnm
            } else {
                0
            },
            status: (if self.gripper_enabled {
                gripper_bits::ENABLED
            } else {
                0
            }) | gripper_bits::HOMED
                | self.faults.gripper_fault_bits,
        };
        self.emit_feedback(Feedback::Gripper(gripper));
        for (k, &position_raw) in q.iter().enumerate() {
            let hs = HighSpeedFeedback {
                motor: k as u8 + 1,
                speed_mrad_s: self.speed_mrad_s[k].round_ties_even() as i16,
                current_ma: if self.enabled[k] { 300 } else { 0 },
                position_raw,
            };
            self.emit_feedback(Feedback::HighSpeed(hs));
        }
    }

    fn send_low_speed(&mut self) {
        const SUPPLY_DV: u16 = 246;
        const DRIVER_TEMP_C: i16 = 38;
        const MOTOR_TEMP_C: i8 = 35;
        for k in 0..NUM_JOINTS {
            let enabled_bit = if self.enabled[k] {
                driver_bits::ENABLED
            } else {
                0
            };
            let ls = LowSpeedFeedback {
                motor: k as u8 + 1,
                voltage_dv: SUPPLY_DV,
                driver_temp_c: DRIVER_TEMP_C,
                motor_temp_c: MOTOR_TEMP_C,
                status: enabled_bit | (self.faults.motor_fault_bits[k] & driver_bits::FAULTS),
                bus_current_ma: if self.enabled[k] { 250 } else { 20 },
            };
            self.emit_feedback(Feedback::LowSpeed(ls));
        }
    }
}

/// A simulated arm stepped by its own thread against a running clock (real time), for running the real
/// driver without hardware (e.g. `abp-client run --robot piper-sim`). Dropping it stops the thread.
#[derive(Debug)]
pub struct RealtimeSim {
    sim: Arc<Mutex<SimPiper>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl RealtimeSim {
    /// Powers on an arm with `config` at `clock.now()` and steps it every `config.step` of that clock;
    /// returns the host end of its bus.
    pub fn spawn(config: SimConfig, clock: Arc<dyn Clock>) -> std::io::Result<(MemoryBus, Self)> {
        let (host, device) = MemoryBus::pair("sim-can0", MEMORY_BUS_DEFAULT_CAPACITY);
        let step = config.step;
        let mut arm = SimPiper::new(device, config);
        arm.skip_to(clock.now());
        let sim = Arc::new(Mutex::new(arm));
        let stop = Arc::new(AtomicBool::new(false));
        let (sim_t, stop_t) = (Arc::clone(&sim), Arc::clone(&stop));
        let thread = std::thread::Builder::new()
            .name("piper-sim".to_owned())
            .spawn(move || {
                while !stop_t.load(Ordering::Acquire) {
                    let now = clock.now();
                    lock_sim(&sim_t).advance_to(now);
                    clock.sleep_until(now + step);
                }
            })?;
        Ok((
            host,
            Self {
                sim,
                stop,
                thread: Some(thread),
            },
        ))
    }

    /// The arm, to inspect it or inject faults.
    pub fn sim(&self) -> MutexGuard<'_, SimPiper> {
        lock_sim(&self.sim)
    }
}

impl Drop for RealtimeSim {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::error!("simulated Piper thread panicked");
        }
    }
}

fn lock_sim(sim: &Mutex<SimPiper>) -> MutexGuard<'_, SimPiper> {
    sim.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A clock that drives a [`SimPiper`]: `sleep_until(t)` steps the arm to `t`, then moves time there.
/// Share it (`Arc`) between the driver and the test; a test moves time with [`SimClock::advance`].
#[derive(Debug)]
pub struct SimClock {
    sim: Arc<Mutex<SimPiper>>,
    now: Mutex<Duration>,
}

impl SimClock {
    /// A clock at the arm's current time.
    pub fn new(sim: Arc<Mutex<SimPiper>>) -> Self {
        let now = lock_sim(&sim).now();
        Self {
            sim,
            now: Mutex::new(now),
        }
    }

    /// Steps arm and clock forward by `dt`.
    pub fn advance(&self, dt: Duration) {
        let target = self.now() + dt;
        self.sleep_until(target);
    }

    /// The arm, to inspect it or inject faults.
    pub fn sim(&self) -> MutexGuard<'_, SimPiper> {
        lock_sim(&self.sim)
    }
}

impl Clock for SimClock {
    fn now(&self) -> Duration {
        *self.now.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn sleep_until(&self, deadline: Duration) {
        let mut now = self.now.lock().unwrap_or_else(PoisonError::into_inner);
        if deadline > *now {
            lock_sim(&self.sim).advance_to(deadline);
            *now = deadline;
        }
    }
}

/// A simulated arm ready for a driver: the host end of the bus and the clock that steps the arm.
#[derive(Debug)]
pub struct SimSetup {
    /// The host end of the in-memory bus (give it to the driver).
    pub bus: MemoryBus,
    /// The clock that steps the arm (give it to the driver and keep a clone).
    pub clock: Arc<SimClock>,
}

impl SimSetup {
    /// An arm with `config` on a fresh in-memory bus named "sim-can0".
    pub fn new(config: SimConfig) -> Self {
        let (host, device) = MemoryBus::pair("sim-can0", MEMORY_BUS_DEFAULT_CAPACITY);
        let sim = Arc::new(Mutex::new(SimPiper::new(device, config)));
        Self {
            bus: host,
            clock: Arc::new(SimClock::new(sim)),
        }
    }
}

#[cfg(test)]
mod tests {
    // Tests may unwrap: a failure is the assertion.

    use super::*;
    use crate::codec::{MotionCtrl2, MotorEnable, MotorSelect};

    fn drain(bus: &mut MemoryBus) -> Vec<Feedback> {
        let mut out = Vec::new();
        while let Some(f) = bus.recv(Duration::ZERO).unwrap() {
            out.push(Feedback::decode(&f).unwrap().unwrap());
        }
        out
    }

    #[test]
    fn feedback_arrives_at_its_rates() {
        let mut s = SimSetup::new(SimConfig::default());
        s.clock.advance(Duration::from_millis(100));
        let fb = drain(&mut s.bus);
        let count = |f: &dyn Fn(&Feedback) -> bool| fb.iter().filter(|x| f(x)).count();
        // High-rate frames at 5, 10, ..., 100 ms (20), low-speed at 10, 20, ..., 100 ms (10).
        assert_eq!(count(&|x| matches!(x, Feedback::Status(_))), 20);
        assert_eq!(count(&|x| matches!(x, Feedback::Joints(0, _))), 20);
        assert_eq!(count(&|x| matches!(x, Feedback::Gripper(_))), 20);
        assert_eq!(count(&|x| matches!(x, Feedback::HighSpeed(_))), 120);
        assert_eq!(count(&|x| matches!(x, Feedback::LowSpeed(_))), 60);
    }

    #[test]
    fn a_teach_arm_is_silent_until_made_follower() {
        let mut s = SimSetup::new(SimConfig {
            starts_as_teach_arm: true,
            ..SimConfig::default()
        });
        s.clock.advance(Duration::from_millis(50));
        assert!(drain(&mut s.bus).is_empty());
        s.bus
            .send(&codec::MasterSlaveConfig::FOLLOWER.encode())
            .unwrap();
        s.clock.advance(Duration::from_millis(50));
        assert!(!s.clock.sim().is_teach_arm());
        assert!(!drain(&mut s.bus).is_empty());
    }

    #[test]
    fn motors_enable_after_the_delay_and_move_at_the_speed_rate() {
        let mut s = SimSetup::new(SimConfig::default());
        let enable = MotorEnable {
            motor: MotorSelect::All,
            enable: true,
        };
        s.bus.send(&enable.encode().unwrap()).unwrap();
        s.clock.advance(Duration::from_millis(20));
        assert_eq!(s.clock.sim().motors_enabled(), [false; 6]);
        s.clock.advance(Duration::from_millis(20));
        assert_eq!(s.clock.sim().motors_enabled(), [true; 6]);
        s.bus
            .send(&MotionCtrl2::can_joint(10).unwrap().encode())
            .unwrap();
        let target = codec::JointTargets::from_rad(
            &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            codec::AngleFactor::TruePi,
        )
        .unwrap();
        for f in target.encode() {
            s.bus.send(&f).unwrap();
        }
        // Commands are read (and the move starts) at the next 1 ms step; 10 % of 3 rad/s for 1 s is 0.3 rad.
        s.clock.advance(Duration::from_millis(1000));
        let q = s.clock.sim().joints_rad();
        assert!((q[0] - 0.3).abs() < 1e-9, "{q:?}");
    }

    #[test]
    fn a_target_over_a_firmware_limit_sticks_the_arm() {
        let mut s = SimSetup::new(SimConfig::default());
        s.bus
            .send(
                &MotorEnable {
                    motor: MotorSelect::All,
                    enable: true,
                }
                .encode()
                .unwrap(),
            )
            .unwrap();
        s.bus
            .send(&MotionCtrl2::can_joint(50).unwrap().encode())
            .unwrap();
        s.clock.advance(Duration::from_millis(40));
        // J2 at -10 degrees is below its 0 limit.
        let bad = JointPair {
            first_mdeg: 0,
            second_mdeg: -10_000,
        };
        s.bus.send(&bad.encode(codec::ID_JOINT_CTRL_12)).unwrap();
        s.clock.advance(Duration::from_millis(10));
        let status = drain(&mut s.bus)
            .into_iter()
            .filter_map(|f| match f {
                Feedback::Status(st) => Some(st),
                _ => None,
            })
            .next_back()
            .unwrap();
        assert_eq!(status.status, ArmStatusCode::TargetAngleOverLimit);
        assert_eq!(status.angle_limit_mask, 0b10);
    }
}
