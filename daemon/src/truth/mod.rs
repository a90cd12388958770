//! Ground truth: where an external tracker (an overhead camera, motion
//! capture, or the emulated robot's own world) saw a robot, and each run
//! measured against it beside its odometric metrics.
//!
//! Clock: every true pose is placed on the daemon's clock (ns since the Unix
//! epoch, the log time of the MCAP files). A pose that carries its capture
//! time (`t_s`) is taken at that time, so a tracker on a clock synchronised
//! with the daemon's (NTP, PTP, or the same machine) gives exact timing; one
//! without is taken at its receive time less the configured `latency_ms`.

pub mod config;
pub mod correct;
pub mod emulated;
pub mod metrics;

use std::collections::{BTreeMap, VecDeque};

use hilare_protocol::{Pose, Waypoint};
use serde::Deserialize;

pub use metrics::{GroundTruthMetrics, OdomSample, TimedPose};

/// One pose from a tracker, as sent over the WebSocket (one JSON object a
/// line or message) or over UDP (one JSON object a datagram).
///
/// The tracker's wire format, flat with its capture time and every field
/// required (a tracker that leaves out the heading is refused rather than
/// read as 0, which `Pose` allows); parsed straight into a [`TimedPose`].
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PoseMessage {
    /// Capture time, seconds since the Unix epoch (fractions allowed); absent:
    /// receive time less the configured latency.
    #[serde(default, alias = "t")]
    pub t_s: Option<f64>,
    /// X, mm, in the arena frame the plans use.
    pub x_mm: f32,
    /// Y, mm.
    pub y_mm: f32,
    /// Heading, rad, counter-clockwise from the X axis.
    pub theta_rad: f32,
}

/// Why a pose message was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoseError {
    /// Not JSON of the expected shape.
    #[error("not a pose: {0}; expected {{\"t_s\": 1734220800.125, \"x_mm\": 200.0, \"y_mm\": 200.0, \"theta_rad\": 0.0}} (t_s optional)")]
    Malformed(String),
    /// A number that is not finite, or a time before 2000 or far ahead.
    #[error("not a pose: {0}")]
    OutOfRange(String),
}

/// Earliest capture time accepted: 2000-01-01, so that a tracker sending
/// seconds since its own boot is refused rather than misread.
const EARLIEST_T_S: f64 = 946_684_800.0;

impl PoseMessage {
    /// Parses one message and places it on the daemon's clock.
    pub fn parse(text: &str, received_ns: u64, latency_ms: u32) -> Result<TimedPose, PoseError> {
        let m: PoseMessage =
            serde_json::from_str(text.trim()).map_err(|e| PoseError::Malformed(e.to_string()))?;
        m.timed(received_ns, latency_ms)
    }

    /// The pose at the instant it was captured, on the daemon's clock.
    pub fn timed(&self, received_ns: u64, latency_ms: u32) -> Result<TimedPose, PoseError> {
        if !(self.x_mm.is_finite() && self.y_mm.is_finite() && self.theta_rad.is_finite()) {
            return Err(PoseError::OutOfRange(
                "x_mm, y_mm and theta_rad must be finite numbers".into(),
            ));
        }
        let t_ns = match self.t_s {
            None => received_ns.saturating_sub(latency_ms as u64 * 1_000_000),
            Some(t) => {
                let ahead_s = t - received_ns as f64 * 1e-9;
                if !t.is_finite() || t < EARLIEST_T_S || ahead_s > 60.0 {
                    return Err(PoseError::OutOfRange(format!(
                        "t_s = {t} is not a capture time in seconds since the Unix epoch near the daemon's clock"
                    )));
                }
                (t * 1e9) as u64
            }
        };
        Ok(TimedPose {
            t_ns,
            pose: Pose::new(
                self.x_mm,
                self.y_mm,
                hilare_firmware_link::control::wrap_angle(self.theta_rad),
            ),
        })
    }
}

/// Most odometry or true poses kept for one run (an hour at 100 Hz);
/// beyond it a run is measured over its first part only.
pub const MAX_RUN_SAMPLES: usize = 360_000;

/// How long after a run ends its true poses may still arrive (a tracker's latency).
pub const SETTLE_NS: u64 = 1_000_000_000;

/// True poses kept from before a run, for the speed at its start.
const LEAD_NS: u64 = 1_000_000_000;

/// A run without telemetry for this long has ended, whether or not the recorder was told.
const STALE_NS: u64 = 10_000_000_000;

/// Runs whose results are kept.
const KEPT_RUNS: usize = 1024;

#[derive(Debug)]
struct RunTruth {
    odom: Vec<OdomSample>,
    truth: Vec<TimedPose>,
    final_waypoint: Waypoint,
    v_r_mm_s: f32,
    ended_ns: Option<u64>,
}

impl RunTruth {
    /// `time_scale`: robot seconds per wall second. Truth is stamped on the wall
    /// clock, so its speeds are in mm per wall second: compared with v_r scaled
    /// likewise, and the error brought back to robot time.
    fn metrics(&self, time_scale: f64) -> Option<GroundTruthMetrics> {
        let n = if time_scale.is_finite() && time_scale > 0.0 {
            time_scale
        } else {
            1.0
        };
        let v_r = (self.v_r_mm_s as f64 * n) as f32;
        let mut m =
            metrics::ground_truth_metrics(&self.odom, &self.truth, self.final_waypoint, v_r)?;
        m.avg_linear_velocity_error_mm_s /= n;
        Some(m)
    }
}

/// One robot's true poses and its runs' data, until each run is measured.
#[derive(Debug, Default)]
pub struct TruthRecorder {
    recent: VecDeque<TimedPose>,
    open: BTreeMap<u32, RunTruth>,
    done: BTreeMap<u32, Option<GroundTruthMetrics>>,
    latest: Option<TimedPose>,
    received: u64,
    corrector: Option<correct::Corrector>,
    /// Robot seconds per wall second (1 but for tests' `--time-scale`); 0 means 1.
    time_scale: f64,
}

fn insert_sorted(v: &mut Vec<TimedPose>, p: TimedPose) {
    if v.len() >= MAX_RUN_SAMPLES {
        return;
    }
    let i = v.partition_point(|q| q.t_ns <= p.t_ns);
    v.insert(i, p);
}

impl TruthRecorder {
    /// Nothing seen yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// The same for a robot whose clock runs `time_scale` robot seconds per wall second.
    pub fn with_time_scale(mut self, time_scale: f64) -> Self {
        self.time_scale = time_scale;
        self
    }

    /// A recorder that also works out corrections, at most one every `period_ns`.
    pub fn with_correction(period_ns: u64) -> Self {
        Self {
            corrector: Some(correct::Corrector::new(period_ns)),
            ..Self::default()
        }
    }

    /// The running run's odometry at `t_ns`, interpolated between its samples.
    fn odometry_at(&self, t_ns: u64) -> Option<Pose> {
        let run = self.open.values().find(|r| r.ended_ns.is_none())?;
        let k = run.odom.partition_point(|o| o.t_ns <= t_ns);
        let (a, b) = (run.odom.get(k.checked_sub(1)?)?, run.odom.get(k)?);
        // Only while running, and not across a gap in telemetry.
        if a.segment.is_none() || b.t_ns - a.t_ns > metrics::MAX_GAP_NS {
            return None;
        }
        let poses = [
            TimedPose {
                t_ns: a.t_ns,
                pose: a.pose,
            },
            TimedPose {
                t_ns: b.t_ns,
                pose: b.pose,
            },
        ];
        metrics::pose_at(&poses, t_ns)
    }

    /// The pose to set on the robot now, if a correction is due: `uplink_ns`
    /// is how long a request takes to reach the robot.
    pub fn correction(&mut self, now_ns: u64, uplink_ns: u64) -> Option<Pose> {
        let run = self.open.values().find(|r| r.ended_ns.is_none())?;
        let [.., a, b] = run.odom.as_slice() else {
            return None;
        };
        b.segment?;
        let dt = (b.t_ns.saturating_sub(a.t_ns)).max(1) as f64 * 1e-9;
        let latest = correct::LatestOdometry {
            pose: b.pose,
            v_mm_s: ((b.pose.x_mm - a.pose.x_mm) as f64).hypot((b.pose.y_mm - a.pose.y_mm) as f64)
                as f32
                / dt as f32,
            omega_rad_s: hilare_firmware_link::control::wrap_angle(
                b.pose.theta_rad - a.pose.theta_rad,
            ) / dt as f32,
            age_ns: now_ns.saturating_sub(b.t_ns) + uplink_ns,
        };
        self.corrector.as_mut()?.poll(now_ns, latest)
    }

    /// True poses received so far.
    #[cfg(test)]
    pub fn received(&self) -> u64 {
        self.received
    }

    /// The newest true pose by capture time.
    #[cfg(test)]
    pub fn latest(&self) -> Option<TimedPose> {
        self.latest
    }

    /// A true pose from the tracker.
    pub fn pose(&mut self, p: TimedPose) {
        self.received += 1;
        if self.corrector.is_some() {
            if let Some(odom) = self.odometry_at(p.t_ns) {
                if let Some(c) = self.corrector.as_mut() {
                    c.observe(p.pose, odom);
                }
            }
        }
        if self.latest.is_none_or(|l| p.t_ns >= l.t_ns) {
            self.latest = Some(p);
        }
        let pos = self.recent.partition_point(|q| q.t_ns <= p.t_ns);
        self.recent.insert(pos, p);
        let newest = self.recent.back().map_or(0, |q| q.t_ns);
        while self
            .recent
            .front()
            .is_some_and(|q| q.t_ns + LEAD_NS < newest)
        {
            self.recent.pop_front();
        }
        for run in self.open.values_mut() {
            let last = run.odom.last().map_or(0, |o| o.t_ns);
            // A run whose telemetry stopped long ago ended without being told (a link lost).
            if run.ended_ns.is_none() && !run.odom.is_empty() && p.t_ns > last + STALE_NS {
                run.ended_ns = Some(last);
            }
            let open = run.ended_ns.is_none() || p.t_ns <= last + metrics::MAX_GAP_NS;
            if open {
                insert_sorted(&mut run.truth, p);
            }
        }
        self.settle(p.t_ns);
    }

    /// A run starts: its true poses are kept from now (and the second before).
    pub fn start_run(&mut self, run_id: u32, final_waypoint: Waypoint, v_r_mm_s: f32) {
        if let Some(c) = self.corrector.as_mut() {
            c.reset();
        }
        // One run at a time: any still open ended with its last telemetry.
        for run in self.open.values_mut() {
            if run.ended_ns.is_none() {
                run.ended_ns = Some(run.odom.last().map_or(0, |o| o.t_ns));
            }
        }
        self.open.insert(
            run_id,
            RunTruth {
                odom: Vec::new(),
                truth: self.recent.iter().copied().collect(),
                final_waypoint,
                v_r_mm_s,
                ended_ns: None,
            },
        );
    }

    /// A telemetry sample of run `run_id`.
    pub fn odometry(&mut self, run_id: u32, sample: OdomSample) {
        if let Some(run) = self.open.get_mut(&run_id) {
            if run.odom.len() < MAX_RUN_SAMPLES {
                run.odom.push(sample);
            }
        }
    }

    /// Run `run_id` ended at `now_ns`; its true poses settle for [`SETTLE_NS`].
    pub fn end_run(&mut self, run_id: u32, now_ns: u64) {
        if let Some(run) = self.open.get_mut(&run_id) {
            run.ended_ns.get_or_insert(now_ns);
        }
    }

    /// Measures and forgets the data of runs that ended more than [`SETTLE_NS`] before `now_ns`.
    pub fn settle(&mut self, now_ns: u64) {
        let settled: Vec<u32> = self
            .open
            .iter()
            .filter(|(_, r)| r.ended_ns.is_some_and(|e| e + SETTLE_NS <= now_ns))
            .map(|(id, _)| *id)
            .collect();
        for id in settled {
            if let Some(run) = self.open.remove(&id) {
                self.done.insert(id, run.metrics(self.time_scale));
            }
        }
        while self.done.len() > KEPT_RUNS {
            self.done.pop_first();
        }
    }

    /// Run `run_id`'s metrics against truth, as far as they go: `None` without true poses.
    pub fn metrics(&self, run_id: u32) -> Option<GroundTruthMetrics> {
        match self.open.get(&run_id) {
            Some(run) => run.metrics(self.time_scale),
            None => self.done.get(&run_id).copied().flatten(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const T0: u64 = 1_765_000_000_000 * MS;

    #[test]
    fn pose_messages_are_placed_on_the_daemon_clock_or_refused_clearly() {
        let p = PoseMessage::parse(r#"{"x_mm": 1, "y_mm": 2, "theta_rad": 0.5}"#, T0, 30)
            .expect("valid");
        assert_eq!(p.t_ns, T0 - 30 * MS, "receive time less the latency");
        assert_eq!(p.pose, Pose::new(1.0, 2.0, 0.5));
        let t_s = (T0 - 7 * MS) as f64 * 1e-9;
        let p = PoseMessage::parse(
            &format!(r#"{{"t": {t_s}, "x_mm": 1, "y_mm": 2, "theta_rad": 7}}"#),
            T0,
            30,
        )
        .expect("stamped");
        assert!(
            (p.t_ns as i64 - (T0 - 7 * MS) as i64).abs() < 1_000,
            "its own stamp"
        );
        assert!((p.pose.theta_rad - (7.0 - 2.0 * std::f32::consts::PI)).abs() < 1e-5);
        for bad in [
            "",
            "{}",
            r#"{"x_mm": 1, "y_mm": 2}"#,
            r#"{"x_mm": "a", "y_mm": 2, "theta_rad": 0}"#,
            r#"{"x_mm": 1, "y_mm": 2, "theta_rad": 0, "z_mm": 3}"#,
        ] {
            let e = PoseMessage::parse(bad, T0, 0).expect_err(bad);
            assert!(matches!(e, PoseError::Malformed(_)), "{bad}: {e}");
            assert!(e.to_string().contains("expected {\"t_s\""), "{e}");
        }
        let e = PoseMessage::parse(
            r#"{"t_s": 12.5, "x_mm": 1, "y_mm": 2, "theta_rad": 0}"#,
            T0,
            0,
        )
        .expect_err("seconds since boot");
        assert!(e.to_string().contains("t_s = 12.5"), "{e}");
        let e = PoseMessage::parse(r#"{"x_mm": 1e39, "y_mm": 2, "theta_rad": 0}"#, T0, 0)
            .expect_err("infinite");
        assert!(matches!(e, PoseError::OutOfRange(_)), "{e}");
    }

    fn odom(t_ns: u64, x: f32) -> OdomSample {
        OdomSample {
            t_ns,
            pose: Pose::new(x, 0.0, 0.0),
            segment: Some((Waypoint::new(0.0, 0.0), Waypoint::new(100.0, 0.0))),
        }
    }

    fn truth(t_ns: u64, x: f32, y: f32) -> TimedPose {
        TimedPose {
            t_ns,
            pose: Pose::new(x, y, 0.0),
        }
    }

    #[test]
    fn a_run_takes_the_poses_that_arrive_late_then_settles() {
        let mut r = TruthRecorder::new();
        r.pose(truth(T0 - 10 * MS, 0.0, 1.0));
        r.start_run(1, Waypoint::new(100.0, 0.0), 40.0);
        assert_eq!(r.metrics(1), None, "no odometry yet");
        for i in 0..=100u64 {
            r.odometry(1, odom(T0 + i * 10 * MS, i as f32 * 0.4));
        }
        // The tracker is 50 ms late: its last poses come after the run ended.
        for i in 0..=95u64 {
            r.pose(truth(T0 + i * 10 * MS, i as f32 * 0.4, 1.0));
        }
        let end = T0 + 1_000 * MS;
        r.end_run(1, end);
        for i in 96..=100u64 {
            r.pose(truth(T0 + i * 10 * MS, i as f32 * 0.4, 1.0));
        }
        // A pose long after the end is not the run's.
        r.pose(truth(end + 900 * MS, 0.0, 50.0));
        r.settle(end + 500 * MS);
        let open = r.metrics(1).expect("measured while settling");
        r.settle(end + SETTLE_NS);
        let m = r.metrics(1).expect("measured");
        assert_eq!(open, m);
        assert_eq!(m.samples, 101);
        assert!((m.avg_cross_track_error_mm - 1.0).abs() < 1e-4, "{m:?}");
        assert!((m.odometry_drift_mm.expect("end") - 1.0).abs() < 1e-4);
        assert!((m.final_position_error_mm.expect("end") - 60.0).abs() < 0.01);
        assert_eq!(r.received(), 103);
        assert_eq!(r.latest().map(|p| p.pose.y_mm), Some(50.0));
        assert_eq!(r.metrics(2), None);
    }
}
