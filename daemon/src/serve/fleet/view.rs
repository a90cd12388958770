//! What the API and the SSE stream say about a robot: the JSON view types.

use hilare_protocol::{ControllerParams, Pose, RunState, Telemetry};
use serde::Serialize;
use utoipa::ToSchema;

use crate::run::RunEnd;

/// State of the link as the API reports it.
#[derive(Clone, Copy, Debug, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LinkStateView {
    /// Opening the device or waiting for the robot's hello.
    Connecting,
    /// Handshake done.
    Up,
    /// The device is missing or the robot stopped answering; retrying.
    Down,
    /// The robot speaks another protocol version.
    Incompatible,
}

/// State of the daemon's plan for a robot.
#[derive(Clone, Copy, Debug, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PlanStateView {
    /// Being uploaded.
    Uploading,
    /// Committed, not running.
    Ready,
    /// Running.
    Running,
    /// Paused mid-run.
    Paused,
    /// Reached its final waypoint.
    Completed,
    /// The upload failed; the robot kept its previous plan.
    Failed,
    /// Stopped before the end.
    Stopped,
}

/// Live figures from the last telemetry sample.
#[derive(Clone, Debug, Serialize, ToSchema, PartialEq)]
pub struct TelemetryView {
    /// Robot clock, ms since boot.
    pub time_ms: u32,
    /// Odometry pose.
    pub pose: Pose,
    /// Left wheel steps since boot.
    pub steps_left: i32,
    /// Right wheel steps since boot.
    pub steps_right: i32,
    /// Linear velocity.
    pub v_mm_s: f64,
    /// Angular velocity.
    pub omega_rad_s: f64,
    /// Waypoint being tracked.
    pub waypoint_index: u16,
    /// Robot's run state.
    pub state: RunState,
}

impl From<&Telemetry> for TelemetryView {
    fn from(t: &Telemetry) -> Self {
        Self {
            time_ms: t.time_ms,
            pose: t.pose,
            steps_left: t.steps_left,
            steps_right: t.steps_right,
            v_mm_s: t.v_mm_s as f64,
            omega_rad_s: t.omega_rad_s as f64,
            waypoint_index: t.waypoint_index,
            state: t.state,
        }
    }
}

/// The daemon's plan for a robot.
#[derive(Clone, Debug, Serialize, ToSchema, PartialEq)]
pub struct PlanView {
    /// Plan id (the CRC-32 of its waypoints).
    pub plan_id: u32,
    /// Where it is.
    pub state: PlanStateView,
    /// Waypoints the robot has acknowledged.
    pub waypoints_acked: usize,
    /// Waypoints in the plan.
    pub waypoints_total: usize,
    /// Waypoint being tracked, while running.
    pub current_waypoint: Option<u16>,
    /// Why it failed.
    pub error: Option<String>,
    /// The last upload this daemon made, whether or not it became this plan:
    /// a failed one stays here, with why, until the next upload.
    pub last_upload: Option<UploadView>,
    /// The controller parameters the plan runs with: its upload's `params` over the
    /// robot's configured ones, or the configured ones for a plan uploaded without
    /// `params` and for a plan held across a daemon restart.
    #[schema(value_type = Object)]
    pub params: ControllerParams,
    /// Whether `params` are the robot's configured parameters.
    pub params_configured: bool,
}

/// Where the last upload to a robot got.
#[derive(Clone, Copy, Debug, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum UploadStateView {
    /// Under way.
    Uploading,
    /// Committed: it is the robot's plan.
    Committed,
    /// It failed; the robot kept the plan it held before.
    Failed,
}

/// The last upload to a robot.
#[derive(Clone, Debug, Serialize, ToSchema, PartialEq)]
pub struct UploadView {
    /// Id of the plan uploaded.
    pub plan_id: u32,
    /// Where it got.
    pub state: UploadStateView,
    /// Why it failed.
    pub error: Option<String>,
}

/// One executed plan and the paper's metrics for it (Table 3).
#[derive(Clone, Debug, Serialize, serde::Deserialize, ToSchema, PartialEq)]
pub struct RunView {
    /// Run id, counting from 1 per robot.
    pub run_id: u32,
    /// The plan run.
    pub plan_id: u32,
    /// Whether it is still going.
    pub active: bool,
    /// Average cross-track error over telemetry samples.
    pub avg_cross_track_error_mm: f64,
    /// Average |v − v_r| over telemetry samples.
    pub avg_linear_velocity_error_mm_s: f64,
    /// Largest cross-track error.
    pub max_cross_track_error_mm: f64,
    /// Robot time from start to its last sample, on the clock of one boot.
    pub duration_s: f64,
    /// Whether it ended at the final waypoint.
    pub reached_final_waypoint: bool,
    /// How it ended, once it has: `completed`, `stopped`, `faulted`,
    /// `robot_restarted` (a new boot, or the robot's clock went back) or `link_lost`.
    pub end_state: Option<RunEnd>,
    /// MCAP file its telemetry is in; empty when the log could not be written as it began (a full disk).
    pub log_file: String,
    /// Telemetry samples averaged over.
    pub samples: u32,
    /// Samples the robot sent during the run that never arrived (gaps in its clock): its
    /// figures are over the others. Always 0 for a stock robot.
    #[serde(default)]
    pub samples_missed: u64,
    /// Daemon receive time of the run's first sample, ns since the Unix epoch (its log time in the MCAP file).
    pub start_log_ns: u64,
    /// The same run measured against the robot's ground truth (`null` when no true pose covered it).
    pub ground_truth: Option<crate::truth::GroundTruthMetrics>,
    /// Whether `ground_truth` is final: false while the run is under way and for a second
    /// after it ended, while a tracker's late poses may still come in.
    pub ground_truth_settled: bool,
    /// What ground-truth correction did to the run's odometry (`correct = true`;
    /// `null` without it): final with `ground_truth_settled`.
    pub correction: Option<crate::truth::correct::CorrectionApplied>,
}

/// What the API says about a robot.
#[derive(Clone, Debug, Serialize, ToSchema, PartialEq)]
pub struct RobotView {
    /// Id.
    pub id: String,
    /// Serial device, or `emulated`.
    pub device: String,
    /// Link state.
    pub link_state: LinkStateView,
    /// Why the link is not up, when it is not.
    pub link_error: Option<String>,
    /// Firmware name and version, from the hello.
    pub firmware: Option<String>,
    /// Protocol version spoken (the robot's, when it differs).
    pub protocol_version: u8,
    /// Most waypoints a plan may have.
    pub plan_capacity: Option<u16>,
    /// Reference velocity `v_r` of the controller parameters in force.
    pub v_r_mm_s: f32,
    /// Current pose, from telemetry.
    pub pose: Option<Pose>,
    /// Last telemetry sample.
    pub telemetry: Option<TelemetryView>,
    /// The plan.
    pub plan: Option<PlanView>,
    /// Why the daemon's MCAP log is not being written, while it is not (this robot's telemetry is then lost).
    pub log_error: Option<String>,
    /// Telemetry samples the robot sent that never arrived, told from gaps in its clock
    /// while the link was up (lost bytes, a device buffer that overflowed while the daemon
    /// did not run); what it did not send while the link was down is not counted. Always 0
    /// for a stock robot, whose samples the daemon's driver makes.
    pub samples_missed: u64,
    /// What its ground-truth input has seen (`null` without one configured).
    pub ground_truth: Option<crate::truth::TruthInputStats>,
}

/// Something sent on a robot's SSE stream.
#[derive(Clone, Debug, Serialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum StreamEvent {
    /// A telemetry sample.
    Telemetry(TelemetryView),
    /// A robot event.
    Event {
        /// Text, e.g. `waypoint 3 reached`.
        message: String,
    },
    /// Link up or down.
    Link {
        /// New state.
        state: LinkStateView,
        /// Why, when down.
        error: Option<String>,
    },
    /// The plan changed state.
    Plan(PlanView),
    /// A run ended.
    Run(RunView),
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_api_document_lists_every_state_a_run_or_robot_can_be_in() {
        use utoipa::OpenApi;
        let doc = serde_json::to_value(crate::serve::api::ApiDoc::openapi()).expect("serializes");
        let schemas = &doc["components"]["schemas"];
        let names = |schema: &str| -> Vec<String> {
            schemas[schema]["enum"]
                .as_array()
                .unwrap_or_else(|| panic!("{schema} lists its values: {}", schemas[schema]))
                .iter()
                .filter_map(|v| v.as_str().map(String::from))
                .collect()
        };
        assert_eq!(
            names("RunEnd"),
            [
                "completed",
                "stopped",
                "faulted",
                "robot_restarted",
                "link_lost"
            ]
        );
        assert_eq!(
            names("RunState"),
            [
                "no_plan",
                "ready",
                "running",
                "paused",
                "completed",
                "stopped",
                "faulted"
            ]
        );
        let end_state = schemas["RunView"]["properties"]["end_state"].to_string();
        assert!(
            end_state.contains("#/components/schemas/RunEnd"),
            "{end_state}"
        );
        let state = schemas["TelemetryView"]["properties"]["state"].to_string();
        assert!(state.contains("#/components/schemas/RunState"), "{state}");
    }
}
