//! The two steppers' coils: phase sequence, direction and power saving.
//!
//! The e-puck2's motors are driven through H-bridge inputs on GPIOE. The stock
//! firmware (`src/motors.c`) walks an eight-entry half-step table and counts
//! two table entries per step of the 1000 steps/rev the paper and the e-puck
//! API use ("two microsteps correspond to 1 step of the motor"). A step here is
//! therefore two table entries at once, which keeps to the table's even
//! entries: both coils on, the full-step sequence with the most torque.
//!
//! Output is a GPIOE `BSRR` word per change, so each motor's four inputs switch
//! in one store and never pass through a state the table does not have.

use hilare_firmware_link::hal::{Steppers, Wheel};

use crate::pins::{MotorPins, LEFT_MOTOR, RIGHT_MOTOR};

/// The stock firmware's half-step table, columns `IN1`..`IN4` (motors.c `step_table`).
pub(crate) const HALF_STEP_TABLE: [[bool; 4]; 8] = {
    const O: bool = false;
    const I: bool = true;
    [
        [I, O, I, O],
        [O, O, I, O],
        [O, I, I, O],
        [O, I, O, O],
        [O, I, O, I],
        [O, O, O, I],
        [I, O, O, I],
        [I, O, O, O],
    ]
};

/// Table entries per motor step (motors.c counts microsteps and halves them).
pub(crate) const ENTRIES_PER_STEP: u8 = 2;

/// Milliseconds a motor's coils stay powered after its last step.
///
/// The stock firmware powers the coils only briefly after each step below
/// 650 microsteps/s (motors.c `THRESV`, about 1.5 ms) and releases them when
/// halted; the gearbox holds the wheel. At 1 ms ticks, 2 ms is the nearest
/// hold that still covers a step's settling, and a wheel turning at 500
/// steps/s or faster is never released between steps.
pub(crate) const HOLD_MS: u8 = 2;

/// Where GPIOE `BSRR` words go: the register on the robot, a log in tests.
pub trait CoilPort {
    /// Writes one `BSRR` word (bits 0–15 set pins, bits 16–31 reset them).
    fn write_bsrr(&mut self, word: u32);
}

/// One stepper's phase and power state.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Motor {
    pins: MotorPins,
    /// Whether the robot's forward direction walks the table upwards.
    forward_up: bool,
    index: u8,
    powered: bool,
    idle_ms: u8,
}

impl Motor {
    /// A motor at table entry 0 with its coils off.
    pub(crate) const fn new(pins: MotorPins, forward_up: bool) -> Self {
        Self {
            pins,
            forward_up,
            index: 0,
            powered: false,
            idle_ms: 0,
        }
    }

    /// Table entry the coils are at (or were at, if released).
    #[cfg(test)]
    pub(crate) fn index(&self) -> u8 {
        self.index
    }

    /// Whether the coils are powered.
    #[cfg(test)]
    pub(crate) fn powered(&self) -> bool {
        self.powered
    }

    /// The `BSRR` word that puts this motor's inputs at table entry `index`.
    pub(crate) fn bsrr_for(&self, index: u8) -> u32 {
        let pattern = HALF_STEP_TABLE[(index & 7) as usize];
        let mut word = 0u32;
        for (pin, on) in self.pins.inputs.iter().zip(pattern) {
            word |= if on { 1 << pin } else { 1 << (pin + 16) };
        }
        word
    }

    /// The `BSRR` word that switches this motor's inputs off.
    pub(crate) fn bsrr_off(&self) -> u32 {
        self.pins
            .inputs
            .iter()
            .fold(0, |w, pin| w | 1 << (pin + 16))
    }

    /// Moves one step; returns the `BSRR` word to write.
    pub(crate) fn step(&mut self, forward: bool) -> u32 {
        let up = forward == self.forward_up;
        self.index = if up {
            self.index.wrapping_add(ENTRIES_PER_STEP)
        } else {
            self.index.wrapping_sub(ENTRIES_PER_STEP)
        } & 7;
        self.powered = true;
        self.idle_ms = 0;
        self.bsrr_for(self.index)
    }

    /// Ends a tick in which this motor did not step; returns the word that
    /// releases the coils once they have been idle for [`HOLD_MS`].
    pub(crate) fn idle_tick(&mut self) -> Option<u32> {
        if !self.powered {
            return None;
        }
        self.idle_ms = self.idle_ms.saturating_add(1);
        if self.idle_ms >= HOLD_MS {
            self.powered = false;
            Some(self.bsrr_off())
        } else {
            None
        }
    }
}

/// Both motors of the e-puck2.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Motors {
    /// Left motor.
    pub left: Motor,
    /// Right motor.
    pub right: Motor,
    stepped: [bool; 2],
}

impl Motors {
    /// Both motors with their coils off.
    ///
    /// Directions as in motors.c: the right motor goes forward down the
    /// table and the left one up it, because they are mounted mirrored.
    pub(crate) const fn new() -> Self {
        Self {
            left: Motor::new(LEFT_MOTOR, true),
            right: Motor::new(RIGHT_MOTOR, false),
            stepped: [false; 2],
        }
    }

    /// These motors driving `port`, as the robot core's [`Steppers`].
    pub(crate) fn driver<'a, P: CoilPort>(&'a mut self, port: &'a mut P) -> CoilDriver<'a, P> {
        CoilDriver { motors: self, port }
    }

    /// Ends a tick: releases the coils of a motor that has rested long enough.
    pub(crate) fn end_tick<P: CoilPort>(&mut self, port: &mut P) {
        let [left_stepped, right_stepped] = core::mem::take(&mut self.stepped);
        if !left_stepped {
            if let Some(w) = self.left.idle_tick() {
                port.write_bsrr(w);
            }
        }
        if !right_stepped {
            if let Some(w) = self.right.idle_tick() {
                port.write_bsrr(w);
            }
        }
    }
}

impl Default for Motors {
    fn default() -> Self {
        Self::new()
    }
}

/// [`Motors`] joined to a port for one tick.
pub(crate) struct CoilDriver<'a, P> {
    motors: &'a mut Motors,
    port: &'a mut P,
}

impl<P: CoilPort> Steppers for CoilDriver<'_, P> {
    fn step(&mut self, wheel: Wheel, forward: bool) {
        let (motor, slot) = match wheel {
            Wheel::Left => (&mut self.motors.left, 0),
            Wheel::Right => (&mut self.motors.right, 1),
        };
        let word = motor.step(forward);
        self.motors.stepped[slot] = true;
        self.port.write_bsrr(word);
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::vec::Vec;

    use super::*;
    use crate::pins::motor_pin_mask;

    #[derive(Default)]
    struct Log(Vec<u32>);

    impl CoilPort for Log {
        fn write_bsrr(&mut self, word: u32) {
            self.0.push(word);
        }
    }

    /// The pins a BSRR word sets, given the pins it resets are the rest of `pins`.
    fn pattern(word: u32, pins: &MotorPins) -> [bool; 4] {
        pins.inputs.map(|p| {
            let set = word & (1 << p) != 0;
            let reset = word & (1 << (p + 16)) != 0;
            assert!(
                set != reset,
                "pin {p} must be set or reset, not both or neither"
            );
            set
        })
    }

    #[test]
    fn every_word_drives_exactly_its_own_motors_four_pins() {
        for motor in [Motors::new().left, Motors::new().right] {
            let own = motor.pins.inputs.iter().fold(0u32, |m, p| m | 1 << p);
            for i in 0..8 {
                let w = motor.bsrr_for(i);
                assert_eq!((w | w >> 16) & 0xFFFF, own, "entry {i}");
                assert_eq!(w & (w >> 16), 0, "a pin set and reset at once");
            }
            assert_eq!(motor.bsrr_off(), own << 16);
            assert_eq!(own as u16 & !motor_pin_mask(), 0);
        }
    }

    #[test]
    fn a_step_is_two_half_steps_on_the_two_coil_entries() {
        let mut m = Motors::new();
        let mut log = Log::default();
        let mut seen = Vec::new();
        for _ in 0..8 {
            m.driver(&mut log).step(Wheel::Left, true);
            seen.push(m.left.index());
        }
        assert_eq!(seen, [2, 4, 6, 0, 2, 4, 6, 0]);
        for w in &log.0 {
            let p = pattern(*w, &LEFT_MOTOR);
            // Both coils on: one of IN1/IN2 and one of IN3/IN4.
            assert!(p[0] != p[1] && p[2] != p[3], "{p:?}");
        }
    }

    #[test]
    fn the_right_motor_turns_the_other_way_through_the_table() {
        // motors.c: right FORWARD is `step_index - 1`, left FORWARD is `+ 1`.
        let mut m = Motors::new();
        let mut log = Log::default();
        m.driver(&mut log).step(Wheel::Right, true);
        assert_eq!(m.right.index(), 6);
        m.driver(&mut log).step(Wheel::Right, false);
        m.driver(&mut log).step(Wheel::Right, false);
        assert_eq!(m.right.index(), 2);
        m.driver(&mut log).step(Wheel::Left, false);
        assert_eq!(m.left.index(), 6);
    }

    #[test]
    fn consecutive_steps_change_one_coil_only() {
        // A valid full-step sequence reverses one winding's current per step;
        // reversing both would be a double step the rotor may not follow.
        let mut m = Motors::new();
        let mut log = Log::default();
        let mut prev = pattern(m.right.bsrr_for(0), &RIGHT_MOTOR);
        for k in 0..1000 {
            m.driver(&mut log).step(Wheel::Right, k % 7 != 3);
            let p = pattern(*log.0.last().unwrap(), &RIGHT_MOTOR);
            let changed_a = p[0] != prev[0] || p[1] != prev[1];
            let changed_b = p[2] != prev[2] || p[3] != prev[3];
            assert!(changed_a != changed_b, "step {k}: {prev:?} -> {p:?}");
            prev = p;
        }
    }

    #[test]
    fn coils_are_released_after_the_hold_time_and_powered_again_by_a_step() {
        let mut m = Motors::new();
        let mut log = Log::default();
        m.driver(&mut log).step(Wheel::Left, true);
        m.end_tick(&mut log);
        assert!(m.left.powered());
        assert_eq!(log.0.len(), 1, "nothing released in the tick of the step");
        for _ in 0..HOLD_MS {
            m.end_tick(&mut log);
        }
        assert!(!m.left.powered());
        assert_eq!(log.0.last(), Some(&m.left.bsrr_off()));
        let n = log.0.len();
        for _ in 0..10 {
            m.end_tick(&mut log);
        }
        assert_eq!(log.0.len(), n, "a released motor is not written again");
        m.driver(&mut log).step(Wheel::Left, true);
        assert!(m.left.powered());
        assert_eq!(
            pattern(*log.0.last().unwrap(), &LEFT_MOTOR),
            HALF_STEP_TABLE[4]
        );
    }

    #[test]
    fn a_wheel_stepping_every_tick_is_never_released() {
        let mut m = Motors::new();
        let mut log = Log::default();
        for _ in 0..100 {
            m.driver(&mut log).step(Wheel::Right, true);
            m.end_tick(&mut log);
        }
        assert_eq!(log.0.len(), 100);
        assert!(log.0.iter().all(|w| *w != m.right.bsrr_off()));
        // The left motor never moved, so it was never written.
        assert!(log.0.iter().all(|w| (w | w >> 16) & 0xFFFF & 0x0F00 == 0));
    }
}
