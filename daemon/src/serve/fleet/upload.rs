//! Upload orchestration: a plan goes to the robot in the background, and
//! the plan shown follows it to its commit or failure.

use std::sync::Arc;

use hilare_protocol::{ControllerParams, HostMsg, Waypoint};
use tokio::sync::{oneshot, watch};

use super::robot::{PlanState, Robot, RobotError};
use super::view::{
    LinkStateView, PlanStateView, PlanView, StreamEvent, UploadStateView, UploadView,
};
use crate::robot::session::{CommandError, SessionCommand};
use crate::serve::mcap_log::{now_ns, Level, LogItem};

impl Robot {
    /// Starts an upload in the background; returns the plan id.
    pub fn start_upload(
        self: &Arc<Self>,
        waypoints: Vec<Waypoint>,
        params: Option<ControllerParams>,
        start: bool,
    ) -> Result<u32, RobotError> {
        let plan_id = hilare_protocol::plan_crc32(&waypoints);
        let waypoints = Arc::new(waypoints);
        let (ptx, prx) = watch::channel((0usize, waypoints.len()));
        let (rtx, rrx) = oneshot::channel();
        let cmd = SessionCommand::Upload {
            waypoints: waypoints.as_ref().clone(),
            plan_id,
            start,
            params,
            progress: ptx,
            reply: rtx,
        };
        {
            let mut s = self.lock();
            if s.link_state != LinkStateView::Up {
                return Err(RobotError::NotConnected(format!(
                    "robot {} is not connected ({}); the plan was not sent",
                    self.config.id,
                    s.link_error.as_deref().unwrap_or("connecting")
                )));
            }
            if let Some(cap) = s.info.as_ref().map(|i| i.plan_capacity) {
                if waypoints.len() > cap as usize {
                    return Err(RobotError::Invalid(format!(
                        "the plan has {} waypoints but robot {} holds at most {cap}",
                        waypoints.len(),
                        self.config.id
                    )));
                }
            }
            if s.plan
                .as_ref()
                .is_some_and(|p| p.view.state == PlanStateView::Uploading)
            {
                return Err(RobotError::Conflict(format!(
                    "a plan is already being uploaded to robot {}; wait for it to finish",
                    self.config.id
                )));
            }
            // Handed to the session before the API answers, so a Stop sent
            // after this request is carried out after it and stops the plan
            // (or abandons its upload) even when it starts the plan.
            if self.commands.try_send(cmd).is_err() {
                return Err(RobotError::Conflict(format!(
                    "robot {} has too many commands waiting; try again",
                    self.config.id
                )));
            }
            s.held_before_upload = s
                .plan
                .take()
                .filter(|p| p.view.state != PlanStateView::Failed);
            s.last_upload = Some(UploadView {
                plan_id,
                state: UploadStateView::Uploading,
                error: None,
            });
            s.plan = Some(PlanState {
                view: PlanView {
                    plan_id,
                    state: PlanStateView::Uploading,
                    waypoints_acked: 0,
                    waypoints_total: waypoints.len(),
                    current_waypoint: None,
                    error: None,
                    last_upload: None,
                },
                waypoints: waypoints.clone(),
            });
        }
        let me = self.clone();
        tokio::spawn(async move {
            me.follow_upload(waypoints, plan_id, params, start, prx, rrx)
                .await
        });
        Ok(plan_id)
    }

    /// Follows an upload the session carries out, and records how it ends.
    pub(super) async fn follow_upload(
        self: Arc<Self>,
        waypoints: Arc<Vec<Waypoint>>,
        plan_id: u32,
        params: Option<ControllerParams>,
        start: bool,
        mut prx: watch::Receiver<(usize, usize)>,
        rrx: oneshot::Receiver<Result<crate::robot::link::UploadReport, CommandError>>,
    ) {
        let fail = |me: &Arc<Self>, error: String| {
            let view = {
                let mut s = me.lock();
                s.last_upload = Some(UploadView {
                    plan_id,
                    state: UploadStateView::Failed,
                    error: Some(error.clone()),
                });
                let held = s.held_before_upload.take();
                match s.plan.as_mut() {
                    Some(p) if p.view.plan_id == plan_id => {
                        match held {
                            // The robot still holds its previous plan: show it (runs are measured against it).
                            Some(h) => *p = h,
                            None => {
                                p.view.state = PlanStateView::Failed;
                                p.view.error = Some(error.clone());
                            }
                        }
                        Some(p.view.clone())
                    }
                    _ => None,
                }
            };
            me.event_line(
                Level::Error,
                format!("upload of plan {plan_id} failed: {error}"),
            );
            if let Some(v) = view {
                me.publish(StreamEvent::Plan(v));
            }
            if params.is_some() {
                // The robot may have taken the plan's parameters before the
                // upload failed: give it back those the daemon shows, which
                // the plan it kept was running with.
                let (me, kept) = (me.clone(), me.lock().params);
                tokio::spawn(async move {
                    if let Err(e) = me.request(HostMsg::SetParams(kept)).await {
                        me.event_line(
                            Level::Warning,
                            format!("restoring the controller parameters after the failed upload failed: {e}"),
                        );
                    }
                });
            }
        };
        let progress = {
            let me = self.clone();
            tokio::spawn(async move {
                while prx.changed().await.is_ok() {
                    let (acked, _) = *prx.borrow();
                    let mut s = me.lock();
                    if let Some(p) = s.plan.as_mut().filter(|p| p.view.plan_id == plan_id) {
                        p.view.waypoints_acked = acked;
                    }
                }
            })
        };
        let result = rrx
            .await
            .unwrap_or_else(|_| Err(CommandError::session_ended()));
        progress.abort();
        match result {
            Ok(report) => {
                if let Some(p) = params {
                    // The robot took them before the first waypoint went out.
                    self.lock().params = p;
                }
                // Kept before the plan shows as ready, so a daemon stopped
                // right after still knows it; file I/O, off the runtime's threads.
                let (plans, kept) = (self.plans.clone(), waypoints.clone());
                let stored = tokio::task::spawn_blocking(move || plans.store(plan_id, &kept))
                    .await
                    .unwrap_or_else(|e| Err(std::io::Error::other(e)));
                if let Err(e) = stored {
                    // Only a restarted daemon misses it: it cannot show this plan again.
                    tracing::warn!(robot = %self.config.id, "cannot keep a copy of plan {plan_id}: {e}");
                }
                let view = {
                    let mut s = self.lock();
                    s.held_before_upload = None;
                    s.last_upload = Some(UploadView {
                        plan_id,
                        state: UploadStateView::Committed,
                        error: None,
                    });
                    s.plan
                        .as_mut()
                        .filter(|p| p.view.plan_id == plan_id)
                        .map(|p| {
                            p.view.waypoints_acked = p.view.waypoints_total;
                            p.view.state = if start {
                                PlanStateView::Running
                            } else {
                                PlanStateView::Ready
                            };
                            p.view.clone()
                        })
                };
                self.log.log(LogItem::Plan {
                    robot: self.config.id.clone(),
                    log_ns: now_ns(),
                    plan_id,
                    waypoints: waypoints.clone(),
                });
                self.event_line(
                    Level::Info,
                    format!(
                        "plan {plan_id} {} ({} waypoints, {} bytes, {} retransmissions, {:.2} s)",
                        report.outcome,
                        report.waypoints,
                        report.bytes_sent,
                        report.retransmissions,
                        report.elapsed_s
                    ),
                );
                if let Some(v) = view {
                    self.publish(StreamEvent::Plan(v));
                }
            }
            Err(e) => fail(&self, e.to_string()),
        }
    }
}
