//! The robot side of hilare, without hardware: link endpoint, plan store,
//! the controller of Mathew & Hiremath (2018), step generator and odometry.
//!
//! Everything here is a state machine fed time and bytes; nothing reads a
//! clock. Real firmware calls [`Robot::tick`] from a 1 ms timer and
//! [`Robot::poll`] with the time from its main loop; the emulator (feature
//! `sim`) does the same in virtual time.
//!
//! What it offers:
//! - [`Robot`]: the whole robot behind hilare's link, over the two traits
//!   of [`hal`] a board implements ([`Steppers`], [`ByteLink`]);
//! - [`RobotCore`]: its plan, tracker, odometry and command handling alone,
//!   for a driver that speaks another protocol to the robot (the daemon's
//!   stock-firmware driver), with the [`Odometry`], [`Tracker`] and
//!   [`Decision`] it exposes;
//! - [`Geometry`], the drive's dimensions, and [`control`] and [`metrics`],
//!   the paper's control laws and tracking figures;
//! - feature `sim` (std): module `sim`, the emulated e-puck (hilare firmware or
//!   stock), emulated radios and a host-robot harness;
//! - [`protocol`]: the wire protocol crate this one is built on.
//!
//! Feature `fuzzing` compiles the fuzz target's entry point (`fuzz/`), which
//! is not part of the API.
#![cfg_attr(not(feature = "std"), no_std)]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod control;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub(crate) mod geometry;
pub mod hal;
pub mod metrics;
pub(crate) mod odometry;
pub(crate) mod plan;
pub(crate) mod robot;
pub(crate) mod robot_core;
pub(crate) mod stepgen;
pub(crate) mod tracker;

#[cfg(feature = "sim")]
pub mod sim;

pub use geometry::Geometry;
pub use hal::{ByteLink, Steppers};
pub use hilare_protocol as protocol;
pub use odometry::Odometry;
pub use robot::Robot;
pub use robot_core::{Drive, RobotCore};
pub use stepgen::WheelSteps;
pub use tracker::{Decision, Tracker};

/// Period of the step timer, `Δt` of Eq 25, in milliseconds.
#[cfg(feature = "sim")]
pub(crate) const TICK_MS: u32 = 1;

/// Period of the step timer in seconds.
pub(crate) const TICK_S: f32 = 0.001;
