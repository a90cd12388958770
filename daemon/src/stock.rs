//! Robots on their stock firmware (Advanced Sercom), driven without flashing:
//! the paper's controller runs here in the daemon. Each cycle it sends the
//! wheel speeds and reads the 16-bit step counters in one binary packet,
//! integrates odometry from the steps (Eq 31, across the counters' wrap),
//! and computes the next speeds with the same tracker the firmware runs.
//!
//! The session speaks to the fleet exactly like a hilare-firmware session
//! (`SessionEvent`s in, `SessionCommand`s out), so the API, telemetry, MCAP,
//! runs and metrics are the same for both kinds of robot.

use std::time::{Duration, Instant};

use hilare_firmware_link::control::wheel_speeds;
use hilare_firmware_link::odometry::Odometry;
use hilare_firmware_link::stepgen::WheelSteps;
use hilare_firmware_link::tracker::Tracker;
use hilare_firmware_link::Geometry;
use hilare_protocol::asercom::{
    control_packet, parse_steps, StepUnwrapper, CONTROL_ANSWER_LEN, MAX_STEPS_PER_S,
};
use hilare_protocol::link::host::{DownReason, LinkEvent, RobotInfo};
use hilare_protocol::{
    ControllerParams, ErrorCode, Event, HostMsg, PlanInfo, Pose, RunState, Telemetry, Waypoint,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_serial::SerialPortBuilderExt;

use crate::link::UploadReport;
use crate::reconnect::{wait_refusing, Backoff, Waited};
use crate::session::{
    CommandError, Session, SessionCommand, SessionConfig, SessionEvent, ShutdownPolicy,
};

/// Control cycle of the host-side loop: one exchange per cycle.
pub const CYCLE: Duration = Duration::from_millis(20);

/// How long to wait for the robot's answer to one exchange.
const ANSWER_TIMEOUT: Duration = Duration::from_millis(300);

/// Exchanges that may go unanswered in a row before the link counts as down.
const MISSES: u32 = 5;

/// Most waypoints the daemon holds for a stock robot.
pub const PLAN_CAPACITY: u16 = 4096;

/// Starts a session for a stock-firmware robot on `cfg.device`.
pub fn spawn(cfg: SessionConfig, geometry: Geometry) -> Session {
    let (ctx, crx) = mpsc::channel(16);
    let (etx, erx) = mpsc::channel(1024);
    let task = tokio::spawn(run(cfg, geometry, crx, etx));
    Session::from_parts(ctx, erx, task)
}

struct Robot {
    geometry: Geometry,
    params: ControllerParams,
    odom: Odometry,
    tracker: Tracker,
    plan: Vec<Waypoint>,
    plan_info: Option<PlanInfo>,
    left: StepUnwrapper,
    right: StepUnwrapper,
    counts: (i64, i64),
    speeds: (i16, i16),
    telemetry_every: u32,
    cycle: u32,
    started: Instant,
}

impl Robot {
    fn new(geometry: Geometry) -> Self {
        Self {
            geometry,
            params: ControllerParams::PAPER,
            odom: Odometry::new(&geometry, Pose::default()),
            tracker: Tracker::new(),
            plan: Vec::new(),
            plan_info: None,
            left: StepUnwrapper::new(),
            right: StepUnwrapper::new(),
            counts: (0, 0),
            speeds: (0, 0),
            telemetry_every: 1,
            cycle: 0,
            started: Instant::now(),
        }
    }

    fn state(&self) -> RunState {
        if self.plan_info.is_none() {
            RunState::NoPlan
        } else {
            self.tracker.state()
        }
    }

    /// Applies the steps counted since the last answer, interleaving the two
    /// wheels so that odometry sees them move together, as they did.
    fn apply_steps(&mut self, raw: (i16, i16)) {
        let now = (self.left.update(raw.0), self.right.update(raw.1));
        let (dl, dr) = (now.0 - self.counts.0, now.1 - self.counts.1);
        self.counts = now;
        let n = dl.abs().max(dr.abs());
        let (mut done_l, mut done_r) = (0i64, 0i64);
        for k in 1..=n {
            let want_l = dl * k / n;
            let want_r = dr * k / n;
            let step = WheelSteps {
                left: (want_l - done_l) as i8,
                right: (want_r - done_r) as i8,
            };
            done_l = want_l;
            done_r = want_r;
            self.odom.apply(step);
        }
    }

    fn control(&mut self, events: &mut Vec<Event>) {
        let pose = self.odom.pose();
        let d = self
            .tracker
            .control(&pose, &self.plan, &self.params, &self.geometry, |e| {
                events.push(e)
            });
        if d.completed {
            if let Some(info) = self.plan_info {
                events.push(Event::PlanCompleted {
                    plan_id: info.plan_id,
                });
            }
        }
        self.speeds = if self.tracker.state() == RunState::Running {
            let (wr, wl) = wheel_speeds(d.v_mm_s, d.omega_rad_s, &self.geometry);
            let per_rad = 1.0 / self.geometry.step_rad();
            let max = MAX_STEPS_PER_S as f32;
            let to_steps = |w: f32| (w * per_rad).round().clamp(-max, max) as i16;
            (to_steps(wl), to_steps(wr))
        } else {
            (0, 0)
        };
    }

    fn telemetry(&mut self, dt_s: f32) -> Telemetry {
        // As the hilare firmware reports it: the velocity the wheels are
        // commanded to run at (steps counted over one 20 ms cycle alias by ±6 mm/s).
        let _ = self.odom.take_cycle_velocity(dt_s);
        let step = self.geometry.step_mm();
        let (l, r) = (self.speeds.0 as f32 * step, self.speeds.1 as f32 * step);
        let (v, w) = ((l + r) / 2.0, (r - l) / self.geometry.axle_mm);
        let (steps_left, steps_right) = self.odom.steps();
        Telemetry {
            time_ms: self.started.elapsed().as_millis() as u32,
            pose: self.odom.pose(),
            steps_left,
            steps_right,
            v_mm_s: v,
            omega_rad_s: w,
            waypoint_index: self.tracker.index(),
            state: self.state(),
        }
    }

    /// Carries out a request; the answer as the session reports it.
    fn request(&mut self, msg: HostMsg) -> Result<(), CommandError> {
        let refused = |e: ErrorCode| {
            Err(CommandError::Refused(format!(
                "the robot refused the request: {e}"
            )))
        };
        match msg {
            HostMsg::Start => {
                if self.plan_info.is_none() {
                    return refused(ErrorCode::NoPlan);
                }
                self.tracker.start(&self.odom.pose());
            }
            HostMsg::Stop => {
                self.tracker.stop();
                self.speeds = (0, 0);
            }
            HostMsg::Pause => {
                if !self.tracker.pause() {
                    return refused(ErrorCode::NotRunning);
                }
                self.speeds = (0, 0);
            }
            HostMsg::Resume => {
                if !self.tracker.resume() {
                    return refused(ErrorCode::NotRunning);
                }
            }
            HostMsg::SetPose(p) => {
                if !(hilare_protocol::coordinate_ok(p.x_mm)
                    && hilare_protocol::coordinate_ok(p.y_mm)
                    && p.theta_rad.is_finite())
                {
                    return refused(ErrorCode::BadPose);
                }
                self.odom.set_pose(p);
            }
            HostMsg::SetParams(p) => match p.validate() {
                Ok(()) => self.params = p,
                Err(e) => return refused(ErrorCode::InvalidParams(e)),
            },
            HostMsg::SetTelemetry { period_ms } => {
                self.telemetry_every = (period_ms as u32 / CYCLE.as_millis() as u32).max(1);
            }
            _ => {
                return Err(CommandError::Refused(
                    "not a request a stock robot carries out".into(),
                ))
            }
        }
        Ok(())
    }

    fn upload(
        &mut self,
        waypoints: Vec<Waypoint>,
        plan_id: u32,
        start: bool,
    ) -> Result<UploadReport, CommandError> {
        if waypoints.is_empty() || waypoints.len() > PLAN_CAPACITY as usize {
            return Err(CommandError::Refused(format!(
                "a plan must have 1 to {PLAN_CAPACITY} waypoints"
            )));
        }
        let info = PlanInfo {
            plan_id,
            count: waypoints.len() as u16,
            crc32: hilare_protocol::plan_crc32(&waypoints),
        };
        self.plan = waypoints;
        self.plan_info = Some(info);
        self.tracker.plan_loaded();
        self.speeds = (0, 0);
        if start {
            self.tracker.start(&self.odom.pose());
        }
        Ok(UploadReport {
            waypoints: self.plan.len(),
            outcome: "committed",
            plan_id,
            crc32: info.crc32,
            frames_sent: 0,
            bytes_sent: 0,
            retransmissions: 0,
            elapsed_s: 0.0,
            wire_time_s: 0.0,
        })
    }
}

async fn run(
    cfg: SessionConfig,
    geometry: Geometry,
    mut commands: mpsc::Receiver<SessionCommand>,
    events: mpsc::Sender<SessionEvent>,
) {
    // The plan and pose live here, so they survive a reconnect as they would on a robot.
    let mut robot = Robot::new(geometry);
    let mut backoff = Backoff::new(cfg.backoff_initial, cfg.backoff_max);
    loop {
        let port = tokio_serial::new(&cfg.device, cfg.link.baud).open_native_async();
        let mut port = match port {
            Ok(p) => p,
            Err(e) => {
                let _ = events
                    .send(SessionEvent::DeviceUnavailable {
                        error: format!("cannot open {}: {e}", cfg.device),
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
        let mut up = false;
        let mut misses = 0;
        let mut tick = tokio::time::interval(CYCLE);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last = Instant::now();
        let reason = loop {
            tokio::select! {
                _ = tick.tick() => {}
                c = commands.recv() => match c {
                    None => return,
                    Some(SessionCommand::Shutdown { done }) => {
                        if cfg.on_shutdown == ShutdownPolicy::Stop {
                            let _ = port.write_all(&control_packet(0, 0)).await;
                        }
                        let _ = done.send(());
                        return;
                    }
                    Some(c) => { handle(&mut robot, c); continue; }
                },
            }
            let packet = control_packet(robot.speeds.0, robot.speeds.1);
            if let Err(e) = port.write_all(&packet).await {
                break format!("write failed: {e}");
            }
            let mut answer = [0u8; CONTROL_ANSWER_LEN];
            match tokio::time::timeout(ANSWER_TIMEOUT, port.read_exact(&mut answer)).await {
                Ok(Ok(_)) => misses = 0,
                Ok(Err(e)) => break format!("read failed: {e}"),
                Err(_) => {
                    misses += 1;
                    if misses >= MISSES {
                        break "the robot stopped answering Advanced Sercom".to_string();
                    }
                    continue;
                }
            }
            if !up {
                up = true;
                backoff.reset();
                let info = RobotInfo {
                    firmware_id: heapless::String::try_from("stock Advanced Sercom")
                        .unwrap_or_default(),
                    plan_capacity: PLAN_CAPACITY,
                    max_frame_len: 0,
                    window: 1,
                    boot_id: 0,
                    plan: robot.plan_info,
                };
                let _ = events.send(SessionEvent::Link(LinkEvent::Up(info))).await;
            }
            robot.apply_steps(parse_steps(&answer));
            let mut evs = Vec::new();
            robot.control(&mut evs);
            for e in evs {
                let _ = events.try_send(SessionEvent::Link(LinkEvent::Event(e)));
            }
            robot.cycle += 1;
            if robot.cycle % robot.telemetry_every == 0 {
                let dt = last.elapsed().as_secs_f32().max(1e-3);
                last = Instant::now();
                let t = robot.telemetry(dt);
                let _ = events.try_send(SessionEvent::Link(LinkEvent::Telemetry(t)));
            }
        };
        robot.speeds = (0, 0);
        if up {
            let _ = events
                .send(SessionEvent::Link(LinkEvent::Down(DownReason::Silent)))
                .await;
        }
        let _ = events
            .send(SessionEvent::DeviceLost {
                error: reason,
                retry_in: backoff.peek(),
            })
            .await;
        drop(port);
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

fn handle(robot: &mut Robot, c: SessionCommand) {
    match c {
        SessionCommand::Upload {
            waypoints,
            plan_id,
            start,
            progress,
            reply,
        } => {
            let total = waypoints.len();
            let r = robot.upload(waypoints, plan_id, start);
            if r.is_ok() {
                let _ = progress.send((total, total));
            }
            let _ = reply.send(r);
        }
        SessionCommand::Request { msg, reply } => {
            let _ = reply.send(robot.request(msg));
        }
        SessionCommand::Shutdown { done } => {
            let _ = done.send(());
        }
    }
}
