//! The controller of section 2, one function per stage of Fig 4.
//!
//! Units are millimetres, seconds and radians throughout.

use core::f32::consts::PI;

use hilare_protocol::{ControllerParams, MotorLimit, Pose, Waypoint};

use crate::geometry::Geometry;

/// Posture error of Eq 5 in the robot's own frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PostureError {
    /// Error along the heading, `x_e`.
    pub x_e_mm: f32,
    /// Error to the left of the heading, `y_e`.
    pub y_e_mm: f32,
    /// Bearing of the waypoint relative to the heading, `θ_e`, in (−π, π].
    pub theta_e_rad: f32,
}

impl PostureError {
    /// Euclidean distance to the waypoint, the left side of Eq 8.
    pub(crate) fn distance_mm(&self) -> f32 {
        libm::hypotf(self.x_e_mm, self.y_e_mm)
    }
}

/// Wraps an angle into (−π, π].
pub fn wrap_angle(theta_rad: f32) -> f32 {
    // Nearly every call is already in range or one turn out; skip the division.
    if theta_rad > -PI && theta_rad <= PI {
        return theta_rad;
    }
    if theta_rad > PI && theta_rad <= 3.0 * PI {
        return theta_rad - 2.0 * PI;
    }
    if theta_rad > -3.0 * PI && theta_rad <= -PI {
        return theta_rad + 2.0 * PI;
    }
    let mut t = libm::remainderf(theta_rad, 2.0 * PI);
    if t <= -PI {
        t += 2.0 * PI;
    }
    t
}

/// Eq 5–6: the posture error of `pose` with respect to `target`.
///
/// The waypoint's heading `θ_wk` is the bearing from the robot to it, taken
/// with `atan2` so that every quadrant is right (Eq 6 prints `tan⁻¹`), and
/// the difference is wrapped so the robot never turns the long way round.
pub fn posture_error(pose: &Pose, target: &Waypoint) -> PostureError {
    let dx = target.x_mm - pose.x_mm;
    let dy = target.y_mm - pose.y_mm;
    let (s, c) = libm::sincosf(pose.theta_rad);
    let theta_wk = libm::atan2f(dy, dx);
    PostureError {
        x_e_mm: c * dx + s * dy,
        y_e_mm: -s * dx + c * dy,
        theta_e_rad: wrap_angle(theta_wk - pose.theta_rad),
    }
}

/// Eq 7: Kanayama's tracking law, giving the control velocities `(v_c, ω_c)`.
///
/// When the waypoint lies behind the robot (`cos θ_e < 0`), `sin θ_e` is
/// replaced by ±1: the law as printed gives ω = 0 for a waypoint dead behind
/// and the robot, with v clamped at v_min = 0, would stand still for ever.
#[cfg(test)]
pub(crate) fn kanayama(err: &PostureError, params: &ControllerParams) -> (f32, f32) {
    kanayama_with_v_r(err, params, params.v_r_mm_s)
}

/// Eq 7 with the reference velocity given explicitly (used by the final approach).
pub(crate) fn kanayama_with_v_r(
    err: &PostureError,
    params: &ControllerParams,
    v_r: f32,
) -> (f32, f32) {
    let (sin_e, cos_e) = libm::sincosf(err.theta_e_rad);
    let heading_term = if cos_e < 0.0 {
        if sin_e < 0.0 {
            -1.0
        } else {
            1.0
        }
    } else {
        sin_e
    };
    let v_c = v_r * cos_e + params.k1 * err.x_e_mm;
    let omega_c =
        params.omega_r_rad_s + params.k2 * v_r * err.y_e_mm + params.k3 * v_r * heading_term;
    (v_c, omega_c)
}

/// Eq 8: whether the robot is within the transition distance of its waypoint.
pub(crate) fn waypoint_reached(err: &PostureError, d_t_mm: f32) -> bool {
    err.distance_mm() <= d_t_mm
}

/// Eq 11: `α(m, n)` is 1 when `m > n`, else 0.
pub(crate) fn alpha(m: f32, n: f32) -> f32 {
    if m > n {
        1.0
    } else {
        0.0
    }
}

/// Eq 14: `γ(ω)` is −1 for negative ω, else 1.
pub(crate) fn gamma(omega: f32) -> f32 {
    if omega < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// Eq 15: the linear velocity within `[v_min, v_max]`.
///
/// Eq 15 is a clamp written as a sum of terms that cancel; evaluated as
/// printed in `f32` it loses precision when `v_c` is large, so it is computed
/// as the clamp it equals (the tests check that the two agree).
pub(crate) fn limit_linear(v_c: f32, params: &ControllerParams) -> f32 {
    let (v_max, v_min) = (params.v_max_mm_s, params.v_min_mm_s);
    if v_c > v_max {
        v_max
    } else if v_c < v_min {
        v_min
    } else {
        v_c
    }
}

/// Eq 16: the angular velocity with |ω| within `[ω_min, ω_max]`, sign kept by γ.
///
/// With the paper's gains in millimetres `|ω_c|` reaches thousands of rad/s,
/// where the printed sum `… + ω_max + |ω_c| − … − |ω_c|` rounds `ω_max` to the
/// `f32` spacing of `|ω_c|` (about 10⁻⁴ rad/s, so a limit that is not quite
/// the limit); the equivalent clamp is exact.
pub(crate) fn limit_angular(omega_c: f32, params: &ControllerParams) -> f32 {
    let (w_max, w_min) = (params.omega_max_rad_s, params.omega_min_rad_s);
    let m = libm::fabsf(omega_c);
    let limited = if m > w_max {
        w_max
    } else if m < w_min {
        w_min
    } else {
        m
    };
    gamma(omega_c) * limited
}

/// Eq 9–16: the user-defined limits on both velocities.
pub(crate) fn user_limits(v_c: f32, omega_c: f32, params: &ControllerParams) -> (f32, f32) {
    (limit_linear(v_c, params), limit_angular(omega_c, params))
}

/// Eq 17: the largest linear velocity the motors allow, `a = d_w·ω_max/2`.
pub fn motor_linear_limit_mm_s(geometry: &Geometry, params: &ControllerParams) -> f32 {
    geometry.wheel_diameter_mm * params.wheel_omega_max_rad_s * 0.5
}

/// Eq 22–24: velocities that keep both wheels within the motors' limit `a`.
///
/// [`MotorLimit::Scale`] divides both by `(|v| + |W_T·ω/2|)/a` when that
/// exceeds 1, which is what Eq 24 does for ω and what Eq 23 means for v.
/// [`MotorLimit::PaperPrinted`] evaluates Eq 23 as printed (`− v_max`).
pub(crate) fn motor_limit(
    v_im: f32,
    omega_im: f32,
    a_mm_s: f32,
    axle_mm: f32,
    mode: MotorLimit,
    v_max_mm_s: f32,
) -> (f32, f32) {
    let demand = libm::fabsf(v_im) + libm::fabsf(axle_mm * omega_im * 0.5);
    let over = alpha(demand, a_mm_s);
    if over == 0.0 {
        return (v_im, omega_im);
    }
    let scale = a_mm_s / demand;
    let w = libm::fabsf(omega_im);
    let omega = gamma(omega_im) * (over * (w * scale - w) + w);
    let v = match mode {
        MotorLimit::Scale => over * (v_im * scale - v_im) + v_im,
        MotorLimit::PaperPrinted => over * (v_im * scale - v_max_mm_s) + v_im,
    };
    (v, omega)
}

/// Eq 4: wheel angular velocities `(ω_1, ω_2)` = (right, left) for `(v, ω)`.
pub(crate) fn wheel_speeds(v_mm_s: f32, omega_rad_s: f32, geometry: &Geometry) -> (f32, f32) {
    let d = geometry.wheel_diameter_mm;
    let w = geometry.axle_mm;
    (
        (2.0 * v_mm_s + w * omega_rad_s) / d,
        (2.0 * v_mm_s - w * omega_rad_s) / d,
    )
}

/// Eq 3: robot velocities `(v, ω)` from wheel speeds (right, left).
#[cfg(test)]
pub(crate) fn body_velocity(omega_right: f32, omega_left: f32, geometry: &Geometry) -> (f32, f32) {
    let d = geometry.wheel_diameter_mm;
    let w = geometry.axle_mm;
    (
        d * (omega_right + omega_left) / 4.0,
        d * (omega_right - omega_left) / (2.0 * w),
    )
}

/// The whole chain of Fig 4 from error to final command: Eq 7, 9–16, 17–24.
pub fn command(
    err: &PostureError,
    v_r_mm_s: f32,
    params: &ControllerParams,
    geometry: &Geometry,
) -> (f32, f32) {
    let (v_c, omega_c) = kanayama_with_v_r(err, params, v_r_mm_s);
    let (v_im, omega_im) = user_limits(v_c, omega_c, params);
    motor_limit(
        v_im,
        omega_im,
        motor_linear_limit_mm_s(geometry, params),
        geometry.axle_mm,
        params.motor_limit,
        params.v_max_mm_s,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: ControllerParams = ControllerParams::PAPER;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn posture_error_is_eq5_in_robot_frame() {
        // Robot at origin facing +Y; a waypoint at (10, 0) is 10 mm to its right.
        let e = posture_error(&Pose::new(0.0, 0.0, PI / 2.0), &Waypoint::new(10.0, 0.0));
        assert!(close(e.x_e_mm, 0.0, 1e-4), "{e:?}");
        assert!(close(e.y_e_mm, -10.0, 1e-4), "{e:?}");
        assert!(close(e.theta_e_rad, -PI / 2.0, 1e-5), "{e:?}");
        // Straight ahead.
        let e = posture_error(&Pose::new(100.0, 50.0, 0.0), &Waypoint::new(130.0, 50.0));
        assert!(close(e.x_e_mm, 30.0, 1e-4) && close(e.y_e_mm, 0.0, 1e-4));
        assert!(close(e.distance_mm(), 30.0, 1e-4));
    }

    #[test]
    fn eq6_uses_atan2_in_every_quadrant_and_wraps() {
        // Waypoint behind and to the left: tan⁻¹ alone would give +45°, atan2 gives −135°.
        let e = posture_error(&Pose::new(0.0, 0.0, 0.0), &Waypoint::new(-10.0, -10.0));
        assert!(close(e.theta_e_rad, -3.0 * PI / 4.0, 1e-5), "{e:?}");
        // Heading 170°, waypoint at bearing −170°: the error is +20°, not −340°.
        let th = 170f32.to_radians();
        let target = Waypoint::new(
            (-170f32).to_radians().cos() * 50.0,
            (-170f32).to_radians().sin() * 50.0,
        );
        let e = posture_error(&Pose::new(0.0, 0.0, th), &target);
        assert!(close(e.theta_e_rad, 20f32.to_radians(), 1e-4), "{e:?}");
    }

    #[test]
    fn wrap_angle_range() {
        for k in -20..=20 {
            let t = k as f32 * 0.7;
            let w = wrap_angle(t);
            assert!(w > -PI - 1e-6 && w <= PI + 1e-6, "{t} -> {w}");
            assert!(close(w.sin(), t.sin(), 1e-4) && close(w.cos(), t.cos(), 1e-4));
        }
    }

    #[test]
    fn kanayama_matches_eq7() {
        let e = PostureError {
            x_e_mm: 100.0,
            y_e_mm: 2.0,
            theta_e_rad: 0.3,
        };
        let (v, w) = kanayama(&e, &P);
        assert!(close(v, 40.0 * 0.3f32.cos() + 0.0247 * 100.0, 1e-4));
        assert!(close(
            w,
            2.9671 * 40.0 * 2.0 + 0.552 * 40.0 * 0.3f32.sin(),
            1e-3
        ));
    }

    #[test]
    fn kanayama_turns_for_a_waypoint_dead_behind() {
        let e = posture_error(&Pose::new(0.0, 0.0, 0.0), &Waypoint::new(-100.0, 0.0));
        let (v, w) = kanayama(&e, &P);
        assert!(v < 0.0, "drives backwards before limits: {v}");
        assert!(w.abs() > 1.0, "must turn: {w}");
    }

    #[test]
    fn eq8_switching_at_d_t() {
        let at = |d: f32| PostureError {
            x_e_mm: d * 0.6,
            y_e_mm: d * 0.8,
            theta_e_rad: 0.9,
        };
        assert!(waypoint_reached(&at(26.9), 27.0));
        let exactly = PostureError {
            x_e_mm: 27.0,
            y_e_mm: 0.0,
            theta_e_rad: 0.0,
        };
        assert!(waypoint_reached(&exactly, 27.0));
        assert!(!waypoint_reached(&at(27.1), 27.0));
    }

    /// Eq 15 exactly as printed.
    fn eq15(v_c: f32, p: &ControllerParams) -> f32 {
        let (v_max, v_min) = (p.v_max_mm_s, p.v_min_mm_s);
        alpha(v_max, v_c) * (v_c - v_max) + v_max + alpha(v_c, v_min) * (v_c - v_min) + v_min - v_c
    }

    /// Eq 16 exactly as printed.
    fn eq16(w_c: f32, p: &ControllerParams) -> f32 {
        let (w_max, w_min) = (p.omega_max_rad_s, p.omega_min_rad_s);
        let m = w_c.abs();
        gamma(w_c)
            * (alpha(w_max, m) * (m - w_max) + w_max + alpha(m, w_min) * (m - w_min) + w_min - m)
    }

    #[test]
    fn eq15_16_are_clamps() {
        let mut p = P;
        p.v_min_mm_s = 5.0;
        p.omega_min_rad_s = 0.1;
        for &(vc, want) in &[
            (100.0, 41.0),
            (20.0, 20.0),
            (-3.0, 5.0),
            (41.0, 41.0),
            (5.0, 5.0),
        ] {
            assert!(close(limit_linear(vc, &p), want, 1e-5), "{vc}");
            assert!(close(eq15(vc, &p), want, 1e-5), "printed Eq 15 at {vc}");
        }
        for &(wc, want) in &[
            (5.0, 0.747),
            (-5.0, -0.747),
            (0.3, 0.3),
            (-0.3, -0.3),
            (0.05, 0.1),
            (-0.05, -0.1),
        ] {
            assert!(close(limit_angular(wc, &p), want, 1e-6), "{wc}");
            assert!(close(eq16(wc, &p), want, 1e-6), "printed Eq 16 at {wc}");
        }
    }

    #[test]
    fn printed_eq16_cancels_badly_in_f32_for_large_omega() {
        // k2·v_r·y_e with the paper's gains in mm: 2.9671·40·100 ≈ 11868 rad/s.
        let wc = 11_868.4;
        assert_eq!(limit_angular(wc, &P), 0.747);
        let printed = eq16(wc, &P);
        assert!((printed - 0.747).abs() > 1e-5, "{printed}");
        assert!(
            printed > 0.747,
            "the printed form exceeds the user's limit: {printed}"
        );
    }

    #[test]
    fn motor_limit_scales_both_and_keeps_curvature() {
        let a = motor_linear_limit_mm_s(&Geometry::EPUCK, &P);
        assert!(close(a, 125.66, 0.01), "a = {a}");
        let (v, w) = motor_limit(100.0, 2.0, a, 54.0, MotorLimit::Scale, 41.0);
        assert!(close(v.abs() + (54.0 * w / 2.0).abs(), a, 1e-3), "{v} {w}");
        assert!(close(w / v, 2.0 / 100.0, 1e-6));
        // Within the limit nothing changes.
        assert_eq!(
            motor_limit(40.0, 0.5, a, 54.0, MotorLimit::Scale, 41.0),
            (40.0, 0.5)
        );
        // Eq 23 as printed subtracts v_max instead: a different, wrong v.
        let (vp, wp) = motor_limit(100.0, 2.0, a, 54.0, MotorLimit::PaperPrinted, 41.0);
        assert!(close(wp, w, 1e-6));
        assert!(close(vp, 100.0 * a / 154.0 - 41.0 + 100.0, 1e-3), "{vp}");
        assert!(vp.abs() + (54.0 * wp / 2.0).abs() > a);
    }

    #[test]
    fn wheel_speeds_invert_body_velocity() {
        let g = Geometry::EPUCK;
        let (r, l) = wheel_speeds(40.0, 0.5, &g);
        assert!(close(r, (80.0 + 27.0) / 40.0, 1e-5) && close(l, (80.0 - 27.0) / 40.0, 1e-5));
        let (v, w) = body_velocity(r, l, &g);
        assert!(close(v, 40.0, 1e-4) && close(w, 0.5, 1e-5));
        // Turning in place: wheels opposite.
        let (r, l) = wheel_speeds(0.0, 0.7, &g);
        assert!(close(r, -l, 1e-6) && r > 0.0);
    }
}
