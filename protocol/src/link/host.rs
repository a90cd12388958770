//! The daemon's end of the link: handshake, reliable requests, telemetry,
//! heartbeat and link-loss detection, paced at the serial baud rate.

use heapless::{Deque, String};

use super::reliable::{Receiver, Sender};
use super::rtt::RtoConfig;
use super::{encode_counted, LinkStats, MAX_WINDOW};
use crate::{
    DecodeError, ErrorCode, Event, FrameDecoder, FrameErrorKind, HostMsg, HostPacket, LinkLoss,
    Millis, PlanInfo, RobotMsg, RobotPacket, Telemetry, MAX_FRAME_LEN,
};

/// Settings of the host end.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HostLinkConfig {
    /// Serial speed, for pacing (10 bits a byte); 0 sends as fast as asked.
    pub baud: u32,
    /// How often to repeat an unanswered hello.
    pub hello_interval_ms: u32,
    /// Heartbeat: a ping after this long without sending anything.
    pub heartbeat_ms: u32,
    /// The link is down after this long without a frame from the robot.
    pub link_timeout_ms: u32,
    /// Retransmission timeout bounds.
    pub rto: RtoConfig,
    /// Sends of one packet before the link is declared down.
    pub max_transmissions: u8,
    /// Most packets in flight from this end, whatever the robot allows (1 = stop-and-wait).
    pub window_limit: u8,
    /// Told to the robot in the hello: silence from the host, in ms, after
    /// which the robot acts on its own (see `robot_stops_on_link_loss`).
    pub robot_link_loss_timeout_ms: u16,
    /// Told to the robot in the hello: whether it stops a running plan after
    /// that silence (`true`) or drives it to its end.
    pub robot_stops_on_link_loss: bool,
}

impl HostLinkConfig {
    /// The link-loss policy this host announces in its hello.
    pub(crate) fn link_loss(&self) -> LinkLoss {
        LinkLoss {
            timeout_ms: self.robot_link_loss_timeout_ms,
            stop: self.robot_stops_on_link_loss,
        }
    }
}

impl Default for HostLinkConfig {
    fn default() -> Self {
        Self {
            baud: 115_200,
            hello_interval_ms: 250,
            heartbeat_ms: 500,
            link_timeout_ms: 3_000,
            rto: RtoConfig::default(),
            max_transmissions: 12,
            window_limit: MAX_WINDOW as u8,
            robot_link_loss_timeout_ms: LinkLoss::DEFAULT.timeout_ms,
            robot_stops_on_link_loss: LinkLoss::DEFAULT.stop,
        }
    }
}

/// What the robot said about itself in its hello.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RobotInfo {
    /// Firmware name and version.
    pub firmware_id: String<24>,
    /// Most waypoints a plan may have.
    pub plan_capacity: u16,
    /// Longest frame it accepts.
    pub max_frame_len: u16,
    /// Packets it lets the host keep in flight.
    pub window: u8,
    /// Changes at every boot.
    pub boot_id: u32,
    /// The plan it holds.
    pub plan: Option<PlanInfo>,
}

/// Why the link went down.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DownReason {
    /// Nothing came from the robot for the link timeout.
    Silent,
    /// The robot lost its session: it restarted.
    RobotRestarted,
    /// A packet went unacknowledged after every retransmission.
    NotAcknowledged,
    /// The caller reset the link (e.g. the device was re-opened).
    Reset,
}

impl core::fmt::Display for DownReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::Silent => "the robot stopped answering",
            Self::RobotRestarted => "the robot restarted",
            Self::NotAcknowledged => "the robot did not acknowledge a request after every retry",
            Self::Reset => "the link was reset",
        })
    }
}

/// State of the host end.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkState {
    /// Sending hellos, waiting for an answer.
    Connecting,
    /// Handshake done; requests flow.
    Up,
    /// The robot speaks another protocol version; hellos continue in case it is reflashed.
    Incompatible {
        /// The robot's protocol version.
        robot_version: u8,
    },
}

/// Something the caller should know about.
#[derive(Clone, Debug, PartialEq)]
pub enum LinkEvent {
    /// The handshake completed.
    Up(RobotInfo),
    /// The link went down; requests in flight are lost.
    Down(DownReason),
    /// The robot speaks another protocol version.
    Incompatible {
        /// The robot's protocol version.
        robot_version: u8,
    },
    /// Live state from the robot.
    Telemetry(Telemetry),
    /// A request was carried out.
    Done {
        /// Its sequence number.
        seq: u16,
    },
    /// A request was refused.
    Refused {
        /// Its sequence number.
        seq: u16,
        /// Why.
        error: ErrorCode,
    },
    /// Something happened on the robot.
    Event(Event),
    /// The robot could not read one of our frames.
    PeerBadFrame(FrameErrorKind),
}

/// Why a request could not be queued.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SendError {
    /// The link is not up.
    NotConnected,
    /// The window is full; try again after acks arrive.
    WindowFull,
    /// Hello, ping and ack-only messages are the link's own.
    NotARequest,
}

/// Control events (everything but telemetry) the caller may leave unread
/// before the link stops taking the robot's reliable packets.
pub(crate) const CONTROL_EVENTS: usize = 64;

/// Room for the control events, plus what a link going down must still
/// deliver: the robot's packets already acknowledged (up to a window) and
/// the `Down` itself.
const CONTROL_CAPACITY: usize = CONTROL_EVENTS + MAX_WINDOW + 1;

/// Telemetry samples kept for a caller that reads late; the oldest goes first.
pub(crate) const TELEMETRY_EVENTS: usize = 8;

/// The host end of one robot link.
///
/// Events come out in the order they happened. Only telemetry is ever shed
/// (a newest-wins ring of 8); every other event is kept: when 64 wait
/// unread, the link stops acknowledging the robot's reliable packets, so
/// the robot holds and retransmits them.
pub struct HostLink {
    cfg: HostLinkConfig,
    state: LinkState,
    tx: Sender<HostMsg, MAX_WINDOW>,
    rx: Receiver<RobotMsg, MAX_WINDOW>,
    decoder: FrameDecoder,
    nonce: u32,
    robot: Option<RobotInfo>,
    last_rx: Millis,
    last_tx: Millis,
    next_hello: Millis,
    ack_due: bool,
    /// Time our frames still need on the wire, as of `wire_at`, in µs.
    wire_backlog_us: u32,
    wire_at: Millis,
    control: Deque<LinkEvent, CONTROL_CAPACITY>,
    /// Each sample with the count of control events pushed before it, so it
    /// comes out between the same control events it arrived between.
    telemetry: Deque<(u32, Telemetry), TELEMETRY_EVENTS>,
    control_pushed: u32,
    control_popped: u32,
    stats: LinkStats,
}

impl HostLink {
    /// A link that starts connecting at `now`; `nonce` tells its hellos apart.
    pub fn new(cfg: HostLinkConfig, nonce: u32, now: Millis) -> Self {
        Self {
            cfg,
            state: LinkState::Connecting,
            tx: Sender::new(cfg.rto, cfg.max_transmissions),
            rx: Receiver::new(),
            decoder: FrameDecoder::new(),
            nonce,
            robot: None,
            last_rx: now,
            last_tx: now,
            next_hello: now,
            ack_due: false,
            wire_backlog_us: 0,
            wire_at: now,
            control: Deque::new(),
            telemetry: Deque::new(),
            control_pushed: 0,
            control_popped: 0,
            stats: LinkStats::default(),
        }
    }

    /// Current state.
    pub fn state(&self) -> LinkState {
        self.state
    }

    /// Whether requests can be sent.
    pub fn is_up(&self) -> bool {
        self.state == LinkState::Up
    }

    /// What the robot said in its last hello.
    pub fn robot(&self) -> Option<&RobotInfo> {
        self.robot.as_ref()
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        LinkStats {
            retransmissions: self.tx.retransmissions(),
            ..self.stats
        }
    }

    /// Requests in flight or waiting.
    pub fn in_flight(&self) -> u16 {
        self.tx.in_flight()
    }

    /// Starts over (the device was closed and opened again).
    pub fn reset(&mut self, now: Millis) {
        self.go_down(DownReason::Reset, now);
        self.decoder.reset();
        self.wire_backlog_us = 0;
        self.wire_at = now;
    }

    fn go_down(&mut self, reason: DownReason, now: Millis) {
        if self.state == LinkState::Up {
            // What the robot was told had arrived must not vanish with the
            // session: CONTROL_CAPACITY keeps room for a window of it.
            while let Some(msg) = self.rx.pop() {
                self.deliver(msg);
            }
            self.push_control(LinkEvent::Down(reason));
        }
        self.state = LinkState::Connecting;
        self.tx.reset();
        self.rx.reset();
        self.ack_due = false;
        self.nonce = self.nonce.wrapping_add(1);
        self.next_hello = now;
        self.last_rx = now;
    }

    /// Whether a control event may be accepted now (`Up`, a result, an event).
    fn control_room(&self) -> bool {
        self.control.len() < CONTROL_EVENTS
    }

    fn push_control(&mut self, ev: LinkEvent) {
        // Callers check room first, and CONTROL_CAPACITY covers what a
        // link going down adds on top, so this never finds the queue full.
        if self.control.push_back(ev).is_ok() {
            self.control_pushed = self.control_pushed.wrapping_add(1);
        }
    }

    fn push_telemetry(&mut self, t: Telemetry) {
        if self.telemetry.is_full() {
            self.telemetry.pop_front();
        }
        let _ = self.telemetry.push_back((self.control_pushed, t));
    }

    /// The next event, if any, in the order they happened.
    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        if let Some(&(after, t)) = self.telemetry.front() {
            // Sent once every control event that came before it was taken.
            if self.control_popped.wrapping_sub(after) as i32 >= 0 {
                self.telemetry.pop_front();
                return Some(LinkEvent::Telemetry(t));
            }
        }
        let ev = self.control.pop_front()?;
        self.control_popped = self.control_popped.wrapping_add(1);
        self.deliver_held();
        Some(ev)
    }

    /// Moves packets the robot was told had arrived into the events, as room allows.
    fn deliver_held(&mut self) {
        if self.state != LinkState::Up {
            return;
        }
        while self.control_room() {
            let Some(msg) = self.rx.pop() else {
                break;
            };
            self.deliver(msg);
        }
    }

    /// Queues a request on the reliable channel; returns its sequence number.
    pub fn send(&mut self, msg: HostMsg) -> Result<u16, SendError> {
        if !msg.is_reliable() {
            return Err(SendError::NotARequest);
        }
        if self.state != LinkState::Up {
            return Err(SendError::NotConnected);
        }
        self.tx.queue(msg).map_err(|_| SendError::WindowFull)
    }

    /// Whether a request could be queued now.
    pub fn can_send(&self) -> bool {
        self.state == LinkState::Up && self.tx.can_queue()
    }

    /// Whether some queued request has not been written even once yet.
    pub fn has_unsent(&self) -> bool {
        self.tx.has_unsent()
    }

    /// Whether request `seq` has been acknowledged by the link.
    pub(crate) fn is_acked(&self, seq: u16) -> bool {
        self.tx.is_acked(seq)
    }

    /// Feeds bytes read from the device at `now`.
    pub fn push_bytes(&mut self, now: Millis, bytes: &[u8]) {
        for &b in bytes {
            match self.decoder.push::<RobotPacket>(b) {
                None => {}
                Some(Ok(pkt)) => {
                    self.stats.frames_received += 1;
                    self.last_rx = now;
                    self.on_packet(pkt, now);
                }
                Some(Err(DecodeError::Version { got })) => {
                    self.stats.bad_frames += 1;
                    if self.state != (LinkState::Incompatible { robot_version: got }) {
                        if self.state == LinkState::Up {
                            self.go_down(DownReason::Reset, now);
                        }
                        // Without room the state stays, and the robot's next
                        // frame of that version tries again.
                        if self.control_room() {
                            self.state = LinkState::Incompatible { robot_version: got };
                            self.push_control(LinkEvent::Incompatible { robot_version: got });
                        }
                    }
                }
                Some(Err(_)) => self.stats.bad_frames += 1,
            }
        }
    }

    fn on_packet(&mut self, pkt: RobotPacket, now: Millis) {
        if let RobotMsg::Hello {
            nonce,
            firmware_id,
            plan_capacity,
            max_frame_len,
            window,
            boot_id,
            plan,
        } = pkt.msg
        {
            // Without room for `Up` the answer is ignored; the next hello
            // gets another one.
            if nonce == self.nonce && self.state != LinkState::Up && self.control_room() {
                self.tx.reset();
                self.rx.reset();
                self.tx
                    .set_window((window.min(self.cfg.window_limit)) as u16);
                let info = RobotInfo {
                    firmware_id,
                    plan_capacity,
                    max_frame_len,
                    window,
                    boot_id,
                    plan,
                };
                self.robot = Some(info.clone());
                self.state = LinkState::Up;
                self.push_control(LinkEvent::Up(info));
            }
            return;
        }
        if self.state != LinkState::Up {
            return;
        }
        if pkt.msg == RobotMsg::NeedHello {
            self.go_down(DownReason::RobotRestarted, now);
            return;
        }
        match pkt.seq {
            Some(seq) => {
                self.tx.on_ack(pkt.ack, now);
                self.rx.on_packet(seq, pkt.msg);
                self.ack_due = true;
                self.deliver_held();
            }
            // A result or event must come with a sequence number, or it
            // would be neither acknowledged nor told from a repeat.
            None if pkt.msg.is_reliable() => self.stats.bad_frames += 1,
            None => {
                self.tx.on_ack(pkt.ack, now);
                self.deliver(pkt.msg);
            }
        }
    }

    fn deliver(&mut self, msg: RobotMsg) {
        let ev = match msg {
            RobotMsg::Telemetry(t) => return self.push_telemetry(t),
            RobotMsg::BadFrame(k) => {
                // A diagnostic sample, unacknowledged like telemetry: shed
                // rather than crowd out results.
                if self.control_room() {
                    self.push_control(LinkEvent::PeerBadFrame(k));
                }
                return;
            }
            RobotMsg::Done { seq } => LinkEvent::Done { seq },
            RobotMsg::Refused { seq, error } => LinkEvent::Refused { seq, error },
            RobotMsg::Event(e) => LinkEvent::Event(e),
            RobotMsg::Pong { .. }
            | RobotMsg::AckOnly
            | RobotMsg::Hello { .. }
            | RobotMsg::NeedHello => return,
        };
        self.push_control(ev);
    }

    /// Records that the robot now holds `plan` (after a commit it acknowledged).
    pub(crate) fn note_plan(&mut self, plan: Option<PlanInfo>) {
        if let Some(r) = self.robot.as_mut() {
            r.plan = plan;
        }
    }

    fn check_timers(&mut self, now: Millis) {
        if self.state == LinkState::Up {
            if now.saturating_since(self.last_rx) >= self.cfg.link_timeout_ms {
                self.go_down(DownReason::Silent, now);
            } else if self.tx.exhausted(now) {
                self.go_down(DownReason::NotAcknowledged, now);
            }
        }
    }

    /// Time our frames still need on the wire at `now`, in µs.
    fn backlog_us(&self, now: Millis) -> u32 {
        let drained_us = now.saturating_since(self.wire_at).saturating_mul(1000);
        self.wire_backlog_us.saturating_sub(drained_us)
    }

    /// Whether the wire is busy enough that nothing more should be written now.
    pub fn paced_out(&self, now: Millis) -> bool {
        // Keep at most half a frame's time queued in the OS ahead of the frame
        // on the wire: round-trip samples then measure the link, not our own
        // backlog, and a stop written now is on the wire within one frame time.
        self.cfg.baud > 0 && self.backlog_us(now) > self.pacing_lead_us()
    }

    /// When [`Self::paced_out`] stops holding writes back, absent new frames.
    pub fn unpaced_at(&self, now: Millis) -> Millis {
        now + self
            .backlog_us(now)
            .saturating_sub(self.pacing_lead_us())
            .div_ceil(1000)
    }

    fn pacing_lead_us(&self) -> u32 {
        self.frame_time_us(MAX_FRAME_LEN) / 2
    }

    fn frame_time_us(&self, bytes: usize) -> u32 {
        if self.cfg.baud == 0 {
            0
        } else {
            (bytes as u64 * 10 * 1_000_000 / self.cfg.baud as u64).min(u32::MAX as u64) as u32
        }
    }

    /// The next frame to write to the device, if one is due at `now`.
    pub fn poll_transmit(&mut self, now: Millis, out: &mut [u8; MAX_FRAME_LEN]) -> Option<usize> {
        self.check_timers(now);
        if self.paced_out(now) {
            return None;
        }
        let (seq, msg) = match self.state {
            LinkState::Connecting | LinkState::Incompatible { .. } => {
                if now.is_before(self.next_hello) {
                    return None;
                }
                self.next_hello = now + self.cfg.hello_interval_ms;
                (
                    None,
                    HostMsg::Hello {
                        nonce: self.nonce,
                        link_loss: self.cfg.link_loss(),
                    },
                )
            }
            LinkState::Up => {
                if let Some((seq, msg)) = self.tx.poll_transmit(now) {
                    (Some(seq), msg)
                } else if self.ack_due {
                    (None, HostMsg::AckOnly)
                } else if now.saturating_since(self.last_tx) >= self.cfg.heartbeat_ms {
                    (None, HostMsg::Ping { nonce: self.nonce })
                } else {
                    return None;
                }
            }
        };
        let pkt = HostPacket {
            ack: self.rx.ack(),
            seq,
            msg,
        };
        let n = encode_counted(&pkt, out, &mut self.stats).ok()?;
        self.ack_due = false;
        self.last_tx = now;
        self.wire_backlog_us = self.backlog_us(now).saturating_add(self.frame_time_us(n));
        self.wire_at = now;
        Some(n)
    }

    /// The latest time at which `poll_transmit` should be called again, absent new bytes.
    pub fn poll_timeout(&self, now: Millis) -> Millis {
        let mut at = now + self.cfg.heartbeat_ms.min(self.cfg.hello_interval_ms).max(1);
        let mut consider = |t: Millis| at = at.earliest(t);
        match self.state {
            LinkState::Up => {
                if let Some(t) = self.tx.next_timeout() {
                    consider(t);
                }
                consider(self.last_rx + self.cfg.link_timeout_ms);
                consider(self.last_tx + self.cfg.heartbeat_ms);
                if self.ack_due || self.tx.has_unsent() {
                    consider(self.unpaced_at(now));
                }
            }
            _ => consider(self.next_hello),
        }
        if now.is_before(at) {
            at
        } else {
            now + 1
        }
    }
}
