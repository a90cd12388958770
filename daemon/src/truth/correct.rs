//! Feeding the true pose back to the robot during a run, so that odometry
//! drift stops accumulating (`ground_truth.correct = true`).
//!
//! A true pose arrives late (the tracker's latency), and a pose set on the
//! robot arrives later still: setting odometry to the true pose as seen
//! would put the robot back where it was. Instead the offset between truth
//! and odometry *at the capture time* is averaged over a period (which also
//! averages the tracker's noise down), and applied to the newest odometry,
//! carried forward over its age at the speed the robot reported. Pure: fed
//! poses and times.

use hilare_protocol::Pose;

/// Least position offset worth a correction: below it, the tracker's noise dominates.
pub const MIN_OFFSET_MM: f64 = 0.3;

/// Averages truth − odometry offsets and says when to correct.
#[derive(Debug, Clone)]
pub struct Corrector {
    period_ns: u64,
    last_ns: Option<u64>,
    sum: (f64, f64, f64),
    n: u32,
}

/// Odometry as the daemon last saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatestOdometry {
    /// The pose.
    pub pose: Pose,
    /// Linear velocity, mm/s.
    pub v_mm_s: f32,
    /// Angular velocity, rad/s.
    pub omega_rad_s: f32,
    /// How long ago the pose held, plus the time a request takes to reach the robot, ns.
    pub age_ns: u64,
}

impl Corrector {
    /// At most one correction every `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        Self {
            period_ns: period_ns.max(1),
            last_ns: None,
            sum: (0.0, 0.0, 0.0),
            n: 0,
        }
    }

    /// A true pose and odometry at the same instant.
    pub fn observe(&mut self, truth: Pose, odom: Pose) {
        self.sum.0 += (truth.x_mm - odom.x_mm) as f64;
        self.sum.1 += (truth.y_mm - odom.y_mm) as f64;
        self.sum.2 +=
            hilare_firmware_link::control::wrap_angle(truth.theta_rad - odom.theta_rad) as f64;
        self.n += 1;
    }

    /// Forgets what was averaged (a run ended, or a correction was just applied).
    pub fn reset(&mut self) {
        self.sum = (0.0, 0.0, 0.0);
        self.n = 0;
    }

    /// The pose to set on the robot now, if a period has passed and the offset matters.
    pub fn poll(&mut self, now_ns: u64, latest: LatestOdometry) -> Option<Pose> {
        let due = self
            .last_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= self.period_ns);
        if !due || self.n == 0 {
            return None;
        }
        self.last_ns = Some(now_ns);
        let n = self.n as f64;
        let (dx, dy, dth) = (self.sum.0 / n, self.sum.1 / n, self.sum.2 / n);
        self.reset();
        if dx.hypot(dy) < MIN_OFFSET_MM && dth.abs() < 0.002 {
            return None;
        }
        // Where the robot's odometry will be when the correction lands.
        let dt = latest.age_ns as f64 * 1e-9;
        let th = latest.pose.theta_rad as f64 + 0.5 * latest.omega_rad_s as f64 * dt;
        let ahead = latest.v_mm_s as f64 * dt;
        let x = latest.pose.x_mm as f64 + ahead * th.cos() + dx;
        let y = latest.pose.y_mm as f64 + ahead * th.sin() + dy;
        let theta = latest.pose.theta_rad as f64 + latest.omega_rad_s as f64 * dt + dth;
        Some(Pose::new(
            x as f32,
            y as f32,
            hilare_firmware_link::control::wrap_angle(theta as f32),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn the_average_offset_is_applied_to_odometry_carried_forward() {
        let mut c = Corrector::new(S);
        // Truth is 5 mm left of odometry, with ±1 mm of tracker noise.
        for (i, noise) in [1.0f32, -1.0, 0.5, -0.5].into_iter().enumerate() {
            let odom = Pose::new(i as f32 * 4.0, 0.0, 0.0);
            c.observe(Pose::new(odom.x_mm, 5.0 + noise, 0.0), odom);
        }
        let latest = LatestOdometry {
            pose: Pose::new(100.0, 0.0, 0.0),
            v_mm_s: 40.0,
            omega_rad_s: 0.0,
            age_ns: S / 20,
        };
        let p = c.poll(10 * S, latest).expect("a correction");
        assert!(
            (p.x_mm - 102.0).abs() < 1e-3,
            "50 ms at 40 mm/s ahead: {p:?}"
        );
        assert!((p.y_mm - 5.0).abs() < 1e-3, "{p:?}");
        // Not again within the period, even with a new offset.
        c.observe(Pose::new(0.0, 9.0, 0.0), Pose::default());
        assert_eq!(c.poll(10 * S + S / 2, latest), None);
        assert!(c.poll(11 * S, latest).is_some());
    }

    #[test]
    fn a_negligible_offset_or_none_at_all_sends_nothing() {
        let mut c = Corrector::new(S);
        let latest = LatestOdometry {
            pose: Pose::default(),
            v_mm_s: 0.0,
            omega_rad_s: 0.0,
            age_ns: 0,
        };
        assert_eq!(c.poll(S, latest), None, "nothing observed");
        c.observe(Pose::new(0.1, 0.1, 0.0), Pose::default());
        assert_eq!(c.poll(3 * S, latest), None, "within the tracker's noise");
    }
}
