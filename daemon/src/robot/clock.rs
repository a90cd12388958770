//! The clock a robot link runs on: the wall clock, or, for tests, a faster one.
//!
//! Everything both ends of a link time (heartbeats, retransmissions, the
//! robot's link-loss stop, the stock driver's control cycle, the emulator's
//! virtual time) is measured on this clock, so a link whose emulated robot
//! runs `scale` times faster than real time keeps the same timing in robot
//! seconds. The one wall-clock-to-link-time clock of the daemon; the other
//! clock, `serve::log::clock::RobotClock`, is not a clock but an estimate of
//! a robot's clock offset from its samples.

use std::time::{Duration, Instant};

/// `scale` as a link clock runs it: anything not finite and positive is 1 (real time).
pub fn effective_scale(scale: f64) -> f64 {
    if scale.is_finite() && scale > 0.0 {
        scale
    } else {
        1.0
    }
}

/// Milliseconds since the clock started: wall-clock time times a scale.
#[derive(Clone, Copy, Debug)]
pub struct LinkClock {
    epoch: Instant,
    scale: f64,
}

impl LinkClock {
    /// A clock starting now, running `scale` link seconds per wall second
    /// (1 for real robots; anything not finite and positive counts as 1).
    pub fn start(scale: f64) -> Self {
        Self {
            epoch: Instant::now(),
            scale: effective_scale(scale),
        }
    }

    /// Link milliseconds since the start.
    pub fn ms(&self) -> u64 {
        (self.epoch.elapsed().as_secs_f64() * 1000.0 * self.scale) as u64
    }

    /// The wall-clock time this long on the link takes.
    pub fn wall(&self, ms: u64) -> Duration {
        Duration::from_secs_f64(ms as f64 / 1000.0 / self.scale)
    }

    /// The wall-clock instant at which the clock reads `ms`.
    pub fn instant_at(&self, ms: u64) -> Instant {
        self.epoch + self.wall(ms)
    }
}

#[cfg(test)]
mod tests {
    use super::LinkClock;

    #[test]
    fn a_scaled_clock_runs_faster_and_wakes_earlier() {
        let real = LinkClock::start(1.0);
        let fast = LinkClock::start(10.0);
        assert_eq!(fast.wall(1_000), std::time::Duration::from_millis(100));
        assert_eq!(real.wall(1_000), std::time::Duration::from_millis(1_000));
        assert_eq!(
            fast.instant_at(500) - fast.instant_at(0),
            std::time::Duration::from_millis(50)
        );
        // Nonsense scales are real time, never a clock that stands still.
        assert_eq!(LinkClock::start(0.0).wall(7), real.wall(7));
        assert_eq!(LinkClock::start(f64::NAN).wall(7), real.wall(7));
    }
}
