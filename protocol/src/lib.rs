//! Every byte that crosses the link between the hilare daemon and a robot.
//!
//! The crate is `no_std` and never allocates, so the robot firmware, the
//! emulator and the daemon all share this one definition of the wire.
//!
//! A frame on the wire is `COBS(version ‖ postcard(packet) ‖ crc32_le) ‖ 0x00`
//! and is at most [`MAX_FRAME_LEN`] bytes long, delimiter included.
//!
//! What it offers:
//! - the messages, at the root: [`HostPacket`] carrying a [`HostMsg`] from
//!   host to robot, [`RobotPacket`] carrying a [`RobotMsg`] (among them
//!   [`Telemetry`] and [`Event`]s) back, and the types inside them
//!   ([`Waypoint`], [`Pose`], [`ControllerParams`], [`LinkLoss`], ...) with
//!   the limits both ends check ([`coordinate_ok`], [`geometry_length_ok`],
//!   [`ControllerParams::validate`]);
//! - framing: [`encode_frame`] and the byte-at-a-time [`FrameDecoder`], and
//!   the plan checksum ([`plan_crc32`], [`PlanCrc`]);
//! - [`link`]: the sans-IO state machines of both ends, fed bytes and a
//!   [`Millis`] clock ([`link::host::HostLink`], [`link::robot::RobotLink`],
//!   and [`link::upload::Uploader`] for an atomic plan upload);
//! - [`asercom`]: the stock e-puck firmware's serial protocol, for robots
//!   that run it instead of hilare's firmware.
//!
//! Feature `openapi` derives OpenAPI schemas for the types the daemon's
//! HTTP API shows as they are; `fuzzing` compiles the fuzz targets' entry
//! points (`fuzz/`), which are not part of the API.
#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

#[cfg(any(test, feature = "openapi"))]
extern crate std;

pub mod asercom;
pub(crate) mod crc;
pub(crate) mod frame;
#[cfg(any(test, feature = "fuzzing"))]
#[doc(hidden)]
pub mod fuzzing;
pub mod link;
pub(crate) mod messages;
pub(crate) mod time;

pub use crate::crc::{crc32, plan_crc32, PlanCrc};
pub use frame::{encode_frame, DecodeError, EncodeError, FrameDecoder};
pub use messages::*;
pub use time::Millis;

/// Version of the wire protocol; both ends refuse frames of any other version.
///
/// Version 2 added the link-loss policy to the host's hello; version 3 added
/// [`HostMsg::ShiftPose`].
pub const PROTOCOL_VERSION: u8 = 3;

/// Longest frame on the wire in bytes, including the trailing 0x00 delimiter.
pub const MAX_FRAME_LEN: usize = 128;

/// Bytes of the CRC-32 trailer inside each frame.
pub(crate) const CRC_LEN: usize = 4;

/// Longest frame body (version, payload and CRC) before COBS encoding.
///
/// COBS adds one byte per 254 and the delimiter one more, so 126 body bytes
/// become at most 128 on the wire.
pub(crate) const MAX_BODY_LEN: usize = MAX_FRAME_LEN - 2;

/// Longest postcard payload of one frame.
pub(crate) const MAX_PAYLOAD_LEN: usize = MAX_BODY_LEN - 1 - CRC_LEN;

/// Largest |coordinate| of a waypoint or pose, in millimetres: 100 m.
pub const MAX_COORDINATE_MM: f32 = 100_000.0;

/// Whether `v` is a finite coordinate within [`MAX_COORDINATE_MM`].
pub fn coordinate_ok(v: f32) -> bool {
    v.is_finite() && v.abs() <= MAX_COORDINATE_MM
}

/// Waypoints carried by one plan chunk frame.
pub const MAX_CHUNK_WAYPOINTS: usize = 12;
