//! A robot session that stays up: opens the device, keeps the link alive,
//! and when the device disappears or the robot stops answering, reports it,
//! retries with backoff, and on reconnecting learns which plan the robot holds.

use std::time::{Duration, Instant};

use hilare_protocol::link::host::{LinkEvent, RobotInfo};
use hilare_protocol::{HostMsg, Waypoint};
use tokio::sync::{mpsc, oneshot, watch};

use crate::link::{LinkError, LinkOptions, SerialLink, UploadReport};
use crate::reconnect::{wait_refusing, Backoff, Waited};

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
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

/// How long a plan upload may take.
const UPLOAD_TIMEOUT: Duration = Duration::from_secs(600);

/// Runs a session until the command channel closes or it is told to shut down.
pub async fn run(
    cfg: SessionConfig,
    mut commands: mpsc::Receiver<SessionCommand>,
    events: mpsc::Sender<SessionEvent>,
) {
    let mut backoff = Backoff::new(cfg.backoff_initial, cfg.backoff_max);
    loop {
        let mut link = match SerialLink::open(&cfg.device, cfg.link) {
            Ok(l) => l,
            Err(e) => {
                let _ = events
                    .send(SessionEvent::DeviceUnavailable {
                        error: e.to_string(),
                        retry_in: backoff.peek(),
                    })
                    .await;
                match wait_refusing(&mut commands, backoff.next_delay()).await {
                    Waited::Elapsed => continue,
                    Waited::Shutdown(done) => {
                        let _ = done.send(());
                        return;
                    }
                    Waited::Closed => return,
                }
            }
        };
        let (ltx, mut lrx) = mpsc::channel(1024);
        link.set_event_sink(ltx);
        let outcome = serve(
            &mut link,
            &mut commands,
            &mut lrx,
            &events,
            &mut backoff,
            &cfg,
        )
        .await;
        match outcome {
            Served::CommandsClosed => return,
            Served::DeviceError(e) => {
                while let Ok(ev) = lrx.try_recv() {
                    let _ = events.send(SessionEvent::Link(ev)).await;
                }
                let _ = events
                    .send(SessionEvent::DeviceLost {
                        error: e.to_string(),
                        retry_in: backoff.peek(),
                    })
                    .await;
                drop(link);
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
    }
}

enum Served {
    CommandsClosed,
    DeviceError(LinkError),
}

async fn serve(
    link: &mut SerialLink,
    commands: &mut mpsc::Receiver<SessionCommand>,
    lrx: &mut mpsc::Receiver<LinkEvent>,
    events: &mpsc::Sender<SessionEvent>,
    backoff: &mut Backoff,
    cfg: &SessionConfig,
) -> Served {
    loop {
        let deadline = Instant::now() + Duration::from_millis(50);
        if let Err(e) = link.pump(deadline).await {
            return Served::DeviceError(e);
        }
        link.take_events();
        while let Ok(ev) = lrx.try_recv() {
            if matches!(ev, LinkEvent::Up(_)) {
                backoff.reset();
            }
            // A full channel means nobody is reading: drop rather than stall the link.
            let _ = events.try_send(SessionEvent::Link(ev));
        }
        match commands.try_recv() {
            Ok(SessionCommand::Shutdown { done }) => {
                if cfg.on_shutdown == ShutdownPolicy::Stop && link.link().is_up() {
                    let _ = link.request(HostMsg::Stop, Duration::from_secs(1)).await;
                }
                let _ = done.send(());
                return Served::CommandsClosed;
            }
            Ok(cmd) => {
                if let Err(e) = run_command(link, cmd, lrx, events).await {
                    return Served::DeviceError(e);
                }
            }
            Err(mpsc::error::TryRecvError::Empty) => {}
            Err(mpsc::error::TryRecvError::Disconnected) => return Served::CommandsClosed,
        }
    }
}

/// Runs one command; an error is returned only when the device itself failed.
async fn run_command(
    link: &mut SerialLink,
    cmd: SessionCommand,
    lrx: &mut mpsc::Receiver<LinkEvent>,
    events: &mpsc::Sender<SessionEvent>,
) -> Result<(), LinkError> {
    if !link.link().is_up() {
        cmd.refuse(CommandError::NotConnected(
            "the robot is not connected yet".into(),
        ));
        return Ok(());
    }
    // Events keep flowing to the consumer while the command runs: the link's
    // sink fills `lrx`, drained here between pumps by a forwarding task.
    let forward = async {
        loop {
            match lrx.recv().await {
                Some(ev) => {
                    let _ = events.try_send(SessionEvent::Link(ev));
                }
                None => std::future::pending::<()>().await,
            }
        }
    };
    match cmd {
        SessionCommand::Upload {
            waypoints,
            plan_id,
            start,
            progress,
            reply,
        } => {
            let work = link.upload(&waypoints, plan_id, start, UPLOAD_TIMEOUT, |a, t| {
                let _ = progress.send((a, t));
            });
            let r = while_forwarding(work, forward).await;
            link.take_events();
            device_error_or(r, |r| {
                let _ = reply.send(r.map_err(CommandError::from));
            })
        }
        SessionCommand::Request { msg, reply } => {
            let r = while_forwarding(link.request(msg, REQUEST_TIMEOUT), forward).await;
            link.take_events();
            device_error_or(r, |r| {
                let _ = reply.send(r.map_err(CommandError::from));
            })
        }
        SessionCommand::Shutdown { done } => {
            let _ = done.send(());
            Ok(())
        }
    }
}

/// Runs `work` while `forward` (which never ends) passes events on.
async fn while_forwarding<T>(
    work: impl std::future::Future<Output = T>,
    forward: impl std::future::Future<Output = ()>,
) -> T {
    tokio::pin!(work, forward);
    loop {
        tokio::select! {
            r = &mut work => return r,
            _ = &mut forward => {}
        }
    }
}

/// Hands a command's result to its caller; passes device failures up as well.
fn device_error_or<T>(
    r: Result<T, LinkError>,
    reply: impl FnOnce(Result<T, LinkError>),
) -> Result<(), LinkError> {
    match r {
        Err(LinkError::DeviceClosed) => {
            reply(Err(LinkError::DeviceClosed));
            Err(LinkError::DeviceClosed)
        }
        Err(LinkError::Io(e)) => {
            let msg = e.to_string();
            reply(Err(LinkError::Io(std::io::Error::other(msg))));
            Err(LinkError::Io(e))
        }
        other => {
            reply(other);
            Ok(())
        }
    }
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
