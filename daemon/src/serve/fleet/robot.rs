//! One robot: its session task, and the shell around its state machine
//! ([`super::state`]): session events go in, the effects come out here as
//! stream events, log records, timers and requests to the robot.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hilare_protocol::link::host::LinkEvent;
use hilare_protocol::{ControllerParams, HostMsg};
use tokio::sync::{broadcast, oneshot};

use super::history::{History, Published};
use super::run_store::RunStore;
use super::runs::{Missing, RunsPage, ToStore};
use super::state::{Effect, Input, RobotState, LINK_LOSS_GRACE};
use super::view::{LinkStateView, PlanView, RobotView, RunView, StreamEvent};
use crate::driver::clock::LinkClock;
use crate::driver::emulate::{Emulator, EmulatorConfig, Pty, RobotProtocol};
use crate::driver::session::{
    CommandError, LinkLossPolicy, Session, SessionCommand, SessionConfig, SessionEvent,
    REQUEST_TIMEOUT,
};
use crate::serve::config::{RobotConfig, RobotKind};
use crate::serve::log::item::{now_ns, Level, LogItem};
use crate::serve::log::writer::LogSender;
use crate::serve::plan_cache::PlanCache;

/// One robot: its configuration, session, state and stream.
pub struct FleetRobot {
    /// Configuration.
    pub config: RobotConfig,
    pub(super) commands: tokio::sync::mpsc::Sender<SessionCommand>,
    state: Mutex<RobotState>,
    history: Mutex<History>,
    log: LogSender,
    log_file: Arc<Mutex<String>>,
    pub(super) plans: PlanCache,
    /// The session's clock: the robot's timeouts, as the daemon waits them out, run on it.
    link_clock: LinkClock,
    /// To the task that writes the robot's run store, off the event task.
    run_records: tokio::sync::mpsc::Sender<StoreJob>,
    _emulator: Option<Emulator>,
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

impl FleetRobot {
    /// Starts the robot's session (and its emulator, if emulated).
    pub fn spawn(
        config: RobotConfig,
        runtime_dir: &Path,
        log: LogSender,
        log_file: Arc<Mutex<String>>,
        plans: PlanCache,
        runs_dir: &Path,
    ) -> anyhow::Result<Arc<Self>> {
        let (store, kept) = RunStore::open(runs_dir, &config.id).map_err(|e| {
            anyhow::anyhow!(
                "cannot open the run records of {} in {}: {e}",
                config.id,
                runs_dir.display()
            )
        })?;
        if kept.skipped > 0 {
            tracing::warn!(robot = %config.id, "{} damaged run records in {} were left out (a crash while one was written)", kept.skipped, store.path().display());
        }
        let run_records = spawn_run_writer(config.id.clone(), store);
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
                        time_scale: config.time_scale,
                        slip: config.emulation.slip,
                        noise: config.emulation.noise,
                        world_seed: config.emulation.seed.unwrap_or(seed),
                        ..EmulatorConfig::default()
                    },
                    pty,
                    crate::serve::truth_input::emulated_feed(&config, &mut truth_feed),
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
        scfg.time_scale = config.time_scale;
        let session = match config.protocol {
            RobotProtocol::Hilare => Session::spawn(scfg),
            RobotProtocol::Asercom => crate::driver::stock::spawn(
                scfg,
                config
                    .geometry
                    .unwrap_or(hilare_firmware_link::Geometry::EPUCK_AS_BUILT),
            ),
        };
        let robot = Arc::new(Self {
            link_clock: session.clock(),
            commands: session.commands.clone(),
            state: Mutex::new(
                RobotState::new(config.clone(), session.clock().timeline())
                    .with_start_given_to(plans.start_given_to(&config.id))
                    .with_runs(kept.runs, kept.last_run_id),
            ),
            run_records,
            config,
            history: Mutex::new(History::new()),
            log,
            log_file,
            plans,
            _emulator: emulator,
        });
        crate::serve::truth_input::spawn(&robot, truth_feed)?;
        let r = robot.clone();
        tokio::spawn(async move { r.consume(session).await });
        if robot.config.protocol == RobotProtocol::Hilare {
            tokio::spawn(watch_hello(Arc::downgrade(&robot), robot.link_clock));
        }
        Ok(robot)
    }

    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, RobotState> {
        // A panic while holding the lock would poison it; the state is still
        // consistent field by field, so carry on with it.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Feeds one input to the state machine and carries out its effects.
    pub(super) fn apply(self: &Arc<Self>, input: Input) {
        let fx = self.lock().apply(input);
        self.carry_out(fx);
    }

    /// Carries out effects, in order, outside the state's lock.
    pub(super) fn carry_out(self: &Arc<Self>, fx: Vec<Effect>) {
        let id = &self.config.id;
        for e in fx {
            match e {
                Effect::Publish(event) => self.publish(event),
                Effect::Event(level, message) => self.event_line(level, message),
                Effect::Trace {
                    warn: true,
                    message,
                } => tracing::warn!(robot = %id, "{message}"),
                Effect::Trace {
                    warn: false,
                    message,
                } => tracing::info!(robot = %id, "{message}"),
                Effect::LogTelemetry {
                    telemetry,
                    log_ns,
                    v_r_mm_s,
                    plan_id,
                } => self.log.log(LogItem::Telemetry {
                    robot: id.clone(),
                    log_ns,
                    telemetry,
                    v_r_mm_s,
                    plan_id,
                }),
                Effect::LogGroundTruth { pose, log_ns } => self.log.log(LogItem::GroundTruth {
                    robot: id.clone(),
                    log_ns,
                    pose,
                }),
                Effect::CorrectPose(d) => {
                    let me = self.clone();
                    tokio::spawn(async move {
                        // The corrector takes no measure until it hears how this went.
                        let r = me
                            .request(HostMsg::ShiftPose {
                                dx_mm: d.dx_mm,
                                dy_mm: d.dy_mm,
                                dtheta_rad: d.dtheta_rad,
                            })
                            .await;
                        // A failure is said once, by the state, with what it means for the run.
                        me.apply(Input::CorrectionApplied {
                            result: r.map_err(|e| e.to_string()),
                            now_ns: now_ns(),
                        });
                    });
                }
                Effect::LogPlan { plan_id, waypoints } => self.log.log(LogItem::Plan {
                    robot: id.clone(),
                    log_ns: now_ns(),
                    plan_id,
                    waypoints,
                }),
                Effect::WatchLinkLoss { seen, loss } => {
                    let me = self.clone();
                    // The robot's own timeout runs on the link's clock, so its grace does too.
                    let grace = self.link_clock.wall(LINK_LOSS_GRACE.as_millis() as u64);
                    tokio::spawn(async move {
                        tokio::time::sleep(grace).await;
                        me.apply(Input::LinkLossGraceOver { seen, loss });
                    });
                }
                Effect::Configure {
                    params,
                    geometry,
                    start,
                    boot_id,
                } => {
                    let me = self.clone();
                    tokio::spawn(async move {
                        if let Err(e) = me.request(HostMsg::SetParams(params)).await {
                            tracing::warn!(robot = %me.config.id, "setting parameters failed: {e:?}");
                        }
                        if let Some(g) = geometry {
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
                            match me.request(HostMsg::SetPose(p)).await {
                                Err(e) => {
                                    tracing::warn!(robot = %me.config.id, "setting the start pose failed: {e:?}");
                                }
                                Ok(_) if boot_id != 0 => {
                                    let (plans, id) = (me.plans.clone(), me.config.id.clone());
                                    let kept = tokio::task::spawn_blocking(move || {
                                        plans.remember_start(&id, boot_id)
                                    })
                                    .await;
                                    if let Ok(Err(e)) = kept {
                                        tracing::warn!(robot = %me.config.id, "cannot keep which boot has its start pose (a restarted daemon would set it again): {e}");
                                    }
                                }
                                Ok(_) => {}
                            }
                        }
                    });
                }
                Effect::LoadHeldPlan(held) => {
                    let waypoints = self.plans.load(&held);
                    self.apply(Input::HeldPlanLoaded { held, waypoints });
                }
                Effect::StoreRuns(items) => self.store_runs(items),
                Effect::RestoreParams(kept) => {
                    let me = self.clone();
                    tokio::spawn(async move {
                        if let Err(e) = me.request(HostMsg::SetParams(kept)).await {
                            me.event_line(
                                Level::Warning,
                                format!("restoring the controller parameters after the failed upload failed: {e}"),
                            );
                        }
                    });
                }
            }
        }
    }

    /// Subscribes to the robot's live stream. With `after`, the SSE id a
    /// reconnecting client saw last, also returns the events other than
    /// telemetry it missed since (as many as [`super::REPLAY_EVENTS`] keeps).
    pub fn subscribe(
        &self,
        after: Option<u64>,
    ) -> (Vec<Published>, broadcast::Receiver<Published>) {
        self.history
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .subscribe(after)
    }

    fn publish(&self, event: StreamEvent) {
        self.history
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .publish(event);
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
            let input = match ev {
                SessionEvent::DeviceUnavailable { error, retry_in }
                | SessionEvent::DeviceLost { error, retry_in } => {
                    Input::DeviceDown { error, retry_in }
                }
                SessionEvent::Link(LinkEvent::Up(info)) => Input::LinkUp(info),
                SessionEvent::Link(LinkEvent::Down(reason)) => Input::LinkDown(reason.to_string()),
                SessionEvent::Link(LinkEvent::Incompatible { robot_version }) => {
                    Input::Incompatible { robot_version }
                }
                SessionEvent::Link(LinkEvent::Telemetry(telemetry)) => Input::Telemetry {
                    telemetry,
                    log_ns: now_ns(),
                    log_file: self.log_file.lock().map(|f| f.clone()).unwrap_or_default(),
                },
                SessionEvent::Link(LinkEvent::Event(e)) => Input::RobotEvent(e),
                SessionEvent::Notice(message) => Input::Notice(message),
                SessionEvent::Unanswered { waited, heard } => Input::Unanswered { waited, heard },
                SessionEvent::Link(_) => continue,
            };
            self.apply(input);
        }
    }

    /// A true pose of this robot, from whichever source: logged, measured, and
    /// a correction sent when one is due.
    pub fn record_ground_truth(self: &Arc<Self>, pose: crate::truth::TimedPose) {
        self.apply(Input::GroundTruth {
            pose,
            now_ns: now_ns(),
        });
    }

    /// A pose from this robot's tracker was refused: counted, and why shown in its view.
    pub fn ground_truth_refused(self: &Arc<Self>, why: String) {
        self.apply(Input::GroundTruthRefused(why));
    }

    /// What the API shows.
    pub fn view(&self) -> RobotView {
        self.lock().view(self.log.error())
    }

    /// Puts a daemon event (not the robot's) on this robot's event stream and log.
    pub fn daemon_event(&self, level: Level, message: String) {
        self.event_line(level, message);
    }

    /// The robot's configured controller parameters, which a plan's `params` override.
    pub fn configured_params(&self) -> ControllerParams {
        self.lock().configured_params()
    }

    /// The plan, if any.
    pub fn plan(&self) -> Option<PlanView> {
        self.lock().plan()
    }

    /// The plan's id and waypoints, if any (the waypoints the robot tracks, or is being sent).
    pub fn plan_waypoints(&self) -> Option<(u32, Arc<Vec<hilare_protocol::Waypoint>>)> {
        self.lock().plan_waypoints()
    }

    /// The newest `limit` runs kept older than run `before` (all kept without it),
    /// oldest first, the active one last; a run's ground truth is final once its
    /// settling time has passed, whether or not a sample came since.
    pub(crate) fn runs(&self, before: Option<u32>, limit: usize) -> RunsPage {
        let (page, store) = {
            let mut s = self.lock();
            (s.runs_at(now_ns(), before, limit), s.take_to_store())
        };
        self.store_runs(store);
        page
    }

    /// Run `run_id`, or why it is not there (see [`Self::runs`]).
    pub(crate) fn run(&self, run_id: u32) -> Result<RunView, Missing> {
        let (run, store) = {
            let mut s = self.lock();
            (s.run_at(now_ns(), run_id), s.take_to_store())
        };
        self.store_runs(store);
        run
    }

    /// Hands records to the run store's writer; a store that cannot keep up loses them
    /// (said once), never the event task's time.
    fn store_runs(&self, items: Vec<ToStore>) {
        if items.is_empty() {
            return;
        }
        if let Err(e) = self.run_records.try_send(StoreJob::Write(items)) {
            tracing::warn!(robot = %self.config.id, "run records not stored (the disk is not keeping up): {e}");
        }
    }

    /// Writes every run record not yet stored, ended runs still settling as they
    /// stand, and waits until they are on the disk: the daemon stops.
    pub(super) async fn flush_runs(&self) {
        let ended = self.lock().end_run_at_shutdown();
        if let Some(run) = ended {
            let why = format!(
                "run {} ended (stopped): the daemon stopped the robot as it stopped, after {:.1} s",
                run.run_id, run.duration_s
            );
            self.event_line(Level::Info, why);
            self.publish(StreamEvent::Run(run));
        }
        let items = self.lock().take_all_to_store(now_ns());
        let (done, wait) = oneshot::channel();
        let sent = async {
            if !items.is_empty() {
                self.run_records.send(StoreJob::Write(items)).await.ok()?;
            }
            self.run_records.send(StoreJob::Flush(done)).await.ok()?;
            wait.await.ok()
        };
        if sent.await.is_none() {
            tracing::warn!(robot = %self.config.id, "the run records' writer has gone: the last records may not be stored");
        }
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

/// What the run store's writer is asked.
pub(super) enum StoreJob {
    /// Write these.
    Write(Vec<ToStore>),
    /// Say when everything asked before is written.
    Flush(oneshot::Sender<()>),
}

/// The task that writes a robot's run records, one batch at a time and in order, on
/// a blocking thread (every line is flushed to the disk).
fn spawn_run_writer(robot: String, store: RunStore) -> tokio::sync::mpsc::Sender<StoreJob> {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<StoreJob>(256);
    let store = Arc::new(Mutex::new(store));
    tokio::spawn(async move {
        while let Some(job) = rx.recv().await {
            let items = match job {
                StoreJob::Write(items) => items,
                StoreJob::Flush(done) => {
                    let _ = done.send(());
                    continue;
                }
            };
            let store = store.clone();
            let wrote = tokio::task::spawn_blocking(move || {
                store
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .append(&items)
            })
            .await;
            if let Ok(Some(why)) = wrote {
                tracing::warn!(robot = %robot, "{why}");
            }
        }
    });
    tx
}

/// How long a hello may go unanswered before the daemon says so, on the link's clock.
pub(super) const HELLO_PATIENCE: Duration = Duration::from_secs(5);

/// How often the link's state is looked at for [`HelloWatch`], on the link's clock.
const HELLO_LOOK_MS: u64 = 1_000;

/// Says once per spell when a robot's link stays `connecting` for [`HELLO_PATIENCE`].
///
/// The hellos go out on the link's clock, so the patience runs on the same
/// clock, the session's.
async fn watch_hello(robot: std::sync::Weak<FleetRobot>, clock: LinkClock) {
    let mut watch = HelloWatch::default();
    loop {
        tokio::time::sleep(clock.wall(HELLO_LOOK_MS)).await;
        let Some(r) = robot.upgrade() else { return };
        let connecting = r.lock().link_state() == LinkStateView::Connecting;
        if let Some(waited) = watch.look(clock.ms(), connecting) {
            r.apply(Input::HelloUnanswered(waited));
        }
    }
}

/// How long the link has been `connecting`, from looks at it now and then:
/// without I/O or a clock, fed the link's time.
#[derive(Debug, Default)]
struct HelloWatch {
    /// When the spell of `connecting` was first seen, link ms.
    since_ms: Option<u64>,
    /// Whether this spell was said already.
    told: bool,
}

impl HelloWatch {
    /// The link is `connecting` (or not) at `now_ms`: how long it has been,
    /// the first time that is [`HELLO_PATIENCE`] or more in a spell.
    fn look(&mut self, now_ms: u64, connecting: bool) -> Option<Duration> {
        if !connecting {
            *self = Self::default();
            return None;
        }
        let since_ms = *self.since_ms.get_or_insert(now_ms);
        let waited = Duration::from_millis(now_ms.saturating_sub(since_ms));
        if self.told || waited < HELLO_PATIENCE {
            return None;
        }
        self.told = true;
        Some(waited)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unanswered_hello_is_said_once_a_spell_after_five_seconds_of_link_time() {
        let mut w = HelloWatch::default();
        // Looked at every link second, as the watch does: first seen at 1 s.
        let said: Vec<_> = (1..=8u64)
            .filter_map(|s| w.look(s * HELLO_LOOK_MS, true).map(|d| (s, d)))
            .collect();
        assert_eq!(said, vec![(6, Duration::from_secs(5))], "once, after 5 s");
        // Up, then connecting again: a new spell, told again after its own 5 s.
        assert_eq!(w.look(9_000, false), None);
        assert_eq!(w.look(10_000, true), None);
        assert_eq!(w.look(14_999, true), None);
        assert_eq!(w.look(15_000, true), Some(HELLO_PATIENCE));
        assert_eq!(w.look(16_000, true), None);
    }
}
