//! `hilare upload`: one plan to one robot, through the same session driver as
//! `hilare serve`'s robots (open, handshake, upload, write timeouts, device errors);
//! with `--start`, the run followed to its end and measured as a run record is.

use std::time::Duration;

use anyhow::Context;
use hilare_protocol::link::host::{LinkEvent, RobotInfo};
use hilare_protocol::{plan_crc32, ControllerParams, Event, Fault, HostMsg, Telemetry, Waypoint};
use serde::Serialize;
use tokio::signal::unix::{signal, Signal, SignalKind};
use tokio::sync::{oneshot, watch};

use crate::cli::{OnLinkLoss, UploadCmd};
use crate::driver::clock::LinkClock;
use crate::driver::link::{LinkError, LinkOptions, UploadReport};
use crate::driver::session::{
    LinkLossPolicy, Session, SessionCommand, SessionConfig, SessionEvent, ShutdownPolicy,
};
use crate::run::{Run, RunEnd, RunTracker};
use crate::tools::plan_file::PlanFile;

/// Longest wait for the robot's hello.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// How long after the link went a robot told to stop on link loss has surely
/// stopped (its 1.5 s timeout, and a second of slack), on the link's clock: the
/// run is then over as `link_lost` even if the link never comes back.
const LINK_LOSS_GRACE_MS: u64 = 2_500;

/// How long after the start a running sample must have come, on the link's clock.
const START_PATIENCE_MS: u64 = 5_000;

/// How long, on the link's clock, a Stop sent on Ctrl-C may take to be confirmed,
/// and then the sample that shows it.
const STOP_PATIENCE_MS: u64 = 1_000;

/// SIGINT and SIGTERM, caught from the moment this is made (no default death, which
/// would leave a started robot to its link-loss timer).
struct Interrupt {
    int: Signal,
    term: Signal,
}

impl Interrupt {
    fn install() -> anyhow::Result<Self> {
        Ok(Self {
            int: signal(SignalKind::interrupt()).context("cannot catch SIGINT")?,
            term: signal(SignalKind::terminate()).context("cannot catch SIGTERM")?,
        })
    }

    /// The signal's name, once one comes.
    async fn recv(&mut self) -> &'static str {
        tokio::select! {
            _ = self.int.recv() => "SIGINT",
            _ = self.term.recv() => "SIGTERM",
        }
    }
}

pub(super) async fn run(cmd: UploadCmd) -> anyhow::Result<()> {
    anyhow::ensure!(
        !cmd.detach || cmd.on_link_loss == OnLinkLoss::Continue,
        "--detach needs --on-link-loss continue: with stop, the robot stops 1.5 s after this command leaves (its link-loss timeout), which is all a detached run would get"
    );
    let mut interrupt = Interrupt::install()?;
    let file = PlanFile::read(&cmd.waypoints)?;
    // The robot's own capacity is checked once its hello says what it is.
    let wps = file.waypoints(u16::MAX as usize)?;
    let params = match &file.params {
        Some(p) => Some(p.apply(ControllerParams::PAPER)?),
        None => None,
    };
    let follow = cmd.start && !cmd.detach;
    let timeout = Duration::from_secs_f64(cmd.timeout_s.max(1.0));
    let mut cfg = SessionConfig::new(cmd.device.clone());
    let on_link_loss = match cmd.on_link_loss {
        OnLinkLoss::Stop => LinkLossPolicy::Stop,
        OnLinkLoss::Continue => LinkLossPolicy::Continue,
    };
    cfg.link = LinkOptions {
        baud: cmd.baud,
        window: cmd.window,
        stop_on_link_loss: on_link_loss == LinkLossPolicy::Stop,
    };
    cfg.on_link_loss = on_link_loss;
    // A run this command follows is stopped on every way out of it, as the daemon's
    // robots are; a plan only uploaded, or left to drive detached, is let be.
    cfg.on_shutdown = if follow {
        ShutdownPolicy::Stop
    } else {
        ShutdownPolicy::Continue
    };
    cfg.time_scale = cmd.time_scale;
    let mut session = Session::spawn(cfg);
    let clock = session.clock();
    // A command line does not retry a device that cannot be opened: it says why.
    let up = tokio::select! {
        up = session.wait_for(CONNECT_TIMEOUT, |ev| {
            matches!(
                ev,
                SessionEvent::Link(LinkEvent::Up(_))
                    | SessionEvent::DeviceUnavailable { .. }
                    | SessionEvent::DeviceLost { .. }
            )
        }) => up,
        sig = interrupt.recv() => {
            session.abort();
            anyhow::bail!("interrupted by {sig} while connecting to {}; nothing was sent", cmd.device);
        }
    };
    let info = match up {
        Some(SessionEvent::Link(LinkEvent::Up(info))) => info,
        Some(SessionEvent::DeviceUnavailable { error, .. })
        | Some(SessionEvent::DeviceLost { error, .. }) => {
            session.abort();
            anyhow::bail!("{error}");
        }
        _ => {
            session.abort();
            return Err(LinkError::Timeout(CONNECT_TIMEOUT).into());
        }
    };
    if !cmd.json {
        eprintln!(
            "connected to {} on {} (plan capacity {}, window {})",
            info.firmware_id, cmd.device, info.plan_capacity, info.window
        );
    }
    let bar = super::progress_bar(
        cmd.json,
        wps.len() as u64,
        "{bar:40} {pos}/{len} waypoints {elapsed_precise}",
    );
    // The run is measured against the reference velocity the plan's parameters give;
    // a plan without them runs with what the robot has, the paper's unless set since.
    let v_r_mm_s = params.unwrap_or(ControllerParams::PAPER).v_r_mm_s;
    let plan = wps.clone();
    // The plan's CRC is its id, so uploading the same file again is skipped.
    let plan_id = plan_crc32(&wps);
    let (progress, mut acked) = watch::channel((0, wps.len()));
    let (reply, answer) = oneshot::channel();
    session
        .commands
        .send(SessionCommand::Upload {
            waypoints: wps,
            plan_id,
            start: cmd.start,
            params,
            progress,
            reply,
        })
        .await
        .map_err(|_| anyhow::anyhow!("the robot's session has ended"))?;
    let shown = bar.clone();
    let show = tokio::spawn(async move {
        while acked.changed().await.is_ok() {
            shown.set_position(acked.borrow_and_update().0 as u64);
        }
    });
    let report = tokio::select! {
        r = tokio::time::timeout(timeout, answer) => r,
        sig = interrupt.recv() => {
            show.abort();
            bar.finish_and_clear();
            // A Stop abandons an upload whose commit is not sent yet, and stops a plan
            // that has started: nothing this command began drives on.
            let confirmed = request_stop(&session, clock).await;
            leave(&session).await;
            anyhow::bail!("interrupted by {sig} during the upload; {}", stop_said(confirmed));
        }
    };
    show.abort();
    bar.finish_and_clear();
    let report = match report {
        Ok(Ok(r)) => r.context("uploading the plan")?,
        Ok(Err(_)) => anyhow::bail!("the robot's session has ended"),
        Err(_) => {
            leave(&session).await;
            return Err(LinkError::Timeout(timeout).into());
        }
    };
    if !cmd.json {
        println!(
            "{} waypoints {} in {:.2} s ({} frames, {} bytes, {} retransmissions; wire time {:.2} s){}",
            report.waypoints,
            if report.outcome == "committed" {
                "committed"
            } else {
                "already on the robot, not sent"
            },
            report.elapsed_s,
            report.frames_sent,
            report.bytes_sent,
            report.retransmissions,
            report.wire_time_s,
            match (cmd.start, cmd.detach) {
                (false, _) => "",
                (true, false) => "; started, following the run (Ctrl-C stops the robot)",
                (true, true) =>
                    "; started and left to drive to its end on its own (--on-link-loss continue)",
            }
        );
    }
    let run = if follow {
        let mut f = Follower::new(plan, v_r_mm_s, &info, cmd.on_link_loss, !cmd.json);
        let ended = f.follow(&mut session, clock, &mut interrupt).await;
        Some(ended)
    } else {
        None
    };
    // Let go of the robot: a followed run is over (and the robot stopped if it was not);
    // anything else is left as it is.
    leave(&session).await;
    let record = run.as_ref().map(|r| r.record.clone());
    if cmd.json {
        let out = Output {
            upload: &report,
            run: record.as_ref(),
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else if let Some(r) = &record {
        println!("{}", r.summary());
    }
    match run {
        None => Ok(()),
        Some(r) if r.record.end_state == RunEnd::Completed => Ok(()),
        Some(r) => Err(anyhow::anyhow!(
            "the run ended {}{}",
            r.record.end_state,
            r.why.map(|w| format!(": {w}")).unwrap_or_default()
        )),
    }
}

/// What `--json` prints: the upload's report, and the run's record when it was followed.
#[derive(Serialize)]
struct Output<'a> {
    #[serde(flatten)]
    upload: &'a UploadReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    run: Option<&'a RunRecord>,
}

/// A followed run as it ended: the figures a run record of `hilare serve` has.
#[derive(Clone, Debug, Serialize)]
struct RunRecord {
    end_state: RunEnd,
    reached_final_waypoint: bool,
    duration_s: f64,
    avg_cross_track_error_mm: f64,
    max_cross_track_error_mm: f64,
    avg_linear_velocity_error_mm_s: f64,
    v_r_mm_s: f32,
    samples: u32,
    /// The waypoint it tracked last (1-based), of `waypoints`.
    last_waypoint: u16,
    waypoints: usize,
    /// Odometry's pose at the last sample.
    final_x_mm: f32,
    final_y_mm: f32,
    final_theta_rad: f32,
    /// What the robot said when it faulted.
    fault: Option<&'static str>,
}

impl RunRecord {
    /// The record of `run`, ended as `end`, or of none if the robot never ran the plan.
    fn new(
        run: Option<&Run<Vec<Waypoint>>>,
        end: RunEnd,
        plan: &[Waypoint],
        v_r_mm_s: f32,
        last: Option<&Telemetry>,
        fault: Option<Fault>,
    ) -> Self {
        let end_state = run.and_then(Run::end).unwrap_or(end);
        Self {
            end_state,
            reached_final_waypoint: run.is_some_and(Run::reached_final_waypoint),
            duration_s: run.map_or(0.0, Run::duration_s),
            avg_cross_track_error_mm: run.map_or(0.0, Run::avg_cross_track_error_mm),
            max_cross_track_error_mm: run.map_or(0.0, Run::max_cross_track_error_mm),
            avg_linear_velocity_error_mm_s: run.map_or(0.0, Run::avg_linear_velocity_error_mm_s),
            v_r_mm_s: run.map_or(v_r_mm_s, Run::v_r_mm_s),
            samples: run.map_or(0, Run::samples),
            last_waypoint: last.map_or(0, |t| t.waypoint_index.saturating_add(1)),
            waypoints: plan.len(),
            final_x_mm: last.map_or(f32::NAN, |t| t.pose.x_mm),
            final_y_mm: last.map_or(f32::NAN, |t| t.pose.y_mm),
            final_theta_rad: last.map_or(f32::NAN, |t| t.pose.theta_rad),
            fault: fault
                .filter(|_| end_state != RunEnd::Completed)
                .map(fault_name),
        }
    }

    /// One line: how it ended, then its metrics.
    fn summary(&self) -> String {
        let reached = if self.reached_final_waypoint {
            "reached the final waypoint".to_string()
        } else {
            format!(
                "did not reach the final waypoint (at waypoint {}/{})",
                self.last_waypoint.min(self.waypoints as u16),
                self.waypoints
            )
        };
        format!(
            "run {} after {:.1} s of robot time{}: {reached}, at {:.1},{:.1} mm; cross-track error avg {:.2} mm, max {:.2} mm; velocity error avg {:.2} mm/s (v_r {} mm/s); {} samples",
            self.end_state,
            self.duration_s,
            self.fault.map(|f| format!(" ({f})")).unwrap_or_default(),
            self.final_x_mm,
            self.final_y_mm,
            self.avg_cross_track_error_mm,
            self.max_cross_track_error_mm,
            self.avg_linear_velocity_error_mm_s,
            self.v_r_mm_s,
            self.samples
        )
    }
}

fn fault_name(f: Fault) -> &'static str {
    match f {
        Fault::LinkLost => "the robot lost its link and stopped itself",
        Fault::ApproachTimeout => "the final approach did not converge in time",
    }
}

/// How a followed run ended, and why, when not at its final waypoint.
struct Ended {
    record: RunRecord,
    why: Option<String>,
}

/// Follows one run through the robot's telemetry, with the daemon's run tracker.
struct Follower {
    tracker: RunTracker<Vec<Waypoint>>,
    plan: Vec<Waypoint>,
    v_r_mm_s: f32,
    boot_id: u32,
    on_link_loss: OnLinkLoss,
    /// Progress lines on stderr.
    talk: bool,
    last: Option<Telemetry>,
    fault: Option<Fault>,
    /// The device could not be opened since it was last said.
    device_away: bool,
    travelled_mm: f64,
    next_line_s: f64,
}

/// Why the follow loop woke.
enum Wake {
    Event(Option<SessionEvent>),
    Signal(&'static str),
    Deadline,
}

impl Follower {
    fn new(
        plan: Vec<Waypoint>,
        v_r_mm_s: f32,
        info: &RobotInfo,
        on_link_loss: OnLinkLoss,
        talk: bool,
    ) -> Self {
        Self {
            tracker: RunTracker::new(),
            plan,
            v_r_mm_s,
            boot_id: info.boot_id,
            on_link_loss,
            talk,
            last: None,
            fault: None,
            device_away: false,
            travelled_mm: 0.0,
            next_line_s: 1.0,
        }
    }

    /// Reads the session until the run has ended (or Ctrl-C stopped it); says how.
    async fn follow(
        &mut self,
        session: &mut Session,
        clock: LinkClock,
        interrupt: &mut Interrupt,
    ) -> Ended {
        // Until the run starts, and while the link is down, the run ends at a deadline.
        let mut deadline = Some(clock.ms() + START_PATIENCE_MS);
        loop {
            let wake = match deadline {
                Some(ms) => tokio::select! {
                    ev = session.events.recv() => Wake::Event(ev),
                    sig = interrupt.recv() => Wake::Signal(sig),
                    _ = tokio::time::sleep_until(clock.instant_at(ms).into()) => Wake::Deadline,
                },
                None => tokio::select! {
                    ev = session.events.recv() => Wake::Event(ev),
                    sig = interrupt.recv() => Wake::Signal(sig),
                },
            };
            match wake {
                Wake::Signal(sig) => return self.stop(session, clock, sig).await,
                Wake::Deadline if self.tracker.active().is_none() => {
                    let state = self
                        .last
                        .map_or("nothing".to_string(), |t| format!("{:?}", t.state));
                    return self.end_now(
                        RunEnd::Stopped,
                        format!(
                            "the robot did not run the plan within {} s of its start (its telemetry says {state})",
                            START_PATIENCE_MS / 1000
                        ),
                    );
                }
                Wake::Deadline => {
                    return self.end_now(
                        RunEnd::LinkLost,
                        "the link was lost and did not come back; the robot stopped itself after its link-loss timeout (1.5 s)".into(),
                    );
                }
                Wake::Event(None) => {
                    return self.end_now(RunEnd::LinkLost, "the robot's session ended".into())
                }
                Wake::Event(Some(ev)) => {
                    if let Some(ended) = self.event(ev, clock, &mut deadline) {
                        return ended;
                    }
                }
            }
        }
    }

    /// Takes one session event; the run's end if it ended there.
    fn event(
        &mut self,
        ev: SessionEvent,
        clock: LinkClock,
        deadline: &mut Option<u64>,
    ) -> Option<Ended> {
        match ev {
            SessionEvent::Link(LinkEvent::Telemetry(t)) => {
                let prev = self.last.replace(t);
                let step = self.tracker.sample(&t, Some(&self.plan), self.v_r_mm_s);
                if step.started {
                    *deadline = None;
                    self.say(format!(
                        "run started at {:.1},{:.1} mm",
                        t.pose.x_mm, t.pose.y_mm
                    ));
                } else if let Some(p) = prev.filter(|_| self.tracker.active().is_some()) {
                    self.travelled_mm +=
                        f64::from((t.pose.x_mm - p.pose.x_mm).hypot(t.pose.y_mm - p.pose.y_mm));
                }
                if let Some(run) = step.ended {
                    return Some(self.ended(Some(&run), RunEnd::Stopped));
                }
                if let Some(run) = self.tracker.active() {
                    let elapsed_s = run.elapsed_s(t.time_ms);
                    if elapsed_s >= self.next_line_s {
                        self.next_line_s = elapsed_s.floor() + 1.0;
                        let xte = step
                            .cross_track_error_mm
                            .map(|e| format!("cross-track {e:.1} mm"))
                            .unwrap_or_else(|| format!("{:?}", t.state).to_lowercase());
                        let line = format!(
                            "{elapsed_s:6.1} s  waypoint {}/{}  at {:.1},{:.1} mm  {:.0} mm travelled  {:.1} mm/s  {xte}",
                            (t.waypoint_index as usize + 1).min(self.plan.len()),
                            self.plan.len(),
                            t.pose.x_mm,
                            t.pose.y_mm,
                            self.travelled_mm,
                            t.v_mm_s,
                        );
                        self.say(line);
                    }
                }
            }
            SessionEvent::Link(LinkEvent::Event(e)) => match e {
                Event::WaypointReached { index } => self.say(format!(
                    "waypoint {}/{} reached",
                    index as usize + 1,
                    self.plan.len()
                )),
                Event::Fault(f) => {
                    self.fault = Some(f);
                    self.say(format!("robot fault: {}", fault_name(f)));
                }
                _ => {}
            },
            SessionEvent::Link(LinkEvent::Down(reason)) => {
                self.link_went(format!("link down ({reason:?})"), clock, deadline);
            }
            SessionEvent::DeviceLost { error, .. } => self.link_went(error, clock, deadline),
            // Said once while the device stays away, not at every retry.
            SessionEvent::DeviceUnavailable { error, .. }
                if !std::mem::replace(&mut self.device_away, true) =>
            {
                self.say(format!("{error}; retrying"));
            }
            SessionEvent::Link(LinkEvent::Up(info)) => {
                if info.boot_id != 0 && info.boot_id != self.boot_id {
                    self.boot_id = info.boot_id;
                    if let Some(run) = self.tracker.end(RunEnd::RobotRestarted) {
                        let mut ended = self.ended(Some(&run), RunEnd::RobotRestarted);
                        ended.why = Some("the robot restarted; its plan is gone".into());
                        return Some(ended);
                    }
                }
                if self.tracker.active().is_some() {
                    *deadline = None;
                }
                self.device_away = false;
                self.say("link back up".into());
            }
            SessionEvent::Notice(m) => self.say(m),
            _ => {}
        }
        None
    }

    /// The link or the device went: with `stop` the robot ends the run itself, soon.
    fn link_went(&mut self, what: String, clock: LinkClock, deadline: &mut Option<u64>) {
        self.tracker.link_lost();
        let then = match self.on_link_loss {
            OnLinkLoss::Stop => {
                // The robot stops itself once its timeout passes; the run is over
                // then, whether or not the link comes back to say so.
                if self.tracker.active().is_some() && deadline.is_none() {
                    *deadline = Some(clock.ms() + LINK_LOSS_GRACE_MS);
                }
                "the robot stops itself 1.5 s after the last frame it heard unless the link is back by then"
            }
            OnLinkLoss::Continue => "the robot drives on (--on-link-loss continue)",
        };
        self.say(format!("{what}; reconnecting; {then}"));
    }

    /// Ctrl-C: the robot is stopped first, then the run's end is read off its telemetry.
    async fn stop(&mut self, session: &mut Session, clock: LinkClock, sig: &str) -> Ended {
        let confirmed = request_stop(session, clock).await;
        self.say(format!("{sig}: {}", stop_said(confirmed)));
        let why = format!("interrupted by {sig}; {}", stop_said(confirmed));
        if confirmed {
            // The sample that shows the stop ends the run with the robot's own figures.
            let until = clock.instant_at(clock.ms() + STOP_PATIENCE_MS);
            let mut deadline = None;
            while let Ok(Some(ev)) =
                tokio::time::timeout_at(until.into(), session.events.recv()).await
            {
                if let Some(mut ended) = self.event(ev, clock, &mut deadline) {
                    ended.why = Some(why);
                    return ended;
                }
            }
        }
        self.end_now(RunEnd::Stopped, why)
    }

    /// Ends the run here, from outside the telemetry (or says it never started).
    fn end_now(&mut self, end: RunEnd, why: String) -> Ended {
        let run = self.tracker.end(end);
        let mut ended = self.ended(run.as_ref(), end);
        ended.why = Some(why);
        ended
    }

    fn ended(&self, run: Option<&Run<Vec<Waypoint>>>, end: RunEnd) -> Ended {
        let record = RunRecord::new(
            run,
            end,
            &self.plan,
            self.v_r_mm_s,
            self.last.as_ref(),
            self.fault,
        );
        let why = record.fault.map(str::to_string);
        Ended { record, why }
    }

    fn say(&self, line: String) {
        if self.talk {
            eprintln!("{line}");
        }
    }
}

/// Sends Stop at once, ahead of anything queued; whether the robot confirmed it in time.
async fn request_stop(session: &Session, clock: LinkClock) -> bool {
    let (reply, answer) = oneshot::channel();
    let sent = session
        .commands
        .send(SessionCommand::Request {
            msg: HostMsg::Stop,
            reply,
        })
        .await;
    if sent.is_err() {
        return false;
    }
    matches!(
        tokio::time::timeout(clock.wall(STOP_PATIENCE_MS), answer).await,
        Ok(Ok(Ok(())))
    )
}

fn stop_said(confirmed: bool) -> &'static str {
    if confirmed {
        "Stop sent and confirmed by the robot"
    } else {
        "Stop sent but not confirmed: a robot told to stop on link loss stops by itself 1.5 s after the last frame it heard"
    }
}

/// Ends the session as its `on_shutdown` says, waiting for that at most 2 s.
async fn leave(session: &Session) {
    let (done, left) = oneshot::channel();
    if session
        .commands
        .send(SessionCommand::Shutdown { done })
        .await
        .is_ok()
    {
        let _ = tokio::time::timeout(Duration::from_secs(2), left).await;
    }
}
