//! A robot session that stays up: opens the device, keeps the link alive,
//! and when the device disappears or the robot stops answering, reports it,
//! retries with backoff, and on reconnecting learns which plan the robot holds.

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

use hilare_protocol::link::host::{HostLink, HostLinkConfig, LinkEvent, RobotInfo};
use hilare_protocol::link::upload::Uploader;
use hilare_protocol::link::LinkStats;
use hilare_protocol::{ControllerParams, HostMsg, Millis, Waypoint, MAX_FRAME_LEN};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot, watch};
use tokio_serial::SerialStream;

use crate::robot::link::{
    device_error, fresh_nonce, open_port, LinkError, LinkOptions, UploadReport,
};
use crate::robot::reconnect::{wait_refusing, Backoff, Waited};

/// What a robot does when its link to the daemon is lost.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkLossPolicy {
    /// Stop the motors and end the run.
    #[default]
    Stop,
    /// Keep running the plan (hilare's firmware navigates on its own).
    Continue,
}

/// What the daemon does with a robot when it shuts down.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ShutdownPolicy {
    /// Stop the robot before exiting.
    #[default]
    Stop,
    /// Leave it running whatever it runs.
    Continue,
}

/// Where and how to reach the robot.
#[derive(Clone, Debug)]
pub struct SessionConfig {
    /// Serial device.
    pub device: String,
    /// Link settings.
    pub link: LinkOptions,
    /// First retry delay after a failure.
    pub backoff_initial: Duration,
    /// Longest retry delay.
    pub backoff_max: Duration,
    /// What the robot does when the link is lost.
    pub on_link_loss: LinkLossPolicy,
    /// What the daemon does with the robot when it shuts down.
    pub on_shutdown: ShutdownPolicy,
    /// Link seconds per wall second (tests only: an emulated robot run faster than real time).
    pub time_scale: f64,
}

impl SessionConfig {
    /// Defaults for `device`: 115200 baud, retries from 250 ms up to 5 s.
    pub fn new(device: impl Into<String>) -> Self {
        Self {
            device: device.into(),
            link: LinkOptions::default(),
            backoff_initial: Duration::from_millis(250),
            backoff_max: Duration::from_secs(5),
            on_link_loss: LinkLossPolicy::Stop,
            on_shutdown: ShutdownPolicy::Stop,
            time_scale: 1.0,
        }
    }
}

/// What the session reports.
#[derive(Clone, Debug, PartialEq)]
pub enum SessionEvent {
    /// The device could not be opened; the session retries after `retry_in`.
    DeviceUnavailable {
        /// Why, as a person can act on it.
        error: String,
        /// Delay before the next attempt.
        retry_in: Duration,
    },
    /// The device went away; the session retries after `retry_in`.
    DeviceLost {
        /// Why.
        error: String,
        /// Delay before the next attempt.
        retry_in: Duration,
    },
    /// Something on the link: up (with the plan the robot holds), down, telemetry, events.
    Link(LinkEvent),
    /// Something the daemon should log that is neither a link change nor a robot event.
    Notice(String),
}

/// Why the session did not carry out a command.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    /// The robot is not connected, or the link failed before it answered.
    #[error("{0}")]
    NotConnected(String),
    /// The robot answered and refused (or cannot do this at all).
    #[error("{0}")]
    Refused(String),
}

impl From<LinkError> for CommandError {
    fn from(e: LinkError) -> Self {
        use hilare_protocol::link::upload::UploadError;
        let refused = matches!(
            e,
            LinkError::Refused(_)
                | LinkError::Upload(
                    UploadError::Refused(_) | UploadError::TooLarge { .. } | UploadError::Empty
                )
        );
        if refused {
            Self::Refused(e.to_string())
        } else {
            Self::NotConnected(e.to_string())
        }
    }
}

impl CommandError {
    /// The session's task is gone (the daemon is shutting down).
    pub fn session_ended() -> Self {
        Self::NotConnected("the robot's session has ended".into())
    }
}

/// Work for the session.
pub enum SessionCommand {
    /// Upload a plan.
    Upload {
        /// The plan.
        waypoints: Vec<Waypoint>,
        /// Its id.
        plan_id: u32,
        /// Start it once committed.
        start: bool,
        /// Controller parameters the robot takes before any of the plan is
        /// sent; the upload fails, sending nothing, if the robot refuses them.
        params: Option<ControllerParams>,
        /// Acknowledged and total waypoints, as the upload goes.
        progress: watch::Sender<(usize, usize)>,
        /// The result.
        reply: oneshot::Sender<Result<UploadReport, CommandError>>,
    },
    /// Send one request (start, stop, pose, params, …).
    Request {
        /// The request.
        msg: HostMsg,
        /// The result.
        reply: oneshot::Sender<Result<(), CommandError>>,
    },
    /// The daemon is going away: stop the robot unless its `on_shutdown` says
    /// `continue`, then end the session; `done` is sent once that is over.
    Shutdown {
        /// Told when the robot has been stopped (or left alone) and the session ended.
        done: oneshot::Sender<()>,
    },
}

impl SessionCommand {
    /// Answers the command with `error` without carrying it out.
    pub fn refuse(self, error: CommandError) {
        match self {
            Self::Upload { reply, .. } => {
                let _ = reply.send(Err(error));
            }
            Self::Request { reply, .. } => {
                let _ = reply.send(Err(error));
            }
            Self::Shutdown { done } => {
                let _ = done.send(());
            }
        }
    }
}

/// A handle to a running session.
pub struct Session {
    /// Send work here.
    pub commands: mpsc::Sender<SessionCommand>,
    /// Reports arrive here.
    pub events: mpsc::Receiver<SessionEvent>,
    task: tokio::task::JoinHandle<()>,
}

impl Session {
    /// Starts the session task.
    pub fn spawn(cfg: SessionConfig) -> Self {
        let (ctx, crx) = mpsc::channel(16);
        let (etx, erx) = mpsc::channel(1024);
        let task = tokio::spawn(run(cfg, crx, etx));
        Self {
            commands: ctx,
            events: erx,
            task,
        }
    }

    /// Waits for the next event matching `pred`, at most `timeout`.
    pub async fn wait_for(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&SessionEvent) -> bool,
    ) -> Option<SessionEvent> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.events.recv()).await {
                Ok(Some(ev)) if pred(&ev) => return Some(ev),
                Ok(Some(_)) => {}
                _ => return None,
            }
        }
    }

    /// Uploads a plan through the session.
    pub async fn upload(
        &self,
        waypoints: Vec<Waypoint>,
        plan_id: u32,
        start: bool,
    ) -> Result<UploadReport, CommandError> {
        let (ptx, _prx) = watch::channel((0, waypoints.len()));
        let (rtx, rrx) = oneshot::channel();
        self.commands
            .send(SessionCommand::Upload {
                waypoints,
                plan_id,
                start,
                params: None,
                progress: ptx,
                reply: rtx,
            })
            .await
            .map_err(|_| CommandError::session_ended())?;
        rrx.await.map_err(|_| CommandError::session_ended())?
    }

    /// A session from its parts, for a robot driven by another kind of link.
    pub fn from_parts(
        commands: mpsc::Sender<SessionCommand>,
        events: mpsc::Receiver<SessionEvent>,
        task: tokio::task::JoinHandle<()>,
    ) -> Self {
        Self {
            commands,
            events,
            task,
        }
    }

    /// Stops the session.
    pub fn abort(self) {
        self.task.abort();
    }
}

/// How long a request may take before the session gives up on it.
pub(crate) const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

/// How long a plan upload may take.
const UPLOAD_TIMEOUT: Duration = Duration::from_secs(600);

/// Requests that must never wait behind an upload: they go out on the next frame.
fn is_urgent(msg: &HostMsg) -> bool {
    matches!(msg, HostMsg::Stop | HostMsg::Pause)
}

type Reply<T> = oneshot::Sender<Result<T, CommandError>>;

struct Pending {
    reply: Reply<()>,
    deadline: Millis,
    /// Kept for a stop or pause, to send again if the link goes down first.
    urgent: Option<HostMsg>,
}

/// A request not yet handed to the link.
struct Waiting {
    msg: HostMsg,
    reply: Reply<()>,
    /// Only a stop or pause waits while the link is down, and only this long.
    deadline: Millis,
}

struct ActiveUpload {
    up: Uploader<Vec<Waypoint>>,
    progress: watch::Sender<(usize, usize)>,
    reply: Reply<UploadReport>,
    started: Millis,
    deadline: Millis,
    before: LinkStats,
    last_progress: usize,
    /// The answer to the parameters sent first, until it came.
    params: Option<oneshot::Receiver<Result<(), CommandError>>>,
}

struct Closing {
    done: oneshot::Sender<()>,
    stop: Option<oneshot::Receiver<Result<(), CommandError>>>,
    deadline: Millis,
}

/// The session with one connected device, without I/O: fed bytes, commands
/// and the time, it gives the frames to write and the events to report.
///
/// Requests, the upload and a shutdown are all plain state here, so nothing
/// waits behind anything: a Stop is queued ahead of every request not yet
/// written, the upload only ever has one frame ready at a time and leaves a
/// slot of the window free, so the Stop is the next frame on the wire.
pub struct SessionCore {
    link: HostLink,
    config: HostLinkConfig,
    waiting: VecDeque<Waiting>,
    pending: HashMap<u16, Pending>,
    upload: Option<ActiveUpload>,
    closing: Option<Closing>,
    finished: bool,
    events: VecDeque<SessionEvent>,
}

impl SessionCore {
    /// A session that starts its handshake at `now`.
    pub fn new(config: HostLinkConfig, nonce: u32, now: Millis) -> Self {
        Self {
            link: HostLink::new(config, nonce, now),
            config,
            waiting: VecDeque::new(),
            pending: HashMap::new(),
            upload: None,
            closing: None,
            finished: false,
            events: VecDeque::new(),
        }
    }

    /// The link's state machine.
    pub fn link(&self) -> &HostLink {
        &self.link
    }

    /// Whether the session has ended (after a shutdown).
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// Whether an upload is in progress.
    pub fn is_uploading(&self) -> bool {
        self.upload.is_some()
    }

    /// Takes one command.
    pub fn command(&mut self, now: Millis, cmd: SessionCommand) {
        match cmd {
            SessionCommand::Shutdown { done } => self.shutdown(now, true, done),
            _ if self.closing.is_some() => cmd.refuse(CommandError::NotConnected(
                "the daemon is shutting down".into(),
            )),
            // A robot may be moving while its link comes back up: a stop
            // waits for it (briefly) instead of being refused.
            SessionCommand::Request { msg, reply } if is_urgent(&msg) => {
                self.abandon_upload(&msg);
                let deadline = now + REQUEST_TIMEOUT.as_millis() as u32;
                self.queue_urgent(Waiting {
                    msg,
                    reply,
                    deadline,
                });
            }
            _ if !self.link.is_up() => cmd.refuse(CommandError::NotConnected(
                "the robot is not connected yet".into(),
            )),
            SessionCommand::Request { msg, reply } => {
                let deadline = now + REQUEST_TIMEOUT.as_millis() as u32;
                self.waiting.push_back(Waiting {
                    msg,
                    reply,
                    deadline,
                });
            }
            SessionCommand::Upload {
                waypoints,
                plan_id,
                start,
                params,
                progress,
                reply,
            } => {
                if self.upload.is_some() {
                    let _ = reply.send(Err(CommandError::Refused(
                        "a plan is already being uploaded to this robot; wait for it to finish"
                            .into(),
                    )));
                    return;
                }
                let params = params.map(|p| {
                    let (tx, rx) = oneshot::channel();
                    self.waiting.push_back(Waiting {
                        msg: HostMsg::SetParams(p),
                        reply: tx,
                        deadline: now + REQUEST_TIMEOUT.as_millis() as u32,
                    });
                    rx
                });
                self.upload = Some(ActiveUpload {
                    up: Uploader::new(waypoints, plan_id, start),
                    progress,
                    reply,
                    started: now,
                    deadline: now + UPLOAD_TIMEOUT.as_millis() as u32,
                    before: self.link.stats(),
                    last_progress: usize::MAX,
                    params,
                });
                self.poll_upload(now, 0);
            }
        }
    }

    /// Queues a stop or pause behind the other urgent requests only, so a
    /// stop then a pause keep their order.
    fn queue_urgent(&mut self, w: Waiting) {
        let at = self
            .waiting
            .iter()
            .position(|o| !is_urgent(&o.msg))
            .unwrap_or(self.waiting.len());
        self.waiting.insert(at, w);
    }

    /// Ends the session: stops the robot first if `stop`, and tells `done`
    /// once that is over (or has failed, at most a second later). A link
    /// that is not up yet gets until then to come up for the stop.
    pub fn shutdown(&mut self, now: Millis, stop: bool, done: oneshot::Sender<()>) {
        if self.closing.is_some() {
            let _ = done.send(());
            return;
        }
        self.abandon_upload(&HostMsg::Stop);
        let deadline = now + SHUTDOWN_STOP_TIMEOUT.as_millis() as u32;
        for w in std::mem::take(&mut self.waiting) {
            if is_urgent(&w.msg) {
                // Already on its way; the shutdown's own stop follows it.
                self.waiting.push_back(w);
            } else {
                let _ = w.reply.send(Err(CommandError::NotConnected(
                    "the daemon is shutting down".into(),
                )));
            }
        }
        let stop = stop.then(|| {
            let (reply, rx) = oneshot::channel();
            self.queue_urgent(Waiting {
                msg: HostMsg::Stop,
                reply,
                deadline,
            });
            rx
        });
        self.closing = Some(Closing {
            done,
            stop,
            deadline,
        });
        self.check_closing(now);
    }

    fn check_closing(&mut self, now: Millis) {
        let Some(c) = self.closing.as_mut() else {
            return;
        };
        let (over, confirmed) = match c.stop.as_mut() {
            None => (true, true),
            Some(rx) => match rx.try_recv() {
                Err(oneshot::error::TryRecvError::Empty) => (false, false),
                Ok(Ok(())) => (true, true),
                _ => (true, false),
            },
        };
        if over || now.reached(c.deadline) {
            if !confirmed {
                self.events.push_back(SessionEvent::Notice(
                    "the robot did not confirm its stop before the daemon let go of it; it may still be moving".into(),
                ));
            }
            if let Some(c) = self.closing.take() {
                let _ = c.done.send(());
            }
            self.finished = true;
        }
    }

    /// A stop or pause ends an upload that has not yet handed over its commit,
    /// so a plan with `start` cannot begin driving after the stop.
    fn abandon_upload(&mut self, why: &HostMsg) {
        if self.upload.as_ref().is_some_and(|u| !u.up.commit_queued()) {
            if let Some(u) = self.upload.take() {
                let _ = u.reply.send(Err(CommandError::Refused(format!(
                    "upload abandoned: {} was requested; the robot keeps its previous plan",
                    if *why == HostMsg::Pause {
                        "a pause"
                    } else {
                        "a stop"
                    }
                ))));
            }
        }
    }

    /// Feeds bytes read from the device.
    pub fn push_bytes(&mut self, now: Millis, bytes: &[u8]) {
        self.link.push_bytes(now, bytes);
        self.process_events(now);
    }

    fn window(&self) -> u16 {
        let robot = self.link.robot().map(|r| r.window).unwrap_or(1);
        robot.min(self.config.window_limit).max(1) as u16
    }

    /// Whether a request other than a stop or pause may take a slot now.
    fn has_room_for_ordinary(&self) -> bool {
        let window = self.window();
        let reserve = u16::from(window > 1);
        self.link.in_flight() + reserve < window
    }

    /// Whether the upload may hand the link its next frame (pacing aside).
    fn can_feed_upload(&self) -> bool {
        self.upload
            .as_ref()
            .is_some_and(|u| u.params.is_none() && u.up.result().is_none())
            && self.link.is_up()
            && self.waiting.is_empty()
            && !self.link.has_unsent()
            && self.has_room_for_ordinary()
    }

    /// The next frame to write, if one is due now.
    pub fn poll_transmit(&mut self, now: Millis, out: &mut [u8; MAX_FRAME_LEN]) -> Option<usize> {
        self.expire(now);
        // The window's last slot is a stop's or a pause's: nothing else may
        // take it, so one can always be sent at once.
        while self.link.can_send() {
            let Some(front) = self.waiting.front() else {
                break;
            };
            if !is_urgent(&front.msg) && !self.has_room_for_ordinary() {
                break;
            }
            let Some(w) = self.waiting.pop_front() else {
                break;
            };
            let urgent = is_urgent(&w.msg).then(|| w.msg.clone());
            match self.link.send(w.msg) {
                Ok(seq) => {
                    let deadline = now + REQUEST_TIMEOUT.as_millis() as u32;
                    self.pending.insert(
                        seq,
                        Pending {
                            reply: w.reply,
                            deadline,
                            urgent,
                        },
                    );
                }
                Err(e) => {
                    let _ = w.reply.send(Err(CommandError::NotConnected(format!(
                        "the request could not be sent: {e:?}"
                    ))));
                }
            }
        }
        // One upload frame at a time, only when it can be written at once.
        let feed = self.can_feed_upload() && !self.link.paced_out(now);
        self.poll_upload(now, usize::from(feed));
        let n = self.link.poll_transmit(now, out);
        self.process_events(now);
        n
    }

    fn poll_upload(&mut self, now: Millis, limit: usize) {
        if let Some(u) = self.upload.as_mut() {
            u.up.poll_at_most(&mut self.link, limit);
        }
        self.check_upload(now);
    }

    fn check_upload(&mut self, now: Millis) {
        let Some(u) = self.upload.as_mut() else {
            return;
        };
        if let Some(rx) = u.params.as_mut() {
            match rx.try_recv() {
                Ok(Ok(())) => u.params = None,
                Err(oneshot::error::TryRecvError::Empty) => {}
                Ok(Err(e)) => {
                    if let Some(u) = self.upload.take() {
                        let _ = u.reply.send(Err(CommandError::Refused(format!(
                            "setting the controller parameters failed, so no waypoint was sent: {e}"
                        ))));
                    }
                    return;
                }
                Err(oneshot::error::TryRecvError::Closed) => {
                    if let Some(u) = self.upload.take() {
                        let _ = u.reply.send(Err(CommandError::NotConnected(
                            "the controller parameters were not confirmed; no waypoint was sent"
                                .into(),
                        )));
                    }
                    return;
                }
            }
        }
        if u.up.waypoints_acked() != u.last_progress {
            u.last_progress = u.up.waypoints_acked();
            let _ = u.progress.send((u.last_progress, u.up.waypoints_total()));
        }
        let result = match u.up.result() {
            Some(r) => r,
            None if now.reached(u.deadline) => {
                if let Some(u) = self.upload.take() {
                    let _ = u
                        .reply
                        .send(Err(CommandError::from(LinkError::Timeout(UPLOAD_TIMEOUT))));
                }
                return;
            }
            None => return,
        };
        let Some(u) = self.upload.take() else {
            return;
        };
        let r = match result {
            Ok(outcome) => {
                let total = u.up.waypoints_total();
                let _ = u.progress.send((total, total));
                Ok(UploadReport::new(
                    outcome,
                    total,
                    u.before,
                    self.link.stats(),
                    now.since(u.started) as f64 / 1000.0,
                    self.config.baud,
                ))
            }
            Err(e) => Err(CommandError::from(LinkError::Upload(e))),
        };
        let _ = u.reply.send(r);
    }

    fn expire(&mut self, now: Millis) {
        for w in std::mem::take(&mut self.waiting) {
            if now.reached(w.deadline) {
                let _ = w.reply.send(Err(CommandError::NotConnected(
                    "the robot's link did not come up in time for the request".into(),
                )));
            } else {
                self.waiting.push_back(w);
            }
        }
        let late: Vec<u16> = self
            .pending
            .iter()
            .filter(|(_, p)| now.reached(p.deadline))
            .map(|(&seq, _)| seq)
            .collect();
        for seq in late {
            if let Some(p) = self.pending.remove(&seq) {
                let _ = p
                    .reply
                    .send(Err(CommandError::from(LinkError::Timeout(REQUEST_TIMEOUT))));
            }
        }
        self.check_upload(now);
        self.check_closing(now);
    }

    fn process_events(&mut self, now: Millis) {
        while let Some(ev) = self.link.poll_event() {
            if let Some(u) = self.upload.as_mut() {
                u.up.on_event(&ev, &mut self.link);
            }
            match ev {
                LinkEvent::Done { seq } => {
                    if let Some(p) = self.pending.remove(&seq) {
                        let _ = p.reply.send(Ok(()));
                    }
                }
                LinkEvent::Refused { seq, error } => {
                    if let Some(p) = self.pending.remove(&seq) {
                        let _ = p
                            .reply
                            .send(Err(CommandError::from(LinkError::Refused(error))));
                    }
                }
                LinkEvent::Down(reason) => {
                    self.link_down(now, CommandError::from(LinkError::Down(reason)));
                }
                _ => {}
            }
            self.events.push_back(SessionEvent::Link(ev));
        }
        self.check_upload(now);
        self.check_closing(now);
    }

    fn fail_requests(&mut self, error: CommandError) {
        for w in self.waiting.drain(..) {
            let _ = w.reply.send(Err(error.clone()));
        }
        for (_, p) in self.pending.drain() {
            let _ = p.reply.send(Err(error.clone()));
        }
    }

    /// The link went down: ordinary requests fail; a stop or pause, sent or
    /// not, waits for the link to come back and goes (again) first.
    fn link_down(&mut self, now: Millis, error: CommandError) {
        let mut pending: Vec<(u16, Pending)> = self.pending.drain().collect();
        pending.sort_by_key(|(seq, _)| *seq);
        let mut again = Vec::new();
        for (_, p) in pending {
            match p.urgent {
                Some(msg) => again.push(Waiting {
                    msg,
                    reply: p.reply,
                    deadline: p
                        .deadline
                        .earliest(now + REQUEST_TIMEOUT.as_millis() as u32),
                }),
                None => {
                    let _ = p.reply.send(Err(error.clone()));
                }
            }
        }
        for w in std::mem::take(&mut self.waiting) {
            if is_urgent(&w.msg) {
                again.push(w);
            } else {
                let _ = w.reply.send(Err(error.clone()));
            }
        }
        self.waiting = again.into();
    }

    /// The device is gone: every request and the upload fail with `error`.
    pub fn close(&mut self, error: CommandError) {
        self.fail_requests(error.clone());
        if let Some(u) = self.upload.take() {
            let _ = u.reply.send(Err(error));
        }
        if let Some(c) = self.closing.take() {
            let _ = c.done.send(());
            self.finished = true;
        }
    }

    /// The latest time to call [`Self::poll_transmit`] again, absent new bytes or commands.
    pub fn poll_timeout(&self, now: Millis) -> Millis {
        let mut at = self.link.poll_timeout(now);
        let mut consider = |t: Millis| at = at.earliest(t);
        for p in self.pending.values() {
            consider(p.deadline);
        }
        for w in &self.waiting {
            consider(w.deadline);
        }
        if let Some(u) = &self.upload {
            consider(u.deadline);
        }
        // Woken when the wire frees only if something can then be sent,
        // not every millisecond while the window is full.
        let sendable = self.link.can_send()
            && self
                .waiting
                .front()
                .is_some_and(|w| is_urgent(&w.msg) || self.has_room_for_ordinary());
        if sendable || self.can_feed_upload() {
            consider(self.link.unpaced_at(now));
        }
        if let Some(c) = &self.closing {
            consider(c.deadline);
        }
        if now.is_before(at) {
            at
        } else {
            now + 1
        }
    }

    /// The next event to report.
    pub fn poll_event(&mut self) -> Option<SessionEvent> {
        self.events.pop_front()
    }
}

/// Events on their way to the session's consumer. Only telemetry is ever
/// shed; anything else waits here when the channel is full.
pub(crate) struct Outbox {
    tx: mpsc::Sender<SessionEvent>,
    backlog: VecDeque<SessionEvent>,
}

impl Outbox {
    /// Events for `tx`.
    pub(crate) fn new(tx: mpsc::Sender<SessionEvent>) -> Self {
        Self {
            tx,
            backlog: VecDeque::new(),
        }
    }

    /// Hands on `ev` at once if there is room; telemetry is dropped if not,
    /// anything else waits for [`Outbox::flush`].
    pub(crate) fn push(&mut self, ev: SessionEvent) {
        let shed = matches!(ev, SessionEvent::Link(LinkEvent::Telemetry(_)));
        if !self.backlog.is_empty() {
            if !shed {
                self.backlog.push_back(ev);
            }
            return;
        }
        if let Err(mpsc::error::TrySendError::Full(ev)) = self.tx.try_send(ev) {
            if !shed {
                self.backlog.push_back(ev);
            }
        }
    }

    /// Hands on what waited, in order, as far as there is room.
    pub(crate) fn flush(&mut self) {
        while let Some(ev) = self.backlog.pop_front() {
            if let Err(mpsc::error::TrySendError::Full(ev)) = self.tx.try_send(ev) {
                self.backlog.push_front(ev);
                return;
            }
        }
    }

    /// Waits until the consumer has room, when something waits for it.
    pub(crate) async fn room(&self) {
        if self.backlog.is_empty() {
            std::future::pending::<()>().await;
        }
        let _ = self.tx.reserve().await;
    }

    /// Hands on `ev` after what waited, waiting for room.
    pub(crate) async fn send(&mut self, ev: SessionEvent) {
        self.flush();
        if self.backlog.is_empty() {
            let _ = self.tx.send(ev).await;
        } else {
            self.backlog.push_back(ev);
        }
    }
}

/// Longest a write to the device may take before the device counts as lost.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);

/// How long a shutdown waits for the robot to confirm its stop.
const SHUTDOWN_STOP_TIMEOUT: Duration = Duration::from_secs(1);

/// Runs a session until the command channel closes or it is told to shut down.
pub async fn run(
    cfg: SessionConfig,
    mut commands: mpsc::Receiver<SessionCommand>,
    events: mpsc::Sender<SessionEvent>,
) {
    let mut backoff = Backoff::new(cfg.backoff_initial, cfg.backoff_max);
    let mut out = Outbox::new(events);
    loop {
        let error = match open_port(&cfg.device, cfg.link.baud) {
            Ok(port) => match drive(port, &cfg, &mut commands, &mut out, &mut backoff).await {
                None => return,
                Some(e) => {
                    let _ = out
                        .send(SessionEvent::DeviceLost {
                            error: e.to_string(),
                            retry_in: backoff.peek(),
                        })
                        .await;
                    e
                }
            },
            Err(e) => {
                let _ = out
                    .send(SessionEvent::DeviceUnavailable {
                        error: e.to_string(),
                        retry_in: backoff.peek(),
                    })
                    .await;
                e
            }
        };
        tracing::debug!(device = %cfg.device, "{error}");
        match wait_refusing(&mut commands, backoff.next_delay()).await {
            Waited::Elapsed => {}
            Waited::Shutdown(done) => {
                let _ = done.send(());
                return;
            }
            Waited::Closed => return,
        }
    }
}

/// Serves one open device; `None` when the session is over, else why the device failed.
async fn drive(
    mut port: SerialStream,
    cfg: &SessionConfig,
    commands: &mut mpsc::Receiver<SessionCommand>,
    out: &mut Outbox,
    backoff: &mut Backoff,
) -> Option<LinkError> {
    let clock = crate::robot::clock::LinkClock::start(cfg.time_scale);
    let now = || Millis::from_ms(clock.ms() as u32);
    let mut core = SessionCore::new(cfg.link.host_config(), fresh_nonce(), now());
    let mut frame = [0u8; MAX_FRAME_LEN];
    let mut buf = vec![0u8; 1024];
    let mut commands_open = true;
    let stop_on_shutdown = cfg.on_shutdown == ShutdownPolicy::Stop;
    let failed = loop {
        let t = now();
        let mut write_error = None;
        while let Some(n) = core.poll_transmit(t, &mut frame) {
            // A device that takes no bytes (a wedged adapter) must not hold
            // the loop, and with it every Stop, for ever.
            match tokio::time::timeout(WRITE_TIMEOUT, port.write_all(&frame[..n])).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    write_error = Some(e);
                    break;
                }
                Err(_) => {
                    write_error = Some(std::io::Error::new(
                        std::io::ErrorKind::TimedOut,
                        "the device took no bytes for 500 ms",
                    ));
                    break;
                }
            }
        }
        if let Some(e) = write_error {
            break device_error(e);
        }
        while let Some(ev) = core.poll_event() {
            if matches!(ev, SessionEvent::Link(LinkEvent::Up(_))) {
                backoff.reset();
            }
            out.push(ev);
        }
        if core.is_finished() {
            return None;
        }
        let wake = Instant::now() + clock.wall(core.poll_timeout(t).saturating_since(t) as u64);
        tokio::select! {
            // Commands first: a stop must not wait behind bytes or timers.
            biased;
            c = commands.recv(), if commands_open => match c {
                Some(SessionCommand::Shutdown { done }) => core.shutdown(now(), stop_on_shutdown, done),
                Some(c) => core.command(now(), c),
                None => {
                    // Nobody can command the robot any more: as a shutdown.
                    commands_open = false;
                    let (done, _) = oneshot::channel();
                    core.shutdown(now(), stop_on_shutdown, done);
                }
            },
            r = port.read(&mut buf) => match r {
                Ok(0) => break LinkError::DeviceClosed,
                Ok(n) => core.push_bytes(now(), &buf[..n]),
                Err(e) => break device_error(e),
            },
            _ = out.room() => out.flush(),
            _ = tokio::time::sleep_until(wake.into()) => {}
        }
    };
    core.close(CommandError::from(LinkError::DeviceClosed));
    while let Some(ev) = core.poll_event() {
        out.push(ev);
    }
    if core.is_finished() {
        return None;
    }
    Some(failed)
}

/// The plan the robot reported in an `Up` event.
pub fn held_plan(ev: &SessionEvent) -> Option<Option<hilare_protocol::PlanInfo>> {
    match ev {
        SessionEvent::Link(LinkEvent::Up(RobotInfo { plan, .. })) => Some(*plan),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_consumer_that_falls_behind_loses_only_telemetry() {
        let (tx, mut rx) = mpsc::channel(2);
        let mut out = Outbox {
            tx,
            backlog: VecDeque::new(),
        };
        let tel = || SessionEvent::Link(LinkEvent::Telemetry(Default::default()));
        let done = |seq| SessionEvent::Link(LinkEvent::Done { seq });
        for seq in 0..5 {
            out.push(tel());
            out.push(done(seq));
        }
        let mut got = Vec::new();
        loop {
            while let Ok(ev) = rx.try_recv() {
                got.push(ev);
            }
            if out.backlog.is_empty() {
                break;
            }
            out.flush();
        }
        let dones: Vec<u16> = got
            .iter()
            .filter_map(|e| match e {
                SessionEvent::Link(LinkEvent::Done { seq }) => Some(*seq),
                _ => None,
            })
            .collect();
        assert_eq!(dones, [0, 1, 2, 3, 4], "every answer, in order");
        assert!(got.len() < 10, "telemetry was shed: {}", got.len());
    }

    use hilare_protocol::link::host::DownReason;
    use hilare_protocol::link::upload::UploadError;
    use hilare_protocol::ErrorCode;

    use super::*;

    #[test]
    fn refusals_and_link_failures_are_told_apart_by_kind_not_by_wording() {
        let refused = [
            LinkError::Refused(ErrorCode::NotRunning),
            LinkError::Upload(UploadError::Refused(ErrorCode::NoPlan)),
            LinkError::Upload(UploadError::TooLarge {
                count: 5000,
                capacity: 4096,
            }),
        ];
        for e in refused {
            let msg = e.to_string();
            assert_eq!(CommandError::from(e), CommandError::Refused(msg));
        }
        let down = [
            LinkError::DeviceClosed,
            LinkError::Timeout(Duration::from_secs(2)),
            LinkError::Upload(UploadError::LinkLost(DownReason::Silent)),
        ];
        for e in down {
            let msg = e.to_string();
            assert_eq!(CommandError::from(e), CommandError::NotConnected(msg));
        }
    }
}
