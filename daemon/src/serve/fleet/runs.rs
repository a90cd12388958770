//! Run bookkeeping: a run starts, is measured, and ends in one place.

use std::sync::Arc;
use std::time::Duration;

use hilare_firmware_link::metrics::RunMetrics;
use hilare_protocol::Waypoint;

use super::robot::{Robot, RobotState};
use super::view::{RunView, StreamEvent};
use crate::robot::session::LinkLossPolicy;
use crate::serve::mcap_log::Level;

pub(super) struct ActiveRun {
    pub(super) view: RunView,
    pub(super) waypoints: Arc<Vec<Waypoint>>,
    pub(super) start: Waypoint,
    pub(super) start_time_ms: u32,
    /// Robot clock of the run's last sample.
    pub(super) last_time_ms: u32,
    pub(super) metrics: RunMetrics,
    pub(super) v_r: f32,
}

impl Robot {
    /// With `on_link_loss = "stop"` the robot ends its run when the link
    /// goes. A stock robot's driver ends it at once, so the run is recorded
    /// as ended by the link loss now. hilare's firmware ends it itself after
    /// its link-loss timeout: the run is recorded so once that time has
    /// passed without the link coming back, or when the robot reports the
    /// fault; a link back sooner (a device that blinked) continues the run.
    pub(super) fn on_link_loss(self: &Arc<Self>) {
        if self.config.on_link_loss != LinkLossPolicy::Stop {
            return;
        }
        if self.config.protocol == crate::robot::emulate::RobotProtocol::Hilare {
            let (seen, loss) = {
                let mut s = self.lock();
                if s.active.is_none() {
                    return;
                }
                s.link_lost_in_run = true;
                s.link_losses += 1;
                (s.telemetry_seen, s.link_losses)
            };
            let me = self.clone();
            tokio::spawn(async move {
                tokio::time::sleep(LINK_LOSS_GRACE).await;
                // Only the latest loss decides, and only if no sample came since.
                let undecided = {
                    let s = me.lock();
                    s.telemetry_seen == seen && s.link_losses == loss
                };
                if undecided {
                    me.end_run_by_link_loss();
                }
            });
        } else {
            self.end_run_by_link_loss();
        }
    }

    pub(super) fn end_run_by_link_loss(&self) {
        let ended = {
            let mut s = self.lock();
            s.link_lost_in_run = false;
            let ended = end_active(&mut s, "link_lost");
            if ended.is_some() {
                s.run_ended_by_link_loss = true;
            }
            ended
        };
        if let Some(run) = ended {
            self.event_line(
                Level::Warning,
                format!(
                    "run {} ended by the link loss after {:.1} s",
                    run.run_id, run.duration_s
                ),
            );
            self.publish(StreamEvent::Run(run));
        }
    }

    /// A new boot id: the robot restarted, its run (and plan) are gone. The
    /// run ends here, with the duration its old boot's clock measured.
    pub(super) fn on_restart(&self) {
        let ended = end_active(&mut self.lock(), "robot_restarted");
        if let Some(run) = ended {
            self.event_line(
                Level::Warning,
                format!(
                    "run {} ended: the robot restarted after {:.1} s of it",
                    run.run_id, run.duration_s
                ),
            );
            self.publish(StreamEvent::Run(run));
        }
    }
}

/// Ends the active run, if any, as `end`, and keeps its record: the one place a run ends.
pub(super) fn end_active(s: &mut RobotState, end: &str) -> Option<RunView> {
    s.link_lost_in_run = false;
    let mut run = s.active.take()?;
    run.view.active = false;
    run.view.end_state = Some(end.to_string());
    s.runs.push(run.view.clone());
    Some(run.view)
}

/// How long after a link loss a run on hilare's firmware counts as ended by
/// it: the robot's own link-loss timeout (1.5 s), and a second to spare.
pub(super) const LINK_LOSS_GRACE: Duration = Duration::from_millis(2_500);
