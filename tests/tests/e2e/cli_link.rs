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
            "--start",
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
    let (serve, base) = hilare_tests::serve(&["--robot".into(), "null=/dev/null".into()]).await;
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
