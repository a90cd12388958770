//! Workspace-level end-to-end tests of hilare; see `tests/` for the tests themselves.
//!
//! The helpers here build the fixtures those tests share.

use hilare_firmware_link::protocol::link::host::HostLinkConfig;
use hilare_firmware_link::protocol::{Pose, Waypoint};
use hilare_firmware_link::sim::harness::LinkHarness;
use hilare_firmware_link::sim::radio::RadioConfig;
use hilare_firmware_link::sim::SimConfig;

/// The paper's rectangle (section 4.2.2).
pub fn rectangle() -> Vec<Waypoint> {
    vec![
        Waypoint::new(200.0, 200.0),
        Waypoint::new(600.0, 200.0),
        Waypoint::new(600.0, 500.0),
        Waypoint::new(200.0, 500.0),
    ]
}

/// An emulated robot at the paper's start pose behind a clean 115200-baud link, connected.
pub fn connected_harness() -> LinkHarness {
    let mut h = LinkHarness::new(
        &SimConfig {
            start: Pose::new(200.0, 200.0, 0.0),
            ..SimConfig::default()
        },
        HostLinkConfig::default(),
        RadioConfig {
            latency_ms: 10,
            ..RadioConfig::default()
        },
        1,
    );
    assert!(h.connect(5_000), "the emulated robot answers the hello");
    h
}

/// The `hilare` binary, built by cargo if it is not up to date.
pub fn hilare_bin() -> std::path::PathBuf {
    escargot::CargoBuild::new()
        .package("hilare-daemon")
        .bin("hilare")
        .run()
        .expect("hilare builds")
        .path()
        .to_path_buf()
}

/// Starts `hilare emulate --pty DEV` with `args` and waits until the device exists.
pub async fn emulate(dev: &std::path::Path, args: &[&str]) -> tokio::process::Child {
    use tokio::io::AsyncBufReadExt;
    let mut emu = tokio::process::Command::new(hilare_bin())
        .arg("emulate")
        .args(args)
        .arg("--pty")
        .arg(dev)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("emulator starts");
    let mut line = String::new();
    tokio::io::BufReader::new(emu.stdout.take().expect("piped"))
        .read_line(&mut line)
        .await
        .expect("prints its path");
    emu
}

/// Like [`emulate`], keeping the emulator's stdout for [`emulator_final_line`].
pub async fn emulate_piped(
    dev: &std::path::Path,
    args: &[&str],
) -> (
    tokio::process::Child,
    tokio::io::Lines<tokio::io::BufReader<tokio::process::ChildStdout>>,
) {
    use tokio::io::AsyncBufReadExt;
    let mut emu = tokio::process::Command::new(hilare_bin())
        .arg("emulate")
        .args(args)
        .arg("--pty")
        .arg(dev)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("emulator starts");
    let mut lines = tokio::io::BufReader::new(emu.stdout.take().expect("piped")).lines();
    lines
        .next_line()
        .await
        .expect("stdout")
        .expect("prints its path");
    (emu, lines)
}

/// Stops an emulator from [`emulate_piped`] with SIGINT and returns what it
/// printed last: `final wheel speeds L,R steps/s, true pose X,Y,THETA`.
pub async fn emulator_final_line(
    emu: tokio::process::Child,
    mut lines: tokio::io::Lines<tokio::io::BufReader<tokio::process::ChildStdout>>,
) -> String {
    assert!(stop(emu, nix::sys::signal::Signal::SIGINT).await.success());
    let mut last = String::new();
    while let Ok(Some(l)) = lines.next_line().await {
        last = l;
    }
    last
}

/// Starts `hilare serve` on a free loopback port with `args`; returns it and its base URL.
pub async fn serve(args: &[String]) -> (tokio::process::Child, String) {
    use tokio::io::AsyncBufReadExt;
    let mut serve = tokio::process::Command::new(hilare_bin())
        .args(["serve", "--listen", "127.0.0.1:0", "--no-foxglove"])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("serve starts");
    let mut lines = tokio::io::BufReader::new(serve.stdout.take().expect("piped")).lines();
    let base = loop {
        let l = lines.next_line().await.expect("stdout").expect("a line");
        if let Some(u) = l.strip_prefix("listening on ") {
            break u.trim().to_string();
        }
    };
    (serve, base)
}

/// Sends `signal` to `child` and waits (up to 20 s) for it to exit.
pub async fn stop(
    mut child: tokio::process::Child,
    signal: nix::sys::signal::Signal,
) -> std::process::ExitStatus {
    let pid = child.id().expect("running") as i32;
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), signal).expect("signal");
    tokio::time::timeout(std::time::Duration::from_secs(20), child.wait())
        .await
        .expect("stops in time")
        .expect("exit status")
}

/// GETs `url` and reads the answer as JSON.
pub async fn get_json(c: &reqwest::Client, url: String) -> serde_json::Value {
    c.get(url)
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json")
}

/// Polls robot `id`'s view until `pred` holds, for at most `limit`; returns the view.
pub async fn robot_until(
    c: &reqwest::Client,
    base: &str,
    id: &str,
    what: &str,
    limit: std::time::Duration,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let t0 = std::time::Instant::now();
    loop {
        if let Ok(r) = c.get(format!("{base}/api/v1/robots/{id}")).send().await {
            if let Ok(v) = r.json::<serde_json::Value>().await {
                if pred(&v) {
                    return v;
                }
            }
        }
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}
