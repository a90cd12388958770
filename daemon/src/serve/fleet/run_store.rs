//! Run records kept across restarts: one JSON-lines file per robot,
//! `LOG_DIR/runs/ROBOT.jsonl`, appended to as runs start and end.
//!
//! Why a file of its own and not the MCAP logs: reading the records back from
//! the logs at start would mean reading every telemetry sample of every file
//! (hundreds of MiB) through the run tracker, and the logs hold no run numbers.
//! This file is small (at most about two windows of records) and read whole.
//!
//! A line is appended with one `write` (`O_APPEND`) and flushed to the disk
//! before the next, so a crash loses at most the line being written; a torn
//! last line is cut off when the file is next opened, before anything is
//! appended after it. Past [`COMPACT_AT`] lines the file is rewritten with the
//! last [`RUNS_KEPT`] records, into a new file renamed over the old one.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::runs::{ToStore, RUNS_KEPT};
use super::view::RunView;

/// Lines past which the file is rewritten with the records kept.
const COMPACT_AT: usize = 2 * RUNS_KEPT + 64;

/// One line of the file.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
enum Line {
    /// A run started: its number is taken.
    Started {
        /// Its number.
        run_id: u32,
    },
    /// A run's record, for good.
    Ended(Box<RunView>),
}

/// What a robot's file held when it was opened.
#[derive(Debug, Default)]
pub(crate) struct Loaded {
    /// The last [`RUNS_KEPT`] records, oldest first.
    pub runs: Vec<RunView>,
    /// The highest run number ever given (started runs too).
    pub last_run_id: u32,
    /// Lines that could not be read (a torn last line, or damage).
    pub skipped: usize,
}

/// A robot's run file, open for appending.
#[derive(Debug)]
pub(crate) struct RunStore {
    path: PathBuf,
    file: Option<File>,
    lines: usize,
    /// Why the last write failed, to say it once.
    failed: Option<String>,
}

impl RunStore {
    /// Opens (creating `dir`) robot `robot`'s file and reads what it holds; a torn
    /// last line is cut off, and a file past [`COMPACT_AT`] lines rewritten.
    pub(crate) fn open(dir: &Path, robot: &str) -> io::Result<(Self, Loaded)> {
        fs::create_dir_all(dir)?;
        let path = dir.join(format!("{robot}.jsonl"));
        let (loaded, lines, torn) = read(&path)?;
        let mut store = Self {
            path,
            file: None,
            lines,
            failed: None,
        };
        if torn || lines > COMPACT_AT || loaded.skipped > 0 {
            store.rewrite(&loaded.runs, loaded.last_run_id)?;
        }
        store.file = Some(
            OpenOptions::new()
                .create(true)
                .append(true)
                .open(&store.path)?,
        );
        Ok((store, loaded))
    }

    /// Where the file is.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Appends `items`, one line each, each flushed to the disk; rewrites the file
    /// with the records kept once it is past [`COMPACT_AT`] lines. Says why if a
    /// write failed and the last did not.
    pub(crate) fn append(&mut self, items: &[ToStore]) -> Option<String> {
        match self.try_append(items) {
            Ok(()) => {
                self.failed = None;
                None
            }
            Err(e) => {
                // The next append opens the file again, and cuts nothing: a line torn
                // here is cut off when the file is next opened at start.
                self.file = None;
                let why = format!("cannot write run records to {}: {e}", self.path.display());
                let new = self.failed.as_deref() != Some(&why);
                self.failed = Some(why.clone());
                new.then_some(why)
            }
        }
    }

    fn try_append(&mut self, items: &[ToStore]) -> io::Result<()> {
        let file = match self.file.as_mut() {
            Some(f) => f,
            None => self.file.insert(
                OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&self.path)?,
            ),
        };
        for item in items {
            let line = match item {
                ToStore::Started(run_id) => Line::Started { run_id: *run_id },
                ToStore::Ended(run) => Line::Ended(run.clone()),
            };
            let mut bytes = serde_json::to_vec(&line).map_err(io::Error::other)?;
            bytes.push(b'\n');
            // One write per line: appended whole, or (a crash, a full disk) torn at the end only.
            file.write_all(&bytes)?;
            file.sync_data()?;
            self.lines += 1;
        }
        if self.lines > COMPACT_AT {
            let (loaded, _, _) = read(&self.path)?;
            self.rewrite(&loaded.runs, loaded.last_run_id)?;
        }
        Ok(())
    }

    /// Replaces the file with `runs`' records and the number `last_run_id`, through a
    /// new file renamed over it: a crash leaves the old file or the new, whole.
    fn rewrite(&mut self, runs: &[RunView], last_run_id: u32) -> io::Result<()> {
        let tmp = self.path.with_extension("jsonl.new");
        let mut out = Vec::new();
        for run in runs {
            serde_json::to_writer(&mut out, &Line::Ended(Box::new(run.clone())))
                .map_err(io::Error::other)?;
            out.push(b'\n');
        }
        if runs.last().is_none_or(|r| r.run_id < last_run_id) {
            serde_json::to_writer(
                &mut out,
                &Line::Started {
                    run_id: last_run_id,
                },
            )
            .map_err(io::Error::other)?;
            out.push(b'\n');
        }
        {
            let mut f = File::create(&tmp)?;
            f.write_all(&out)?;
            f.sync_all()?;
        }
        self.file = None;
        fs::rename(&tmp, &self.path)?;
        self.lines = runs.len() + 1;
        self.file = Some(OpenOptions::new().append(true).open(&self.path)?);
        Ok(())
    }
}

/// What the file at `path` holds, its lines, and whether its last is torn.
fn read(path: &Path) -> io::Result<(Loaded, usize, bool)> {
    let text = match fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(e),
    };
    let mut loaded = Loaded::default();
    let mut lines = 0;
    for raw in text.split(|&b| b == b'\n').filter(|l| !l.is_empty()) {
        lines += 1;
        match serde_json::from_slice::<Line>(raw) {
            Ok(Line::Started { run_id }) => {
                loaded.last_run_id = loaded.last_run_id.max(run_id);
            }
            Ok(Line::Ended(run)) => {
                loaded.last_run_id = loaded.last_run_id.max(run.run_id);
                loaded.runs.push(*run);
            }
            Err(_) => loaded.skipped += 1,
        }
    }
    if loaded.runs.len() > RUNS_KEPT {
        loaded.runs.drain(..loaded.runs.len() - RUNS_KEPT);
    }
    let torn = !text.is_empty() && !text.ends_with(b"\n");
    Ok((loaded, lines, torn))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(run_id: u32) -> RunView {
        RunView {
            run_id,
            plan_id: 7,
            active: false,
            avg_cross_track_error_mm: 1.5,
            avg_linear_velocity_error_mm_s: 2.0,
            max_cross_track_error_mm: 3.0,
            duration_s: 4.0,
            reached_final_waypoint: true,
            end_state: Some(crate::run::RunEnd::Completed),
            log_file: "hilare-1-000.mcap".into(),
            samples: 10,
            samples_missed: 0,
            start_log_ns: 1_000 + u64::from(run_id),
            ground_truth: None,
            ground_truth_settled: true,
            correction: None,
        }
    }

    #[test]
    fn records_come_back_and_numbers_go_on_after_the_highest_started() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (mut s, loaded) = RunStore::open(dir.path(), "r1").expect("opens");
        assert!(loaded.runs.is_empty());
        assert_eq!(loaded.last_run_id, 0);
        let items = [
            ToStore::Started(1),
            ToStore::Ended(Box::new(run(1))),
            ToStore::Started(2),
        ];
        assert_eq!(s.append(&items), None);
        drop(s);
        let (_, loaded) = RunStore::open(dir.path(), "r1").expect("opens again");
        assert_eq!(loaded.runs, vec![run(1)]);
        assert_eq!(loaded.last_run_id, 2, "run 2 started: its number is taken");
        assert_eq!(loaded.skipped, 0);
    }

    #[test]
    fn a_torn_last_line_loses_that_record_only_and_is_cut_before_the_next() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (mut s, _) = RunStore::open(dir.path(), "r1").expect("opens");
        s.append(&[
            ToStore::Ended(Box::new(run(1))),
            ToStore::Ended(Box::new(run(2))),
        ]);
        let path = s.path().to_path_buf();
        drop(s);
        // A crash in the middle of the third line.
        let mut f = OpenOptions::new().append(true).open(&path).expect("open");
        f.write_all(br#"{"ended":{"run_id":3,"plan"#)
            .expect("write");
        drop(f);
        let (mut s, loaded) = RunStore::open(dir.path(), "r1").expect("opens");
        assert_eq!(loaded.runs, vec![run(1), run(2)]);
        assert_eq!(loaded.skipped, 1);
        s.append(&[ToStore::Ended(Box::new(run(4)))]);
        drop(s);
        let (_, loaded) = RunStore::open(dir.path(), "r1").expect("opens");
        assert_eq!(
            loaded.runs.iter().map(|r| r.run_id).collect::<Vec<_>>(),
            [1, 2, 4],
            "the record after the torn line is whole"
        );
        assert_eq!(loaded.skipped, 0);
    }

    #[test]
    fn the_file_stays_bounded_and_keeps_the_newest_records_and_the_numbering() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (mut s, _) = RunStore::open(dir.path(), "r1").expect("opens");
        // Two lines a run: past COMPACT_AT once, and well into the next round.
        for id in 1..=1_500 {
            s.append(&[ToStore::Started(id), ToStore::Ended(Box::new(run(id)))]);
        }
        s.append(&[ToStore::Started(1_501)]);
        let lines = fs::read_to_string(s.path()).expect("read").lines().count();
        assert!(lines <= COMPACT_AT, "{lines} lines");
        drop(s);
        let (_, loaded) = RunStore::open(dir.path(), "r1").expect("opens");
        assert_eq!(loaded.runs.len(), RUNS_KEPT);
        assert_eq!(loaded.runs.first().map(|r| r.run_id), Some(501));
        assert_eq!(loaded.runs.last().map(|r| r.run_id), Some(1_500));
        assert_eq!(loaded.last_run_id, 1_501);
    }
}
