//! `hilare report`: the paper's metrics and figures (10–12) for every run in an MCAP log.
//!
//! Reads both log formats (Foxglove's and ROS 2's, see [`crate::serve::log`]).
//! A robot is named by its id: a channel's `hilare_robot_id` where the ROS 2 format
//! records it (its topics carry the robot's ROS 2 name), else the topic's first part.
//! Runs are found in `/ROBOT/telemetry` (from the first `running` sample to
//! the first sample that is neither running nor paused); the plan is the one
//! whose id the samples carry (`plan_id`, matched to `/ROBOT/plan_mm` messages
//! anywhere in the file), or in logs from before that, the last `/ROBOT/plan`
//! message before the run starts. What a run is and its metrics are
//! [`crate::run`]'s, the definition the daemon's live run records use.
//!
//! Several files (a log directory) are read as one log, in time order: a run
//! that goes on across a rotation is one run. Runs carry the daemon's numbers,
//! from its `run N ended …` events in `/ROBOT/events`; a run without one (cut
//! off by the end of the log or a crash) is numbered on from its neighbours.

use std::collections::BTreeSet;

use hilare_protocol::{Pose, Telemetry, Waypoint};
use serde::Serialize;

use crate::serve::log::records::{self, Record};

use crate::run::{Run, RunTracker};
use crate::tools::svg::{Plot, Series};

/// The paper's reference velocity, for logs that did not record theirs.
const PAPER_V_R_MM_S: f64 = 40.0;

/// One run found in a log.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ReportRun {
    /// Robot id.
    pub robot: String,
    /// The daemon's run id (`run_id` in the API): from its `run N ended` event, else
    /// counted on from the runs around it (from 1 in logs with no such event).
    pub run: u32,
    /// Daemon receive time of the first running sample, ns since the epoch.
    pub start_log_ns: u64,
    /// Waypoints of the plan run.
    pub waypoints: usize,
    /// Average cross-track error.
    pub avg_cross_track_error_mm: f64,
    /// Average |v − v_r|.
    pub avg_linear_velocity_error_mm_s: f64,
    /// Largest cross-track error.
    pub max_cross_track_error_mm: f64,
    /// Robot time from start to end.
    pub duration_s: f64,
    /// Whether it ended `completed`.
    pub reached_final_waypoint: bool,
    /// How it ended, or `unfinished` if the log stops first.
    pub end_state: String,
    /// The same run against the true poses in `/ROBOT/ground_truth`, if the log has any for it.
    pub ground_truth: Option<crate::truth::GroundTruthMetrics>,
    #[serde(skip)]
    plan: Vec<Waypoint>,
    #[serde(skip)]
    path: Vec<(f64, f64)>,
    #[serde(skip)]
    velocity_error: Vec<(f64, f64)>,
}

impl ReportRun {
    /// The plan run, as (x, y) in mm.
    pub fn planned_mm(&self) -> Vec<(f64, f64)> {
        self.plan
            .iter()
            .map(|w| (w.x_mm as f64, w.y_mm as f64))
            .collect()
    }

    /// The driven path (odometry), as (x, y) in mm.
    pub fn driven_mm(&self) -> &[(f64, f64)] {
        &self.path
    }
}

/// A run being measured: its number, start, and the series for its figures.
struct Open {
    run: u32,
    start_log_ns: u64,
    path: Vec<(f64, f64)>,
    velocity_error: Vec<(f64, f64)>,
    /// Odometry through the run (receive time, pose, segment while running), to pair with truth.
    odom: Vec<crate::truth::OdomSample>,
}

/// The robot (id) whose own topic a channel is, and the topic's part after the robot:
/// `/sim_1/telemetry` of a ROS 2 log is (`sim-1`, `telemetry`).
fn robot_topic<'a>(channel: &'a mcap::Channel<'_>) -> Option<(&'a str, &'a str)> {
    let (name, leaf) = channel.topic.strip_prefix('/')?.split_once('/')?;
    // Logs from before ROS 2 names, and Foxglove's format, name the robot by its id in the topic.
    let id = channel
        .metadata
        .get(crate::serve::log::ros2::ROBOT_ID_KEY)
        .map_or(name, String::as_str);
    Some((id, leaf))
}

/// Whether a channel is `robot`'s `leaf` topic (`telemetry`, `plan_mm`, …).
fn is_topic(channel: &mcap::Channel<'_>, robot: &str, leaf: &str) -> bool {
    robot_topic(channel) == Some((robot, leaf))
}

/// Robots with telemetry in a log.
pub fn robots(bytes: &[u8]) -> anyhow::Result<Vec<String>> {
    robots_of(mcap::MessageStream::new(bytes)?)
}

fn robots_of<'a, M: std::borrow::Borrow<mcap::Message<'a>>>(
    messages: impl Iterator<Item = mcap::McapResult<M>>,
) -> anyhow::Result<Vec<String>> {
    let mut set = BTreeSet::new();
    for m in messages {
        let Ok(m) = m else { break };
        if let Some((robot, "telemetry")) = robot_topic(&m.borrow().channel) {
            set.insert(robot.to_string());
        }
    }
    Ok(set.into_iter().collect())
}

/// MCAP files read as one log: in the order given, each up to its first damaged record.
#[derive(Clone, Debug)]
pub struct LogFiles {
    paths: Vec<std::path::PathBuf>,
}

impl LogFiles {
    /// The files `paths` name, each a file or a directory (its `.mcap` files), in time
    /// order (of their first message, then by name). A ROS 2 file (`…-ros2.mcap`) whose
    /// Foxglove twin is among them is left out: the two hold the same runs.
    pub fn open(paths: &[std::path::PathBuf]) -> anyhow::Result<Self> {
        use anyhow::Context;
        let mut files = Vec::new();
        for p in paths {
            let meta =
                std::fs::metadata(p).with_context(|| format!("cannot read {}", p.display()))?;
            if meta.is_dir() {
                let mut found = 0;
                for entry in std::fs::read_dir(p)
                    .with_context(|| format!("cannot read the directory {}", p.display()))?
                {
                    let path = entry?.path();
                    if path.extension().is_some_and(|e| e == "mcap") && path.is_file() {
                        files.push(path);
                        found += 1;
                    }
                }
                anyhow::ensure!(found > 0, "no .mcap files in {}", p.display());
            } else {
                files.push(p.clone());
            }
        }
        let names: BTreeSet<std::path::PathBuf> = files.iter().cloned().collect();
        files.retain(|f| {
            let twin = f
                .to_str()
                .and_then(|s| s.strip_suffix("-ros2.mcap"))
                .map(|base| std::path::PathBuf::from(format!("{base}.mcap")));
            !twin.is_some_and(|t| names.contains(&t))
        });
        files.dedup();
        let mut keyed = Vec::new();
        for f in files {
            let mut head = [0u8; 8];
            let ok = std::fs::File::open(&f)
                .and_then(|mut r| std::io::Read::read_exact(&mut r, &mut head))
                .with_context(|| format!("cannot read {}", f.display()))
                .map(|_| head.starts_with(mcap::MAGIC));
            anyhow::ensure!(ok?, "{} is not an MCAP file", f.display());
            let first = Self::messages_of(&f)?
                .next()
                .and_then(Result::ok)
                .map_or(u64::MAX, |m| m.log_time);
            keyed.push((first, f));
        }
        keyed.sort();
        Ok(Self {
            paths: keyed.into_iter().map(|(_, f)| f).collect(),
        })
    }

    /// These files, read in this order, unchecked (a missing one is an error when read).
    pub fn in_order(paths: Vec<std::path::PathBuf>) -> Self {
        Self { paths }
    }

    /// The files, in the order they are read.
    pub fn paths(&self) -> &[std::path::PathBuf] {
        &self.paths
    }

    fn messages_of(
        path: &std::path::Path,
    ) -> anyhow::Result<mcap::io::MessageReader<std::io::BufReader<std::fs::File>>> {
        let f = std::fs::File::open(path)
            .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        Ok(mcap::io::MessageReader::new(std::io::BufReader::new(f)))
    }

    /// Every message, file after file; a file's damaged tail ends that file only.
    fn messages(
        &self,
    ) -> anyhow::Result<impl Iterator<Item = mcap::McapResult<mcap::Message<'static>>>> {
        let readers = self
            .paths
            .iter()
            .map(|p| Self::messages_of(p))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(readers
            .into_iter()
            .flat_map(|r| r.map_while(Result::ok))
            .map(Ok))
    }

    /// Robots with telemetry in any of the files.
    pub fn robots(&self) -> anyhow::Result<Vec<String>> {
        robots_of(self.messages()?)
    }

    /// Every run of `robot` in the files, as [`runs`] finds them in one.
    pub fn runs(&self, robot: &str, v_r_mm_s: Option<f64>) -> anyhow::Result<Vec<ReportRun>> {
        runs_from(|| self.messages(), robot, v_r_mm_s, None)
    }
}

/// What a daemon's `run N ended …` event says: N, and how the run ended where it says.
type EndSaid = (u32, Option<&'static str>);

/// A daemon's `run N ended …` event: N, and how it ended where it says.
fn ended_run(message: &str) -> Option<EndSaid> {
    let rest = message.strip_prefix("run ")?;
    let (n, rest) = rest.split_once(' ')?;
    let how = rest.strip_prefix("ended")?;
    let end = [
        "completed",
        "stopped",
        "faulted",
        "robot_restarted",
        "link_lost",
    ]
    .into_iter()
    .find(|e| how.starts_with(&format!(" ({e})")))
    .or_else(|| how.starts_with(" by the link loss").then_some("link_lost"))
    .or_else(|| {
        how.starts_with(": the robot restarted")
            .then_some("robot_restarted")
    });
    Some((n.parse().ok()?, end))
}

/// The daemon's end of a run, where it said it, as its run record has it: the log may
/// be cut off before the end shows (the daemon ended the run as it stopped), or the
/// next daemon's file take the run on (a robot that restarted meanwhile).
fn end_from_event(r: &mut ReportRun, end: Option<&str>) {
    if let Some(end) = end {
        r.end_state = end.to_string();
    }
}

/// Gives each run (in order) the daemon's number: that of the first `run N ended` event
/// (`ends`: log time, N and how) between its start and the next run's, else one on from
/// the run before (or, before the first numbered one, one less than the run after).
fn number(out: &mut [ReportRun], ends: &[(u64, EndSaid)]) {
    let starts: Vec<u64> = out.iter().map(|r| r.start_log_ns).collect();
    let mut ids: Vec<Option<u32>> = Vec::new();
    for (i, &from) in starts.iter().enumerate() {
        let until = starts.get(i + 1).copied().unwrap_or(u64::MAX);
        let said = ends.iter().find(|&&(t, _)| t >= from && t < until);
        if let Some(&(_, (_, end))) = said {
            end_from_event(&mut out[i], end);
        }
        ids.push(said.map(|&(_, (n, _))| n));
    }
    // Before the first numbered run: counted back from it (never below 1).
    if let Some(first) = ids.iter().position(Option::is_some) {
        for i in (0..first).rev() {
            ids[i] = ids[i + 1].map(|n| n.saturating_sub(1).max(1));
        }
    }
    let mut last = 0u32;
    for (r, id) in out.iter_mut().zip(ids) {
        let n = id.unwrap_or(last.saturating_add(1));
        r.run = n;
        last = n;
    }
}

/// The report of a run, ended or (still active) cut short by the end of the log.
fn finish(
    robot: &str,
    o: Open,
    run: &Run<Vec<Waypoint>>,
    truth: &[crate::truth::TimedPose],
) -> ReportRun {
    let last = run.plan().last().copied().unwrap_or(run.start());
    let ground_truth =
        crate::truth::metrics::ground_truth_metrics(&o.odom, truth, last, run.v_r_mm_s());
    ReportRun {
        ground_truth,
        robot: robot.to_string(),
        run: o.run,
        start_log_ns: o.start_log_ns,
        waypoints: run.plan().len(),
        avg_cross_track_error_mm: run.avg_cross_track_error_mm(),
        avg_linear_velocity_error_mm_s: run.avg_linear_velocity_error_mm_s(),
        max_cross_track_error_mm: run.max_cross_track_error_mm(),
        duration_s: run.duration_s(),
        reached_final_waypoint: run.reached_final_waypoint(),
        end_state: run
            .end()
            .map_or_else(|| "unfinished".to_string(), |e| e.to_string()),
        plan: run.plan().clone(),
        path: o.path,
        velocity_error: o.velocity_error,
    }
}

/// Every run of `robot` in a log. Reads up to the first damaged record, so a
/// file still being written, or cut short by a crash, gives what it holds.
///
/// Velocity error is measured against `v_r_mm_s` if given, else against the
/// reference velocity the log recorded with each sample, else (logs from
/// before it was recorded) against the paper's 40 mm/s.
pub fn runs(bytes: &[u8], robot: &str, v_r_mm_s: Option<f64>) -> anyhow::Result<Vec<ReportRun>> {
    runs_from(
        || Ok(mcap::MessageStream::new(bytes)?),
        robot,
        v_r_mm_s,
        None,
    )
}

/// The run of `robot` whose first sample was logged nearest `start_log_ns` (within 1 s),
/// streamed from the file (memory: about a chunk, not the file) and read no further than its end.
pub fn run_in_file(
    path: &std::path::Path,
    robot: &str,
    start_log_ns: u64,
) -> anyhow::Result<Option<ReportRun>> {
    run_in_files(
        &LogFiles {
            paths: vec![path.to_path_buf()],
        },
        robot,
        start_log_ns,
    )
}

/// [`run_in_file`] over files read one after the other (a run's file and those the log
/// rotated to after it): a run that went on across a rotation is read whole.
pub fn run_in_files(
    files: &LogFiles,
    robot: &str,
    start_log_ns: u64,
) -> anyhow::Result<Option<ReportRun>> {
    let open = || files.messages();
    let window = Window {
        from_ns: start_log_ns.saturating_sub(1_000_000_000),
        to_ns: start_log_ns.saturating_add(1_000_000_000),
    };
    let found = runs_from(open, robot, None, Some(window))?;
    Ok(found
        .into_iter()
        .min_by_key(|r| r.start_log_ns.abs_diff(start_log_ns))
        .filter(|r| r.start_log_ns.abs_diff(start_log_ns) < 1_000_000_000))
}

/// Runs starting in this span of log time are wanted; reading stops after the first ends.
#[derive(Clone, Copy)]
struct Window {
    from_ns: u64,
    to_ns: u64,
}

fn runs_from<'a, I, M>(
    messages: impl Fn() -> anyhow::Result<I>,
    robot: &str,
    v_r_mm_s: Option<f64>,
    window: Option<Window>,
) -> anyhow::Result<Vec<ReportRun>>
where
    I: Iterator<Item = mcap::McapResult<M>>,
    M: std::borrow::Borrow<mcap::Message<'a>>,
{
    let is_plan =
        |c: &mcap::Channel<'_>| is_topic(c, robot, "plan_mm") || is_topic(c, robot, "plan");
    let mut truth = Vec::new();
    // The daemon's numbers for its runs, where it said them.
    let mut rosout: Vec<(u64, String, EndSaid)> = Vec::new();
    // What the robot's events are named: its id, and its ROS 2 name in that format.
    let mut names: BTreeSet<String> = BTreeSet::from([robot.to_string()]);
    // Every plan by id first: a run's first sample may come before its plan's message.
    let mut by_id: std::collections::HashMap<u32, Vec<Waypoint>> = Default::default();
    for m in messages()? {
        let Ok(m) = m else { break };
        let m = m.borrow();
        if is_topic(&m.channel, robot, "ground_truth") {
            truth.extend(true_pose(m));
            continue;
        }
        if is_topic(&m.channel, robot, "events") || m.channel.topic == "/rosout" {
            if let Some(Record::Event { name, message }) = decode_message(m) {
                if let Some(end) = ended_run(&message) {
                    // The ROS 2 format's events are all in /rosout, named by the robot's ROS 2 name.
                    rosout.push((m.log_time, name, end));
                }
            }
            continue;
        }
        if let Some((id, _)) = robot_topic(&m.channel) {
            if id == robot {
                if let Some((name, _)) = m.channel.topic.trim_start_matches('/').split_once('/') {
                    if !names.contains(name) {
                        names.insert(name.to_string());
                    }
                }
            }
        }
        if !is_plan(&m.channel) {
            continue;
        }
        if let Some(Record::Plan {
            plan_id: Some(id),
            waypoints,
        }) = decode_message(m)
        {
            by_id.insert(id, waypoints);
        }
    }
    truth.sort_by_key(|p: &crate::truth::TimedPose| p.t_ns);
    let ends: Vec<(u64, EndSaid)> = rosout
        .into_iter()
        .filter(|(_, name, _)| names.contains(name))
        .map(|(t, _, n)| (t, n))
        .collect();
    let mut plan: Vec<Waypoint> = Vec::new();
    let mut tracker: RunTracker<Vec<Waypoint>> = RunTracker::new();
    let mut open: Option<Open> = None;
    let mut out = Vec::new();
    let mut count = 0;
    for m in messages()? {
        let Ok(m) = m else { break };
        let m = m.borrow();
        if let Some(w) = window {
            if m.log_time > w.to_ns && open.is_none() {
                break;
            }
        }
        let telemetry = is_topic(&m.channel, robot, "telemetry");
        if !telemetry && !is_plan(&m.channel) {
            continue;
        }
        let rec = match decode_message(m) {
            Some(Record::Plan { waypoints, .. }) => {
                plan = waypoints;
                continue;
            }
            Some(Record::Telemetry(t)) if telemetry => t,
            _ => continue,
        };
        let sample = Telemetry {
            time_ms: rec.robot_time_ms,
            pose: Pose::new(rec.x_mm, rec.y_mm, rec.theta_rad),
            v_mm_s: rec.v_mm_s,
            omega_rad_s: rec.omega_rad_s,
            waypoint_index: rec.waypoint_index,
            state: rec.state,
            ..Telemetry::default()
        };
        let v_r = v_r_mm_s
            .or(rec.v_r_mm_s.map(f64::from))
            .unwrap_or(PAPER_V_R_MM_S);
        // The run's own plan when the log says which (logs from before it: the last plan message).
        let run_plan = rec.plan_id.and_then(|id| by_id.get(&id)).unwrap_or(&plan);
        let step = tracker.sample(&sample, Some(run_plan), v_r as f32);
        if step.started {
            count += 1;
            // A run before the window: counted, so later runs keep their numbers, not reported.
            if window.is_none_or(|w| m.log_time >= w.from_ns) {
                open = Some(Open {
                    run: count,
                    start_log_ns: m.log_time,
                    path: Vec::new(),
                    velocity_error: Vec::new(),
                    odom: Vec::new(),
                });
            }
        }
        if let Some(o) = open.as_mut() {
            // Every sample of the run, paused and the one ending it too (where odometry
            // ended it); only running ones are on a segment.
            if let Some(run) = step.ended.as_ref().or(tracker.active()) {
                o.odom.push(crate::truth::OdomSample {
                    t_ns: m.log_time,
                    pose: sample.pose,
                    segment: step.cross_track_error_mm.map(|_| run.segment(&sample)),
                });
            }
        }
        if let (Some(o), Some(_)) = (open.as_mut(), step.cross_track_error_mm) {
            let run = step.ended.as_ref().or(tracker.active());
            if let Some(run) = run {
                o.path
                    .push((sample.pose.x_mm as f64, sample.pose.y_mm as f64));
                o.velocity_error.push((
                    run.elapsed_s(sample.time_ms),
                    (sample.v_mm_s - run.v_r_mm_s()) as f64,
                ));
            }
        }
        if let Some(run) = &step.ended {
            if let Some(o) = open.take() {
                out.push(finish(robot, o, run, &truth));
            }
        }
    }
    if let (Some(o), Some(run)) = (open.take(), tracker.active()) {
        out.push(finish(robot, o, run, &truth));
    }
    if window.is_none() {
        number(&mut out, &ends);
    } else {
        // Only the window's runs are here: a run keeps its count unless the daemon said its number.
        for r in &mut out {
            let after = ends.iter().find(|&&(t, _)| t >= r.start_log_ns);
            if let Some(&(_, (n, end))) = after {
                r.run = n;
                end_from_event(r, end);
            }
        }
    }
    Ok(out)
}

/// One of hilare's records, whichever format the file is in.
fn decode_message(m: &mcap::Message<'_>) -> Option<Record> {
    let schema = m.channel.schema.as_ref()?;
    records::decode(&schema.name, &m.channel.message_encoding, &m.data)
}

/// A `/ROBOT/ground_truth` message (either format) back as a pose at its capture time.
fn true_pose(m: &mcap::Message<'_>) -> Option<crate::truth::TimedPose> {
    let schema = m.channel.schema.as_ref()?;
    let (t_ns, pose) = records::decode_pose(&schema.name, &m.channel.message_encoding, &m.data)?;
    Some(crate::truth::TimedPose { t_ns, pose })
}

/// The paper's figures (Table 3) for the trajectory the run drove, when it is one of the
/// paper's: one line for a report to print beside the run's own.
pub fn paper_line(r: &ReportRun) -> Option<String> {
    let reference = crate::tools::paper::reference();
    let row = reference.row_for(&r.plan)?;
    Some(format!(
        "paper, Table 3, {} (a real e-puck, measured by an overhead camera): average cross-track error {:.2} mm, average velocity error {:.2} mm/s",
        row.trajectory, row.avg_cross_track_error_mm, row.avg_linear_velocity_error_mm_s
    ))
}

/// One line of a run's metrics against ground truth.
pub fn ground_truth_line(g: &crate::truth::GroundTruthMetrics) -> String {
    let opt = |v: Option<f64>| v.map_or("unknown".to_string(), |v| format!("{v:.2} mm"));
    format!(
        "against ground truth ({} poses, {:.0} % of the run covered): average cross-track error {}, average velocity error {}, final position error {}, odometry drift {}",
        g.samples,
        g.coverage * 100.0,
        opt(g.avg_cross_track_error_mm),
        g.avg_linear_velocity_error_mm_s
            .map_or("unknown".to_string(), |v| format!("{v:.2} mm/s")),
        opt(g.final_position_error_mm),
        opt(g.odometry_drift_mm)
    )
}

/// Planned waypoints against the driven path (like the paper's figures 10a–12a).
pub fn path_svg(r: &ReportRun) -> String {
    let plan = r.planned_mm();
    let title = format!(
        "{} run {}: average cross-track error {:.2} mm",
        r.robot, r.run, r.avg_cross_track_error_mm
    );
    Plot {
        title: &title,
        x_label: "x (mm)",
        y_label: "y (mm)",
        series: vec![
            Series {
                label: "planned waypoints",
                points: &plan,
                color: "#64748b",
                line: true,
                radius: 3.0,
            },
            Series {
                label: "waypoints",
                points: &plan,
                color: "#334155",
                line: false,
                radius: 3.5,
            },
            Series {
                label: "driven path (odometry)",
                points: &r.path,
                color: "#16a34a",
                line: true,
                radius: 1.0,
            },
        ],
        equal_axes: true,
    }
    .render(640.0, 560.0)
}

/// Linear velocity error over time (like the paper's figures 10b–12b).
pub fn velocity_svg(r: &ReportRun) -> String {
    let title = format!(
        "{} run {}: average linear velocity error {:.2} mm/s",
        r.robot, r.run, r.avg_linear_velocity_error_mm_s
    );
    Plot {
        title: &title,
        x_label: "time (s)",
        y_label: "v − v_r (mm/s)",
        series: vec![Series {
            label: "linear velocity error",
            points: &r.velocity_error,
            color: "#2563eb",
            line: true,
            radius: 1.0,
        }],
        equal_axes: false,
    }
    .render(640.0, 360.0)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use hilare_protocol::{Pose, RunState, Telemetry};

    use super::*;
    use crate::serve::log::item::LogItem;
    use crate::serve::log::ros2::ROBOT_ID_KEY;
    use crate::serve::log::writer::McapLogger;
    use crate::serve::log::LogFormat;
    use crate::serve::ros_name::RosNames;

    /// The files of a log written in both formats: Foxglove's, then ROS 2's.
    fn both_files(dir: &std::path::Path, log: McapLogger) -> [Vec<u8>; 2] {
        let fox = dir.join(log.current_file());
        log.finish().expect("finishes");
        let name = fox.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let ros = dir.join(name.replace(".mcap", "-ros2.mcap"));
        [
            std::fs::read(fox).expect("foxglove file"),
            std::fs::read(ros).expect("ros2 file"),
        ]
    }

    fn both_formats(dir: &std::path::Path) -> McapLogger {
        both_formats_named(dir, Default::default())
    }

    fn both_formats_named(dir: &std::path::Path, names: RosNames) -> McapLogger {
        McapLogger::start_formats(
            dir,
            &[LogFormat::Foxglove, LogFormat::Ros2],
            names,
            u64::MAX / 2,
            Duration::from_secs(3600),
            Vec::new(),
            crate::serve::log::item::TICK,
        )
        .expect("starts")
    }

    /// A log of one run at a steady 30 mm/s along x, with `v_r_mm_s` recorded.
    fn log_of_a_run(v_r_mm_s: f32) -> [Vec<u8>; 2] {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = both_formats(dir.path());
        log_run(&log, "r", v_r_mm_s);
        both_files(dir.path(), log)
    }

    /// One run of `robot`: a plan, then 100 samples at a steady 30 mm/s along x.
    fn log_run(log: &McapLogger, robot: &str, v_r_mm_s: f32) {
        log.log(LogItem::Plan {
            robot: robot.into(),
            log_ns: 1,
            plan_id: 1,
            waypoints: Arc::new(vec![Waypoint::new(0.0, 0.0), Waypoint::new(300.0, 0.0)]),
        });
        for k in 0..100u32 {
            let state = if k < 99 {
                RunState::Running
            } else {
                RunState::Completed
            };
            log.log(LogItem::Telemetry {
                robot: robot.into(),
                log_ns: 2 + k as u64 * 20_000_000,
                telemetry: Telemetry {
                    time_ms: k * 20,
                    pose: Pose::new(k as f32 * 0.6, 0.0, 0.0),
                    v_mm_s: 30.0,
                    waypoint_index: 1,
                    state,
                    ..Telemetry::default()
                },
                v_r_mm_s,
                plan_id: Some(1),
            });
        }
    }

    #[test]
    fn both_formats_of_a_run_give_the_same_report() {
        let [fox, ros] = log_of_a_run(35.0);
        let a = runs(&fox, "r", None).expect("foxglove report");
        let b = runs(&ros, "r", None).expect("ros2 report");
        assert_eq!(a.len(), 1);
        assert_eq!(a, b);
        assert_eq!(a[0].waypoints, 2);
        assert!((a[0].avg_linear_velocity_error_mm_s - 5.0).abs() < 1e-6);
        assert_eq!(robots(&ros).expect("robots"), ["r"]);
    }

    #[test]
    fn a_ros_2_log_calls_robots_by_their_ros_names_and_the_report_by_their_ids() {
        let dir = tempfile::tempdir().expect("tempdir");
        let names = RosNames::new([("epuck-4711".to_string(), "lab_bot".to_string())]);
        let log = both_formats_named(dir.path(), names);
        // One robot named in the config, one by the rule alone.
        log_run(&log, "epuck-4711", 35.0);
        log_run(&log, "sim-1", 35.0);
        let [fox, ros] = both_files(dir.path(), log);
        let summary = mcap::Summary::read(&ros).expect("valid").expect("summary");
        let mut topics: Vec<(&str, Option<&str>)> = summary
            .channels
            .values()
            .map(|c| {
                let id = c.metadata.get(ROBOT_ID_KEY).map(String::as_str);
                (c.topic.as_str(), id)
            })
            .collect();
        topics.sort_unstable();
        assert_eq!(
            topics,
            [
                ("/lab_bot/odom", Some("epuck-4711")),
                ("/lab_bot/plan", Some("epuck-4711")),
                ("/lab_bot/plan_mm", Some("epuck-4711")),
                ("/lab_bot/telemetry", Some("epuck-4711")),
                ("/sim_1/odom", Some("sim-1")),
                ("/sim_1/plan", Some("sim-1")),
                ("/sim_1/plan_mm", Some("sim-1")),
                ("/sim_1/telemetry", Some("sim-1")),
                ("/tf", None),
            ]
        );
        assert_eq!(robots(&ros).expect("robots"), ["epuck-4711", "sim-1"]);
        assert_eq!(robots(&fox).expect("robots"), ["epuck-4711", "sim-1"]);
        for robot in ["epuck-4711", "sim-1"] {
            let a = runs(&fox, robot, None).expect("foxglove report");
            let b = runs(&ros, robot, None).expect("ros2 report");
            assert_eq!(a.len(), 1, "{robot}");
            assert_eq!(a, b, "{robot}");
            assert_eq!(b[0].robot, robot);
        }
        assert!(runs(&ros, "lab_bot", None).expect("report").is_empty());
    }

    #[test]
    fn a_run_is_matched_to_its_own_plan_even_when_its_message_comes_late() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = both_formats(dir.path());
        let plan = |log_ns, plan_id, n: usize| LogItem::Plan {
            robot: "r".into(),
            log_ns,
            plan_id,
            waypoints: Arc::new(
                (0..n)
                    .map(|i| Waypoint::new(i as f32 * 10.0, 0.0))
                    .collect(),
            ),
        };
        let sample = |k: u64, state| LogItem::Telemetry {
            robot: "r".into(),
            log_ns: 1_000 + k * 20_000_000,
            telemetry: Telemetry {
                time_ms: k as u32 * 20,
                state,
                ..Telemetry::default()
            },
            v_r_mm_s: 40.0,
            plan_id: Some(22),
        };
        log.log(plan(1, 11, 2));
        // Plan 22 started at once: its first sample 40 ms before its plan message.
        log.log(sample(0, RunState::Running));
        log.log(sample(1, RunState::Running));
        log.log(plan(1_000 + 40_000_000, 22, 5));
        log.log(sample(2, RunState::Running));
        log.log(sample(3, RunState::Completed));
        for bytes in both_files(dir.path(), log) {
            let found = runs(&bytes, "r", None).expect("report");
            assert_eq!(found.len(), 1);
            assert_eq!(
                found[0].waypoints, 5,
                "plan 22's five waypoints, not plan 11's two"
            );
        }
    }

    #[test]
    fn a_run_is_streamed_from_its_file_and_only_its_run() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(
            dir.path(),
            u64::MAX / 2,
            Duration::from_secs(3600),
            Vec::new(),
        )
        .expect("starts");
        log.log(LogItem::Plan {
            robot: "r".into(),
            log_ns: 1,
            plan_id: 1,
            waypoints: Arc::new(vec![Waypoint::new(0.0, 0.0), Waypoint::new(300.0, 0.0)]),
        });
        // Two runs, 10 s apart in log time, of 20 and 40 samples.
        for (t0, n) in [(10_000_000_000u64, 20u32), (20_000_000_000, 40)] {
            for k in 0..=n {
                log.log(LogItem::Telemetry {
                    robot: "r".into(),
                    log_ns: t0 + k as u64 * 20_000_000,
                    telemetry: Telemetry {
                        time_ms: k * 20,
                        state: if k < n {
                            RunState::Running
                        } else {
                            RunState::Completed
                        },
                        waypoint_index: 1,
                        ..Telemetry::default()
                    },
                    v_r_mm_s: 40.0,
                    plan_id: Some(1),
                });
            }
        }
        let file = dir.path().join(log.current_file());
        log.finish().expect("finishes");
        let all = runs(&std::fs::read(&file).expect("read"), "r", None).expect("report");
        assert_eq!(all.len(), 2);
        let second = run_in_file(&file, "r", 20_000_000_000)
            .expect("reads")
            .expect("found");
        assert_eq!(
            second, all[1],
            "the same run as from the whole file, numbered as there"
        );
        assert_eq!(
            run_in_file(&file, "r", 15_000_000_000).expect("reads"),
            None
        );
    }

    /// Samples `ks` of robot `r` at 20 ms each, running, the last one `last`.
    fn samples(log: &McapLogger, ks: std::ops::RangeInclusive<u32>, last: RunState) {
        let end = *ks.end();
        for k in ks {
            log.log(LogItem::Telemetry {
                robot: "r".into(),
                log_ns: 1_000_000_000_000 + k as u64 * 20_000_000,
                telemetry: Telemetry {
                    time_ms: k * 20,
                    pose: Pose::new(k as f32 * 0.6, 0.0, 0.0),
                    v_mm_s: 30.0,
                    waypoint_index: 1,
                    state: if k == end { last } else { RunState::Running },
                    ..Telemetry::default()
                },
                v_r_mm_s: 30.0,
                plan_id: Some(1),
            });
        }
    }

    fn ended(log: &McapLogger, k: u32, run_id: u32) {
        log.log(LogItem::Event {
            robot: "r".into(),
            log_ns: 1_000_000_000_000 + k as u64 * 20_000_000 + 1_000,
            level: crate::serve::log::item::Level::Info,
            message: format!("run {run_id} ended (completed): average cross-track error 0.00 mm"),
        });
    }

    #[test]
    fn several_files_are_one_log_in_time_order_with_the_daemons_run_numbers() {
        let (a, b) = (
            tempfile::tempdir().expect("a"),
            tempfile::tempdir().expect("b"),
        );
        // File a: run 7 whole, then run 8 starts; the log rotates; file b: run 8 ends.
        let log = both_formats(a.path());
        log.log(LogItem::Plan {
            robot: "r".into(),
            log_ns: 1,
            plan_id: 1,
            waypoints: Arc::new(vec![Waypoint::new(0.0, 0.0), Waypoint::new(300.0, 0.0)]),
        });
        samples(&log, 0..=50, RunState::Completed);
        ended(&log, 50, 7);
        samples(&log, 60..=80, RunState::Running);
        let a_fox = a.path().join(log.current_file());
        log.finish().expect("finishes");
        let log = both_formats(b.path());
        log.log(LogItem::Plan {
            robot: "r".into(),
            log_ns: 1_000_000_000_000 + 80 * 20_000_000 + 5,
            plan_id: 1,
            waypoints: Arc::new(vec![Waypoint::new(0.0, 0.0), Waypoint::new(300.0, 0.0)]),
        });
        samples(&log, 81..=100, RunState::Completed);
        ended(&log, 100, 8);
        let b_fox = b.path().join(log.current_file());
        log.finish().expect("finishes");
        let ros = |p: &std::path::Path| {
            std::path::PathBuf::from(p.to_string_lossy().replace(".mcap", "-ros2.mcap"))
        };
        let check = |files: Vec<std::path::PathBuf>| {
            let log = LogFiles::open(&files).expect("opens");
            let found = log.runs("r", None).expect("report");
            assert_eq!(
                found
                    .iter()
                    .map(|r| (r.run, r.end_state.as_str()))
                    .collect::<Vec<_>>(),
                [(7, "completed"), (8, "completed")],
                "{files:?}"
            );
            // Run 8 from its start in a to its end in b: 0.8 s, its 40 running
            // samples (21 in a, 19 in b) on its path.
            assert!((found[1].duration_s - 0.8).abs() < 1e-6, "{:?}", found[1]);
            assert_eq!(found[1].driven_mm().len(), 40);
            assert_eq!(log.robots().expect("robots"), ["r"]);
            found
        };
        // Given out of order, read in time order.
        let fox = check(vec![b_fox.clone(), a_fox.clone()]);
        let ros2 = check(vec![ros(&a_fox), ros(&b_fox)]);
        assert_eq!(fox, ros2, "either format");
        // Directories: each file once (a ROS 2 twin is the same log).
        let dirs = check(vec![a.path().to_path_buf(), b.path().to_path_buf()]);
        assert_eq!(dirs, fox);
        // One file alone has what it holds: run 8's part in b keeps its number.
        let b_only = LogFiles::open(&[b_fox])
            .expect("opens")
            .runs("r", None)
            .expect("report");
        assert_eq!(b_only.iter().map(|r| r.run).collect::<Vec<_>>(), [8]);
        let empty = tempfile::tempdir().expect("empty");
        let e = LogFiles::open(&[empty.path().to_path_buf()]).expect_err("no files");
        assert!(e.to_string().contains("no .mcap files"), "{e}");
        let not = empty.path().join("x.mcap");
        std::fs::write(&not, "not a log").expect("write");
        let e = LogFiles::open(&[not]).expect_err("not MCAP");
        assert!(e.to_string().contains("is not an MCAP file"), "{e}");
    }

    #[test]
    fn velocity_error_is_measured_against_the_recorded_reference() {
        let [bytes, _] = log_of_a_run(30.0);
        let recorded = runs(&bytes, "r", None).expect("report");
        assert_eq!(recorded.len(), 1);
        assert!(
            recorded[0].avg_linear_velocity_error_mm_s < 1e-6,
            "{:?}",
            recorded[0].avg_linear_velocity_error_mm_s
        );
        let told = runs(&bytes, "r", Some(40.0)).expect("report");
        assert!((told[0].avg_linear_velocity_error_mm_s - 10.0).abs() < 1e-6);
    }
}

#[cfg(test)]
mod truth_tests {
    use std::sync::Arc;
    use std::time::Duration;

    use hilare_protocol::{Pose, RunState, Telemetry, Waypoint};

    use crate::serve::log::item::LogItem;
    use crate::serve::log::writer::McapLogger;
    use crate::serve::log::LogFormat;
    use crate::truth::TimedPose;

    #[test]
    fn a_report_measures_runs_against_the_logged_ground_truth_too() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start_formats(
            dir.path(),
            &[LogFormat::Foxglove, LogFormat::Ros2],
            Default::default(),
            u64::MAX / 2,
            Duration::from_secs(3600),
            Vec::new(),
            crate::serve::log::item::TICK,
        )
        .expect("starts");
        let t0: u64 = 1_765_000_000_000_000_000;
        log.log(LogItem::Plan {
            robot: "r".into(),
            log_ns: t0,
            plan_id: 1,
            waypoints: Arc::new(vec![Waypoint::new(0.0, 0.0), Waypoint::new(300.0, 0.0)]),
        });
        for k in 0..=100u32 {
            let t_ns = t0 + 1 + k as u64 * 20_000_000;
            let x = k as f32 * 0.8;
            log.log(LogItem::Telemetry {
                robot: "r".into(),
                log_ns: t_ns,
                telemetry: Telemetry {
                    time_ms: k * 20,
                    pose: Pose::new(x, 0.0, 0.0),
                    v_mm_s: 40.0,
                    waypoint_index: 1,
                    state: if k < 100 {
                        RunState::Running
                    } else {
                        RunState::Completed
                    },
                    ..Telemetry::default()
                },
                v_r_mm_s: 40.0,
                plan_id: Some(1),
            });
            // The tracker sees the robot 2 mm off the line and 3 mm behind.
            log.log(LogItem::GroundTruth {
                robot: "r".into(),
                log_ns: t_ns + 30_000_000,
                pose: TimedPose {
                    t_ns,
                    pose: Pose::new(x - 3.0, 2.0, 0.0),
                },
            });
        }
        let fox = dir.path().join(log.current_file());
        log.finish().expect("finishes");
        let name = fox.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let ros = dir.path().join(name.replace(".mcap", "-ros2.mcap"));
        for file in [fox, ros] {
            let bytes = std::fs::read(&file).expect("log file");
            let runs = super::runs(&bytes, "r", None).expect("report");
            assert_eq!(runs.len(), 1, "{}", file.display());
            let g = runs[0].ground_truth.expect("measured against truth");
            assert!(runs[0].avg_cross_track_error_mm < 1e-6);
            assert!(
                (g.avg_cross_track_error_mm.expect("xte") - 2.0).abs() < 1e-3,
                "{g:?}"
            );
            assert_eq!(g.samples, 100, "the poses while running");
            let drift = g.odometry_drift_mm.expect("end");
            assert!((drift - 13f64.sqrt()).abs() < 1e-3, "{g:?}");
            assert!(super::ground_truth_line(&g).contains("odometry drift 3.61 mm"));
        }
    }
}
