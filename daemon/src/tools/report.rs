//! `hilare report`: the paper's metrics and figures (10–12) for every run in an MCAP log.
//!
//! Runs are found in `/ROBOT/telemetry` (from the first `running` sample to
//! the first sample that is neither running nor paused); the plan is the one
//! whose id the samples carry (`plan_id`, matched to `/ROBOT/plan` messages
//! anywhere in the file), or in logs from before that, the last `/ROBOT/plan`
//! message before the run starts. Metrics are computed as the
//! daemon computes them live, over telemetry samples.

use std::collections::BTreeSet;

use hilare_firmware_link::metrics::{cross_track_error_mm, RunMetrics};
use hilare_protocol::{Pose, Waypoint};
use serde::Serialize;
use serde_json::Value;

use crate::tools::svg::{Plot, Series};

/// The paper's reference velocity, for logs that did not record theirs.
const PAPER_V_R_MM_S: f64 = 40.0;

/// One run found in a log.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ReportRun {
    /// Robot id.
    pub robot: String,
    /// Index of the run for this robot in this file, from 1.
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

struct Open {
    run: ReportRun,
    start: Waypoint,
    t0_ms: u64,
    metrics: RunMetrics,
    odom: Vec<crate::truth::OdomSample>,
    v_r: f32,
}

/// Robots with telemetry in a log.
pub fn robots(bytes: &[u8]) -> anyhow::Result<Vec<String>> {
    let mut set = BTreeSet::new();
    for m in mcap::MessageStream::new(bytes)? {
        let Ok(m) = m else { break };
        if let Some(r) = m
            .channel
            .topic
            .strip_prefix('/')
            .and_then(|t| t.strip_suffix("/telemetry"))
        {
            set.insert(r.to_string());
        }
    }
    Ok(set.into_iter().collect())
}

fn finish(o: Open, end: &str, out: &mut Vec<ReportRun>, truth: &[crate::truth::TimedPose]) {
    let mut r = o.run;
    let last = r.plan.last().copied().unwrap_or(o.start);
    r.ground_truth = crate::truth::metrics::ground_truth_metrics(&o.odom, truth, last, o.v_r);
    r.avg_cross_track_error_mm = o.metrics.avg_cross_track_error_mm();
    r.avg_linear_velocity_error_mm_s = o.metrics.avg_linear_velocity_error_mm_s();
    r.max_cross_track_error_mm = o.metrics.max_cross_track_error_mm() as f64;
    r.end_state = end.to_string();
    r.reached_final_waypoint = end == "completed";
    out.push(r);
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
    let open = || -> anyhow::Result<_> {
        let f = std::fs::File::open(path)
            .map_err(|e| anyhow::anyhow!("cannot read the run's log {}: {e}", path.display()))?;
        Ok(mcap::io::MessageReader::new(std::io::BufReader::new(f)))
    };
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
    let (plan_topic, tel_topic) = (format!("/{robot}/plan"), format!("/{robot}/telemetry"));
    let truth_topic = format!("/{robot}/ground_truth");
    let mut truth = Vec::new();
    // Every plan by id first: a run's first sample may come before its plan's message.
    let mut by_id: std::collections::HashMap<u64, Vec<Waypoint>> = Default::default();
    for m in messages()? {
        let Ok(m) = m else { break };
        let m = m.borrow();
        if m.channel.topic == truth_topic {
            truth.extend(true_pose(m.log_time, &m.data));
            continue;
        }
        if m.channel.topic != plan_topic {
            continue;
        }
        if let Ok(v) = serde_json::from_slice::<Value>(&m.data) {
            if let Some(id) = v["plan_id"].as_u64() {
                by_id.insert(id, plan_waypoints(&v));
            }
        }
    }
    truth.sort_by_key(|p: &crate::truth::TimedPose| p.t_ns);
    let mut plan: Vec<Waypoint> = Vec::new();
    let mut open: Option<Open> = None;
    let mut out = Vec::new();
    let mut count = 0;
    let mut skipping = false;
    for m in messages()? {
        let Ok(m) = m else { break };
        let m = m.borrow();
        let topic = m.channel.topic.as_str();
        if let Some(w) = window {
            if m.log_time > w.to_ns && open.is_none() {
                break;
            }
        }
        if topic != plan_topic && topic != tel_topic {
            continue;
        }
        let Ok(v) = serde_json::from_slice::<Value>(&m.data) else {
            continue;
        };
        if topic == plan_topic {
            plan = plan_waypoints(&v);
            continue;
        }
        let state = v["state"].as_str().unwrap_or("");
        let pose = Pose::new(
            v["x_mm"].as_f64().unwrap_or(0.0) as f32,
            v["y_mm"].as_f64().unwrap_or(0.0) as f32,
            v["theta_rad"].as_f64().unwrap_or(0.0) as f32,
        );
        let t_ms = v["robot_time_ms"].as_u64().unwrap_or(0);
        let speed = v["v_mm_s"].as_f64().unwrap_or(0.0);
        let index = v["waypoint_index"].as_u64().unwrap_or(0) as usize;
        let v_r = v_r_mm_s
            .or_else(|| v["v_r_mm_s"].as_f64())
            .unwrap_or(PAPER_V_R_MM_S);
        // The run's own plan when the log says which (logs from before it: the last plan message).
        let run_plan = v["plan_id"]
            .as_u64()
            .and_then(|id| by_id.get(&id))
            .unwrap_or(&plan);
        let in_window = window.is_none_or(|w| m.log_time >= w.from_ns);
        if skipping {
            // A run before the window: counted, so later runs keep their numbers, not measured.
            skipping = matches!(state, "running" | "paused");
            continue;
        }
        if state == "running" && open.is_none() && !run_plan.is_empty() && !in_window {
            count += 1;
            skipping = true;
            continue;
        }
        if state == "running" && open.is_none() && !run_plan.is_empty() {
            let plan = run_plan.clone();
            count += 1;
            open = Some(Open {
                run: ReportRun {
                    robot: robot.to_string(),
                    run: count,
                    start_log_ns: m.log_time,
                    waypoints: plan.len(),
                    avg_cross_track_error_mm: 0.0,
                    avg_linear_velocity_error_mm_s: 0.0,
                    max_cross_track_error_mm: 0.0,
                    duration_s: 0.0,
                    reached_final_waypoint: false,
                    end_state: String::new(),
                    ground_truth: None,
                    plan: plan.clone(),
                    path: Vec::new(),
                    velocity_error: Vec::new(),
                },
                start: Waypoint::new(pose.x_mm, pose.y_mm),
                t0_ms: t_ms,
                metrics: RunMetrics::new(),
                odom: Vec::new(),
                v_r: v_r as f32,
            });
        }
        let Some(o) = open.as_mut() else { continue };
        let t = t_ms.saturating_sub(o.t0_ms) as f64 / 1000.0;
        o.run.duration_s = t;
        match state {
            "running" => {
                let i = index.min(o.run.plan.len() - 1);
                let prev = if i == 0 { o.start } else { o.run.plan[i - 1] };
                let xte = cross_track_error_mm(&pose, &prev, &o.run.plan[i]);
                o.metrics.record(xte, speed as f32, v_r as f32);
                o.run.path.push((pose.x_mm as f64, pose.y_mm as f64));
                o.run.velocity_error.push((t, speed - v_r));
                o.odom.push(crate::truth::OdomSample {
                    t_ns: m.log_time,
                    pose,
                    segment: Some((prev, o.run.plan[i])),
                });
            }
            "paused" => o.odom.push(crate::truth::OdomSample {
                t_ns: m.log_time,
                pose,
                segment: None,
            }),
            end => {
                if let Some(mut o) = open.take() {
                    // The sample that ends the run is where odometry ended it.
                    o.odom.push(crate::truth::OdomSample {
                        t_ns: m.log_time,
                        pose,
                        segment: None,
                    });
                    finish(o, end, &mut out, &truth);
                }
            }
        }
    }
    if let Some(o) = open.take() {
        finish(o, "unfinished", &mut out, &truth);
    }
    Ok(out)
}

/// A `/ROBOT/ground_truth` message (`foxglove.PoseInFrame`, metres) back as a pose at its capture time.
fn true_pose(log_time: u64, data: &[u8]) -> Option<crate::truth::TimedPose> {
    let v: Value = serde_json::from_slice(data).ok()?;
    let p = &v["pose"]["position"];
    let q = &v["pose"]["orientation"];
    let t_ns = match (
        v["timestamp"]["sec"].as_u64(),
        v["timestamp"]["nsec"].as_u64(),
    ) {
        (Some(s), Some(n)) => s * 1_000_000_000 + n,
        _ => log_time,
    };
    let theta = 2.0 * q["z"].as_f64()?.atan2(q["w"].as_f64()?);
    Some(crate::truth::TimedPose {
        t_ns,
        pose: Pose::new(
            (p["x"].as_f64()? * 1000.0) as f32,
            (p["y"].as_f64()? * 1000.0) as f32,
            hilare_firmware_link::control::wrap_angle(theta as f32),
        ),
    })
}

fn plan_waypoints(v: &Value) -> Vec<Waypoint> {
    v["poses"]
        .as_array()
        .map(|ps| {
            ps.iter()
                .filter_map(|p| {
                    let x = p["position"]["x"].as_f64()? * 1000.0;
                    let y = p["position"]["y"].as_f64()? * 1000.0;
                    Some(Waypoint::new(x as f32, y as f32))
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The paper's experimental figures, for a report to print beside its own.
pub const PAPER_FIGURES: &str = "paper, Table 3 (a real e-puck on the rectangle, measured by an overhead camera): average cross-track error 6.75 mm, average velocity error 2.91 mm/s (hilare's simulation without slip: 3.6 to 3.9 mm, docs/experiments.md)";

/// One line of a run's metrics against ground truth.
pub fn ground_truth_line(g: &crate::truth::GroundTruthMetrics) -> String {
    let opt = |v: Option<f64>| v.map_or("unknown".to_string(), |v| format!("{v:.2} mm"));
    format!(
        "against ground truth ({} poses): average cross-track error {:.2} mm, average velocity error {:.2} mm/s, final position error {}, odometry drift {}",
        g.samples,
        g.avg_cross_track_error_mm,
        g.avg_linear_velocity_error_mm_s,
        opt(g.final_position_error_mm),
        opt(g.odometry_drift_mm)
    )
}

/// Planned waypoints against the driven path (like the paper's figures 10a–12a).
pub fn path_svg(r: &ReportRun) -> String {
    let plan: Vec<(f64, f64)> = r
        .plan
        .iter()
        .map(|w| (w.x_mm as f64, w.y_mm as f64))
        .collect();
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

    use hilare_protocol::{RunState, Telemetry};

    use super::*;
    use crate::serve::mcap_log::{LogItem, McapLogger};

    /// A log of one run at a steady 30 mm/s along x, with `v_r_mm_s` recorded.
    fn log_of_a_run(v_r_mm_s: f32) -> Vec<u8> {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(dir.path(), u64::MAX / 2, Duration::from_secs(3600), None)
            .expect("starts");
        log.log(LogItem::Plan {
            robot: "r".into(),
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
                robot: "r".into(),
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
        let file = dir.path().join(log.current_file());
        log.finish().expect("finishes");
        std::fs::read(file).expect("log file")
    }

    #[test]
    fn a_run_is_matched_to_its_own_plan_even_when_its_message_comes_late() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(dir.path(), u64::MAX / 2, Duration::from_secs(3600), None)
            .expect("starts");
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
        let file = dir.path().join(log.current_file());
        log.finish().expect("finishes");
        let bytes = std::fs::read(file).expect("log file");
        let found = runs(&bytes, "r", None).expect("report");
        assert_eq!(found.len(), 1);
        assert_eq!(
            found[0].waypoints, 5,
            "plan 22's five waypoints, not plan 11's two"
        );
    }

    #[test]
    fn a_run_is_streamed_from_its_file_and_only_its_run() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(dir.path(), u64::MAX / 2, Duration::from_secs(3600), None)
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

    #[test]
    fn velocity_error_is_measured_against_the_recorded_reference() {
        let bytes = log_of_a_run(30.0);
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

    use crate::serve::mcap_log::{LogItem, McapLogger};
    use crate::truth::TimedPose;

    #[test]
    fn a_report_measures_runs_against_the_logged_ground_truth_too() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(dir.path(), u64::MAX / 2, Duration::from_secs(3600), None)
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
                pose: TimedPose {
                    t_ns,
                    pose: Pose::new(x - 3.0, 2.0, 0.0),
                },
            });
        }
        let file = dir.path().join(log.current_file());
        log.finish().expect("finishes");
        let bytes = std::fs::read(file).expect("log file");
        let runs = super::runs(&bytes, "r", None).expect("report");
        assert_eq!(runs.len(), 1);
        let g = runs[0].ground_truth.expect("measured against truth");
        assert!(runs[0].avg_cross_track_error_mm < 1e-6);
        assert!((g.avg_cross_track_error_mm - 2.0).abs() < 1e-3, "{g:?}");
        assert_eq!(g.samples, 101);
        let drift = g.odometry_drift_mm.expect("end");
        assert!((drift - 13f64.sqrt()).abs() < 1e-3, "{g:?}");
        assert!(super::ground_truth_line(&g).contains("odometry drift 3.61 mm"));
    }
}
