//! Position estimation, Eq 30–31, from the steps the wheels actually took.
//!
//! The heading is a function of the step counters alone,
//! `θ = θ₀ + (n_R − n_L)·β·r/W_T`, so it never drifts by rounding however
//! long the robot runs. Position integrates each tick's arc with the heading
//! at its midpoint, which is exact for straight lines and turns in place.

use hilare_protocol::Pose;

use crate::control::wrap_angle;
use crate::geometry::Geometry;
use crate::stepgen::WheelSteps;

/// Dead-reckoned pose and wheel step counters.
#[derive(Clone, Copy, Debug)]
pub struct Odometry {
    x_mm: f32,
    y_mm: f32,
    theta0_rad: f32,
    diff0: i32,
    steps_left: i32,
    steps_right: i32,
    half_step_mm: f32,
    heading_per_step_rad: f32,
    cycle_ds_mm: f32,
    cycle_ddiff: i32,
}

impl Odometry {
    /// Odometry at `pose` with counters at zero.
    #[cfg(test)]
    pub(crate) fn new(geometry: &Geometry, pose: Pose) -> Self {
        let mut o = Self::at_origin(geometry);
        o.set_pose(pose);
        o
    }

    /// Odometry at the origin heading along X, usable in a `static`.
    pub(crate) const fn at_origin(geometry: &Geometry) -> Self {
        Self {
            x_mm: 0.0,
            y_mm: 0.0,
            theta0_rad: 0.0,
            diff0: 0,
            steps_left: 0,
            steps_right: 0,
            half_step_mm: geometry.step_mm() * 0.5,
            heading_per_step_rad: geometry.heading_per_step_rad(),
            cycle_ds_mm: 0.0,
            cycle_ddiff: 0,
        }
    }

    /// Uses `geometry` for the steps to come; the pose reached so far stays.
    pub(crate) fn set_geometry(&mut self, geometry: &Geometry) {
        let pose = self.pose();
        self.half_step_mm = geometry.step_mm() * 0.5;
        self.heading_per_step_rad = geometry.heading_per_step_rad();
        // The heading is counted from the steps since the last pose set, so
        // the pose is set again: past steps keep the old scale.
        self.set_pose(pose);
    }

    /// Places the robot at a known pose; the step counters keep counting.
    pub(crate) fn set_pose(&mut self, pose: Pose) {
        self.x_mm = pose.x_mm;
        self.y_mm = pose.y_mm;
        self.theta0_rad = wrap_angle(pose.theta_rad);
        self.diff0 = self.steps_right.wrapping_sub(self.steps_left);
    }

    /// Heading in (−π, π].
    pub(crate) fn theta_rad(&self) -> f32 {
        wrap_angle(self.unwrapped_theta_rad())
    }

    fn unwrapped_theta_rad(&self) -> f32 {
        let diff = self
            .steps_right
            .wrapping_sub(self.steps_left)
            .wrapping_sub(self.diff0);
        self.theta0_rad + diff as f32 * self.heading_per_step_rad
    }

    /// The current pose estimate.
    pub(crate) fn pose(&self) -> Pose {
        Pose::new(self.x_mm, self.y_mm, self.theta_rad())
    }

    /// Steps taken so far, left then right.
    pub fn steps(&self) -> (i32, i32) {
        (self.steps_left, self.steps_right)
    }

    /// Eq 31 for one tick in which the wheels took `steps`.
    pub(crate) fn apply(&mut self, steps: WheelSteps) {
        if steps.is_idle() {
            return;
        }
        let before = self.unwrapped_theta_rad();
        self.steps_left = self.steps_left.wrapping_add(steps.left as i32);
        self.steps_right = self.steps_right.wrapping_add(steps.right as i32);
        let ddiff = (steps.right - steps.left) as i32;
        self.cycle_ddiff += ddiff;
        let ds = (steps.left + steps.right) as f32 * self.half_step_mm;
        if ds != 0.0 {
            self.cycle_ds_mm += ds;
            let mid = before + ddiff as f32 * self.heading_per_step_rad * 0.5;
            let (s, c) = libm::sincosf(mid);
            self.x_mm += ds * c;
            self.y_mm += ds * s;
        }
    }

    /// Eq 30 averaged over a control cycle: measured `(v, ω)` since the last call.
    pub(crate) fn take_cycle_velocity(&mut self, period_s: f32) -> (f32, f32) {
        let v = self.cycle_ds_mm / period_s;
        let w = self.cycle_ddiff as f32 * self.heading_per_step_rad / period_s;
        self.cycle_ds_mm = 0.0;
        self.cycle_ddiff = 0;
        (v, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f32::consts::PI;

    #[test]
    fn straight_line() {
        let g = Geometry::EPUCK;
        let mut o = Odometry::new(&g, Pose::new(200.0, 200.0, 0.0));
        for _ in 0..1000 {
            o.apply(WheelSteps { left: 1, right: 1 });
        }
        let p = o.pose();
        // 1000 steps is one revolution: π·40 mm.
        assert!((p.x_mm - (200.0 + PI * 40.0)).abs() < 0.01, "{p:?}");
        assert!(
            (p.y_mm - 200.0).abs() < 1e-3 && p.theta_rad.abs() < 1e-6,
            "{p:?}"
        );
        assert_eq!(o.steps(), (1000, 1000));
    }

    #[test]
    fn a_new_geometry_scales_the_steps_to_come_and_keeps_the_pose() {
        let mut o = Odometry::new(&Geometry::EPUCK, Pose::new(0.0, 0.0, 0.0));
        for _ in 0..500 {
            o.apply(WheelSteps { left: -1, right: 1 });
        }
        let before = o.pose();
        o.set_geometry(&Geometry::EPUCK_AS_BUILT);
        assert_eq!(o.pose(), before, "nothing moves when the scale changes");
        // Half a turn in place with a 53 mm axle is 53π/2 mm per wheel.
        let g = Geometry::EPUCK_AS_BUILT;
        let n = (PI * g.axle_mm / 2.0 / g.step_mm()).round() as usize;
        for _ in 0..n {
            o.apply(WheelSteps { left: -1, right: 1 });
        }
        let turned = wrap_angle(o.pose().theta_rad - before.theta_rad);
        assert!((turned.abs() - PI).abs() < 2e-3, "{turned}");
        // And straight ahead, a revolution is π·41 mm.
        let p0 = o.pose();
        for _ in 0..1000 {
            o.apply(WheelSteps { left: 1, right: 1 });
        }
        let p1 = o.pose();
        let d = ((p1.x_mm - p0.x_mm).powi(2) + (p1.y_mm - p0.y_mm).powi(2)).sqrt();
        assert!((d - PI * 41.0).abs() < 0.01, "{d}");
    }

    #[test]
    fn rotation_in_place_keeps_position() {
        let g = Geometry::EPUCK;
        let mut o = Odometry::new(&g, Pose::new(10.0, -5.0, 0.0));
        // A full turn in place: each wheel rolls π·W_T = 54π mm, i.e. 1350 steps.
        for _ in 0..1350 {
            o.apply(WheelSteps { left: -1, right: 1 });
        }
        let p = o.pose();
        assert!(
            (p.x_mm - 10.0).abs() < 1e-4 && (p.y_mm + 5.0).abs() < 1e-4,
            "{p:?}"
        );
        assert!(wrap_angle(p.theta_rad).abs() < 1e-3, "{p:?}");
        // Half of that is half a turn.
        for _ in 0..675 {
            o.apply(WheelSteps { left: -1, right: 1 });
        }
        assert!((o.pose().theta_rad.abs() - PI).abs() < 1e-3);
    }

    #[test]
    fn one_wheel_arc_matches_geometry() {
        let g = Geometry::EPUCK;
        let mut o = Odometry::new(&g, Pose::new(0.0, 0.0, 0.0));
        // Right wheel only: pivot about the left wheel; a quarter turn needs 54·π/2 mm.
        let n = (54.0 * PI / 2.0 / g.step_mm()).round() as usize;
        for _ in 0..n {
            o.apply(WheelSteps { left: 0, right: 1 });
        }
        let p = o.pose();
        assert!((p.theta_rad - PI / 2.0).abs() < 2e-3, "{p:?}");
        // Centre moves on a circle of radius 27 about (0, 27).
        assert!(
            (p.x_mm - 27.0).abs() < 0.1 && (p.y_mm - 27.0).abs() < 0.1,
            "{p:?}"
        );
    }

    #[test]
    fn set_pose_rebases_heading() {
        let g = Geometry::EPUCK;
        let mut o = Odometry::new(&g, Pose::default());
        for _ in 0..100 {
            o.apply(WheelSteps { left: 0, right: 1 });
        }
        o.set_pose(Pose::new(1.0, 2.0, 0.5));
        let p = o.pose();
        assert_eq!((p.x_mm, p.y_mm), (1.0, 2.0));
        assert!((p.theta_rad - 0.5).abs() < 1e-6);
    }

    #[test]
    fn cycle_velocity() {
        let g = Geometry::EPUCK;
        let mut o = Odometry::new(&g, Pose::default());
        for _ in 0..5 {
            o.apply(WheelSteps { left: 1, right: 1 });
        }
        let (v, w) = o.take_cycle_velocity(0.005);
        assert!((v - 5.0 * g.step_mm() / 0.005).abs() < 1e-3 && w == 0.0);
        assert_eq!(o.take_cycle_velocity(0.005), (0.0, 0.0));
    }
}
