//! Finishing MCAP files a killed daemon left unfinished, and snapshots of the file being
//! written: the same rewrite, once in place, once into a temporary file.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use super::files::*;
use super::LogFormat;

/// The magic an MCAP file starts and, once finished, ends with.
pub(crate) const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Longest header record read for its profile; hilare's are under 100 bytes.
const HEADER_LIMIT_BYTES: u64 = 64 * 1024;

/// Whether an MCAP file was finished: it ends with its magic, after its summary and footer.
pub(crate) fn is_finished(path: &Path) -> std::io::Result<bool> {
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
pub(crate) struct Recovered {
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
pub(crate) fn recover_by_hand(path: &Path) -> anyhow::Result<Recovered> {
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
pub(crate) fn recover(path: &Path) -> anyhow::Result<Recovered> {
    if is_finished(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))? {
        return Ok(Recovered {
            messages: 0,
            already_finished: true,
        });
    }
    let tmp = path.with_extension("mcap.recovering");
    let out =
        File::create(&tmp).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", tmp.display()))?;
    let written = rewrite(path, "recovered", BufWriter::new(out)).and_then(|(messages, out)| {
        let out = out.into_inner().map_err(|e| e.into_error())?;
        out.sync_all()?;
        Ok(messages)
    });
    let messages = match written {
        Ok(m) => m,
        Err(e) => {
            // Half a rewrite is of no use to anyone; the original is untouched.
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        anyhow::bail!("cannot replace {}: {e}", path.display());
    }
    Ok(Recovered {
        messages,
        already_finished: false,
    })
}

/// A finished copy of an MCAP file that is still being written, in a temporary file.
#[derive(Debug)]
pub(crate) struct Snapshot {
    /// The copy, at its start; already unlinked, so it goes when it is closed.
    pub file: File,
    /// Its length.
    pub bytes: u64,
    /// Messages in it.
    pub messages: u64,
}

/// Copies an unfinished MCAP file (the one the daemon is writing) into a finished one in
/// `tmp_dir`: every message up to the last chunk on disk, then the summary and index, as
/// [`recover`] does, without touching the original.
pub(crate) fn snapshot(path: &Path, tmp_dir: &Path) -> anyhow::Result<Snapshot> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let tmp = tmp_dir.join(format!(
        "hilare-{}-snapshot-{}.part",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .open(&tmp)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", tmp.display()))?;
    // Unlinked at once: nothing is left behind, however the download ends.
    let _ = std::fs::remove_file(&tmp);
    let (messages, out) = rewrite(path, "snapshot", BufWriter::new(file))?;
    let mut file = out.into_inner().map_err(|e| e.into_error())?;
    let bytes = file.stream_position()?;
    file.rewind()?;
    Ok(Snapshot {
        file,
        bytes,
        messages,
    })
}

/// The profile in an MCAP file's header (`ros2` for a ROS 2 log; empty if it has none).
/// A file too short to hold its header (one just begun, whose first flush is not on disk
/// yet) is taken for an empty log of the format its name says.
fn profile(path: &Path) -> anyhow::Result<String> {
    let not_mcap = || anyhow::anyhow!("{} is not an MCAP file", path.display());
    let by_name = || {
        let ros2 = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().ends_with(LogFormat::Ros2.file_suffix()));
        if ros2 {
            LogFormat::Ros2
        } else {
            LogFormat::Foxglove
        }
        .profile()
        .to_string()
    };
    let mut f = BufReader::new(File::open(path)?);
    let mut start = Vec::new();
    (&mut f).take(8 + 1 + 8).read_to_end(&mut start)?;
    let magic = start.len().min(MAGIC.len());
    if start[..magic] != MAGIC[..magic] {
        return Err(not_mcap());
    }
    if start.len() < 8 + 1 + 8 {
        return Ok(by_name());
    }
    let len = u64::from_le_bytes(start[9..17].try_into()?);
    if start[8] != mcap::records::op::HEADER || len > HEADER_LIMIT_BYTES {
        return Ok(String::new());
    }
    let mut body = vec![0u8; len as usize];
    if f.read_exact(&mut body).is_err() {
        return Ok(by_name());
    }
    Ok(match mcap::parse_record(mcap::records::op::HEADER, &body) {
        Ok(mcap::records::Record::Header(h)) => h.profile,
        _ => String::new(),
    })
}

/// Writes to `out` a finished MCAP of every message of the file at `path` up to its first
/// damaged or unfinished record, streamed: a chunk at a time is held, never the file.
/// Returns the messages written and `out`, flushed.
fn rewrite<W: Write + Seek>(path: &Path, why: &str, out: W) -> anyhow::Result<(u64, W)> {
    let cannot_read = |e: std::io::Error| anyhow::anyhow!("cannot read {}: {e}", path.display());
    // Its profile stays: a ROS 2 log must stay one.
    let profile = profile(path)?;
    let src = File::open(path).map_err(cannot_read)?;
    let len_bytes = src.metadata().map_err(cannot_read)?.len();
    // No record is longer than the file: a longer one is the chunk being written (its
    // length not yet filled in), not a reason to allocate.
    let options = mcap::sans_io::LinearReaderOptions::default()
        .with_record_length_limit(usize::try_from(len_bytes).unwrap_or(usize::MAX));
    let reader = mcap::io::MessageReader::new_with_options(BufReader::new(src), options);
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile(profile)
        .library(format!("hilare {} ({why})", env!("CARGO_PKG_VERSION")))
        .create(out)?;
    let mut schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut messages = 0u64;
    for m in reader {
        // The chunk being written (or, for a killed daemon, being written when it died)
        // ends the readable part.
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
    Ok((messages, out))
}
/// Finishes every unfinished MCAP file in `dir`; a file it cannot finish is left as it is.
pub(crate) fn recover_dir(dir: &Path) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::log::item::LogItem;
    use crate::serve::log::writer::McapLogger;
    use std::time::{Duration, Instant};

    fn telemetry() -> LogItem {
        LogItem::Telemetry {
            robot: "r".into(),
            log_ns: crate::serve::log::item::now_ns(),
            telemetry: hilare_protocol::Telemetry::default(),
            v_r_mm_s: 40.0,
            plan_id: None,
        }
    }

    #[test]
    fn a_snapshot_of_the_file_being_written_is_finished_and_leaves_it_alone() {
        let dir = tempfile::tempdir().expect("tempdir");
        let scratch = tempfile::tempdir().expect("tempdir");
        let log = McapLogger::start(dir.path(), u64::MAX, Duration::from_secs(3600), Vec::new())
            .expect("starts");
        let live = dir.path().join(log.current_file());
        let t0 = Instant::now();
        // Until a flushed chunk holds messages (the writer's tick is 50 ms here).
        let snap = loop {
            assert!(t0.elapsed() < Duration::from_secs(20), "the log is flushed");
            log.log(telemetry());
            std::thread::sleep(Duration::from_millis(5));
            let before = std::fs::read(&live).expect("read");
            if before.len() < 17 {
                continue;
            }
            let s = snapshot(&live, scratch.path()).expect("a snapshot");
            assert!(
                !is_finished(&live).expect("readable"),
                "still being written"
            );
            if s.messages > 0 {
                break s;
            }
        };
        let mut bytes = Vec::new();
        let mut file = snap.file;
        file.read_to_end(&mut bytes).expect("read");
        assert_eq!(bytes.len() as u64, snap.bytes);
        let summary = mcap::Summary::read(&bytes)
            .expect("valid")
            .expect("summary");
        assert_eq!(summary.stats.map(|s| s.message_count), Some(snap.messages));
        assert!(!summary.chunk_indexes.is_empty(), "indexed");
        assert_eq!(
            std::fs::read_dir(scratch.path()).expect("dir").count(),
            0,
            "nothing left in the temporary directory"
        );
        // The writer carries on in its file, and finishes it with more than the snapshot.
        log.log(telemetry());
        log.finish().expect("finishes");
        let bytes = std::fs::read(&live).expect("read");
        let summary = mcap::Summary::read(&bytes)
            .expect("valid")
            .expect("summary");
        assert!(summary.stats.map(|s| s.message_count) > Some(snap.messages));
    }

    #[test]
    fn a_file_just_begun_with_nothing_on_disk_is_an_empty_log_of_its_format() {
        let dir = tempfile::tempdir().expect("tempdir");
        for (name, on_disk, profile) in [
            ("a.mcap", &b""[..], ""),
            ("a-ros2.mcap", &b""[..], "ros2"),
            ("b-ros2.mcap", &MAGIC[..5], "ros2"),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, on_disk).expect("write");
            let mut s = snapshot(&path, dir.path()).expect("a snapshot");
            assert_eq!(s.messages, 0);
            let mut bytes = Vec::new();
            s.file.read_to_end(&mut bytes).expect("read");
            mcap::Summary::read(&bytes)
                .expect("valid")
                .expect("summary");
            match mcap::read::LinearReader::new(&bytes)
                .expect("mcap")
                .next()
                .expect("a record")
                .expect("readable")
            {
                mcap::records::Record::Header(h) => assert_eq!(h.profile, profile, "{name}"),
                other => panic!("starts with {other:?}"),
            }
        }
    }

    #[test]
    fn a_file_that_is_no_mcap_is_refused_and_a_failed_recovery_leaves_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("not.mcap");
        std::fs::write(&path, b"hello, this is no MCAP file").expect("write");
        let e = recover(&path).expect_err("refused");
        assert!(e.to_string().contains("is not an MCAP file"), "{e}");
        let e = snapshot(&path, dir.path()).expect_err("refused");
        assert!(e.to_string().contains("is not an MCAP file"), "{e}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(Result::ok)
            .map(|e| e.file_name())
            .collect();
        assert_eq!(left, vec![std::ffi::OsString::from("not.mcap")]);
    }
}
