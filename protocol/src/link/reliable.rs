//! Selective-repeat reliable channel: a sender and a receiver, each a window
//! of `W` packets (a power of two, at most [`MAX_WINDOW`]).
//!
//! The receiver delivers in order and suppresses duplicates; its [`Ack`]
//! carries the next sequence number it expects and a bitmap of what it holds
//! beyond that. The sender retransmits a packet when its timeout (from the
//! RTT estimate) expires, or at once when packets sent after it have been
//! selectively acked (fast retransmit), so one loss costs about one round
//! trip instead of a timeout.

use super::rtt::{RtoConfig, RttEstimator};
use super::{seq_diff, MAX_WINDOW};
use crate::{Ack, Millis};

/// Later packets selectively acked before a hole is taken as lost.
const FAST_RETRANSMIT_THRESHOLD: u16 = 2;

/// What happened to a packet offered to a [`Receiver`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arrival {
    /// New, stored for in-order delivery.
    Accepted,
    /// Seen before; dropped (its ack is still owed).
    Duplicate,
    /// Too far ahead of the window; dropped.
    OutOfWindow,
}

/// The receiving half: in-order delivery from a window of `W` slots.
///
/// What arrived is acknowledged at once, but stays in its slot until the
/// owner takes it with [`Receiver::pop`]: an owner with no room to act on a
/// packet leaves it there, the window stays closed behind it, and the peer
/// waits (backpressure) instead of either end dropping anything.
pub struct Receiver<T, const W: usize> {
    /// Next sequence number to hand to the owner.
    read: u16,
    /// Next sequence number not yet received (everything from `read` to it is held).
    next: u16,
    slots: [Option<T>; W],
}

impl<T, const W: usize> Receiver<T, W> {
    /// A receiver expecting sequence number 0.
    pub const fn new() -> Self {
        const { assert!(W.is_power_of_two() && W <= MAX_WINDOW) };
        Self {
            read: 0,
            next: 0,
            slots: [const { None }; W],
        }
    }

    /// Forgets everything and expects sequence number 0 again (a new session).
    pub(crate) fn reset(&mut self) {
        self.read = 0;
        self.next = 0;
        for s in &mut self.slots {
            *s = None;
        }
    }

    /// Offers one reliable packet.
    pub fn on_packet(&mut self, seq: u16, msg: T) -> Arrival {
        if seq_diff(seq, self.next) < 0 {
            return Arrival::Duplicate;
        }
        if seq_diff(seq, self.read) as usize >= W {
            return Arrival::OutOfWindow;
        }
        let slot = &mut self.slots[seq as usize % W];
        if slot.is_some() {
            return Arrival::Duplicate;
        }
        *slot = Some(msg);
        while (self.next.wrapping_sub(self.read) as usize) < W
            && self.slots[self.next as usize % W].is_some()
        {
            self.next = self.next.wrapping_add(1);
        }
        Arrival::Accepted
    }

    /// The next packet in order, if it has arrived.
    pub fn pop(&mut self) -> Option<T> {
        if self.read == self.next {
            return None;
        }
        let msg = self.slots[self.read as usize % W].take()?;
        self.read = self.read.wrapping_add(1);
        Some(msg)
    }

    /// Sequence number of the packet [`Receiver::pop`] returns next.
    pub(crate) fn next_to_pop(&self) -> u16 {
        self.read
    }

    /// Whether a received packet waits to be popped.
    #[cfg(test)]
    pub(crate) fn has_ready(&self) -> bool {
        self.read != self.next
    }

    /// Received packets waiting to be popped.
    #[cfg(test)]
    pub(crate) fn ready(&self) -> u16 {
        self.next.wrapping_sub(self.read)
    }

    /// The acknowledgement to send back.
    pub fn ack(&self) -> Ack {
        let mut sack = 0u16;
        for i in 0..(W - 1).min(16) {
            let seq = self.next.wrapping_add(1 + i as u16);
            if seq_diff(seq, self.read) as usize >= W {
                break;
            }
            if self.slots[seq as usize % W].is_some() {
                sack |= 1 << i;
            }
        }
        Ack {
            next: self.next,
            sack,
        }
    }
}

impl<T, const W: usize> Default for Receiver<T, W> {
    fn default() -> Self {
        Self::new()
    }
}

struct Slot<T> {
    msg: T,
    /// When it was last sent; `None` while it waits to be (re)sent.
    sent_at: Option<Millis>,
    first_sent: Millis,
    transmissions: u8,
    sacked: bool,
    fast_retransmitted: bool,
}

/// What an ack did on the sender.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct AckOutcome {
    /// Packets newly acknowledged in order.
    pub newly_acked: u16,
    /// Packets marked lost for fast retransmission.
    pub marked_lost: u16,
}

/// The sending half: keeps up to `window` packets in flight.
pub(crate) struct Sender<T: Clone, const W: usize> {
    base: u16,
    next_seq: u16,
    slots: [Option<Slot<T>>; W],
    window: u16,
    rtt: RttEstimator,
    max_transmissions: u8,
    retransmissions: u64,
}

impl<T: Clone, const W: usize> Sender<T, W> {
    /// A sender starting at sequence number 0 with window `W`.
    pub(crate) const fn new(rto: RtoConfig, max_transmissions: u8) -> Self {
        const { assert!(W.is_power_of_two() && W <= MAX_WINDOW) };
        Self {
            base: 0,
            next_seq: 0,
            slots: [const { None }; W],
            window: W as u16,
            rtt: RttEstimator::new(rto),
            max_transmissions: if max_transmissions == 0 {
                1
            } else {
                max_transmissions
            },
            retransmissions: 0,
        }
    }

    /// Drops everything in flight and starts again at sequence number 0.
    pub(crate) fn reset(&mut self) {
        self.base = 0;
        self.next_seq = 0;
        for s in &mut self.slots {
            *s = None;
        }
    }

    /// Limits the packets in flight to `window` (at least 1, at most `W`).
    pub(crate) fn set_window(&mut self, window: u16) {
        self.window = window.clamp(1, W as u16);
    }

    /// Packets in flight or waiting to be sent.
    pub(crate) fn in_flight(&self) -> u16 {
        self.next_seq.wrapping_sub(self.base)
    }

    /// Packets it may keep in flight.
    pub(crate) fn window(&self) -> u16 {
        self.window
    }

    /// Whether another packet may be queued now.
    pub(crate) fn can_queue(&self) -> bool {
        self.in_flight() < self.window
    }

    /// Whether some queued packet waits for its first or next transmission.
    pub(crate) fn has_unsent(&self) -> bool {
        self.slots.iter().flatten().any(|s| s.sent_at.is_none())
    }

    /// Whether everything queued has been acknowledged.
    #[cfg(test)]
    pub(crate) fn is_idle(&self) -> bool {
        self.in_flight() == 0
    }

    /// Queues a packet; gives it back if the window is full.
    pub(crate) fn queue(&mut self, msg: T) -> Result<u16, T> {
        if !self.can_queue() {
            return Err(msg);
        }
        let seq = self.next_seq;
        self.slots[seq as usize % W] = Some(Slot {
            msg,
            sent_at: None,
            first_sent: Millis::ZERO,
            transmissions: 0,
            sacked: false,
            fast_retransmitted: false,
        });
        self.next_seq = seq.wrapping_add(1);
        Ok(seq)
    }

    /// Whether `seq` has been acknowledged (in order or selectively).
    pub(crate) fn is_acked(&self, seq: u16) -> bool {
        if seq_diff(seq, self.base) < 0 {
            return true;
        }
        if seq_diff(seq, self.next_seq) >= 0 {
            return false;
        }
        self.slots[seq as usize % W]
            .as_ref()
            .is_some_and(|s| s.sacked)
    }

    /// Applies an acknowledgement from the peer.
    pub(crate) fn on_ack(&mut self, ack: Ack, now: Millis) -> AckOutcome {
        let mut out = AckOutcome::default();
        // An ack beyond what was ever sent is bogus (e.g. from an old session).
        if seq_diff(ack.next, self.next_seq) > 0 {
            return out;
        }
        while seq_diff(ack.next, self.base) > 0 {
            if let Some(slot) = self.slots[self.base as usize % W].take() {
                self.sample(&slot, now);
            }
            self.base = self.base.wrapping_add(1);
            out.newly_acked += 1;
        }
        let mut highest_sacked: Option<u16> = None;
        for i in 0..16u16 {
            if ack.sack & (1 << i) == 0 {
                continue;
            }
            let seq = ack.next.wrapping_add(1 + i);
            if seq_diff(seq, self.next_seq) >= 0 {
                break;
            }
            let idx = seq as usize % W;
            let sample = match self.slots[idx].as_mut() {
                Some(slot) if !slot.sacked => {
                    slot.sacked = true;
                    true
                }
                _ => false,
            };
            if sample {
                if let Some(slot) = self.slots[idx].as_ref() {
                    let (t, n) = (slot.first_sent, slot.transmissions);
                    if n == 1 {
                        self.rtt.sample(now.saturating_since(t));
                    }
                }
            }
            highest_sacked = Some(seq);
        }
        if let Some(high) = highest_sacked {
            let mut seq = self.base;
            while seq_diff(high, seq) > 0 {
                let sacked_above = self.sacked_between(seq, high);
                if let Some(slot) = self.slots[seq as usize % W].as_mut() {
                    if !slot.sacked
                        && !slot.fast_retransmitted
                        && slot.sent_at.is_some()
                        && sacked_above >= FAST_RETRANSMIT_THRESHOLD
                    {
                        slot.fast_retransmitted = true;
                        slot.sent_at = None;
                        out.marked_lost += 1;
                    }
                }
                seq = seq.wrapping_add(1);
            }
        }
        out
    }

    fn sacked_between(&self, after: u16, upto: u16) -> u16 {
        let mut n = 0;
        let mut s = after.wrapping_add(1);
        while seq_diff(upto, s) >= 0 {
            if self.slots[s as usize % W]
                .as_ref()
                .is_some_and(|x| x.sacked)
            {
                n += 1;
            }
            s = s.wrapping_add(1);
        }
        n
    }

    fn sample(&mut self, slot: &Slot<T>, now: Millis) {
        // Karn's rule: a retransmitted packet's ack cannot say which copy it acks.
        if slot.transmissions == 1 && !slot.sacked {
            self.rtt.sample(now.saturating_since(slot.first_sent));
        }
    }

    /// The next packet to put on the wire: new or lost ones first, then timed-out ones.
    pub(crate) fn poll_transmit(&mut self, now: Millis) -> Option<(u16, T)> {
        let rto = self.rtt.rto_ms();
        let mut timed_out = None;
        let mut seq = self.base;
        while seq != self.next_seq {
            if let Some(slot) = self.slots[seq as usize % W].as_ref() {
                match slot.sent_at {
                    None => return Some(self.transmit(seq, now)),
                    Some(at) if !slot.sacked && timed_out.is_none() && now.reached(at + rto) => {
                        timed_out = Some(seq)
                    }
                    _ => {}
                }
            }
            seq = seq.wrapping_add(1);
        }
        let seq = timed_out?;
        self.rtt.backoff();
        Some(self.transmit(seq, now))
    }

    fn transmit(&mut self, seq: u16, now: Millis) -> (u16, T) {
        let slot = self.slots[seq as usize % W]
            .as_mut()
            .expect("transmit is only called for occupied slots");
        if slot.transmissions == 0 {
            slot.first_sent = now;
        } else {
            self.retransmissions += 1;
        }
        slot.transmissions = slot.transmissions.saturating_add(1);
        slot.sent_at = Some(now);
        (seq, slot.msg.clone())
    }

    /// When the earliest retransmission timeout expires, if anything is in flight.
    pub(crate) fn next_timeout(&self) -> Option<Millis> {
        let rto = self.rtt.rto_ms();
        self.slots
            .iter()
            .flatten()
            .filter(|s| !s.sacked)
            .filter_map(|s| s.sent_at)
            .map(|at| at + rto)
            .reduce(Millis::earliest)
    }

    /// Whether some packet has been sent `max_transmissions` times unacknowledged
    /// and has timed out again: the peer is not getting through.
    pub(crate) fn exhausted(&self, now: Millis) -> bool {
        let rto = self.rtt.rto_ms();
        self.slots.iter().flatten().any(|s| {
            !s.sacked
                && s.transmissions >= self.max_transmissions
                && s.sent_at.is_some_and(|at| now.reached(at + rto))
        })
    }

    /// Whether `seq` has been acknowledged cumulatively: the peer delivered
    /// it and everything before it, so no later session reset can lose it.
    #[cfg(test)]
    pub(crate) fn is_delivered(&self, seq: u16) -> bool {
        seq_diff(seq, self.base) < 0
    }

    /// Hands every packet not yet acknowledged cumulatively to `keep`, oldest
    /// first, then starts again at sequence number 0 as [`Sender::reset`] does.
    pub(crate) fn reset_handing_back(&mut self, mut keep: impl FnMut(T)) {
        let mut seq = self.base;
        while seq != self.next_seq {
            if let Some(slot) = self.slots[seq as usize % W].take() {
                keep(slot.msg);
            }
            seq = seq.wrapping_add(1);
        }
        self.reset();
    }

    /// Reliable packets sent more than once.
    pub(crate) fn retransmissions(&self) -> u64 {
        self.retransmissions
    }

    /// The round-trip estimator.
    #[cfg(test)]
    pub(crate) fn rtt(&self) -> &RttEstimator {
        &self.rtt
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ms: u32) -> Millis {
        Millis::from_ms(ms)
    }

    type S = Sender<u32, 8>;
    type R = Receiver<u32, 8>;

    fn cfg() -> RtoConfig {
        RtoConfig {
            initial_ms: 100,
            min_ms: 20,
            max_ms: 1000,
        }
    }

    #[test]
    fn in_order_delivery_with_duplicates_and_reordering() {
        let mut r = R::new();
        assert_eq!(r.on_packet(1, 11), Arrival::Accepted);
        assert_eq!(r.pop(), None, "0 is missing");
        assert_eq!(r.ack(), Ack { next: 0, sack: 0b1 });
        assert_eq!(r.on_packet(0, 10), Arrival::Accepted);
        assert_eq!(r.on_packet(0, 10), Arrival::Duplicate);
        assert_eq!(r.pop(), Some(10));
        assert_eq!(r.pop(), Some(11));
        assert_eq!(r.pop(), None);
        assert_eq!(r.on_packet(1, 11), Arrival::Duplicate);
        assert_eq!(r.on_packet(10, 0), Arrival::OutOfWindow);
        assert_eq!(r.ack(), Ack { next: 2, sack: 0 });
    }

    #[test]
    fn window_limits_what_is_in_flight() {
        let mut s = S::new(cfg(), 5);
        s.set_window(3);
        for i in 0..3 {
            assert_eq!(s.queue(i), Ok(i as u16));
        }
        assert_eq!(s.queue(9), Err(9));
        for i in 0..3 {
            assert_eq!(s.poll_transmit(t(0)), Some((i, i as u32)));
        }
        assert_eq!(s.poll_transmit(t(1)), None);
        let out = s.on_ack(Ack { next: 2, sack: 0 }, t(30));
        assert_eq!(out.newly_acked, 2);
        assert!(s.is_acked(0) && s.is_acked(1) && !s.is_acked(2));
        assert!(s.can_queue());
    }

    #[test]
    fn timeout_retransmits_with_backoff() {
        let mut s = S::new(cfg(), 3);
        s.queue(7).expect("room");
        assert_eq!(s.poll_transmit(t(0)), Some((0, 7)));
        assert_eq!(s.poll_transmit(t(99)), None);
        assert_eq!(s.next_timeout(), Some(t(100)));
        assert_eq!(s.poll_transmit(t(100)), Some((0, 7)));
        assert_eq!(s.retransmissions(), 1);
        assert_eq!(s.rtt().rto_ms(), 200, "backed off");
        assert_eq!(s.poll_transmit(t(299)), None);
        assert_eq!(s.poll_transmit(t(300)), Some((0, 7)));
        assert!(!s.exhausted(t(300)));
        assert!(s.exhausted(t(300 + 400)));
    }

    #[test]
    fn selective_ack_triggers_fast_retransmit_of_the_hole() {
        let mut s = S::new(cfg(), 5);
        for i in 0..5 {
            s.queue(i).expect("room");
            s.poll_transmit(t(0));
        }
        // 1 was lost; 2, 3, 4 arrived.
        let out = s.on_ack(
            Ack {
                next: 1,
                sack: 0b111,
            },
            t(10),
        );
        assert_eq!(out.newly_acked, 1);
        assert_eq!(out.marked_lost, 1);
        assert_eq!(
            s.poll_transmit(t(11)),
            Some((1, 1)),
            "resent before any timeout"
        );
        assert_eq!(s.poll_transmit(t(12)), None);
        let out = s.on_ack(Ack { next: 5, sack: 0 }, t(20));
        assert_eq!(out.newly_acked, 4);
        assert!(s.is_idle());
    }

    #[test]
    fn sender_and_receiver_agree_over_a_lossy_channel() {
        // Deterministic loss pattern: every third data packet and every fourth ack lost.
        let mut s = Sender::<u32, 8>::new(cfg(), 50);
        let mut r = Receiver::<u32, 8>::new();
        let mut delivered = heapless::Vec::<u32, 64>::new();
        let mut next = 0u32;
        let (mut sent, mut acks) = (0u32, 0u32);
        let mut now = 0u32;
        while delivered.len() < 40 && now < 100_000 {
            while next < 40 && s.can_queue() {
                s.queue(next).expect("room");
                next += 1;
            }
            while let Some((seq, msg)) = s.poll_transmit(t(now)) {
                sent += 1;
                if sent % 3 != 0 {
                    r.on_packet(seq, msg);
                    while let Some(m) = r.pop() {
                        delivered.push(m).expect("capacity");
                    }
                    acks += 1;
                    if acks % 4 != 0 {
                        s.on_ack(r.ack(), t(now + 5));
                    }
                }
            }
            now += 5;
        }
        let expected: heapless::Vec<u32, 64> = (0..40).collect();
        assert_eq!(delivered, expected);
    }

    #[test]
    fn sequence_numbers_wrap() {
        let mut s = Sender::<u32, 4>::new(cfg(), 5);
        let mut r = Receiver::<u32, 4>::new();
        for i in 0..70_000u32 {
            s.queue(i).expect("room");
            let (seq, m) = s.poll_transmit(t(i)).expect("sends");
            assert_eq!(r.on_packet(seq, m), Arrival::Accepted);
            assert_eq!(r.pop(), Some(i));
            s.on_ack(r.ack(), t(i));
            assert!(s.is_idle());
        }
    }

    #[test]
    fn a_held_packet_is_acked_and_closes_the_window_until_popped() {
        let mut r = Receiver::<u32, 4>::new();
        for seq in 0..4 {
            assert_eq!(r.on_packet(seq, seq as u32), Arrival::Accepted);
        }
        // Nothing popped yet: all four are acknowledged, and held.
        assert_eq!(r.ack(), Ack { next: 4, sack: 0 });
        assert_eq!(r.on_packet(4, 4), Arrival::OutOfWindow);
        assert_eq!(r.on_packet(2, 2), Arrival::Duplicate);
        assert_eq!((r.next_to_pop(), r.ready()), (0, 4));
        assert_eq!(r.pop(), Some(0));
        assert_eq!(r.on_packet(4, 4), Arrival::Accepted);
        assert_eq!(r.ack(), Ack { next: 5, sack: 0 });
        let popped: heapless::Vec<u32, 8> = core::iter::from_fn(|| r.pop()).collect();
        assert_eq!(&popped[..], &[1, 2, 3, 4]);
        assert!(!r.has_ready());
    }

    #[test]
    fn timers_order_across_the_clock_wrap() {
        let mut s = S::new(cfg(), 5);
        let before = Millis::from_ms(u32::MAX - 150);
        s.queue(1).expect("room");
        s.queue(2).expect("room");
        assert_eq!(s.poll_transmit(before), Some((0, 1)));
        // The second goes out after the wrap; the first still times out first.
        assert_eq!(s.poll_transmit(before + 200), Some((1, 2)));
        assert_eq!(s.next_timeout(), Some(before + 100));
        assert!(s.poll_transmit(before + 99).is_none());
        assert_eq!(s.poll_transmit(before + 200), Some((0, 1)), "timed out");
        s.on_ack(Ack { next: 2, sack: 0 }, before + 230);
        assert!(s.is_idle() && s.is_delivered(1) && !s.is_delivered(2));
    }

    #[test]
    fn a_reset_hands_back_what_was_not_delivered() {
        let mut s = S::new(cfg(), 5);
        for i in 0..4 {
            s.queue(i).expect("room");
            s.poll_transmit(t(0));
        }
        s.on_ack(
            Ack {
                next: 1,
                sack: 0b10,
            },
            t(5),
        );
        let mut back = heapless::Vec::<u32, 8>::new();
        s.reset_handing_back(|m| back.push(m).expect("room"));
        assert_eq!(&back[..], &[1, 2, 3], "a selective ack is no delivery");
        assert!(s.is_idle());
    }
}
