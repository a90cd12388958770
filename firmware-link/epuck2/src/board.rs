//! The firmware's whole per-millisecond work, independent of registers.

use hilare_firmware_link::hal::ByteLink;
use hilare_firmware_link::protocol::{Millis, RunState};
use hilare_firmware_link::{Geometry, Robot};

use crate::coils::{CoilPort, Motors};

/// Firmware name and version, announced in the hello.
pub(crate) const FIRMWARE_ID: &str = concat!("hilare-epuck2 ", env!("CARGO_PKG_VERSION"));

/// Waypoints a plan may have: the protocol's largest plan.
///
/// Two buffers of 4096 × 8 bytes, one running and one receiving, take 64 KiB
/// of the STM32F407's 128 KiB of main SRAM; `docs/benchmarks.md` has the
/// measured total.
pub const PLAN_CAPACITY: usize = 4096;

/// The e-puck2's two status LEDs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StatusLeds {
    /// Body (green): a host is connected.
    pub body: bool,
    /// Front (red): a plan is running; blinking 2 Hz: the run stopped on a fault.
    pub front: bool,
}

/// Robot core, motors and clock of one e-puck2.
pub struct Board {
    robot: Robot<PLAN_CAPACITY>,
    motors: Motors,
    now: Millis,
}

impl Board {
    /// The board at power-on: no plan, coils off, clock at zero.
    ///
    /// A `const fn`, so the firmware keeps it in a `static`: it is about
    /// 70 KB and must never be built on the stack.
    pub const fn new() -> Self {
        Self {
            robot: Robot::new(Geometry::EPUCK_AS_BUILT, FIRMWARE_ID, 0),
            motors: Motors::new(),
            now: Millis::ZERO,
        }
    }

    /// Sets this boot's identity (a hardware random number) before the first tick.
    pub fn set_boot_id(&mut self, boot_id: u32) {
        self.robot.set_boot_id(boot_id);
    }

    /// The 1 ms timer interrupt: step the motors first, so their timing does
    /// not depend on how long the rest takes, then run link and controller.
    pub fn tick<P: CoilPort, L: ByteLink>(&mut self, port: &mut P, link: &mut L) {
        self.robot.tick(&mut self.motors.driver(port));
        self.motors.end_tick(port);
        self.now += 1;
        self.robot.poll(self.now, link);
    }

    /// What the two status LEDs should show now.
    pub fn status_leds(&self) -> StatusLeds {
        let blink = self.now.as_ms() % 500 < 250;
        StatusLeds {
            body: self.robot.has_session(),
            front: match self.robot.state() {
                RunState::Running => true,
                RunState::Faulted => blink,
                _ => false,
            },
        }
    }

    /// The robot core.
    pub(crate) fn robot(&self) -> &Robot<PLAN_CAPACITY> {
        &self.robot
    }

    /// The motors' phase and power state.
    #[cfg(test)]
    pub(crate) fn motors(&self) -> &Motors {
        &self.motors
    }

    /// The board's clock: milliseconds since boot, wrapping.
    pub(crate) fn now(&self) -> Millis {
        self.now
    }
}

impl Default for Board {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::boxed::Box;
    use std::vec::Vec;

    use hilare_firmware_link::protocol::link::host::LinkEvent;
    use hilare_firmware_link::protocol::link::upload::{UploadOutcome, Uploader};
    use hilare_firmware_link::protocol::Waypoint;

    use super::*;
    use crate::coils::HALF_STEP_TABLE;
    use crate::pins::{MotorPins, LEFT_MOTOR, RIGHT_MOTOR};
    use crate::scenario::{Queues, Wire};

    /// GPIOE's output register as the motor pins see it, and the steps it made.
    struct Gpio {
        odr: u16,
        rotor: [Option<i8>; 2],
        steps: [i64; 2],
    }

    fn entry(odr: u16, pins: &MotorPins) -> Option<i8> {
        let p = pins.inputs.map(|pin| odr & (1 << pin) != 0);
        HALF_STEP_TABLE
            .iter()
            .position(|e| *e == p)
            .map(|i| i as i8)
    }

    impl CoilPort for Gpio {
        fn write_bsrr(&mut self, word: u32) {
            self.odr = (self.odr | word as u16) & !((word >> 16) as u16);
            // Count a step each time a motor's pins reach a new table entry, by
            // the signed distance from where the rotor was last held, which is
            // where it stays while the coils are off.
            for (k, (pins, up_is_forward)) in
                [(LEFT_MOTOR, 1), (RIGHT_MOTOR, -1)].iter().enumerate()
            {
                let Some(b) = entry(self.odr, pins) else {
                    continue;
                };
                if let Some(a) = self.rotor[k] {
                    let d = (b - a).rem_euclid(8);
                    let d = if d > 4 { d - 8 } else { d };
                    assert!(d == 0 || d.abs() == 2, "motor {k} jumped {d} half-steps");
                    self.steps[k] += (d / 2) as i64 * up_is_forward;
                }
                self.rotor[k] = Some(b);
            }
        }
    }

    /// Board, host and a perfect 115200 baud wire each way.
    struct Rig {
        board: Box<Board>,
        gpio: Gpio,
        wire: Wire<'static>,
        events: Vec<LinkEvent>,
    }

    impl Rig {
        fn new(boot_id: u32) -> Self {
            let mut board = Box::new(Board::new());
            board.set_boot_id(boot_id);
            let queues: &'static mut Queues = Box::leak(Box::new(Queues::new()));
            Self {
                board,
                gpio: Gpio {
                    odr: 0,
                    // Both rotors rest at entry 0, where `Motor::new` assumes them.
                    rotor: [Some(0); 2],
                    steps: [0; 2],
                },
                wire: Wire::new(queues, 0),
                events: Vec::new(),
            }
        }

        fn tick(&mut self) {
            self.wire
                .step(&mut self.board, &mut self.gpio, &mut |tick| {
                    tick();
                    0
                });
            assert_eq!(self.wire.rx_overflows, 0, "receive queue overflowed");
            while let Some(ev) = self.wire.host.poll_event() {
                self.events.push(ev);
            }
        }
    }

    fn square(side_mm: f32, spacing_mm: f32) -> Vec<Waypoint> {
        let n = (side_mm / spacing_mm) as usize;
        let corners = [
            (0.0, 0.0),
            (side_mm, 0.0),
            (side_mm, side_mm),
            (0.0, side_mm),
            (0.0, 0.0),
        ];
        let mut w = Vec::new();
        for pair in corners.windows(2) {
            let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
            for i in 1..=n {
                let t = i as f32 / n as f32;
                w.push(Waypoint::new(x0 + (x1 - x0) * t, y0 + (y1 - y0) * t));
            }
        }
        w
    }

    #[test]
    fn a_plan_uploaded_over_the_uart_queues_drives_the_coils_around_the_square() {
        let mut rig = Rig::new(0xE9C2_0001);
        for _ in 0..2000 {
            if rig.wire.host.is_up() {
                break;
            }
            rig.tick();
        }
        assert!(rig.board.status_leds().body, "green: a host is connected");
        assert!(!rig.board.status_leds().front);
        let info = rig
            .wire
            .host
            .robot()
            .expect("the robot answered the hello")
            .clone();
        assert_eq!(info.firmware_id.as_str(), FIRMWARE_ID);
        assert_eq!(info.plan_capacity as usize, PLAN_CAPACITY);
        assert_eq!(info.boot_id, 0xE9C2_0001);

        let plan = square(200.0, 25.0);
        let mut up = Uploader::new(&plan, 42, true);
        let mut seen = 0;
        for _ in 0..5000 {
            up.poll(&mut rig.wire.host);
            if up.result().is_some() {
                break;
            }
            rig.tick();
            while seen < rig.events.len() {
                let ev = rig.events[seen].clone();
                up.on_event(&ev, &mut rig.wire.host);
                seen += 1;
            }
        }
        assert!(
            matches!(up.result(), Some(Ok(UploadOutcome::Committed(i))) if i.count as usize == plan.len()),
            "{:?}",
            up.result()
        );

        let mut ran_ms = 0;
        let mut front_lit_ms = 0;
        while rig.board.robot().state() != RunState::Completed && ran_ms < 60_000 {
            rig.tick();
            ran_ms += 1;
            front_lit_ms += rig.board.status_leds().front as u32;
        }
        assert!(
            front_lit_ms + 10 > ran_ms,
            "red while running: {front_lit_ms} of {ran_ms} ms"
        );
        assert!(!rig.board.status_leds().front, "off once completed");
        assert_eq!(
            rig.board.robot().state(),
            RunState::Completed,
            "after {ran_ms} ms"
        );
        assert!(ran_ms > 10_000, "800 mm at 40 mm/s cannot take {ran_ms} ms");

        // The coils moved exactly as far as the odometry believes.
        let t = rig.board.robot().telemetry();
        assert_eq!(rig.gpio.steps[0], t.steps_left as i64, "left");
        assert_eq!(rig.gpio.steps[1], t.steps_right as i64, "right");
        let end = plan.last().unwrap();
        let pose = rig.board.robot().pose();
        let miss = ((pose.x_mm - end.x_mm).powi(2) + (pose.y_mm - end.y_mm).powi(2)).sqrt();
        assert!(miss < 5.0, "ended {miss} mm from the last waypoint");
        // Both wheels went forward about a lap of the square (800 mm at 0.126 mm/step).
        assert!(
            rig.gpio.steps.iter().all(|s| (5000..8000).contains(s)),
            "{:?}",
            rig.gpio.steps
        );

        // At rest the coils are released.
        for _ in 0..10 {
            rig.tick();
        }
        assert!(!rig.board.motors().left.powered() && !rig.board.motors().right.powered());
        assert_eq!(rig.gpio.odr & 0xFF00, 0);
        // Telemetry kept coming over the queues while it ran.
        let telemetry = rig
            .events
            .iter()
            .filter(|e| matches!(e, LinkEvent::Telemetry(_)))
            .count();
        assert!(
            telemetry as u32 > ran_ms / 40,
            "{telemetry} telemetry frames in {ran_ms} ms"
        );
    }

    #[test]
    fn the_board_is_built_at_compile_time() {
        // The firmware keeps the board in a static; this is the same construction.
        static BOARD: Board = Board::new();
        assert_eq!(BOARD.robot().plan_info(), None);
        assert_eq!(BOARD.now(), Millis::ZERO);
    }
}
