//! The stock e-puck firmware's Advanced Sercom protocol, as far as hilare
//! uses it: set the wheel speeds and read the step counters, so robots that
//! cannot be reflashed can be driven from the daemon. This is the one place
//! that defines its bytes; the emulated stock robot and the daemon's driver
//! both take them from here.
//!
//! Facts from the e-puck2 main processor's stock firmware
//! (`e-puck2/e-puck2_main-processor`, `src/epuck1x/Asercom2.c` and
//! `src/motors.c`):
//!
//! - A byte with bit 7 set, read while idle, opens a binary sequence: each
//!   command is its letter negated (`-'D'`), its arguments little-endian;
//!   a 0 byte ends the sequence, and only then are all of its answers sent,
//!   together. A 0 byte while idle is ignored.
//! - Any other byte opens a text line, which runs to the first CR or LF,
//!   whatever bytes come before it (binary ones included). A CR or LF while
//!   idle is skipped, and the next byte that is neither starts the line. The
//!   firmware has no timeout: a lost `0xBC` makes it read the rest of a
//!   set-speed packet as text, and as a packet of small speeds holds no CR
//!   or LF, it stays deaf and the wheels keep their last speeds.
//! - The step counters are 32-bit; binary `-'Q'` answers their low 16 bits,
//!   text `Q` all 32. Speeds are clamped to ±[`MAX_STEPS_PER_S`].
//! - Text `S` stops both motors and answers `s\r\n`; a text line that starts
//!   with `P` sets the counters (to the last positions given if it has no
//!   numbers) and answers `p\r\n`.

/// Command byte of "set motor speed" in binary mode (4 argument bytes).
pub const SET_SPEED: u8 = (b'D' as i8).wrapping_neg() as u8;

/// Command byte of "get motor speed" in binary mode (answers 4 bytes).
pub const GET_SPEED: u8 = (b'E' as i8).wrapping_neg() as u8;

/// Command byte of "set motor position" (the step counters) in binary mode (4 argument bytes).
pub const SET_POSITION: u8 = (b'P' as i8).wrapping_neg() as u8;

/// Command byte of "read motor position" (step counters) in binary mode.
pub const READ_STEPS: u8 = (b'Q' as i8).wrapping_neg() as u8;

/// Largest wheel speed the stock firmware's motors run at, steps/s
/// (`MOTOR_SPEED_LIMIT` in `motors.h`).
pub const MAX_STEPS_PER_S: i16 = 1100;

/// Most argument bytes any binary command reads (`-'w'`, the RGB-panel
/// extension: 24 + 3 + 8); a resynchronisation sends more zeros than this.
pub(crate) const LONGEST_BINARY_ARGS: usize = 35;

/// What the firmware sends once at start-up over Bluetooth.
pub const BANNER: &[u8] =
    b"\x0c\x07WELCOME to the SerCom protocol on e-Puck\r\nthe EPFL education robot type \"H\" for help\r\n";

/// First line of the answer to text `V`.
pub const VERSION_LINE: &[u8] = b"v,Version 2.0 January 2018 GCtronic\r\n";

/// Second line of the answer to text `V` on an e-puck2 (its "EEPROM" word is fixed).
pub const HW_VERSION_LINE: &[u8] = b"HW version: FFF7\r\n";

/// The answer to text `S`.
pub const STOP_ANSWER: &[u8] = b"s\r\n";

/// The answer to a text `P` line: the counters were set.
pub const POSITION_ANSWER: &[u8] = b"p\r\n";

/// The answer to a text line the firmware does not know.
pub const NOT_FOUND_ANSWER: &[u8] = b"z,Command not found\r\n";

/// Bytes of one control packet: set both speeds, read both counters, end.
pub(crate) const CONTROL_PACKET_LEN: usize = 7;

/// Bytes of the robot's answer to a control packet: two `i16` counters.
pub const CONTROL_ANSWER_LEN: usize = 4;

/// One control exchange: set speeds (clamped to ±1100 steps/s) and ask for the counters.
pub fn control_packet(left_steps_s: i16, right_steps_s: i16) -> [u8; CONTROL_PACKET_LEN] {
    let l = left_steps_s
        .clamp(-MAX_STEPS_PER_S, MAX_STEPS_PER_S)
        .to_le_bytes();
    let r = right_steps_s
        .clamp(-MAX_STEPS_PER_S, MAX_STEPS_PER_S)
        .to_le_bytes();
    [SET_SPEED, l[0], l[1], r[0], r[1], READ_STEPS, 0]
}

/// Bytes that bring the firmware back to idle from any state and stop it:
/// zeros end any argument run and then the binary sequence (and are ignored
/// while idle or go into a text line), CR ends any text line, and text `S`
/// stops the motors, answered by [`STOP_ANSWER`].
pub fn resync_sequence() -> [u8; LONGEST_BINARY_ARGS + 4] {
    let mut s = [0u8; LONGEST_BINARY_ARGS + 4];
    let n = s.len();
    s[n - 3..].copy_from_slice(b"\rS\r");
    s
}

/// Left and right step counters from a control answer.
pub fn parse_steps(answer: &[u8; CONTROL_ANSWER_LEN]) -> (i16, i16) {
    (
        i16::from_le_bytes([answer[0], answer[1]]),
        i16::from_le_bytes([answer[2], answer[3]]),
    )
}

/// The counters from a text `Q` answer line (`q,<left>,<right>`, without its CR LF).
pub fn parse_text_steps(line: &[u8]) -> Option<(i32, i32)> {
    let s = core::str::from_utf8(line).ok()?;
    let rest = s.strip_prefix("q,")?;
    let (l, r) = rest.split_once(',')?;
    Some((l.parse().ok()?, r.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_bytes_are_the_negated_letters() {
        assert_eq!(SET_SPEED, 0xBC);
        assert_eq!(GET_SPEED, 0xBB);
        assert_eq!(SET_POSITION, 0xB0);
        assert_eq!(READ_STEPS, 0xAF);
        assert_eq!(
            control_packet(500, -300),
            [0xBC, 0xF4, 0x01, 0xD4, 0xFE, 0xAF, 0x00]
        );
        assert_eq!(
            control_packet(5000, -5000)[1..5],
            [0x4C, 0x04, 0xB4, 0xFB],
            "clamped to ±1100"
        );
    }

    #[test]
    fn the_resync_sequence_outlasts_every_argument_run_then_stops() {
        let s = resync_sequence();
        let zeros = s.iter().take_while(|&&b| b == 0).count();
        assert!(zeros > LONGEST_BINARY_ARGS);
        assert_eq!(&s[zeros..], b"\rS\r");
    }

    #[test]
    fn text_counters_parse_and_garbage_does_not() {
        assert_eq!(parse_text_steps(b"q,-70000,12"), Some((-70_000, 12)));
        assert_eq!(parse_text_steps(b"q,1"), None);
        assert_eq!(parse_text_steps(b"z,Command not found"), None);
    }

    #[test]
    fn binary_counters_parse_little_endian() {
        assert_eq!(parse_steps(&[0xF4, 0x01, 0x00, 0x80]), (500, i16::MIN));
    }
}
