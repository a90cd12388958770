//! The robots the daemon serves: one session task and one event task each,
//! so one robot's dead link never stalls another, nor the HTTP server.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hilare_firmware_link::metrics::{cross_track_error_mm, RunMetrics};
use hilare_protocol::link::host::{LinkEvent, RobotInfo};
use hilare_protocol::{
    ControllerParams, Event, Fault, HostMsg, PlanInfo, Pose, RunState, Telemetry, Waypoint,
};
use serde::Serialize;
use tokio::sync::{broadcast, oneshot, watch};
use utoipa::ToSchema;

use super::config::{RobotConfig, RobotKind};
use super::mcap_log::{now_ns, Level, LogItem, LogSender};
use super::plan_cache::PlanCache;
use crate::robot::emulate::{Emulator, EmulatorConfig, Pty};
use crate::robot::session::{
    CommandError, LinkLossPolicy, Session, SessionCommand, SessionConfig, SessionEvent,
};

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

/// A pose in the API.
#[derive(Clone, Copy, Debug, Serialize, serde::Deserialize, ToSchema, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PoseView {
    /// X, millimetres.
    pub x_mm: f64,
    /// Y, millimetres.
    pub y_mm: f64,
    /// Heading, radians.
    pub theta_rad: f64,
}

impl From<Pose> for PoseView {
    fn from(p: Pose) -> Self {
        Self {
            x_mm: p.x_mm as f64,
            y_mm: p.y_mm as f64,
            theta_rad: p.theta_rad as f64,
        }
    }
}

/// Live figures from the last telemetry sample.
#[derive(Clone, Debug, Serialize, ToSchema, PartialEq)]
pub struct TelemetryView {
    /// Robot clock, ms since boot.
    pub time_ms: u32,
    /// Odometry pose.
    pub pose: PoseView,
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
    pub state: String,
}

impl From<&Telemetry> for TelemetryView {
    fn from(t: &Telemetry) -> Self {
        Self {
            time_ms: t.time_ms,
            pose: t.pose.into(),
            steps_left: t.steps_left,
            steps_right: t.steps_right,
            v_mm_s: t.v_mm_s as f64,
            omega_rad_s: t.omega_rad_s as f64,
            waypoint_index: t.waypoint_index,
            state: run_state_name(t.state).to_string(),
        }
    }
}

fn run_state_name(s: RunState) -> &'static str {
    match s {
        RunState::NoPlan => "no_plan",
        RunState::Ready => "ready",
        RunState::Running => "running",
        RunState::Paused => "paused",
        RunState::Completed => "completed",
        RunState::Stopped => "stopped",
        RunState::Faulted => "faulted",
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
#[derive(Clone, Debug, Serialize, ToSchema, PartialEq)]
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
    pub end_state: Option<String>,
    /// MCAP file its telemetry is in.
    pub log_file: String,
    /// Telemetry samples averaged over.
    pub samples: u32,
    /// Daemon receive time of the run's first sample, ns since the Unix epoch (its log time in the MCAP file).
    pub start_log_ns: u64,
    /// The same run measured against the robot's ground truth (`null` when no true pose covered it).
    pub ground_truth: Option<crate::truth::GroundTruthMetrics>,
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
    pub pose: Option<PoseView>,
    /// Last telemetry sample.
    pub telemetry: Option<TelemetryView>,
    /// The plan.
    pub plan: Option<PlanView>,
    /// Why the daemon's MCAP log is not being written, while it is not (this robot's telemetry is then lost).
    pub log_error: Option<String>,
}

/// Something sent on a robot's SSE stream.
#[derive(Clone, Debug, Serialize)]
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

struct ActiveRun {
    view: RunView,
    waypoints: Arc<Vec<Waypoint>>,
    start: Waypoint,
    start_time_ms: u32,
    /// Robot clock of the run's last sample.
    last_time_ms: u32,
    metrics: RunMetrics,
    v_r: f32,
}

#[derive(Clone)]
struct PlanState {
    view: PlanView,
    waypoints: Arc<Vec<Waypoint>>,
}

/// Mutable state of one robot.
pub struct RobotState {
    link_state: LinkStateView,
    link_error: Option<String>,
    info: Option<RobotInfo>,
    incompatible_version: Option<u8>,
    telemetry: Option<Telemetry>,
    plan: Option<PlanState>,
    runs: Vec<RunView>,
    active: Option<ActiveRun>,
    next_run: u32,
    params: ControllerParams,
    pose_set: bool,
    /// The active run was ended by a link loss: the next running sample starts a new one.
    run_ended_by_link_loss: bool,
    /// Telemetry samples received so far, to tell whether the link came back.
    telemetry_seen: u64,
    /// Link losses so far, so that only the latest one's timer decides.
    link_losses: u64,
    /// The link was lost during the active run (a hilare robot then faults
    /// the run itself, which is recorded as `link_lost`).
    link_lost_in_run: bool,
    /// Boot id of the robot's last hello: a new one means it restarted.
    boot_id: Option<u32>,
    /// The last upload.
    last_upload: Option<UploadView>,
    /// The plan shown before the upload under way, shown again if it fails.
    held_before_upload: Option<PlanState>,
}

/// A stream event with its place in the robot's stream, the SSE `id`.
#[derive(Clone, Debug)]
pub struct Published {
    /// Counts from 1 per robot, one per event.
    pub id: u64,
    /// The event.
    pub event: StreamEvent,
}

/// Events other than telemetry kept for clients that reconnect.
pub const REPLAY_EVENTS: usize = 256;

/// The stream's recent history, and the next id.
struct History {
    next_id: u64,
    recent: std::collections::VecDeque<Published>,
}

/// One robot: its configuration, session, state and stream.
pub struct Robot {
    /// Configuration.
    pub config: RobotConfig,
    commands: tokio::sync::mpsc::Sender<SessionCommand>,
    state: Mutex<RobotState>,
    stream: broadcast::Sender<Published>,
    history: Mutex<History>,
    pub(crate) log: LogSender,
    log_file: Arc<Mutex<String>>,
    plans: PlanCache,
    _emulator: Option<Emulator>,
    /// True poses and the runs measured against them.
    pub(crate) truth: Mutex<crate::truth::TruthRecorder>,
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
        let mut truth_feed = None;
        let (device, baud, emulator) = match &config.kind {
            RobotKind::Serial { device, baud } => (device.clone(), *baud, None),
            RobotKind::Emulated => {
                let link = runtime_dir.join(&config.id);
                let pty = Pty::open(Some(&link))
                    .map_err(|e| anyhow::anyhow!("cannot create the pty for {}: {e}", config.id))?;
                let seed = config.id.bytes().map(u64::from).sum();
                let emu = Emulator::spawn_tracked(
                    EmulatorConfig {
                        start: config.start.unwrap_or_default(),
                        protocol: config.protocol,
                        seed,
                        slip: config.emulation.slip,
                        noise: config.emulation.noise,
                        world_seed: config.emulation.seed.unwrap_or(seed),
                        ..EmulatorConfig::default()
                    },
                    pty,
                    super::truth_input::emulated_feed(&config, &mut truth_feed),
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
        let truth = match config.ground_truth.and_then(|g| g.correct_period_ms) {
            Some(ms) => crate::truth::TruthRecorder::with_correction(ms as u64 * 1_000_000),
            None => crate::truth::TruthRecorder::new(),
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
            truth: Mutex::new(truth),
        });
        super::truth_input::spawn(&robot, truth_feed)?;
        let r = robot.clone();
        tokio::spawn(async move { r.consume(session).await });
        if robot.config.protocol == crate::robot::emulate::RobotProtocol::Hilare {
            tokio::spawn(watch_hello(Arc::downgrade(&robot)));
        }
        Ok(robot)
    }

    /// The link has stayed `connecting` (device open, hello unanswered) for `waited`: say why it may be.
    fn hello_unanswered(&self, waited: Duration) {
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

    fn lock(&self) -> std::sync::MutexGuard<'_, RobotState> {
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

    fn publish(&self, mut event: StreamEvent) {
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

    fn event_line(&self, level: Level, message: String) {
        self.log.log(LogItem::Event {
            robot: self.config.id.clone(),
            log_ns: now_ns(),
            level,
            message: message.clone(),
        });
        self.publish(StreamEvent::Event { message });
    }

    async fn consume(self: Arc<Self>, mut session: Session) {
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

    /// With `on_link_loss = "stop"` the robot ends its run when the link
    /// goes. A stock robot's driver ends it at once, so the run is recorded
    /// as ended by the link loss now. hilare's firmware ends it itself after
    /// its link-loss timeout: the run is recorded so once that time has
    /// passed without the link coming back, or when the robot reports the
    /// fault; a link back sooner (a device that blinked) continues the run.
    fn on_link_loss(self: &Arc<Self>) {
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

    fn end_run_by_link_loss(&self) {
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
    fn on_restart(&self) {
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

    fn on_up(self: &Arc<Self>, info: RobotInfo) {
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
    fn reconcile_plan(&self, held: Option<PlanInfo>) {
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

    fn on_telemetry(&self, t: Telemetry) {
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
                            ground_truth: None,
                        },
                        waypoints: plan_waypoints,
                        start: Waypoint::new(t.pose.x_mm, t.pose.y_mm),
                        start_time_ms: t.time_ms,
                        last_time_ms: t.time_ms,
                        metrics: RunMetrics::new(),
                        v_r: s.params.v_r_mm_s,
                    });
                    if let Some(run) = &s.active {
                        let last = run.waypoints.last().copied().unwrap_or(run.start);
                        self.truth_lock().start_run(run_id, last, run.v_r);
                    }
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
            let mut segment = None;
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
                    segment = Some((prev_wp, target));
                }
                self.truth_lock().odometry(
                    run.view.run_id,
                    crate::truth::OdomSample {
                        t_ns: log_ns,
                        pose: t.pose,
                        segment,
                    },
                );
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
        let finished = finished.map(|run| self.with_ground_truth(run));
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

    fn truth_lock(&self) -> std::sync::MutexGuard<'_, crate::truth::TruthRecorder> {
        // The recorder holds no invariant a panic elsewhere could break.
        self.truth.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// `run`, just ended, with its metrics against truth as far as they go.
    fn with_ground_truth(&self, mut run: RunView) -> RunView {
        let mut truth = self.truth_lock();
        truth.end_run(run.run_id, now_ns());
        run.ground_truth = truth.metrics(run.run_id);
        run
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
        let mut v = {
            let s = self.lock();
            let mut v = s.runs.clone();
            if let Some(a) = &s.active {
                v.push(a.view.clone());
            }
            v
        };
        let truth = self.truth_lock();
        for run in &mut v {
            run.ground_truth = truth.metrics(run.run_id);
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
    async fn follow_upload(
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
fn plan_view(s: &RobotState) -> Option<PlanView> {
    s.plan.as_ref().map(|p| PlanView {
        last_upload: s.last_upload.clone(),
        ..p.view.clone()
    })
}

/// Ends the active run, if any, as `end`, and keeps its record: the one place a run ends.
fn end_active(s: &mut RobotState, end: &str) -> Option<RunView> {
    s.link_lost_in_run = false;
    let mut run = s.active.take()?;
    run.view.active = false;
    run.view.end_state = Some(end.to_string());
    s.runs.push(run.view.clone());
    Some(run.view)
}

/// How long after a link loss a run on hilare's firmware counts as ended by
/// it: the robot's own link-loss timeout (1.5 s), and a second to spare.
const LINK_LOSS_GRACE: Duration = Duration::from_millis(2_500);

/// All robots, by id.
pub struct Fleet {
    /// The robots.
    pub robots: BTreeMap<String, Arc<Robot>>,
}

impl Fleet {
    /// Starts every configured robot.
    pub fn start(
        configs: &[RobotConfig],
        runtime_dir: &Path,
        log: LogSender,
        log_file: Arc<Mutex<String>>,
        plans: PlanCache,
    ) -> anyhow::Result<Self> {
        let mut robots = BTreeMap::new();
        for c in configs {
            let r = Robot::spawn(
                c.clone(),
                runtime_dir,
                log.clone(),
                log_file.clone(),
                plans.clone(),
            )?;
            robots.insert(c.id.clone(), r);
        }
        Ok(Self { robots })
    }

    /// A robot by id.
    pub fn get(&self, id: &str) -> Option<&Arc<Robot>> {
        self.robots.get(id)
    }

    /// Ends every robot's session, each stopping its robot first unless its
    /// `on_shutdown` says `continue`; waits at most `timeout` for them all.
    pub async fn shutdown(&self, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        // All at once: one robot that does not answer must not hold up the others' stop.
        let mut all = tokio::task::JoinSet::new();
        for r in self.robots.values() {
            let r = r.clone();
            all.spawn(async move {
                let (done, wait) = oneshot::channel();
                let sent = tokio::time::timeout_at(
                    deadline,
                    r.commands.send(SessionCommand::Shutdown { done }),
                )
                .await;
                let ended = match sent {
                    // A session that already ended has nothing left to stop.
                    Ok(Err(_)) => true,
                    Ok(Ok(())) => tokio::time::timeout_at(deadline, wait).await.is_ok(),
                    Err(_) => false,
                };
                if !ended {
                    tracing::warn!(robot = %r.config.id, "the robot's session did not end in time; it may still be moving");
                }
            });
        }
        while all.join_next().await.is_some() {}
    }
}

/// How long the daemon waits for a robot to answer a request.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);
