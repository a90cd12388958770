//! The robot side of hilare, without hardware: link endpoint, plan store,
//! the controller of Mathew & Hiremath (2018), step generator and odometry.
//!
//! Everything here is a state machine fed time and bytes; nothing reads a
//! clock. Real firmware calls [`Robot::tick`] from a 1 ms timer and
//! [`Robot::poll`] with the time from its main loop; the emulator (feature
//! `sim`) does the same in virtual time.
#![cfg_attr(not(feature = "std"), no_std)]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod control;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod geometry;
pub mod hal;
pub mod metrics;
pub mod odometry;
pub mod plan;
pub mod robot;
pub mod robot_core;
pub mod stepgen;
pub mod tracker;

#[cfg(feature = "sim")]
pub mod sim;

pub use geometry::Geometry;
pub use hal::{ByteLink, Steppers};
pub use hilare_protocol as protocol;
pub use robot::Robot;
pub use robot_core::{Drive, RobotCore};

/// Period of the step timer, `Δt` of Eq 25, in milliseconds.
pub const TICK_MS: u32 = 1;

/// Period of the step timer in seconds.
pub const TICK_S: f32 = 0.001;
