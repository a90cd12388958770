//! hilare's own records: one definition each, used by the writers, by `hilare report`
//! and for the schemas in the file (the JSON Schema of the Foxglove format is derived
//! from these structs; the ROS 2 format's `.msg` twins are in [`super::ros2`]).

use std::borrow::Cow;
use std::sync::LazyLock;

use hilare_protocol::{Pose, RunState, Telemetry, Waypoint};
use serde::{Deserialize, Serialize};
use utoipa::{PartialSchema, ToSchema};

use super::SchemaDef;

/// A time as Foxglove's JSON messages carry it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema, Default)]
pub struct Time {
    /// Seconds since the Unix epoch.
    pub sec: u32,
    /// Nanoseconds within the second.
    pub nsec: u32,
}

impl Time {
    /// From ns since the epoch.
    pub fn from_ns(ns: u64) -> Self {
        let (sec, nsec) = super::split_ns(ns);
        Self { sec, nsec }
    }
}

/// `hilare.Telemetry`: one full telemetry sample of a robot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TelemetryRecord {
    /// The robot's clock mapped onto the host's (the MCAP log time is the receive time).
    #[serde(default)]
    #[schema(inline)]
    pub timestamp: Time,
    /// The robot's own clock, ms since it booted.
    pub robot_time_ms: u32,
    /// Odometry x.
    pub x_mm: f32,
    /// Odometry y.
    pub y_mm: f32,
    /// Odometry heading.
    pub theta_rad: f32,
    /// Left wheel steps since boot.
    pub steps_left: i32,
    /// Right wheel steps since boot.
    pub steps_right: i32,
    /// Linear velocity executed over the last control cycle.
    pub v_mm_s: f32,
    /// Angular velocity executed over the last control cycle.
    pub omega_rad_s: f32,
    /// Index of the waypoint being tracked.
    pub waypoint_index: u16,
    /// Run state: no_plan, ready, running, paused, completed, stopped or faulted.
    #[schema(value_type = String)]
    pub state: RunState,
    /// Reference velocity of the controller parameters in force (absent in old logs).
    #[serde(default)]
    pub v_r_mm_s: Option<f32>,
    /// The plan the robot runs, as in `/ROBOT/plan_mm`.
    #[serde(default)]
    pub plan_id: Option<u32>,
}

impl TelemetryRecord {
    /// The record of a sample.
    pub fn new(t: &Telemetry, stamp_ns: u64, v_r_mm_s: f32, plan_id: Option<u32>) -> Self {
        Self {
            timestamp: Time::from_ns(stamp_ns),
            robot_time_ms: t.time_ms,
            x_mm: t.pose.x_mm,
            y_mm: t.pose.y_mm,
            theta_rad: t.pose.theta_rad,
            steps_left: t.steps_left,
            steps_right: t.steps_right,
            v_mm_s: t.v_mm_s,
            omega_rad_s: t.omega_rad_s,
            waypoint_index: t.waypoint_index,
            state: t.state,
            v_r_mm_s: Some(v_r_mm_s),
            plan_id,
        }
    }

    /// The odometry pose.
    pub fn pose(&self) -> Pose {
        Pose::new(self.x_mm, self.y_mm, self.theta_rad)
    }
}

/// `hilare.Plan`: a committed plan, exactly as uploaded, with its id.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PlanRecord {
    /// Receive time of the plan.
    #[schema(inline)]
    pub timestamp: Time,
    /// The plan's id, as telemetry's `plan_id` names it.
    pub plan_id: u32,
    /// Its waypoints.
    #[schema(inline)]
    pub waypoints: Vec<Waypoint>,
}

impl PlanRecord {
    /// The record of a plan.
    pub fn new(log_ns: u64, plan_id: u32, waypoints: &[Waypoint]) -> Self {
        Self {
            timestamp: Time::from_ns(log_ns),
            plan_id,
            waypoints: waypoints.to_vec(),
        }
    }
}

/// A JSON Schema of a record, titled with its schema name.
fn json_schema<T: PartialSchema>(title: &str, description: &str) -> Vec<u8> {
    let mut v = serde_json::to_value(T::schema()).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.insert(
            "$schema".into(),
            "https://json-schema.org/draft/2020-12/schema".into(),
        );
        o.insert("title".into(), title.into());
        o.insert("description".into(), description.into());
    }
    serde_json::to_vec(&v).unwrap_or_default()
}

/// Schema of `/ROBOT/telemetry` in the Foxglove format.
pub static TELEMETRY_JSON: LazyLock<SchemaDef> = LazyLock::new(|| {
    SchemaDef {
    name: Cow::Borrowed("hilare.Telemetry"),
    encoding: "jsonschema",
    data: Cow::Owned(json_schema::<TelemetryRecord>(
        "hilare.Telemetry",
        "Full telemetry of a hilare robot; timestamp is the robot clock mapped to the host's, the log time the receive time",
    )),
    message_encoding: "json",
}
});

/// Schema of `/ROBOT/plan_mm` in the Foxglove format.
pub static PLAN_JSON: LazyLock<SchemaDef> = LazyLock::new(|| SchemaDef {
    name: Cow::Borrowed("hilare.Plan"),
    encoding: "jsonschema",
    data: Cow::Owned(json_schema::<PlanRecord>(
        "hilare.Plan",
        "A plan committed to a hilare robot, in mm, with the id its telemetry refers to",
    )),
    message_encoding: "json",
});

/// A record read back from a log, whatever its format.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    /// A telemetry sample.
    Telemetry(TelemetryRecord),
    /// An event line of a robot (or the daemon).
    Event {
        /// Who it is about (the robot id).
        name: String,
        /// The text.
        message: String,
    },
    /// A plan; `plan_id` is absent in logs written before plans carried it.
    Plan {
        /// Its id, when the log says.
        plan_id: Option<u32>,
        /// Its waypoints.
        waypoints: Vec<Waypoint>,
    },
}

/// Reads one of hilare's records from a message, by its schema name and encoding;
/// `None` for any other message or one that does not decode.
pub fn decode(schema_name: &str, message_encoding: &str, data: &[u8]) -> Option<Record> {
    match (schema_name, message_encoding) {
        ("hilare.Telemetry", "json") => serde_json::from_slice(data).ok().map(Record::Telemetry),
        ("hilare.Plan", "json") => {
            let p: PlanRecord = serde_json::from_slice(data).ok()?;
            Some(Record::Plan {
                plan_id: Some(p.plan_id),
                waypoints: p.waypoints,
            })
        }
        // Logs from before hilare.Plan: the plan was a JSON PosesInFrame with a `plan_id` beside.
        ("foxglove.PosesInFrame", "json") => {
            let p: LegacyPlan = serde_json::from_slice(data).ok()?;
            Some(Record::Plan {
                plan_id: p.plan_id,
                waypoints: p
                    .poses
                    .iter()
                    .map(|p| {
                        Waypoint::new(
                            (p.position.x * 1000.0) as f32,
                            (p.position.y * 1000.0) as f32,
                        )
                    })
                    .collect(),
            })
        }
        ("foxglove.Log", "protobuf") => {
            let l = <foxglove::schemas::Log as prost::Message>::decode(data).ok()?;
            Some(Record::Event {
                name: l.name,
                message: l.message,
            })
        }
        ("foxglove.Log", "json") => {
            let v: serde_json::Value = serde_json::from_slice(data).ok()?;
            Some(Record::Event {
                name: v["name"].as_str()?.to_string(),
                message: v["message"].as_str()?.to_string(),
            })
        }
        ("rcl_interfaces/msg/Log", "cdr") => {
            let (name, message) = super::ros2::decode_log(data)?;
            Some(Record::Event { name, message })
        }
        ("hilare_msgs/msg/Telemetry", "cdr") => {
            super::ros2::decode_telemetry(data).map(Record::Telemetry)
        }
        ("hilare_msgs/msg/Plan", "cdr") => {
            let (plan_id, waypoints) = super::ros2::decode_plan(data)?;
            Some(Record::Plan {
                plan_id: Some(plan_id),
                waypoints,
            })
        }
        _ => None,
    }
}

/// A stamped planar pose (a `/ROBOT/ground_truth` message) in either format: its
/// stamp, ns since the epoch, and the pose in mm and rad; `None` for any other message.
pub fn decode_pose(schema_name: &str, message_encoding: &str, data: &[u8]) -> Option<(u64, Pose)> {
    let planar = |x_m: f64, y_m: f64, qz: f64, qw: f64| {
        let theta = hilare_firmware_link::control::wrap_angle((2.0 * qz.atan2(qw)) as f32);
        Pose::new((x_m * 1000.0) as f32, (y_m * 1000.0) as f32, theta)
    };
    match (schema_name, message_encoding) {
        ("foxglove.PoseInFrame", "protobuf") => {
            let m = <foxglove::schemas::PoseInFrame as prost::Message>::decode(data).ok()?;
            let t = m.timestamp?;
            let p = m.pose?;
            let (pos, q) = (p.position?, p.orientation?);
            let t_ns = t.sec() as u64 * 1_000_000_000 + t.nsec() as u64;
            Some((t_ns, planar(pos.x, pos.y, q.z, q.w)))
        }
        ("geometry_msgs/msg/PoseStamped", "cdr") => super::ros2::decode_pose_stamped(data),
        _ => None,
    }
}

#[derive(Deserialize)]
struct LegacyPlan {
    #[serde(default)]
    plan_id: Option<u32>,
    #[serde(default)]
    poses: Vec<LegacyPose>,
}

/// A `foxglove.Pose` of an old log's plan: only its position is read.
#[derive(Deserialize)]
struct LegacyPose {
    position: LegacyPoint,
}

#[derive(Deserialize)]
struct LegacyPoint {
    x: f64,
    y: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_reads_back_as_written_and_its_schema_names_every_field() {
        let t = Telemetry {
            time_ms: 1234,
            pose: Pose::new(10.5, -3.25, 0.5),
            steps_left: 7,
            steps_right: -2,
            v_mm_s: 39.5,
            omega_rad_s: 0.1,
            waypoint_index: 3,
            state: RunState::Running,
        };
        let rec = TelemetryRecord::new(&t, 1_700_000_000_123_456_789, 40.0, Some(9));
        let bytes = serde_json::to_vec(&rec).expect("json");
        assert_eq!(
            decode("hilare.Telemetry", "json", &bytes),
            Some(Record::Telemetry(rec.clone()))
        );
        let schema: serde_json::Value =
            serde_json::from_slice(&TELEMETRY_JSON.data).expect("schema is JSON");
        let fields = schema["properties"].as_object().expect("properties");
        let written = serde_json::to_value(&rec).expect("json");
        for k in written.as_object().expect("object").keys() {
            assert!(fields.contains_key(k), "{k} is in the schema");
        }
        assert_eq!(schema["title"], "hilare.Telemetry");
        // Self-contained: a reference would point into an OpenAPI document the file lacks.
        for s in [&TELEMETRY_JSON, &PLAN_JSON] {
            let text = String::from_utf8_lossy(&s.data);
            assert!(!text.contains("$ref"), "{text}");
        }
    }

    #[test]
    fn a_sample_from_before_v_r_and_plan_ids_still_reads() {
        let old = br#"{"timestamp":{"sec":1,"nsec":2},"robot_time_ms":5,"x_mm":1.0,"y_mm":2.0,"theta_rad":0.0,"steps_left":0,"steps_right":0,"v_mm_s":0.0,"omega_rad_s":0.0,"waypoint_index":0,"state":"ready"}"#;
        let Some(Record::Telemetry(r)) = decode("hilare.Telemetry", "json", old) else {
            panic!("decodes");
        };
        assert_eq!(
            (r.v_r_mm_s, r.plan_id, r.state),
            (None, None, RunState::Ready)
        );
    }
}
