//! Feeding the true pose back to the robot during a run, so that odometry
//! drift stops accumulating (`ground_truth.correct = true`).
//!
//! A true pose arrives late (the tracker's latency), and a correction sent
//! to the robot arrives later still: setting odometry to the true pose as
//! seen would put the robot back where it was. Instead the offset between
//! truth and odometry *at the capture time* is taken over a window (its
//! median, so one outlier moves nothing), capped, and sent as an offset
//! (`ShiftPose`) that the robot adds to its odometry wherever it is when the
//! offset lands, so the uplink's delay need not be guessed.
//!
//! A correction changes odometry, so offsets measured against odometry from
//! before it landed are stale: applied again they double it (with a tracker
//! latency longer than the period, the loop diverges). After each correction
//! the corrector is blind until the robot has acknowledged it, and then takes
//! only true poses captured, and odometry received, after that. One the
//! robot does not acknowledge stops correction for the run: its frame may
//! still be resent and land, and the next offset would double it.
//!
//! A tracker that disagrees with odometry by more than [`DISAGREE_MM`] or
//! [`DISAGREE_RAD`] (flipped axes, metres, the wrong tag, a heading off by
//! π) is not followed: correction stops for the run and says why.
//! Pure: fed poses and times.

use hilare_protocol::Pose;

/// Least position offset worth a correction: below it, the tracker's noise dominates.
pub const MIN_OFFSET_MM: f64 = 0.3;

/// Least heading offset worth a correction.
pub const MIN_OFFSET_RAD: f64 = 0.002;

/// True poses a window needs before its median is trusted.
pub const MIN_POSES: usize = 5;

/// Offsets kept in one window (beyond it, the newest are not taken).
const MAX_WINDOW: usize = 4096;

/// A median offset this large is not drift but a tracker that sees something else.
pub const DISAGREE_MM: f64 = 100.0;

/// Likewise for the heading.
pub const DISAGREE_RAD: f64 = 0.5;

/// After a correction is acknowledged, odometry received this much later
/// still may predate it (the acknowledgement and the telemetry take different
/// paths through the daemon).
pub const SETTLE_NS: u64 = 20_000_000;

/// How the corrector behaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectorConfig {
    /// At most one correction this often.
    pub period_ns: u64,
    /// Largest position change of one correction, mm.
    pub max_mm: f64,
    /// Largest heading change of one correction, rad.
    pub max_rad: f64,
}

impl Default for CorrectorConfig {
    fn default() -> Self {
        Self {
            period_ns: 1_000_000_000,
            max_mm: 20.0,
            max_rad: 0.1,
        }
    }
}

/// An offset to add to the robot's odometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shift {
    /// Added to x, mm.
    pub dx_mm: f32,
    /// Added to y, mm.
    pub dy_mm: f32,
    /// Added to the heading, rad.
    pub dtheta_rad: f32,
}

/// What the corrector decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Add this offset to the robot's odometry, wherever it is when it lands.
    Shift(Shift),
    /// Truth and odometry disagree too much to be drift: correction stops for this run.
    Stop(String),
}

/// Collects truth − odometry offsets and says when, and how, to correct.
#[derive(Debug, Clone)]
pub struct Corrector {
    config: CorrectorConfig,
    last_ns: Option<u64>,
    offsets: Vec<(f64, f64, f64)>,
    /// A correction was sent and not yet acknowledged: nothing measured now counts.
    in_flight: bool,
    /// Poses captured, and odometry received, before this do not count.
    blind_until_ns: u64,
    stopped: bool,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

impl Corrector {
    /// A corrector so configured.
    pub fn new(config: CorrectorConfig) -> Self {
        Self {
            config: CorrectorConfig {
                period_ns: config.period_ns.max(1),
                ..config
            },
            last_ns: None,
            offsets: Vec::new(),
            in_flight: false,
            blind_until_ns: 0,
            stopped: false,
        }
    }

    /// Whether odometry received at `odom_from_ns` (the earlier of the two
    /// samples a pose is compared with) may show the last correction.
    pub fn sees(&self, odom_from_ns: u64) -> bool {
        !self.stopped && !self.in_flight && odom_from_ns >= self.blind_until_ns
    }

    /// A true pose and odometry at the same instant, the odometry
    /// interpolated from samples received at `odom_from_ns` and later.
    pub fn observe(&mut self, truth: Pose, odom: Pose, odom_from_ns: u64) {
        if !self.sees(odom_from_ns) || self.offsets.len() >= MAX_WINDOW {
            return;
        }
        self.offsets.push((
            (truth.x_mm - odom.x_mm) as f64,
            (truth.y_mm - odom.y_mm) as f64,
            hilare_firmware_link::control::wrap_angle(truth.theta_rad - odom.theta_rad) as f64,
        ));
    }

    /// A new run: forget the window, and correct again if the last run stopped it.
    pub fn reset(&mut self) {
        self.offsets.clear();
        self.stopped = false;
    }

    /// The correction sent last reached the robot (`ok`) or not, at `now_ns`;
    /// if not, correction stops for this run and this says why.
    pub fn applied(&mut self, ok: bool, now_ns: u64) -> Option<String> {
        self.in_flight = false;
        self.blind_until_ns = now_ns.saturating_add(SETTLE_NS);
        self.offsets.clear();
        if ok || self.stopped {
            return None;
        }
        // A request that timed out is still resent, and may land any time:
        // an offset sent after it would then be applied twice. The daemon
        // does not tell a timeout from the failures after which nothing can
        // land (refused, never sent, the link reset), so it takes the safe side.
        self.stopped = true;
        Some(
            "a ground-truth correction was not acknowledged by the robot: correction stopped for this run, so that a late one is not applied twice"
                .into(),
        )
    }

    /// Whether correction stopped for this run (truth and odometry disagree, or a correction failed).
    #[cfg(test)]
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// What to do now, if a period has passed and the window holds enough poses.
    pub fn poll(&mut self, now_ns: u64) -> Option<Decision> {
        let due = self
            .last_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= self.config.period_ns);
        if !due || self.stopped || self.in_flight || self.offsets.len() < MIN_POSES {
            return None;
        }
        let col = |k: usize| {
            let mut v: Vec<f64> = self.offsets.iter().map(|o| [o.0, o.1, o.2][k]).collect();
            median(&mut v)
        };
        let (dx, dy, dth) = (col(0), col(1), col(2));
        let n = self.offsets.len();
        self.offsets.clear();
        self.last_ns = Some(now_ns);
        if dx.hypot(dy) > DISAGREE_MM || dth.abs() > DISAGREE_RAD {
            self.stopped = true;
            return Some(Decision::Stop(format!(
                "ground truth disagrees with odometry by ({dx:.0}, {dy:.0}) mm and {dth:.2} rad (median of {n} poses), more than drift ({DISAGREE_MM} mm, {DISAGREE_RAD} rad): correction stopped for this run; check the tracker's frame, units and tag"
            )));
        }
        if dx.hypot(dy) < MIN_OFFSET_MM && dth.abs() < MIN_OFFSET_RAD {
            return None;
        }
        let d = dx.hypot(dy);
        let k = if d > self.config.max_mm {
            self.config.max_mm / d
        } else {
            1.0
        };
        let dth = dth.clamp(-self.config.max_rad, self.config.max_rad);
        self.in_flight = true;
        Some(Decision::Shift(Shift {
            dx_mm: (dx * k) as f32,
            dy_mm: (dy * k) as f32,
            dtheta_rad: dth as f32,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn corrector() -> Corrector {
        Corrector::new(CorrectorConfig {
            period_ns: S,
            ..CorrectorConfig::default()
        })
    }

    fn shift(d: Option<Decision>) -> Shift {
        match d {
            Some(Decision::Shift(s)) => s,
            other => panic!("expected a correction, got {other:?}"),
        }
    }

    #[test]
    fn the_median_offset_is_sent() {
        let mut c = corrector();
        // Truth is 5 mm left of odometry, with ±1 mm of tracker noise and one wild pose.
        for (i, noise) in [1.0f32, -1.0, 0.5, -0.5, 0.0, 60.0].into_iter().enumerate() {
            let odom = Pose::new(i as f32 * 4.0, 0.0, 0.0);
            c.observe(Pose::new(odom.x_mm, 5.0 + noise, 0.0), odom, 0);
        }
        let d = shift(c.poll(10 * S));
        assert!(d.dx_mm.abs() < 1e-3, "{d:?}");
        assert!(
            (d.dy_mm - 5.25).abs() < 1e-3,
            "the median, not the mean: {d:?}"
        );
        // Until the robot acknowledges it, nothing measured counts.
        for _ in 0..10 {
            c.observe(Pose::new(0.0, 9.0, 0.0), Pose::default(), 11 * S);
        }
        assert_eq!(c.poll(12 * S), None, "in flight");
        assert_eq!(c.applied(true, 12 * S), None);
        // Odometry from before the acknowledgement (and its settling) is stale.
        for _ in 0..10 {
            c.observe(Pose::new(0.0, 9.0, 0.0), Pose::default(), 12 * S);
        }
        assert_eq!(c.poll(13 * S), None, "stale odometry");
        for _ in 0..MIN_POSES {
            c.observe(
                Pose::new(0.0, 9.0, 0.0),
                Pose::default(),
                12 * S + SETTLE_NS,
            );
        }
        assert!(c.poll(13 * S).is_some());
    }

    #[test]
    fn a_correction_not_acknowledged_stops_correction_for_the_run() {
        let mut c = corrector();
        for _ in 0..MIN_POSES {
            c.observe(Pose::new(0.0, 9.0, 0.0), Pose::default(), 0);
        }
        shift(c.poll(S));
        let why = c.applied(false, S).expect("it says why");
        assert!(why.contains("correction stopped"), "{why}");
        assert!(c.stopped());
        for t in 2..10 {
            c.observe(Pose::new(0.0, 9.0, 0.0), Pose::default(), t * S);
            assert_eq!(c.poll(t * S), None, "not for the rest of the run");
        }
        c.reset();
        for _ in 0..MIN_POSES {
            c.observe(Pose::new(0.0, 9.0, 0.0), Pose::default(), 10 * S);
        }
        assert!(c.poll(11 * S).is_some(), "a new run");
        assert_eq!(c.applied(true, 11 * S), None);
    }

    #[test]
    fn a_negligible_offset_too_few_poses_or_none_sends_nothing() {
        let mut c = corrector();
        assert_eq!(c.poll(S), None, "nothing observed");
        for _ in 0..MIN_POSES - 1 {
            c.observe(Pose::new(0.0, 10.0, 0.0), Pose::default(), 0);
        }
        assert_eq!(c.poll(S), None, "one pose is not a window");
        for _ in 0..MIN_POSES {
            c.observe(Pose::new(0.1, 0.1, 0.0), Pose::default(), 0);
        }
        assert_eq!(c.poll(3 * S), None, "within the tracker's noise");
    }

    #[test]
    fn one_correction_moves_odometry_at_most_the_cap() {
        let mut c = corrector();
        for _ in 0..MIN_POSES {
            c.observe(Pose::new(60.0, 80.0, 0.3), Pose::default(), 0);
        }
        let d = shift(c.poll(S));
        assert!(
            (d.dx_mm - 12.0).abs() < 1e-3 && (d.dy_mm - 16.0).abs() < 1e-3,
            "{d:?}"
        );
        assert!((d.dtheta_rad - 0.1).abs() < 1e-6, "{d:?}");
    }

    #[test]
    fn a_tracker_that_sees_something_else_stops_correction_for_the_run() {
        // Flipped y, metres for millimetres, a heading off by π.
        for seen in [
            Pose::new(200.0, -200.0, 0.0),
            Pose::new(0.2, 0.2, 0.0),
            Pose::new(200.0, 200.0, 3.1),
        ] {
            let mut c = corrector();
            for _ in 0..MIN_POSES {
                c.observe(seen, Pose::new(200.0, 200.0, 0.0), 0);
            }
            let Some(Decision::Stop(why)) = c.poll(S) else {
                panic!("{seen:?} followed")
            };
            assert!(why.contains("correction stopped"), "{why}");
            assert!(c.stopped());
            for _ in 0..MIN_POSES {
                c.observe(
                    Pose::new(200.0, 201.0, 0.0),
                    Pose::new(200.0, 200.0, 0.0),
                    0,
                );
            }
            assert_eq!(c.poll(5 * S), None, "for the rest of the run");
            c.reset();
            for _ in 0..MIN_POSES {
                c.observe(
                    Pose::new(200.0, 201.0, 0.0),
                    Pose::new(200.0, 200.0, 0.0),
                    0,
                );
            }
            assert!(c.poll(9 * S).is_some(), "a new run");
        }
    }
}
