//! One robot: its session task, its state, and what the API asks of it.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hilare_firmware_link::metrics::{cross_track_error_mm, RunMetrics};
use hilare_protocol::link::host::{LinkEvent, RobotInfo};
use hilare_protocol::{
    ControllerParams, Event, Fault, HostMsg, PlanInfo, RunState, Telemetry, Waypoint,
};
use tokio::sync::{broadcast, oneshot};

use super::history::{History, Published, REPLAY_EVENTS};
use super::runs::{end_active, ActiveRun};
use super::view::{
    LinkStateView, PlanStateView, PlanView, RobotView, RunView, StreamEvent, UploadView,
};
use crate::robot::emulate::{Emulator, EmulatorConfig, Pty};
use crate::robot::session::{
    CommandError, LinkLossPolicy, Session, SessionCommand, SessionConfig, SessionEvent,
    REQUEST_TIMEOUT,
};
use crate::serve::config::{RobotConfig, RobotKind};
use crate::serve::mcap_log::{now_ns, Level, LogItem, LogSender};
use crate::serve::plan_cache::PlanCache;

#[derive(Clone)]
pub(super) struct PlanState {
    pub(super) view: PlanView,
    pub(super) waypoints: Arc<Vec<Waypoint>>,
}

/// Mutable state of one robot.
pub struct RobotState {
    pub(super) link_state: LinkStateView,
    pub(super) link_error: Option<String>,
    pub(super) info: Option<RobotInfo>,
    pub(super) incompatible_version: Option<u8>,
    pub(super) telemetry: Option<Telemetry>,
    pub(super) plan: Option<PlanState>,
    pub(super) runs: Vec<RunView>,
    pub(super) active: Option<ActiveRun>,
    pub(super) next_run: u32,
    pub(super) params: ControllerParams,
    pub(super) pose_set: bool,
    /// The active run was ended by a link loss: the next running sample starts a new one.
    pub(super) run_ended_by_link_loss: bool,
    /// Telemetry samples received so far, to tell whether the link came back.
    pub(super) telemetry_seen: u64,
    /// Link losses so far, so that only the latest one's timer decides.
    pub(super) link_losses: u64,
    /// The link was lost during the active run (a hilare robot then faults
    /// the run itself, which is recorded as `link_lost`).
    pub(super) link_lost_in_run: bool,
    /// Boot id of the robot's last hello: a new one means it restarted.
    pub(super) boot_id: Option<u32>,
    /// The last upload.
    pub(super) last_upload: Option<UploadView>,
    /// The plan shown before the upload under way, shown again if it fails.
    pub(super) held_before_upload: Option<PlanState>,
}

/// One robot: its configuration, session, state and stream.
pub struct Robot {
    /// Configuration.
    pub config: RobotConfig,
    pub(super) commands: tokio::sync::mpsc::Sender<SessionCommand>,
    pub(super) state: Mutex<RobotState>,
    pub(super) stream: broadcast::Sender<Published>,
    pub(super) history: Mutex<History>,
    pub(super) log: LogSender,
    pub(super) log_file: Arc<Mutex<String>>,
    pub(super) plans: PlanCache,
    pub(super) _emulator: Option<Emulator>,
}

/// Why a request to a robot failed, for the API to map to a status.
#[derive(Debug)]
pub enum RobotError {
    /// The robot is not connected.
    NotConnected(String),
    /// A conflicting operation is in progress.
    Conflict(String),
    /// The robot refused.
    Refused(String),
    /// Bad input.
    Invalid(String),
}

impl std::fmt::Display for RobotError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NotConnected(m) | Self::Conflict(m) | Self::Refused(m) | Self::Invalid(m) => {
                f.write_str(m)
            }
        }
    }
}

impl From<CommandError> for RobotError {
    fn from(e: CommandError) -> Self {
        match e {
            CommandError::NotConnected(m) => Self::NotConnected(m),
            CommandError::Refused(m) => Self::Refused(m),
        }
    }
}

impl Robot {
    /// Starts the robot's session (and its emulator, if emulated).
    pub fn spawn(
        config: RobotConfig,
        runtime_dir: &Path,
        log: LogSender,
        log_file: Arc<Mutex<String>>,
        plans: PlanCache,
    ) -> anyhow::Result<Arc<Self>> {
        let (device, baud, emulator) = match &config.kind {
            RobotKind::Serial { device, baud } => (device.clone(), *baud, None),
            RobotKind::Emulated => {
                let link = runtime_dir.join(&config.id);
                let pty = Pty::open(Some(&link))
                    .map_err(|e| anyhow::anyhow!("cannot create the pty for {}: {e}", config.id))?;
                let emu = Emulator::spawn(
                    EmulatorConfig {
                        start: config.start.unwrap_or_default(),
                        protocol: config.protocol,
                        seed: config.id.bytes().map(u64::from).sum(),
                        ..EmulatorConfig::default()
                    },
                    pty,
                );
                (link.to_string_lossy().into_owned(), 115_200, Some(emu))
            }
        };
        let mut scfg = SessionConfig::new(device);
        scfg.link.baud = baud;
        scfg.on_link_loss = config.on_link_loss;
        // hilare's firmware enforces this itself, told in the hello.
        scfg.link.stop_on_link_loss = config.on_link_loss == LinkLossPolicy::Stop;
        scfg.on_shutdown = config.on_shutdown;
        let session = match config.protocol {
            crate::robot::emulate::RobotProtocol::Hilare => Session::spawn(scfg),
            crate::robot::emulate::RobotProtocol::Asercom => crate::robot::stock::spawn(
                scfg,
                config
                    .geometry
                    .unwrap_or(hilare_firmware_link::Geometry::EPUCK_AS_BUILT),
            ),
        };
        let (stream, _) = broadcast::channel(1024);
        let robot = Arc::new(Self {
            commands: session.commands.clone(),
            state: Mutex::new(RobotState {
                link_state: LinkStateView::Connecting,
                link_error: None,
                info: None,
                incompatible_version: None,
                telemetry: None,
                plan: None,
                runs: Vec::new(),
                active: None,
                next_run: 1,
                params: config.params,
                pose_set: false,
                run_ended_by_link_loss: false,
                telemetry_seen: 0,
                link_losses: 0,
                link_lost_in_run: false,
                boot_id: None,
                last_upload: None,
                held_before_upload: None,
            }),
            config,
            stream,
            history: Mutex::new(History {
                next_id: 1,
                recent: std::collections::VecDeque::with_capacity(REPLAY_EVENTS),
            }),
            log,
            log_file,
            plans,
            _emulator: emulator,
        });
        let r = robot.clone();
        tokio::spawn(async move { r.consume(session).await });
        if robot.config.protocol == crate::robot::emulate::RobotProtocol::Hilare {
            tokio::spawn(watch_hello(Arc::downgrade(&robot)));
        }
        Ok(robot)
    }

    /// The link has stayed `connecting` (device open, hello unanswered) for `waited`: say why it may be.
    pub(super) fn hello_unanswered(&self, waited: Duration) {
        let device = match &self.config.kind {
            RobotKind::Serial { device, .. } => device.as_str(),
            RobotKind::Emulated => "the emulated robot",
        };
        let message = {
            let mut s = self.lock();
            let m = if s.info.is_none() {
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
            s.link_error = Some(m.clone());
            m
        };
        tracing::warn!(robot = %self.config.id, "{message}");
        self.event_line(Level::Warning, message);
    }

    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, RobotState> {
        // A panic while holding the lock would poison it; the state is still
        // consistent field by field, so carry on with it.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Subscribes to the robot's live stream. With `after`, the SSE id a
    /// reconnecting client saw last, also returns the events other than
    /// telemetry it missed since (as many as [`REPLAY_EVENTS`] keeps).
    pub fn subscribe(
        &self,
        after: Option<u64>,
    ) -> (Vec<Published>, broadcast::Receiver<Published>) {
        // Under the history lock, no event can fall between the replay and the live stream.
        let h = self.history.lock().unwrap_or_else(|e| e.into_inner());
        let rx = self.stream.subscribe();
        let missed = match after {
            Some(last) => h.recent.iter().filter(|p| p.id > last).cloned().collect(),
            None => Vec::new(),
        };
        (missed, rx)
    }

    pub(super) fn publish(&self, mut event: StreamEvent) {
        if let StreamEvent::Plan(v) = &mut event {
            v.last_upload = self.lock().last_upload.clone();
        }
        let mut h = self.history.lock().unwrap_or_else(|e| e.into_inner());
        let p = Published {
            id: h.next_id,
            event,
        };
        h.next_id += 1;
        if !matches!(p.event, StreamEvent::Telemetry(_)) {
            if h.recent.len() == REPLAY_EVENTS {
                h.recent.pop_front();
            }
            h.recent.push_back(p.clone());
        }
        // No subscriber is not an error: the events are kept for later.
        let _ = self.stream.send(p);
    }

    pub(super) fn event_line(&self, level: Level, message: String) {
        self.log.log(LogItem::Event {
            robot: self.config.id.clone(),
            log_ns: now_ns(),
            level,
            message: message.clone(),
        });
        self.publish(StreamEvent::Event { message });
    }

    pub(super) async fn consume(self: Arc<Self>, mut session: Session) {
        while let Some(ev) = session.events.recv().await {
            match ev {
                SessionEvent::DeviceUnavailable { error, retry_in }
                | SessionEvent::DeviceLost { error, retry_in } => {
                    let changed = {
                        let mut s = self.lock();
                        let changed = s.link_state != LinkStateView::Down
                            || s.link_error.as_deref() != Some(&error);
                        s.link_state = LinkStateView::Down;
                        s.link_error = Some(format!("{error}; retrying in {retry_in:?}"));
                        changed
                    };
                    self.on_link_loss();
                    if changed {
                        tracing::warn!(robot = %self.config.id, "{error}");
                        self.event_line(Level::Warning, format!("link down: {error}"));
                        self.publish(StreamEvent::Link {
                            state: LinkStateView::Down,
                            error: Some(error),
                        });
                    }
                }
                SessionEvent::Link(LinkEvent::Up(info)) => self.on_up(info),
                SessionEvent::Link(LinkEvent::Down(reason)) => {
                    {
                        let mut s = self.lock();
                        s.link_state = LinkStateView::Connecting;
                        s.link_error = Some(reason.to_string());
                    }
                    tracing::warn!(robot = %self.config.id, "link down: {reason}");
                    self.event_line(Level::Warning, format!("link down: {reason}"));
                    self.on_link_loss();
                    self.publish(StreamEvent::Link {
                        state: LinkStateView::Connecting,
                        error: Some(reason.to_string()),
                    });
                }
                SessionEvent::Link(LinkEvent::Incompatible { robot_version }) => {
                    let msg = format!(
                        "the robot speaks protocol version {robot_version}, this daemon speaks {}",
                        hilare_protocol::PROTOCOL_VERSION
                    );
                    {
                        let mut s = self.lock();
                        s.link_state = LinkStateView::Incompatible;
                        s.incompatible_version = Some(robot_version);
                        s.link_error = Some(msg.clone());
                    }
                    self.event_line(Level::Error, msg);
                }
                SessionEvent::Link(LinkEvent::Telemetry(t)) => self.on_telemetry(t),
                SessionEvent::Link(LinkEvent::Event(e)) => {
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
                    self.event_line(level, msg);
                }
                SessionEvent::Notice(message) => {
                    tracing::warn!(robot = %self.config.id, "{message}");
                    self.event_line(Level::Warning, message);
                }
                SessionEvent::Link(_) => {}
            }
        }
    }

    pub(super) fn on_up(self: &Arc<Self>, info: RobotInfo) {
        // Stock robots have no boot id (0): a restart shows as a clock gone back instead.
        let restarted = {
            let mut s = self.lock();
            let before = s.boot_id.replace(info.boot_id);
            info.boot_id != 0 && before.is_some_and(|b| b != info.boot_id)
        };
        if restarted {
            self.on_restart();
        }
        let first = {
            let mut s = self.lock();
            s.link_state = LinkStateView::Up;
            s.link_error = None;
            s.incompatible_version = None;
            s.info = Some(info.clone());
            !std::mem::replace(&mut s.pose_set, true)
        };
        self.reconcile_plan(info.plan);
        tracing::info!(robot = %self.config.id, firmware = %info.firmware_id, "link up");
        self.event_line(
            Level::Info,
            format!(
                "link up: {} (plan capacity {}, boot {:#x})",
                info.firmware_id, info.plan_capacity, info.boot_id
            ),
        );
        self.publish(StreamEvent::Link {
            state: LinkStateView::Up,
            error: None,
        });
        // Parameters go to every boot; the start pose only on the first contact,
        // so a reconnect mid-run does not reset the robot's odometry.
        let params = self.lock().params;
        let geometry = self.config.geometry;
        let start = if first { self.config.start } else { None };
        let me = self.clone();
        tokio::spawn(async move {
            if let Err(e) = me.request(HostMsg::SetParams(params)).await {
                tracing::warn!(robot = %me.config.id, "setting parameters failed: {e:?}");
            }
            if let (Some(g), crate::robot::emulate::RobotProtocol::Hilare) =
                (geometry, me.config.protocol)
            {
                let msg = HostMsg::SetGeometry {
                    wheel_diameter_mm: g.wheel_diameter_mm,
                    axle_mm: g.axle_mm,
                };
                if let Err(e) = me.request(msg).await {
                    me.event_line(
                        Level::Warning,
                        format!("setting the measured geometry failed: {e}"),
                    );
                }
            }
            if let Some(p) = start {
                if let Err(e) = me.request(HostMsg::SetPose(p)).await {
                    tracing::warn!(robot = %me.config.id, "setting the start pose failed: {e:?}");
                }
            }
        });
    }

    /// Makes the plan shown agree with the plan the robot says it holds.
    pub(super) fn reconcile_plan(&self, held: Option<PlanInfo>) {
        let shown = {
            let s = self.lock();
            match &s.plan {
                // An upload under way settles this itself.
                Some(p) if p.view.state == PlanStateView::Uploading => return,
                Some(p) if p.view.state != PlanStateView::Failed => Some(p.view.plan_id),
                _ => None,
            }
        };
        match held {
            Some(h) if shown == Some(h.plan_id) => {}
            Some(h) => match self.plans.load(&h) {
                Some(waypoints) => {
                    let view = PlanView {
                        plan_id: h.plan_id,
                        state: PlanStateView::Ready,
                        waypoints_acked: waypoints.len(),
                        waypoints_total: waypoints.len(),
                        current_waypoint: None,
                        error: None,
                        last_upload: None,
                    };
                    let waypoints = Arc::new(waypoints);
                    self.lock().plan = Some(PlanState {
                        view: view.clone(),
                        waypoints: waypoints.clone(),
                    });
                    self.log.log(LogItem::Plan {
                        robot: self.config.id.clone(),
                        log_ns: now_ns(),
                        plan_id: h.plan_id,
                        waypoints,
                    });
                    self.event_line(
                        Level::Info,
                        format!(
                            "the robot holds plan {} ({} waypoints), uploaded earlier by this daemon",
                            h.plan_id, h.count
                        ),
                    );
                    self.publish(StreamEvent::Plan(view));
                }
                None => self.event_line(
                    Level::Warning,
                    format!(
                        "the robot holds plan {} ({} waypoints) that this daemon has no copy of; upload it again to follow its runs",
                        h.plan_id, h.count
                    ),
                ),
            },
            None if shown.is_some() => {
                self.lock().plan = None;
                self.event_line(
                    Level::Warning,
                    "the robot no longer holds the plan (it restarted); upload it again".into(),
                );
            }
            None => {}
        }
    }

    pub(super) fn on_telemetry(&self, t: Telemetry) {
        let log_ns = now_ns();
        let mut finished = None;
        let mut plan_changed = None;
        {
            let mut s = self.lock();
            s.telemetry_seen += 1;
            if matches!(t.state, RunState::Running | RunState::Paused) {
                // The run goes on: whatever link loss there was did not end it.
                s.link_lost_in_run = false;
            }
            let plan_id = match &s.active {
                Some(run) => Some(run.view.plan_id),
                None => s.plan.as_ref().map(|p| p.view.plan_id),
            };
            self.log.log(LogItem::Telemetry {
                robot: self.config.id.clone(),
                log_ns,
                telemetry: t,
                v_r_mm_s: s.params.v_r_mm_s,
                plan_id,
            });
            let prev = s.telemetry.map(|p| p.state);
            s.telemetry = Some(t);
            // Plan state follows the robot, except while uploading or after a failure.
            if let Some(p) = s.plan.as_mut() {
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
                        if new != p.view.state || current != p.view.current_waypoint {
                            let state_changed = new != p.view.state;
                            p.view.state = new;
                            p.view.current_waypoint = current;
                            if state_changed {
                                plan_changed = Some(p.view.clone());
                            }
                        }
                    }
                }
            }
            let running = t.state == RunState::Running;
            let was_active = matches!(prev, Some(RunState::Running) | Some(RunState::Paused))
                && !std::mem::take(&mut s.run_ended_by_link_loss);
            if running && !was_active && s.active.is_none() {
                if let Some((plan_id, plan_waypoints)) = s
                    .plan
                    .as_ref()
                    .map(|p| (p.view.plan_id, p.waypoints.clone()))
                {
                    let run_id = s.next_run;
                    s.next_run += 1;
                    let log_file = self.log_file.lock().map(|f| f.clone()).unwrap_or_default();
                    s.active = Some(ActiveRun {
                        view: RunView {
                            run_id,
                            plan_id,
                            active: true,
                            avg_cross_track_error_mm: 0.0,
                            avg_linear_velocity_error_mm_s: 0.0,
                            max_cross_track_error_mm: 0.0,
                            duration_s: 0.0,
                            reached_final_waypoint: false,
                            end_state: None,
                            log_file,
                            samples: 0,
                            start_log_ns: log_ns,
                        },
                        waypoints: plan_waypoints,
                        start: Waypoint::new(t.pose.x_mm, t.pose.y_mm),
                        start_time_ms: t.time_ms,
                        last_time_ms: t.time_ms,
                        metrics: RunMetrics::new(),
                        v_r: s.params.v_r_mm_s,
                    });
                }
            }
            // Within one boot the robot's clock only moves on (wrapping after
            // 49 days); one that went back belongs to a new boot.
            let clock_went_back = s
                .active
                .as_ref()
                .is_some_and(|run| t.time_ms.wrapping_sub(run.last_time_ms) > u32::MAX / 2);
            if clock_went_back {
                finished = end_active(&mut s, "robot_restarted");
            }
            let link_lost = s.link_lost_in_run;
            if let Some(run) = s.active.as_mut() {
                run.last_time_ms = t.time_ms;
                if running {
                    let i = (t.waypoint_index as usize).min(run.waypoints.len().saturating_sub(1));
                    let target = run.waypoints.get(i).copied().unwrap_or(run.start);
                    let prev_wp = if i == 0 {
                        run.start
                    } else {
                        run.waypoints[i - 1]
                    };
                    let xte = cross_track_error_mm(&t.pose, &prev_wp, &target);
                    run.metrics.record(xte, t.v_mm_s, run.v_r);
                }
                run.view.samples = run.metrics.iterations();
                run.view.avg_cross_track_error_mm = run.metrics.avg_cross_track_error_mm();
                run.view.avg_linear_velocity_error_mm_s =
                    run.metrics.avg_linear_velocity_error_mm_s();
                run.view.max_cross_track_error_mm = run.metrics.max_cross_track_error_mm() as f64;
                run.view.duration_s = t.time_ms.wrapping_sub(run.start_time_ms) as f64 / 1000.0;
                let end = match t.state {
                    RunState::Running | RunState::Paused => None,
                    RunState::Completed => Some("completed"),
                    RunState::Stopped | RunState::Ready => Some("stopped"),
                    // The robot faulted its run because the link was lost.
                    RunState::Faulted if link_lost => Some("link_lost"),
                    RunState::Faulted => Some("faulted"),
                    // Only a restarted robot has no plan mid-run.
                    RunState::NoPlan => Some("robot_restarted"),
                };
                if let Some(end) = end {
                    run.view.reached_final_waypoint = t.state == RunState::Completed;
                    finished = end_active(&mut s, end);
                }
            }
        }
        self.publish(StreamEvent::Telemetry((&t).into()));
        if let Some(p) = plan_changed {
            self.publish(StreamEvent::Plan(p));
        }
        if let Some(run) = finished {
            self.event_line(
                Level::Info,
                format!(
                    "run {} ended ({}): average cross-track error {:.2} mm, average velocity error {:.2} mm/s",
                    run.run_id,
                    run.end_state.as_deref().unwrap_or("?"),
                    run.avg_cross_track_error_mm,
                    run.avg_linear_velocity_error_mm_s
                ),
            );
            self.publish(StreamEvent::Run(run));
        }
    }

    /// What the API shows.
    pub fn view(&self) -> RobotView {
        let s = self.lock();
        RobotView {
            id: self.config.id.clone(),
            device: match &self.config.kind {
                RobotKind::Serial { device, .. } => device.clone(),
                RobotKind::Emulated => "emulated".into(),
            },
            link_state: s.link_state,
            link_error: s.link_error.clone(),
            firmware: s.info.as_ref().map(|i| i.firmware_id.to_string()),
            protocol_version: s
                .incompatible_version
                .unwrap_or(hilare_protocol::PROTOCOL_VERSION),
            plan_capacity: s.info.as_ref().map(|i| i.plan_capacity),
            v_r_mm_s: s.params.v_r_mm_s,
            pose: s.telemetry.map(|t| t.pose.into()),
            telemetry: s.telemetry.as_ref().map(Into::into),
            plan: plan_view(&s),
            log_error: self.log.error(),
        }
    }

    /// Puts a daemon event (not the robot's) on this robot's event stream and log.
    pub fn daemon_event(&self, level: Level, message: String) {
        self.event_line(level, message);
    }

    /// The controller parameters in force: configured, or as the last upload set them.
    pub fn params(&self) -> ControllerParams {
        self.lock().params
    }

    /// The plan, if any.
    pub fn plan(&self) -> Option<PlanView> {
        plan_view(&self.lock())
    }

    /// Runs, oldest first, the active one last.
    pub fn runs(&self) -> Vec<RunView> {
        let s = self.lock();
        let mut v = s.runs.clone();
        if let Some(a) = &s.active {
            v.push(a.view.clone());
        }
        v
    }

    /// Sends one request to the robot and waits for its result.
    pub async fn request(&self, msg: HostMsg) -> Result<(), RobotError> {
        let (tx, rx) = oneshot::channel();
        let ask = async {
            self.commands
                .send(SessionCommand::Request { msg, reply: tx })
                .await
                .map_err(|_| CommandError::session_ended())?;
            rx.await
                .unwrap_or_else(|_| Err(CommandError::session_ended()))
        };
        // The session answers within its own request timeout; this bounds a
        // session that is itself stuck, so no API call hangs for ever.
        match tokio::time::timeout(REQUEST_TIMEOUT + Duration::from_secs(5), ask).await {
            Ok(r) => Ok(r?),
            Err(_) => Err(RobotError::NotConnected(format!(
                "robot {} did not answer in time; its link may be stuck",
                self.config.id
            ))),
        }
    }
}

/// How long a hello may go unanswered before the daemon says so.
pub const HELLO_PATIENCE: Duration = Duration::from_secs(5);

/// Says once per spell when a robot's link stays `connecting` for [`HELLO_PATIENCE`].
async fn watch_hello(robot: std::sync::Weak<Robot>) {
    let mut since: Option<tokio::time::Instant> = None;
    let mut told = false;
    loop {
        tokio::time::sleep(Duration::from_secs(1)).await;
        let Some(r) = robot.upgrade() else { return };
        let connecting = r.lock().link_state == LinkStateView::Connecting;
        if !connecting {
            (since, told) = (None, false);
            continue;
        }
        let waited = since
            .get_or_insert_with(tokio::time::Instant::now)
            .elapsed();
        if !told && waited >= HELLO_PATIENCE {
            told = true;
            r.hello_unanswered(waited);
        }
    }
}

/// The plan as the API shows it, with the last upload beside it.
pub(super) fn plan_view(s: &RobotState) -> Option<PlanView> {
    s.plan.as_ref().map(|p| PlanView {
        last_upload: s.last_upload.clone(),
        ..p.view.clone()
    })
}
