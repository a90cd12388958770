//! Plan store: the plan the robot runs and a spare buffer that receives the next one.
//!
//! A new plan is written into the spare buffer chunk by chunk, in any order
//! and with repeats. Only a commit whose count and CRC-32 match swaps it in;
//! until then the stored plan is untouched and may keep running.

use hilare_protocol::{coordinate_ok, ErrorCode, PlanCrc, PlanInfo, Waypoint};

const WORD_BITS: usize = 32;

/// Word and bit of waypoint `i` in the received-bitmap.
const fn bit_of(i: usize) -> (usize, u32) {
    (i / WORD_BITS, 1 << (i % WORD_BITS))
}

/// Outcome of a successful commit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Committed {
    /// The received plan replaced the stored one.
    New(PlanInfo),
    /// The same plan was already stored (a repeated commit).
    AlreadyStored(PlanInfo),
}

impl Committed {
    /// The plan now stored.
    pub(crate) fn info(&self) -> PlanInfo {
        match *self {
            Self::New(i) | Self::AlreadyStored(i) => i,
        }
    }
}

/// Two plan buffers of `CAP` waypoints each.
pub(crate) struct PlanStore<const CAP: usize> {
    bufs: [[Waypoint; CAP]; 2],
    active: usize,
    stored: Option<PlanInfo>,
    receiving: Option<Receiving>,
    received: [u32; 128],
    /// CRC of the received plan's first `hashed` waypoints, hashed as they come.
    prefix: PlanCrc,
    hashed: u16,
}

#[derive(Clone, Copy, Debug)]
struct Receiving {
    plan_id: u32,
    count: u16,
    received: u16,
}

impl<const CAP: usize> PlanStore<CAP> {
    /// Words of the received-bitmap actually used; `CAP` must fit in 4096.
    const WORDS: usize = CAP.div_ceil(WORD_BITS);

    /// An empty store.
    pub(crate) const fn new() -> Self {
        const { assert!(CAP <= 128 * WORD_BITS && CAP <= u16::MAX as usize && CAP > 0) };
        Self {
            bufs: [[Waypoint::new(0.0, 0.0); CAP]; 2],
            active: 0,
            stored: None,
            receiving: None,
            received: [0; 128],
            prefix: PlanCrc::new(),
            hashed: 0,
        }
    }

    /// Most waypoints a plan may have.
    pub(crate) const fn capacity(&self) -> u16 {
        CAP as u16
    }

    /// The stored plan's identity, if there is one.
    pub(crate) fn info(&self) -> Option<PlanInfo> {
        self.stored
    }

    /// The stored plan's waypoints (empty if none).
    pub(crate) fn waypoints(&self) -> &[Waypoint] {
        match self.stored {
            Some(info) => &self.bufs[self.active][..info.count as usize],
            None => &[],
        }
    }

    /// Starts receiving `plan_id` of `count` waypoints, dropping any partial upload.
    pub(crate) fn begin(&mut self, plan_id: u32, count: u16) -> Result<(), ErrorCode> {
        if count == 0 || count as usize > CAP {
            return Err(ErrorCode::PlanSize {
                capacity: CAP as u16,
            });
        }
        self.received[..Self::WORDS].fill(0);
        self.prefix = PlanCrc::new();
        self.hashed = 0;
        self.receiving = Some(Receiving {
            plan_id,
            count,
            received: 0,
        });
        Ok(())
    }

    /// Stores one chunk into the spare buffer; repeats are harmless.
    pub(crate) fn chunk(
        &mut self,
        plan_id: u32,
        first_index: u16,
        waypoints: &[Waypoint],
    ) -> Result<(), ErrorCode> {
        let rx = match self.receiving.as_mut() {
            Some(rx) if rx.plan_id == plan_id => rx,
            _ => return Err(ErrorCode::UnknownPlan),
        };
        let start = first_index as usize;
        let end = start + waypoints.len();
        if end > rx.count as usize {
            return Err(ErrorCode::ChunkOutOfRange);
        }
        if waypoints
            .iter()
            .any(|w| !coordinate_ok(w.x_mm) || !coordinate_ok(w.y_mm))
        {
            return Err(ErrorCode::BadWaypoint);
        }
        let spare = 1 - self.active;
        let hashed = self.hashed as usize;
        // A repeat that changes waypoints already hashed (no host does that,
        // but the store must not trust it) starts the hash again.
        if start < hashed
            && self.bufs[spare][start..end.min(hashed)] != waypoints[..end.min(hashed) - start]
        {
            self.prefix = PlanCrc::new();
            self.hashed = 0;
        }
        self.bufs[spare][start..end].copy_from_slice(waypoints);
        for i in start..end {
            let (word, bit) = bit_of(i);
            if self.received[word] & bit == 0 {
                self.received[word] |= bit;
                rx.received += 1;
            }
        }
        self.hash_received_prefix();
        Ok(())
    }

    /// Hashes the waypoints received in order so far, so that the commit of
    /// a large plan finds its CRC (nearly) done instead of computing it in
    /// one go: on the robot, that is what keeps the 1 ms tick short.
    fn hash_received_prefix(&mut self) {
        let spare = 1 - self.active;
        let count = self.receiving.map_or(0, |rx| rx.count as usize);
        let mut i = self.hashed as usize;
        while i < count && {
            let (word, bit) = bit_of(i);
            self.received[word] & bit != 0
        } {
            self.prefix.update(&self.bufs[spare][i]);
            i += 1;
        }
        self.hashed = i as u16;
    }

    /// Swaps the received plan in if it is whole and its CRC matches.
    pub(crate) fn commit(
        &mut self,
        plan_id: u32,
        count: u16,
        crc32: u32,
    ) -> Result<Committed, ErrorCode> {
        // Re-committing what is already stored is an idempotent success, so a
        // host whose first ack was lost can simply ask again.
        if let Some(info) = self.stored {
            if info.plan_id == plan_id
                && info.count == count
                && info.crc32 == crc32
                && self.receiving.is_none()
            {
                return Ok(Committed::AlreadyStored(info));
            }
        }
        let rx = match self.receiving {
            Some(rx) if rx.plan_id == plan_id && rx.count == count => rx,
            _ => return Err(ErrorCode::UnknownPlan),
        };
        if rx.received != rx.count {
            return Err(ErrorCode::IncompletePlan {
                received: rx.received,
            });
        }
        let spare = 1 - self.active;
        // Every waypoint is in, so this hashes up to the last one.
        self.hash_received_prefix();
        debug_assert_eq!(self.hashed, count);
        // Taken either way: after a mismatch the received plan stays, and a
        // second commit hashes it again from the start.
        let actual = core::mem::replace(&mut self.prefix, PlanCrc::new()).finish();
        self.hashed = 0;
        if actual != crc32 {
            return Err(ErrorCode::CrcMismatch { actual });
        }
        self.active = spare;
        let info = PlanInfo {
            plan_id,
            count,
            crc32,
        };
        self.stored = Some(info);
        self.receiving = None;
        Ok(Committed::New(info))
    }
}

impl<const CAP: usize> Default for PlanStore<CAP> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use hilare_protocol::plan_crc32;
    use proptest::prelude::*;

    use super::*;

    fn wps(n: usize, offset: f32) -> [Waypoint; 16] {
        let mut out = [Waypoint::default(); 16];
        for (i, w) in out.iter_mut().enumerate().take(n) {
            *w = Waypoint::new(i as f32 + offset, 2.0 * i as f32);
        }
        out
    }

    #[test]
    fn out_of_order_chunks_commit_with_matching_crc() {
        let mut s = PlanStore::<16>::new();
        let plan = wps(10, 0.0);
        s.begin(7, 10).expect("fits");
        s.chunk(7, 6, &plan[6..10]).expect("ok");
        s.chunk(7, 0, &plan[0..6]).expect("ok");
        s.chunk(7, 0, &plan[0..3]).expect("repeat is fine");
        let crc = plan_crc32(&plan[..10]);
        let info = s.commit(7, 10, crc).expect("commits");
        assert!(matches!(info, Committed::New(i) if i.count == 10));
        assert!(matches!(
            s.commit(7, 10, crc),
            Ok(Committed::AlreadyStored(_))
        ));
        assert_eq!(s.waypoints(), &plan[..10]);
    }

    #[test]
    fn partial_or_corrupt_upload_never_replaces_the_stored_plan() {
        let mut s = PlanStore::<16>::new();
        let old = wps(4, 0.0);
        s.begin(1, 4).expect("fits");
        s.chunk(1, 0, &old[..4]).expect("ok");
        s.commit(1, 4, plan_crc32(&old[..4])).expect("commits");

        let new = wps(8, 100.0);
        s.begin(2, 8).expect("fits");
        s.chunk(2, 0, &new[..5]).expect("ok");
        assert_eq!(
            s.commit(2, 8, plan_crc32(&new[..8])),
            Err(ErrorCode::IncompletePlan { received: 5 })
        );
        assert_eq!(s.waypoints(), &old[..4]);
        let mut bad = new;
        bad[6].x_mm += 1.0;
        s.chunk(2, 5, &bad[5..8]).expect("ok");
        assert!(matches!(
            s.commit(2, 8, plan_crc32(&new[..8])),
            Err(ErrorCode::CrcMismatch { .. })
        ));
        assert_eq!(s.waypoints(), &old[..4]);
        assert_eq!(s.info().map(|i| i.plan_id), Some(1));
    }

    #[test]
    fn limits_are_enforced() {
        let mut s = PlanStore::<16>::new();
        assert_eq!(s.begin(1, 17), Err(ErrorCode::PlanSize { capacity: 16 }));
        assert_eq!(s.begin(1, 0), Err(ErrorCode::PlanSize { capacity: 16 }));
        s.begin(1, 4).expect("fits");
        let p = wps(5, 0.0);
        assert_eq!(s.chunk(1, 2, &p[..3]), Err(ErrorCode::ChunkOutOfRange));
        assert_eq!(s.chunk(9, 0, &p[..1]), Err(ErrorCode::UnknownPlan));
        let nan = [Waypoint::new(f32::NAN, 0.0)];
        assert_eq!(s.chunk(1, 0, &nan), Err(ErrorCode::BadWaypoint));
    }

    #[test]
    fn a_repeat_that_changes_hashed_waypoints_is_hashed_again() {
        let mut s = PlanStore::<16>::new();
        let first = wps(8, 0.0);
        let second = wps(8, 50.0);
        s.begin(3, 8).expect("fits");
        s.chunk(3, 0, &first[..8]).expect("ok");
        // The same indices again with other waypoints: the store now holds
        // `second`, so only its CRC may commit.
        s.chunk(3, 2, &second[2..5]).expect("ok");
        let mut held = first;
        held[2..5].copy_from_slice(&second[2..5]);
        assert!(matches!(
            s.commit(3, 8, plan_crc32(&first[..8])),
            Err(ErrorCode::CrcMismatch { .. })
        ));
        assert!(s.commit(3, 8, plan_crc32(&held[..8])).is_ok());
        assert_eq!(s.waypoints(), &held[..8]);
    }

    proptest! {
        /// Against a model buffer: chunks of arbitrary data, repeats that
        /// change earlier waypoints, commits with the model's CRC or another.
        /// A commit succeeds exactly when every waypoint is in and the CRC is
        /// that of what the store holds, and then the plan is exactly that.
        #[test]
        fn commits_agree_with_a_model_of_the_buffer(
            n in 1usize..=16,
            ops in proptest::collection::vec((0usize..16, 1usize..6, 0u8..4, any::<bool>()), 1..60),
        ) {
            let mut s = PlanStore::<16>::new();
            s.begin(5, n as u16).expect("fits");
            let mut model = [None::<Waypoint>; 16];
            for (start, len, value, commit_right) in ops {
                let start = start % n;
                let end = (start + len).min(n);
                let chunk: std::vec::Vec<Waypoint> = (start..end)
                    .map(|i| Waypoint::new(i as f32, value as f32))
                    .collect();
                s.chunk(5, start as u16, &chunk).expect("in range");
                for (i, w) in (start..end).zip(&chunk) {
                    model[i] = Some(*w);
                }
                if !commit_right {
                    continue;
                }
                let whole: Option<std::vec::Vec<Waypoint>> = model[..n].iter().copied().collect();
                match whole {
                    Some(w) => {
                        let crc = plan_crc32(&w);
                        prop_assert_eq!(s.commit(5, n as u16, crc ^ 0x5a5a), Err(ErrorCode::CrcMismatch { actual: crc }));
                        prop_assert!(s.commit(5, n as u16, crc).is_ok());
                        prop_assert_eq!(s.waypoints(), &w[..]);
                        // Start the next plan over the same indices.
                        s.begin(5, n as u16).expect("fits");
                        model = [None; 16];
                    }
                    None => {
                        let refused = matches!(
                            s.commit(5, n as u16, 0),
                            Err(ErrorCode::IncompletePlan { .. })
                        );
                        prop_assert!(refused);
                    }
                }
            }
        }

        /// Chunks in any order, with repeats, commit exactly when the CRC is
        /// the plan's: the hash kept as chunks arrive equals the whole-plan CRC.
        #[test]
        fn incremental_hash_equals_the_plan_crc(
            n in 1usize..=16,
            order in proptest::collection::vec((0usize..16, 1usize..6), 1..40),
        ) {
            let plan = wps(n, 7.0);
            let mut s = PlanStore::<16>::new();
            s.begin(9, n as u16).expect("fits");
            for (start, len) in order {
                let start = start % n;
                let end = (start + len).min(n);
                s.chunk(9, start as u16, &plan[start..end]).expect("in range");
            }
            // Fill what the random chunks missed, last to first.
            for i in (0..n).rev() {
                s.chunk(9, i as u16, &plan[i..i + 1]).expect("in range");
            }
            let crc = plan_crc32(&plan[..n]);
            let wrong = s.commit(9, n as u16, crc ^ 1);
            prop_assert_eq!(wrong, Err(ErrorCode::CrcMismatch { actual: crc }));
            prop_assert!(s.commit(9, n as u16, crc).is_ok());
            prop_assert_eq!(s.waypoints(), &plan[..n]);
        }
    }
}
