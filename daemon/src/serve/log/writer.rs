//! MCAP logging on a thread of its own, fed by a bounded channel, so the
//! links never wait for the disk.
//!
//! One file per daemon run, rotated by size and age. Chunks are zstd
//! compressed and closed at least every second, so a daemon killed outright
//! loses about a second and the rest is recoverable (`mcap recover`); a clean
//! stop writes the summary and index. One file per format at a time (Foxglove's
//! schemas, ROS 2's, or both: see [`super::log`]).

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::clock_offset::ClockOffset;
use super::{Encoded, LogFormat};
use crate::serve::log;
use crate::serve::ros_name::RosNames;

use super::files::*;
use super::item::*;
use super::recover::*;

/// What the logging thread receives.
pub(crate) enum Msg {
    Item(LogItem),
    /// Close the file and end the thread, even while other senders live.
    Finish,
}

/// When a file is finished and the next one begun: past this size or this age.
#[derive(Clone, Copy)]
pub(crate) struct Rotation {
    pub(crate) bytes: u64,
    pub(crate) age: Duration,
}

/// Handle to the logging thread.
pub(crate) struct McapLogger {
    /// Held while this daemon writes the directory, so a second one refuses it.
    pub(crate) _lock: nix::fcntl::Flock<File>,
    pub(crate) tx: Option<SyncSender<Msg>>,
    pub(crate) thread: Option<JoinHandle<anyhow::Result<()>>>,
    pub(crate) current: Arc<Mutex<String>>,
    pub(crate) dropped: Arc<AtomicU64>,
    /// Items not written because writes failed (a full disk), since the start.
    pub(crate) lost: Arc<AtomicU64>,
    /// Ground-truth items in the queue.
    pub(crate) truth_queued: Arc<AtomicUsize>,
    pub(crate) error: tokio::sync::watch::Receiver<Option<String>>,
}

pub(crate) const QUEUE: usize = 16_384;

/// Longest an item waits for the writer while items keep coming, with a
/// live view to feed: the view's latency grows by at most this much.
pub(crate) const LIVE_BATCH: Duration = Duration::from_millis(5);

/// The same with files only, which are flushed every [`TICK`] anyway.
pub(crate) const FILE_BATCH: Duration = Duration::from_millis(20);

/// The tests' tick: what they wait for comes twenty times sooner than in a daemon.
#[cfg(test)]
pub(crate) const TEST_TICK: Duration = Duration::from_millis(50);

/// Most ground-truth items queued at once: a tracker's flood is dropped
/// before it can crowd telemetry (any robot's) out of the queue.
pub(crate) const TRUTH_QUEUE: usize = QUEUE / 4;

/// Queues an item, or drops and counts it: ground truth beyond its share, anything when full.
pub(crate) fn queue(
    tx: &SyncSender<Msg>,
    dropped: &AtomicU64,
    truth_queued: &AtomicUsize,
    item: LogItem,
) {
    let truth = matches!(item, LogItem::GroundTruth { .. });
    if truth && truth_queued.fetch_add(1, Ordering::AcqRel) >= TRUTH_QUEUE {
        truth_queued.fetch_sub(1, Ordering::AcqRel);
        dropped.fetch_add(1, Ordering::Relaxed);
        return;
    }
    match tx.try_send(Msg::Item(item)) {
        Ok(()) => {}
        Err(e) => {
            if truth {
                truth_queued.fetch_sub(1, Ordering::AcqRel);
            }
            if matches!(e, TrySendError::Full(_)) {
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

impl McapLogger {
    /// Starts logging into a new file in `dir`.
    #[cfg(test)]
    pub(crate) fn start(
        dir: &Path,
        rotate_bytes: u64,
        rotate_age: Duration,
        live: Vec<LiveFeed>,
    ) -> anyhow::Result<Self> {
        let formats = &[LogFormat::Foxglove];
        Self::start_inner(
            dir,
            formats,
            RosNames::default(),
            Rotation {
                bytes: rotate_bytes,
                age: rotate_age,
            },
            live,
            None,
            TEST_TICK,
        )
    }

    /// Starts logging into one new file per format in `dir` (the first one's name is
    /// [`Self::current_file`]), flushing every `tick`; each live feed gets its own format
    /// whatever the files'. The ROS 2 format calls each robot by its name in `names`.
    pub(crate) fn start_formats(
        dir: &Path,
        formats: &[LogFormat],
        names: RosNames,
        rotate_bytes: u64,
        rotate_age: Duration,
        live: Vec<LiveFeed>,
        tick: Duration,
    ) -> anyhow::Result<Self> {
        Self::start_inner(
            dir,
            formats,
            names,
            Rotation {
                bytes: rotate_bytes,
                age: rotate_age,
            },
            live,
            None,
            tick,
        )
    }

    pub(crate) fn start_inner(
        dir: &Path,
        formats: &[LogFormat],
        names: RosNames,
        rotation: Rotation,
        live: Vec<LiveFeed>,
        fault: Option<Arc<AtomicBool>>,
        tick: Duration,
    ) -> anyhow::Result<Self> {
        if formats.is_empty() {
            anyhow::bail!("no log format: give at least one of \"foxglove\" and \"ros2\"");
        }
        std::fs::create_dir_all(dir).map_err(|e| {
            anyhow::anyhow!("cannot create the log directory {}: {e}", dir.display())
        })?;
        let lock = lock_dir(dir)?;
        // Under the lock: no other daemon is writing any of these.
        recover_dir(dir);
        let (tx, rx) = mpsc::sync_channel(QUEUE);
        let current = Arc::new(Mutex::new(String::new()));
        let (error_tx, error) = tokio::sync::watch::channel(None);
        let lost = Arc::new(AtomicU64::new(0));
        let mut files = Vec::new();
        for (i, &format) in formats.iter().enumerate() {
            // Only the first format's file name is shown and given to runs.
            let shown = (i == 0).then(|| current.clone());
            files.push(Files::new(
                dir.to_path_buf(),
                format,
                names.clone(),
                shown,
                fault.clone(),
            )?);
        }
        let mut sinks = Sinks {
            files,
            live,
            names,
            clocks: HashMap::new(),
            scratch: Vec::new(),
            error_tx,
            lost: lost.clone(),
        };
        let truth_queued = Arc::new(AtomicUsize::new(0));
        let truth_out = truth_queued.clone();
        let batch = if !sinks.live.is_empty() {
            LIVE_BATCH
        } else {
            FILE_BATCH
        };
        let thread = std::thread::Builder::new()
            .name("hilare-mcap".into())
            .spawn(move || -> anyhow::Result<()> {
                let mut last_flush = Instant::now();
                let take = |item: LogItem, sinks: &mut Sinks| {
                    if matches!(item, LogItem::GroundTruth { .. }) {
                        truth_out.fetch_sub(1, Ordering::AcqRel);
                    }
                    sinks.item(&item)
                };
                // Items that came while the thread was busy or asleep: it
                // sleeps between batches while items keep coming, so senders
                // find it awake or asleep, never blocked in `recv` to be woken
                // once per item (500 a second for ten robots).
                let mut busy = false;
                'run: loop {
                    if busy {
                        std::thread::sleep(batch.min(tick.saturating_sub(last_flush.elapsed())));
                        busy = false;
                        loop {
                            match rx.try_recv() {
                                Ok(Msg::Item(item)) => {
                                    take(item, &mut sinks);
                                    busy = true;
                                    // A flood must not hold off the flush and the rotation.
                                    if last_flush.elapsed() >= tick {
                                        break;
                                    }
                                }
                                Ok(Msg::Finish) | Err(TryRecvError::Disconnected) => break 'run,
                                Err(TryRecvError::Empty) => break,
                            }
                        }
                    } else {
                        let wait = tick.saturating_sub(last_flush.elapsed());
                        match rx.recv_timeout(wait) {
                            Ok(Msg::Item(item)) => {
                                take(item, &mut sinks);
                                busy = true;
                            }
                            Ok(Msg::Finish) => break,
                            Err(RecvTimeoutError::Timeout) => {}
                            Err(RecvTimeoutError::Disconnected) => break,
                        }
                    }
                    if last_flush.elapsed() >= tick {
                        last_flush = Instant::now();
                        sinks.tick(rotation.bytes, rotation.age);
                    }
                }
                let mut result = Ok(());
                for f in &mut sinks.files {
                    let r = f.finish();
                    if result.is_ok() {
                        result = r;
                    }
                }
                result
            })?;
        Ok(Self {
            _lock: lock,
            tx: Some(tx),
            thread: Some(thread),
            current,
            dropped: Arc::new(AtomicU64::new(0)),
            lost,
            truth_queued,
            error,
        })
    }

    /// Why the log is not being written, while it is not; `None` when all is well.
    pub(crate) fn error_watch(&self) -> tokio::sync::watch::Receiver<Option<String>> {
        self.error.clone()
    }

    /// Queues an item; if the disk cannot keep up it is dropped and counted.
    #[cfg(test)]
    pub(crate) fn log(&self, item: LogItem) {
        if let Some(tx) = &self.tx {
            queue(tx, &self.dropped, &self.truth_queued, item);
        }
    }

    /// A sender for another task.
    pub(crate) fn sender(&self) -> LogSender {
        LogSender {
            tx: self.tx.clone(),
            dropped: self.dropped.clone(),
            truth_queued: self.truth_queued.clone(),
            error: self.error.clone(),
        }
    }

    /// Name of the file being written.
    pub(crate) fn current_file(&self) -> String {
        self.current.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Shared name of the file being written.
    pub(crate) fn current_file_handle(&self) -> Arc<Mutex<String>> {
        self.current.clone()
    }

    /// Shared count of items dropped because the queue was full.
    pub(crate) fn dropped_handle(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }

    /// Shared count of items not written because writes failed.
    pub(crate) fn lost_handle(&self) -> Arc<AtomicU64> {
        self.lost.clone()
    }

    /// Items dropped because the queue was full.
    pub(crate) fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Writes what is queued and closes the file with its summary and index.
    pub(crate) fn finish(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.tx.take() {
            // Blocking: everything queued before it is written first.
            let _ = tx.send(Msg::Finish);
        }
        match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| anyhow::anyhow!("the MCAP thread panicked"))?,
            None => Ok(()),
        }
    }
}

/// A cheap clone of the logger's sending side.
#[derive(Clone)]
pub struct LogSender {
    pub(crate) tx: Option<SyncSender<Msg>>,
    pub(crate) dropped: Arc<AtomicU64>,
    pub(crate) truth_queued: Arc<AtomicUsize>,
    pub(crate) error: tokio::sync::watch::Receiver<Option<String>>,
}

impl LogSender {
    /// Why the log is not being written, while it is not.
    pub fn error(&self) -> Option<String> {
        self.error.borrow().clone()
    }

    /// Queues an item; dropped and counted if the queue is full.
    pub fn log(&self, item: LogItem) {
        if let Some(tx) = &self.tx {
            queue(tx, &self.dropped, &self.truth_queued, item);
        }
    }
}

/// Where the logging thread sends each item's messages as well as to the files: the
/// Foxglove live view (`serve::live::LiveView`) and the ROS 2 node (`serve::ros2`),
/// which this module does not know.
pub(crate) trait LiveSink: Send + Sync {
    /// Publishes one encoded message; `log_ns` is its receive time.
    fn publish(&self, m: &log::Encoded, log_ns: u64);
}

/// A live sink and the format it is fed in.
#[derive(Clone)]
pub(crate) struct LiveFeed {
    /// The format its messages are encoded in.
    pub(crate) format: LogFormat,
    /// Where they go.
    pub(crate) sink: Arc<dyn LiveSink>,
}

/// What the logging thread writes to: a file per format, and the live feeds.
pub(crate) struct Sinks {
    pub(crate) files: Vec<Files>,
    pub(crate) live: Vec<LiveFeed>,
    /// The robots' names in the ROS 2 format, for a feed in it.
    pub(crate) names: RosNames,
    /// Each robot's clock, to stamp its samples with robot time.
    pub(crate) clocks: HashMap<String, ClockOffset>,
    pub(crate) scratch: Vec<Encoded>,
    pub(crate) error_tx: tokio::sync::watch::Sender<Option<String>>,
    /// Items some file could not take, since the start.
    pub(crate) lost: Arc<AtomicU64>,
}

impl Sinks {
    /// The time an item is about: for a sample, the robot's stamp on the host's clock.
    pub(crate) fn stamp(&mut self, item: &LogItem) -> u64 {
        match item {
            LogItem::Telemetry {
                robot,
                log_ns,
                telemetry,
                ..
            } => self
                .clocks
                .entry(robot.clone())
                .or_default()
                .stamp(telemetry.time_ms, *log_ns),
            LogItem::Plan { log_ns, .. } | LogItem::Event { log_ns, .. } => *log_ns,
            LogItem::GroundTruth { pose, .. } => pose.t_ns,
        }
    }

    pub(crate) fn item(&mut self, item: &LogItem) {
        let stamp_ns = self.stamp(item);
        for feed in &self.live {
            self.scratch.clear();
            match log::encode(feed.format, &self.names, item, stamp_ns, &mut self.scratch) {
                Ok(()) => {
                    for m in &self.scratch {
                        feed.sink.publish(m, item.log_ns());
                    }
                }
                Err(e) => tracing::warn!("cannot encode for a live feed: {e:#}"),
            }
        }
        let mut lost = false;
        for i in 0..self.files.len() {
            if self.files[i].writer.is_some() {
                if let Err(e) = self.files[i].write(item, stamp_ns) {
                    self.files[i].fail(&e);
                    self.report();
                    lost = true;
                }
            } else {
                // Lost while the disk refuses; a plan is kept for the next file.
                self.files[i].remember(item);
                lost = true;
            }
        }
        if lost {
            self.lost.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Each tick: flush, rotate, or retry a file that could not be written.
    pub(crate) fn tick(&mut self, rotate_bytes: u64, rotate_age: Duration) {
        for i in 0..self.files.len() {
            let f = &mut self.files[i];
            if f.writer.is_some() {
                let r = f.flush().and_then(|()| {
                    if f.bytes() >= rotate_bytes || f.age() >= rotate_age {
                        f.rotate()
                    } else {
                        Ok(())
                    }
                });
                match r {
                    Err(e) => f.fail(&e),
                    Ok(()) if f.unfinished.is_some() => f.finish_unfinished_again(),
                    Ok(()) => {}
                }
            } else {
                f.retry();
            }
        }
        self.report();
    }

    /// Says why the log is not written (the first failing file), or that all is well again.
    pub(crate) fn report(&self) {
        let now = self.files.iter().find_map(|f| f.failure.clone());
        if *self.error_tx.borrow() != now {
            self.error_tx.send_replace(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hilare_protocol::{Telemetry, Waypoint};
    use std::path::PathBuf;

    #[test]
    fn a_ground_truth_flood_leaves_the_queue_to_telemetry() {
        let (tx, _rx) = mpsc::sync_channel(QUEUE);
        let (dropped, truth) = (AtomicU64::new(0), AtomicUsize::new(0));
        let pose = |i: u64| LogItem::GroundTruth {
            robot: "flood".into(),
            log_ns: i,
            pose: crate::truth::TimedPose {
                t_ns: i,
                pose: hilare_protocol::Pose::default(),
            },
        };
        for i in 0..QUEUE as u64 {
            queue(&tx, &dropped, &truth, pose(i));
        }
        assert_eq!(
            dropped.load(Ordering::Relaxed),
            (QUEUE - TRUTH_QUEUE) as u64
        );
        // A bystander's telemetry still has room.
        for i in 0..(QUEUE - TRUTH_QUEUE) as u64 {
            queue(
                &tx,
                &dropped,
                &truth,
                LogItem::Telemetry {
                    robot: "bystander".into(),
                    log_ns: i,
                    telemetry: Telemetry::default(),
                    v_r_mm_s: 40.0,
                    plan_id: None,
                },
            );
        }
        assert_eq!(
            dropped.load(Ordering::Relaxed),
            (QUEUE - TRUTH_QUEUE) as u64
        );
    }

    #[test]
    fn recover_by_hand_refuses_a_file_a_running_daemon_writes() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("hilare-x.mcap");
        std::fs::write(&file, MAGIC).expect("write");
        let held = lock_dir(dir.path()).expect("a daemon's lock");
        let e = recover_by_hand(&file).expect_err("refused");
        assert!(e.to_string().contains("stop that daemon first"), "{e}");
        assert_eq!(std::fs::read(&file).expect("read"), MAGIC, "untouched");
        drop(held);
    }

    #[test]
    fn a_full_disk_is_reported_at_once_and_logging_resumes_when_writes_succeed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let full = Arc::new(AtomicBool::new(false));
        let log = McapLogger::start_inner(
            dir.path(),
            &[LogFormat::Foxglove, LogFormat::Ros2],
            RosNames::default(),
            Rotation {
                bytes: u64::MAX,
                age: Duration::from_secs(3600),
            },
            Vec::new(),
            Some(full.clone()),
            TEST_TICK,
        )
        .expect("starts");
        let errors = log.error_watch();
        let sender = log.sender();
        let sample = |k: u32| LogItem::Telemetry {
            robot: "r".into(),
            log_ns: now_ns(),
            telemetry: Telemetry {
                time_ms: k,
                ..Telemetry::default()
            },
            v_r_mm_s: 40.0,
            plan_id: None,
        };
        let until = |what: &str, done: &dyn Fn() -> bool| {
            let t0 = Instant::now();
            let mut k = 0;
            while !done() {
                assert!(t0.elapsed() < Duration::from_secs(20), "timed out: {what}");
                log.log(sample(k));
                k += 1;
                std::thread::sleep(Duration::from_millis(20));
            }
        };
        until("a first file", &|| log.current_file().ends_with(".mcap"));
        let first = log.current_file();
        let on_disk = || std::fs::metadata(dir.path().join(&first)).map_or(0, |m| m.len());
        until("its first chunk on disk", &|| on_disk() > 200);
        full.store(true, Ordering::Relaxed);
        until("the error", &|| errors.borrow().is_some());
        let e = errors.borrow().clone().unwrap_or_default();
        assert!(e.contains("No space left on device"), "{e}");
        assert_eq!(sender.error(), Some(e), "the robots' views see it");
        assert_eq!(log.current_file(), "", "a run begun now is in no file");
        std::thread::sleep(TEST_TICK * 4);
        assert_eq!(log.current_file(), "", "no file while the retries fail");
        assert!(
            !is_finished(&dir.path().join(&first)).expect("kept"),
            "the file that filled the disk is unfinished while it is full"
        );
        full.store(false, Ordering::Relaxed);
        until("recovery", &|| errors.borrow().is_none());
        let second = log.current_file();
        assert_ne!(second, first, "a new file after the outage");
        assert!(!second.is_empty(), "the new file is shown");
        let filled = std::fs::read(dir.path().join(&first)).expect("read");
        let summary = mcap::Summary::read(&filled)
            .expect("valid")
            .expect("the file that filled the disk is finished when writes succeed again");
        assert!(summary.stats.is_some_and(|s| s.message_count > 0));
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(Result::ok)
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| !n.starts_with('.'))
            .collect();
        // Two formats: each its file that filled the disk and its new one, nothing else.
        assert_eq!(names.len(), 4, "{names:?}");
        for k in 0..5 {
            log.log(sample(k));
            std::thread::sleep(Duration::from_millis(20));
        }
        log.finish().expect("finishes");
        let bytes = std::fs::read(dir.path().join(&second)).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("valid")
            .expect("summary written");
        let samples: u64 = summary.stats.map(|s| s.message_count).unwrap_or_default();
        assert!(samples > 0, "written after recovery");
    }

    /// A log as a daemon killed outright leaves it: complete chunks, then half of one.
    fn killed_log(dir: &Path) -> PathBuf {
        killed_log_of(dir, LogFormat::Foxglove)
    }

    fn killed_log_of(dir: &Path, format: LogFormat) -> PathBuf {
        let forever = Duration::from_secs(3600);
        let log = McapLogger::start_inner(
            dir,
            &[format],
            RosNames::default(),
            Rotation {
                bytes: u64::MAX,
                age: forever,
            },
            Vec::new(),
            None,
            TEST_TICK,
        )
        .expect("starts");
        let live = dir.join(log.current_file());
        let len = || std::fs::metadata(&live).map(|m| m.len()).unwrap_or(0);
        let (mut last, mut growths) = (len(), 0);
        let t0 = Instant::now();
        // Until the file grew at two flushes: the first may have been the header alone
        // (a tick before the first item), so at least one chunk is on disk.
        while growths < 2 {
            assert!(t0.elapsed() < Duration::from_secs(20), "the log is flushed");
            log.log(LogItem::Telemetry {
                robot: "r".into(),
                log_ns: now_ns(),
                telemetry: Telemetry::default(),
                v_r_mm_s: 40.0,
                plan_id: None,
            });
            std::thread::sleep(Duration::from_millis(5));
            if len() > last {
                (last, growths) = (len(), growths + 1);
            }
        }
        let killed = dir.join("killed.mcap");
        let mut bytes = std::fs::read(&live).expect("read");
        // A chunk record (opcode 6) announcing 4096 bytes, of which 10 made it.
        bytes.push(0x06);
        bytes.extend_from_slice(&4096u64.to_le_bytes());
        bytes.extend_from_slice(&[0u8; 10]);
        std::fs::write(&killed, bytes).expect("write");
        log.finish().expect("finishes");
        killed
    }

    #[test]
    fn a_recovered_ros2_log_is_still_a_ros2_log() {
        let dir = tempfile::tempdir().expect("tempdir");
        let killed = killed_log_of(dir.path(), LogFormat::Ros2);
        let r = recover(&killed).expect("recovers");
        assert!(r.messages > 0, "{r:?}");
        let bytes = std::fs::read(&killed).expect("read");
        let header = mcap::read::LinearReader::new(&bytes)
            .expect("mcap")
            .next()
            .expect("a record")
            .expect("readable");
        match header {
            mcap::records::Record::Header(h) => assert_eq!(h.profile, "ros2"),
            other => panic!("starts with {other:?}"),
        }
        let summary = mcap::Summary::read(&bytes)
            .expect("valid")
            .expect("summary");
        assert!(summary
            .channels
            .values()
            .all(|c| c.metadata.contains_key("offered_qos_profiles")));
    }

    #[test]
    fn a_killed_daemons_file_is_finished_by_recover_and_at_start() {
        let dir = tempfile::tempdir().expect("tempdir");
        let killed = killed_log(dir.path());
        let bytes = std::fs::read(&killed).expect("read");
        assert!(
            !matches!(mcap::Summary::read(&bytes), Ok(Some(_))),
            "an indexed reader opens nothing"
        );
        let r = recover(&killed).expect("recovers");
        assert!(r.messages > 0 && !r.already_finished, "{r:?}");
        let bytes = std::fs::read(&killed).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("valid")
            .expect("summary written");
        assert!(!summary.chunk_indexes.is_empty(), "indexed");
        assert_eq!(
            summary.stats.map(|s| s.message_count),
            Some(r.messages),
            "every message of the complete chunks"
        );
        assert!(recover(&killed).expect("again").already_finished);
        // At start, under the directory's lock, the daemon does the same.
        let other = tempfile::tempdir().expect("tempdir");
        let killed = killed_log(other.path());
        assert!(!is_finished(&killed).expect("readable"));
        McapLogger::start(
            other.path(),
            u64::MAX,
            Duration::from_secs(3600),
            Vec::new(),
        )
        .expect("starts")
        .finish()
        .expect("finishes");
        assert!(is_finished(&killed).expect("readable"), "finished at start");
    }

    #[test]
    fn a_restart_never_overwrites_and_a_second_daemon_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let first = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), Vec::new())
            .expect("starts");
        let e = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), Vec::new())
            .map(|l| l.current_file())
            .expect_err("the directory is taken");
        assert!(
            e.to_string().contains("in use by another hilare serve"),
            "{e}"
        );
        let name = first.current_file();
        first.finish().expect("finishes");
        // Within the same second, as a quick restart is.
        let second = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), Vec::new())
            .expect("the lock went with the first");
        assert_ne!(second.current_file(), name);
        second.finish().expect("finishes");
        let files = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().ends_with(".mcap"))
            .count();
        assert_eq!(files, 2);
    }

    #[test]
    fn rotates_and_repeats_the_plan_in_each_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(dir.path(), 1, Duration::from_secs(3600), Vec::new())
            .expect("starts");
        let plan = Arc::new(vec![Waypoint::new(0.0, 0.0), Waypoint::new(100.0, 0.0)]);
        log.log(LogItem::Plan {
            robot: "r".into(),
            log_ns: now_ns(),
            plan_id: 1,
            waypoints: plan,
        });
        let first = log.current_file();
        let t0 = Instant::now();
        // Every tick rotates a file of at least a byte.
        while log.current_file() == first {
            assert!(t0.elapsed() < Duration::from_secs(20), "no rotation");
            log.log(LogItem::Telemetry {
                robot: "r".into(),
                log_ns: now_ns(),
                telemetry: Telemetry::default(),
                v_r_mm_s: 40.0,
                plan_id: None,
            });
            std::thread::sleep(Duration::from_millis(20));
        }
        log.finish().expect("finishes");
        let mut files: Vec<_> = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        files.sort();
        assert!(files.len() >= 2, "{files:?}");
        for f in &files {
            let bytes = std::fs::read(f).expect("read");
            let summary = mcap::Summary::read(&bytes)
                .expect("valid")
                .expect("summary written");
            let topics: Vec<&str> = summary
                .channels
                .values()
                .map(|c| c.topic.as_str())
                .collect();
            assert!(
                topics.contains(&"/r/plan"),
                "{f:?} has the plan: {topics:?}"
            );
        }
    }
}
