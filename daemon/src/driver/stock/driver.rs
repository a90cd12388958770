//! The stock-robot driver without I/O: bytes and time in, bytes and events out.

use std::collections::VecDeque;

use hilare_firmware_link::Geometry;
use hilare_protocol::asercom::{
    control_packet, parse_steps, parse_text_steps, resync_sequence, CONTROL_ANSWER_LEN, GET_SPEED,
    HW_VERSION_LINE, MAX_STEPS_PER_S, SET_SPEED, STOP_ANSWER,
};
use hilare_protocol::link::host::{DownReason, LinkEvent, RobotInfo};
use hilare_protocol::HostMsg;
#[cfg(any(test, feature = "bench"))]
use hilare_protocol::Pose;
#[cfg(feature = "bench")]
use hilare_protocol::Waypoint;

use crate::driver::command::{Heard, LinkLossPolicy, SessionCommand, SessionEvent};

use super::hosted::HostedCore;
use super::*;
use crate::driver::HostDriver;
#[cfg(test)]
use hilare_protocol::RunState;
use tokio::sync::oneshot;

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

/// One control exchange awaiting its answer.
#[derive(Clone, Copy, Debug)]
struct InFlight {
    sent_ms: u64,
    speeds: (i16, i16),
}

/// Bytes of a control exchange's answer: the speeds the firmware holds
/// (`-'E'`), then the step counters (`-'Q'`).
const ANSWER_LEN: usize = 2 * CONTROL_ANSWER_LEN;

/// A control exchange: set the speeds, read the counters, read the speeds back.
///
/// Why the read-back: a lost speed byte makes the firmware take the next
/// command byte for a speed's high byte (a wheel at full speed) and send a
/// short answer or none. Without it an answer could not tell which request
/// it answers: one that never came left the driver counting an exchange in
/// flight that was not, waiting out the answer timeout without sending while
/// the robot ran at speeds it was never given.
pub(super) fn exchange_packet(l: i16, r: i16) -> ([u8; 8], (i16, i16)) {
    let max = MAX_STEPS_PER_S;
    let (l, r) = (harmless(l.clamp(-max, max)), harmless(r.clamp(-max, max)));
    let p = control_packet(l, r);
    (
        [p[0], p[1], p[2], p[3], p[4], p[5], GET_SPEED, p[6]],
        (l, r),
    )
}

/// Low bytes of a speed that, read as the first byte of a packet whose 0xBC
/// was lost, would set the step counters: text `P` (either case, run when
/// the next CR ends the line), binary `-'P'`, and binary `0x09` ("set all
/// actuators", which sets the counters when its first argument byte has
/// bit 2 set, as a negative speed's high byte has).
pub(super) const COUNTER_SETTERS: [u8; 4] = [b'P', b'p', 0xB0, 0xF7];

/// `steps_s`, or one step/s nearer zero if its low byte is one of
/// [`COUNTER_SETTERS`] (0.13 mm/s; odometry counts the steps made anyway).
fn harmless(steps_s: i16) -> i16 {
    if COUNTER_SETTERS.contains(&(steps_s as u8)) {
        steps_s - steps_s.signum()
    } else {
        steps_s
    }
}

/// How long after the device opened, with no answer, the driver says what it heard, link ms
/// (as long as the hilare link waits before it says its hello went unanswered).
const UNANSWERED_MS: u64 = 5_000;

/// See [`Driver::unanswered`].
#[derive(Debug, Default)]
struct Unanswered {
    since_ms: Option<u64>,
    bytes: usize,
    nul: bool,
    said: bool,
}

/// Counters of what the driver went through.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub(crate) struct DriverStats {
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
pub(crate) struct Driver {
    pub(super) robot: HostedCore,
    phase: Phase,
    on_link_loss: LinkLossPolicy,
    depth: usize,
    inbox: Vec<u8>,
    outbox: Vec<u8>,
    /// The exchanges whose answers are due, oldest first: when each went
    /// out and the speeds it set, which its answer gives back.
    in_flight: VecDeque<InFlight>,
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
    /// While the link has not come up since the device opened: since when, what was heard
    /// (bytes, and whether any was 0x00, which hilare's frames hold and Advanced Sercom's
    /// text never does), and whether that was said.
    unanswered: Unanswered,
    firmware_id: heapless::String<24>,
    events: VecDeque<SessionEvent>,
    /// A shutdown stopping the robot: who waits for it, until when, and when to send the stop again.
    closing: Option<Closing>,
    finished: bool,
    stats: DriverStats,
}

impl Driver {
    /// A driver with no device yet, keeping `depth` exchanges in flight (1: stop-and-wait).
    pub(crate) fn new(geometry: Geometry, on_link_loss: LinkLossPolicy, depth: usize) -> Self {
        Self {
            robot: HostedCore::new(geometry),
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
            unanswered: Unanswered::default(),
            firmware_id: heapless::String::new(),
            events: VecDeque::new(),
            closing: None,
            finished: false,
            stats: DriverStats::default(),
        }
    }

    /// Whether the link is up (the robot identified and answering).
    #[cfg(any(test, feature = "bench"))]
    pub(crate) fn is_up(&self) -> bool {
        self.up
    }

    /// What the driver went through.
    #[cfg(any(test, feature = "bench"))]
    pub(crate) fn stats(&self) -> DriverStats {
        self.stats
    }

    /// The odometry pose.
    #[cfg(any(test, feature = "bench"))]
    pub(crate) fn pose(&self) -> Pose {
        self.robot.core.pose()
    }

    /// Run state of the plan.
    #[cfg(test)]
    pub(crate) fn run_state(&self) -> RunState {
        self.robot.core.state()
    }

    /// The segment being tracked, for cross-track errors.
    #[cfg(feature = "bench")]
    pub(crate) fn segment(&self) -> (Waypoint, Waypoint) {
        self.robot.core.segment()
    }

    /// Wheel speeds the controller wants now (left, right), steps/s.
    #[cfg(feature = "bench")]
    pub(crate) fn commanded(&self) -> (i16, i16) {
        self.robot.speeds()
    }

    /// When [`Driver::poll`] wants to run next, ms.
    fn timers_deadline_ms(&self) -> u64 {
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
                    .map_or(u64::MAX, |f| f.sent_ms + ANSWER_TIMEOUT_MS);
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
    fn poll(&mut self, now_ms: u64) {
        if !self.lost && self.phase != Phase::Closed && now_ms >= self.last_good_ms + LINK_LOSS_MS {
            self.lose_link(now_ms);
        }
        match self.phase {
            Phase::Resync { sent_ms, identify } if now_ms >= sent_ms + RESYNC_TIMEOUT_MS => {
                self.say_unanswered(now_ms);
                // Keep at it: every attempt ends in `S`, so the robot stops
                // as soon as bytes get through.
                self.start_resync(now_ms, identify);
            }
            Phase::Running => {
                if self
                    .in_flight
                    .front()
                    .is_some_and(|f| now_ms >= f.sent_ms + ANSWER_TIMEOUT_MS)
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

    /// Says once, [`UNANSWERED_MS`] after the device opened without an answer, what it gave.
    fn say_unanswered(&mut self, now_ms: u64) {
        let u = &mut self.unanswered;
        let Some(since) = u.since_ms.filter(|_| !self.up && !u.said) else {
            return;
        };
        if now_ms < since + UNANSWERED_MS {
            return;
        }
        u.said = true;
        let heard = if u.nul {
            Heard::HilareFrames
        } else if u.bytes == 0 {
            Heard::Nothing
        } else {
            Heard::Other { bytes: u.bytes }
        };
        self.events.push_back(SessionEvent::Unanswered {
            waited: std::time::Duration::from_millis(now_ms - since),
            heard,
        });
    }

    /// The daemon lets go of the robot: a stop that works in every firmware
    /// state goes out; [`Driver::stop_confirmed`] tells when it was answered.
    pub(crate) fn send_stop_sequence(&mut self) {
        let _ = self.robot.core.handle(&HostMsg::Stop);
        if self.phase != Phase::Closed {
            self.outbox.extend_from_slice(&[SET_SPEED, 0, 0, 0, 0, 0]);
            self.outbox.extend_from_slice(&resync_sequence());
            self.inbox.clear();
            self.phase = Phase::ShuttingDown;
        }
    }

    /// Whether the robot answered the shutdown's stop.
    pub(crate) fn stop_confirmed(&self) -> bool {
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
                .push_back(SessionEvent::Link(LinkEvent::Down(DownReason::Silent)));
        }
        if self.on_link_loss == LinkLossPolicy::Stop {
            let events = &mut self.events;
            self.robot
                .core
                .link_lost(|e| events.push_back(SessionEvent::Link(LinkEvent::Event(e))));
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
                self.events.push_back(SessionEvent::Notice(format!(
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
            self.events
                .push_back(SessionEvent::Link(LinkEvent::Up(info)));
        }
        self.lost = false;
        // `S` stopped the wheels; the next exchange gives them the current speeds.
        self.send_due(now_ms);
    }

    fn control_answers(&mut self, now_ms: u64) {
        while !self.in_flight.is_empty() && self.inbox.len() >= ANSWER_LEN {
            let a: Vec<u8> = self.inbox.drain(..ANSWER_LEN).collect();
            let Some(last) = self.counts else {
                self.start_resync(now_ms, false);
                return;
            };
            let steps = parse_steps(&[a[0], a[1], a[2], a[3]]);
            let echo = parse_steps(&[a[4], a[5], a[6], a[7]]);
            // The answer is the oldest exchange's that set these speeds; any
            // older one went unanswered (a lost command byte) and is dropped.
            let Some(k) = self.in_flight.iter().position(|f| f.speeds == echo) else {
                // Speeds we did not send, or bytes out of step: not odometry.
                self.stats.implausible += 1;
                self.start_resync(now_ms, false);
                return;
            };
            self.stats.missed += k as u64;
            self.in_flight.drain(..k);
            let sent_ms = self.in_flight.pop_front().map_or(now_ms, |f| f.sent_ms);
            let (l, r) = steps;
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
                .control(|e| events.push_back(SessionEvent::Link(LinkEvent::Event(e))));
            if self.robot.telemetry_due() {
                let t = self.robot.telemetry(now_ms);
                self.events
                    .push_back(SessionEvent::Link(LinkEvent::Telemetry(t)));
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
        let (packet, speeds) = exchange_packet(l, r);
        self.outbox.extend_from_slice(&packet);
        self.in_flight.push_back(InFlight {
            sent_ms: now_ms,
            speeds,
        });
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

/// How long a shutdown keeps stopping the robot until it confirms the stop, ms.
const SHUTDOWN_WAIT_MS: u64 = 1000;

/// How often a shutdown sends its stop again while unanswered, ms (a lost
/// byte of it would leave the robot driving).
const SHUTDOWN_RESEND_MS: u64 = 100;

/// A shutdown in progress.
struct Closing {
    done: oneshot::Sender<()>,
    until_ms: u64,
    resend_ms: u64,
}

impl Driver {
    fn finish(&mut self) {
        if let Some(c) = self.closing.take() {
            let _ = c.done.send(());
        }
        self.finished = true;
    }
}

impl HostDriver for Driver {
    const DISCARD_INPUT_AT_OPEN: bool = true;

    /// Drops what came before, resynchronises and identifies the firmware
    /// before announcing the link up.
    fn open(&mut self, now_ms: u64) {
        self.inbox.clear();
        self.in_flight.clear();
        self.unanswered = Unanswered {
            since_ms: (!self.up).then_some(now_ms),
            ..Unanswered::default()
        };
        // A fresh start of the loss clock: the device just came.
        self.last_good_ms = now_ms;
        self.start_resync(now_ms, true);
    }

    fn device_lost(&mut self, now_ms: u64) {
        self.phase = Phase::Closed;
        self.in_flight.clear();
        self.inbox.clear();
        self.lose_link(now_ms);
        if self.closing.is_some() {
            self.finish();
        }
    }

    fn received(&mut self, now_ms: u64, bytes: &[u8]) {
        if !self.up {
            self.unanswered.bytes += bytes.len();
            self.unanswered.nul |= bytes.contains(&0);
        }
        self.inbox.extend_from_slice(bytes);
        match self.phase {
            Phase::Closed => self.inbox.clear(),
            Phase::Resync { sent_ms, identify } => self.resync_answer(sent_ms, identify, now_ms),
            Phase::Running => self.control_answers(now_ms),
            Phase::ShuttingDown => {}
        }
    }

    fn command(&mut self, now_ms: u64, c: SessionCommand) {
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

    fn shutdown(&mut self, now_ms: u64, stop: bool, done: oneshot::Sender<()>) {
        if self.closing.is_some() || self.finished {
            let _ = done.send(());
            return;
        }
        self.closing = Some(Closing {
            done,
            until_ms: now_ms + SHUTDOWN_WAIT_MS,
            resend_ms: now_ms + SHUTDOWN_RESEND_MS,
        });
        if stop && self.phase != Phase::Closed {
            self.send_stop_sequence();
        } else {
            self.finish();
        }
    }

    fn poll_transmit(&mut self, now_ms: u64, out: &mut Vec<u8>) {
        if self.finished {
            return;
        }
        if let Some(c) = &self.closing {
            let (until_ms, resend) = (c.until_ms, now_ms >= c.resend_ms);
            if self.stop_confirmed() {
                self.finish();
                return;
            }
            if now_ms >= until_ms {
                tracing::warn!("the stock robot did not confirm its stop before the daemon let go of it; it may still be moving");
                self.finish();
                return;
            }
            if resend {
                if let Some(c) = &mut self.closing {
                    c.resend_ms = now_ms + SHUTDOWN_RESEND_MS;
                }
                self.send_stop_sequence();
            }
        } else {
            self.poll(now_ms);
        }
        out.append(&mut self.outbox);
    }

    fn poll_event(&mut self) -> Option<SessionEvent> {
        self.events.pop_front()
    }

    fn next_deadline_ms(&self, _now_ms: u64) -> u64 {
        match &self.closing {
            Some(c) => c.resend_ms.min(c.until_ms),
            None if self.finished => u64::MAX,
            None => self.timers_deadline_ms(),
        }
    }

    fn is_finished(&self) -> bool {
        self.finished
    }
}

/// The driver in the one virtual-time rig, against the emulated stock robot.
impl hilare_firmware_link::sim::rig::Host for Driver {
    type Event = SessionEvent;

    fn transmit(&mut self, now_ms: u64, out: &mut Vec<u8>) {
        HostDriver::poll_transmit(self, now_ms, out);
    }

    fn receive(&mut self, now_ms: u64, bytes: &[u8]) {
        if !bytes.is_empty() {
            HostDriver::received(self, now_ms, bytes);
        }
    }

    fn poll_event(&mut self) -> Option<SessionEvent> {
        HostDriver::poll_event(self)
    }
}
