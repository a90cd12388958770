//! Step command generator, Eq 25–30: turns wheel speeds into step pulses on a 1 ms timer.
//!
//! Each wheel keeps its unmoved angle (Eq 27, here in units of steps β). On
//! every timer tick the angle the wheel should turn in that tick, `ω·Δt`, is
//! added, and a step is issued once a whole step has built up (Eq 28–29).
//! The increment is per tick, not `ω·T_lag` per tick: the latter would turn
//! the wheel `T_lag/Δt` times too fast (see `docs/paper-errata.md`).

use hilare_protocol::Stepping;

use crate::geometry::Geometry;
use crate::TICK_S;

/// Steps issued in one tick: −1, 0 or +1 per wheel, forward positive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WheelSteps {
    /// Left wheel.
    pub left: i8,
    /// Right wheel.
    pub right: i8,
}

impl WheelSteps {
    /// Whether neither wheel stepped.
    pub(crate) fn is_idle(&self) -> bool {
        self.left == 0 && self.right == 0
    }
}

/// The per-wheel accumulators of Eq 27–29.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct StepGenerator {
    /// Steps to add per tick, right then left (Eq 26 divided by β).
    rate: [f32; 2],
    /// Unmoved angle in steps, right then left.
    unmoved: [f32; 2],
    stepping: Stepping,
}

impl StepGenerator {
    /// A generator with both wheels at rest.
    pub(crate) const fn new() -> Self {
        Self {
            rate: [0.0; 2],
            unmoved: [0.0; 2],
            stepping: Stepping::Bidirectional,
        }
    }

    /// Sets wheel speeds (rad/s, right then left) for the ticks to come.
    ///
    /// A wheel cannot step more than once per tick (1000 steps/s), so faster
    /// demands are held at that rate; the motor limit of Eq 22 keeps the
    /// controller below it when `wheel_omega_max_rad_s` matches the motor.
    pub(crate) fn set_wheel_speeds(
        &mut self,
        omega_right_rad_s: f32,
        omega_left_rad_s: f32,
        geometry: &Geometry,
        stepping: Stepping,
    ) {
        let per_tick = TICK_S / geometry.step_rad();
        self.rate = [
            (omega_right_rad_s * per_tick).clamp(-1.0, 1.0),
            (omega_left_rad_s * per_tick).clamp(-1.0, 1.0),
        ];
        if stepping == Stepping::ForwardOnly {
            // Eq 28 only fires for θ ≥ β: a wheel asked to turn back stands still.
            for r in &mut self.rate {
                if *r < 0.0 {
                    *r = 0.0;
                }
            }
        }
        self.stepping = stepping;
    }

    /// Stops both wheels and forgets the unmoved angles.
    pub(crate) fn halt(&mut self) {
        self.rate = [0.0; 2];
        self.unmoved = [0.0; 2];
    }

    /// Eq 30 averaged over ticks: the body velocity `(v, ω)` the wheels are
    /// executing. Unlike steps counted over one 5 ms cycle (one or two steps
    /// at 40 mm/s, so ±12 mm/s of quantisation), it is free of step aliasing.
    pub(crate) fn executed_velocity(&self, geometry: &Geometry) -> (f32, f32) {
        let to_mm_s = geometry.step_mm() / TICK_S;
        let (r, l) = (self.rate[0] * to_mm_s, self.rate[1] * to_mm_s);
        (0.5 * (r + l), (r - l) / geometry.axle_mm)
    }

    /// One timer tick: Eq 27 (accumulate), Eq 28 (trigger), Eq 29 (subtract).
    pub(crate) fn tick(&mut self) -> WheelSteps {
        let mut out = [0i8; 2];
        for (i, o) in out.iter_mut().enumerate() {
            let theta = self.unmoved[i] + self.rate[i];
            if theta >= 1.0 {
                *o = 1;
                self.unmoved[i] = theta - 1.0;
            } else if theta <= -1.0 && self.stepping == Stepping::Bidirectional {
                *o = -1;
                self.unmoved[i] = theta + 1.0;
            } else {
                self.unmoved[i] = theta;
            }
        }
        WheelSteps {
            right: out[0],
            left: out[1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(gen: &mut StepGenerator, ticks: usize) -> (i32, i32) {
        let (mut l, mut r) = (0, 0);
        for _ in 0..ticks {
            let s = gen.tick();
            l += s.left as i32;
            r += s.right as i32;
        }
        (l, r)
    }

    #[test]
    fn step_rate_matches_wheel_speed() {
        let g = Geometry::EPUCK;
        let mut gen = StepGenerator::new();
        // π rad/s is half a revolution per second: 500 steps/s.
        gen.set_wheel_speeds(
            core::f32::consts::PI,
            core::f32::consts::PI / 2.0,
            &g,
            Stepping::Bidirectional,
        );
        let (l, r) = run(&mut gen, 1000);
        assert!((r - 500).abs() <= 1, "right {r}");
        assert!((l - 250).abs() <= 1, "left {l}");
    }

    #[test]
    fn reverse_stepping_turns_a_wheel_backwards() {
        let g = Geometry::EPUCK;
        let mut gen = StepGenerator::new();
        gen.set_wheel_speeds(2.0, -2.0, &g, Stepping::Bidirectional);
        let (l, r) = run(&mut gen, 1000);
        assert!(r > 310 && l < -310 && r == -l, "{l} {r}");
    }

    #[test]
    fn forward_only_is_the_paper_eq28() {
        let g = Geometry::EPUCK;
        let mut gen = StepGenerator::new();
        gen.set_wheel_speeds(2.0, -2.0, &g, Stepping::ForwardOnly);
        let (l, r) = run(&mut gen, 1000);
        assert_eq!(l, 0);
        assert!(r > 310);
    }

    #[test]
    fn never_more_than_one_step_per_tick() {
        let g = Geometry::EPUCK;
        let mut gen = StepGenerator::new();
        gen.set_wheel_speeds(100.0, -100.0, &g, Stepping::Bidirectional);
        let (l, r) = run(&mut gen, 1000);
        assert_eq!((l, r), (-1000, 1000));
    }
}
