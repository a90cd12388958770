//! Framing: `COBS(version ‖ postcard payload ‖ CRC-32 LE) ‖ 0x00`.
//!
//! The decoder is total: every byte sequence yields frames or typed errors,
//! and after any error it picks up again at the next 0x00 delimiter.

use serde::{de::DeserializeOwned, Serialize};

use crate::crc::crc32;
use crate::messages::FrameErrorKind;
use crate::{CRC_LEN, MAX_BODY_LEN, MAX_FRAME_LEN, MAX_PAYLOAD_LEN, PROTOCOL_VERSION};

/// Why a message could not be put into a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncodeError {
    /// The encoded message is longer than a frame's payload (121 bytes of the
    /// [`MAX_FRAME_LEN`](crate::MAX_FRAME_LEN)).
    TooLarge,
}

impl core::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "message does not fit in a {MAX_FRAME_LEN}-byte frame")
    }
}

/// Why a received frame was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeError {
    /// More than [`MAX_FRAME_LEN`] bytes came without a delimiter.
    TooLong,
    /// The bytes between two delimiters are not valid COBS.
    Cobs,
    /// The frame is too short to hold a version byte and a CRC.
    TooShort,
    /// The CRC trailer does not match the frame.
    Crc {
        /// CRC carried by the frame.
        expected: u32,
        /// CRC computed over what arrived.
        actual: u32,
    },
    /// The frame was written by a different protocol version.
    Version {
        /// Version byte of the frame.
        got: u8,
    },
    /// The CRC matched but the payload is not a message of this protocol.
    Payload,
}

impl DecodeError {
    /// The kind of error, as reported back to the peer in `BadFrame`.
    pub(crate) fn kind(&self) -> FrameErrorKind {
        match *self {
            Self::TooLong => FrameErrorKind::TooLong,
            Self::Cobs => FrameErrorKind::Cobs,
            Self::TooShort => FrameErrorKind::TooShort,
            Self::Crc { .. } => FrameErrorKind::Crc,
            Self::Version { got } => FrameErrorKind::Version {
                got,
                expected: PROTOCOL_VERSION,
            },
            Self::Payload => FrameErrorKind::Payload,
        }
    }
}

impl core::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            Self::TooLong => write!(f, "frame longer than {MAX_FRAME_LEN} bytes"),
            Self::Cobs => f.write_str("frame is not valid COBS"),
            Self::TooShort => f.write_str("frame too short for version and CRC"),
            Self::Crc { expected, actual } => write!(
                f,
                "frame CRC mismatch (frame says {expected:#010x}, bytes give {actual:#010x})"
            ),
            Self::Version { got } => write!(
                f,
                "peer speaks protocol version {got}, this end speaks version {PROTOCOL_VERSION}; \
                 update the older of daemon and firmware"
            ),
            Self::Payload => f.write_str("frame payload is not a known message"),
        }
    }
}

/// Encodes `msg` into `out` as one complete frame, delimiter included.
///
/// Returns the number of bytes written, at most [`MAX_FRAME_LEN`].
pub fn encode_frame<M: Serialize>(
    msg: &M,
    out: &mut [u8; MAX_FRAME_LEN],
) -> Result<usize, EncodeError> {
    let mut body = [0u8; MAX_BODY_LEN];
    body[0] = PROTOCOL_VERSION;
    let payload_len = postcard::to_slice(msg, &mut body[1..1 + MAX_PAYLOAD_LEN])
        .map_err(|_| EncodeError::TooLarge)?
        .len();
    let crc_at = 1 + payload_len;
    let crc = crc32(&body[..crc_at]);
    body[crc_at..crc_at + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    let body_len = crc_at + CRC_LEN;
    // A body of at most MAX_BODY_LEN encodes to at most MAX_FRAME_LEN - 1.
    let n = cobs::try_encode(&body[..body_len], &mut out[..MAX_FRAME_LEN - 1])
        .map_err(|_| EncodeError::TooLarge)?;
    out[n] = 0;
    Ok(n + 1)
}

/// Checks a decoded (un-COBSed) frame body and deserialises its payload.
pub(crate) fn decode_body<M: DeserializeOwned>(body: &[u8]) -> Result<M, DecodeError> {
    if body.len() < 1 + CRC_LEN {
        return Err(DecodeError::TooShort);
    }
    let (covered, trailer) = body.split_at(body.len() - CRC_LEN);
    let mut crc_bytes = [0u8; CRC_LEN];
    crc_bytes.copy_from_slice(trailer);
    let expected = u32::from_le_bytes(crc_bytes);
    let actual = crc32(covered);
    if expected != actual {
        return Err(DecodeError::Crc { expected, actual });
    }
    if covered[0] != PROTOCOL_VERSION {
        return Err(DecodeError::Version { got: covered[0] });
    }
    match postcard::take_from_bytes::<M>(&covered[1..]) {
        Ok((msg, [])) => Ok(msg),
        _ => Err(DecodeError::Payload),
    }
}

impl core::error::Error for EncodeError {}
impl core::error::Error for DecodeError {}

/// Byte-at-a-time frame decoder with a fixed buffer.
pub struct FrameDecoder {
    raw: [u8; MAX_FRAME_LEN],
    len: usize,
    overflowed: bool,
}

impl FrameDecoder {
    /// A decoder waiting for the first byte.
    pub const fn new() -> Self {
        Self {
            raw: [0; MAX_FRAME_LEN],
            len: 0,
            overflowed: false,
        }
    }

    /// Forgets any partial frame, e.g. after the link was re-opened.
    pub(crate) fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
    }

    /// Feeds one byte; returns a message or an error when a frame ends.
    ///
    /// Empty frames (two delimiters in a row) are ignored, since senders
    /// may lead with a delimiter to flush a receiver's partial frame.
    pub fn push<M: DeserializeOwned>(&mut self, byte: u8) -> Option<Result<M, DecodeError>> {
        if byte != 0 {
            if self.len < MAX_FRAME_LEN - 1 {
                self.raw[self.len] = byte;
                self.len += 1;
            } else {
                self.overflowed = true;
            }
            return None;
        }
        let len = core::mem::replace(&mut self.len, 0);
        if core::mem::replace(&mut self.overflowed, false) {
            return Some(Err(DecodeError::TooLong));
        }
        if len == 0 {
            return None;
        }
        let mut body = [0u8; MAX_FRAME_LEN];
        let n = match cobs::decode(&self.raw[..len], &mut body) {
            Ok(n) => n,
            Err(_) => return Some(Err(DecodeError::Cobs)),
        };
        Some(decode_body(&body[..n]))
    }
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;
    use crate::MAX_CHUNK_WAYPOINTS;
    use std::format;
    use std::string::ToString;

    const MAX_ACK: Ack = Ack {
        next: u16::MAX,
        sack: u16::MAX,
    };

    fn roundtrip<M>(msg: &M) -> M
    where
        M: Serialize + DeserializeOwned,
    {
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(msg, &mut out).expect("fits");
        assert!(n <= MAX_FRAME_LEN);
        assert_eq!(out[n - 1], 0);
        assert!(!out[..n - 1].contains(&0));
        let mut dec = FrameDecoder::new();
        let mut got = None;
        for &b in &out[..n] {
            if let Some(r) = dec.push::<M>(b) {
                got = Some(r.expect("valid frame"));
            }
        }
        got.expect("one frame")
    }

    #[test]
    fn largest_chunk_fits_in_a_frame() {
        let mut waypoints = heapless::Vec::new();
        for i in 0..MAX_CHUNK_WAYPOINTS {
            // NaN-free values whose bytes are all non-zero maximise COBS overhead paths.
            waypoints
                .push(Waypoint::new(-99_999.9 - i as f32, 99_999.9))
                .expect("capacity");
        }
        let pkt = HostPacket {
            ack: MAX_ACK,
            seq: Some(u16::MAX),
            msg: HostMsg::PlanChunk {
                plan_id: u32::MAX,
                first_index: u16::MAX,
                waypoints,
            },
        };
        assert_eq!(roundtrip(&pkt), pkt);
    }

    #[test]
    fn largest_robot_messages_fit() {
        let mut firmware_id = heapless::String::new();
        for _ in 0..24 {
            firmware_id.push('x').expect("capacity");
        }
        let hello = RobotPacket {
            ack: MAX_ACK,
            seq: Some(u16::MAX),
            msg: RobotMsg::Hello {
                nonce: u32::MAX,
                firmware_id,
                plan_capacity: u16::MAX,
                max_frame_len: u16::MAX,
                window: u8::MAX,
                boot_id: u32::MAX,
                plan: Some(PlanInfo {
                    plan_id: u32::MAX,
                    count: u16::MAX,
                    crc32: u32::MAX,
                }),
            },
        };
        assert_eq!(roundtrip(&hello), hello);
        let tel = RobotPacket {
            ack: MAX_ACK,
            seq: Some(u16::MAX),
            msg: RobotMsg::Telemetry(Telemetry {
                time_ms: u32::MAX,
                pose: Pose::new(1.5, -2.5, 3.0),
                steps_left: i32::MIN,
                steps_right: i32::MAX,
                v_mm_s: 41.0,
                omega_rad_s: -0.7,
                waypoint_index: u16::MAX,
                state: RunState::Running,
            }),
        };
        assert_eq!(roundtrip(&tel), tel);
        let params = HostPacket {
            ack: MAX_ACK,
            seq: Some(u16::MAX),
            msg: HostMsg::SetParams(ControllerParams::PAPER),
        };
        assert_eq!(roundtrip(&params), params);
    }

    #[test]
    fn flipped_byte_is_a_crc_error_not_a_message() {
        let pkt = HostPacket {
            ack: Ack::default(),
            seq: Some(7),
            msg: HostMsg::SetPose(Pose::new(200.0, 200.0, 0.0)),
        };
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(&pkt, &mut out).expect("fits");
        for i in 0..n - 1 {
            for bit in 0..8 {
                let mut bad = out;
                bad[i] ^= 1 << bit;
                let mut dec = FrameDecoder::new();
                let results: heapless::Vec<_, 4> = bad[..n]
                    .iter()
                    .filter_map(|&b| dec.push::<HostPacket>(b))
                    .collect();
                for r in results {
                    assert!(r.is_err(), "byte {i} bit {bit} gave {r:?}");
                }
            }
        }
    }

    #[test]
    fn other_version_is_refused_with_its_number() {
        let mut body = [0u8; 16];
        body[0] = PROTOCOL_VERSION + 1;
        let payload = postcard::to_slice(&HostMsg::Start, &mut body[1..12])
            .expect("fits")
            .len();
        let crc = crc32(&body[..1 + payload]);
        body[1 + payload..5 + payload].copy_from_slice(&crc.to_le_bytes());
        let err = decode_body::<HostMsg>(&body[..5 + payload]).expect_err("refused");
        assert_eq!(
            err,
            DecodeError::Version {
                got: PROTOCOL_VERSION + 1
            }
        );
        let text = err.to_string();
        assert!(
            text.contains(&format!("version {}", PROTOCOL_VERSION + 1))
                && text.contains(&format!("version {PROTOCOL_VERSION}")),
            "{text}"
        );
    }

    #[test]
    fn overlong_garbage_resyncs_at_next_delimiter() {
        let mut dec = FrameDecoder::new();
        for _ in 0..500 {
            assert!(dec.push::<HostPacket>(0x55).is_none());
        }
        assert_eq!(dec.push::<HostPacket>(0), Some(Err(DecodeError::TooLong)));
        let pkt = HostPacket {
            ack: Ack::default(),
            seq: None,
            msg: HostMsg::Ping { nonce: 9 },
        };
        assert_eq!(roundtrip(&pkt), pkt);
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(&pkt, &mut out).expect("fits");
        let got: heapless::Vec<_, 2> = out[..n]
            .iter()
            .filter_map(|&b| dec.push::<HostPacket>(b))
            .collect();
        assert_eq!(got.as_slice(), &[Ok(pkt)]);
    }
}
