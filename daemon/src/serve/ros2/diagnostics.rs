//! `/diagnostics` (`diagnostic_msgs/msg/DiagnosticArray`) once a second: per robot, its
//! link, firmware, plan and run state and the last run's metrics, as `rqt_robot_monitor`
//! and `ros2 topic echo` show them.

use std::sync::{Arc, Weak};
use std::time::Duration;

use serde::Serialize;

use super::RosNode;
use crate::serve::api::AppState;
use crate::serve::fleet::{FleetRobot, LinkStateView, RobotView, RunView};
use crate::serve::log::ros2::{cdr, Header, Time};

/// How often the array is published (ROS's diagnostic aggregator expects about 1 Hz).
const PERIOD: Duration = Duration::from_secs(1);

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Serialize, Debug, PartialEq)]
struct KeyValue {
    key: String,
    value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`.
#[derive(Serialize, Debug)]
struct DiagnosticStatus {
    level: u8,
    name: String,
    message: String,
    hardware_id: String,
    values: Vec<KeyValue>,
}

/// `diagnostic_msgs/msg/DiagnosticArray`.
#[derive(Serialize)]
struct DiagnosticArray<'a> {
    header: Header<'a>,
    status: Vec<DiagnosticStatus>,
}

/// `DiagnosticStatus` levels.
const OK: u8 = 0;
const WARN: u8 = 1;
const ERROR: u8 = 2;

/// Flattens `v` into `out` as `prefix.key = value` lines, as the diagnostics tools list them.
fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<KeyValue>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        serde_json::Value::Null => {}
        serde_json::Value::String(s) => out.push(KeyValue {
            key: prefix.into(),
            value: s.clone(),
        }),
        other => out.push(KeyValue {
            key: prefix.into(),
            value: other.to_string(),
        }),
    }
}

/// One robot's status.
fn status(
    ros_name: &str,
    view: &RobotView,
    last_run: Option<&RunView>,
    refused: Option<String>,
    dropped: u64,
) -> DiagnosticStatus {
    let (level, link) = match view.link_state {
        LinkStateView::Up => (OK, "link up"),
        LinkStateView::Connecting => (WARN, "connecting"),
        LinkStateView::Down => (ERROR, "link down"),
        LinkStateView::Incompatible => (ERROR, "incompatible firmware"),
    };
    let plan = view.plan.as_ref().map(|p| {
        serde_json::to_value(p.state)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default()
    });
    let mut message = link.to_string();
    if let Some(e) = &view.link_error {
        message.push_str(&format!(": {e}"));
    }
    if let Some(p) = plan {
        message.push_str(&format!("; plan {p}"));
    }
    let level = if view.log_error.is_some() {
        level.max(WARN)
    } else {
        level
    };
    // Telemetry is on /ID/odom; the plan's waypoints on /ID/plan.
    let mut view_json = serde_json::to_value(view).unwrap_or_default();
    if let Some(m) = view_json.as_object_mut() {
        m.remove("telemetry");
        m.remove("pose");
    }
    let mut values = Vec::new();
    flatten("", &view_json, &mut values);
    if let Some(r) = last_run {
        flatten(
            "last_run",
            &serde_json::to_value(r).unwrap_or_default(),
            &mut values,
        );
    }
    if let Some(r) = refused {
        values.push(KeyValue {
            key: "ros2_last_refused".into(),
            value: r,
        });
    }
    values.push(KeyValue {
        key: "ros2_dropped".into(),
        value: dropped.to_string(),
    });
    DiagnosticStatus {
        level,
        name: format!("hilare: {ros_name}"),
        message,
        hardware_id: view.id.clone(),
        values,
    }
}

/// The array for these robots now.
fn array(node: &RosNode, robots: &[(String, Arc<FleetRobot>)]) -> anyhow::Result<Vec<u8>> {
    let status = robots
        .iter()
        .map(|(ros_name, r)| {
            let runs = r.runs(None, 1).runs;
            let refused = node.refusals.last(&r.config.id);
            status(ros_name, &r.view(), runs.last(), refused, node.dropped())
        })
        .collect();
    let m = DiagnosticArray {
        header: Header {
            stamp: Time::from_ns(crate::driver::clock::daemon_now_ns()),
            frame_id: "",
        },
        status,
    };
    cdr(&m)
}

/// Publishes the array every [`PERIOD`] while the daemon runs.
pub(super) fn spawn(node: Arc<RosNode>, state: Weak<AppState>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(PERIOD);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            let Some(state) = state.upgrade() else { break };
            let robots: Vec<(String, Arc<FleetRobot>)> = node
                .robots
                .iter()
                .filter_map(|(id, ros_name)| {
                    state.fleet.get(id).map(|r| (ros_name.clone(), r.clone()))
                })
                .collect();
            drop(state);
            match array(&node, &robots) {
                Ok(bytes) => node.send("/diagnostics".into(), bytes[4..].to_vec()),
                Err(e) => tracing::warn!("cannot encode /diagnostics: {e:#}"),
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_views_flatten_to_dotted_keys_and_nulls_are_left_out() {
        let v = serde_json::json!({"id": "sim-1", "plan": {"state": "running", "plan_id": 7}, "link_error": null, "ok": true});
        let mut out = Vec::new();
        flatten("", &v, &mut out);
        let got: Vec<(String, String)> = out.into_iter().map(|k| (k.key, k.value)).collect();
        assert_eq!(
            got,
            vec![
                ("id".into(), "sim-1".into()),
                ("ok".into(), "true".into()),
                ("plan.plan_id".into(), "7".into()),
                ("plan.state".into(), "running".into()),
            ]
        );
    }
}
