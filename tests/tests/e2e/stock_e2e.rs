//! A robot on its stock firmware (Advanced Sercom), driven from `hilare serve`:
//! `hilare emulate --protocol asercom` on a pty, the daemon running the controller.

use std::path::Path;
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use serde_json::{json, Value};

// Every test here runs at the tests' time scale ([`time_scale`]): the stock
// driver's timers and the emulator's impairments are all in robot time. The
// driver's control loop runs in the daemon, across the pty, so a time scale
// also multiplies the wall clock's jitter into robot time: at 5x the
// rectangle's cross-track error went from 3.7 to 6.0 mm. On the short path
// pinned against `hilare simulate` it does not show: at 1x to 5x, and at 5x
// beside two CPU hogs, cross-track and velocity error stayed within 1.4 % of
// the emulator's and the duration within 0.8 %, against tolerances of 10 %
// and 2 %. The rectangle's figures for the stock robot are pinned in virtual
// time, on the same driver and emulated robot (`bench::tests`,
// docs/benchmarks.md).
use hilare_tests::{
    emulate, emulate_piped, emulator_final_line, get_json, serve, serve_at, stop, time_scale,
};

/// `hilare serve` with one stock robot `stock` on `dev`, as the emulator builds
/// it, its link at the tests' time scale.
async fn serve_stock(dir: &Path, dev: &Path) -> (tokio::process::Child, String) {
    let cfg = dir.join("h.toml");
    std::fs::write(
        &cfg,
        format!(
            "[[robots]]\nid = \"stock\"\ndevice = {:?}\nprotocol = \"asercom\"\n# The emulator builds its robot to the paper's Table 1.\nwheel_diameter_mm = 40\naxle_mm = 54\nstart = {{ x_mm = 200, y_mm = 200, theta_rad = 0 }}\n",
            dev.display().to_string()
        ),
    )
    .expect("config");
    serve(&[
        "--config".into(),
        cfg.display().to_string(),
        "--log-dir".into(),
        dir.join("logs").display().to_string(),
    ])
    .await
}

/// Waits for the robot's link to come up; returns the robot as the API shows it.
async fn wait_up(c: &reqwest::Client, base: &str) -> Value {
    let t0 = Instant::now();
    loop {
        let v = get_json(c, format!("{base}/api/v1/robots/stock")).await;
        if v["link_state"] == "up" {
            return v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "stock robot never came up: {v}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The paper's rectangle, 29 s: for a run stopped on its first straight.
fn rectangle() -> Value {
    json!([
        {"x_mm": 200, "y_mm": 200}, {"x_mm": 600, "y_mm": 200},
        {"x_mm": 600, "y_mm": 500}, {"x_mm": 200, "y_mm": 500}
    ])
}

/// A straight and a left turn onto a second one, about 6 s: a run to its end.
fn short_path() -> Value {
    json!([{"x_mm": 200, "y_mm": 200}, {"x_mm": 320, "y_mm": 200}, {"x_mm": 320, "y_mm": 260}])
}

async fn start_plan(c: &reqwest::Client, base: &str, waypoints: Value) {
    let plan = json!({"waypoints": waypoints, "start": true});
    let r = c
        .put(format!("{base}/api/v1/robots/stock/plan"))
        .json(&plan)
        .send()
        .await
        .expect("put");
    assert_eq!(r.status(), 202);
}

/// Waits for the first run to end; returns its record.
async fn wait_run_end(c: &reqwest::Client, base: &str) -> Value {
    let t0 = Instant::now();
    loop {
        let runs = get_json(c, format!("{base}/api/v1/robots/stock/runs")).await;
        if let Some(r) = runs
            .as_array()
            .and_then(|a| a.first())
            .filter(|r| r["active"] == false)
        {
            return r.clone();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the run did not end: {runs}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The numbers of `key A,B[,C]` in the emulator's final line.
fn numbers_after(line: &str, key: &str) -> Vec<f64> {
    let rest = line
        .split(key)
        .nth(1)
        .unwrap_or_else(|| panic!("{key} in {line:?}"));
    rest.split_whitespace()
        .next()
        .unwrap_or("")
        .split(',')
        .map(|v| v.parse().unwrap_or_else(|_| panic!("a number in {line:?}")))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stock_robot_drives_a_path_with_a_turn_end_to_end() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("stock");
    let emu = emulate(&dev, &["--protocol", "asercom", "--start", "200,200,0"]).await;
    let (daemon, base) = serve_stock(dir.path(), &dev).await;
    let c = reqwest::Client::new();
    let robot = wait_up(&c, &base).await;
    assert_eq!(
        robot["firmware"], "Version 2.0 January 2018",
        "what the firmware answered to V"
    );
    start_plan(&c, &base, short_path()).await;
    let run = wait_run_end(&c, &base).await;
    assert_eq!(run["reached_final_waypoint"], true, "{run}");
    // The tracker in the daemon drives the path as the emulated hilare
    // firmware does (`hilare simulate`, the same geometry): to 10 % (the
    // rectangle's host-side loop cost about 4 %), the duration to 2 %.
    let path = dir.path().join("path.json");
    std::fs::write(&path, json!({ "waypoints": short_path() }).to_string()).expect("path");
    let out = std::process::Command::new(hilare_tests::hilare_bin())
        .args(["simulate", "--json", "--start", "200,200,0", "--waypoints"])
        .arg(&path)
        .output()
        .expect("simulate runs");
    assert!(out.status.success(), "{out:?}");
    let sim: Value = serde_json::from_slice(&out.stdout).expect("json");
    for (key, tol) in [
        ("avg_cross_track_error_mm", 0.10),
        ("avg_linear_velocity_error_mm_s", 0.10),
        ("duration_s", 0.02),
    ] {
        let stock = run[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {run}"));
        let emulated = sim[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {sim}"));
        assert!(
            (stock / emulated - 1.0).abs() < tol,
            "{key}: stock {stock}, emulator {emulated}; {run}"
        );
    }
    let pose = get_json(&c, format!("{base}/api/v1/robots/stock")).await;
    let (x, y) = (
        pose["pose"]["x_mm"].as_f64().expect("x"),
        pose["pose"]["y_mm"].as_f64().expect("y"),
    );
    assert!((x - 320.0).hypot(y - 260.0) < 3.0, "ended at ({x}, {y})");
    assert!(stop(daemon, Signal::SIGINT).await.success());
    drop(emu);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stock_robot_runs_a_path_with_a_turn_through_byte_loss_and_stalls() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("stock");
    let (emu, out) = emulate_piped(
        &dev,
        &[
            "--protocol",
            "asercom",
            "--start",
            "200,200,0",
            // Twice the rate the rectangle ran at, so the short path still
            // loses a dozen bytes or so (the rectangle, about 30).
            "--byte-loss",
            "0.004",
            "--stall-every",
            "50",
            "--stall-ms",
            "400",
            "--seed",
            "3",
        ],
    )
    .await;
    let (daemon, base) = serve_stock(dir.path(), &dev).await;
    let c = reqwest::Client::new();
    wait_up(&c, &base).await;
    start_plan(&c, &base, short_path()).await;
    let run = wait_run_end(&c, &base).await;
    assert_eq!(run["reached_final_waypoint"], true, "{run}");
    let xte = run["avg_cross_track_error_mm"].as_f64().expect("xte");
    assert!(xte < 15.0, "{run}");
    let robot = get_json(&c, format!("{base}/api/v1/robots/stock")).await;
    let (x, y) = (
        robot["pose"]["x_mm"].as_f64().expect("x"),
        robot["pose"]["y_mm"].as_f64().expect("y"),
    );
    assert!(stop(daemon, Signal::SIGINT).await.success());
    let last = emulator_final_line(emu, out).await;
    let truth = numbers_after(&last, "true pose ");
    let off = (x - truth[0]).hypot(y - truth[1]);
    // Before the driver framed and checked its answers, this setting put the
    // odometry hundreds of mm off. What a run on a pty may still lose: a
    // lost 0xBC can make the firmware read a packet's bytes as a text line,
    // and a `P` among them resets its counters; if the `p` answering it is
    // lost too, nothing the daemon can see tells it. Which bytes are lost
    // depends on the machine's timing here (a loaded one lost 26 mm once),
    // so the exact count is checked in virtual time, in the driver's tests.
    assert!(
        off < 60.0,
        "odometry ({x}, {y}) is {off:.1} mm from the robot's true pose: {last}"
    );
}

/// The link's clock, as the stock robot's first telemetry after now gives it.
async fn link_ms(c: &reqwest::Client, base: &str) -> u64 {
    let limit = Duration::from_secs(30);
    let v = hilare_tests::robot_until(c, base, "stock", "telemetry", limit, |v| {
        v["telemetry"]["time_ms"].is_u64()
    })
    .await;
    v["telemetry"]["time_ms"].as_u64().unwrap_or_default()
}

/// When, in robot time since the emulator started, a set-speed byte is lost.
const LOST_AT_MS: u64 = 6_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stock_robot_stops_when_the_daemon_exits_after_a_lost_byte() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("stock");
    // On the first straight the speeds are 0x013E steps/s: without its
    // 0xBC, a packet holds no CR or LF and the firmware would stay deaf.
    // The straight takes 10 s: lost 6 s into the emulator's life, the byte
    // is lost on it if the plan started in those 6 s (1.2 s of wall clock at
    // the default scale, for two processes to start and a link to come up;
    // the plan started 130 ms into the link's life, with or without two CPU
    // hogs beside the test). The emulator says when it took the byte and
    // how fast the wheels turned then, so a late start fails, clearly.
    let (emu, out) = emulate_piped(
        &dev,
        &[
            "--protocol",
            "asercom",
            "--start",
            "200,200,0",
            "--drop-set-speed-at-ms",
            &LOST_AT_MS.to_string(),
        ],
    )
    .await;
    let (daemon, base) = serve_stock(dir.path(), &dev).await;
    let c = reqwest::Client::new();
    wait_up(&c, &base).await;
    start_plan(&c, &base, rectangle()).await;
    // Past the lost byte (6 s into the emulator's life, which began before
    // the daemon's link clock) and the resync it costs, the robot driving its
    // plan: 2 s of driving, and at least 7 s on that clock.
    let started_ms = link_ms(&c, &base).await;
    assert!(
        started_ms < LOST_AT_MS,
        "the run started {started_ms} ms into the link, after the byte was lost"
    );
    let limit = Duration::from_secs(60);
    let past = (started_ms + 2_000).max(LOST_AT_MS + 1_000);
    hilare_tests::robot_until(&c, &base, "stock", "past the lost byte", limit, |v| {
        v["telemetry"]["time_ms"].as_u64() > Some(past)
    })
    .await;
    let plan = get_json(&c, format!("{base}/api/v1/robots/stock/plan")).await;
    assert_eq!(plan["state"], "running", "{plan}");
    assert!(stop(daemon, Signal::SIGINT).await.success());
    let last = emulator_final_line(emu, out).await;
    // The byte went from a packet sent while the robot drove, not from one
    // of the zero-speed packets the driver sends before the plan starts.
    let lost_at = numbers_after(&last, "set-speed byte lost at ");
    let wheels = numbers_after(&last, "at wheel speeds ");
    assert!(
        wheels.iter().all(|w| *w > 0.0),
        "the byte was lost at {lost_at:?} ms with the wheels at {wheels:?}: {last}"
    );
    assert_eq!(
        numbers_after(&last, "final wheel speeds "),
        [0.0, 0.0],
        "the robot was left driving: {last}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stock_robot_named_on_the_command_line_says_how_to_reach_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let _emu = emulate(&dev, &["--protocol", "asercom", "--start", "200,200,0"]).await;
    let c = reqwest::Client::new();
    let logs = dir.path().join("logs").display().to_string();
    let robot_until = |base: String, pred: fn(&Value) -> bool| {
        let c = c.clone();
        async move {
            let limit = Duration::from_secs(30);
            hilare_tests::robot_until(&c, &base, "stock", "the link's state", limit, pred).await
        }
    };
    // hilare's protocol to a stock robot: the unanswered hello is explained.
    let flag = format!("stock={}", dev.display());
    let (daemon, base) = serve_at(
        time_scale(),
        &[
            "--robot".into(),
            flag.clone(),
            "--log-dir".into(),
            logs.clone(),
        ],
    )
    .await;
    let v = robot_until(base, |v| {
        v["link_error"]
            .as_str()
            .is_some_and(|e| e.contains("no answer to hello"))
    })
    .await;
    assert_eq!(v["link_state"], "connecting", "{v}");
    let e = v["link_error"].as_str().unwrap_or_default();
    assert!(e.contains(&format!("{flag}:asercom")), "{e}");
    stop(daemon, Signal::SIGINT).await;
    // As told: the stock protocol from the command line.
    let (daemon, base) = serve_at(
        time_scale(),
        &[
            "--robot".into(),
            format!("{flag}:asercom"),
            "--log-dir".into(),
            logs,
        ],
    )
    .await;
    robot_until(base, |v| v["link_state"] == "up").await;
    stop(daemon, Signal::SIGINT).await;
}
