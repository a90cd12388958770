//! Round-trip estimation and retransmission timeout, after RFC 6298.

/// Clock granularity `G` of RFC 6298, in milliseconds.
const GRANULARITY_MS: f32 = 2.0;

/// Bounds and start value of the retransmission timeout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RtoConfig {
    /// RTO before the first sample.
    pub initial_ms: u32,
    /// Smallest RTO.
    pub min_ms: u32,
    /// Largest RTO, also the cap of exponential backoff.
    pub max_ms: u32,
}

impl Default for RtoConfig {
    fn default() -> Self {
        // RFC 6298 starts at 1 s and floors at 1 s for the Internet; a serial
        // link's round trip is tens of ms, so the floor here is far lower.
        Self {
            initial_ms: 500,
            min_ms: 40,
            max_ms: 2_000,
        }
    }
}

/// Smoothed RTT, its variation, and the current timeout.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RttEstimator {
    cfg: RtoConfig,
    srtt_ms: f32,
    rttvar_ms: f32,
    rto_ms: u32,
    sampled: bool,
}

impl RttEstimator {
    /// An estimator with no samples yet.
    pub(crate) const fn new(cfg: RtoConfig) -> Self {
        // `Ord::clamp` is not const; this is the same clamp.
        let rto_ms = if cfg.initial_ms < cfg.min_ms {
            cfg.min_ms
        } else if cfg.initial_ms > cfg.max_ms {
            cfg.max_ms
        } else {
            cfg.initial_ms
        };
        Self {
            cfg,
            srtt_ms: 0.0,
            rttvar_ms: 0.0,
            rto_ms,
            sampled: false,
        }
    }

    /// Adds one RTT measurement (RFC 6298 section 2.2–2.3).
    pub(crate) fn sample(&mut self, rtt_ms: u32) {
        let r = rtt_ms as f32;
        if self.sampled {
            self.rttvar_ms = 0.75 * self.rttvar_ms + 0.25 * libm_abs(self.srtt_ms - r);
            self.srtt_ms = 0.875 * self.srtt_ms + 0.125 * r;
        } else {
            self.srtt_ms = r;
            self.rttvar_ms = r / 2.0;
            self.sampled = true;
        }
        // RFC 6298 adds max(G, 4·RTTVAR). On a steady serial link RTTVAR
        // decays to nothing and the RTO to the RTT itself, so a millisecond of
        // jitter would retransmit; a quarter of SRTT keeps a margin, as the
        // RFC's 1 s floor does on the Internet.
        let margin = (4.0 * self.rttvar_ms)
            .max(0.25 * self.srtt_ms)
            .max(GRANULARITY_MS);
        let rto = self.srtt_ms + margin;
        self.rto_ms = (rto as u32).clamp(self.cfg.min_ms, self.cfg.max_ms);
    }

    /// Doubles the timeout after a retransmission timeout (section 5.5).
    pub(crate) fn backoff(&mut self) {
        self.rto_ms = self.rto_ms.saturating_mul(2).min(self.cfg.max_ms);
    }

    /// Current retransmission timeout.
    pub(crate) fn rto_ms(&self) -> u32 {
        self.rto_ms
    }
}

fn libm_abs(x: f32) -> f32 {
    if x < 0.0 {
        -x
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_and_stays_within_bounds() {
        let mut r = RttEstimator::new(RtoConfig::default());
        assert_eq!(r.rto_ms(), 500);
        r.sample(60);
        // First sample: SRTT = R, RTTVAR = R/2, RTO = R + 4·R/2 = 3R.
        assert_eq!(r.rto_ms(), 180);
        for _ in 0..50 {
            r.sample(60);
        }
        // RTTVAR has decayed; the margin is a quarter of SRTT.
        assert_eq!(r.rto_ms(), 75);
        r.backoff();
        assert!(r.rto_ms() >= 120);
        for _ in 0..10 {
            r.backoff();
        }
        assert_eq!(r.rto_ms(), 2_000);
        let mut r = RttEstimator::new(RtoConfig::default());
        r.sample(1);
        assert_eq!(r.rto_ms(), 40, "floored");
    }
}
