//! Board glue of hilare's e-puck2 firmware, apart from the registers.
//!
//! Everything the firmware does that is not a register write lives here and
//! is tested on the host: which GPIO pin drives which coil, the stepper phase
//! sequence, the byte queues between the UART interrupt and the robot core,
//! and the 1 ms tick that joins them to [`hilare_firmware_link::Robot`]. The
//! binary (`src/firmware.rs`, built as `hilare-epuck2` with feature `board`,
//! or as `hilare-epuck2-qemu` with `qemu`) only hands these the peripherals.
#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod board;
pub mod coils;
pub mod pins;
pub mod qemu;
pub mod scenario;
pub mod serial;

pub use board::{Board, StatusLeds, PLAN_CAPACITY};
