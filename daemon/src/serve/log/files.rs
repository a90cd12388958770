//! The MCAP files of one log format in a directory: named, locked, rotated by size and age.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use super::{Encoded, LogFormat};
use crate::serve::log;

use super::item::*;
use crate::serve::ros_name::RosNames;

/// The files of one format, rotated.
pub(crate) struct Files {
    pub(crate) dir: PathBuf,
    pub(crate) format: LogFormat,
    /// The robots' names in the ROS 2 format.
    pub(crate) names: RosNames,
    /// Where the name of the file being written is shown, for the first format.
    pub(crate) current: Option<Arc<Mutex<String>>>,
    /// `None` while writes fail: the thread carries on and retries with a new file.
    pub(crate) writer: Option<mcap::Writer<BufWriter<LogFile>>>,
    pub(crate) fault: Option<Arc<AtomicBool>>,
    /// Why writes fail, while they do.
    pub(crate) failure: Option<String>,
    /// Items lost since writes began to fail.
    pub(crate) lost: u64,
    /// The file whose writes failed (the one that filled the disk), to be
    /// finished with what reached it once the disk takes writes again.
    pub(crate) unfinished: Option<PathBuf>,
    /// When finishing it was last tried: it reads the whole file, so not every second.
    pub(crate) unfinished_tried: Instant,
    pub(crate) path: PathBuf,
    pub(crate) opened: Instant,
    pub(crate) schemas: HashMap<&'static str, u16>,
    pub(crate) channels: HashMap<String, u16>,
    pub(crate) sequence: u32,
    /// Last plan of each robot, written again at the top of every new file.
    pub(crate) plans: BTreeMap<String, LogItem>,
    pub(crate) index: u32,
    pub(crate) scratch: Vec<Encoded>,
}

/// How often finishing the file that filled the disk is tried again while it cannot be.
pub(crate) const FINISH_RETRY: Duration = Duration::from_secs(10);

/// Name of the lock file in a log directory.
pub(crate) const LOCK_FILE: &str = ".hilare.lock";

/// Takes the log directory's advisory lock, or says which daemon holds it.
pub(crate) fn lock_dir(dir: &Path) -> anyhow::Result<nix::fcntl::Flock<File>> {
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

pub(crate) fn file_name(index: u32, format: LogFormat) -> String {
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
    pub(crate) fn new(
        dir: PathBuf,
        format: LogFormat,
        names: RosNames,
        current: Option<Arc<Mutex<String>>>,
        fault: Option<Arc<AtomicBool>>,
    ) -> anyhow::Result<Self> {
        let mut f = Self {
            dir,
            format,
            names,
            current,
            writer: None,
            fault,
            failure: None,
            lost: 0,
            unfinished: None,
            unfinished_tried: Instant::now(),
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
        f.show();
        Ok(f)
    }

    /// Shows the file being written as the one runs are logged to.
    fn show(&self) {
        let name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        self.show_name(name);
    }

    fn show_name(&self, name: String) {
        if let Some(c) = &self.current {
            if let Ok(mut c) = c.lock() {
                *c = name;
            }
        }
    }

    pub(crate) fn open(&mut self) -> anyhow::Result<()> {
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
        let r = self.begin(path.clone(), file);
        if r.is_err() {
            // A file begun on a full disk holds nothing worth a file (one a second, else).
            self.writer = None;
            let _ = std::fs::remove_file(&path);
        }
        r
    }

    /// Writes a new file's header and the robots' plans.
    fn begin(&mut self, path: PathBuf, file: File) -> anyhow::Result<()> {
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
        let plans: Vec<LogItem> = self.plans.values().cloned().collect();
        for p in plans {
            let stamp = p.log_ns();
            self.write(&p, stamp)?;
        }
        Ok(())
    }

    /// Writes failed: say so at once (log, robots' views, `/healthz`), drop the
    /// file (what reached the disk stays recoverable) and carry on without one.
    pub(crate) fn fail(&mut self, e: &anyhow::Error) {
        // Dropping it tries to finish it, which fails too on a full disk: it is
        // finished from what reached the disk once writes succeed again.
        if self.writer.take().is_some() && self.unfinished.is_none() {
            self.unfinished = Some(self.path.clone());
        }
        self.lost = 1;
        // A run that begins now is in no file: it names none rather than one without it.
        self.show_name(String::new());
        let msg = format!(
            "cannot write the MCAP log {}: {e:#}; log items are lost until writes succeed again (retrying every second, in one new file)",
            self.path.display()
        );
        tracing::error!("{msg}");
        self.failure = Some(msg);
    }

    /// Keeps what a new file needs from an item that cannot be written now.
    pub(crate) fn remember(&mut self, item: &LogItem) {
        self.lost += 1;
        if let LogItem::Plan { robot, .. } = item {
            self.plans.insert(robot.clone(), item.clone());
        }
    }

    /// Tries a new file; keeps it only if its first bytes reach the disk.
    pub(crate) fn retry(&mut self) {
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
                self.show();
                self.finish_unfinished();
            }
            Err(e) => {
                tracing::debug!("the MCAP log still cannot be written: {e:#}");
                self.writer = None;
                // The file just made, not one with data: no file per second of outage.
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }

    /// Finishes the file that filled the disk, with every message that reached it, if the
    /// disk now has room for its copy; else leaves it for the next try (or the next start).
    pub(crate) fn finish_unfinished(&mut self) {
        let Some(path) = self.unfinished.clone() else {
            return;
        };
        self.unfinished_tried = Instant::now();
        if std::fs::metadata(&path).is_ok_and(|m| m.len() < super::recover::MAGIC.len() as u64) {
            // Not even its header reached the disk: nothing to keep.
            let _ = std::fs::remove_file(&path);
            tracing::warn!(file = %path.display(), "the log whose writes failed held nothing and is removed");
            self.unfinished = None;
            return;
        }
        match super::recover::recover(&path) {
            Ok(r) => {
                tracing::warn!(file = %path.display(), "the log whose writes failed (a full disk) is {r}");
                self.unfinished = None;
            }
            Err(e) => {
                tracing::debug!(file = %path.display(), "the log whose writes failed cannot be finished yet: {e:#}");
            }
        }
    }

    /// [`Self::finish_unfinished`] again, at most every [`FINISH_RETRY`].
    pub(crate) fn finish_unfinished_again(&mut self) {
        if self.unfinished_tried.elapsed() >= FINISH_RETRY {
            self.finish_unfinished();
        }
    }

    pub(crate) fn bytes(&self) -> u64 {
        std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0)
    }

    pub(crate) fn age(&self) -> Duration {
        self.opened.elapsed()
    }

    pub(crate) fn flush(&mut self) -> anyhow::Result<()> {
        if let Some(w) = self.writer.as_mut() {
            w.flush()?;
        }
        Ok(())
    }

    pub(crate) fn rotate(&mut self) -> anyhow::Result<()> {
        if let Some(mut w) = self.writer.take() {
            w.finish()?;
        }
        self.open()?;
        self.show();
        Ok(())
    }

    pub(crate) fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(mut w) = self.writer.take() {
            w.finish()?;
        }
        self.finish_unfinished();
        if let Some(path) = &self.unfinished {
            tracing::error!(file = %path.display(), "the log whose writes failed cannot be finished now (is the disk still full?): the next start finishes it");
        }
        Ok(())
    }

    /// The channel of `m`, a message about robot `robot` (an id), added at its first message.
    pub(crate) fn channel(&mut self, m: &Encoded, robot: &str) -> anyhow::Result<u16> {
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
            LogFormat::Ros2 => {
                log::ros2::channel_metadata(m.latched, m.robot_topic.then_some(robot))
            }
            LogFormat::Foxglove => BTreeMap::new(),
        };
        let id = w.add_channel(schema_id, &m.topic, m.schema.message_encoding, &metadata)?;
        self.channels.insert(m.topic.clone(), id);
        Ok(id)
    }

    pub(crate) fn write(&mut self, item: &LogItem, stamp_ns: u64) -> anyhow::Result<()> {
        if let LogItem::Plan { robot, .. } = item {
            self.plans.insert(robot.clone(), item.clone());
        }
        let mut out = std::mem::take(&mut self.scratch);
        out.clear();
        let r = log::encode(self.format, &self.names, item, stamp_ns, &mut out).and_then(|()| {
            for m in &out {
                let channel_id = self.channel(m, item.robot())?;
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

/// The file under the MCAP writer; tests make its writes fail as a full disk does.
pub(crate) struct LogFile {
    pub(crate) file: File,
    pub(crate) fault: Option<Arc<AtomicBool>>,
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
