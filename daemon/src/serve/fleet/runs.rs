//! Run bookkeeping: the runs a robot made, numbered, with the log file each
//! is in. What a run is and how it is measured is [`crate::run`]'s, shared
//! with `hilare report`.
//!
//! Only the last [`RUNS_KEPT`] ended runs are kept (in memory, and on disk by
//! [`super::run_store`]); older ones are in the MCAP logs, for `hilare report`.

use std::collections::VecDeque;
use std::sync::Arc;

use hilare_protocol::{Telemetry, Waypoint};

use super::view::RunView;
use crate::run::{Run, RunEnd, RunTracker};
use crate::truth::correct::Decision;
use crate::truth::{OdomSample, TimedPose, TruthInputStats, TruthRecorder};

/// What a run tracks, and how the API names it.
#[derive(Clone, Debug, PartialEq)]
struct RunLabel {
    run_id: u32,
    plan_id: u32,
    waypoints: Arc<Vec<Waypoint>>,
    log_file: String,
    start_log_ns: u64,
}

impl AsRef<[Waypoint]> for RunLabel {
    fn as_ref(&self) -> &[Waypoint] {
        &self.waypoints
    }
}

/// Ended runs a robot keeps, the newest: a daemon up for a day at a run every
/// 7 s would otherwise hold over 12,000 records per robot (about 30 MB), and
/// list them all in every `GET …/runs`.
pub(crate) const RUNS_KEPT: usize = 1000;

/// What is to be written to a robot's run store, in order.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum ToStore {
    /// A run started: its number is taken, even if the daemon dies before it ends.
    Started(u32),
    /// A run ended, with its ground truth settled: its record for good.
    Ended(Box<RunView>),
}

/// Why a run is not there.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Missing {
    /// Older than the oldest run kept (`oldest`): it is only in the logs.
    Forgotten {
        /// The oldest run kept.
        oldest: u32,
    },
    /// Not yet made, or never recorded.
    Unknown,
}

/// One page of runs, oldest first, and whether older kept runs are left.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RunsPage {
    /// The runs.
    pub runs: Vec<RunView>,
    /// Whether kept runs older than the page's first are left.
    pub more: bool,
}

/// One robot's runs: the last [`RUNS_KEPT`] ended, oldest first, and the one under way.
#[derive(Debug)]
pub(super) struct Runs {
    tracker: RunTracker<RunLabel>,
    ended: VecDeque<RunView>,
    next_run: u32,
    /// Ended runs whose ground truth may still change, to store once it has settled.
    unsettled: Vec<u32>,
    /// What is to be written to the run store, oldest first.
    to_store: Vec<ToStore>,
    /// True poses and the runs measured against them: plain data fed the
    /// receive times, so this stays as pure as the rest.
    truth: TruthRecorder,
    /// Receive time of the last sample, where a run ended from outside ended.
    last_log_ns: u64,
    /// Samples the robot sent during the run under way that never came.
    missed: u64,
}

impl Runs {
    /// None yet; the first is run 1.
    pub(super) fn new(truth: TruthRecorder) -> Self {
        Self::resume(truth, Vec::new(), 0)
    }

    /// These runs with those a daemon before this one kept (oldest first) instead,
    /// numbering on after `last_run_id`, the highest it ever gave.
    pub(super) fn resumed(self, kept: Vec<RunView>, last_run_id: u32) -> Self {
        Self::resume(self.truth, kept, last_run_id)
    }

    fn resume(truth: TruthRecorder, kept: Vec<RunView>, last_run_id: u32) -> Self {
        let mut ended: VecDeque<RunView> = kept.into();
        while ended.len() > RUNS_KEPT {
            ended.pop_front();
        }
        let highest = ended.iter().map(|r| r.run_id).max().unwrap_or(0);
        Self {
            tracker: RunTracker::new(),
            ended,
            next_run: highest.max(last_run_id).saturating_add(1),
            unsettled: Vec::new(),
            missed: 0,
            to_store: Vec::new(),
            truth,
            last_log_ns: 0,
        }
    }

    /// Hands every ended run not yet stored to the store as it stands (the daemon
    /// stops: its ground truth cannot change any more here).
    pub(super) fn store_unsettled(&mut self) {
        for id in std::mem::take(&mut self.unsettled) {
            if let Some(v) = self.ended.iter().rev().find(|v| v.run_id == id) {
                let mut v = v.clone();
                self.measured(&mut v);
                self.to_store.push(ToStore::Ended(Box::new(v)));
            }
        }
    }

    /// What is to be written to the run store since the last call, oldest first.
    pub(super) fn take_to_store(&mut self) -> Vec<ToStore> {
        std::mem::take(&mut self.to_store)
    }

    /// Whether a true pose received at `now_ns` is within the rate limit (counted if not).
    pub(super) fn admit_ground_truth(&mut self, now_ns: u64) -> bool {
        self.truth.admit(now_ns)
    }

    /// A true pose of the robot, received at `now_ns`; returns what to do about
    /// the robot's odometry when a correction is due, or why the pose was refused.
    pub(super) fn ground_truth(
        &mut self,
        p: TimedPose,
        now_ns: u64,
    ) -> Result<Option<Decision>, String> {
        self.truth.pose(p, now_ns)?;
        let d = self.truth.correction(now_ns);
        self.keep_settled();
        Ok(d)
    }

    /// A pose refused before it was parsed into one.
    pub(super) fn ground_truth_refused(&mut self, why: String) {
        self.truth.refused(why);
    }

    /// The correction sent last was acknowledged by the robot (`ok`), or not,
    /// at `now_ns`; says why if correction stopped for the run.
    pub(super) fn correction_applied(&mut self, ok: bool, now_ns: u64) -> Option<String> {
        self.truth.correction_applied(ok, now_ns)
    }

    /// What the ground-truth input has seen.
    pub(super) fn truth_stats(&self) -> &TruthInputStats {
        self.truth.stats()
    }

    /// Measures for good the runs whose ground truth has settled by `now_ns`.
    pub(super) fn settle(&mut self, now_ns: u64) {
        self.truth.settle(now_ns);
        self.keep_settled();
    }

    /// Writes each run's settled truth metrics and corrections into its record, once.
    fn keep_settled(&mut self) {
        for (id, m) in self.truth.take_settled() {
            if let Some(v) = self.ended.iter_mut().rev().find(|v| v.run_id == id) {
                v.ground_truth = m;
            }
        }
        for (id, c) in self.truth.take_settled_corrections() {
            if let Some(v) = self.ended.iter_mut().rev().find(|v| v.run_id == id) {
                v.correction = Some(c);
            }
        }
        // A record is stored once: when nothing more can change it.
        let truth = &self.truth;
        let (settled, open): (Vec<u32>, Vec<u32>) =
            self.unsettled.iter().partition(|&&id| !truth.is_open(id));
        self.unsettled = open;
        for id in settled {
            if let Some(v) = self.ended.iter().rev().find(|v| v.run_id == id) {
                let mut v = v.clone();
                v.ground_truth_settled = true;
                self.to_store.push(ToStore::Ended(Box::new(v)));
            }
        }
    }

    /// Feeds one sample, received at `log_ns` while the log went to `log_file`, after
    /// `missing` the robot sent that never came; a run starting here runs `plan` (id and
    /// waypoints) at `v_r_mm_s`. Returns the run it ended, if any.
    pub(super) fn sample(
        &mut self,
        t: &Telemetry,
        plan: Option<(u32, &Arc<Vec<Waypoint>>)>,
        v_r_mm_s: f32,
        log_ns: u64,
        log_file: &str,
        missing: u64,
    ) -> Option<RunView> {
        let label = match (self.tracker.active(), plan) {
            (None, Some((plan_id, waypoints))) => Some(RunLabel {
                run_id: self.next_run,
                plan_id,
                waypoints: waypoints.clone(),
                log_file: log_file.to_string(),
                start_log_ns: log_ns,
            }),
            _ => None,
        };
        let step = self.tracker.sample(t, label.as_ref(), v_r_mm_s);
        self.last_log_ns = log_ns;
        if step.started {
            // What went missing before its first sample is no part of it.
            self.missed = 0;
        } else if step.ended.is_some() || self.tracker.active().is_some() {
            self.missed += missing;
        }
        if step.started {
            self.to_store.push(ToStore::Started(self.next_run));
            self.next_run = self.next_run.saturating_add(1);
            if let Some(run) = self.tracker.active() {
                let last = run.plan().waypoints.last().copied().unwrap_or(run.start());
                self.truth
                    .start_run(run.plan().run_id, last, run.v_r_mm_s());
            }
        }
        // Every sample of a run, paused and the one ending it too (where odometry
        // ended it); only running ones are on a segment.
        if let Some(run) = step.ended.as_ref().or(self.tracker.active()) {
            let sample = OdomSample {
                t_ns: log_ns,
                pose: t.pose,
                segment: step.cross_track_error_mm.map(|_| run.segment(t)),
            };
            self.truth.odometry(run.plan().run_id, sample);
        }
        let ended = step.ended.map(|run| self.keep(run));
        self.truth.settle(log_ns);
        self.keep_settled();
        ended
    }

    /// The link went during the run under way (false: there is none).
    pub(super) fn link_lost(&mut self) -> bool {
        self.tracker.link_lost()
    }

    /// Ends the run under way, if any, as `end`.
    pub(super) fn end(&mut self, end: RunEnd) -> Option<RunView> {
        self.tracker.end(end).map(|run| self.keep(run))
    }

    /// The plan of the run under way.
    pub(super) fn active_plan_id(&self) -> Option<u32> {
        self.tracker.active().map(|r| r.plan().plan_id)
    }

    /// All runs kept, oldest first, the one under way last.
    #[cfg(test)]
    pub(super) fn all(&self) -> Vec<RunView> {
        self.page(None, usize::MAX).runs
    }

    /// The newest `limit` runs kept older than run `before` (all kept without
    /// it), oldest first, the one under way last: only these are copied.
    pub(super) fn page(&self, before: Option<u32>, limit: usize) -> RunsPage {
        let active = self.active_view();
        let newest_first = active
            .into_iter()
            .chain(self.ended.iter().rev().cloned())
            .filter(|r| before.is_none_or(|b| r.run_id < b));
        let mut runs: Vec<RunView> = newest_first.take(limit).collect();
        runs.reverse();
        let oldest_kept = self.ended.front().map(|r| r.run_id);
        let more = match (runs.first(), oldest_kept) {
            (Some(first), Some(oldest)) => oldest < first.run_id,
            // An empty page: runs older than `before` are left if the oldest kept is.
            (None, Some(oldest)) => limit == 0 && before.is_none_or(|b| oldest < b),
            (_, None) => false,
        };
        for run in &mut runs {
            self.measured(run);
        }
        RunsPage { runs, more }
    }

    /// Run `run_id`, or why it is not there.
    pub(super) fn get(&self, run_id: u32) -> Result<RunView, Missing> {
        let active = self.active_view();
        let found = active
            .into_iter()
            .chain(self.ended.iter().rev().cloned())
            .find(|r| r.run_id == run_id);
        match found {
            Some(mut run) => {
                self.measured(&mut run);
                Ok(run)
            }
            None => match self.ended.front() {
                Some(oldest) if run_id < oldest.run_id => Err(Missing::Forgotten {
                    oldest: oldest.run_id,
                }),
                _ => Err(Missing::Unknown),
            },
        }
    }

    /// True poses still arrive for a while after a run ends (a tracker's
    /// latency): until it settles, a run is measured as far as they go.
    fn measured(&self, run: &mut RunView) {
        let open = self.truth.is_open(run.run_id);
        if open {
            run.ground_truth = self.truth.metrics(run.run_id);
            run.correction = self.truth.correction_of(run.run_id);
        }
        // Derived, not kept: a run's truth is final once it has ended and left `open`.
        run.ground_truth_settled = !run.active && !open;
    }

    /// The run under way, with what it missed so far.
    fn active_view(&self) -> Option<RunView> {
        self.tracker.active().map(|r| RunView {
            samples_missed: self.missed,
            ..view(r)
        })
    }

    fn keep(&mut self, run: Run<RunLabel>) -> RunView {
        let mut v = view(&run);
        v.samples_missed = std::mem::take(&mut self.missed);
        self.truth.end_run(v.run_id, self.last_log_ns);
        v.ground_truth = self.truth.metrics(v.run_id);
        v.correction = self.truth.correction_of(v.run_id);
        self.ended.push_back(v.clone());
        if self.ended.len() > RUNS_KEPT {
            if let Some(old) = self.ended.pop_front() {
                // Forgotten before its truth settled (a thousand runs within a second):
                // stored as it stands, rather than not at all.
                if let Some(i) = self.unsettled.iter().position(|&id| id == old.run_id) {
                    self.unsettled.remove(i);
                    self.to_store.push(ToStore::Ended(Box::new(old)));
                }
            }
        }
        self.unsettled.push(v.run_id);
        self.keep_settled();
        v
    }
}

fn view(run: &Run<RunLabel>) -> RunView {
    let label = run.plan();
    RunView {
        run_id: label.run_id,
        plan_id: label.plan_id,
        active: run.end().is_none(),
        avg_cross_track_error_mm: run.avg_cross_track_error_mm(),
        avg_linear_velocity_error_mm_s: run.avg_linear_velocity_error_mm_s(),
        max_cross_track_error_mm: run.max_cross_track_error_mm(),
        duration_s: run.duration_s(),
        reached_final_waypoint: run.reached_final_waypoint(),
        end_state: run.end(),
        log_file: label.log_file.clone(),
        samples: run.samples(),
        samples_missed: 0,
        start_log_ns: label.start_log_ns,
        ground_truth: None,
        ground_truth_settled: false,
        correction: None,
    }
}
