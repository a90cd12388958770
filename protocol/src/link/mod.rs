//! The sans-IO link: a reliable, windowed channel each way plus unreliable
//! telemetry, fed bytes and a millisecond clock, returning frames and events.
//!
//! - [`reliable`]: selective-repeat sender and receiver with cumulative and
//!   selective acks, retransmission on an RFC 6298 round-trip estimate.
//! - [`host`]: the daemon's end: handshake, heartbeat, link-loss detection,
//!   pacing at the baud rate.
//! - [`robot`]: the robot's end.
//! - [`upload`]: an atomic plan upload on top of the host end.
//! - [`rtt`]: the round-trip estimate; public for its settings, [`rtt::RtoConfig`].

pub mod host;
pub mod reliable;
pub mod robot;
pub mod rtt;
pub mod upload;

/// Signed distance from `b` to `a` in wrapping sequence space.
pub(crate) fn seq_diff(a: u16, b: u16) -> i16 {
    a.wrapping_sub(b) as i16
}

/// Largest window either end may announce; also the width of the selective ack.
pub const MAX_WINDOW: usize = 16;

use crate::{encode_frame, EncodeError, MAX_FRAME_LEN};
use serde::Serialize;

/// Encodes a packet, counting it in `stats`.
fn encode_counted<P: Serialize>(
    packet: &P,
    out: &mut [u8; MAX_FRAME_LEN],
    stats: &mut LinkStats,
) -> Result<usize, EncodeError> {
    let n = encode_frame(packet, out)?;
    stats.frames_sent += 1;
    stats.bytes_sent += n as u64;
    Ok(n)
}

/// Counters of one end of the link.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Frames written.
    pub frames_sent: u64,
    /// Bytes written, delimiters included.
    pub bytes_sent: u64,
    /// Reliable packets sent again.
    pub retransmissions: u64,
    /// Frames read that decoded.
    pub frames_received: u64,
    /// Frames read that did not decode (CRC, COBS, length, version).
    pub bad_frames: u64,
}

impl LinkStats {
    /// All counters at zero.
    pub(crate) const ZERO: Self = Self {
        frames_sent: 0,
        bytes_sent: 0,
        retransmissions: 0,
        frames_received: 0,
        bad_frames: 0,
    };
}
