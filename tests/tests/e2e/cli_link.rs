//! `hilare emulate` and `hilare upload` as a user runs them, in two processes over a pty.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

fn hilare() -> Command {
    Command::new(hilare_tests::hilare_bin())
}

struct Emulate(Child);

impl Drop for Emulate {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn emulate(link: &Path, extra: &[&str]) -> (Emulate, String) {
    let mut child = hilare()
        .args(["emulate", "--pty", link.to_str().expect("utf-8")])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("hilare emulate starts");
    let stdout = child.stdout.take().expect("piped");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("prints the device path");
    (Emulate(child), line.trim().to_string())
}

#[test]
fn upload_json_reports_the_documented_figures_and_emulate_stops_on_sigint() {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("epuck");
    let (mut emu, device) = emulate(&link, &["--latency-ms", "10", "--start", "200,200,0"]);
    assert_eq!(Path::new(&device), link);
    let plan = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/trajectories/rectangle.json");
    let out = hilare()
        .args([
            "upload",
            "--device",
            &device,
            "--waypoints",
            plan.to_str().expect("utf-8"),
            "--json",
        ])
        .output()
        .expect("hilare upload runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["waypoints"], 4);
    assert_eq!(v["outcome"], "committed");
    for key in ["frames_sent", "bytes_sent", "retransmissions"] {
        assert!(v[key].as_u64().is_some(), "{key} in {v}");
    }
    let bytes = v["bytes_sent"].as_f64().expect("bytes");
    let wire = v["wire_time_s"].as_f64().expect("wire time");
    assert!((wire - bytes * 10.0 / 115_200.0).abs() < 1e-9, "{v}");
    assert!(v["elapsed_s"].as_f64().expect("elapsed") > 0.0);

    // Over capacity: refused before anything is sent, with the robot's own limit in the message.
    let big = dir.path().join("big.json");
    let wps: Vec<String> = (0..4097)
        .map(|i| format!(r#"{{"x_mm":{i},"y_mm":0}}"#))
        .collect();
    std::fs::write(&big, format!(r#"{{"waypoints":[{}]}}"#, wps.join(","))).expect("write");
    let out = hilare()
        .args([
            "upload",
            "--device",
            &device,
            "--waypoints",
            big.to_str().expect("utf-8"),
        ])
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("at most 4096") && err.contains("nothing was sent"),
        "{err}"
    );

    kill(Pid::from_raw(emu.0.id() as i32), Signal::SIGINT).expect("signal");
    let status = emu.0.wait().expect("exits");
    assert!(status.success(), "{status:?}");
    assert!(!link.exists(), "the device link is removed on exit");
}

#[test]
fn upload_to_a_missing_device_says_what_to_check() {
    let plan = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/trajectories/rectangle.json");
    let out = hilare()
        .args([
            "upload",
            "--device",
            "/dev/hilare-no-such-device",
            "--waypoints",
            plan.to_str().expect("utf-8"),
        ])
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cannot open /dev/hilare-no-such-device") && err.contains("docs/robots.md"),
        "{err}"
    );
}

/// `/dev/null`, a file or a folder given as a robot's device: said to be no serial port,
/// by `upload` and by `serve`, with no Bluetooth pairing hint (it had nothing to do with it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_that_is_no_serial_port_is_said_to_be_none() {
    let plan = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/trajectories/rectangle.json");
    let dir = tempfile::tempdir().expect("tempdir");
    for (device, what) in [
        ("/dev/null", "a character device that is not a terminal"),
        (plan.to_str().expect("utf-8"), "a regular file"),
        (dir.path().to_str().expect("utf-8"), "a directory"),
    ] {
        let out = hilare()
            .args(["upload", "--device", device, "--waypoints"])
            .arg(&plan)
            .output()
            .expect("runs");
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&format!("{device} is {what}, not a serial port")),
            "{err}"
        );
        assert!(!err.contains("paired"), "{err}");
    }
    let (serve, base) = hilare_tests::serve(&[
        "--robot".into(),
        "null=/dev/null".into(),
        "--log-dir".into(),
        dir.path().join("logs").display().to_string(),
    ])
    .await;
    let c = reqwest::Client::new();
    let v = hilare_tests::robot_until(
        &c,
        &base,
        "null",
        "a link error",
        std::time::Duration::from_secs(10),
        |v| v["link_error"].is_string(),
    )
    .await;
    let e = v["link_error"].as_str().unwrap_or_default();
    assert!(
        e.contains("/dev/null is a character device that is not a terminal, not a serial port")
            && !e.contains("paired"),
        "{e}"
    );
    hilare_tests::stop(serve, Signal::SIGTERM).await;
}

/// The true pose `hilare emulate` printed last: `… true pose X,Y,THETA…`.
fn true_pose(final_line: &str) -> (f64, f64) {
    let pose = final_line
        .split("true pose ")
        .nth(1)
        .unwrap_or_else(|| panic!("no pose in {final_line:?}"));
    let xy: Vec<f64> = pose
        .split(',')
        .take(2)
        .map(|v| v.trim().parse().expect("a number"))
        .collect();
    (xy[0], xy[1])
}

/// `upload --start` (the README's example) stays with the robot until its run ends, keeping
/// the link alive, and says how it ended with the run record's figures; before, it left
/// after the upload and the robot, missing its host, stopped itself after 61 mm.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_start_follows_the_run_to_its_end_and_reports_its_metrics() {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("epuck");
    let plan = dir.path().join("line.json");
    std::fs::write(&plan, r#"{"waypoints":[{"x_mm":250,"y_mm":0}]}"#).expect("write");
    let (emu, lines) = hilare_tests::emulate_piped(&link, &[]).await;
    let out = tokio::process::Command::new(hilare_tests::hilare_bin())
        .arg("upload")
        .args(hilare_tests::time_scale_args())
        .arg("--device")
        .arg(&link)
        .arg("--waypoints")
        .arg(&plan)
        .args(["--start", "--json"])
        .output();
    let out = tokio::time::timeout(std::time::Duration::from_secs(60), out)
        .await
        .expect("the run ends")
        .expect("runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["outcome"], "committed", "{v}");
    let run = &v["run"];
    assert_eq!(run["end_state"], "completed", "{v}");
    assert_eq!(run["reached_final_waypoint"], true, "{v}");
    // 250 mm at the paper's 40 mm/s, and the final approach: robot seconds.
    let duration = run["duration_s"].as_f64().expect("duration");
    assert!((6.0..15.0).contains(&duration), "{v}");
    assert!(run["samples"].as_u64().expect("samples") > 100, "{v}");
    let avg = run["avg_cross_track_error_mm"].as_f64().expect("avg");
    let max = run["max_cross_track_error_mm"].as_f64().expect("max");
    assert!((0.0..=max).contains(&avg) && max < 5.0, "{v}");
    let verr = run["avg_linear_velocity_error_mm_s"]
        .as_f64()
        .expect("v error");
    assert!(verr.is_finite() && verr >= 0.0, "{v}");
    assert_eq!(run["v_r_mm_s"], 40.0, "{v}");
    let x = run["final_x_mm"].as_f64().expect("x");
    assert!((x - 250.0).abs() < 10.0, "{v}");
    // The robot itself is there, not 61 mm along.
    let (tx, ty) = true_pose(&hilare_tests::emulator_final_line(emu, lines).await);
    assert!((tx - 250.0).abs() < 10.0 && ty.abs() < 5.0, "{tx},{ty}");
}

/// Ctrl-C while `upload --start` follows a run stops the robot first, at once, and says
/// how the run ended; the robot is where the tool last saw it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_while_following_stops_the_robot_then_exits_with_the_run_stopped() {
    use tokio::io::AsyncBufReadExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("epuck");
    let plan = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/trajectories/rectangle.json");
    let (emu, lines) = hilare_tests::emulate_piped(&link, &["--start", "200,200,0"]).await;
    let mut upload = tokio::process::Command::new(hilare_tests::hilare_bin())
        .arg("upload")
        .args(hilare_tests::time_scale_args())
        .arg("--device")
        .arg(&link)
        .arg("--waypoints")
        .arg(&plan)
        .arg("--start")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("upload starts");
    let mut progress = tokio::io::BufReader::new(upload.stderr.take().expect("piped")).lines();
    // Two seconds of the run, as the progress lines count them.
    let mut seen = Vec::new();
    let driving = tokio::time::timeout(std::time::Duration::from_secs(30), async {
        while let Ok(Some(l)) = progress.next_line().await {
            seen.push(l.clone());
            if l.trim_start().starts_with("2.0 s  waypoint 2/4") {
                return true;
            }
        }
        false
    })
    .await;
    assert!(matches!(driving, Ok(true)), "no progress line: {seen:?}");
    let pid = Pid::from_raw(upload.id().expect("running") as i32);
    kill(pid, Signal::SIGINT).expect("signal");
    let status = tokio::time::timeout(std::time::Duration::from_secs(5), upload.wait())
        .await
        .expect("exits at once")
        .expect("status");
    assert_eq!(status.code(), Some(1), "a stopped run is no success");
    let mut rest = String::new();
    while let Ok(Some(l)) = progress.next_line().await {
        rest.push_str(&l);
        rest.push('\n');
    }
    assert!(
        rest.contains("SIGINT: Stop sent and confirmed by the robot"),
        "{rest}"
    );
    let mut stdout = String::new();
    tokio::io::AsyncReadExt::read_to_string(&mut upload.stdout.take().expect("piped"), &mut stdout)
        .await
        .expect("stdout");
    let summary = stdout
        .lines()
        .find(|l| l.starts_with("run stopped after"))
        .unwrap_or_else(|| panic!("no summary in {stdout}"));
    assert!(
        summary.contains("did not reach the final waypoint")
            && summary.contains("cross-track error avg"),
        "{summary}"
    );
    let at: Vec<f64> = summary
        .split(", at ")
        .nth(1)
        .and_then(|r| r.split(" mm").next())
        .expect("where it stopped")
        .split(',')
        .map(|v| v.parse().expect("a number"))
        .collect();
    // A second of robot time later the robot has not moved on: it was stopped, not
    // left to its link-loss timer (1.5 s, 60 mm at 40 mm/s).
    hilare_tests::robot_time_passes(1_000).await;
    let (tx, ty) = true_pose(&hilare_tests::emulator_final_line(emu, lines).await);
    assert!(
        (tx - at[0]).hypot(ty - at[1]) < 5.0,
        "stopped at {at:?}, robot at {tx},{ty}"
    );
    assert!(tx > 260.0, "it drove before the stop: {tx}");
}

/// A followed run whose robot vanishes ends `link_lost`, with a non-zero exit, once the
/// robot has surely stopped itself.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_start_ends_link_lost_when_the_robot_vanishes() {
    use tokio::io::AsyncBufReadExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("epuck");
    let plan = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/trajectories/rectangle.json");
    let (mut emu, _lines) = hilare_tests::emulate_piped(&link, &["--start", "200,200,0"]).await;
    let mut upload = tokio::process::Command::new(hilare_tests::hilare_bin())
        .arg("upload")
        .args(hilare_tests::time_scale_args())
        .arg("--device")
        .arg(&link)
        .arg("--waypoints")
        .arg(&plan)
        .arg("--start")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("upload starts");
    let mut progress = tokio::io::BufReader::new(upload.stderr.take().expect("piped")).lines();
    let driving = tokio::time::timeout(std::time::Duration::from_secs(30), async {
        while let Ok(Some(l)) = progress.next_line().await {
            if l.trim_start().starts_with("1.0 s  waypoint") {
                return true;
            }
        }
        false
    })
    .await;
    assert!(matches!(driving, Ok(true)), "no progress line");
    emu.kill().await.expect("the robot vanishes");
    let out = tokio::time::timeout(
        std::time::Duration::from_secs(20),
        upload.wait_with_output(),
    )
    .await
    .expect("gives up")
    .expect("output");
    assert_eq!(out.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("run link_lost after"), "{stdout}");
}
