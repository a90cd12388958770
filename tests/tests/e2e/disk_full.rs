//! `hilare serve` logging onto a disk that fills up and then has room again:
//! a small tmpfs of its own (mounting one needs root, as CI has; the test says
//! so and fails rather than passing untested without it).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

use hilare_tests::{get_json, serve, stop};

/// A tmpfs mounted for the test, unmounted when it ends.
struct Tmpfs {
    dir: PathBuf,
    _parent: tempfile::TempDir,
}

impl Tmpfs {
    fn mount(size: &str) -> Self {
        let parent = tempfile::tempdir().expect("tempdir");
        let dir = parent.path().join("logs");
        std::fs::create_dir(&dir).expect("mount point");
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&dir)
            .output()
            .expect("mount runs");
        assert!(
            out.status.success(),
            "this test mounts a small tmpfs to fill it and needs root for that (CI runs as root): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self {
            dir,
            _parent: parent,
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.dir).status();
    }
}

fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .expect("log dir")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    v
}

/// Messages in a finished MCAP file, read by its summary as an indexed reader does.
fn finished_messages(path: &Path) -> Option<u64> {
    let bytes = std::fs::read(path).ok()?;
    let summary = mcap::Summary::read(&bytes).ok()??;
    summary.stats.map(|s| s.message_count)
}

async fn health_until(c: &reqwest::Client, base: &str, what: &str, pred: impl Fn(&Value) -> bool) {
    let t0 = Instant::now();
    loop {
        let h = get_json(c, format!("{base}/healthz")).await;
        if pred(&h) {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "timed out: {what}: {h}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn a_full_disk_leaves_one_file_finished_with_what_fit_and_names_no_empty_file() {
    let fs = Tmpfs::mount("2m");
    let (daemon, base) = serve(&["--log-dir".into(), fs.dir.display().to_string()]).await;
    let c = reqwest::Client::new();
    // The robot streams telemetry from its link up: the first file has chunks on disk.
    let first = loop {
        let files = mcap_files(&fs.dir);
        if let Some(f) = files.first() {
            if std::fs::metadata(f).map_or(0, |m| m.len()) > 1000 {
                break f.clone();
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };

    // Fill the disk.
    let filler = fs.dir.join("filler");
    let mut f = std::fs::File::create(&filler).expect("filler");
    let block = vec![0u8; 4096];
    while f.write_all(&block).and_then(|()| f.sync_all()).is_ok() {}
    drop(f);
    health_until(&c, &base, "the log error", |h| {
        h["log_error"]
            .as_str()
            .is_some_and(|e| e.contains("No space left on device"))
    })
    .await;

    // A run made while it is full names no file: none holds it.
    let r = c
        .put(format!("{base}/api/v1/robots/sim-1/plan"))
        .json(&serde_json::json!({"waypoints": [
            {"x_mm": 200, "y_mm": 200}, {"x_mm": 600, "y_mm": 200},
            {"x_mm": 600, "y_mm": 500}, {"x_mm": 200, "y_mm": 500}
        ]}))
        .send()
        .await
        .expect("plan");
    assert_eq!(r.status(), 202);
    hilare_tests::robot_until(
        &c,
        &base,
        "sim-1",
        "the plan ready",
        Duration::from_secs(20),
        |v| v["plan"]["state"] == "ready",
    )
    .await;
    let t0 = Instant::now();
    let r = c
        .post(format!("{base}/api/v1/robots/sim-1/start"))
        .send()
        .await
        .expect("start");
    assert_eq!(r.status(), 200);
    let run = loop {
        let runs = get_json(&c, format!("{base}/api/v1/robots/sim-1/runs")).await;
        if let Some(run) = runs.as_array().and_then(|a| a.last()).cloned() {
            break run;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no run: {runs}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(run["log_file"], "", "the run names no file: {run}");
    let path = c
        .get(format!(
            "{base}/api/v1/robots/sim-1/runs/{}/path.svg",
            run["run_id"]
        ))
        .send()
        .await
        .expect("path.svg");
    assert_eq!(path.status(), 404);
    let problem = path.text().await.expect("text");
    assert!(problem.contains("in no log file"), "{problem}");

    // Seconds of a full disk: still the one file that filled it, no new empty ones.
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(mcap_files(&fs.dir), vec![first.clone()]);
    assert_eq!(
        finished_messages(&first),
        None,
        "unfinished while it is full"
    );

    // Room again: logging resumes in one new file, and the one that filled the
    // disk is finished with what reached it, readable by an indexed reader.
    std::fs::remove_file(&filler).expect("free the disk");
    health_until(&c, &base, "the log written again", |h| {
        h["log_error"].is_null()
    })
    .await;
    let h = get_json(&c, format!("{base}/healthz")).await;
    assert!(
        h["log_items_lost"].as_u64().is_some_and(|n| n > 0),
        "what the full disk lost is counted: {h}"
    );
    assert_eq!(h["status"], "ok");
    let t0 = Instant::now();
    while finished_messages(&first).is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the file that filled the disk is not finished"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(finished_messages(&first).is_some_and(|n| n > 0));
    let files = mcap_files(&fs.dir);
    assert_eq!(files.len(), 2, "{files:?}");
    assert!(std::fs::metadata(&files[1]).expect("new file").len() > 0);
    assert!(
        !fs.dir
            .join(first.with_extension("mcap.recovering"))
            .exists(),
        "no copy left behind"
    );

    assert!(stop(daemon, nix::sys::signal::Signal::SIGINT)
        .await
        .success());
    for f in mcap_files(&fs.dir) {
        assert!(finished_messages(&f).is_some(), "{f:?} finished at stop");
    }
}
