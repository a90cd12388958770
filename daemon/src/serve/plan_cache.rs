//! Plans this daemon uploaded, kept on disk by id.
//!
//! A robot keeps its plan when the daemon restarts, and says which one in its
//! hello (id, count, CRC). With the waypoints kept here, a restarted daemon
//! shows that plan again and can measure its runs, instead of knowing only
//! that the robot holds "something".
//!
//! The kept plans are read once when the daemon starts and then served from
//! memory: a robot's hello is handled on its event task, which must never wait
//! on the disk. Writes go to disk through [`PlanCache::store`], which callers
//! run off the event tasks.

use std::collections::HashMap;
use std::fs;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use hilare_protocol::{plan_crc32, PlanInfo, Waypoint};

/// How many plans are kept; the least recently stored go first.
pub(crate) const KEEP_PLANS: usize = 64;

/// A directory of `plan-XXXXXXXX.json` files, one per plan id, mirrored in memory,
/// and of which robot boot was given its configured start pose (`start-poses.json`).
#[derive(Clone, Debug)]
pub struct PlanCache {
    dir: PathBuf,
    kept: Arc<Mutex<HashMap<u32, Arc<Vec<Waypoint>>>>>,
    /// Robot id → the boot id its start pose went to: a restarted daemon finds
    /// the same boot keeping its own pose and does not set it back.
    start_boots: Arc<Mutex<HashMap<String, u32>>>,
}

/// The file [`PlanCache::start_given_to`] reads, in the cache's directory.
const START_BOOTS: &str = "start-poses.json";

impl PlanCache {
    /// The cache in `dir` with the plans it already holds read into memory
    /// (none if `dir` does not exist yet; damaged files are skipped).
    pub fn open(dir: impl Into<PathBuf>) -> Self {
        let dir = dir.into();
        let mut kept = HashMap::new();
        if let Ok(entries) = fs::read_dir(&dir) {
            for path in entries.filter_map(Result::ok).map(|e| e.path()) {
                let Some(plan_id) = plan_id_of(&path) else {
                    continue;
                };
                let Ok(bytes) = fs::read(&path) else {
                    continue;
                };
                if let Ok(waypoints) = serde_json::from_slice::<Vec<Waypoint>>(&bytes) {
                    kept.insert(plan_id, Arc::new(waypoints));
                }
            }
        }
        // A damaged file counts as none: the start pose goes again, as before it existed.
        let start_boots = fs::read(dir.join(START_BOOTS))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        Self {
            dir,
            kept: Arc::new(Mutex::new(kept)),
            start_boots: Arc::new(Mutex::new(start_boots)),
        }
    }

    /// The boot of robot `id` that was last given its start pose, by this daemon or an
    /// earlier one on the same log directory. From memory: never waits on the disk.
    pub fn start_given_to(&self, id: &str) -> Option<u32> {
        self.start_boots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
            .copied()
    }

    /// Remembers that robot `id`'s boot `boot_id` was given its start pose.
    /// It writes to disk: call it off the robots' event tasks.
    pub fn remember_start(&self, id: &str, boot_id: u32) -> io::Result<()> {
        // Written under the lock: two robots' writes must not land out of order.
        let mut boots = self.start_boots.lock().unwrap_or_else(|e| e.into_inner());
        boots.insert(id.to_string(), boot_id);
        let all = serde_json::to_vec(&*boots).map_err(io::Error::other)?;
        fs::create_dir_all(&self.dir)?;
        write_atomically(&self.dir.join(START_BOOTS), &all)
    }

    fn path(&self, plan_id: u32) -> PathBuf {
        self.dir.join(format!("plan-{plan_id:08x}.json"))
    }

    fn kept(&self) -> std::sync::MutexGuard<'_, HashMap<u32, Arc<Vec<Waypoint>>>> {
        self.kept.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Keeps `waypoints` under `plan_id`, then drops the oldest beyond [`KEEP_PLANS`].
    /// It writes to disk: call it off the robots' event tasks.
    pub fn store(&self, plan_id: u32, waypoints: &[Waypoint]) -> io::Result<()> {
        fs::create_dir_all(&self.dir)?;
        let path = self.path(plan_id);
        write_atomically(
            &path,
            &serde_json::to_vec(waypoints).map_err(io::Error::other)?,
        )?;
        self.kept().insert(plan_id, Arc::new(waypoints.to_vec()));
        self.prune()
    }

    /// The waypoints of the plan a robot says it holds, if this cache has
    /// exactly that plan (same count and CRC-32). From memory: never waits on the disk.
    pub fn load(&self, info: &PlanInfo) -> Option<Vec<Waypoint>> {
        let waypoints = self.kept().get(&info.plan_id).cloned()?;
        (waypoints.len() == info.count as usize && plan_crc32(&waypoints[..]) == info.crc32)
            .then(|| waypoints.to_vec())
    }

    fn prune(&self) -> io::Result<()> {
        let mut plans: Vec<(std::time::SystemTime, PathBuf)> = fs::read_dir(&self.dir)?
            .filter_map(Result::ok)
            .filter(|e| plan_id_of(&e.path()).is_some())
            .filter_map(|e| Some((e.metadata().ok()?.modified().ok()?, e.path())))
            .collect();
        if plans.len() <= KEEP_PLANS {
            return Ok(());
        }
        plans.sort();
        for (_, p) in &plans[..plans.len() - KEEP_PLANS] {
            match fs::remove_file(p) {
                // Another store's prune took it first.
                Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                r => r?,
            }
            if let Some(id) = plan_id_of(p) {
                self.kept().remove(&id);
            }
        }
        Ok(())
    }
}

/// Writes `bytes` to `path` through a name of its own (two uploads of one plan race here),
/// synced and renamed, so neither a race nor a crash leaves half a file under the name.
fn write_atomically(path: &Path, bytes: &[u8]) -> io::Result<()> {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("json.{}-{n}.tmp", std::process::id()));
    let written = (|| {
        let mut f = fs::File::create(&tmp)?;
        io::Write::write_all(&mut f, bytes)?;
        f.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    written
}

/// The plan id a `plan-XXXXXXXX.json` file is named after.
fn plan_id_of(p: &Path) -> Option<u32> {
    let name = p.file_name()?.to_str()?;
    let hex = name.strip_prefix("plan-")?.strip_suffix(".json")?;
    u32::from_str_radix(hex, 16).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn which_boot_has_its_start_pose_is_kept_over_a_restart() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cache = PlanCache::open(dir.path());
        assert_eq!(cache.start_given_to("r"), None);
        cache.remember_start("r", 7).expect("kept");
        cache.remember_start("q", 9).expect("kept");
        let again = PlanCache::open(dir.path());
        assert_eq!(again.start_given_to("r"), Some(7));
        assert_eq!(again.start_given_to("q"), Some(9));
        std::fs::write(dir.path().join(START_BOOTS), b"{half").expect("damaged");
        assert_eq!(PlanCache::open(dir.path()).start_given_to("r"), None);
    }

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
        let cache = PlanCache::open(dir.path().join("plans"));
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
    }

    #[test]
    fn a_restarted_daemon_finds_the_plans_kept_before_and_skips_damaged_ones() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (w, damaged) = (plan(10, 3.0), plan(5, 2.0));
        let before = PlanCache::open(dir.path());
        before.store(info(&w).plan_id, &w).expect("stored");
        before
            .store(info(&damaged).plan_id, &damaged)
            .expect("stored");
        fs::write(before.path(info(&damaged).plan_id), b"[{\"x_mm\":").expect("write");
        fs::write(dir.path().join("notes.txt"), b"not a plan").expect("write");
        let after = PlanCache::open(dir.path());
        assert_eq!(after.load(&info(&w)), Some(w.clone()));
        assert_eq!(
            after.load(&info(&damaged)),
            None,
            "a damaged file is not a plan"
        );
        // Read from memory: the file can go without the daemon noticing until it restarts.
        fs::remove_file(after.path(info(&w).plan_id)).expect("rm");
        assert_eq!(after.load(&info(&w)), Some(w));
    }

    #[test]
    fn concurrent_copies_of_one_plan_all_succeed_and_leave_it_whole() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cache = Arc::new(PlanCache::open(dir.path()));
        let w = plan(500, 3.0);
        let id = plan_crc32(&w);
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let (cache, w) = (cache.clone(), w.clone());
                std::thread::spawn(move || (0..20).map(|_| cache.store(id, &w)).collect::<Vec<_>>())
            })
            .collect();
        for t in threads {
            for r in t.join().expect("joined") {
                r.expect("every copy is kept");
            }
        }
        let names: Vec<String> = fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(Result::ok)
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            vec![format!("plan-{id:08x}.json")],
            "no temporary file is left"
        );
        assert_eq!(PlanCache::open(dir.path()).load(&info(&w)), Some(w));
    }

    #[test]
    fn only_the_most_recent_plans_are_kept() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cache = PlanCache::open(dir.path());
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
