//! MCAP logging on a thread of its own, fed by a bounded channel, so the
//! links never wait for the disk.
//!
//! One file per daemon run, rotated by size and age. Chunks are zstd
//! compressed and closed at least every second, so a daemon killed outright
//! loses about a second and the rest is recoverable (`mcap recover`); a clean
//! stop writes the summary and index. One file per format at a time (Foxglove's
//! schemas, ROS 2's, or both: see [`super::log`]).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hilare_protocol::{Telemetry, Waypoint};

use super::log::{self, clock::RobotClock, Encoded, LogFormat};

/// Severity of a log line, as `foxglove.Log` numbers it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    /// Informational.
    Info = 2,
    /// Something went wrong but the daemon carries on.
    Warning = 3,
    /// An operation failed.
    Error = 4,
}

/// One thing to log, stamped with the daemon's receive time.
#[derive(Clone, Debug)]
pub enum LogItem {
    /// A telemetry sample: `/ROBOT/odom` and `/ROBOT/telemetry`.
    Telemetry {
        /// Robot id.
        robot: String,
        /// Receive time, ns since the Unix epoch.
        log_ns: u64,
        /// The sample.
        telemetry: Telemetry,
        /// Reference velocity of the parameters in force, so a report made
        /// from the log later measures velocity error against the right one.
        v_r_mm_s: f32,
        /// The plan the daemon knows the robot to run, so a report matches
        /// runs to plans by id and not by which plan message came last.
        plan_id: Option<u32>,
    },
    /// A committed plan: `/ROBOT/plan`.
    Plan {
        /// Robot id.
        robot: String,
        /// Receive time.
        log_ns: u64,
        /// Plan id.
        plan_id: u32,
        /// Its waypoints.
        waypoints: Arc<Vec<Waypoint>>,
    },
    /// A true pose from the robot's tracker: `/ROBOT/ground_truth`, logged at
    /// its receive time and stamped with its capture time on the daemon's clock.
    GroundTruth {
        /// Robot id.
        robot: String,
        /// Receive time (the log time: a tracker's clock cannot move the file's).
        log_ns: u64,
        /// The pose and its capture time.
        pose: crate::truth::TimedPose,
    },
    /// A line for `/ROBOT/events`.
    Event {
        /// Robot id.
        robot: String,
        /// Receive time.
        log_ns: u64,
        /// Severity.
        level: Level,
        /// Text.
        message: String,
    },
}

impl LogItem {
    /// When the daemon received it, ns since the epoch.
    pub fn log_ns(&self) -> u64 {
        match self {
            LogItem::Telemetry { log_ns, .. }
            | LogItem::Plan { log_ns, .. }
            | LogItem::Event { log_ns, .. }
            | LogItem::GroundTruth { log_ns, .. } => *log_ns,
        }
    }
}

/// What the logging thread receives.
enum Msg {
    Item(LogItem),
    /// Close the file and end the thread, even while other senders live.
    Finish,
}

/// Nanoseconds since the Unix epoch, now.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Handle to the logging thread.
pub struct McapLogger {
    /// Held while this daemon writes the directory, so a second one refuses it.
    _lock: nix::fcntl::Flock<File>,
    tx: Option<SyncSender<Msg>>,
    thread: Option<JoinHandle<anyhow::Result<()>>>,
    current: Arc<Mutex<String>>,
    dropped: Arc<AtomicU64>,
    /// Ground-truth items in the queue.
    truth_queued: Arc<AtomicUsize>,
    error: tokio::sync::watch::Receiver<Option<String>>,
}

const QUEUE: usize = 16_384;

/// How often the writer flushes, rotates, or retries a file that could not be written,
/// unless `[server] log_flush_s` says otherwise: what a daemon killed outright loses.
pub(crate) const TICK: Duration = Duration::from_secs(1);

/// Longest an item waits for the writer while items keep coming, with a
/// live view to feed: the view's latency grows by at most this much.
const LIVE_BATCH: Duration = Duration::from_millis(5);

/// The same with files only, which are flushed every [`TICK`] anyway.
const FILE_BATCH: Duration = Duration::from_millis(20);

/// The tests' tick: what they wait for comes twenty times sooner than in a daemon.
#[cfg(test)]
const TEST_TICK: Duration = Duration::from_millis(50);

/// Most ground-truth items queued at once: a tracker's flood is dropped
/// before it can crowd telemetry (any robot's) out of the queue.
const TRUTH_QUEUE: usize = QUEUE / 4;

/// Queues an item, or drops and counts it: ground truth beyond its share, anything when full.
fn queue(tx: &SyncSender<Msg>, dropped: &AtomicU64, truth_queued: &AtomicUsize, item: LogItem) {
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

/// The file under the MCAP writer; tests make its writes fail as a full disk does.
struct LogFile {
    file: File,
    fault: Option<Arc<AtomicBool>>,
}

impl Write for LogFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self
            .fault
            .as_ref()
            .is_some_and(|f| f.load(Ordering::Relaxed))
        {
            return Err(std::io::Error::from_raw_os_error(nix::libc::ENOSPC));
        }
        self.file.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl Seek for LogFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

impl McapLogger {
    /// Starts logging into a new file in `dir`.
    #[cfg(test)]
    pub fn start(
        dir: &Path,
        rotate_bytes: u64,
        rotate_age: Duration,
        live: Option<Arc<super::live::LiveView>>,
    ) -> anyhow::Result<Self> {
        let formats = &[LogFormat::Foxglove];
        Self::start_inner(
            dir,
            formats,
            rotate_bytes,
            rotate_age,
            live,
            None,
            TEST_TICK,
        )
    }

    /// Starts logging into one new file per format in `dir` (the first one's name is
    /// [`Self::current_file`]), flushing every `tick`; the live view gets the Foxglove
    /// format whatever the files'.
    pub fn start_formats(
        dir: &Path,
        formats: &[LogFormat],
        rotate_bytes: u64,
        rotate_age: Duration,
        live: Option<Arc<super::live::LiveView>>,
        tick: Duration,
    ) -> anyhow::Result<Self> {
        Self::start_inner(dir, formats, rotate_bytes, rotate_age, live, None, tick)
    }

    fn start_inner(
        dir: &Path,
        formats: &[LogFormat],
        rotate_bytes: u64,
        rotate_age: Duration,
        live: Option<Arc<super::live::LiveView>>,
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
        let mut files = Vec::new();
        for (i, &format) in formats.iter().enumerate() {
            // Only the first format's file name is shown and given to runs.
            let shown = (i == 0).then(|| current.clone());
            files.push(Files::new(dir.to_path_buf(), format, shown, fault.clone())?);
        }
        let mut sinks = Sinks {
            files,
            live,
            clocks: HashMap::new(),
            scratch: Vec::new(),
            error_tx,
        };
        let truth_queued = Arc::new(AtomicUsize::new(0));
        let truth_out = truth_queued.clone();
        let batch = if sinks.live.is_some() {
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
                        sinks.tick(rotate_bytes, rotate_age);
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
            truth_queued,
            error,
        })
    }

    /// Why the log is not being written, while it is not; `None` when all is well.
    pub fn error_watch(&self) -> tokio::sync::watch::Receiver<Option<String>> {
        self.error.clone()
    }

    /// Queues an item; if the disk cannot keep up it is dropped and counted.
    #[cfg(test)]
    pub fn log(&self, item: LogItem) {
        if let Some(tx) = &self.tx {
            queue(tx, &self.dropped, &self.truth_queued, item);
        }
    }

    /// A sender for another task.
    pub fn sender(&self) -> LogSender {
        LogSender {
            tx: self.tx.clone(),
            dropped: self.dropped.clone(),
            truth_queued: self.truth_queued.clone(),
            error: self.error.clone(),
        }
    }

    /// Name of the file being written.
    pub fn current_file(&self) -> String {
        self.current.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Shared name of the file being written.
    pub fn current_file_handle(&self) -> Arc<Mutex<String>> {
        self.current.clone()
    }

    /// Shared count of items dropped because the queue was full.
    pub fn dropped_handle(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }

    /// Items dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Writes what is queued and closes the file with its summary and index.
    pub fn finish(mut self) -> anyhow::Result<()> {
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
    tx: Option<SyncSender<Msg>>,
    dropped: Arc<AtomicU64>,
    truth_queued: Arc<AtomicUsize>,
    error: tokio::sync::watch::Receiver<Option<String>>,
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

/// What the logging thread writes to: a file per format, and the live view.
struct Sinks {
    files: Vec<Files>,
    live: Option<Arc<super::live::LiveView>>,
    /// Each robot's clock, to stamp its samples with robot time.
    clocks: HashMap<String, RobotClock>,
    scratch: Vec<Encoded>,
    error_tx: tokio::sync::watch::Sender<Option<String>>,
}

impl Sinks {
    /// The time an item is about: for a sample, the robot's stamp on the host's clock.
    fn stamp(&mut self, item: &LogItem) -> u64 {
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

    fn item(&mut self, item: &LogItem) {
        let stamp_ns = self.stamp(item);
        if let Some(live) = &self.live {
            self.scratch.clear();
            match log::foxglove::encode(item, stamp_ns, &mut self.scratch) {
                Ok(()) => {
                    for m in &self.scratch {
                        live.publish(m, item.log_ns());
                    }
                }
                Err(e) => tracing::warn!("cannot encode for the live view: {e:#}"),
            }
        }
        for i in 0..self.files.len() {
            if self.files[i].writer.is_some() {
                if let Err(e) = self.files[i].write(item, stamp_ns) {
                    self.files[i].fail(&e);
                    self.report();
                }
            } else {
                // Lost while the disk refuses; a plan is kept for the next file.
                self.files[i].remember(item);
            }
        }
    }

    /// Each tick: flush, rotate, or retry a file that could not be written.
    fn tick(&mut self, rotate_bytes: u64, rotate_age: Duration) {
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
                if let Err(e) = r {
                    f.fail(&e);
                }
            } else {
                f.retry();
            }
        }
        self.report();
    }

    /// Says why the log is not written (the first failing file), or that all is well again.
    fn report(&self) {
        let now = self.files.iter().find_map(|f| f.failure.clone());
        if *self.error_tx.borrow() != now {
            self.error_tx.send_replace(now);
        }
    }
}

/// The files of one format, rotated.
struct Files {
    dir: PathBuf,
    format: LogFormat,
    /// Where the name of the file being written is shown, for the first format.
    current: Option<Arc<Mutex<String>>>,
    /// `None` while writes fail: the thread carries on and retries with a new file.
    writer: Option<mcap::Writer<BufWriter<LogFile>>>,
    fault: Option<Arc<AtomicBool>>,
    /// Why writes fail, while they do.
    failure: Option<String>,
    /// Items lost since writes began to fail.
    lost: u64,
    path: PathBuf,
    opened: Instant,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequence: u32,
    /// Last plan of each robot, written again at the top of every new file.
    plans: BTreeMap<String, LogItem>,
    index: u32,
    scratch: Vec<Encoded>,
}

/// The magic an MCAP file starts and, once finished, ends with.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Whether an MCAP file was finished: it ends with its magic, after its summary and footer.
pub fn is_finished(path: &Path) -> std::io::Result<bool> {
    let mut f = File::open(path)?;
    let len = f.metadata()?.len();
    if len < MAGIC.len() as u64 * 2 {
        return Ok(false);
    }
    f.seek(SeekFrom::End(-(MAGIC.len() as i64)))?;
    let mut tail = [0u8; 8];
    std::io::Read::read_exact(&mut f, &mut tail)?;
    Ok(tail == MAGIC)
}

/// What [`recover`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recovered {
    /// Messages kept.
    pub messages: u64,
    /// The file was already finished and was left as it was.
    pub already_finished: bool,
}

impl std::fmt::Display for Recovered {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.already_finished {
            f.write_str("the file is already finished; left as it was")
        } else {
            write!(
                f,
                "finished: {} messages kept, with summary and index",
                self.messages
            )
        }
    }
}

/// [`recover`] for `hilare recover`: refused while a daemon holds the file's directory.
pub fn recover_by_hand(path: &Path) -> anyhow::Result<Recovered> {
    // The file a running daemon writes has no end yet either: rewriting it
    // under the daemon would lose all it logs from then on.
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let _lock = lock_dir(dir).map_err(|e| {
        anyhow::anyhow!("{e}; stop that daemon first, it finishes its files itself when it stops")
    })?;
    recover(path)
}

/// Finishes an MCAP file left unfinished by a daemon killed outright: every
/// message up to the first damaged record (the chunk being written) is kept,
/// and the file is rewritten with its summary and index, then put in place.
/// The caller holds the directory's lock, so no daemon is writing the file.
pub fn recover(path: &Path) -> anyhow::Result<Recovered> {
    if is_finished(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))? {
        return Ok(Recovered {
            messages: 0,
            already_finished: true,
        });
    }
    let bytes =
        std::fs::read(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    if !bytes.starts_with(MAGIC) {
        anyhow::bail!("{} is not an MCAP file", path.display());
    }
    // Its profile stays: a ROS 2 log must stay one.
    let profile = match mcap::read::LinearReader::new(&bytes)
        .ok()
        .and_then(|mut r| r.next())
    {
        Some(Ok(mcap::records::Record::Header(h))) => h.profile,
        _ => String::new(),
    };
    let tmp = path.with_extension("mcap.recovering");
    let out =
        File::create(&tmp).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", tmp.display()))?;
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile(profile)
        .library(concat!(
            "hilare ",
            env!("CARGO_PKG_VERSION"),
            " (recovered)"
        ))
        .create(BufWriter::new(out))?;
    let mut schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut messages = 0u64;
    for m in mcap::MessageStream::new(&bytes)? {
        // The chunk being written when the daemon died ends the readable part.
        let Ok(m) = m else { break };
        let channel_id = match channels.get(&m.channel.id) {
            Some(&id) => id,
            None => {
                let schema_id = match &m.channel.schema {
                    Some(sc) => match schemas.get(&sc.id) {
                        Some(&id) => id,
                        None => {
                            let id = w.add_schema(&sc.name, &sc.encoding, &sc.data)?;
                            schemas.insert(sc.id, id);
                            id
                        }
                    },
                    None => 0,
                };
                let id = w.add_channel(
                    schema_id,
                    &m.channel.topic,
                    &m.channel.message_encoding,
                    &m.channel.metadata,
                )?;
                channels.insert(m.channel.id, id);
                id
            }
        };
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &m.data,
        )?;
        messages += 1;
    }
    w.finish()?;
    let mut out = w.into_inner();
    out.flush()?;
    out.get_ref().sync_all()?;
    drop(out);
    std::fs::rename(&tmp, path)
        .map_err(|e| anyhow::anyhow!("cannot replace {}: {e}", path.display()))?;
    Ok(Recovered {
        messages,
        already_finished: false,
    })
}

/// Finishes every unfinished MCAP file in `dir`; a file it cannot finish is left as it is.
fn recover_dir(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.filter_map(Result::ok) {
        let path = e.path();
        if path.extension().is_none_or(|x| x != "mcap") || is_finished(&path).unwrap_or(true) {
            continue;
        }
        match recover(&path) {
            Ok(r) => {
                tracing::warn!(file = %path.display(), "a log left unfinished by a daemon that was killed: {r}")
            }
            Err(err) => {
                tracing::warn!(file = %path.display(), "cannot finish a log left unfinished: {err:#}")
            }
        }
    }
}

/// Name of the lock file in a log directory.
pub const LOCK_FILE: &str = ".hilare.lock";

/// Takes the log directory's advisory lock, or says which daemon holds it.
fn lock_dir(dir: &Path) -> anyhow::Result<nix::fcntl::Flock<File>> {
    let path = dir.join(LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .map_err(|e| anyhow::anyhow!("cannot open {}: {e}", path.display()))?;
    let mut lock = nix::fcntl::Flock::lock(file, nix::fcntl::FlockArg::LockExclusiveNonblock)
        .map_err(|(f, e)| {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            drop(f);
            anyhow::anyhow!(
                "the log directory {} is in use by another hilare serve (pid {}; {e}): give this one its own --log-dir",
                dir.display(),
                holder.trim()
            )
        })?;
    use std::io::{Seek, Write};
    // The pid is only for the message above; the lock is what counts.
    let _ = lock.set_len(0);
    let _ = lock.rewind();
    let _ = write!(lock, "{}", std::process::id());
    Ok(lock)
}

fn file_name(index: u32, format: LogFormat) -> String {
    let stamp = humantime::format_rfc3339_seconds(SystemTime::now())
        .to_string()
        .replace([':', '-'], "");
    format!(
        "hilare-{}-{index:03}{}",
        stamp.trim_end_matches('Z'),
        format.file_suffix()
    )
}

impl Files {
    fn new(
        dir: PathBuf,
        format: LogFormat,
        current: Option<Arc<Mutex<String>>>,
        fault: Option<Arc<AtomicBool>>,
    ) -> anyhow::Result<Self> {
        let mut f = Self {
            dir,
            format,
            current,
            writer: None,
            fault,
            failure: None,
            lost: 0,
            path: PathBuf::new(),
            opened: Instant::now(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequence: 0,
            plans: BTreeMap::new(),
            index: 0,
            scratch: Vec::new(),
        };
        f.open()?;
        Ok(f)
    }

    fn open(&mut self) -> anyhow::Result<()> {
        let base = file_name(self.index, self.format);
        self.index += 1;
        let stem = base.trim_end_matches(self.format.file_suffix()).to_string();
        // Never over an existing file: a daemon restarted within the same second gets `-1`, `-2`, ….
        let mut name = base.clone();
        let mut n = 0u32;
        let (path, file) = loop {
            let path = self.dir.join(&name);
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(f) => break (path, f),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => {
                    n += 1;
                    name = format!("{stem}-{n}{}", self.format.file_suffix());
                }
                Err(e) => anyhow::bail!("cannot create {}: {e}", path.display()),
            }
        };
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile(self.format.profile())
            .library(concat!("hilare ", env!("CARGO_PKG_VERSION")))
            // Chunks close on the 1 s timer, not by size.
            .chunk_size(Some(64 * 1024 * 1024))
            .create(BufWriter::new(LogFile {
                file,
                fault: self.fault.clone(),
            }))?;
        self.writer = Some(writer);
        self.path = path;
        self.opened = Instant::now();
        self.schemas.clear();
        self.channels.clear();
        if let Some(c) = &self.current {
            if let Ok(mut c) = c.lock() {
                *c = name;
            }
        }
        let plans: Vec<LogItem> = self.plans.values().cloned().collect();
        for p in plans {
            let stamp = p.log_ns();
            self.write(&p, stamp)?;
        }
        Ok(())
    }

    /// Writes failed: say so at once (log, robots' views, `/healthz`), drop the
    /// file (what reached the disk stays recoverable) and carry on without one.
    fn fail(&mut self, e: &anyhow::Error) {
        // Dropping it tries to finish it, which may fail too: nothing more to do then.
        self.writer = None;
        self.lost = 1;
        let msg = format!(
            "cannot write the MCAP log {}: {e:#}; log items are lost until writes succeed again (retrying every second with a new file)",
            self.path.display()
        );
        tracing::error!("{msg}");
        self.failure = Some(msg);
    }

    /// Keeps what a new file needs from an item that cannot be written now.
    fn remember(&mut self, item: &LogItem) {
        self.lost += 1;
        if let LogItem::Plan { robot, .. } = item {
            self.plans.insert(robot.clone(), item.clone());
        }
    }

    /// Tries a new file; keeps it only if its first bytes reach the disk.
    fn retry(&mut self) {
        if let Err(e) = self.open() {
            self.writer = None;
            tracing::debug!("the MCAP log still cannot be written: {e:#}");
            return;
        }
        match self.flush() {
            Ok(()) => {
                tracing::info!(file = %self.path.display(), lost = self.lost, "the MCAP log is written again");
                self.lost = 0;
                self.failure = None;
            }
            Err(e) => {
                tracing::debug!("the MCAP log still cannot be written: {e:#}");
                self.writer = None;
                // The file just made, not one with data: no file per second of outage.
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }

    fn bytes(&self) -> u64 {
        std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0)
    }

    fn age(&self) -> Duration {
        self.opened.elapsed()
    }

    fn flush(&mut self) -> anyhow::Result<()> {
        if let Some(w) = self.writer.as_mut() {
            w.flush()?;
        }
        Ok(())
    }

    fn rotate(&mut self) -> anyhow::Result<()> {
        if let Some(mut w) = self.writer.take() {
            w.finish()?;
        }
        self.open()
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(mut w) = self.writer.take() {
            w.finish()?;
        }
        Ok(())
    }

    fn channel(&mut self, m: &Encoded) -> anyhow::Result<u16> {
        if let Some(&id) = self.channels.get(&m.topic) {
            return Ok(id);
        }
        let Some(w) = self.writer.as_mut() else {
            anyhow::bail!("the MCAP file is closed");
        };
        let key: &'static str = &m.schema.name;
        let schema_id = match self.schemas.get(key) {
            Some(&id) => id,
            None => {
                let id = w.add_schema(key, m.schema.encoding, &m.schema.data)?;
                self.schemas.insert(key, id);
                id
            }
        };
        let metadata = match self.format {
            LogFormat::Ros2 => log::ros2::channel_metadata(m.latched),
            LogFormat::Foxglove => BTreeMap::new(),
        };
        let id = w.add_channel(schema_id, &m.topic, m.schema.message_encoding, &metadata)?;
        self.channels.insert(m.topic.clone(), id);
        Ok(id)
    }

    fn write(&mut self, item: &LogItem, stamp_ns: u64) -> anyhow::Result<()> {
        if let LogItem::Plan { robot, .. } = item {
            self.plans.insert(robot.clone(), item.clone());
        }
        let mut out = std::mem::take(&mut self.scratch);
        out.clear();
        let r = match self.format {
            LogFormat::Foxglove => log::foxglove::encode(item, stamp_ns, &mut out),
            LogFormat::Ros2 => log::ros2::encode(item, stamp_ns, &mut out),
        }
        .and_then(|()| {
            for m in &out {
                let channel_id = self.channel(m)?;
                self.sequence = self.sequence.wrapping_add(1);
                let header = mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    // Log time: when the daemon received it; publish time: when it happened.
                    log_time: item.log_ns(),
                    publish_time: m.publish_ns,
                };
                if let Some(w) = self.writer.as_mut() {
                    w.write_to_known_channel(&header, &m.data)?;
                }
            }
            Ok(())
        });
        self.scratch = out;
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            u64::MAX,
            Duration::from_secs(3600),
            None,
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
        full.store(true, Ordering::Relaxed);
        until("the error", &|| errors.borrow().is_some());
        let e = errors.borrow().clone().unwrap_or_default();
        assert!(e.contains("No space left on device"), "{e}");
        assert_eq!(sender.error(), Some(e), "the robots' views see it");
        full.store(false, Ordering::Relaxed);
        until("recovery", &|| errors.borrow().is_none());
        let second = log.current_file();
        assert_ne!(second, first, "a new file after the outage");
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
        let log = McapLogger::start_inner(dir, &[format], u64::MAX, forever, None, None, TEST_TICK)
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
        McapLogger::start(other.path(), u64::MAX, Duration::from_secs(3600), None)
            .expect("starts")
            .finish()
            .expect("finishes");
        assert!(is_finished(&killed).expect("readable"), "finished at start");
    }

    #[test]
    fn a_restart_never_overwrites_and_a_second_daemon_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let first = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), None)
            .expect("starts");
        let e = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), None)
            .map(|l| l.current_file())
            .expect_err("the directory is taken");
        assert!(
            e.to_string().contains("in use by another hilare serve"),
            "{e}"
        );
        let name = first.current_file();
        first.finish().expect("finishes");
        // Within the same second, as a quick restart is.
        let second = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), None)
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
        let log =
            McapLogger::start(dir.path(), 1, Duration::from_secs(3600), None).expect("starts");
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
