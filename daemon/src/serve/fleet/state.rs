//! The robot state machine: what the daemon knows of one robot, as a pure
//! function of what it was told. [`RobotState::apply`] takes one [`Input`]
//! (a session event, a timer, a step of an upload) and returns the
//! [`Effect`]s it has, for [`super::robot`] to carry out: no locks, no clock,
//! no I/O here, so every transition is tested without a robot.

use std::sync::Arc;
use std::time::Duration;

use hilare_firmware_link::Geometry;
use hilare_protocol::link::host::RobotInfo;
use hilare_protocol::{
    ControllerParams, Event, Fault, PlanInfo, Pose, RunState, Telemetry, Waypoint,
};

use super::robot::RobotError;
use super::runs::{Missing, Runs, RunsPage, ToStore};
use super::view::{
    LinkStateView, PlanStateView, PlanView, RobotView, RunView, StreamEvent, UploadStateView,
    UploadView,
};
use crate::driver::clock::LinkTimeline;
use crate::driver::emulate::RobotProtocol;
use crate::driver::session::{LinkLossPolicy, ShutdownPolicy};
use crate::run::RunEnd;
use crate::serve::config::{RobotConfig, RobotKind};
use crate::serve::log::item::Level;
use crate::truth::correct::Decision;

/// Something that happened to a robot.
#[derive(Debug)]
pub(super) enum Input {
    /// The device could not be opened, or went away; the session retries.
    DeviceDown {
        /// Why.
        error: String,
        /// When it tries again.
        retry_in: Duration,
    },
    /// The handshake completed.
    LinkUp(RobotInfo),
    /// The robot stopped answering, or said goodbye.
    LinkDown(String),
    /// The robot speaks another protocol version.
    Incompatible {
        /// Its version.
        robot_version: u8,
    },
    /// A telemetry sample, received at `log_ns` while the log went to `log_file`.
    Telemetry {
        /// The sample.
        telemetry: Telemetry,
        /// Receive time, ns since the Unix epoch.
        log_ns: u64,
        /// The MCAP file being written.
        log_file: String,
    },
    /// An event the robot reported.
    RobotEvent(Event),
    /// A true pose of the robot from its tracker, received at `now_ns`.
    GroundTruth {
        /// The pose, at its capture time on the daemon's clock.
        pose: crate::truth::TimedPose,
        /// Receive time, ns since the Unix epoch.
        now_ns: u64,
    },
    /// A pose from the robot's tracker was refused (malformed, out of range, sender not allowed).
    GroundTruthRefused(String),
    /// The robot acknowledged the last correction, or it failed (and why), at `now_ns`.
    CorrectionApplied {
        /// `Ok` if the robot took it.
        result: Result<(), String>,
        /// When the answer came.
        now_ns: u64,
    },
    /// Something the session wants said.
    Notice(String),
    /// What the plan cache holds of the plan the robot said it holds ([`Effect::LoadHeldPlan`]).
    HeldPlanLoaded {
        /// The plan the robot holds.
        held: PlanInfo,
        /// Its waypoints, if this daemon kept them.
        waypoints: Option<Vec<Waypoint>>,
    },
    /// The grace after link loss number `loss` passed, `seen` samples in ([`Effect::WatchLinkLoss`]).
    LinkLossGraceOver {
        /// Samples received when the link went.
        seen: u64,
        /// Which loss.
        loss: u64,
    },
    /// The link has stayed `connecting` this long.
    HelloUnanswered(Duration),
    /// A stock robot's device gave no Advanced Sercom answer for `waited`, but `heard`.
    Unanswered {
        /// How long.
        waited: Duration,
        /// What came instead.
        heard: crate::driver::command::Heard,
    },
    /// A plan went to the session for upload ([`RobotState::check_upload`] passed).
    UploadSent {
        /// Its id.
        plan_id: u32,
        /// Its waypoints.
        waypoints: Arc<Vec<Waypoint>>,
        /// The parameters it goes with, and will run with.
        params: ControllerParams,
    },
    /// The robot acknowledged this many waypoints of the upload.
    UploadProgress {
        /// The plan.
        plan_id: u32,
        /// Waypoints acknowledged.
        acked: usize,
    },
    /// The robot committed the plan (and it is kept on disk, if it could be).
    UploadCommitted {
        /// The plan.
        plan_id: u32,
        /// Its waypoints.
        waypoints: Arc<Vec<Waypoint>>,
        /// Parameters it came with, now in force.
        params: Option<ControllerParams>,
        /// Whether it was started at once.
        start: bool,
        /// How the upload went, for the event line.
        summary: String,
    },
    /// The upload failed; the robot kept the plan it had.
    UploadFailed {
        /// The plan.
        plan_id: u32,
        /// Why.
        error: String,
        /// Whether it came with parameters the robot may have taken.
        with_params: bool,
    },
}

/// Something the shell has to do because of an input.
#[derive(Debug, PartialEq)]
pub(super) enum Effect {
    /// Send on the robot's SSE stream.
    Publish(StreamEvent),
    /// A line for the robot's event log and stream.
    Event(Level, String),
    /// Say it in the daemon's own log (`tracing`): a warning, or information.
    Trace {
        /// A warning, else information.
        warn: bool,
        /// Text.
        message: String,
    },
    /// Log a telemetry sample.
    LogTelemetry {
        /// The sample.
        telemetry: Telemetry,
        /// Its receive time.
        log_ns: u64,
        /// Reference velocity in force.
        v_r_mm_s: f32,
        /// The plan the robot is known to run.
        plan_id: Option<u32>,
    },
    /// Log a true pose (`/ROBOT/ground_truth`).
    LogGroundTruth {
        /// The pose, at its capture time.
        pose: crate::truth::TimedPose,
        /// When it was received (the log time).
        log_ns: u64,
    },
    /// Shift the robot's odometry by this offset: a correction from ground truth.
    CorrectPose(crate::truth::correct::Shift),
    /// Log a plan the robot holds.
    LogPlan {
        /// Its id.
        plan_id: u32,
        /// Its waypoints.
        waypoints: Arc<Vec<Waypoint>>,
    },
    /// Feed [`Input::LinkLossGraceOver`] with these after [`LINK_LOSS_GRACE`].
    WatchLinkLoss {
        /// Samples received so far.
        seen: u64,
        /// Which loss.
        loss: u64,
    },
    /// Set up a robot just connected: parameters, geometry, start pose (each when given).
    Configure {
        /// Controller parameters, to every boot.
        params: ControllerParams,
        /// The measured geometry, for hilare's firmware.
        geometry: Option<Geometry>,
        /// The start pose, once per robot boot (see [`RobotState::with_start_given_to`]).
        start: Option<Pose>,
        /// The boot the start pose goes to, to be remembered once it is set.
        boot_id: u32,
    },
    /// Look the plan up in the plan cache and feed [`Input::HeldPlanLoaded`], before the next effect.
    LoadHeldPlan(PlanInfo),
    /// Give the robot back these parameters (an upload that brought others failed).
    RestoreParams(ControllerParams),
    /// Write these to the robot's run store, in order.
    StoreRuns(Vec<ToStore>),
}

/// How long after a link loss a run on hilare's firmware counts as ended by
/// it: the robot's own link-loss timeout (1.5 s), and a second to spare.
pub(super) const LINK_LOSS_GRACE: Duration = Duration::from_millis(2_500);

/// The daemon's plan for a robot, with its waypoints.
#[derive(Clone, Debug)]
struct PlanState {
    view: PlanView,
    waypoints: Arc<Vec<Waypoint>>,
}

/// What the daemon knows of one robot.
#[derive(Debug)]
pub(super) struct RobotState {
    config: RobotConfig,
    link_state: LinkStateView,
    link_error: Option<String>,
    /// The device error of the last [`Input::DeviceDown`], to say a new one only.
    device_error: Option<String>,
    info: Option<RobotInfo>,
    incompatible_version: Option<u8>,
    telemetry: Option<Telemetry>,
    plan: Option<PlanState>,
    runs: Runs,
    params: ControllerParams,
    /// Whether this daemon reached the robot yet (a stock robot's start pose goes then).
    pose_set: bool,
    /// The boot of hilare's firmware last given the start pose, by this daemon or an
    /// earlier one: that boot keeps its own pose (odometry) over a daemon restart.
    start_boot: Option<u32>,
    /// Telemetry samples received so far, to tell whether the link came back.
    telemetry_seen: u64,
    /// Samples the robot sent that never came.
    gaps: super::losses::SampleGaps,
    /// Link losses so far, so that only the latest one's timer decides.
    link_losses: u64,
    /// Boot id of the robot's last hello: a new one means it restarted.
    boot_id: Option<u32>,
    /// The last upload.
    last_upload: Option<UploadView>,
    /// The plan shown before the upload under way, shown again if it fails.
    held_before_upload: Option<PlanState>,
}

impl RobotState {
    /// The same robot, whose boot `boot_id` was given its start pose by an earlier daemon.
    pub(super) fn with_start_given_to(mut self, boot_id: Option<u32>) -> Self {
        self.start_boot = boot_id;
        self
    }

    /// A robot configured so, not yet heard from, whose link runs on `link`.
    pub(super) fn new(config: RobotConfig, link: LinkTimeline) -> Self {
        Self {
            link_state: LinkStateView::Connecting,
            link_error: None,
            device_error: None,
            info: None,
            incompatible_version: None,
            telemetry: None,
            plan: None,
            runs: Runs::new(
                match config.ground_truth.and_then(|g| g.correct) {
                    Some(c) => crate::truth::TruthRecorder::with_correction(c),
                    None => crate::truth::TruthRecorder::new(),
                }
                // Runs, and the corrector's period, are measured in the robot's time.
                .on_link(link)
                .with_tracker_on_robot_clock(matches!(
                    config.ground_truth.map(|g| g.source),
                    Some(crate::truth::config::TruthSource::Emulated(_))
                )),
            ),
            params: config.params,
            pose_set: false,
            start_boot: None,
            telemetry_seen: 0,
            gaps: super::losses::SampleGaps::default(),
            link_losses: 0,
            boot_id: None,
            last_upload: None,
            held_before_upload: None,
            config,
        }
    }

    /// The same robot with the runs a daemon before this one kept, oldest first,
    /// numbering its runs on after `last_run_id`.
    pub(super) fn with_runs(mut self, kept: Vec<RunView>, last_run_id: u32) -> Self {
        self.runs = self.runs.resumed(kept, last_run_id);
        self
    }

    /// Takes one input; returns what to do about it, in order.
    pub(super) fn apply(&mut self, input: Input) -> Vec<Effect> {
        let mut fx = self.apply_input(input);
        let store = self.runs.take_to_store();
        if !store.is_empty() {
            fx.push(Effect::StoreRuns(store));
        }
        fx
    }

    /// What is to be written to the run store since the last input (a read of the runs
    /// may settle some).
    pub(super) fn take_to_store(&mut self) -> Vec<ToStore> {
        self.runs.take_to_store()
    }

    /// The daemon stopped the robot as it stops (`on_shutdown = "stop"`): the run under
    /// way, if any, ends `stopped` here, whatever telemetry of the stop is still on its way.
    pub(super) fn end_run_at_shutdown(&mut self) -> Option<RunView> {
        if self.config.on_shutdown != ShutdownPolicy::Stop {
            return None;
        }
        self.runs.end(RunEnd::Stopped)
    }

    /// Everything still to be written to the run store, ended runs whose ground truth
    /// is still settling as they stand: the daemon stops.
    pub(super) fn take_all_to_store(&mut self, now_ns: u64) -> Vec<ToStore> {
        self.runs.settle(now_ns);
        self.runs.store_unsettled();
        self.runs.take_to_store()
    }

    fn apply_input(&mut self, input: Input) -> Vec<Effect> {
        let mut fx = Vec::new();
        match input {
            Input::DeviceDown { error, retry_in } => {
                // The link error shown carries the retry delay, which grows:
                // compare the device's error alone.
                let changed = self.link_state != LinkStateView::Down
                    || self.device_error.as_deref() != Some(&error);
                self.device_error = Some(error.clone());
                self.link_state = LinkStateView::Down;
                self.link_error = Some(format!("{error}; retrying in {retry_in:?}"));
                self.on_link_loss(&mut fx);
                if changed {
                    fx.push(warn(error.clone()));
                    fx.push(Effect::Event(Level::Warning, format!("link down: {error}")));
                    fx.push(Effect::Publish(StreamEvent::Link {
                        state: LinkStateView::Down,
                        error: Some(error),
                    }));
                }
            }
            Input::LinkUp(info) => self.on_up(info, &mut fx),
            Input::LinkDown(reason) => {
                self.link_state = LinkStateView::Connecting;
                self.link_error = Some(reason.clone());
                fx.push(warn(format!("link down: {reason}")));
                fx.push(Effect::Event(Level::Warning, format!("link down: {reason}")));
                self.on_link_loss(&mut fx);
                fx.push(Effect::Publish(StreamEvent::Link {
                    state: LinkStateView::Connecting,
                    error: Some(reason),
                }));
            }
            Input::Incompatible { robot_version } => {
                let msg = format!(
                    "the robot speaks protocol version {robot_version}, this daemon speaks {}",
                    hilare_protocol::PROTOCOL_VERSION
                );
                self.link_state = LinkStateView::Incompatible;
                self.incompatible_version = Some(robot_version);
                self.link_error = Some(msg.clone());
                fx.push(Effect::Event(Level::Error, msg));
            }
            Input::Telemetry {
                telemetry,
                log_ns,
                log_file,
            } => self.on_telemetry(telemetry, log_ns, &log_file, &mut fx),
            Input::GroundTruth { pose, now_ns } => {
                // A flood is cut here, before it reaches the log.
                if !self.runs.admit_ground_truth(now_ns) {
                    return fx;
                }
                match self.runs.ground_truth(pose, now_ns) {
                    Err(_) => {}
                    Ok(d) => {
                        fx.push(Effect::LogGroundTruth {
                            pose,
                            log_ns: now_ns,
                        });
                        match d {
                            Some(Decision::Shift(d)) => fx.push(Effect::CorrectPose(d)),
                            Some(Decision::Stop(why)) => {
                                fx.push(warn(why.clone()));
                                fx.push(Effect::Event(Level::Warning, why));
                            }
                            None => {}
                        }
                    }
                }
            }
            Input::GroundTruthRefused(why) => self.runs.ground_truth_refused(why),
            Input::CorrectionApplied { result, now_ns } => {
                if let Some(why) = self.runs.correction_applied(result.is_ok(), now_ns) {
                    let why = match result {
                        Err(e) => format!("{why} ({e})"),
                        Ok(()) => why,
                    };
                    fx.push(warn(why.clone()));
                    fx.push(Effect::Event(Level::Warning, why));
                }
            }
            Input::RobotEvent(e) => {
                let msg = match e {
                    Event::WaypointReached { index } => format!("waypoint {index} reached"),
                    Event::PlanCompleted { plan_id } => format!("plan {plan_id} completed"),
                    Event::Fault(Fault::LinkLost) => {
                        "the robot stopped its run: it lost its link to the daemon".into()
                    }
                    Event::Fault(f) => format!("fault: {f:?}"),
                };
                let level = if matches!(e, Event::Fault(_)) {
                    Level::Error
                } else {
                    Level::Info
                };
                fx.push(Effect::Event(level, msg));
            }
            Input::Notice(message) => {
                fx.push(warn(message.clone()));
                fx.push(Effect::Event(Level::Warning, message));
            }
            Input::HeldPlanLoaded { held, waypoints } => match waypoints {
                Some(waypoints) => {
                    // The robot is given these on every connect (`Configure`).
                    let view = PlanView {
                        plan_id: held.plan_id,
                        state: PlanStateView::Ready,
                        waypoints_acked: waypoints.len(),
                        waypoints_total: waypoints.len(),
                        current_waypoint: None,
                        error: None,
                        last_upload: None,
                        params: self.params,
                        params_configured: self.params == self.config.params,
                    };
                    let waypoints = Arc::new(waypoints);
                    self.plan = Some(PlanState {
                        view: view.clone(),
                        waypoints: waypoints.clone(),
                    });
                    fx.push(Effect::LogPlan {
                        plan_id: held.plan_id,
                        waypoints,
                    });
                    fx.push(Effect::Event(
                        Level::Info,
                        format!(
                            "the robot holds plan {} ({} waypoints), uploaded earlier by this daemon",
                            held.plan_id, held.count
                        ),
                    ));
                    fx.push(self.plan_event(view));
                }
                None => fx.push(Effect::Event(
                    Level::Warning,
                    format!(
                        "the robot holds plan {} ({} waypoints) that this daemon has no copy of; upload it again to follow its runs",
                        held.plan_id, held.count
                    ),
                )),
            },
            Input::LinkLossGraceOver { seen, loss } => {
                // Only the latest loss decides, and only if no sample came since.
                if self.telemetry_seen == seen && self.link_losses == loss {
                    self.end_run_by_link_loss(&mut fx);
                }
            }
            Input::HelloUnanswered(waited) => {
                let device = match &self.config.kind {
                    RobotKind::Serial { device, .. } => device.as_str(),
                    RobotKind::Emulated => "the emulated robot",
                };
                let m = if self.info.is_none() {
                    format!(
                        "no answer to hello from {device} for {} s — is it a stock robot? try --robot {}={device}:asercom (or protocol = \"asercom\" in the config)",
                        waited.as_secs(),
                        self.config.id
                    )
                } else {
                    format!(
                        "no answer to hello from {device} for {} s — is the robot on and in range?",
                        waited.as_secs()
                    )
                };
                self.link_error = Some(m.clone());
                fx.push(warn(m.clone()));
                fx.push(Effect::Event(Level::Warning, m));
            }
            Input::Unanswered { waited, heard } => {
                use crate::driver::command::Heard;
                let device = match &self.config.kind {
                    RobotKind::Serial { device, .. } => device.as_str(),
                    RobotKind::Emulated => "the emulated robot",
                };
                let secs = waited.as_secs();
                let m = match heard {
                    Heard::HilareFrames => format!(
                        "{device} gave no Advanced Sercom answer for {secs} s, but hilare's frames: the robot runs hilare's firmware; try --robot {}={device} (or protocol = \"hilare\" in the config)",
                        self.config.id
                    ),
                    Heard::Nothing => format!(
                        "no answer from {device} for {secs} s, not a byte — is the robot on, paired and in range? A robot with hilare's firmware is silent to Advanced Sercom: then try --robot {}={device} (or protocol = \"hilare\" in the config)",
                        self.config.id
                    ),
                    Heard::Other { bytes } => format!(
                        "{device} gave {bytes} bytes in {secs} s but no Advanced Sercom answer — another firmware, or another baud rate?"
                    ),
                };
                self.link_error = Some(m.clone());
                fx.push(warn(m.clone()));
                fx.push(Effect::Event(Level::Warning, m));
            }
            Input::UploadSent {
                plan_id,
                waypoints,
                params,
            } => {
                self.held_before_upload = self
                    .plan
                    .take()
                    .filter(|p| p.view.state != PlanStateView::Failed);
                self.last_upload = Some(UploadView {
                    plan_id,
                    state: UploadStateView::Uploading,
                    error: None,
                });
                self.plan = Some(PlanState {
                    view: PlanView {
                        plan_id,
                        state: PlanStateView::Uploading,
                        waypoints_acked: 0,
                        waypoints_total: waypoints.len(),
                        current_waypoint: None,
                        error: None,
                        last_upload: None,
                        params,
                        params_configured: params == self.config.params,
                    },
                    waypoints,
                });
            }
            Input::UploadProgress { plan_id, acked } => {
                if let Some(p) = self.plan.as_mut().filter(|p| p.view.plan_id == plan_id) {
                    p.view.waypoints_acked = acked;
                }
            }
            Input::UploadCommitted {
                plan_id,
                waypoints,
                params,
                start,
                summary,
            } => {
                if let Some(p) = params {
                    // The robot took them before the first waypoint went out.
                    self.params = p;
                }
                self.held_before_upload = None;
                self.last_upload = Some(UploadView {
                    plan_id,
                    state: UploadStateView::Committed,
                    error: None,
                });
                let view = self
                    .plan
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
                    });
                fx.push(Effect::LogPlan { plan_id, waypoints });
                fx.push(Effect::Event(Level::Info, format!("plan {plan_id} {summary}")));
                if let Some(view) = view {
                    fx.push(self.plan_event(view));
                }
            }
            Input::UploadFailed {
                plan_id,
                error,
                with_params,
            } => {
                self.last_upload = Some(UploadView {
                    plan_id,
                    state: UploadStateView::Failed,
                    error: Some(error.clone()),
                });
                let held = self.held_before_upload.take();
                let view = match self.plan.as_mut() {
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
                };
                fx.push(Effect::Event(
                    Level::Error,
                    format!("upload of plan {plan_id} failed: {error}"),
                ));
                if let Some(v) = view {
                    fx.push(self.plan_event(v));
                }
                if with_params {
                    // The robot may have taken the plan's parameters before the
                    // upload failed: give it back those the daemon shows, which
                    // the plan it kept was running with.
                    fx.push(Effect::RestoreParams(self.params));
                }
            }
        }
        fx
    }

    /// Whether an upload of `waypoints` may go to the session now.
    pub(super) fn check_upload(&self, waypoints: usize) -> Result<(), RobotError> {
        let id = &self.config.id;
        if self.link_state != LinkStateView::Up {
            return Err(RobotError::NotConnected(format!(
                "robot {id} is not connected ({}); the plan was not sent",
                self.link_error.as_deref().unwrap_or("connecting")
            )));
        }
        if let Some(cap) = self.info.as_ref().map(|i| i.plan_capacity) {
            if waypoints > cap as usize {
                return Err(RobotError::Invalid(format!(
                    "the plan has {waypoints} waypoints but robot {id} holds at most {cap}"
                )));
            }
        }
        if self
            .plan
            .as_ref()
            .is_some_and(|p| p.view.state == PlanStateView::Uploading)
        {
            return Err(RobotError::Conflict(format!(
                "a plan is already being uploaded to robot {id}; wait for it to finish"
            )));
        }
        Ok(())
    }

    /// What the API shows; `log_error` is why the MCAP log is not being written.
    pub(super) fn view(&self, log_error: Option<String>) -> RobotView {
        RobotView {
            id: self.config.id.clone(),
            device: match &self.config.kind {
                RobotKind::Serial { device, .. } => device.clone(),
                RobotKind::Emulated => "emulated".into(),
            },
            link_state: self.link_state,
            link_error: self.link_error.clone(),
            firmware: self.info.as_ref().map(|i| i.firmware_id.to_string()),
            protocol_version: self
                .incompatible_version
                .unwrap_or(hilare_protocol::PROTOCOL_VERSION),
            plan_capacity: self.info.as_ref().map(|i| i.plan_capacity),
            v_r_mm_s: self.params.v_r_mm_s,
            pose: self.telemetry.map(|t| t.pose),
            telemetry: self.telemetry.as_ref().map(Into::into),
            plan: self.plan(),
            log_error,
            samples_missed: self.gaps.missed(),
            ground_truth: self
                .config
                .ground_truth
                .map(|_| self.runs.truth_stats().clone()),
        }
    }

    /// The link state.
    pub(super) fn link_state(&self) -> LinkStateView {
        self.link_state
    }

    /// The controller parameters in force: those of the plan the robot holds (its
    /// upload's, or the configured ones), the configured ones before any upload.
    #[cfg(test)]
    pub(super) fn params(&self) -> ControllerParams {
        self.params
    }

    /// The robot's configured controller parameters: what a plan uploaded without
    /// `params` runs with, and what a plan's `params` override.
    pub(super) fn configured_params(&self) -> ControllerParams {
        self.config.params
    }

    /// The plan's id and waypoints, if any (the waypoints the robot tracks, or is being sent).
    pub(super) fn plan_waypoints(&self) -> Option<(u32, Arc<Vec<Waypoint>>)> {
        self.plan
            .as_ref()
            .map(|p| (p.view.plan_id, p.waypoints.clone()))
    }

    /// The plan as the API shows it, with the last upload beside it.
    pub(super) fn plan(&self) -> Option<PlanView> {
        self.plan.as_ref().map(|p| PlanView {
            last_upload: self.last_upload.clone(),
            ..p.view.clone()
        })
    }

    /// Runs, oldest first, the active one last, as the last input left them.
    #[cfg(test)]
    pub(super) fn runs(&self) -> Vec<RunView> {
        self.runs.all()
    }

    /// Runs as at `now_ns`, a page of them (see [`Runs::page`]): those whose ground
    /// truth has settled by then are measured for good first, so a run on a robot
    /// that sends nothing more (its link lost, no tracker) still comes to
    /// `ground_truth_settled`.
    pub(super) fn runs_at(&mut self, now_ns: u64, before: Option<u32>, limit: usize) -> RunsPage {
        self.runs.settle(now_ns);
        self.runs.page(before, limit)
    }

    /// Run `run_id` as at `now_ns` (see [`Self::runs_at`]), or why it is not there.
    pub(super) fn run_at(&mut self, now_ns: u64, run_id: u32) -> Result<RunView, Missing> {
        self.runs.settle(now_ns);
        self.runs.get(run_id)
    }

    /// A plan event, with the last upload beside the plan.
    fn plan_event(&self, view: PlanView) -> Effect {
        Effect::Publish(StreamEvent::Plan(PlanView {
            last_upload: self.last_upload.clone(),
            ..view
        }))
    }

    /// A run ended: say so, with `why`.
    fn run_ended(run: RunView, level: Level, why: String, fx: &mut Vec<Effect>) {
        fx.push(Effect::Event(level, why));
        fx.push(Effect::Publish(StreamEvent::Run(run)));
    }

    fn on_up(&mut self, info: RobotInfo, fx: &mut Vec<Effect>) {
        // Stock robots have no boot id (0): a restart shows as a clock gone back instead.
        let before = self.boot_id.replace(info.boot_id);
        if info.boot_id != 0 && before.is_some_and(|b| b != info.boot_id) {
            // A new boot: the robot's run (and plan) are gone. The run ends
            // here, with the duration its old boot's clock measured.
            if let Some(run) = self.runs.end(RunEnd::RobotRestarted) {
                let why = format!(
                    "run {} ended: the robot restarted after {:.1} s of it",
                    run.run_id, run.duration_s
                );
                Self::run_ended(run, Level::Warning, why, fx);
            }
        }
        self.link_state = LinkStateView::Up;
        self.link_error = None;
        self.incompatible_version = None;
        // However it went down, the time it was down is no gap.
        self.gaps.link_down();
        self.info = Some(info.clone());
        let first = !std::mem::replace(&mut self.pose_set, true);
        // hilare's firmware keeps its pose for as long as it runs: a boot that was given
        // the start pose (before a daemon restart too) keeps the pose it has. A stock
        // robot's odometry is the daemon's own and starts again with it (boot id 0).
        let give_start = match info.boot_id {
            0 => first,
            boot => self.start_boot != Some(boot),
        };
        if give_start && info.boot_id != 0 && self.config.start.is_some() {
            self.start_boot = Some(info.boot_id);
        }
        self.reconcile_plan(info.plan, fx);
        fx.push(Effect::Trace {
            warn: false,
            message: format!("link up: {}", info.firmware_id),
        });
        fx.push(Effect::Event(
            Level::Info,
            format!(
                "link up: {} (plan capacity {}, boot {:#x})",
                info.firmware_id, info.plan_capacity, info.boot_id
            ),
        ));
        fx.push(Effect::Publish(StreamEvent::Link {
            state: LinkStateView::Up,
            error: None,
        }));
        // Parameters go to every boot; the start pose once a boot, so a reconnect
        // mid-run (or a daemon restart) does not reset the robot's odometry.
        fx.push(Effect::Configure {
            params: self.params,
            geometry: self
                .config
                .geometry
                .filter(|_| self.config.protocol == RobotProtocol::Hilare),
            start: if give_start { self.config.start } else { None },
            boot_id: info.boot_id,
        });
    }

    /// Makes the plan shown agree with the plan the robot says it holds.
    fn reconcile_plan(&mut self, held: Option<PlanInfo>, fx: &mut Vec<Effect>) {
        let shown = match &self.plan {
            // An upload under way settles this itself.
            Some(p) if p.view.state == PlanStateView::Uploading => return,
            Some(p) if p.view.state != PlanStateView::Failed => Some(p.view.plan_id),
            _ => None,
        };
        match held {
            Some(h) if shown == Some(h.plan_id) => {}
            Some(h) => fx.push(Effect::LoadHeldPlan(h)),
            None if shown.is_some() => {
                self.plan = None;
                fx.push(Effect::Event(
                    Level::Warning,
                    "the robot no longer holds the plan (it restarted); upload it again".into(),
                ));
            }
            None => {}
        }
    }

    /// With `on_link_loss = "stop"` the robot ends its run when the link
    /// goes. A stock robot's driver ends it at once, so the run is recorded
    /// as ended by the link loss now. hilare's firmware ends it itself after
    /// its link-loss timeout: the run is recorded so once that time has
    /// passed without the link coming back, or when the robot reports the
    /// fault; a link back sooner (a device that blinked) continues the run.
    fn on_link_loss(&mut self, fx: &mut Vec<Effect>) {
        if self.config.on_link_loss != LinkLossPolicy::Stop {
            return;
        }
        if self.config.protocol == RobotProtocol::Hilare {
            if !self.runs.link_lost() {
                return;
            }
            self.link_losses += 1;
            fx.push(Effect::WatchLinkLoss {
                seen: self.telemetry_seen,
                loss: self.link_losses,
            });
        } else {
            self.end_run_by_link_loss(fx);
        }
    }

    fn end_run_by_link_loss(&mut self, fx: &mut Vec<Effect>) {
        if let Some(run) = self.runs.end(RunEnd::LinkLost) {
            let why = format!(
                "run {} ended by the link loss after {:.1} s",
                run.run_id, run.duration_s
            );
            Self::run_ended(run, Level::Warning, why, fx);
        }
    }

    fn on_telemetry(&mut self, t: Telemetry, log_ns: u64, log_file: &str, fx: &mut Vec<Effect>) {
        self.telemetry_seen += 1;
        // A stock robot's samples are the daemon's own (its driver makes them): none go missing.
        let missing = if self.config.protocol == RobotProtocol::Hilare {
            self.gaps.sample(t.time_ms)
        } else {
            0
        };
        let plan_id = self
            .runs
            .active_plan_id()
            .or_else(|| self.plan.as_ref().map(|p| p.view.plan_id));
        fx.push(Effect::LogTelemetry {
            telemetry: t,
            log_ns,
            v_r_mm_s: self.params.v_r_mm_s,
            plan_id,
        });
        self.telemetry = Some(t);
        let mut plan_changed = None;
        // Plan state follows the robot, except while uploading or after a failure.
        if let Some(p) = self.plan.as_mut() {
            if !matches!(
                p.view.state,
                PlanStateView::Uploading | PlanStateView::Failed
            ) {
                let new = match t.state {
                    RunState::Ready => Some(PlanStateView::Ready),
                    RunState::Running => Some(PlanStateView::Running),
                    RunState::Paused => Some(PlanStateView::Paused),
                    RunState::Completed => Some(PlanStateView::Completed),
                    RunState::Stopped | RunState::Faulted => Some(PlanStateView::Stopped),
                    RunState::NoPlan => None,
                };
                let current = (t.state == RunState::Running).then_some(t.waypoint_index);
                if let Some(new) = new {
                    let state_changed = new != p.view.state;
                    p.view.state = new;
                    p.view.current_waypoint = current;
                    if state_changed {
                        plan_changed = Some(p.view.clone());
                    }
                }
            }
        }
        let plan = self.plan.as_ref().map(|p| (p.view.plan_id, &p.waypoints));
        let finished = self
            .runs
            .sample(&t, plan, self.params.v_r_mm_s, log_ns, log_file, missing);
        fx.push(Effect::Publish(StreamEvent::Telemetry((&t).into())));
        if let Some(p) = plan_changed {
            fx.push(self.plan_event(p));
        }
        if let Some(run) = finished {
            let why = format!(
                "run {} ended ({}): average cross-track error {:.2} mm, average velocity error {:.2} mm/s",
                run.run_id,
                run.end_state.map_or("?", RunEnd::as_str),
                run.avg_cross_track_error_mm,
                run.avg_linear_velocity_error_mm_s
            );
            Self::run_ended(run, Level::Info, why, fx);
        }
    }
}

fn warn(message: String) -> Effect {
    Effect::Trace {
        warn: true,
        message,
    }
}

#[cfg(test)]
mod tests {
    use hilare_protocol::link::host::RobotInfo;

    use super::*;
    use crate::driver::session::ShutdownPolicy;

    fn config(protocol: RobotProtocol, on_link_loss: LinkLossPolicy) -> RobotConfig {
        RobotConfig {
            id: "r1".into(),
            ros_name: "r1".into(),
            kind: RobotKind::Serial {
                device: "/dev/rfcomm0".into(),
                baud: 115_200,
            },
            start: Some(Pose::new(10.0, 20.0, 0.5)),
            params: ControllerParams::PAPER,
            protocol,
            geometry: None,
            on_link_loss,
            on_shutdown: ShutdownPolicy::Stop,
            time_scale: 1.0,
            emulation: Default::default(),
            ground_truth: None,
        }
    }

    fn hilare() -> RobotState {
        RobotState::new(
            config(RobotProtocol::Hilare, LinkLossPolicy::Stop),
            LinkTimeline::REAL_TIME,
        )
    }

    fn info(boot_id: u32, plan: Option<PlanInfo>) -> RobotInfo {
        RobotInfo {
            firmware_id: heapless::String::try_from("hilare-test 1").expect("fits"),
            plan_capacity: 8,
            max_frame_len: 256,
            window: 4,
            boot_id,
            plan,
        }
    }

    fn waypoints(n: usize) -> Arc<Vec<Waypoint>> {
        Arc::new(
            (1..=n)
                .map(|i| Waypoint::new(i as f32 * 100.0, 0.0))
                .collect(),
        )
    }

    fn sample(time_ms: u32, state: RunState) -> Input {
        Input::Telemetry {
            telemetry: Telemetry {
                time_ms,
                pose: Pose::new(50.0, 3.0, 0.0),
                v_mm_s: 30.0,
                state,
                ..Telemetry::default()
            },
            log_ns: 1_000 + time_ms as u64,
            log_file: "hilare-1.mcap".into(),
        }
    }

    /// A robot up, holding committed plan 7 of `n` waypoints.
    fn with_plan(mut s: RobotState, n: usize) -> RobotState {
        s.apply(Input::LinkUp(info(1, None)));
        s.check_upload(n).expect("may upload");
        s.apply(Input::UploadSent {
            plan_id: 7,
            waypoints: waypoints(n),
            params: ControllerParams::PAPER,
        });
        s.apply(Input::UploadCommitted {
            plan_id: 7,
            waypoints: waypoints(n),
            params: None,
            start: false,
            summary: "committed".into(),
        });
        s
    }

    fn runs_published(fx: &[Effect]) -> Vec<RunView> {
        fx.iter()
            .filter_map(|e| match e {
                Effect::Publish(StreamEvent::Run(r)) => Some(r.clone()),
                _ => None,
            })
            .collect()
    }

    fn plans_published(fx: &[Effect]) -> Vec<PlanView> {
        fx.iter()
            .filter_map(|e| match e {
                Effect::Publish(StreamEvent::Plan(p)) => Some(p.clone()),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn the_start_pose_goes_on_first_contact_only_and_parameters_to_every_boot() {
        let mut s = hilare();
        assert_eq!(s.link_state(), LinkStateView::Connecting);
        let fx = s.apply(Input::LinkUp(info(1, None)));
        assert_eq!(s.link_state(), LinkStateView::Up);
        assert!(fx.contains(&Effect::Publish(StreamEvent::Link {
            state: LinkStateView::Up,
            error: None
        })));
        let configure = |fx: &[Effect]| {
            fx.iter()
                .find_map(|e| match e {
                    Effect::Configure { params, start, .. } => Some((*params, *start)),
                    _ => None,
                })
                .expect("configures")
        };
        assert_eq!(
            configure(&fx),
            (ControllerParams::PAPER, Some(Pose::new(10.0, 20.0, 0.5)))
        );
        s.apply(Input::LinkDown("silent".into()));
        assert_eq!(s.link_state(), LinkStateView::Connecting);
        assert_eq!(s.view(None).link_error.as_deref(), Some("silent"));
        let fx = s.apply(Input::LinkUp(info(1, None)));
        assert_eq!(configure(&fx), (ControllerParams::PAPER, None));
    }

    #[test]
    fn a_boot_given_the_start_pose_keeps_its_own_over_a_daemon_restart() {
        let configure = |fx: &[Effect]| {
            fx.iter()
                .find_map(|e| match e {
                    Effect::Configure { start, boot_id, .. } => Some((*start, *boot_id)),
                    _ => None,
                })
                .expect("configures")
        };
        // Boot 1 had it from the daemon before this one.
        let mut s = hilare().with_start_given_to(Some(1));
        assert_eq!(configure(&s.apply(Input::LinkUp(info(1, None)))), (None, 1));
        s.apply(Input::LinkDown("silent".into()));
        // A new boot is at its odometry's origin: it gets the start pose, once.
        let start = Some(Pose::new(10.0, 20.0, 0.5));
        assert_eq!(
            configure(&s.apply(Input::LinkUp(info(2, None)))),
            (start, 2)
        );
        s.apply(Input::LinkDown("silent".into()));
        assert_eq!(configure(&s.apply(Input::LinkUp(info(2, None)))), (None, 2));
    }

    #[test]
    fn a_device_down_again_with_the_same_error_is_said_once() {
        let mut s = hilare();
        let down = || Input::DeviceDown {
            error: "no such device".into(),
            retry_in: Duration::from_secs(1),
        };
        let first = s.apply(down());
        assert_eq!(s.link_state(), LinkStateView::Down);
        assert!(first
            .iter()
            .any(|e| matches!(e, Effect::Publish(StreamEvent::Link { .. }))));
        assert!(s.apply(down()).is_empty());
    }

    #[test]
    fn uploads_are_refused_while_not_connected_too_long_or_another_is_under_way() {
        let mut s = hilare();
        assert!(matches!(
            s.check_upload(3),
            Err(RobotError::NotConnected(_))
        ));
        s.apply(Input::LinkUp(info(1, None)));
        assert!(matches!(s.check_upload(9), Err(RobotError::Invalid(_))));
        s.check_upload(8).expect("fits");
        s.apply(Input::UploadSent {
            plan_id: 7,
            waypoints: waypoints(8),
            params: ControllerParams::PAPER,
        });
        assert!(matches!(s.check_upload(2), Err(RobotError::Conflict(_))));
        assert_eq!(s.plan().expect("shown").state, PlanStateView::Uploading);
    }

    #[test]
    fn an_upload_commits_with_its_parameters_and_shows_its_progress() {
        let mut s = hilare();
        s.apply(Input::LinkUp(info(1, None)));
        s.apply(Input::UploadSent {
            plan_id: 7,
            waypoints: waypoints(4),
            params: ControllerParams::PAPER,
        });
        s.apply(Input::UploadProgress {
            plan_id: 7,
            acked: 2,
        });
        assert_eq!(s.plan().expect("shown").waypoints_acked, 2);
        let params = ControllerParams {
            v_r_mm_s: 55.0,
            ..ControllerParams::PAPER
        };
        let fx = s.apply(Input::UploadCommitted {
            plan_id: 7,
            waypoints: waypoints(4),
            params: Some(params),
            start: true,
            summary: "committed".into(),
        });
        assert_eq!(s.params().v_r_mm_s, 55.0);
        let plan = s.plan().expect("shown");
        assert_eq!(
            (plan.state, plan.waypoints_acked),
            (PlanStateView::Running, 4)
        );
        assert_eq!(
            plan.last_upload.map(|u| u.state),
            Some(UploadStateView::Committed)
        );
        assert!(fx
            .iter()
            .any(|e| matches!(e, Effect::LogPlan { plan_id: 7, .. })));
        let published = plans_published(&fx);
        assert_eq!(published.len(), 1);
        assert_eq!(
            published[0].last_upload.as_ref().map(|u| u.state),
            Some(UploadStateView::Committed),
            "a plan event carries the upload beside it"
        );
    }

    #[test]
    fn a_failed_upload_shows_the_plan_the_robot_kept_and_gives_back_the_parameters() {
        let mut s = with_plan(hilare(), 3);
        s.apply(Input::UploadSent {
            plan_id: 9,
            waypoints: waypoints(5),
            params: ControllerParams::PAPER,
        });
        let fx = s.apply(Input::UploadFailed {
            plan_id: 9,
            error: "timed out".into(),
            with_params: true,
        });
        let plan = s.plan().expect("shown");
        assert_eq!((plan.plan_id, plan.state), (7, PlanStateView::Ready));
        let last = plan.last_upload.expect("kept");
        assert_eq!((last.plan_id, last.state), (9, UploadStateView::Failed));
        assert_eq!(last.error.as_deref(), Some("timed out"));
        assert!(fx.contains(&Effect::RestoreParams(ControllerParams::PAPER)));
        // Without a plan before it, the failed one shows as failed, with why.
        let mut s = hilare();
        s.apply(Input::LinkUp(info(1, None)));
        s.apply(Input::UploadSent {
            plan_id: 9,
            waypoints: waypoints(5),
            params: ControllerParams::PAPER,
        });
        let fx = s.apply(Input::UploadFailed {
            plan_id: 9,
            error: "refused".into(),
            with_params: false,
        });
        let plan = s.plan().expect("shown");
        assert_eq!(plan.state, PlanStateView::Failed);
        assert_eq!(plan.error.as_deref(), Some("refused"));
        assert!(!fx.iter().any(|e| matches!(e, Effect::RestoreParams(_))));
    }

    #[test]
    fn a_run_follows_the_telemetry_from_start_to_completion() {
        let mut s = with_plan(hilare(), 2);
        let fx = s.apply(sample(1_000, RunState::Running));
        assert!(fx.iter().any(|e| matches!(
            e,
            Effect::LogTelemetry {
                plan_id: Some(7),
                ..
            }
        )));
        assert_eq!(
            plans_published(&fx)
                .iter()
                .map(|p| p.state)
                .collect::<Vec<_>>(),
            [PlanStateView::Running]
        );
        let runs = s.runs();
        assert_eq!(runs.len(), 1);
        assert!(runs[0].active);
        assert_eq!(
            (runs[0].run_id, runs[0].plan_id, runs[0].start_log_ns),
            (1, 7, 2_000)
        );
        assert_eq!(runs[0].log_file, "hilare-1.mcap");
        // Same state, no plan event.
        assert!(plans_published(&s.apply(sample(1_020, RunState::Running))).is_empty());
        let fx = s.apply(sample(1_040, RunState::Completed));
        let ended = runs_published(&fx);
        assert_eq!(ended.len(), 1);
        assert_eq!(ended[0].end_state, Some(RunEnd::Completed));
        assert!(ended[0].reached_final_waypoint && !ended[0].active);
        assert_eq!(ended[0].samples, 2);
        assert!((ended[0].duration_s - 0.04).abs() < 1e-9);
        assert_eq!(s.plan().expect("shown").state, PlanStateView::Completed);
        assert_eq!(s.runs(), ended, "kept, and no run active");
        // The next start is run 2.
        s.apply(sample(2_000, RunState::Running));
        assert_eq!(
            s.runs().last().map(|r| (r.run_id, r.active)),
            Some((2, true))
        );
    }

    #[test]
    fn a_runs_record_counts_the_samples_that_went_missing_in_it() {
        let mut s = with_plan(hilare(), 2);
        // Before the run: a gap that is not the run's.
        s.apply(sample(500, RunState::Ready));
        s.apply(sample(600, RunState::Ready));
        s.apply(sample(1_000, RunState::Running));
        s.apply(sample(1_020, RunState::Running));
        // 1040 and 1060 never came.
        s.apply(sample(1_080, RunState::Running));
        assert_eq!(s.runs().last().map(|r| r.samples_missed), Some(2));
        let fx = s.apply(sample(1_160, RunState::Completed));
        let ended = runs_published(&fx);
        assert_eq!(ended[0].samples_missed, 5, "{ended:?}");
        assert_eq!(s.view(None).samples_missed, 4 + 19 + 2 + 3);
    }

    /// A sample at `time_ms` on the robot's clock, received as many ms into the epoch.
    fn sample_at_ms(time_ms: u32, state: RunState) -> Input {
        match sample(time_ms, state) {
            Input::Telemetry {
                telemetry,
                log_file,
                ..
            } => Input::Telemetry {
                telemetry,
                log_ns: u64::from(time_ms) * 1_000_000,
                log_file,
            },
            other => other,
        }
    }

    fn stored(fx: &[Effect]) -> Vec<ToStore> {
        fx.iter()
            .filter_map(|e| match e {
                Effect::StoreRuns(items) => Some(items.clone()),
                _ => None,
            })
            .flatten()
            .collect()
    }

    #[test]
    fn five_thousand_runs_keep_the_last_thousand_records_and_store_each_once() {
        const MS: u64 = 1_000_000;
        let mut s = with_plan(hilare(), 2);
        let mut to_store = Vec::new();
        for i in 0..5_000u32 {
            let t = 1_000 + i * 100;
            to_store.extend(stored(&s.apply(sample_at_ms(t, RunState::Running))));
            to_store.extend(stored(&s.apply(sample_at_ms(t + 40, RunState::Completed))));
        }
        // The last run's record settles a second after it ended.
        to_store.extend(stored(&s.apply(sample_at_ms(503_000, RunState::Completed))));
        let page = s.runs_at(503_000 * MS, None, usize::MAX);
        assert_eq!(page.runs.len(), super::super::runs::RUNS_KEPT);
        assert_eq!(page.runs.first().map(|r| r.run_id), Some(4_001));
        assert_eq!(page.runs.last().map(|r| r.run_id), Some(5_000));
        assert!(!page.more);
        let started: Vec<u32> = to_store
            .iter()
            .filter_map(|t| match t {
                ToStore::Started(id) => Some(*id),
                ToStore::Ended(_) => None,
            })
            .collect();
        let ended: Vec<u32> = to_store
            .iter()
            .filter_map(|t| match t {
                ToStore::Ended(r) => Some(r.run_id),
                ToStore::Started(_) => None,
            })
            .collect();
        assert_eq!(started, (1..=5_000).collect::<Vec<_>>());
        assert_eq!(
            ended,
            (1..=5_000).collect::<Vec<_>>(),
            "each record once, in order"
        );
        assert_eq!(
            s.run_at(503_000 * MS, 3_000),
            Err(Missing::Forgotten { oldest: 4_001 })
        );
        assert_eq!(s.run_at(503_000 * MS, 6_000), Err(Missing::Unknown));
        assert_eq!(s.run_at(503_000 * MS, 4_001).map(|r| r.run_id), Ok(4_001));
    }

    #[test]
    fn runs_come_a_page_at_a_time_newest_first_and_numbering_goes_on_after_the_kept_ones() {
        const MS: u64 = 1_000_000;
        let mut s = with_plan(hilare(), 2);
        for i in 0..10u32 {
            let t = 1_000 + i * 100;
            s.apply(sample_at_ms(t, RunState::Running));
            s.apply(sample_at_ms(t + 40, RunState::Completed));
        }
        s.apply(sample_at_ms(5_000, RunState::Running));
        let ids = |p: &RunsPage| p.runs.iter().map(|r| r.run_id).collect::<Vec<_>>();
        let page = s.runs_at(5_000 * MS, None, 4);
        assert_eq!(
            ids(&page),
            [8, 9, 10, 11],
            "the newest, oldest first, the active last"
        );
        assert!(page.runs[3].active && page.more);
        let page = s.runs_at(5_000 * MS, Some(8), 4);
        assert_eq!(ids(&page), [4, 5, 6, 7]);
        assert!(page.more);
        let page = s.runs_at(5_000 * MS, Some(4), 4);
        assert_eq!(ids(&page), [1, 2, 3]);
        assert!(!page.more);
        // A daemon after this one, given the records kept and the highest number given.
        let kept = s.runs_at(9_000 * MS, None, usize::MAX).runs;
        let kept: Vec<RunView> = kept.into_iter().filter(|r| !r.active).collect();
        let mut next = with_plan(hilare(), 2).with_runs(kept.clone(), 11);
        assert_eq!(next.runs_at(0, None, usize::MAX).runs, kept);
        let fx = next.apply(sample_at_ms(1_000, RunState::Running));
        assert_eq!(
            stored(&fx),
            [ToStore::Started(12)],
            "11 was taken, though it never ended"
        );
        assert_eq!(
            next.runs().last().map(|r| (r.run_id, r.active)),
            Some((12, true))
        );
    }

    #[test]
    fn without_a_plan_the_daemon_knows_a_running_robot_makes_no_run() {
        let mut s = hilare();
        s.apply(Input::LinkUp(info(1, None)));
        s.apply(sample(0, RunState::Running));
        assert!(s.runs().is_empty());
    }

    #[test]
    fn a_stock_robot_s_run_ends_at_once_when_its_link_goes() {
        let mut s = with_plan(
            RobotState::new(
                config(RobotProtocol::Asercom, LinkLossPolicy::Stop),
                LinkTimeline::REAL_TIME,
            ),
            2,
        );
        s.apply(sample(0, RunState::Running));
        let fx = s.apply(Input::DeviceDown {
            error: "gone".into(),
            retry_in: Duration::from_secs(1),
        });
        let ended = runs_published(&fx);
        assert_eq!(ended.len(), 1);
        assert_eq!(ended[0].end_state, Some(RunEnd::LinkLost));
        // Back, and running again: a new run.
        s.apply(Input::LinkUp(info(
            0,
            Some(PlanInfo {
                plan_id: 7,
                count: 2,
                crc32: 0,
            }),
        )));
        s.apply(sample(5_000, RunState::Running));
        assert_eq!(
            s.runs().iter().map(|r| r.active).collect::<Vec<_>>(),
            [false, true]
        );
    }

    #[test]
    fn a_hilare_run_ends_by_the_link_loss_only_if_the_link_stays_away() {
        let mut s = with_plan(hilare(), 2);
        s.apply(sample(0, RunState::Running));
        let fx = s.apply(Input::LinkDown("silent".into()));
        let (seen, loss) = fx
            .iter()
            .find_map(|e| match e {
                Effect::WatchLinkLoss { seen, loss } => Some((*seen, *loss)),
                _ => None,
            })
            .expect("watches the loss");
        // A sample came back before the grace ran out: the run goes on.
        s.apply(sample(20, RunState::Running));
        assert!(s.apply(Input::LinkLossGraceOver { seen, loss }).is_empty());
        assert!(s.runs()[0].active);
        // Gone again, and for good.
        let fx = s.apply(Input::LinkDown("silent".into()));
        let Some(Effect::WatchLinkLoss { seen, loss }) = fx
            .into_iter()
            .find(|e| matches!(e, Effect::WatchLinkLoss { .. }))
        else {
            panic!("watches the second loss");
        };
        let ended = runs_published(&s.apply(Input::LinkLossGraceOver { seen, loss }));
        assert_eq!(ended[0].end_state, Some(RunEnd::LinkLost));
    }

    #[test]
    fn the_robot_faulting_its_run_after_a_link_loss_is_recorded_as_the_link_loss() {
        let mut s = with_plan(hilare(), 2);
        s.apply(sample(0, RunState::Running));
        s.apply(Input::LinkDown("silent".into()));
        s.apply(Input::LinkUp(info(
            1,
            Some(PlanInfo {
                plan_id: 7,
                count: 2,
                crc32: 0,
            }),
        )));
        let ended = runs_published(&s.apply(sample(1_600, RunState::Faulted)));
        assert_eq!(ended[0].end_state, Some(RunEnd::LinkLost));
    }

    #[test]
    fn with_continue_a_link_loss_leaves_the_run_alone() {
        let mut s = with_plan(
            RobotState::new(
                config(RobotProtocol::Asercom, LinkLossPolicy::Continue),
                LinkTimeline::REAL_TIME,
            ),
            2,
        );
        s.apply(sample(0, RunState::Running));
        let fx = s.apply(Input::LinkDown("silent".into()));
        assert!(runs_published(&fx).is_empty());
        assert!(!fx.iter().any(|e| matches!(e, Effect::WatchLinkLoss { .. })));
        assert!(s.runs()[0].active);
    }

    #[test]
    fn a_new_boot_ends_the_run_and_forgets_the_plan() {
        let mut s = with_plan(hilare(), 2);
        s.apply(sample(9_000, RunState::Running));
        s.apply(sample(10_000, RunState::Running));
        let fx = s.apply(Input::LinkUp(info(2, None)));
        let ended = runs_published(&fx);
        assert_eq!(ended[0].end_state, Some(RunEnd::RobotRestarted));
        assert!((ended[0].duration_s - 1.0).abs() < 1e-9);
        assert!(s.plan().is_none(), "the new boot holds no plan");
    }

    #[test]
    fn a_plan_the_robot_holds_is_shown_from_the_cache_or_said_unknown() {
        let held = PlanInfo {
            plan_id: 42,
            count: 3,
            crc32: 0,
        };
        let mut s = hilare();
        let fx = s.apply(Input::LinkUp(info(1, Some(held))));
        assert!(fx.contains(&Effect::LoadHeldPlan(held)));
        let fx = s.apply(Input::HeldPlanLoaded {
            held,
            waypoints: Some(waypoints(3).to_vec()),
        });
        let plan = s.plan().expect("shown");
        assert_eq!(
            (plan.plan_id, plan.state, plan.waypoints_total),
            (42, PlanStateView::Ready, 3)
        );
        assert!(fx
            .iter()
            .any(|e| matches!(e, Effect::LogPlan { plan_id: 42, .. })));
        // Shown already: nothing to load on the next hello.
        let fx = s.apply(Input::LinkUp(info(1, Some(held))));
        assert!(!fx.iter().any(|e| matches!(e, Effect::LoadHeldPlan(_))));

        let mut s = hilare();
        s.apply(Input::LinkUp(info(1, Some(held))));
        let fx = s.apply(Input::HeldPlanLoaded {
            held,
            waypoints: None,
        });
        assert!(s.plan().is_none());
        assert!(matches!(&fx[..], [Effect::Event(Level::Warning, m)] if m.contains("no copy")));
    }

    #[test]
    fn an_unanswered_hello_suggests_the_stock_protocol_until_the_robot_has_answered_once() {
        let mut s = hilare();
        s.apply(Input::HelloUnanswered(Duration::from_secs(5)));
        let error = s.view(None).link_error.expect("says why");
        assert!(error.contains("asercom"), "{error}");
        s.apply(Input::LinkUp(info(1, None)));
        s.apply(Input::LinkDown("silent".into()));
        s.apply(Input::HelloUnanswered(Duration::from_secs(5)));
        let error = s.view(None).link_error.expect("says why");
        assert!(error.contains("on and in range"), "{error}");
    }

    #[test]
    fn a_stock_robot_that_does_not_answer_says_what_its_device_gave() {
        use crate::driver::command::Heard;
        for (heard, want) in [
            (Heard::Nothing, "hilare's firmware is silent"),
            (Heard::HilareFrames, "runs hilare's firmware"),
            (Heard::Other { bytes: 40 }, "gave 40 bytes"),
        ] {
            let mut s = hilare();
            s.apply(Input::Unanswered {
                waited: Duration::from_secs(5),
                heard,
            });
            let error = s.view(None).link_error.expect("says why");
            assert!(error.contains(want), "{error}");
            s.apply(Input::LinkUp(info(1, None)));
            assert_eq!(s.view(None).link_error, None, "cleared once up");
        }
    }

    #[test]
    fn an_incompatible_robot_shows_its_version() {
        let mut s = hilare();
        s.apply(Input::Incompatible { robot_version: 99 });
        let v = s.view(None);
        assert_eq!(
            (v.link_state, v.protocol_version),
            (LinkStateView::Incompatible, 99)
        );
    }

    #[test]
    fn a_run_is_measured_against_the_true_poses_too_and_each_pose_is_logged() {
        let mut s = with_plan(hilare(), 3);
        const MS: u64 = 1_000_000;
        let at = |time_ms: u32, state: RunState| Input::Telemetry {
            telemetry: Telemetry {
                time_ms,
                pose: Pose::new(time_ms as f32 * 0.03, 3.0, 0.0),
                v_mm_s: 30.0,
                // On the segment from waypoint 0 to 1, along y = 0.
                waypoint_index: 1,
                state,
                ..Telemetry::default()
            },
            log_ns: time_ms as u64 * MS,
            log_file: "hilare-1.mcap".into(),
        };
        for k in 0..=50u32 {
            s.apply(at(k * 20, RunState::Running));
            // The tracker sees the robot 5 mm off the line where odometry says 3.
            let truth = crate::truth::TimedPose {
                t_ns: k as u64 * 20 * MS,
                pose: Pose::new(k as f32 * 0.6, 5.0, 0.0),
            };
            let fx = s.apply(Input::GroundTruth {
                pose: truth,
                now_ns: truth.t_ns + 30 * MS,
            });
            assert_eq!(
                fx,
                vec![Effect::LogGroundTruth {
                    pose: truth,
                    log_ns: truth.t_ns + 30 * MS
                }],
                "no correction configured"
            );
        }
        s.apply(at(1020, RunState::Completed));
        let runs = s.runs();
        assert_eq!(runs.len(), 1);
        assert!((runs[0].avg_cross_track_error_mm - 3.0).abs() < 1e-3);
        let g = runs[0].ground_truth.expect("measured against truth");
        assert!(
            (g.avg_cross_track_error_mm.expect("xte") - 5.0).abs() < 1e-3,
            "{g:?}"
        );
        assert_eq!(g.samples, 51);
        assert!(!runs[0].ground_truth_settled, "late poses may still come");
        // No sample nor pose comes again (the link lost, the tracker silent):
        // asked a second on, the record is final all the same.
        assert!(!s
            .runs_at(1900 * MS, None, usize::MAX)
            .runs
            .last()
            .is_some_and(|r| r.ground_truth_settled));
        let runs = s.runs_at(2100 * MS, None, usize::MAX).runs;
        assert_eq!(runs.len(), 1);
        assert!(runs[0].ground_truth_settled);
        assert_eq!(runs[0].ground_truth, Some(g));
        // And it stays so as samples come again.
        s.apply(at(2200, RunState::Completed));
        assert_eq!(s.runs(), runs);
    }

    #[test]
    fn a_correction_goes_as_an_offset_and_one_not_acknowledged_stops_correction() {
        let mut c = config(RobotProtocol::Hilare, LinkLossPolicy::Stop);
        c.ground_truth = Some(crate::truth::config::GroundTruthConfig {
            source: crate::truth::config::TruthSource::Websocket,
            latency_ms: 0,
            correct: Some(crate::truth::correct::CorrectorConfig {
                period_ns: 200_000_000,
                ..Default::default()
            }),
        });
        let mut s = with_plan(RobotState::new(c, LinkTimeline::REAL_TIME), 3);
        const MS: u64 = 1_000_000;
        // Odometry says y = 3 on the way to waypoint 1; the tracker sees y = 5.
        let mut fx = Vec::new();
        let feed = |s: &mut RobotState, k: u32| -> Vec<Effect> {
            s.apply(Input::Telemetry {
                telemetry: Telemetry {
                    time_ms: k * 20,
                    pose: Pose::new(k as f32 * 0.6, 3.0, 0.0),
                    v_mm_s: 30.0,
                    waypoint_index: 1,
                    state: RunState::Running,
                    ..Telemetry::default()
                },
                log_ns: k as u64 * 20 * MS,
                log_file: "hilare-1.mcap".into(),
            });
            let truth = crate::truth::TimedPose {
                t_ns: k as u64 * 20 * MS - 10 * MS,
                pose: Pose::new(k as f32 * 0.6 - 0.3, 5.0, 0.0),
            };
            s.apply(Input::GroundTruth {
                pose: truth,
                now_ns: k as u64 * 20 * MS,
            })
        };
        let mut k = 1;
        while k < 50 && !fx.iter().any(|e| matches!(e, Effect::CorrectPose(_))) {
            fx = feed(&mut s, k);
            k += 1;
        }
        let Some(Effect::CorrectPose(d)) = fx.iter().find(|e| matches!(e, Effect::CorrectPose(_)))
        else {
            panic!("no correction in a second: {fx:?}")
        };
        assert!(
            d.dx_mm.abs() < 0.01 && (d.dy_mm - 2.0).abs() < 0.01,
            "{d:?}"
        );
        // The robot never acknowledged it: it may land late, so no more are sent.
        let fx = s.apply(Input::CorrectionApplied {
            result: Err("no answer from the robot within 10 s".into()),
            now_ns: k as u64 * 20 * MS,
        });
        assert!(
            fx.iter().any(|e| matches!(e, Effect::Event(Level::Warning, m) if m.contains("correction stopped") && m.contains("no answer"))),
            "{fx:?}"
        );
        for k in k + 1..k + 50 {
            let fx = feed(&mut s, k);
            assert!(
                !fx.iter().any(|e| matches!(e, Effect::CorrectPose(_))),
                "{fx:?}"
            );
        }
    }
}
