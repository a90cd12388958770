//! An emulated e-puck running its stock firmware (Advanced Sercom), for the
//! path that drives robots without reflashing them. It follows the stock
//! firmware's byte handling as `hilare_protocol::asercom` describes it: the
//! start-up banner, binary sequences answered at their 0, text lines to the
//! first CR or LF (swallowing binary bytes), 32-bit counters of which binary
//! `-'Q'` gives the low half, and no timeout anywhere.
//!
//! Sensors are not emulated: commands that read them answer zeros of the
//! firmware's length, so a corrupted command byte shifts the answers as it
//! would on a robot. Seeded impairments (byte loss, bit flips, held-back
//! answers, one lost set-speed byte) make the link misbehave for tests.

use std::collections::VecDeque;

use hilare_protocol::asercom::{
    BANNER, GET_SPEED, HW_VERSION_LINE, MAX_STEPS_PER_S, NOT_FOUND_ANSWER, POSITION_ANSWER,
    READ_STEPS, SET_POSITION, SET_SPEED, STOP_ANSWER, VERSION_LINE,
};
use hilare_protocol::Pose;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{SimConfig, World};
use crate::hal::{Steppers, Wheel};

/// What goes wrong between the host and the emulated stock robot.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Impairments {
    /// Probability that a byte is lost, each way.
    pub byte_loss: f64,
    /// Probability that a byte has one bit flipped, each way.
    pub corrupt: f64,
    /// Every this many answers, one is held back (0: never).
    pub stall_every: u32,
    /// How long a held-back answer (and everything after it) waits, ms.
    pub stall_ms: u32,
    /// The first set-speed command byte received after this robot time is lost.
    pub drop_set_speed_at_ms: Option<u64>,
    /// Seed of the loss and corruption generator.
    pub seed: u64,
}

/// What the firmware's main loop is doing with the next byte.
enum Mode {
    Idle,
    /// Reading the argument bytes of binary command `cmd`.
    Args {
        cmd: u8,
        args: Vec<u8>,
        need: usize,
    },
    /// Inside a binary sequence, between commands.
    Next,
    /// A CR or LF came while idle: the next other byte starts a text line.
    SkipLineEnds,
    /// Collecting a text line.
    Line(Vec<u8>),
}

/// Longest text line kept; the firmware's buffer is larger, and overflows.
const LINE_CAP: usize = 256;

/// The emulated stock robot.
pub struct StockRobot {
    world: World,
    /// Speeds as the firmware last received them (`speedl`, `speedr`), unclamped.
    requested: [i32; 2],
    /// Positions as last received (`positionl`, `positionr`).
    positions: [i32; 2],
    /// Speeds the motors run at.
    motor: [i16; 2],
    unmoved: [f64; 2],
    counts: [i32; 2],
    mode: Mode,
    answer: Vec<u8>,
    out: VecDeque<u8>,
    now_ms: u64,
    imp: Impairments,
    rng: ChaCha8Rng,
    answers: u32,
    held_until_ms: u64,
    /// When the set-speed byte was lost (robot time, ms) and the speeds the motors then ran at.
    dropped_set_speed: Option<(u64, (i16, i16))>,
}

impl StockRobot {
    /// A stock robot just switched on at `config.start`: wheels still,
    /// counters at zero, the banner on its way out.
    #[cfg(test)]
    pub(crate) fn new(config: &SimConfig) -> Self {
        Self::with_impairments(config, Impairments::default())
    }

    /// A stock robot just switched on at `config.start` (wheels still,
    /// counters at zero, the banner on its way out), behind an impaired link.
    pub fn with_impairments(config: &SimConfig, imp: Impairments) -> Self {
        Self {
            world: World::new(config),
            requested: [0; 2],
            positions: [0; 2],
            motor: [0; 2],
            unmoved: [0.0; 2],
            counts: [0; 2],
            mode: Mode::Idle,
            answer: Vec::new(),
            out: BANNER.iter().copied().collect(),
            now_ms: 0,
            imp,
            rng: ChaCha8Rng::seed_from_u64(imp.seed),
            answers: 0,
            held_until_ms: 0,
            dropped_set_speed: None,
        }
    }

    /// Where the robot really is.
    pub fn true_pose(&self) -> Pose {
        self.world.pose()
    }

    /// The 32-bit step counters as the firmware keeps them (left, right).
    pub fn counts(&self) -> (i32, i32) {
        (self.counts[0], self.counts[1])
    }

    /// The counters as binary `-'Q'` reports them: their low 16 bits.
    #[cfg(test)]
    pub(crate) fn steps(&self) -> (i16, i16) {
        (self.counts[0] as i16, self.counts[1] as i16)
    }

    /// Speeds the motors run at (left, right), steps/s.
    pub fn speeds(&self) -> (i16, i16) {
        (self.motor[0], self.motor[1])
    }

    /// When `drop_set_speed_at_ms` took its byte (robot time, ms), and the
    /// speeds the motors ran at then, so a test knows the robot was driving.
    pub fn dropped_set_speed(&self) -> Option<(u64, (i16, i16))> {
        self.dropped_set_speed
    }

    /// Whether the firmware is in the middle of a text line (deaf to binary packets).
    pub fn in_text_line(&self) -> bool {
        matches!(self.mode, Mode::Line(_) | Mode::SkipLineEnds)
    }

    /// Bytes from the host, through the impaired link.
    pub fn host_send(&mut self, bytes: &[u8]) {
        for &b in bytes {
            if let Some(b) = self.impair(b) {
                if b == SET_SPEED
                    && self.dropped_set_speed.is_none()
                    && self
                        .imp
                        .drop_set_speed_at_ms
                        .is_some_and(|t| self.now_ms >= t)
                {
                    self.dropped_set_speed = Some((self.now_ms, self.speeds()));
                    continue;
                }
                self.byte(b);
            }
        }
    }

    /// Takes what has reached the host, through the impaired link.
    pub fn host_take(&mut self) -> Vec<u8> {
        if self.now_ms < self.held_until_ms {
            return Vec::new();
        }
        let bytes: Vec<u8> = self.out.drain(..).collect();
        bytes.into_iter().filter_map(|b| self.impair(b)).collect()
    }

    fn impair(&mut self, b: u8) -> Option<u8> {
        if self.imp.byte_loss > 0.0 && self.rng.random_bool(self.imp.byte_loss.min(1.0)) {
            return None;
        }
        if self.imp.corrupt > 0.0 && self.rng.random_bool(self.imp.corrupt.min(1.0)) {
            return Some(b ^ (1 << self.rng.random_range(0..8u32)));
        }
        Some(b)
    }

    /// Sends one answer (the firmware writes each in one go).
    fn send(&mut self, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        self.answers += 1;
        if self.imp.stall_every > 0 && self.answers % self.imp.stall_every == 0 {
            self.held_until_ms = self.now_ms + self.imp.stall_ms as u64;
        }
        self.out.extend(bytes);
    }

    fn set_speed(&mut self, l: i32, r: i32) {
        // `e_set_speed_*` casts to 16 bits, then the motor driver clamps.
        let clamp = |v: i32| (v as i16).clamp(-MAX_STEPS_PER_S, MAX_STEPS_PER_S);
        self.motor = [clamp(l), clamp(r)];
    }

    /// Argument bytes a binary command reads, and answer bytes it adds.
    fn binary_shape(cmd: u8) -> (usize, usize) {
        let code = (cmd as i8).wrapping_neg() as u8;
        match code {
            0x08 => (0, 103),
            0x09 => (19, 0),
            0x0A => (12, 0),
            0x0B | 0x0E => (0, 1),
            0x0C => (0, 8),
            0x0D => (0, 2),
            0x0F..=0x11 => (1, 1),
            b'a' | b'g' | b'u' => (0, 6),
            b'A' => (0, 12),
            b'b' => (0, 2),
            b'D' | b'P' => (4, 0),
            b'E' | b'Q' => (0, 4),
            b'I' => (0, 3 + 40 * 40 * 2),
            b'L' => (2, 0),
            b'M' => (0, 8),
            b'N' | b'O' => (0, 16),
            b't' => (0, 1),
            b'W' => (3, 0),
            b'w' => (35, 0),
            b'Y' => (2, 1),
            _ => (0, 0),
        }
    }

    fn binary(&mut self, cmd: u8, args: &[u8]) {
        // Two argument bytes make an int without sign extension (`c2` is an
        // unsigned char on the STM32), as the firmware stores it.
        let word = |i: usize| args[i] as i32 | (args[i + 1] as i32) << 8;
        match cmd {
            SET_SPEED => {
                self.requested = [word(0), word(2)];
                self.set_speed(self.requested[0], self.requested[1]);
            }
            SET_POSITION => {
                self.positions = [word(0), word(2)];
                self.counts = self.positions;
            }
            GET_SPEED => {
                for v in self.requested {
                    self.answer.extend_from_slice(&(v as i16).to_le_bytes());
                }
            }
            READ_STEPS => {
                for v in self.counts {
                    self.answer.extend_from_slice(&(v as i16).to_le_bytes());
                }
            }
            _ => {
                let (_, answer) = Self::binary_shape(cmd);
                self.answer.resize(self.answer.len() + answer, 0);
            }
        }
    }

    fn begin_binary(&mut self, cmd: u8) {
        let (need, _) = Self::binary_shape(cmd);
        if need == 0 {
            self.binary(cmd, &[]);
            self.mode = Mode::Next;
        } else {
            self.mode = Mode::Args {
                cmd,
                args: Vec::with_capacity(need),
                need,
            };
        }
    }

    fn byte(&mut self, b: u8) {
        match std::mem::replace(&mut self.mode, Mode::Idle) {
            Mode::Idle => {
                if b == 0 {
                    // Ignored.
                } else if (b as i8) < 0 {
                    self.begin_binary(b);
                } else if b == b'\r' || b == b'\n' {
                    self.mode = Mode::SkipLineEnds;
                } else {
                    self.mode = Mode::Line(vec![b]);
                }
            }
            Mode::Args {
                cmd,
                mut args,
                need,
            } => {
                args.push(b);
                if args.len() == need {
                    self.binary(cmd, &args);
                    self.mode = Mode::Next;
                } else {
                    self.mode = Mode::Args { cmd, args, need };
                }
            }
            Mode::Next => {
                if b == 0 {
                    let answer = std::mem::take(&mut self.answer);
                    self.send(&answer);
                } else if (b as i8) < 0 {
                    self.begin_binary(b);
                } else {
                    // A positive byte negates to no command: ignored.
                    self.mode = Mode::Next;
                }
            }
            Mode::SkipLineEnds => {
                if b == b'\r' || b == b'\n' {
                    self.mode = Mode::SkipLineEnds;
                } else {
                    self.mode = Mode::Line(vec![b]);
                }
            }
            Mode::Line(mut line) => {
                if b == b'\r' || b == b'\n' {
                    self.text(&line);
                } else {
                    if line.len() < LINE_CAP {
                        line.push(b);
                    }
                    self.mode = Mode::Line(line);
                }
            }
        }
    }

    fn text(&mut self, line: &[u8]) {
        let first = match line[0] {
            b'b' | b'g' => line[0],
            c => c.to_ascii_uppercase(),
        };
        // sscanf reads the line as a C string: up to its first NUL.
        let cstr = line.split(|&c| c == 0).next().unwrap_or(&[]);
        let numbers = |n: usize| scan_numbers(cstr, n);
        match first {
            b'D' => {
                let got = numbers(2);
                for (i, v) in got.into_iter().enumerate() {
                    self.requested[i] = v;
                }
                self.set_speed(self.requested[0], self.requested[1]);
                self.send(b"d\r\n");
            }
            b'E' => {
                let s = format!("e,{},{}\r\n", self.requested[0], self.requested[1]);
                self.send(s.as_bytes());
            }
            b'P' => {
                let got = numbers(2);
                for (i, v) in got.into_iter().enumerate() {
                    self.positions[i] = v;
                }
                self.counts = self.positions;
                self.send(POSITION_ANSWER);
            }
            b'Q' => {
                let s = format!("q,{},{}\r\n", self.counts[0], self.counts[1]);
                self.send(s.as_bytes());
            }
            b'S' => {
                // The motors stop; `speedl`/`speedr` keep what they were.
                self.set_speed(0, 0);
                self.send(STOP_ANSWER);
            }
            b'V' => {
                self.send(VERSION_LINE);
                self.send(HW_VERSION_LINE);
            }
            // Reset is disabled in the firmware: no effect, no answer.
            b'R' => {}
            b'B' => self.send(b"b\r\n"),
            b'F' => self.send(b"f\r\n"),
            b'J' => self.send(b"j\r\n"),
            b'L' => self.send(b"l\r\n"),
            b'T' => self.send(b"t\r\n"),
            b'W' => self.send(b"w\r\n"),
            b'A' | b'g' => self.send(format!("{},0,0,0\r\n", first as char).as_bytes()),
            b'b' => self.send(b"b,0 (0%)\r\n"),
            b'C' => self.send(b"c,3\r\n"),
            b'M' => self.send(b"m,0,0,0,0,0\r\n"),
            b'N' | b'O' => {
                let c = first.to_ascii_lowercase() as char;
                self.send(format!("{c},0,0,0,0,0,0,0,0\r\n").as_bytes());
            }
            b'U' => self.send(b"u,0,0,0\r\n"),
            b't' => self.send(b"t,0\r\n"),
            b'Y' => self.send(b"y,0\r\n"),
            // The real help lists every command; two of its lines stand for
            // it here, one of them ending in "s\r\n" as many of them do.
            b'H' => self.send(
                b"\n\"Q\"               Get motor position left,right\r\n\"S\"               Stop e-puck and turn off leds\r\n",
            ),
            _ => self.send(NOT_FOUND_ANSWER),
        }
    }

    /// Advances one millisecond: each wheel turns at its motor's speed.
    pub fn step_ms(&mut self) {
        self.now_ms += 1;
        for (i, wheel) in [(0, Wheel::Left), (1, Wheel::Right)] {
            self.unmoved[i] += self.motor[i] as f64 / 1000.0;
            while self.unmoved[i] >= 1.0 {
                self.unmoved[i] -= 1.0;
                self.counts[i] = self.counts[i].wrapping_add(1);
                self.world.step(wheel, true);
            }
            while self.unmoved[i] <= -1.0 {
                self.unmoved[i] += 1.0;
                self.counts[i] = self.counts[i].wrapping_sub(1);
                self.world.step(wheel, false);
            }
        }
        self.world.integrate();
    }
}

/// What `sscanf(line, "X,%d,%d")` assigns: up to `n` numbers, each after a
/// comma, stopping at the first thing that does not match.
fn scan_numbers(line: &[u8], n: usize) -> Vec<i32> {
    let mut got = Vec::new();
    let mut rest = line.get(1..).unwrap_or(&[]);
    while got.len() < n {
        let Some(r) = rest.strip_prefix(b",") else {
            break;
        };
        let r = r.trim_ascii_start();
        let sign_len = usize::from(matches!(r.first(), Some(b'+' | b'-')));
        let digits = r[sign_len..]
            .iter()
            .take_while(|c| c.is_ascii_digit())
            .count();
        if digits == 0 {
            break;
        }
        let text = std::str::from_utf8(&r[..sign_len + digits]).unwrap_or("0");
        got.push(text.parse::<i64>().map(|v| v as i32).unwrap_or(0));
        rest = &r[sign_len + digits..];
    }
    got
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilare_protocol::asercom::{control_packet, parse_steps, resync_sequence};

    fn booted() -> StockRobot {
        let mut r = StockRobot::new(&SimConfig::default());
        assert_eq!(r.host_take(), BANNER, "the banner comes once, at start");
        r
    }

    fn run_ms(r: &mut StockRobot, ms: u32) {
        for _ in 0..ms {
            r.step_ms();
        }
    }

    #[test]
    fn binary_control_packets_drive_and_report() {
        let mut r = booted();
        r.host_send(&control_packet(500, 500));
        let a = r.host_take();
        assert_eq!(a.len(), 4);
        assert_eq!(parse_steps(&[a[0], a[1], a[2], a[3]]), (0, 0));
        run_ms(&mut r, 1000);
        r.host_send(&control_packet(0, 0));
        let a = r.host_take();
        assert_eq!(parse_steps(&[a[0], a[1], a[2], a[3]]), (500, 500));
        // 500 steps of 0.1257 mm: 62.8 mm straight ahead.
        assert!(
            (r.true_pose().x_mm - 62.83).abs() < 0.05,
            "{:?}",
            r.true_pose()
        );
    }

    #[test]
    fn answers_of_a_sequence_come_together_after_its_zero() {
        let mut r = booted();
        r.host_send(&[READ_STEPS, GET_SPEED]);
        assert!(r.host_take().is_empty(), "nothing before the 0");
        r.host_send(&[0]);
        assert_eq!(r.host_take().len(), 8);
        r.host_send(&[0, 0, 0]);
        assert!(r.host_take().is_empty(), "a 0 while idle is ignored");
    }

    #[test]
    fn a_lost_set_speed_byte_leaves_the_robot_deaf_and_driving() {
        let mut r = booted();
        r.host_send(&control_packet(300, 300));
        r.host_take();
        // The 0xBC is lost: the speed bytes 0x2C 0x01 open a text line.
        r.host_send(&control_packet(300, 300)[1..]);
        for _ in 0..50 {
            r.host_send(&control_packet(0, 0));
        }
        assert!(r.host_take().is_empty(), "no answer to anything");
        assert!(r.in_text_line());
        assert_eq!(r.speeds(), (300, 300), "still driving");
        // A CR ends the line; then text S stops it.
        r.host_send(&resync_sequence());
        let answer = r.host_take();
        assert!(answer.ends_with(STOP_ANSWER), "{answer:?}");
        assert_eq!(r.speeds(), (0, 0));
    }

    #[test]
    fn a_line_end_while_idle_makes_the_next_packet_text() {
        let mut r = booted();
        r.host_send(b"\r");
        r.host_send(&control_packet(200, 200));
        assert!(r.host_take().is_empty());
        assert_eq!(r.speeds(), (0, 0), "the packet was swallowed as text");
        r.host_send(b"\n");
        assert_eq!(r.host_take(), NOT_FOUND_ANSWER);
    }

    #[test]
    fn the_resync_sequence_stops_the_robot_from_every_state() {
        let prefixes: [&[u8]; 6] = [
            &[],
            &[SET_SPEED, 0x2C],
            &[READ_STEPS],
            &[0x89, 1, 2, 3],
            b"\r",
            &[0x2C, 0x01, 0x2C],
        ];
        for p in prefixes {
            let mut r = booted();
            r.host_send(&control_packet(300, -300));
            r.host_take();
            r.host_send(p);
            r.host_send(&resync_sequence());
            let answer = r.host_take();
            assert!(answer.ends_with(STOP_ANSWER), "after {p:?}: {answer:?}");
            assert_eq!(r.speeds(), (0, 0), "after {p:?}");
            r.host_send(&control_packet(100, 100));
            assert_eq!(r.host_take().len(), 4, "binary again after {p:?}");
        }
    }

    #[test]
    fn text_commands_answer_as_the_firmware_does() {
        let mut r = booted();
        r.host_send(b"V\r");
        let mut want = VERSION_LINE.to_vec();
        want.extend_from_slice(HW_VERSION_LINE);
        assert_eq!(r.host_take(), want);
        r.host_send(b"d,3000,-500\n");
        assert_eq!(r.host_take(), b"d\r\n");
        assert_eq!(r.speeds(), (1100, -500), "clamped to MOTOR_SPEED_LIMIT");
        r.host_send(b"E\r");
        assert_eq!(r.host_take(), b"e,3000,-500\r\n", "E tells what was asked");
        r.host_send(b"S\r");
        assert_eq!(r.host_take(), STOP_ANSWER);
        assert_eq!(r.speeds(), (0, 0));
        r.host_send(b"P,-70000,5\r");
        assert_eq!(r.host_take(), POSITION_ANSWER);
        r.host_send(b"Q\r");
        assert_eq!(r.host_take(), b"q,-70000,5\r\n", "text Q is 32-bit");
        r.host_send(&[READ_STEPS, 0]);
        let a = r.host_take();
        assert_eq!(
            parse_steps(&[a[0], a[1], a[2], a[3]]),
            ((-70_000i32) as i16, 5),
            "binary Q is the low 16 bits"
        );
        r.host_send(b"Pgarbage\r");
        assert_eq!(r.host_take(), POSITION_ANSWER);
        assert_eq!(
            r.counts(),
            (-70_000, 5),
            "a P line without numbers sets the last positions"
        );
        r.host_send(b"xyz\r");
        assert_eq!(r.host_take(), NOT_FOUND_ANSWER);
    }

    #[test]
    fn binary_set_position_and_get_speed() {
        let mut r = booted();
        r.host_send(&[SET_POSITION, 0xFF, 0xFF, 0x10, 0x00, 0]);
        assert_eq!(r.counts(), (65_535, 16), "no sign extension");
        r.host_send(&control_packet(-200, 1100));
        r.host_take();
        r.host_send(&[GET_SPEED, 0]);
        let a = r.host_take();
        assert_eq!(parse_steps(&[a[0], a[1], a[2], a[3]]), (-200, 1100));
    }

    #[test]
    fn counters_keep_counting_past_16_bits() {
        let mut r = booted();
        r.host_send(b"D,1000,-1000\r");
        assert_eq!(r.host_take(), b"d\r\n");
        run_ms(&mut r, 33_000);
        assert_eq!(r.counts(), (33_000, -33_000));
        let (l, rr) = r.steps();
        assert_eq!((l, rr), (33_000i32 as i16, (-33_000i32) as i16));
    }

    #[test]
    fn impairments_are_seeded_and_hold_answers_back() {
        let imp = Impairments {
            stall_every: 2,
            stall_ms: 100,
            ..Impairments::default()
        };
        let mut r = StockRobot::with_impairments(&SimConfig::default(), imp);
        r.host_take();
        r.host_send(&control_packet(0, 0));
        assert_eq!(r.host_take().len(), 4, "the first answer comes at once");
        r.host_send(&control_packet(0, 0));
        assert!(r.host_take().is_empty(), "the second answer is held back");
        run_ms(&mut r, 100);
        assert_eq!(r.host_take().len(), 4);
        let lossy = Impairments {
            byte_loss: 0.5,
            seed: 7,
            ..Impairments::default()
        };
        let take = |seed| {
            let mut r =
                StockRobot::with_impairments(&SimConfig::default(), Impairments { seed, ..lossy });
            r.host_take()
        };
        assert_eq!(take(7), take(7));
        assert!(take(7).len() < BANNER.len());
    }

    #[test]
    fn one_set_speed_byte_can_be_dropped_on_purpose() {
        let imp = Impairments {
            drop_set_speed_at_ms: Some(10),
            ..Impairments::default()
        };
        let mut r = StockRobot::with_impairments(&SimConfig::default(), imp);
        r.host_take();
        r.host_send(&control_packet(100, 100));
        assert_eq!(r.host_take().len(), 4);
        run_ms(&mut r, 10);
        // 300 = 0x2C 0x01: without its 0xBC the packet opens a text line.
        r.host_send(&control_packet(300, 300));
        assert!(r.in_text_line());
        r.host_send(&resync_sequence());
        r.host_take();
        r.host_send(&control_packet(300, 300));
        assert_eq!(r.host_take().len(), 4, "only one is dropped");
    }
}
