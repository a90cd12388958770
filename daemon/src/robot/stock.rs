//! Robots on their stock firmware (Advanced Sercom), driven without flashing:
//! the paper's controller runs here in the daemon. Each cycle sends the
//! wheel speeds and reads the 16-bit step counters in one binary packet,
//! one exchange ahead of the answers, integrates odometry from the steps
//! (Eq 31) and computes the next speeds with the tracker the firmware runs.
//!
//! The stock firmware has no timeout and no framing: one lost or corrupted
//! byte can leave it reading binary packets as a text line, deaf, driving at
//! its last speeds. So the driver resynchronises (see
//! [`hilare_protocol::asercom::resync_sequence`]: zeros, CR, text `S`) at
//! open, after any missed or implausible answer, on Stop, and before it lets
//! go of the robot, then reads the 32-bit counters as text and carries on
//! from the last good reading without losing a step.
//!
//! [`Driver`] is that logic without I/O and without a clock (time comes in
//! as a parameter), so it runs against the emulated stock robot in virtual
//! time ([`VirtualRig`]); [`spawn`] puts it behind a serial port. The session
//! speaks to the fleet exactly like a hilare-firmware session, so the API,
//! telemetry, MCAP, runs and metrics are the same for both kinds of robot.

use std::collections::VecDeque;
use std::time::Duration;

use hilare_firmware_link::sim::asercom::{Impairments, StockRobot};
use hilare_firmware_link::sim::SimConfig;
use hilare_firmware_link::{Drive, Geometry, RobotCore};
use hilare_protocol::asercom::{
    control_packet, parse_steps, parse_text_steps, resync_sequence, CONTROL_ANSWER_LEN,
    HW_VERSION_LINE, MAX_STEPS_PER_S, SET_SPEED, STOP_ANSWER,
};
use hilare_protocol::link::host::{DownReason, LinkEvent, RobotInfo};
use hilare_protocol::{ErrorCode, Event, HostMsg, Pose, RunState, Telemetry, Waypoint};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_serial::{SerialPort, SerialPortBuilderExt};

use crate::robot::clock::LinkClock;
use crate::robot::link::UploadReport;
use crate::robot::reconnect::{wait_refusing, Backoff, Waited};
use crate::robot::session::{
    CommandError, LinkLossPolicy, Outbox, Session, SessionCommand, SessionConfig, SessionEvent,
    ShutdownPolicy,
};

/// Control cycle of the host-side loop, ms: one exchange per cycle.
pub(crate) const CYCLE_MS: u64 = 20;

/// Exchanges in flight at most: one ahead of the answer being waited for,
/// so a round trip of up to two cycles keeps the 20 ms period.
pub const PIPELINE_DEPTH: usize = 2;

/// An exchange unanswered this long after it was sent is missed.
const ANSWER_TIMEOUT_MS: u64 = 250;

/// A resynchronisation unanswered this long is sent again (longer than
/// the radio stalls seen, so a stalled answer is not taken for a lost one).
const RESYNC_TIMEOUT_MS: u64 = 600;

/// No good answer for this long: the link counts as lost. The robot itself
/// was stopped by the first resynchronisation that got through; this only
/// decides when the run is given up.
const LINK_LOSS_MS: u64 = 2000;

/// Steps a counter may move beyond what 1100 steps/s allow, for rounding
/// and the firmware's microstep counting.
const STEP_MARGIN: i64 = 4;

/// How long a shutdown keeps stopping the robot until it confirms the stop.
const SHUTDOWN_WAIT: Duration = Duration::from_secs(1);

/// How often a shutdown sends its stop again while unanswered.
const SHUTDOWN_RESEND: Duration = Duration::from_millis(100);

/// A write that takes longer than this means the device is stuck.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);

/// Most waypoints the daemon holds for a stock robot.
pub(crate) const PLAN_CAPACITY: u16 = 4096;

/// Largest step count a wheel can make in `dt_ms`, with the margin.
fn max_steps(dt_ms: u64) -> i64 {
    MAX_STEPS_PER_S as i64 * dt_ms as i64 / 1000 + STEP_MARGIN
}

/// Starts a session for a stock-firmware robot on `cfg.device`.
pub fn spawn(cfg: SessionConfig, geometry: Geometry) -> Session {
    let (ctx, crx) = mpsc::channel(16);
    let (etx, erx) = mpsc::channel(1024);
    let task = tokio::spawn(run(cfg, geometry, crx, etx));
    Session::from_parts(ctx, erx, task)
}

/// The plan, tracker and odometry of one stock robot: the [`RobotCore`] a
/// hilare robot runs on board, run here, with the cycle count that paces
/// its telemetry.
struct Robot {
    core: Box<RobotCore<{ PLAN_CAPACITY as usize }>>,
    cycle: u32,
}

impl Robot {
    fn new(geometry: Geometry) -> Self {
        Self {
            core: Box::new(RobotCore::new(geometry)),
            cycle: 0,
        }
    }

    /// Wheel speeds the core wants now (left, right), steps/s.
    fn speeds(&self) -> (i16, i16) {
        match self.core.drive() {
            Drive::Halt => (0, 0),
            Drive::Wheels {
                right_rad_s,
                left_rad_s,
            } => {
                let per_rad = 1.0 / self.core.geometry().step_rad();
                let max = MAX_STEPS_PER_S as f32;
                let to_steps = |w: f32| (w * per_rad).round().clamp(-max, max) as i16;
                (to_steps(left_rad_s), to_steps(right_rad_s))
            }
        }
    }

    /// Whether this control cycle sends telemetry, at the period the host asked for.
    fn telemetry_due(&mut self) -> bool {
        self.cycle = self.cycle.wrapping_add(1);
        let period = self.core.telemetry_period_ms() as u32;
        period > 0 && self.cycle % (period / CYCLE_MS as u32).max(1) == 0
    }

    fn telemetry(&mut self, now_ms: u64) -> Telemetry {
        // Only to reset the cycle's sums; the velocity sent is, as the hilare
        // firmware reports it, the one the wheels are commanded to run at
        // (steps counted over one 20 ms cycle alias by ±6 mm/s).
        let _ = self.core.take_cycle_velocity(CYCLE_MS as f32 / 1000.0);
        let g = self.core.geometry();
        let step = g.step_mm();
        let (l, r) = self.speeds();
        let (l, r) = (l as f32 * step, r as f32 * step);
        let (v, w) = ((l + r) / 2.0, (r - l) / g.axle_mm);
        let (steps_left, steps_right) = self.core.odometry().steps();
        Telemetry {
            time_ms: now_ms as u32,
            pose: self.core.pose(),
            steps_left,
            steps_right,
            v_mm_s: v,
            omega_rad_s: w,
            waypoint_index: self.core.tracker().index(),
            state: self.core.state(),
        }
    }

    /// Carries out a request; the answer as the session reports it.
    ///
    /// What a request means is the core's; the driver only adds that a run
    /// cannot start or resume while the robot is out of reach.
    fn request(&mut self, msg: HostMsg, link_up: bool) -> Result<(), CommandError> {
        let away = |what: &str| {
            Err(CommandError::NotConnected(format!(
                "the robot is not connected; it would {what} when it comes back"
            )))
        };
        match msg {
            HostMsg::Start if self.core.plan_info().is_some() && !link_up => {
                return away("start driving")
            }
            HostMsg::Resume if self.core.state() == RunState::Paused && !link_up => {
                return away("start driving")
            }
            // Plans come whole, in an upload; the rest is the link's.
            HostMsg::PlanBegin { .. }
            | HostMsg::PlanChunk { .. }
            | HostMsg::PlanCommit { .. }
            | HostMsg::Hello { .. }
            | HostMsg::Ping { .. }
            | HostMsg::AckOnly => {
                return Err(CommandError::Refused(
                    "not a request a stock robot carries out".into(),
                ))
            }
            _ => {}
        }
        match self.core.handle(&msg) {
            Some(Ok(())) => Ok(()),
            Some(Err(e)) => Err(refused(e)),
            None => Err(CommandError::Refused(
                "not a request a stock robot carries out".into(),
            )),
        }
    }

    fn upload(
        &mut self,
        waypoints: Vec<Waypoint>,
        plan_id: u32,
        start: bool,
        link_up: bool,
    ) -> Result<UploadReport, CommandError> {
        if start && !link_up {
            return Err(CommandError::NotConnected(
                "the robot is not connected; a plan cannot start now".into(),
            ));
        }
        let info = self
            .core
            .store_plan(plan_id, &waypoints, start)
            .map_err(refused)?;
        Ok(UploadReport {
            waypoints: waypoints.len(),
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

/// A refusal as the session reports it.
fn refused(e: ErrorCode) -> CommandError {
    CommandError::Refused(format!("the robot refused the request: {e}"))
}

/// What the driver is doing with the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// No device open.
    Closed,
    /// The resynchronisation went out at `sent_ms`; waiting for `s\r\n`,
    /// the version lines if `identify`, and the text counters.
    Resync { sent_ms: u64, identify: bool },
    /// Control exchanges, pipelined.
    Running,
    /// Told to let go of the robot: the stop went out, waiting for its `s\r\n`.
    ShuttingDown,
}

/// Counters of what the driver went through.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct DriverStats {
    /// Control exchanges answered and applied.
    pub exchanges: u64,
    /// Exchanges unanswered in time.
    pub missed: u64,
    /// Answers rejected as implausible (loss of sync).
    pub implausible: u64,
    /// Resynchronisations completed.
    pub resyncs: u64,
    /// Times odometry had to start from a new baseline.
    pub new_baselines: u64,
    /// Times the link was declared lost.
    pub link_losses: u64,
}

/// The stock-robot driver without I/O: bytes and time in, bytes and events out.
pub struct Driver {
    robot: Robot,
    phase: Phase,
    on_link_loss: LinkLossPolicy,
    depth: usize,
    inbox: Vec<u8>,
    outbox: Vec<u8>,
    /// Send times of the exchanges whose answers are due, oldest first.
    in_flight: VecDeque<u64>,
    next_send_ms: u64,
    /// The 32-bit counters at the last good reading.
    counts: Option<(i64, i64)>,
    /// When the request of the last good reading went out: the counters
    /// were read after that.
    good_sent_ms: u64,
    /// When the last good answer came.
    last_good_ms: u64,
    up: bool,
    lost: bool,
    firmware_id: heapless::String<24>,
    events: Vec<SessionEvent>,
    stats: DriverStats,
}

impl Driver {
    /// A driver with no device yet, keeping `depth` exchanges in flight (1: stop-and-wait).
    pub fn new(geometry: Geometry, on_link_loss: LinkLossPolicy, depth: usize) -> Self {
        Self {
            robot: Robot::new(geometry),
            phase: Phase::Closed,
            on_link_loss,
            depth: depth.max(1),
            inbox: Vec::new(),
            outbox: Vec::new(),
            in_flight: VecDeque::new(),
            next_send_ms: 0,
            counts: None,
            good_sent_ms: 0,
            last_good_ms: 0,
            up: false,
            lost: false,
            firmware_id: heapless::String::new(),
            events: Vec::new(),
            stats: DriverStats::default(),
        }
    }

    /// Whether the link is up (the robot identified and answering).
    pub fn is_up(&self) -> bool {
        self.up
    }

    /// What the driver went through.
    pub fn stats(&self) -> DriverStats {
        self.stats
    }

    /// The odometry pose.
    pub fn pose(&self) -> Pose {
        self.robot.core.pose()
    }

    /// Run state of the plan.
    #[cfg(test)]
    pub fn run_state(&self) -> RunState {
        self.robot.core.state()
    }

    /// The segment being tracked, for cross-track errors.
    pub fn segment(&self) -> (Waypoint, Waypoint) {
        self.robot.core.segment()
    }

    /// Wheel speeds the controller wants now (left, right), steps/s.
    pub fn commanded(&self) -> (i16, i16) {
        self.robot.speeds()
    }

    /// Bytes to write to the robot now.
    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.outbox)
    }

    /// What happened since the last call, for the fleet.
    pub fn take_events(&mut self) -> Vec<SessionEvent> {
        std::mem::take(&mut self.events)
    }

    /// The device was opened (again): drop what came before, resynchronise
    /// and identify the firmware before announcing the link up.
    pub fn open(&mut self, now_ms: u64) {
        self.inbox.clear();
        self.in_flight.clear();
        // A fresh start of the loss clock: the device just came.
        self.last_good_ms = now_ms;
        self.start_resync(now_ms, true);
    }

    /// The device went away.
    pub fn device_lost(&mut self, now_ms: u64) {
        self.phase = Phase::Closed;
        self.in_flight.clear();
        self.inbox.clear();
        self.lose_link(now_ms);
    }

    /// When [`Driver::poll`] wants to run next, ms.
    pub fn next_deadline_ms(&self) -> u64 {
        let loss = if self.lost || self.phase == Phase::Closed {
            u64::MAX
        } else {
            self.last_good_ms + LINK_LOSS_MS
        };
        let own = match self.phase {
            Phase::Closed | Phase::ShuttingDown => u64::MAX,
            Phase::Resync { sent_ms, .. } => sent_ms + RESYNC_TIMEOUT_MS,
            Phase::Running => {
                let miss = self
                    .in_flight
                    .front()
                    .map_or(u64::MAX, |s| s + ANSWER_TIMEOUT_MS);
                let send = if self.in_flight.len() < self.depth {
                    self.next_send_ms
                } else {
                    u64::MAX
                };
                miss.min(send)
            }
        };
        own.min(loss)
    }

    /// Runs the timers: misses, resends, the link-loss clock, the next exchange.
    pub fn poll(&mut self, now_ms: u64) {
        if !self.lost && self.phase != Phase::Closed && now_ms >= self.last_good_ms + LINK_LOSS_MS {
            self.lose_link(now_ms);
        }
        match self.phase {
            Phase::Resync { sent_ms, identify } if now_ms >= sent_ms + RESYNC_TIMEOUT_MS => {
                // Keep at it: every attempt ends in `S`, so the robot stops
                // as soon as bytes get through.
                self.start_resync(now_ms, identify);
            }
            Phase::Running => {
                if self
                    .in_flight
                    .front()
                    .is_some_and(|s| now_ms >= s + ANSWER_TIMEOUT_MS)
                {
                    self.stats.missed += 1;
                    self.start_resync(now_ms, false);
                } else {
                    self.send_due(now_ms);
                }
            }
            _ => {}
        }
    }

    /// Bytes from the robot.
    pub fn received(&mut self, bytes: &[u8], now_ms: u64) {
        self.inbox.extend_from_slice(bytes);
        match self.phase {
            Phase::Closed => self.inbox.clear(),
            Phase::Resync { sent_ms, identify } => self.resync_answer(sent_ms, identify, now_ms),
            Phase::Running => self.control_answers(now_ms),
            Phase::ShuttingDown => {}
        }
    }

    /// Carries out a command from the fleet (a shutdown is the I/O loop's).
    pub fn command(&mut self, c: SessionCommand, now_ms: u64) {
        match c {
            SessionCommand::Upload {
                waypoints,
                plan_id,
                start,
                params,
                progress,
                reply,
            } => {
                if let Some(p) = params {
                    if let Err(e) = self.robot.request(HostMsg::SetParams(p), self.up) {
                        let _ = reply.send(Err(e));
                        return;
                    }
                }
                let total = waypoints.len();
                let r = self.robot.upload(waypoints, plan_id, start, self.up);
                if r.is_ok() {
                    let _ = progress.send((total, total));
                }
                let _ = reply.send(r);
                self.send_due(now_ms);
            }
            SessionCommand::Request { msg, reply } => {
                let stops = matches!(msg, HostMsg::Stop | HostMsg::Pause);
                let r = self.robot.request(msg, self.up);
                if stops && r.is_ok() {
                    self.stop_now(now_ms);
                }
                let _ = reply.send(r);
            }
            SessionCommand::Shutdown { done } => {
                let _ = done.send(());
            }
        }
    }

    /// The daemon lets go of the robot: a stop that works in every firmware
    /// state goes out; [`Driver::stop_confirmed`] tells when it was answered.
    pub fn shutdown(&mut self) {
        let _ = self.robot.core.handle(&HostMsg::Stop);
        if self.phase != Phase::Closed {
            self.outbox.extend_from_slice(&[SET_SPEED, 0, 0, 0, 0, 0]);
            self.outbox.extend_from_slice(&resync_sequence());
            self.inbox.clear();
            self.phase = Phase::ShuttingDown;
        }
    }

    /// Whether the robot answered the shutdown's stop.
    pub fn stop_confirmed(&self) -> bool {
        self.phase == Phase::ShuttingDown && find_last(&self.inbox, STOP_ANSWER).is_some()
    }

    /// Speeds 0 at once, in binary for a robot in step with us, then the
    /// whole resynchronisation for one that is not.
    fn stop_now(&mut self, now_ms: u64) {
        if matches!(self.phase, Phase::Running | Phase::Resync { .. }) {
            self.outbox.extend_from_slice(&[SET_SPEED, 0, 0, 0, 0, 0]);
            let identify = matches!(self.phase, Phase::Resync { identify: true, .. });
            self.start_resync(now_ms, identify);
        }
    }

    fn start_resync(&mut self, now_ms: u64, identify: bool) {
        self.in_flight.clear();
        self.inbox.clear();
        self.outbox.extend_from_slice(&resync_sequence());
        if identify {
            self.outbox.extend_from_slice(b"V\r");
        }
        // Twice: `S` has stopped the wheels, so two good readings are equal,
        // and a reading with a lost or flipped byte shows.
        self.outbox.extend_from_slice(b"Q\rQ\r");
        self.phase = Phase::Resync {
            sent_ms: now_ms,
            identify,
        };
    }

    fn lose_link(&mut self, _now_ms: u64) {
        if self.lost {
            return;
        }
        self.lost = true;
        self.stats.link_losses += 1;
        if self.up {
            self.up = false;
            self.events
                .push(SessionEvent::Link(LinkEvent::Down(DownReason::Silent)));
        }
        if self.on_link_loss == LinkLossPolicy::Stop {
            let events = &mut self.events;
            self.robot
                .core
                .link_lost(|e| events.push(SessionEvent::Link(LinkEvent::Event(e))));
        }
    }

    /// Looks for the end of a resynchronisation's answer. Everything before
    /// the last `s\r\n` is what the firmware made of the bytes it was stuck
    /// on (nothing after our `S` can contain `s\r\n`).
    fn resync_answer(&mut self, sent_ms: u64, identify: bool, now_ms: u64) {
        let Some(at) = find_last(&self.inbox, STOP_ANSWER) else {
            return;
        };
        let tail = &self.inbox[at + STOP_ANSWER.len()..];
        let want = if identify { 4 } else { 2 };
        let lines: Vec<&[u8]> = tail.split_inclusive(|&b| b == b'\n').collect();
        let complete: Vec<&[u8]> = lines
            .iter()
            .filter(|l| l.ends_with(b"\r\n"))
            .map(|l| &l[..l.len() - 2])
            .collect();
        if complete.len() < want {
            return;
        }
        let garbage = &self.inbox[..at];
        let reset = counters_were_set(garbage);
        let id = identify.then(|| complete[0]);
        let hw_ok = !identify || complete[1] == &HW_VERSION_LINE[..HW_VERSION_LINE.len() - 2];
        let version_ok = id.is_none_or(|v| v.starts_with(b"v,"));
        let q = parse_text_steps(complete[want - 1])
            .filter(|q| parse_text_steps(complete[want - 2]) == Some(*q));
        let (Some((l, r)), true, true) = (q, hw_ok, version_ok) else {
            // A corrupted answer: try again at once.
            self.start_resync(now_ms, identify);
            return;
        };
        if let Some(v) = id {
            let text = String::from_utf8_lossy(&v[2..]);
            self.firmware_id.clear();
            for c in text.chars() {
                if self.firmware_id.push(c).is_err() {
                    break;
                }
            }
        }
        let now = (l as i64, r as i64);
        if let Some(last) = self.counts {
            let (dl, dr) = (now.0 - last.0, now.1 - last.1);
            let bound = max_steps(now_ms.saturating_sub(self.good_sent_ms));
            if reset || dl.abs() > bound || dr.abs() > bound {
                self.stats.new_baselines += 1;
                let why = if reset {
                    "a garbled line set the robot's step counters".to_string()
                } else {
                    format!(
                        "the step counters moved {dl}, {dr} steps in {} ms, more than the motors can",
                        now_ms.saturating_sub(self.good_sent_ms)
                    )
                };
                self.events.push(SessionEvent::Notice(format!(
                    "odometry starts from a new baseline: {why}; the pose may be off by what the robot did meanwhile"
                )));
            } else {
                self.robot.core.apply_counted_steps(dl as i32, dr as i32);
            }
        }
        self.counts = Some(now);
        self.good_sent_ms = sent_ms;
        self.last_good_ms = now_ms;
        self.stats.resyncs += 1;
        self.inbox.clear();
        self.phase = Phase::Running;
        self.next_send_ms = now_ms;
        if !self.up {
            self.up = true;
            self.lost = false;
            let info = RobotInfo {
                firmware_id: self.firmware_id.clone(),
                plan_capacity: PLAN_CAPACITY,
                max_frame_len: 0,
                window: self.depth as u8,
                boot_id: 0,
                plan: self.robot.core.plan_info(),
            };
            self.events.push(SessionEvent::Link(LinkEvent::Up(info)));
        }
        self.lost = false;
        // `S` stopped the wheels; the next exchange gives them the current speeds.
        self.send_due(now_ms);
    }

    fn control_answers(&mut self, now_ms: u64) {
        while !self.in_flight.is_empty() && self.inbox.len() >= CONTROL_ANSWER_LEN {
            let a: [u8; CONTROL_ANSWER_LEN] =
                [self.inbox[0], self.inbox[1], self.inbox[2], self.inbox[3]];
            self.inbox.drain(..CONTROL_ANSWER_LEN);
            let sent_ms = self.in_flight.pop_front().unwrap_or(now_ms);
            let Some(last) = self.counts else {
                self.start_resync(now_ms, false);
                return;
            };
            let (l, r) = parse_steps(&a);
            let dl = l.wrapping_sub(last.0 as i16) as i64;
            let dr = r.wrapping_sub(last.1 as i16) as i64;
            let bound = max_steps(now_ms.saturating_sub(self.good_sent_ms));
            if dl.abs() > bound || dr.abs() > bound {
                // Bytes out of step with the answers we expect: not odometry.
                self.stats.implausible += 1;
                self.start_resync(now_ms, false);
                return;
            }
            self.counts = Some((last.0 + dl, last.1 + dr));
            self.good_sent_ms = sent_ms;
            self.last_good_ms = now_ms;
            self.stats.exchanges += 1;
            self.robot.core.apply_counted_steps(dl as i32, dr as i32);
            let events = &mut self.events;
            self.robot
                .core
                .control(|e| events.push(SessionEvent::Link(LinkEvent::Event(e))));
            if self.robot.telemetry_due() {
                let t = self.robot.telemetry(now_ms);
                self.events
                    .push(SessionEvent::Link(LinkEvent::Telemetry(t)));
            }
        }
        if self.in_flight.is_empty() && !self.inbox.is_empty() {
            // More bytes than we asked for: out of step.
            self.stats.implausible += 1;
            self.start_resync(now_ms, false);
            return;
        }
        self.send_due(now_ms);
    }

    fn send_due(&mut self, now_ms: u64) {
        if self.phase != Phase::Running
            || self.in_flight.len() >= self.depth
            || now_ms < self.next_send_ms
        {
            return;
        }
        let (l, r) = self.robot.speeds();
        self.outbox.extend_from_slice(&control_packet(l, r));
        self.in_flight.push_back(now_ms);
        self.next_send_ms = (self.next_send_ms + CYCLE_MS).max(now_ms + CYCLE_MS / 2);
    }
}

/// Where `needle` last occurs in `hay`.
fn find_last(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).rposition(|w| w == needle)
}

/// Whether the firmware's answers show the counters were set: a text `P`
/// line (answered `p\r\n` at the start of a line) or a restart (the banner).
fn counters_were_set(answers: &[u8]) -> bool {
    let p = answers
        .windows(3)
        .enumerate()
        .any(|(i, w)| w == b"p\r\n" && (i == 0 || !answers[i - 1].is_ascii_alphanumeric()));
    p || answers.windows(7).any(|w| w == b"WELCOME")
}

/// How the I/O loop left a device.
enum Served {
    /// Nobody can send commands any more.
    Closed,
    /// Shut down as told; the session ends.
    Shutdown,
    /// The device failed.
    DeviceError(String),
}

async fn run(
    cfg: SessionConfig,
    geometry: Geometry,
    mut commands: mpsc::Receiver<SessionCommand>,
    events: mpsc::Sender<SessionEvent>,
) {
    let mut events = Outbox::new(events);
    // The plan, pose and counters live here, so they survive a reconnect.
    let mut driver = Driver::new(geometry, cfg.on_link_loss, PIPELINE_DEPTH);
    let clock = LinkClock::start(cfg.time_scale);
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
        // The banner and whatever else came before us.
        let _ = port.clear(tokio_serial::ClearBuffer::Input);
        driver.open(ms_since(clock));
        let served = serve(
            &mut port,
            &mut driver,
            &mut commands,
            &mut events,
            &mut backoff,
            &cfg,
            clock,
        )
        .await;
        let error = match served {
            Served::Closed | Served::Shutdown => return,
            Served::DeviceError(e) => e,
        };
        driver.device_lost(ms_since(clock));
        forward(&mut driver, &mut events, &mut backoff);
        let _ = events
            .send(SessionEvent::DeviceLost {
                error,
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

fn ms_since(clock: LinkClock) -> u64 {
    clock.ms()
}

/// Passes the driver's events on without waiting: telemetry may be dropped
/// if nobody reads, the rest waits in the outbox (a fault must reach the run
/// record) while the control loop, and any Stop, goes on.
fn forward(driver: &mut Driver, events: &mut Outbox, backoff: &mut Backoff) {
    for ev in driver.take_events() {
        if matches!(ev, SessionEvent::Link(LinkEvent::Up(_))) {
            backoff.reset();
        }
        events.push(ev);
    }
}

async fn write_out(
    port: &mut tokio_serial::SerialStream,
    driver: &mut Driver,
) -> Result<(), String> {
    let out = driver.take_output();
    if out.is_empty() {
        return Ok(());
    }
    match tokio::time::timeout(WRITE_TIMEOUT, port.write_all(&out)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(format!("write failed: {e}")),
        Err(_) => Err("the device took no bytes for 500 ms".into()),
    }
}

async fn serve(
    port: &mut tokio_serial::SerialStream,
    driver: &mut Driver,
    commands: &mut mpsc::Receiver<SessionCommand>,
    events: &mut Outbox,
    backoff: &mut Backoff,
    cfg: &SessionConfig,
    clock: LinkClock,
) -> Served {
    let mut buf = [0u8; 512];
    loop {
        if let Err(e) = write_out(port, driver).await {
            return Served::DeviceError(e);
        }
        forward(driver, events, backoff);
        let deadline = driver.next_deadline_ms();
        let wake = clock.instant_at(deadline.min(ms_since(clock) + 1000));
        tokio::select! {
            // Commands first: a Stop must not wait behind bytes or timers.
            biased;
            c = commands.recv() => match c {
                // Nobody can command the robot any more: as a shutdown.
                None => {
                    if cfg.on_shutdown == ShutdownPolicy::Stop {
                        shutdown(port, driver, &mut buf).await;
                    }
                    return Served::Closed;
                }
                Some(SessionCommand::Shutdown { done }) => {
                    if cfg.on_shutdown == ShutdownPolicy::Stop {
                        shutdown(port, driver, &mut buf).await;
                    }
                    let _ = done.send(());
                    return Served::Shutdown;
                }
                Some(c) => driver.command(c, ms_since(clock)),
            },
            r = port.read(&mut buf) => match r {
                Ok(0) => return Served::DeviceError("the device closed".into()),
                Ok(n) => driver.received(&buf[..n], ms_since(clock)),
                Err(e) => return Served::DeviceError(format!("read failed: {e}")),
            },
            _ = events.room() => events.flush(),
            _ = tokio::time::sleep_until(wake.into()) => driver.poll(ms_since(clock)),
        }
    }
}

/// Sends the stop that works in every firmware state, again every 100 ms
/// (a lost byte of it would leave the robot driving), until it is answered
/// or [`SHUTDOWN_WAIT`] has passed.
async fn shutdown(port: &mut tokio_serial::SerialStream, driver: &mut Driver, buf: &mut [u8]) {
    let until = tokio::time::Instant::now() + SHUTDOWN_WAIT;
    while tokio::time::Instant::now() < until {
        driver.shutdown();
        if write_out(port, driver).await.is_err() {
            return;
        }
        let again = (tokio::time::Instant::now() + SHUTDOWN_RESEND).min(until);
        while !driver.stop_confirmed() {
            match tokio::time::timeout_at(again, port.read(buf)).await {
                Ok(Ok(n)) if n > 0 => driver.received(&buf[..n], 0),
                Ok(_) => return,
                Err(_) => break,
            }
        }
        if driver.stop_confirmed() {
            return;
        }
    }
    tracing::warn!("the stock robot did not confirm its stop before the daemon let go of it; it may still be moving");
}

/// One direction of the virtual wire: 10 bits a byte at the baud rate, then a fixed latency.
struct Wire {
    byte_us: u64,
    latency_us: u64,
    busy_until_us: u64,
    in_transit: VecDeque<(u64, u8)>,
}

impl Wire {
    fn new(baud: u32, latency_us: u64) -> Self {
        Self {
            byte_us: 10_000_000 / baud.max(1) as u64,
            latency_us,
            busy_until_us: 0,
            in_transit: VecDeque::new(),
        }
    }

    fn send(&mut self, now_us: u64, bytes: &[u8]) {
        for &b in bytes {
            let done = self.busy_until_us.max(now_us) + self.byte_us;
            self.busy_until_us = done;
            self.in_transit.push_back((done + self.latency_us, b));
        }
    }

    fn recv(&mut self, now_us: u64) -> Vec<u8> {
        let mut out = Vec::new();
        while let Some(&(t, b)) = self.in_transit.front() {
            if t > now_us {
                break;
            }
            out.push(b);
            self.in_transit.pop_front();
        }
        out
    }
}

/// The driver wired to an emulated stock robot at 115200 baud, in virtual
/// time (1 ms a step): for tests and `hilare bench stock`.
pub struct VirtualRig {
    /// The driver.
    pub driver: Driver,
    /// The emulated robot.
    pub robot: StockRobot,
    up: Wire,
    down: Wire,
    now_ms: u64,
    outage: bool,
    /// Every event the driver reported, in order.
    pub events: Vec<SessionEvent>,
}

impl VirtualRig {
    /// A robot just switched on behind `imp`, `rtt_ms` of round trip, the driver opening it.
    pub fn new(
        geometry: Geometry,
        sim: &SimConfig,
        imp: Impairments,
        rtt_ms: u32,
        depth: usize,
        on_link_loss: LinkLossPolicy,
    ) -> Self {
        let one_way_us = rtt_ms as u64 * 500;
        let mut rig = Self {
            driver: Driver::new(geometry, on_link_loss, depth),
            robot: StockRobot::with_impairments(sim, imp),
            up: Wire::new(115_200, one_way_us),
            down: Wire::new(115_200, one_way_us),
            now_ms: 0,
            outage: false,
            events: Vec::new(),
        };
        rig.driver.open(0);
        rig.flush();
        rig
    }

    /// Virtual time, ms.
    pub fn now_ms(&self) -> u64 {
        self.now_ms
    }

    /// While set, every byte is lost both ways (the robot out of range).
    #[cfg(test)]
    pub fn set_outage(&mut self, on: bool) {
        self.outage = on;
    }

    /// Bytes that reach the robot after what the driver has sent so far.
    #[cfg(test)]
    pub fn inject_to_robot(&mut self, bytes: &[u8]) {
        self.up.send(self.now_ms * 1000, bytes);
    }

    fn flush(&mut self) {
        let out = self.driver.take_output();
        self.up.send(self.now_ms * 1000, &out);
        self.events.extend(self.driver.take_events());
    }

    /// Advances one millisecond.
    pub fn step_ms(&mut self) {
        self.now_ms += 1;
        let now_us = self.now_ms * 1000;
        let to_robot = self.up.recv(now_us);
        if !self.outage {
            self.robot.host_send(&to_robot);
        }
        self.robot.step_ms();
        let from_robot = self.robot.host_take();
        if !self.outage {
            self.down.send(now_us, &from_robot);
        }
        let to_host = self.down.recv(now_us);
        if !to_host.is_empty() {
            self.driver.received(&to_host, self.now_ms);
        }
        if self.now_ms >= self.driver.next_deadline_ms() {
            self.driver.poll(self.now_ms);
        }
        self.flush();
    }

    /// Steps until `done` or `max_ms` more have passed; whether `done` held.
    pub fn run_until(&mut self, max_ms: u64, mut done: impl FnMut(&Self) -> bool) -> bool {
        let end = self.now_ms + max_ms;
        while self.now_ms < end {
            if done(self) {
                return true;
            }
            self.step_ms();
        }
        done(self)
    }

    /// Hands the driver a command.
    pub fn command(&mut self, c: SessionCommand) {
        self.driver.command(c, self.now_ms);
        self.flush();
    }

    /// Uploads a plan, started or not.
    pub fn upload(&mut self, waypoints: Vec<Waypoint>, start: bool) -> Result<(), CommandError> {
        let (ptx, _prx) = tokio::sync::watch::channel((0, waypoints.len()));
        let (rtx, mut rrx) = tokio::sync::oneshot::channel();
        self.command(SessionCommand::Upload {
            waypoints,
            plan_id: 1,
            start,
            params: None,
            progress: ptx,
            reply: rtx,
        });
        match rrx.try_recv() {
            Ok(r) => r.map(|_| ()),
            Err(_) => Err(CommandError::session_ended()),
        }
    }

    /// Sends one request.
    pub fn request(&mut self, msg: HostMsg) -> Result<(), CommandError> {
        let (rtx, mut rrx) = tokio::sync::oneshot::channel();
        self.command(SessionCommand::Request { msg, reply: rtx });
        rrx.try_recv()
            .unwrap_or_else(|_| Err(CommandError::session_ended()))
    }

    /// Whether the plan completed (a `PlanCompleted` event came).
    pub fn completed(&self) -> bool {
        self.events.iter().any(|e| {
            matches!(
                e,
                SessionEvent::Link(LinkEvent::Event(Event::PlanCompleted { .. }))
            )
        })
    }

    /// Distance between the driver's odometry and where the robot really is, mm.
    pub fn odometry_error_mm(&self) -> f64 {
        let (a, b) = (self.driver.pose(), self.robot.true_pose());
        ((a.x_mm - b.x_mm) as f64).hypot((a.y_mm - b.y_mm) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilare_protocol::asercom::control_packet;
    use hilare_protocol::Fault;

    fn rectangle() -> Vec<Waypoint> {
        crate::bench::paper_rectangle().1
    }

    fn rig(imp: Impairments, rtt_ms: u32, policy: LinkLossPolicy) -> VirtualRig {
        let sim = SimConfig {
            start: Pose::new(200.0, 200.0, 0.0),
            ..SimConfig::default()
        };
        let mut rig = VirtualRig::new(sim.geometry, &sim, imp, rtt_ms, PIPELINE_DEPTH, policy);
        assert!(
            rig.run_until(2_000, |r| r.driver.is_up()),
            "the link comes up"
        );
        rig.request(HostMsg::SetPose(sim.start)).expect("pose");
        rig
    }

    fn faults(rig: &VirtualRig) -> usize {
        rig.events
            .iter()
            .filter(|e| {
                matches!(
                    e,
                    SessionEvent::Link(LinkEvent::Event(Event::Fault(Fault::LinkLost)))
                )
            })
            .count()
    }

    #[test]
    fn the_link_comes_up_only_once_the_firmware_said_what_it_is() {
        let r = rig(Impairments::default(), 0, LinkLossPolicy::Stop);
        let ups: Vec<_> = r
            .events
            .iter()
            .filter_map(|e| match e {
                SessionEvent::Link(LinkEvent::Up(info)) => Some(info.firmware_id.to_string()),
                _ => None,
            })
            .collect();
        assert_eq!(ups, ["Version 2.0 January 2018"]);
        assert_eq!(r.driver.stats().new_baselines, 0, "the banner is no reset");
    }

    #[test]
    fn a_lost_set_speed_byte_is_resynced_and_the_run_completes() {
        let imp = Impairments {
            drop_set_speed_at_ms: Some(4_000),
            ..Impairments::default()
        };
        let mut r = rig(imp, 20, LinkLossPolicy::Stop);
        r.upload(rectangle(), true).expect("upload");
        // Deaf on the first straight: 318 steps/s is 0x3E 0x01, no CR or LF.
        assert!(r.run_until(5_000, |r| r.robot.in_text_line()));
        assert!(
            r.run_until(500, |r| r.robot.speeds() == (0, 0)),
            "the driver notices and stops the robot with text S"
        );
        assert!(
            r.run_until(60_000, VirtualRig::completed),
            "and the run goes on"
        );
        let s = r.driver.stats();
        assert!(s.missed >= 1 && s.resyncs >= 2, "{s:?}");
        assert_eq!(faults(&r), 0, "a quick resync is no link loss");
        assert!(r.odometry_error_mm() < 2.0, "{}", r.odometry_error_mm());
    }

    #[test]
    fn stalls_and_byte_loss_lose_no_step() {
        for seed in 1..=6 {
            stalls_and_byte_loss_lose_no_step_with(seed);
        }
    }

    fn stalls_and_byte_loss_lose_no_step_with(seed: u64) {
        let imp = Impairments {
            byte_loss: 0.002,
            stall_every: 50,
            stall_ms: 400,
            seed,
            ..Impairments::default()
        };
        let mut r = rig(imp, 20, LinkLossPolicy::Stop);
        r.upload(rectangle(), true).expect("upload");
        assert!(
            r.run_until(120_000, VirtualRig::completed),
            "seed {seed}: {:?}, {:?}",
            r.driver.stats(),
            r.driver.run_state()
        );
        // Let the last readings come in with the robot at rest.
        r.run_until(2_000, |_| false);
        let s = r.driver.stats();
        assert!(s.missed + s.implausible >= 5, "the impairments bit: {s:?}");
        assert_eq!(s.new_baselines, 0, "{s:?}");
        let (l, rr) = r.robot.counts();
        let odo = r.driver.robot.core.odometry().steps();
        assert_eq!(
            odo,
            (l, rr),
            "every step the robot made, counted once (seed {seed})"
        );
        assert!(r.odometry_error_mm() < 3.0, "{}", r.odometry_error_mm());
    }

    #[test]
    fn corrupted_answers_are_loss_of_sync_not_odometry() {
        let imp = Impairments {
            corrupt: 0.003,
            seed: 5,
            ..Impairments::default()
        };
        let mut r = rig(imp, 20, LinkLossPolicy::Continue);
        r.upload(rectangle(), true).expect("upload");
        assert!(r.run_until(120_000, VirtualRig::completed));
        r.run_until(2_000, |_| false);
        let s = r.driver.stats();
        assert!(s.implausible >= 1, "{s:?}");
        let (l, rr) = r.robot.counts();
        let (ol, or) = r.driver.robot.core.odometry().steps();
        assert!(
            (ol - l).abs() < 50 && (or - rr).abs() < 50,
            "odometry {ol},{or} against the robot's {l},{rr}"
        );
        assert!(r.odometry_error_mm() < 10.0, "{}", r.odometry_error_mm());
    }

    #[test]
    fn link_loss_with_stop_ends_the_run_and_the_robot_does_not_resume() {
        let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Stop);
        r.upload(rectangle(), true).expect("upload");
        r.run_until(3_000, |_| false);
        r.set_outage(true);
        r.run_until(3_000, |_| false);
        assert_ne!(
            r.robot.speeds(),
            (0, 0),
            "out of range, nothing can stop it"
        );
        assert_eq!(
            faults(&r),
            1,
            "the run ended with a fault the daemon records"
        );
        assert_eq!(r.driver.run_state(), RunState::Faulted);
        assert!(!r.driver.is_up());
        r.set_outage(false);
        assert!(
            r.run_until(1_000, |r| r.robot.speeds() == (0, 0)),
            "stopped as soon as bytes get through"
        );
        assert!(
            r.run_until(1_000, |r| r.driver.is_up()),
            "and the link is back"
        );
        r.run_until(3_000, |_| false);
        assert_eq!(r.robot.speeds(), (0, 0), "it does not drive on");
        assert!(!r.completed());
    }

    #[test]
    fn link_loss_with_continue_resumes_the_run() {
        let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Continue);
        r.upload(rectangle(), true).expect("upload");
        r.run_until(3_000, |_| false);
        r.set_outage(true);
        r.run_until(3_000, |_| false);
        r.set_outage(false);
        assert!(r.run_until(60_000, VirtualRig::completed));
        assert_eq!(faults(&r), 0);
        assert!(r.driver.stats().link_losses == 1);
        assert!(r.odometry_error_mm() < 2.0, "{}", r.odometry_error_mm());
    }

    #[test]
    fn stop_reaches_the_robot_whatever_state_its_firmware_is_in() {
        let states: [&[u8]; 4] = [&[], &[0x3E, 0x01], &[SET_SPEED, 0x3E], b"\r"];
        for s in states {
            let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Stop);
            r.upload(rectangle(), true).expect("upload");
            r.run_until(2_000, |_| false);
            r.inject_to_robot(s);
            r.run_until(15, |_| false);
            assert_ne!(r.robot.speeds(), (0, 0));
            r.request(HostMsg::Stop).expect("stop");
            assert!(
                r.run_until(30, |r| r.robot.speeds() == (0, 0)),
                "stopped within one round trip after {s:?}"
            );
            r.run_until(2_000, |_| false);
            assert_eq!(r.robot.speeds(), (0, 0), "and stays stopped after {s:?}");
        }
    }

    #[test]
    fn shutdown_stops_a_deaf_robot() {
        let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Stop);
        r.upload(rectangle(), true).expect("upload");
        r.run_until(2_000, |_| false);
        r.inject_to_robot(&control_packet(300, 300)[1..3]);
        r.run_until(15, |_| false);
        assert!(r.robot.in_text_line());
        r.driver.shutdown();
        r.flush();
        assert!(r.run_until(100, |r| r.driver.stop_confirmed()));
        assert_eq!(r.robot.speeds(), (0, 0));
    }

    #[test]
    fn a_garbled_p_line_starts_a_new_baseline_and_says_so() {
        let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Continue);
        r.upload(rectangle(), true).expect("upload");
        r.run_until(3_000, |_| false);
        r.inject_to_robot(b"P,0,0\r");
        r.run_until(500, |_| false);
        assert_eq!(r.driver.stats().new_baselines, 1);
        assert!(r
            .events
            .iter()
            .any(|e| matches!(e, SessionEvent::Notice(m) if m.contains("new baseline"))));
        assert!(r.run_until(60_000, VirtualRig::completed));
    }

    #[test]
    fn pipelining_keeps_20_ms_cycles_up_to_a_40_ms_round_trip() {
        for (rtt, depth, min_hz) in [(0, 2, 49.0), (40, 2, 45.0), (40, 1, 0.0)] {
            let sim = SimConfig::default();
            let mut r = VirtualRig::new(
                sim.geometry,
                &sim,
                Impairments::default(),
                rtt,
                depth,
                LinkLossPolicy::Stop,
            );
            assert!(r.run_until(2_000, |r| r.driver.is_up()));
            let before = r.driver.stats().exchanges;
            r.run_until(10_000, |_| false);
            let hz = (r.driver.stats().exchanges - before) as f64 / 10.0;
            if depth == 1 {
                assert!(hz < 25.0, "stop-and-wait at {rtt} ms: {hz} Hz");
            } else {
                assert!(hz >= min_hz, "{rtt} ms round trip: {hz} Hz");
            }
        }
    }
}
