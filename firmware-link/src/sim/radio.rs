//! One direction of an emulated Bluetooth serial link, acting on bytes.
//!
//! Bytes leave no faster than the baud rate allows (10 bits a byte, start
//! and stop bits included), arrive after a fixed latency, and may be lost a
//! frame at a time or have a bit flipped, as a radio would, from a seeded
//! generator. A stall holds everything back until it ends, as an RFCOMM link
//! does while the radio retries.

use std::collections::VecDeque;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How one direction of the link behaves.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RadioConfig {
    /// Serial speed; bytes take `10 / baud` seconds each.
    pub baud: u32,
    /// One-way delay on top of the serialisation time.
    pub latency_ms: u32,
    /// Probability that a whole frame (up to its 0x00 delimiter) is lost.
    pub loss: f64,
    /// Probability that a byte has one bit flipped.
    pub corrupt: f64,
}

impl Default for RadioConfig {
    fn default() -> Self {
        Self {
            baud: 115_200,
            latency_ms: 0,
            loss: 0.0,
            corrupt: 0.0,
        }
    }
}

/// Counters of what the radio did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RadioStats {
    /// Bytes put on the air.
    pub bytes_sent: u64,
    /// Frames lost.
    pub frames_dropped: u64,
    /// Bytes delivered with a flipped bit.
    pub bytes_corrupted: u64,
}

/// One direction of the link.
pub struct Radio {
    cfg: RadioConfig,
    rng: ChaCha8Rng,
    byte_ns: u64,
    busy_until_ns: u64,
    in_transit: VecDeque<(u64, u8)>,
    at_frame_start: bool,
    dropping: bool,
    stall_until_ns: u64,
    stats: RadioStats,
}

impl Radio {
    /// A radio with its own seeded generator.
    pub fn new(cfg: RadioConfig, seed: u64) -> Self {
        Self {
            cfg,
            rng: ChaCha8Rng::seed_from_u64(seed),
            byte_ns: if cfg.baud == 0 {
                0
            } else {
                10_000_000_000 / cfg.baud as u64
            },
            busy_until_ns: 0,
            in_transit: VecDeque::new(),
            at_frame_start: true,
            dropping: false,
            stall_until_ns: 0,
            stats: RadioStats::default(),
        }
    }

    /// Counters.
    pub fn stats(&self) -> RadioStats {
        self.stats
    }

    /// When the last byte handed over so far will have left the sender.
    pub fn busy_until_ns(&self) -> u64 {
        self.busy_until_ns
    }

    /// Hands bytes to the radio at time `now_ns`.
    pub fn send(&mut self, now_ns: u64, bytes: &[u8]) {
        let latency_ns = self.cfg.latency_ms as u64 * 1_000_000;
        for &b in bytes {
            if self.at_frame_start {
                self.dropping = self.cfg.loss > 0.0 && self.rng.random_bool(self.cfg.loss.min(1.0));
                if self.dropping {
                    self.stats.frames_dropped += 1;
                }
                self.at_frame_start = false;
            }
            let start = self.busy_until_ns.max(now_ns);
            self.busy_until_ns = start + self.byte_ns;
            self.stats.bytes_sent += 1;
            if b == 0 {
                self.at_frame_start = true;
            }
            if self.dropping {
                // A lost frame still took its time on the air.
                continue;
            }
            let mut out = b;
            if self.cfg.corrupt > 0.0 && self.rng.random_bool(self.cfg.corrupt.min(1.0)) {
                out ^= 1 << self.rng.random_range(0..8u32);
                self.stats.bytes_corrupted += 1;
            }
            self.in_transit
                .push_back((self.busy_until_ns + latency_ns, out));
        }
    }

    /// Holds back every byte until `until_ns`.
    pub fn stall_until(&mut self, until_ns: u64) {
        self.stall_until_ns = self.stall_until_ns.max(until_ns);
    }

    /// Appends to `out` every byte that has arrived by `now_ns`.
    pub fn recv(&mut self, now_ns: u64, out: &mut Vec<u8>) {
        if now_ns < self.stall_until_ns {
            return;
        }
        while let Some(&(at, b)) = self.in_transit.front() {
            if at > now_ns {
                break;
            }
            out.push(b);
            self.in_transit.pop_front();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_leave_at_the_baud_rate_and_arrive_after_latency() {
        let mut r = Radio::new(
            RadioConfig {
                baud: 10_000,
                latency_ms: 30,
                ..RadioConfig::default()
            },
            1,
        );
        r.send(0, &[1, 2, 3, 0]);
        // 1 ms a byte at 10 kbaud; the last arrives at 4 ms + 30 ms.
        let mut out = Vec::new();
        r.recv(30_999_999, &mut out);
        assert!(out.is_empty());
        r.recv(31_000_000, &mut out);
        assert_eq!(out, vec![1]);
        r.recv(34_000_000, &mut out);
        assert_eq!(out, vec![1, 2, 3, 0]);
    }

    #[test]
    fn loss_drops_whole_frames_and_corruption_flips_bits() {
        let mut r = Radio::new(
            RadioConfig {
                baud: 0,
                loss: 0.5,
                ..RadioConfig::default()
            },
            3,
        );
        let frame = [5u8, 6, 7, 0];
        for _ in 0..1000 {
            r.send(0, &frame);
        }
        let mut out = Vec::new();
        r.recv(1, &mut out);
        assert_eq!(out.len() % 4, 0);
        assert!(out.chunks(4).all(|c| c == frame));
        let frames = out.len() / 4;
        assert!((400..600).contains(&frames), "{frames}");
        assert_eq!(r.stats().frames_dropped as usize, 1000 - frames);

        let mut r = Radio::new(
            RadioConfig {
                baud: 0,
                corrupt: 0.1,
                ..RadioConfig::default()
            },
            4,
        );
        r.send(0, &[0x55; 10_000]);
        let mut out = Vec::new();
        r.recv(1, &mut out);
        let flipped = out.iter().filter(|&&b| b != 0x55).count();
        assert!(out.iter().all(|b| (b ^ 0x55).count_ones() <= 1));
        assert!((800..1200).contains(&flipped), "{flipped}");
    }

    #[test]
    fn a_stall_holds_bytes_back() {
        let mut r = Radio::new(
            RadioConfig {
                baud: 0,
                ..RadioConfig::default()
            },
            1,
        );
        r.stall_until(2_000_000_000);
        r.send(0, &[1, 2]);
        let mut out = Vec::new();
        r.recv(1_999_999_999, &mut out);
        assert!(out.is_empty());
        r.recv(2_000_000_000, &mut out);
        assert_eq!(out, vec![1, 2]);
    }
}
