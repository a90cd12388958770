//! What a run is and how its metrics are computed: one definition, used by the
//! daemon's live run records (`serve::fleet`) and by `hilare report` reading a log.
//!
//! Fed telemetry samples in order, a [`RunTracker`] finds the runs in them:
//! - a run starts at a `running` sample that does not continue one (the sample
//!   before was neither running nor paused, or the run before ended by a link
//!   loss) while a plan is known; it tracks that plan and the reference velocity
//!   in force at its start;
//! - each `running` sample is measured ([`hilare_firmware_link::metrics`], the
//!   paper's section 3) against the segment the robot is on: from the waypoint
//!   before the one it tracks (the run's start pose, for the first) to that one;
//! - it ends at the first sample that is neither running nor paused, at a sample
//!   whose robot clock went back (a new boot), or when told so ([`RunTracker::end`]).
//!
//! Pure: no clock, no I/O; the caller says which plan and what time.

use hilare_firmware_link::metrics::{cross_track_error_mm, RunMetrics};
use hilare_protocol::{RunState, Telemetry, Waypoint};
use serde::Serialize;
use utoipa::ToSchema;

/// How a run ended.
#[derive(Clone, Copy, Debug, Serialize, serde::Deserialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    /// It reached its final waypoint.
    Completed,
    /// Stopped before the end (or the robot went back to `ready`).
    Stopped,
    /// The robot faulted it.
    Faulted,
    /// A new boot, or the robot's clock went back: the run is gone with the old boot.
    RobotRestarted,
    /// The link to the robot was lost and the robot ended the run for it.
    LinkLost,
}

impl RunEnd {
    /// The name the API and reports give it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Completed => "completed",
            Self::Stopped => "stopped",
            Self::Faulted => "faulted",
            Self::RobotRestarted => "robot_restarted",
            Self::LinkLost => "link_lost",
        }
    }
}

impl std::fmt::Display for RunEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One run: its plan, its start, and its metrics so far.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Run<P> {
    plan: P,
    start: Waypoint,
    start_time_ms: u32,
    last_time_ms: u32,
    v_r_mm_s: f32,
    metrics: RunMetrics,
    end: Option<RunEnd>,
}

impl<P: AsRef<[Waypoint]>> Run<P> {
    /// The plan it tracks.
    pub(crate) fn plan(&self) -> &P {
        &self.plan
    }

    /// The reference velocity its velocity error is measured against.
    pub(crate) fn v_r_mm_s(&self) -> f32 {
        self.v_r_mm_s
    }

    /// Running samples measured.
    pub(crate) fn samples(&self) -> u32 {
        self.metrics.iterations()
    }

    /// Average cross-track error over its running samples.
    pub(crate) fn avg_cross_track_error_mm(&self) -> f64 {
        self.metrics.avg_cross_track_error_mm()
    }

    /// Average |v − v_r| over its running samples.
    pub(crate) fn avg_linear_velocity_error_mm_s(&self) -> f64 {
        self.metrics.avg_linear_velocity_error_mm_s()
    }

    /// Largest cross-track error.
    pub(crate) fn max_cross_track_error_mm(&self) -> f64 {
        self.metrics.max_cross_track_error_mm() as f64
    }

    /// Robot time from its first sample to its last, on the clock of one boot.
    pub(crate) fn duration_s(&self) -> f64 {
        self.last_time_ms.wrapping_sub(self.start_time_ms) as f64 / 1000.0
    }

    /// Robot time of `time_ms` since its start, seconds.
    pub(crate) fn elapsed_s(&self, time_ms: u32) -> f64 {
        time_ms.wrapping_sub(self.start_time_ms) as f64 / 1000.0
    }

    /// How it ended, once it has.
    pub(crate) fn end(&self) -> Option<RunEnd> {
        self.end
    }

    /// Whether it ended at its final waypoint.
    pub(crate) fn reached_final_waypoint(&self) -> bool {
        self.end == Some(RunEnd::Completed)
    }

    /// Where it started.
    pub(crate) fn start(&self) -> Waypoint {
        self.start
    }

    /// The segment (from, to) a sample of this run is on, by its waypoint index.
    pub(crate) fn segment(&self, t: &Telemetry) -> (Waypoint, Waypoint) {
        let plan = self.plan.as_ref();
        let i = (t.waypoint_index as usize).min(plan.len().saturating_sub(1));
        let target = plan.get(i).copied().unwrap_or(self.start);
        let from = match i.checked_sub(1) {
            Some(j) => plan[j],
            None => self.start,
        };
        (from, target)
    }

    /// Cross-track error of `t` against the segment it is on.
    fn cross_track_error_mm(&self, t: &Telemetry) -> f32 {
        let (from, target) = self.segment(t);
        cross_track_error_mm(&t.pose, &from, &target)
    }
}

/// What one sample did.
#[derive(Debug, PartialEq)]
pub(crate) struct Step<P> {
    /// A run started at this sample.
    pub started: bool,
    /// The sample was measured: its cross-track error.
    pub cross_track_error_mm: Option<f32>,
    /// The run that ended at this sample (it may have started at it too).
    pub ended: Option<Run<P>>,
}

/// Finds runs in a robot's telemetry and measures them; see the module docs.
#[derive(Clone, Debug)]
pub(crate) struct RunTracker<P> {
    prev: Option<RunState>,
    active: Option<Run<P>>,
    /// The last run was ended by a link loss: the next running sample starts a new one.
    ended_by_link_loss: bool,
    /// The link was lost during the active run: a fault now is the robot ending it for that.
    link_lost: bool,
}

impl<P> Default for RunTracker<P> {
    fn default() -> Self {
        Self {
            prev: None,
            active: None,
            ended_by_link_loss: false,
            link_lost: false,
        }
    }
}

impl<P: AsRef<[Waypoint]> + Clone> RunTracker<P> {
    /// No samples yet.
    pub(crate) fn new() -> Self {
        Self::default()
    }

    /// The run under way.
    pub(crate) fn active(&self) -> Option<&Run<P>> {
        self.active.as_ref()
    }

    /// Feeds one sample. `plan` is the plan a run starting here would track
    /// (none, or an empty one, starts no run), `v_r_mm_s` its reference velocity.
    pub(crate) fn sample(&mut self, t: &Telemetry, plan: Option<&P>, v_r_mm_s: f32) -> Step<P> {
        let mut step = Step {
            started: false,
            cross_track_error_mm: None,
            ended: None,
        };
        let running = t.state == RunState::Running;
        if matches!(t.state, RunState::Running | RunState::Paused) {
            // The run goes on: whatever link loss there was did not end it.
            self.link_lost = false;
        }
        let continues = matches!(self.prev, Some(RunState::Running | RunState::Paused))
            && !std::mem::take(&mut self.ended_by_link_loss);
        self.prev = Some(t.state);
        if running && !continues && self.active.is_none() {
            if let Some(plan) = plan.filter(|p| !p.as_ref().is_empty()) {
                self.active = Some(Run {
                    plan: plan.clone(),
                    start: Waypoint::new(t.pose.x_mm, t.pose.y_mm),
                    start_time_ms: t.time_ms,
                    last_time_ms: t.time_ms,
                    v_r_mm_s,
                    metrics: RunMetrics::new(),
                    end: None,
                });
                step.started = true;
            }
        }
        // Within one boot the robot's clock only moves on (wrapping after 49
        // days); one that went back belongs to a new boot.
        let clock_went_back = self
            .active
            .as_ref()
            .is_some_and(|run| t.time_ms.wrapping_sub(run.last_time_ms) > u32::MAX / 2);
        if clock_went_back {
            step.ended = self.finish(RunEnd::RobotRestarted);
            return step;
        }
        let link_lost = self.link_lost;
        let Some(run) = self.active.as_mut() else {
            return step;
        };
        run.last_time_ms = t.time_ms;
        if running {
            let xte = run.cross_track_error_mm(t);
            run.metrics.record(xte, t.v_mm_s, run.v_r_mm_s);
            step.cross_track_error_mm = Some(xte);
        }
        let end = match t.state {
            RunState::Running | RunState::Paused => None,
            RunState::Completed => Some(RunEnd::Completed),
            RunState::Stopped | RunState::Ready => Some(RunEnd::Stopped),
            RunState::Faulted if link_lost => Some(RunEnd::LinkLost),
            RunState::Faulted => Some(RunEnd::Faulted),
            // Only a restarted robot has no plan mid-run.
            RunState::NoPlan => Some(RunEnd::RobotRestarted),
        };
        if let Some(end) = end {
            step.ended = self.finish(end);
        }
        step
    }

    /// The link went during the active run; a fault before the next running
    /// or paused sample is then the robot ending the run for it. False without a run.
    pub(crate) fn link_lost(&mut self) -> bool {
        self.link_lost = self.active.is_some();
        self.link_lost
    }

    /// Ends the active run, if any, from outside the telemetry: a link loss
    /// that outlasted the robot's patience, or a new boot id.
    pub(crate) fn end(&mut self, end: RunEnd) -> Option<Run<P>> {
        let run = self.finish(end);
        if run.is_some() && end == RunEnd::LinkLost {
            self.ended_by_link_loss = true;
        }
        run
    }

    /// The one place a run ends.
    fn finish(&mut self, end: RunEnd) -> Option<Run<P>> {
        self.link_lost = false;
        let mut run = self.active.take()?;
        run.end = Some(end);
        Some(run)
    }
}

#[cfg(test)]
mod tests {
    use hilare_protocol::Pose;

    use super::*;

    type Plan = Vec<Waypoint>;

    fn plan() -> Plan {
        vec![Waypoint::new(100.0, 0.0), Waypoint::new(100.0, 100.0)]
    }

    fn sample(time_ms: u32, state: RunState, x_mm: f32, y_mm: f32, index: u16) -> Telemetry {
        Telemetry {
            time_ms,
            pose: Pose::new(x_mm, y_mm, 0.0),
            v_mm_s: 30.0,
            waypoint_index: index,
            state,
            ..Telemetry::default()
        }
    }

    fn feed(tr: &mut RunTracker<Plan>, t: Telemetry) -> Step<Plan> {
        tr.sample(&t, Some(&plan()), 40.0)
    }

    #[test]
    fn a_run_goes_from_the_first_running_sample_to_the_first_that_is_neither_running_nor_paused() {
        let mut tr = RunTracker::new();
        assert!(!feed(&mut tr, sample(0, RunState::Ready, 0.0, 0.0, 0)).started);
        let s = feed(&mut tr, sample(20, RunState::Running, 0.0, 2.0, 0));
        assert!(s.started);
        feed(&mut tr, sample(40, RunState::Running, 50.0, 4.0, 0));
        feed(&mut tr, sample(60, RunState::Paused, 60.0, 9.0, 0));
        // On the second segment, (100,0)→(100,100): 5 mm off.
        feed(&mut tr, sample(80, RunState::Running, 105.0, 50.0, 1));
        let end = feed(&mut tr, sample(100, RunState::Completed, 100.0, 100.0, 1));
        let run = end.ended.expect("the run ended");
        assert_eq!(run.end(), Some(RunEnd::Completed));
        assert!(run.reached_final_waypoint());
        assert_eq!(run.samples(), 3, "the running samples, not the paused one");
        assert!((run.duration_s() - 0.08).abs() < 1e-9);
        assert!((run.max_cross_track_error_mm() - 5.0).abs() < 1e-3);
        // (50, 4) from the line through (0, 2) and (100, 0): |(100, −2) × (50, 2)| / |(100, −2)|.
        let at_50 = 300.0 / 100.0_f64.hypot(2.0);
        let avg = (0.0 + at_50 + 5.0) / 3.0;
        assert!(
            (run.avg_cross_track_error_mm() - avg).abs() < 1e-3,
            "{} vs {avg}",
            run.avg_cross_track_error_mm()
        );
        assert!((run.avg_linear_velocity_error_mm_s() - 10.0).abs() < 1e-9);
        assert!(tr.active().is_none());
    }

    #[test]
    fn ready_counts_as_stopped_and_no_plan_as_a_restart() {
        for (state, end) in [
            (RunState::Stopped, RunEnd::Stopped),
            (RunState::Ready, RunEnd::Stopped),
            (RunState::Faulted, RunEnd::Faulted),
            (RunState::NoPlan, RunEnd::RobotRestarted),
        ] {
            let mut tr = RunTracker::new();
            feed(&mut tr, sample(0, RunState::Running, 0.0, 0.0, 0));
            let run = feed(&mut tr, sample(20, state, 0.0, 0.0, 0)).ended;
            assert_eq!(run.and_then(|r| r.end()), Some(end), "{state:?}");
        }
    }

    #[test]
    fn no_plan_no_run() {
        let mut tr: RunTracker<Plan> = RunTracker::new();
        let t = sample(0, RunState::Running, 0.0, 0.0, 0);
        assert!(!tr.sample(&t, None, 40.0).started);
        assert!(!tr.sample(&t, Some(&Vec::new()), 40.0).started);
        assert!(tr.active().is_none());
    }

    #[test]
    fn a_run_picked_up_mid_way_is_not_started_twice() {
        let mut tr = RunTracker::new();
        // The plan became known only once the robot was running: no run then,
        // nor on the next running sample (it continues a run not seen from its start).
        let t = sample(0, RunState::Running, 0.0, 0.0, 0);
        assert!(!tr.sample(&t, None, 40.0).started);
        assert!(!feed(&mut tr, sample(20, RunState::Running, 1.0, 0.0, 0)).started);
        feed(&mut tr, sample(40, RunState::Stopped, 1.0, 0.0, 0));
        assert!(feed(&mut tr, sample(60, RunState::Running, 1.0, 0.0, 0)).started);
    }

    #[test]
    fn a_clock_gone_back_ends_the_run_as_a_restart_with_the_old_boots_duration() {
        let mut tr = RunTracker::new();
        feed(&mut tr, sample(5_000, RunState::Running, 0.0, 0.0, 0));
        feed(&mut tr, sample(6_000, RunState::Running, 0.0, 0.0, 0));
        let s = feed(&mut tr, sample(100, RunState::Running, 0.0, 0.0, 0));
        let run = s.ended.expect("ended");
        assert_eq!(run.end(), Some(RunEnd::RobotRestarted));
        assert!((run.duration_s() - 1.0).abs() < 1e-9);
        assert_eq!(
            run.samples(),
            2,
            "the new boot's sample is not the old run's"
        );
        // That sample continues what looks like a run: no new one until the robot starts again.
        assert!(!feed(&mut tr, sample(120, RunState::Running, 0.0, 0.0, 0)).started);
    }

    #[test]
    fn the_clock_wrapping_within_a_boot_is_not_a_restart() {
        let mut tr = RunTracker::new();
        feed(
            &mut tr,
            sample(u32::MAX - 10, RunState::Running, 0.0, 0.0, 0),
        );
        let s = feed(&mut tr, sample(9, RunState::Running, 0.0, 0.0, 0));
        assert!(s.ended.is_none());
        assert!((tr.active().expect("on").duration_s() - 0.02).abs() < 1e-9);
    }

    #[test]
    fn a_fault_after_a_link_loss_is_recorded_as_the_link_loss() {
        let mut tr = RunTracker::new();
        feed(&mut tr, sample(0, RunState::Running, 0.0, 0.0, 0));
        assert!(tr.link_lost());
        let run = feed(&mut tr, sample(20, RunState::Faulted, 0.0, 0.0, 0)).ended;
        assert_eq!(run.and_then(|r| r.end()), Some(RunEnd::LinkLost));
        // A running sample between the loss and the fault: the run survived the loss.
        feed(&mut tr, sample(40, RunState::Running, 0.0, 0.0, 0));
        assert!(tr.link_lost());
        feed(&mut tr, sample(60, RunState::Running, 0.0, 0.0, 0));
        let run = feed(&mut tr, sample(80, RunState::Faulted, 0.0, 0.0, 0)).ended;
        assert_eq!(run.and_then(|r| r.end()), Some(RunEnd::Faulted));
    }

    #[test]
    fn a_run_ended_by_a_link_loss_gives_way_to_the_next_running_sample() {
        let mut tr = RunTracker::new();
        feed(&mut tr, sample(0, RunState::Running, 0.0, 0.0, 0));
        let run = tr.end(RunEnd::LinkLost).expect("ended");
        assert_eq!(run.end(), Some(RunEnd::LinkLost));
        assert!(tr.end(RunEnd::LinkLost).is_none(), "ends once");
        // The robot (a stock one, stopped by its driver) runs again when the link is back.
        assert!(feed(&mut tr, sample(2_000, RunState::Running, 0.0, 0.0, 0)).started);
        // A restart does not: its next sample still belongs to the old boot's run state.
        tr.end(RunEnd::RobotRestarted).expect("ended");
        assert!(!feed(&mut tr, sample(2_020, RunState::Running, 0.0, 0.0, 0)).started);
    }

    #[test]
    fn the_reference_velocity_is_the_one_in_force_at_the_start() {
        let mut tr = RunTracker::new();
        let p = plan();
        tr.sample(&sample(0, RunState::Running, 0.0, 0.0, 0), Some(&p), 30.0);
        tr.sample(&sample(20, RunState::Running, 0.0, 0.0, 0), Some(&p), 50.0);
        let run = tr
            .sample(
                &sample(40, RunState::Completed, 0.0, 0.0, 0),
                Some(&p),
                50.0,
            )
            .ended
            .expect("ended");
        assert_eq!(run.v_r_mm_s(), 30.0);
        assert!(run.avg_linear_velocity_error_mm_s().abs() < 1e-9);
    }

    #[test]
    fn names_are_the_apis() {
        for e in [
            RunEnd::Completed,
            RunEnd::Stopped,
            RunEnd::Faulted,
            RunEnd::RobotRestarted,
            RunEnd::LinkLost,
        ] {
            assert_eq!(
                serde_json::to_value(e).expect("serializes"),
                serde_json::Value::String(e.as_str().into())
            );
        }
    }
}
