//! Plans this daemon uploaded, kept on disk by id.
//!
//! A robot keeps its plan when the daemon restarts, and says which one in its
//! hello (id, count, CRC). With the waypoints kept here, a restarted daemon
//! shows that plan again and can measure its runs, instead of knowing only
//! that the robot holds "something".

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use hilare_protocol::{plan_crc32, PlanInfo, Waypoint};

/// How many plans are kept; the least recently stored go first.
pub(crate) const KEEP_PLANS: usize = 64;

/// A directory of `plan-XXXXXXXX.json` files, one per plan id.
#[derive(Clone, Debug)]
pub struct PlanCache {
    dir: PathBuf,
}

impl PlanCache {
    /// A cache in `dir`, created on the first store.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    fn path(&self, plan_id: u32) -> PathBuf {
        self.dir.join(format!("plan-{plan_id:08x}.json"))
    }

    /// Keeps `waypoints` under `plan_id`, then drops the oldest beyond [`KEEP_PLANS`].
    pub fn store(&self, plan_id: u32, waypoints: &[Waypoint]) -> io::Result<()> {
        fs::create_dir_all(&self.dir)?;
        let path = self.path(plan_id);
        let tmp = path.with_extension("json.tmp");
        // Written aside and renamed, so a crash never leaves half a plan.
        fs::write(
            &tmp,
            serde_json::to_vec(waypoints).map_err(io::Error::other)?,
        )?;
        fs::rename(&tmp, &path)?;
        self.prune()
    }

    /// The waypoints of the plan a robot says it holds, if this cache has
    /// exactly that plan (same count and CRC-32).
    pub fn load(&self, info: &PlanInfo) -> Option<Vec<Waypoint>> {
        let bytes = fs::read(self.path(info.plan_id)).ok()?;
        let waypoints: Vec<Waypoint> = serde_json::from_slice(&bytes).ok()?;
        (waypoints.len() == info.count as usize && plan_crc32(&waypoints) == info.crc32)
            .then_some(waypoints)
    }

    fn prune(&self) -> io::Result<()> {
        let mut plans: Vec<(std::time::SystemTime, PathBuf)> = fs::read_dir(&self.dir)?
            .filter_map(Result::ok)
            .filter(|e| is_plan_file(&e.path()))
            .filter_map(|e| Some((e.metadata().ok()?.modified().ok()?, e.path())))
            .collect();
        if plans.len() <= KEEP_PLANS {
            return Ok(());
        }
        plans.sort();
        for (_, p) in &plans[..plans.len() - KEEP_PLANS] {
            fs::remove_file(p)?;
        }
        Ok(())
    }
}

fn is_plan_file(p: &Path) -> bool {
    p.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with("plan-") && n.ends_with(".json"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(n: usize, k: f32) -> Vec<Waypoint> {
        (0..n).map(|i| Waypoint::new(i as f32 * k, 1.0)).collect()
    }

    fn info(w: &[Waypoint]) -> PlanInfo {
        PlanInfo {
            plan_id: plan_crc32(w),
            count: w.len() as u16,
            crc32: plan_crc32(w),
        }
    }

    #[test]
    fn a_stored_plan_is_found_only_by_its_exact_identity() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cache = PlanCache::new(dir.path().join("plans"));
        let w = plan(10, 3.0);
        let i = info(&w);
        assert_eq!(cache.load(&i), None, "nothing stored yet");
        cache.store(i.plan_id, &w).expect("stored");
        assert_eq!(cache.load(&i), Some(w.clone()));
        let mut other_count = i;
        other_count.count = 9;
        assert_eq!(cache.load(&other_count), None);
        let mut other_crc = i;
        other_crc.crc32 ^= 1;
        assert_eq!(cache.load(&other_crc), None);
        // A damaged file is not a plan.
        fs::write(cache.path(i.plan_id), b"[{\"x_mm\":").expect("write");
        assert_eq!(cache.load(&i), None);
    }

    #[test]
    fn only_the_most_recent_plans_are_kept() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cache = PlanCache::new(dir.path());
        let plans: Vec<_> = (0..KEEP_PLANS + 3)
            .map(|k| plan(4, k as f32 + 1.0))
            .collect();
        for w in &plans {
            cache.store(plan_crc32(w), w).expect("stored");
            // Distinct modification times, oldest first.
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        let kept = fs::read_dir(dir.path()).expect("dir").count();
        assert_eq!(kept, KEEP_PLANS);
        assert_eq!(cache.load(&info(&plans[0])), None, "the oldest went");
        assert!(cache.load(&info(plans.last().expect("plans"))).is_some());
    }
}
