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
//!
//! Nor is one whose corrections add up to more than slip explains. Each
//! correction is capped, but a tracker that keeps reporting the robot 90 mm
//! beside odometry gets its 20 mm every period, for ever; that is not drift.
//! The sum of a run's corrections (the norm of the net position offset, and
//! the net heading offset) may reach at most a constant (the robot's
//! placement at the start) plus a fraction of the distance the wheels have
//! travelled (slip): [`CorrectorConfig::budget_mm`] +
//! [`CorrectorConfig::budget_mm_per_m`] × metres, likewise in rad. The
//! budget is checked before each correction, against the distance so far,
//! so corrections cannot run ahead of the travel either: a correction that
//! would take the net offset beyond it is not sent, and correction stops for
//! the run, saying why. What a run's corrections did is in its record
//! ([`CorrectionApplied`]).
//! Pure: fed poses and times.

use hilare_protocol::Pose;
use serde::Serialize;
use utoipa::ToSchema;

/// Least position offset worth a correction: below it, the tracker's noise dominates.
pub(crate) const MIN_OFFSET_MM: f64 = 0.3;

/// Least heading offset worth a correction.
pub(crate) const MIN_OFFSET_RAD: f64 = 0.002;

/// True poses a window needs before its median is trusted.
pub(crate) const MIN_POSES: usize = 5;

/// Offsets kept in one window (beyond it, the newest are not taken).
const MAX_WINDOW: usize = 4096;

/// A median offset this large is not drift but a tracker that sees something else.
pub(crate) const DISAGREE_MM: f64 = 100.0;

/// Likewise for the heading.
pub(crate) const DISAGREE_RAD: f64 = 0.5;

/// After a correction is acknowledged, odometry received this much later, on
/// the daemon's clock, still may predate it (the acknowledgement and the
/// telemetry take different paths through the daemon).
pub(crate) const SETTLE_NS: u64 = 20_000_000;

/// How the corrector behaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectorConfig {
    /// At most one correction this often.
    pub period_ns: u64,
    /// Largest position change of one correction, mm.
    pub max_mm: f64,
    /// Largest heading change of one correction, rad.
    pub max_rad: f64,
    /// Largest net position offset of a run's corrections before the robot has moved, mm.
    pub budget_mm: f64,
    /// What the net position offset may grow by a metre the wheels travel, mm.
    pub budget_mm_per_m: f64,
    /// Largest net heading offset of a run's corrections before the robot has moved, rad.
    pub budget_rad: f64,
    /// What the net heading offset may grow by a metre the wheels travel, rad.
    pub budget_rad_per_m: f64,
}

impl Default for CorrectorConfig {
    fn default() -> Self {
        Self {
            period_ns: 1_000_000_000,
            max_mm: 20.0,
            max_rad: 0.1,
            budget_mm: DEFAULT_BUDGET_MM,
            budget_mm_per_m: DEFAULT_BUDGET_MM_PER_M,
            budget_rad: DEFAULT_BUDGET_RAD,
            budget_rad_per_m: DEFAULT_BUDGET_RAD_PER_M,
        }
    }
}

/// Default [`CorrectorConfig::budget_mm`]: a robot placed by hand, a few cm off its start pose.
pub(crate) const DEFAULT_BUDGET_MM: f64 = 50.0;

/// Default [`CorrectorConfig::budget_mm_per_m`]: 5 % slip, several times what
/// the e-puck's wheels lose on a lab floor (the slip test's drift is under 1 %).
pub(crate) const DEFAULT_BUDGET_MM_PER_M: f64 = 50.0;

/// Default [`CorrectorConfig::budget_rad`]: a robot placed by hand, about 6° off.
pub(crate) const DEFAULT_BUDGET_RAD: f64 = 0.1;

/// Default [`CorrectorConfig::budget_rad_per_m`]: about 3° a metre, more than a
/// stepper robot's odometric heading drifts; kept small because a heading
/// correction moves the robot sideways by itself times the distance it drives after.
pub(crate) const DEFAULT_BUDGET_RAD_PER_M: f64 = 0.05;

impl CorrectorConfig {
    /// The largest net position offset (mm) and heading offset (rad) a run's
    /// corrections may reach once the wheels have travelled `travelled_mm`.
    pub fn budget(&self, travelled_mm: f64) -> (f64, f64) {
        let m = travelled_mm.max(0.0) * 1e-3;
        (
            self.budget_mm + self.budget_mm_per_m * m,
            self.budget_rad + self.budget_rad_per_m * m,
        )
    }
}

/// What correction did to one run's odometry, as its record shows it.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize, ToSchema, PartialEq)]
pub struct CorrectionApplied {
    /// Corrections the robot acknowledged.
    pub count: u32,
    /// Their x offsets summed, mm.
    pub dx_mm: f64,
    /// Their y offsets summed, mm.
    pub dy_mm: f64,
    /// Norm of (`dx_mm`, `dy_mm`): how far correction moved odometry, and so
    /// the robot, from where its wheels alone would have it.
    pub net_mm: f64,
    /// Their heading offsets summed, rad.
    pub dtheta_rad: f64,
    /// Their position offsets' norms summed, mm (at least `net_mm`).
    pub moved_mm: f64,
    /// Distance the wheels travelled while correction ran (odometry's path
    /// less the corrections' jumps), mm: what the budget grows with.
    pub travelled_mm: f64,
    /// The budget at `travelled_mm`: the most `net_mm` may reach, mm.
    pub budget_mm: f64,
    /// The same for |`dtheta_rad`|, rad.
    pub budget_rad: f64,
    /// Why correction stopped during the run, if it did.
    pub stopped: Option<String>,
}

/// An offset to add to the robot's odometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Shift {
    /// Added to x, mm.
    pub dx_mm: f32,
    /// Added to y, mm.
    pub dy_mm: f32,
    /// Added to the heading, rad.
    pub dtheta_rad: f32,
}

impl Shift {
    /// Length of its position change, mm.
    pub(crate) fn norm_mm(&self) -> f64 {
        (self.dx_mm as f64).hypot(self.dy_mm as f64)
    }
}

/// What the corrector decided.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Decision {
    /// Add this offset to the robot's odometry, wherever it is when it lands.
    Shift(Shift),
    /// Truth and odometry disagree too much to be drift: correction stops for this run.
    Stop(String),
}

/// Collects truth − odometry offsets and says when, and how, to correct.
#[derive(Debug, Clone)]
pub(crate) struct Corrector {
    config: CorrectorConfig,
    last_ns: Option<u64>,
    offsets: Vec<(f64, f64, f64)>,
    /// A correction was sent and not yet acknowledged: nothing measured now counts.
    in_flight: bool,
    /// Poses captured, and odometry received, before this do not count.
    blind_until_ns: u64,
    stopped: bool,
    /// The correction in flight, added to `applied` once acknowledged.
    sent: Option<Shift>,
    /// This run's corrections, and why correction stopped.
    applied: CorrectionApplied,
    /// Length of this run's odometric path so far, corrections' jumps included, mm.
    odom_path_mm: f64,
    /// The last odometry position this run, for its path.
    last_odom: Option<(f64, f64)>,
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
    pub(crate) fn new(config: CorrectorConfig) -> Self {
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
            sent: None,
            applied: CorrectionApplied::default(),
            odom_path_mm: 0.0,
            last_odom: None,
        }
    }

    /// An odometry sample of the run: the wheels' travel, which the budget grows with.
    pub(crate) fn odometry(&mut self, odom: Pose) {
        let p = (odom.x_mm as f64, odom.y_mm as f64);
        if let Some(l) = self.last_odom {
            self.odom_path_mm += (p.0 - l.0).hypot(p.1 - l.1);
        }
        self.last_odom = Some(p);
    }

    /// Distance the wheels travelled this run, mm. Odometry's path also holds
    /// the corrections' jumps; each jump adds at most its own length to the
    /// path between two samples, so taking them off leaves no more than the
    /// wheels travelled: a tracker cannot buy itself budget with its corrections.
    fn travelled_mm(&self) -> f64 {
        let jumps = self.applied.moved_mm + self.sent.map_or(0.0, |s| s.norm_mm());
        (self.odom_path_mm - jumps).max(0.0)
    }

    /// This run's corrections so far, with the budget at the distance travelled.
    pub(crate) fn record(&self) -> CorrectionApplied {
        let travelled_mm = self.travelled_mm();
        let (budget_mm, budget_rad) = self.config.budget(travelled_mm);
        CorrectionApplied {
            travelled_mm,
            budget_mm,
            budget_rad,
            ..self.applied.clone()
        }
    }

    /// Stops correction for the run, keeping why for its record.
    fn stop(&mut self, why: String) -> String {
        self.stopped = true;
        self.applied.stopped = Some(why.clone());
        why
    }

    /// Whether odometry received at `odom_from_ns` (the earlier of the two
    /// samples a pose is compared with) may show the last correction.
    pub(crate) fn sees(&self, odom_from_ns: u64) -> bool {
        !self.stopped && !self.in_flight && odom_from_ns >= self.blind_until_ns
    }

    /// A true pose and odometry at the same instant, the odometry
    /// interpolated from samples received at `odom_from_ns` and later.
    pub(crate) fn observe(&mut self, truth: Pose, odom: Pose, odom_from_ns: u64) {
        if !self.sees(odom_from_ns) || self.offsets.len() >= MAX_WINDOW {
            return;
        }
        self.offsets.push((
            (truth.x_mm - odom.x_mm) as f64,
            (truth.y_mm - odom.y_mm) as f64,
            hilare_firmware_link::control::wrap_angle(truth.theta_rad - odom.theta_rad) as f64,
        ));
    }

    /// A new run: forget the window and the last run's corrections, and
    /// correct again if the last run stopped it.
    pub(crate) fn reset(&mut self) {
        self.offsets.clear();
        self.stopped = false;
        self.applied = CorrectionApplied::default();
        self.odom_path_mm = 0.0;
        self.last_odom = None;
        // A correction still in flight belongs to no run: its acknowledgement
        // unblinds the corrector but adds to nothing.
        self.sent = None;
    }

    /// The correction sent last reached the robot (`ok`) or not; odometry
    /// received from `fresh_from_ns` on may show it (the acknowledgement's
    /// time and its [`SETTLE_NS`] after). If it did not reach the
    /// robot, correction stops for this run and this says why.
    pub(crate) fn applied(&mut self, ok: bool, fresh_from_ns: u64) -> Option<String> {
        self.in_flight = false;
        self.blind_until_ns = fresh_from_ns;
        self.offsets.clear();
        let sent = self.sent.take();
        if ok {
            if let Some(d) = sent {
                let a = &mut self.applied;
                a.count += 1;
                a.dx_mm += d.dx_mm as f64;
                a.dy_mm += d.dy_mm as f64;
                a.net_mm = a.dx_mm.hypot(a.dy_mm);
                a.dtheta_rad += d.dtheta_rad as f64;
                a.moved_mm += d.norm_mm();
            }
        }
        if ok || self.stopped {
            return None;
        }
        // A request that timed out is still resent, and may land any time:
        // an offset sent after it would then be applied twice. The daemon
        // does not tell a timeout from the failures after which nothing can
        // land (refused, never sent, the link reset), so it takes the safe side.
        Some(self.stop(
            "a ground-truth correction was not acknowledged by the robot: correction stopped for this run, so that a late one is not applied twice"
                .into(),
        ))
    }

    /// Whether correction stopped for this run (truth and odometry disagree, or a correction failed).
    #[cfg(test)]
    pub(crate) fn stopped(&self) -> bool {
        self.stopped
    }

    /// What to do now, if a period has passed and the window holds enough poses.
    pub(crate) fn poll(&mut self, now_ns: u64) -> Option<Decision> {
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
            return Some(Decision::Stop(self.stop(format!(
                "ground truth disagrees with odometry by ({dx:.0}, {dy:.0}) mm and {dth:.2} rad (median of {n} poses), more than drift ({DISAGREE_MM} mm, {DISAGREE_RAD} rad): correction stopped for this run; check the tracker's frame, units and tag"
            ))));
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
        let shift = Shift {
            dx_mm: (dx * k) as f32,
            dy_mm: (dy * k) as f32,
            dtheta_rad: dth as f32,
        };
        // The sum, not each step, is what moves the robot off its path.
        let a = &self.applied;
        let net_mm = (a.dx_mm + shift.dx_mm as f64).hypot(a.dy_mm + shift.dy_mm as f64);
        let net_rad = a.dtheta_rad + shift.dtheta_rad as f64;
        let travelled_mm = self.travelled_mm();
        let (budget_mm, budget_rad) = self.config.budget(travelled_mm);
        // The steps are f32 on the wire: a cap-sized step is a hair over the cap in f64.
        if net_mm > budget_mm + 1e-3 || net_rad.abs() > budget_rad + 1e-6 {
            let count = a.count;
            return Some(Decision::Stop(self.stop(format!(
                "ground-truth corrections would add up to {net_mm:.0} mm and {net_rad:.2} rad after {count} corrections, more than slip explains over {travelled_mm:.0} mm of travel ({budget_mm:.0} mm, {budget_rad:.2} rad): correction stopped for this run; a tracker that keeps disagreeing with odometry is not followed (check it, or the robot's start pose)"
            ))));
        }
        self.in_flight = true;
        self.sent = Some(shift);
        Some(Decision::Shift(shift))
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
        assert_eq!(c.applied(true, 12 * S + SETTLE_NS), None);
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
        let why = c.applied(false, S + SETTLE_NS).expect("it says why");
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
        assert_eq!(c.applied(true, 11 * S + SETTLE_NS), None);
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

    /// One period of a run along x at `v_mm_per_period`: odometry's travel, then
    /// the tracker's poses, `truth_of(odometry)`; what the corrector decided,
    /// acknowledged at once (the robot shifts its odometry by it).
    fn period(
        c: &mut Corrector,
        k: u64,
        odom: &mut Pose,
        v_mm_per_period: f32,
        truth_of: impl Fn(Pose) -> Pose,
    ) -> Option<Decision> {
        for _ in 0..10 {
            odom.x_mm += v_mm_per_period / 10.0;
            c.odometry(*odom);
        }
        for _ in 0..MIN_POSES {
            c.observe(truth_of(*odom), *odom, k * S);
        }
        let d = c.poll(k * S + S / 2);
        if let Some(Decision::Shift(sh)) = &d {
            odom.x_mm += sh.dx_mm;
            odom.y_mm += sh.dy_mm;
            odom.theta_rad += sh.dtheta_rad;
            assert_eq!(c.applied(true, k * S + S / 2 + SETTLE_NS), None);
        }
        d
    }

    #[test]
    fn a_tracker_that_keeps_pushing_is_stopped_by_the_sum_of_its_corrections() {
        // The attack: "truth" = odometry + (0, 90 mm), whatever odometry says,
        // while the robot drives 100 mm a period. Each step is capped at 20 mm;
        // unbounded, the sum walked the robot 687 mm off its path.
        let mut c = corrector();
        let mut odom = Pose::default();
        let mut why = None;
        for k in 1..200 {
            match period(&mut c, k, &mut odom, 100.0, |o| {
                Pose::new(o.x_mm, o.y_mm + 90.0, 0.0)
            }) {
                Some(Decision::Stop(w)) => {
                    why = Some(w);
                    break;
                }
                Some(Decision::Shift(_)) => {}
                None => panic!("period {k}: a 90 mm offset not acted on"),
            }
        }
        let why = why.expect("correction stops");
        assert!(why.contains("more than slip explains"), "{why}");
        let r = c.record();
        assert_eq!(r.stopped.as_deref(), Some(why.as_str()));
        assert!(r.count >= 1, "{r:?}");
        let (budget_mm, _) = c.config.budget(r.travelled_mm);
        assert!(
            r.net_mm <= budget_mm && (odom.y_mm as f64 - r.dy_mm).abs() < 1e-3,
            "the robot was moved no more than the budget: {r:?}"
        );
        assert!(r.net_mm < 100.0, "{r:?}");
        // It stays stopped for the run.
        for k in 200..210 {
            assert_eq!(
                period(&mut c, k, &mut odom, 100.0, |o| Pose::new(
                    o.x_mm,
                    o.y_mm + 90.0,
                    0.0
                )),
                None
            );
        }
    }

    #[test]
    fn slip_of_a_few_percent_is_corrected_for_a_whole_run() {
        // A real robot: its wheels lose 2 % of the travel sideways, 10 m in all.
        let mut c = corrector();
        let mut odom = Pose::default();
        let mut drift = 0.0f32;
        for k in 1..=100 {
            drift += 2.0;
            let truth_y = drift;
            let d = period(&mut c, k, &mut odom, 100.0, |o| {
                Pose::new(o.x_mm, truth_y, 0.0)
            });
            assert!(!matches!(d, Some(Decision::Stop(_))), "period {k}: {d:?}");
        }
        let r = c.record();
        assert!(r.stopped.is_none() && r.count > 10, "{r:?}");
        // Odometry's path less the corrections' jumps: at most the wheels' travel, short of it
        // by no more than the jumps (2 mm a period here).
        assert!(
            r.travelled_mm <= 10_000.0 && r.travelled_mm > 9_750.0,
            "corrections are not travel: {r:?}"
        );
        assert!((r.dy_mm - 200.0).abs() < 25.0, "the drift corrected: {r:?}");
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
