//! The robot's drive: wheels, axle and steppers (Table 1).

use core::f32::consts::TAU;

/// Fixed mechanical facts of a differential-drive robot with steppers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geometry {
    /// Wheel diameter `d_w`.
    pub wheel_diameter_mm: f32,
    /// Distance between the wheel contact points, `W_T`.
    pub axle_mm: f32,
    /// Steps per wheel revolution.
    pub steps_per_rev: u32,
}

impl Geometry {
    /// The e-puck as the paper's Table 1 gives it: 40 mm wheels, 54 mm track,
    /// 1000 steps per revolution. The emulator uses it, to compare with the paper.
    pub const EPUCK: Self = Self {
        wheel_diameter_mm: 40.0,
        axle_mm: 54.0,
        steps_per_rev: 1000,
    };

    /// The e-puck as built: wheels of about 41 mm, about 53 mm apart, 1000
    /// steps per revolution ("Mechanics of the e-puck", e-puck.org; the
    /// e-puck2 has the same motors and wheels). Real robots use it.
    pub const EPUCK_AS_BUILT: Self = Self {
        wheel_diameter_mm: 41.0,
        axle_mm: 53.0,
        steps_per_rev: 1000,
    };

    /// Wheel rotation of one step, `β`, in radians.
    pub const fn step_rad(&self) -> f32 {
        TAU / self.steps_per_rev as f32
    }

    /// Distance a wheel rolls in one step (Table 1 rounds it to 0.13 mm).
    pub const fn step_mm(&self) -> f32 {
        self.step_rad() * self.wheel_diameter_mm * 0.5
    }

    /// Change of heading when one wheel steps and the other does not.
    pub(crate) const fn heading_per_step_rad(&self) -> f32 {
        self.step_mm() / self.axle_mm
    }
}

impl Default for Geometry {
    fn default() -> Self {
        Self::EPUCK
    }
}
