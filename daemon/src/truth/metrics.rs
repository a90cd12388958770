//! A run measured against ground truth: the paper's metrics computed from
//! where a tracker saw the robot, not from where its odometry thinks it was.
//!
//! Pure: fed timestamped odometry samples (with the segment the controller
//! was tracking) and timestamped true poses, both on one clock (ns; the
//! robot's, where [`super::TruthRecorder`] places them, so speeds are per
//! robot second); nothing here reads a clock or does I/O.

use hilare_firmware_link::metrics::cross_track_error_mm;
use hilare_protocol::{Pose, Waypoint};
use serde::Serialize;
use utoipa::ToSchema;

/// A pose at an instant on the daemon's clock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimedPose {
    /// When the pose held, ns since the Unix epoch.
    pub t_ns: u64,
    /// The pose.
    pub pose: Pose,
}

/// One telemetry sample of a run, as the truth metrics need it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct OdomSample {
    /// When the sample held (its receive time), ns since the Unix epoch.
    pub t_ns: u64,
    /// The robot's odometry pose.
    pub pose: Pose,
    /// The segment (previous waypoint, target) the controller was tracking,
    /// while the run was running; `None` while paused.
    pub segment: Option<(Waypoint, Waypoint)>,
}

/// The run's metrics against ground truth, as each run record carries them.
#[derive(Clone, Copy, Debug, Serialize, serde::Deserialize, ToSchema, PartialEq)]
pub struct GroundTruthMetrics {
    /// Average distance of the true pose from the line of the segment being tracked.
    pub avg_cross_track_error_mm: Option<f64>,
    /// Average |v_true − v_r|, the true speed fitted over half a second of true
    /// poses (`null` when no pose had its half second covered: a tracker below 6 Hz).
    pub avg_linear_velocity_error_mm_s: Option<f64>,
    /// Distance from the true pose at the end of the run to the final waypoint
    /// (`null` when the true poses stop before the run's end).
    pub final_position_error_mm: Option<f64>,
    /// Distance between the odometry and the true position at the end of the
    /// run: how far odometry drifted (`null` likewise).
    pub odometry_drift_mm: Option<f64>,
    /// True poses taken while the run was running: those the cross-track
    /// average was taken over (paused time is left out).
    pub samples: u32,
    /// Fraction of the running time within 250 ms of a true pose; below
    /// [`MIN_COVERAGE`] the run has no ground-truth record at all.
    pub coverage: f64,
}

/// Least [`GroundTruthMetrics::coverage`] for a run to be measured against truth:
/// a tracker that saw only part of a run would report that part as the run.
pub(crate) const MIN_COVERAGE: f64 = 0.9;

/// Fraction of the running time (intervals between successive odometry
/// samples, the earlier of which was running) within [`MAX_GAP_NS`] of a true pose.
fn coverage(odom: &[OdomSample], truth: &[TimedPose]) -> f64 {
    // The union of the poses' reach, merged (truth is sorted).
    let mut reach: Vec<(u64, u64)> = Vec::new();
    for p in truth {
        let (a, b) = (
            p.t_ns.saturating_sub(MAX_GAP_NS),
            p.t_ns.saturating_add(MAX_GAP_NS),
        );
        match reach.last_mut() {
            Some(last) if a <= last.1 => last.1 = last.1.max(b),
            _ => reach.push((a, b)),
        }
    }
    let (mut running, mut covered) = (0u64, 0u64);
    let mut j = 0;
    for w in odom.windows(2) {
        if w[0].segment.is_none() {
            continue;
        }
        let (a, b) = (w[0].t_ns, w[1].t_ns.max(w[0].t_ns));
        running += b - a;
        while j < reach.len() && reach[j].1 <= a {
            j += 1;
        }
        let mut k = j;
        while k < reach.len() && reach[k].0 < b {
            covered += reach[k].1.min(b).saturating_sub(reach[k].0.max(a));
            k += 1;
        }
    }
    if running == 0 {
        return 0.0;
    }
    covered as f64 / running as f64
}

/// Window the true speed is fitted over: long enough that a tracker's
/// half millimetre of noise does not read as speed (a least-squares fit of
/// 50 poses at 100 Hz leaves about 0.5 mm/s of it); a speed that stays
/// below v_r keeps its mean when averaged, so corners lose little by it.
pub(crate) const SPEED_WINDOW_NS: u64 = 500_000_000;

/// The true speed at `t_ns`: a least-squares line fitted to the positions
/// within the window around it, only where poses cover the window.
fn speed_at(truth: &[TimedPose], t_ns: u64) -> Option<f64> {
    let half = SPEED_WINDOW_NS / 2;
    let (t0, t1) = (t_ns.checked_sub(half)?, t_ns.checked_add(half)?);
    let lo = truth.partition_point(|p| p.t_ns < t0);
    let hi = truth.partition_point(|p| p.t_ns <= t1);
    let w = truth.get(lo..hi)?;
    let (first, last) = (w.first()?, w.last()?);
    // A window cut short by the data's end reads wrong: skip it.
    if w.len() < 3 || last.t_ns - first.t_ns < SPEED_WINDOW_NS * 4 / 5 {
        return None;
    }
    let n = w.len() as f64;
    let ts = |p: &TimedPose| (p.t_ns as f64 - t_ns as f64) * 1e-9;
    let mt = w.iter().map(ts).sum::<f64>() / n;
    let mx = w.iter().map(|p| p.pose.x_mm as f64).sum::<f64>() / n;
    let my = w.iter().map(|p| p.pose.y_mm as f64).sum::<f64>() / n;
    let (mut stt, mut stx, mut sty) = (0.0, 0.0, 0.0);
    for p in w {
        let dt = ts(p) - mt;
        stt += dt * dt;
        stx += dt * (p.pose.x_mm as f64 - mx);
        sty += dt * (p.pose.y_mm as f64 - my);
    }
    (stt > 0.0).then(|| (stx / stt).hypot(sty / stt))
}

/// Furthest a true pose may be from an instant and still stand for it.
pub(crate) const MAX_GAP_NS: u64 = 250_000_000;

/// The true pose at `t_ns`, interpolated between the samples around it
/// (sorted by time), or the nearest one within [`MAX_GAP_NS`] at either end.
pub(crate) fn pose_at(truth: &[TimedPose], t_ns: u64) -> Option<Pose> {
    let i = truth.partition_point(|p| p.t_ns <= t_ns);
    let before = i.checked_sub(1).map(|j| truth[j]);
    let after = truth.get(i).copied();
    match (before, after) {
        (Some(a), Some(b)) if b.t_ns - a.t_ns <= 2 * MAX_GAP_NS => {
            let span = (b.t_ns - a.t_ns).max(1) as f64;
            let f = (t_ns - a.t_ns) as f64 / span;
            let lerp = |x: f32, y: f32| (x as f64 + (y as f64 - x as f64) * f) as f32;
            let dth =
                hilare_firmware_link::control::wrap_angle(b.pose.theta_rad - a.pose.theta_rad);
            Some(Pose::new(
                lerp(a.pose.x_mm, b.pose.x_mm),
                lerp(a.pose.y_mm, b.pose.y_mm),
                hilare_firmware_link::control::wrap_angle(a.pose.theta_rad + dth * f as f32),
            ))
        }
        (Some(a), _) if t_ns - a.t_ns <= MAX_GAP_NS => Some(a.pose),
        (_, Some(b)) if b.t_ns - t_ns <= MAX_GAP_NS => Some(b.pose),
        _ => None,
    }
}

fn distance_mm(a: &Pose, x_mm: f32, y_mm: f32) -> f64 {
    ((a.x_mm - x_mm) as f64).hypot((a.y_mm - y_mm) as f64)
}

/// The run's metrics against truth: `odom` and `truth` sorted by time, the
/// run from the first to the last odometry sample. `None` when true poses
/// cover less than [`MIN_COVERAGE`] of its running time.
pub(crate) fn ground_truth_metrics(
    odom: &[OdomSample],
    truth: &[TimedPose],
    final_waypoint: Waypoint,
    v_r_mm_s: f32,
) -> Option<GroundTruthMetrics> {
    let (first, last) = (odom.first()?, odom.last()?);
    let lo = truth.partition_point(|p| p.t_ns < first.t_ns);
    let hi = truth.partition_point(|p| p.t_ns <= last.t_ns);
    let within = truth.get(lo..hi).filter(|w| !w.is_empty())?;
    let coverage = coverage(odom, truth);
    if coverage < MIN_COVERAGE {
        return None;
    }
    let (mut sum_xte, mut n_xte) = (0.0f64, 0u32);
    let (mut sum_verr, mut n_verr) = (0.0f64, 0u32);
    for p in within {
        let k = odom.partition_point(|o| o.t_ns <= p.t_ns);
        let Some((a, b)) = k.checked_sub(1).and_then(|k| odom[k].segment) else {
            continue;
        };
        sum_xte += cross_track_error_mm(&p.pose, &a, &b) as f64;
        n_xte += 1;
        if let Some(v_mm_s) = speed_at(truth, p.t_ns) {
            sum_verr += (v_mm_s - v_r_mm_s as f64).abs();
            n_verr += 1;
        }
    }
    let end = pose_at(truth, last.t_ns);
    let avg = |sum: f64, n: u32| (n > 0).then(|| sum / n as f64);
    Some(GroundTruthMetrics {
        avg_cross_track_error_mm: avg(sum_xte, n_xte),
        avg_linear_velocity_error_mm_s: avg(sum_verr, n_verr),
        final_position_error_mm: end
            .map(|e| distance_mm(&e, final_waypoint.x_mm, final_waypoint.y_mm)),
        odometry_drift_mm: end.map(|e| distance_mm(&e, last.pose.x_mm, last.pose.y_mm)),
        samples: n_xte,
        coverage,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// A straight run along y = 0 at 40 mm/s for 10 s, odometry at 50 Hz.
    fn straight_odometry(y_odom_mm: f32) -> Vec<OdomSample> {
        let seg = Some((Waypoint::new(0.0, 0.0), Waypoint::new(400.0, 0.0)));
        (0..=500)
            .map(|i| OdomSample {
                t_ns: 1_000 * MS + i * 20 * MS,
                pose: Pose::new(i as f32 * 0.8, y_odom_mm, 0.0),
                segment: seg,
            })
            .collect()
    }

    /// The robot really is `offset` mm off the line and `lag` behind, at 100 Hz.
    fn straight_truth(offset_mm: f32, speed_mm_s: f32, lag_mm: f32) -> Vec<TimedPose> {
        (0..=1000)
            .map(|i| TimedPose {
                t_ns: 1_000 * MS + i * 10 * MS,
                pose: Pose::new(i as f32 * speed_mm_s / 100.0 - lag_mm, offset_mm, 0.0),
            })
            .collect()
    }

    #[test]
    fn a_robot_off_the_line_shows_its_true_error_though_odometry_saw_none() {
        let odom = straight_odometry(0.0);
        let truth = straight_truth(3.0, 40.0, 0.0);
        let m =
            ground_truth_metrics(&odom, &truth, Waypoint::new(400.0, 0.0), 40.0).expect("covered");
        assert!(
            (m.avg_cross_track_error_mm.expect("xte") - 3.0).abs() < 1e-4,
            "{m:?}"
        );
        assert!(m.avg_linear_velocity_error_mm_s.expect("v") < 1e-3, "{m:?}");
        assert_eq!(m.samples, 1001);
        assert!((m.coverage - 1.0).abs() < 1e-9, "{m:?}");
        assert!((m.final_position_error_mm.expect("end") - 3.0).abs() < 1e-3);
        assert!((m.odometry_drift_mm.expect("end") - 3.0).abs() < 1e-3);
    }

    #[test]
    fn slipping_wheels_show_as_speed_error_and_drift_along_the_path() {
        let odom = straight_odometry(0.0);
        // 2 % slower than odometry believes: 39.2 mm/s, 8 mm short at the end.
        let truth = straight_truth(0.0, 39.2, 0.0);
        let m =
            ground_truth_metrics(&odom, &truth, Waypoint::new(400.0, 0.0), 40.0).expect("covered");
        assert!(
            (m.avg_linear_velocity_error_mm_s.expect("v") - 0.8).abs() < 1e-3,
            "{m:?}"
        );
        assert!(
            (m.odometry_drift_mm.expect("end") - 8.0).abs() < 1e-3,
            "{m:?}"
        );
        assert!((m.final_position_error_mm.expect("end") - 8.0).abs() < 1e-3);
        assert!(m.avg_cross_track_error_mm.expect("xte") < 1e-6);
    }

    #[test]
    fn only_poses_within_the_run_and_while_running_count() {
        let mut odom = straight_odometry(0.0);
        // Paused for the second half: no segment, so no error is counted then.
        for o in odom.iter_mut().skip(251) {
            o.segment = None;
        }
        let mut truth = straight_truth(2.0, 40.0, 0.0);
        // Poses before the run (far off the line) are not part of it.
        truth.insert(
            0,
            TimedPose {
                t_ns: 500 * MS,
                pose: Pose::new(0.0, 100.0, 0.0),
            },
        );
        let m =
            ground_truth_metrics(&odom, &truth, Waypoint::new(400.0, 0.0), 40.0).expect("covered");
        // Running from 1000 to 6020 ms: the poses at 1000, 1010, …, 6010 ms.
        assert_eq!(
            m.samples, 502,
            "the pose before the start and paused ones left out"
        );
        assert!(
            (m.avg_cross_track_error_mm.expect("xte") - 2.0).abs() < 1e-4,
            "{m:?}"
        );
        assert!(
            (m.coverage - 1.0).abs() < 1e-9,
            "paused time is not owed a pose: {m:?}"
        );
    }

    #[test]
    fn no_truth_within_the_run_is_none_and_a_short_one_has_no_end() {
        let odom = straight_odometry(0.0);
        assert_eq!(
            ground_truth_metrics(&odom, &[], Waypoint::new(400.0, 0.0), 40.0),
            None
        );
        let late = [TimedPose {
            t_ns: 60_000 * MS,
            pose: Pose::default(),
        }];
        assert_eq!(
            ground_truth_metrics(&odom, &late, Waypoint::new(400.0, 0.0), 40.0),
            None
        );
        // The tracker lost the robot after 2 s of the 10 s: that is not a
        // measure of the run, however good those 2 s were.
        let truth: Vec<_> = straight_truth(1.0, 40.0, 0.0)
            .into_iter()
            .take(200)
            .collect();
        assert_eq!(
            ground_truth_metrics(&odom, &truth, Waypoint::new(400.0, 0.0), 40.0),
            None,
            "a fifth of the run covered"
        );
        // Lost half a second before the end: covered enough, but no true end pose.
        let truth: Vec<_> = straight_truth(1.0, 40.0, 0.0)
            .into_iter()
            .take(951)
            .collect();
        let m = ground_truth_metrics(&odom, &truth, Waypoint::new(400.0, 0.0), 40.0)
            .expect("mostly covered");
        assert!((m.coverage - 0.975).abs() < 1e-3, "{m:?}");
        assert_eq!(m.final_position_error_mm, None);
        assert_eq!(m.odometry_drift_mm, None);
    }

    #[test]
    fn a_slow_tracker_gives_no_velocity_error_rather_than_zero() {
        let odom = straight_odometry(0.0);
        // 3 Hz: every instant is within 250 ms of a pose, but half a second
        // never holds enough of them for a speed.
        let truth: Vec<_> = straight_truth(2.0, 40.0, 0.0)
            .into_iter()
            .step_by(33)
            .collect();
        let m =
            ground_truth_metrics(&odom, &truth, Waypoint::new(400.0, 0.0), 40.0).expect("covered");
        assert!(m.coverage > 0.99, "{m:?}");
        assert_eq!(m.avg_linear_velocity_error_mm_s, None, "{m:?}");
        assert!((m.avg_cross_track_error_mm.expect("xte") - 2.0).abs() < 1e-4);
    }

    #[test]
    fn pose_at_interpolates_and_refuses_long_gaps() {
        let truth = [
            TimedPose {
                t_ns: 0,
                pose: Pose::new(0.0, 0.0, 3.0),
            },
            TimedPose {
                t_ns: 100 * MS,
                pose: Pose::new(10.0, 20.0, -3.0),
            },
        ];
        let p = pose_at(&truth, 50 * MS).expect("between");
        assert!((p.x_mm - 5.0).abs() < 1e-4 && (p.y_mm - 10.0).abs() < 1e-4);
        // Across ±π the short way round, not through zero.
        assert!(p.theta_rad.abs() > 3.0, "{p:?}");
        assert!(pose_at(&truth, 100 * MS + MAX_GAP_NS + 1).is_none());
        assert_eq!(pose_at(&truth, 100 * MS + MAX_GAP_NS), Some(truth[1].pose));
    }
}
