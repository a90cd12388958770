//! The daemon's end of the link: handshake, reliable requests, telemetry,
//! heartbeat and link-loss detection, paced at the serial baud rate.

use heapless::{Deque, String};

use super::reliable::{Receiver, Sender};
use super::rtt::RtoConfig;
use super::{encode_counted, LinkStats, MAX_WINDOW};
use crate::{
    DecodeError, ErrorCode, Event, FrameDecoder, FrameErrorKind, HostMsg, HostPacket, PlanInfo,
    RobotMsg, RobotPacket, Telemetry, MAX_FRAME_LEN,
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

const EVENTS: usize = 64;

/// The host end of one robot link.
pub struct HostLink {
    cfg: HostLinkConfig,
    state: LinkState,
    tx: Sender<HostMsg, MAX_WINDOW>,
    rx: Receiver<RobotMsg, MAX_WINDOW>,
    decoder: FrameDecoder,
    nonce: u32,
    robot: Option<RobotInfo>,
    last_rx_ms: u32,
    last_tx_ms: u32,
    next_hello_ms: u32,
    ack_due: bool,
    wire_free_us: u64,
    events: Deque<LinkEvent, EVENTS>,
    stats: LinkStats,
}

fn elapsed(now: u32, since: u32) -> u32 {
    now.wrapping_sub(since)
}

impl HostLink {
    /// A link that starts connecting at `now_ms`; `nonce` tells its hellos apart.
    pub fn new(cfg: HostLinkConfig, nonce: u32, now_ms: u32) -> Self {
        Self {
            cfg,
            state: LinkState::Connecting,
            tx: Sender::new(cfg.rto, cfg.max_transmissions),
            rx: Receiver::new(),
            decoder: FrameDecoder::new(),
            nonce,
            robot: None,
            last_rx_ms: now_ms,
            last_tx_ms: now_ms,
            next_hello_ms: now_ms,
            ack_due: false,
            wire_free_us: 0,
            events: Deque::new(),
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

    /// Current retransmission timeout.
    pub fn rto_ms(&self) -> u32 {
        self.tx.rtt().rto_ms()
    }

    /// Requests in flight or waiting.
    pub fn in_flight(&self) -> u16 {
        self.tx.in_flight()
    }

    /// Smoothed round-trip time, once measured.
    pub fn srtt_ms(&self) -> Option<f32> {
        self.tx.rtt().srtt_ms()
    }

    /// Starts over (the device was closed and opened again).
    pub fn reset(&mut self, now_ms: u32) {
        self.go_down(DownReason::Reset, now_ms);
        self.decoder.reset();
        self.wire_free_us = 0;
    }

    fn go_down(&mut self, reason: DownReason, now_ms: u32) {
        if self.state == LinkState::Up {
            self.push_event(LinkEvent::Down(reason));
        }
        self.state = LinkState::Connecting;
        self.tx.reset();
        self.rx.reset();
        self.ack_due = false;
        self.nonce = self.nonce.wrapping_add(1);
        self.next_hello_ms = now_ms;
        self.last_rx_ms = now_ms;
    }

    fn push_event(&mut self, ev: LinkEvent) {
        if self.events.is_full() {
            // The caller is not keeping up: shed the oldest telemetry first.
            let pos = self
                .events
                .iter()
                .position(|e| matches!(e, LinkEvent::Telemetry(_)));
            match pos {
                Some(0) | None => {
                    self.events.pop_front();
                }
                Some(_) => {
                    let mut kept: Deque<LinkEvent, EVENTS> = Deque::new();
                    let mut dropped = false;
                    while let Some(e) = self.events.pop_front() {
                        if !dropped && matches!(e, LinkEvent::Telemetry(_)) {
                            dropped = true;
                            continue;
                        }
                        let _ = kept.push_back(e);
                    }
                    self.events = kept;
                }
            }
        }
        let _ = self.events.push_back(ev);
    }

    /// The next event, if any.
    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        self.events.pop_front()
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
    pub fn is_acked(&self, seq: u16) -> bool {
        self.tx.is_acked(seq)
    }

    /// Whether every request sent has been acknowledged.
    pub fn is_idle(&self) -> bool {
        self.tx.is_idle()
    }

    /// Feeds bytes read from the device.
    pub fn push_bytes(&mut self, now_ms: u32, bytes: &[u8]) {
        for &b in bytes {
            match self.decoder.push::<RobotPacket>(b) {
                None => {}
                Some(Ok(pkt)) => {
                    self.stats.frames_received += 1;
                    self.last_rx_ms = now_ms;
                    self.on_packet(pkt, now_ms);
                }
                Some(Err(DecodeError::Version { got })) => {
                    self.stats.bad_frames += 1;
                    if self.state != (LinkState::Incompatible { robot_version: got }) {
                        if self.state == LinkState::Up {
                            self.go_down(DownReason::Reset, now_ms);
                        }
                        self.state = LinkState::Incompatible { robot_version: got };
                        self.push_event(LinkEvent::Incompatible { robot_version: got });
                    }
                }
                Some(Err(_)) => self.stats.bad_frames += 1,
            }
        }
    }

    fn on_packet(&mut self, pkt: RobotPacket, now_ms: u32) {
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
            if nonce == self.nonce && self.state != LinkState::Up {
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
                self.push_event(LinkEvent::Up(info));
            }
            return;
        }
        if self.state != LinkState::Up {
            return;
        }
        if pkt.msg == RobotMsg::NeedHello {
            self.go_down(DownReason::RobotRestarted, now_ms);
            return;
        }
        self.tx.on_ack(pkt.ack, now_ms);
        match pkt.seq {
            Some(seq) => {
                self.rx.on_packet(seq, pkt.msg);
                self.ack_due = true;
                while let Some(msg) = self.rx.pop() {
                    self.deliver(msg);
                }
            }
            None => self.deliver(pkt.msg),
        }
    }

    fn deliver(&mut self, msg: RobotMsg) {
        let ev = match msg {
            RobotMsg::Telemetry(t) => LinkEvent::Telemetry(t),
            RobotMsg::Done { seq } => LinkEvent::Done { seq },
            RobotMsg::Refused { seq, error } => LinkEvent::Refused { seq, error },
            RobotMsg::Event(e) => LinkEvent::Event(e),
            RobotMsg::BadFrame(k) => LinkEvent::PeerBadFrame(k),
            RobotMsg::Pong { .. }
            | RobotMsg::AckOnly
            | RobotMsg::Hello { .. }
            | RobotMsg::NeedHello => return,
        };
        self.push_event(ev);
    }

    /// Records that the robot now holds `plan` (after a commit it acknowledged).
    pub fn note_plan(&mut self, plan: Option<PlanInfo>) {
        if let Some(r) = self.robot.as_mut() {
            r.plan = plan;
        }
    }

    fn check_timers(&mut self, now_ms: u32) {
        if self.state == LinkState::Up {
            if elapsed(now_ms, self.last_rx_ms) >= self.cfg.link_timeout_ms {
                self.go_down(DownReason::Silent, now_ms);
            } else if self.tx.exhausted(now_ms) {
                self.go_down(DownReason::NotAcknowledged, now_ms);
            }
        }
    }

    /// Whether the wire is busy enough that nothing more should be written now.
    pub fn paced_out(&self, now_ms: u32) -> bool {
        // Keep at most half a frame's time queued in the OS ahead of the frame
        // on the wire: round-trip samples then measure the link, not our own
        // backlog, and a stop written now is on the wire within one frame time.
        self.cfg.baud > 0 && self.wire_free_us > now_ms as u64 * 1000 + self.pacing_lead_us()
    }

    /// When [`Self::paced_out`] stops holding writes back, absent new frames.
    pub fn unpaced_at_ms(&self) -> u32 {
        self.wire_free_us
            .saturating_sub(self.pacing_lead_us())
            .div_ceil(1000) as u32
    }

    fn pacing_lead_us(&self) -> u64 {
        self.frame_time_us(MAX_FRAME_LEN) / 2
    }

    fn frame_time_us(&self, bytes: usize) -> u64 {
        if self.cfg.baud == 0 {
            0
        } else {
            bytes as u64 * 10 * 1_000_000 / self.cfg.baud as u64
        }
    }

    /// The next frame to write to the device, if one is due now.
    pub fn poll_transmit(&mut self, now_ms: u32, out: &mut [u8; MAX_FRAME_LEN]) -> Option<usize> {
        self.check_timers(now_ms);
        if self.paced_out(now_ms) {
            return None;
        }
        let (seq, msg) = match self.state {
            LinkState::Connecting | LinkState::Incompatible { .. } => {
                if before(now_ms, self.next_hello_ms) {
                    return None;
                }
                self.next_hello_ms = now_ms.wrapping_add(self.cfg.hello_interval_ms);
                (None, HostMsg::Hello { nonce: self.nonce })
            }
            LinkState::Up => {
                if let Some((seq, msg)) = self.tx.poll_transmit(now_ms) {
                    (Some(seq), msg)
                } else if self.ack_due {
                    (None, HostMsg::AckOnly)
                } else if elapsed(now_ms, self.last_tx_ms) >= self.cfg.heartbeat_ms {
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
        self.last_tx_ms = now_ms;
        let start = self.wire_free_us.max(now_ms as u64 * 1000);
        self.wire_free_us = start + self.frame_time_us(n);
        Some(n)
    }

    /// The latest time at which `poll_transmit` should be called again, absent new bytes.
    pub fn poll_timeout(&self, now_ms: u32) -> u32 {
        let mut at =
            now_ms.wrapping_add(self.cfg.heartbeat_ms.min(self.cfg.hello_interval_ms).max(1));
        let mut consider = |t: u32| {
            if before(t, at) {
                at = t;
            }
        };
        match self.state {
            LinkState::Up => {
                if let Some(t) = self.tx.next_timeout_ms() {
                    consider(t);
                }
                consider(self.last_rx_ms.wrapping_add(self.cfg.link_timeout_ms));
                consider(self.last_tx_ms.wrapping_add(self.cfg.heartbeat_ms));
                if self.ack_due || self.tx.has_unsent() {
                    let lead = self.pacing_lead_us();
                    consider(self.wire_free_us.saturating_sub(lead).div_ceil(1000) as u32);
                }
            }
            _ => consider(self.next_hello_ms),
        }
        if before(now_ms, at) {
            at
        } else {
            now_ms.wrapping_add(1)
        }
    }
}

/// Whether `a` comes before `b` on the wrapping millisecond clock.
fn before(a: u32, b: u32) -> bool {
    (a.wrapping_sub(b) as i32) < 0
}

/// Fuzzing entry point: any bytes from a "robot" into a connected host end,
/// interleaved with time and requests; checks the host's invariants.
#[doc(hidden)]
pub fn fuzz_host(data: &[u8]) {
    let mut link = HostLink::new(HostLinkConfig::default(), 7, 0);
    let mut now = 0u32;
    let mut out = [0u8; MAX_FRAME_LEN];
    for piece in data.chunks(17) {
        let (head, bytes) = piece.split_at(1);
        now = now.wrapping_add(head[0] as u32 * 3);
        link.push_bytes(now, bytes);
        if head[0] & 1 == 1 {
            let _ = link.send(HostMsg::Stop);
        }
        let mut frames = 0;
        while let Some(n) = link.poll_transmit(now, &mut out) {
            assert!(n <= MAX_FRAME_LEN);
            frames += 1;
            assert!(frames <= 64, "poll_transmit must run dry");
        }
        while link.poll_event().is_some() {}
        let t = link.poll_timeout(now);
        assert!(t.wrapping_sub(now) as i32 > 0, "timeout in the future");
        assert!(link.in_flight() as usize <= MAX_WINDOW);
    }
}
