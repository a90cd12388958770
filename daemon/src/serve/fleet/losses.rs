//! Telemetry samples a robot sent that never reached the daemon, told from
//! the gaps in the robot's own clock between the samples that did.

/// The robots' sample period: 50 Hz, hilare's firmware's and the stock driver's, which
/// the daemon never changes.
const PERIOD_MS: u32 = 20;

/// Counts samples missing between consecutive samples of one link session.
#[derive(Debug, Clone, Default)]
pub(super) struct SampleGaps {
    last_ms: Option<u32>,
    missed: u64,
}

impl SampleGaps {
    /// Feeds a sample's robot time; returns how many samples are missing before it.
    pub(super) fn sample(&mut self, time_ms: u32) -> u64 {
        let Some(last) = self.last_ms.replace(time_ms) else {
            return 0;
        };
        let gap = time_ms.wrapping_sub(last);
        // The clock went back (a new boot), or a sample came twice: nothing to count.
        if gap == 0 || gap > u32::MAX / 2 {
            return 0;
        }
        // A sample late by less than half a period is jitter, not a loss.
        let missing = u64::from((gap + PERIOD_MS / 2) / PERIOD_MS).saturating_sub(1);
        self.missed += missing;
        missing
    }

    /// The link went down: the robot sends nothing without a session, so the
    /// gap until it is up again is not a loss.
    pub(super) fn link_down(&mut self) {
        self.last_ms = None;
    }

    /// Samples missed so far.
    pub(super) fn missed(&self) -> u64 {
        self.missed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_in_the_robots_clock_count_the_samples_missing_and_nothing_else() {
        let mut g = SampleGaps::default();
        for t in [1000, 1020, 1040, 1061, 1079] {
            assert_eq!(g.sample(t), 0, "jitter is no loss");
        }
        assert_eq!(g.sample(1160), 3, "1099, 1119, 1139 never came");
        g.link_down();
        assert_eq!(g.sample(9000), 0, "nothing is sent while the link is down");
        assert_eq!(g.sample(9100), 4);
        assert_eq!(g.sample(10), 0, "a new boot's clock");
        assert_eq!(g.missed(), 7);
    }
}
