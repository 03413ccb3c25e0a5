//! What the control tick hands to the recorder: one fixed-size, `Copy` record per tick, pushed into a
//! wait-free single-producer ring (rtrb) so that recording never allocates, locks or blocks the tick.

/// Largest number of commanded dimensions a record carries (the Piper has 7).
pub const MAX_DOF: usize = 8;
// The per-joint safety masks (`crate::safety::JointMasks`) hold one bit per joint in a `u8`.
const _: () = assert!(MAX_DOF <= u8::BITS as usize);

/// Flags of a tick record.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickFlags {
    /// A new plan took over at this tick.
    pub switched: bool,
    /// The plan took over later than the tick it was computed for.
    pub late_switch: bool,
    /// The active trajectory had run out: the last command was held.
    pub starved: bool,
    /// No plan yet (start-up): the start pose was held.
    pub waiting_first_plan: bool,
    /// Sync mode: held while waiting for the next chunk.
    pub sync_wait: bool,
    /// A safety limit changed the command.
    pub limited: bool,
    /// Which joints each kind of safety limit acted on (all clear when `limited` is false).
    pub safety: crate::safety::JointMasks,
}

/// One tick as recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Tick index (deadline number).
    pub tick: u64,
    /// Client time of the tick, s.
    pub time_s: f64,
    /// Chunk position evaluated (NaN when holding without a plan).
    pub u: f64,
    /// Id of the trajectory in use (0 = none).
    pub trajectory_id: u64,
    /// Flags.
    pub flags: TickFlags,
    /// How late the tick woke after its deadline, s.
    pub wake_late_s: f64,
    /// Interval since the previous tick's wake-up, s (NaN for the first tick).
    pub period_s: f64,
    /// Time the previous tick's work took (read state .. record), s (NaN for the first tick).
    pub prev_compute_s: f64,
    /// Number of valid entries in the arrays.
    pub dim: usize,
    /// The command sent to the robot (after safety).
    pub commanded: [f64; MAX_DOF],
    /// The plan's action before safety (equal to `commanded` while holding).
    pub planned: [f64; MAX_DOF],
    /// The measured state read at the tick.
    pub measured: [f64; MAX_DOF],
}

impl TickRecord {
    /// An all-zero record for `dim` dimensions.
    pub fn empty(dim: usize) -> Self {
        Self {
            tick: 0,
            time_s: 0.0,
            u: f64::NAN,
            trajectory_id: 0,
            flags: TickFlags::default(),
            wake_late_s: 0.0,
            period_s: f64::NAN,
            prev_compute_s: f64::NAN,
            dim: dim.min(MAX_DOF),
            commanded: [0.0; MAX_DOF],
            planned: [0.0; MAX_DOF],
            measured: [0.0; MAX_DOF],
        }
    }
}
