//! The robot's end of the link.
//!
//! Reliable requests are delivered in order, once each; the robot's own
//! reliable messages (results and events) are retransmitted until acked.
//! Telemetry is newest-wins: a new sample replaces one not yet sent, so it
//! never queues behind anything.
//!
//! A request is handed to the robot only when the window has room for its
//! answer; until then it waits, acknowledged, in the receive window, which
//! closes behind it (backpressure), so no answer is ever dropped.

use heapless::Deque;

use super::reliable::{Arrival, Receiver, Sender};
use super::rtt::RtoConfig;
use super::{encode_counted, LinkStats};
use crate::{
    DecodeError, Event, FrameDecoder, FrameErrorKind, HostMsg, HostPacket, Millis, RobotMsg,
    RobotPacket, Telemetry, MAX_FRAME_LEN,
};

/// A host message handed to the robot, with its sequence number if it is a request.
#[derive(Clone, Debug, PartialEq)]
pub struct Incoming {
    /// Sequence number of a reliable request.
    pub seq: Option<u16>,
    /// The message.
    pub msg: HostMsg,
}

/// The robot end: receives with a window of `RW`, sends with a window of `TW`.
pub struct RobotLink<const RW: usize, const TW: usize> {
    rx: Receiver<HostMsg, RW>,
    tx: Sender<RobotMsg, TW>,
    decoder: FrameDecoder,
    session: bool,
    ack_due: bool,
    need_hello_due: bool,
    incoming: Deque<HostMsg, 4>,
    control: Deque<RobotMsg, 4>,
    telemetry: Option<Telemetry>,
    /// Events of a dropped session the host never acknowledged, for the next.
    handed_back: Deque<Event, TW>,
    last_heard: Option<Millis>,
    stats: LinkStats,
}

impl<const RW: usize, const TW: usize> RobotLink<RW, TW> {
    /// A link with no session: reliable packets get `NeedHello` until the host says hello.
    pub const fn new() -> Self {
        Self {
            rx: Receiver::new(),
            tx: Sender::new(
                RtoConfig {
                    initial_ms: 300,
                    min_ms: 50,
                    max_ms: 2_000,
                },
                20,
            ),
            decoder: FrameDecoder::new(),
            session: false,
            ack_due: false,
            need_hello_due: false,
            incoming: Deque::new(),
            control: Deque::new(),
            telemetry: None,
            handed_back: Deque::new(),
            last_heard: None,
            stats: LinkStats::ZERO,
        }
    }

    /// Window announced to the host.
    pub const fn window(&self) -> u8 {
        RW as u8
    }

    /// Whether a host has said hello since boot (and has not gone silent).
    pub fn has_session(&self) -> bool {
        self.session
    }

    /// Counters.
    pub fn stats(&self) -> LinkStats {
        LinkStats {
            retransmissions: self.tx.retransmissions(),
            ..self.stats
        }
    }

    /// When the last valid frame from a host arrived, session or not.
    pub fn last_heard(&self) -> Option<Millis> {
        self.last_heard
    }

    /// Starts a new session: called when the host's hello is answered.
    pub fn start_session(&mut self) {
        self.end_session();
        self.session = true;
    }

    /// Forgets the session; events the host never acknowledged are kept for
    /// [`RobotLink::take_handed_back`], answers to its requests are not (no
    /// later host asked for them).
    fn end_session(&mut self) {
        let handed_back = &mut self.handed_back;
        self.tx.reset_handing_back(|msg| {
            if let RobotMsg::Event(ev) = msg {
                // At most a window of them, and `handed_back` holds a window.
                let _ = handed_back.push_back(ev);
            }
        });
        self.rx.reset();
        self.session = false;
        self.ack_due = false;
        self.need_hello_due = false;
    }

    /// An event a dropped session did not deliver, oldest first: the robot
    /// sends it again in its next session.
    pub fn take_handed_back(&mut self) -> Option<Event> {
        self.handed_back.pop_front()
    }

    /// Whether a reliable message would be accepted now.
    pub(crate) fn can_send(&self) -> bool {
        self.session && self.tx.can_queue()
    }

    /// Whether a message of the robot's own (an event) may be queued now:
    /// it may not take the window's last slot, which stays free for the
    /// answer to a request, so a Stop that arrives is carried out at once.
    pub fn can_send_own(&self) -> bool {
        self.session && self.tx.in_flight() + 1 < self.tx.window()
    }

    /// Feeds one byte from the host, received at `now`.
    pub fn push_byte(&mut self, now: Millis, byte: u8) {
        match self.decoder.push::<HostPacket>(byte) {
            None => {}
            Some(Ok(pkt)) => {
                self.stats.frames_received += 1;
                self.on_packet(pkt, now);
            }
            Some(Err(e)) => {
                self.stats.bad_frames += 1;
                // Worth telling only where the host can act on it; garbage
                // from line noise would otherwise be echoed back as more noise.
                if matches!(e, DecodeError::Version { .. } | DecodeError::Payload) {
                    self.queue_control(RobotMsg::BadFrame(e.kind()));
                }
            }
        }
    }

    fn on_packet(&mut self, pkt: HostPacket, now: Millis) {
        if pkt.seq.is_some() != pkt.msg.is_reliable() {
            // A request without a sequence number could be neither
            // acknowledged nor told from a repeat, so it is never carried
            // out; nor is a hello or ping that claims one.
            self.stats.bad_frames += 1;
            self.queue_control(RobotMsg::BadFrame(FrameErrorKind::Payload));
            return;
        }
        // A host that cannot hear the robot goes back to sending hellos, so
        // hellos do not count as hearing from a host that is in charge: a
        // robot whose answers are lost must still stop on link loss.
        if !matches!(pkt.msg, HostMsg::Hello { .. }) {
            self.last_heard = Some(now);
        }
        match pkt.seq {
            None => {
                if self.session {
                    self.tx.on_ack(pkt.ack, now);
                }
                if pkt.msg != HostMsg::AckOnly && self.incoming.push_back(pkt.msg).is_err() {
                    // Unreliable by definition; the host repeats hellos and pings.
                }
            }
            Some(seq) => {
                if !self.session {
                    self.need_hello_due = true;
                    return;
                }
                self.tx.on_ack(pkt.ack, now);
                let _: Arrival = self.rx.on_packet(seq, pkt.msg);
                // Duplicates are acked again: the host's copy of our ack was lost.
                self.ack_due = true;
            }
        }
    }

    /// The next message to act on: hellos and pings first, then requests in
    /// order, each only once the window has room for its answer.
    pub fn poll_message(&mut self) -> Option<Incoming> {
        if let Some(msg) = self.incoming.pop_front() {
            return Some(Incoming { seq: None, msg });
        }
        if !self.can_send() {
            return None;
        }
        let seq = self.rx.next_to_pop();
        self.rx.pop().map(|msg| Incoming {
            seq: Some(seq),
            msg,
        })
    }

    fn queue_control(&mut self, msg: RobotMsg) {
        if self.control.is_full() {
            self.control.pop_front();
        }
        let _ = self.control.push_back(msg);
    }

    /// Sends a message: reliably if it is a result or event, else as soon as possible.
    ///
    /// Gives a reliable message back if the window is full or there is no
    /// session; an answer to a request from [`RobotLink::poll_message`] always
    /// finds room.
    pub fn send(&mut self, msg: RobotMsg) -> Result<(), RobotMsg> {
        if msg.is_reliable() {
            if !self.session {
                return Err(msg);
            }
            return self.tx.queue(msg).map(|_| ());
        }
        match msg {
            RobotMsg::Telemetry(t) => self.telemetry = Some(t),
            other => self.queue_control(other),
        }
        Ok(())
    }

    /// The next frame to write to the host, if any.
    pub fn poll_transmit(&mut self, now: Millis, out: &mut [u8; MAX_FRAME_LEN]) -> Option<usize> {
        if self.session && self.tx.exhausted(now) {
            // The host is gone: drop the session. A returning host says hello
            // again and gets the events this one did not take.
            self.end_session();
        }
        let (seq, msg) = if let Some(m) = self.control.pop_front() {
            (None, m)
        } else if self.need_hello_due {
            self.need_hello_due = false;
            (None, RobotMsg::NeedHello)
        } else if let Some((seq, m)) = self.tx.poll_transmit(now) {
            (Some(seq), m)
        } else if let Some(t) = self.telemetry.take() {
            (None, RobotMsg::Telemetry(t))
        } else if self.ack_due {
            (None, RobotMsg::AckOnly)
        } else {
            return None;
        };
        let pkt = RobotPacket {
            ack: self.rx.ack(),
            seq,
            msg,
        };
        let n = encode_counted(&pkt, out, &mut self.stats).ok()?;
        self.ack_due = false;
        Some(n)
    }
}

impl<const RW: usize, const TW: usize> Default for RobotLink<RW, TW> {
    fn default() -> Self {
        Self::new()
    }
}
