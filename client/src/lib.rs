//! ABPolicy robot-side runtime.
//!
//! - [`robot`]: the robot driver trait and its implementations (simulated arm, AgileX Piper).

pub mod robot;
