//! A robot behind its own serial device, as a paired e-puck is, with the real
//! binaries (`hilare emulate --pty` and `hilare serve`): restarts on either
//! side of the link, and the measured geometry the daemon gives the robot.

use std::path::Path;
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use serde_json::{json, Value};
use tokio::process::Child;

use hilare_tests::{emulate, get_json, serve, stop};

async fn serve_robot(dev: &Path, log_dir: &Path) -> (Child, String) {
    serve_with(&["--robot".into(), format!("r={}", dev.display())], log_dir).await
}

async fn serve_with(args: &[String], log_dir: &Path) -> (Child, String) {
    let mut all = args.to_vec();
    all.extend(["--log-dir".into(), log_dir.display().to_string()]);
    serve(&all).await
}

async fn robot_until(
    c: &reqwest::Client,
    base: &str,
    what: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let (limit, every) = (Duration::from_secs(60), Duration::from_millis(20));
    hilare_tests::robot_until_every(c, base, "r", what, limit, every, pred).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plans_survive_a_daemon_restart_and_not_a_robot_restart() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let logs = dir.path().join("logs");
    let c = reqwest::Client::new();
    let emu = emulate(&dev, &["--start", "200,200,0"]).await;

    let (daemon, base) = serve_robot(&dev, &logs).await;
    robot_until(&c, &base, "the link", |v| v["link_state"] == "up").await;
    let plan = json!({"waypoints": [
        {"x_mm": 250, "y_mm": 200}, {"x_mm": 250, "y_mm": 230}, {"x_mm": 280, "y_mm": 230}
    ]});
    let r = c
        .put(format!("{base}/api/v1/robots/r/plan"))
        .json(&plan)
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let plan_id = r.json::<Value>().await.expect("json")["plan_id"].clone();
    robot_until(&c, &base, "the upload", |v| v["plan"]["state"] == "ready").await;
    stop(daemon, Signal::SIGINT).await;

    // A new daemon over the same log directory: the robot's hello names the
    // plan it holds, and the daemon knows its waypoints again.
    let (daemon, base) = serve_robot(&dev, &logs).await;
    let v = robot_until(&c, &base, "the held plan", |v| {
        v["plan"]["plan_id"] == plan_id
    })
    .await;
    assert_eq!(v["plan"]["state"], "ready", "{v}");
    assert_eq!(v["plan"]["waypoints_total"], 3, "{v}");
    let r = c
        .post(format!("{base}/api/v1/robots/r/start"))
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 200, "{:?}", r.text().await);
    robot_until(&c, &base, "the run's end", |v| {
        v["plan"]["state"] == "completed"
    })
    .await;
    let runs: Value = get_json(&c, format!("{base}/api/v1/robots/r/runs")).await;
    let run = &runs[0];
    assert_eq!(run["plan_id"], plan_id, "{runs}");
    assert_eq!(run["reached_final_waypoint"], true, "{runs}");
    let xte = run["avg_cross_track_error_mm"].as_f64().expect("xte");
    assert!(
        xte > 0.0 && xte < 10.0,
        "measured against the held plan: {run}"
    );

    // The robot restarts: it comes back without a plan, and the daemon stops
    // showing one.
    stop(emu, Signal::SIGTERM).await;
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let v = robot_until(&c, &base, "the plan to go", |v| {
        v["link_state"] == "up" && v["plan"].is_null()
    })
    .await;
    assert!(v["firmware"].is_string(), "{v}");
    stop(daemon, Signal::SIGINT).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_measured_geometry_is_sent_to_the_robot() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    // The emulated wheels are 40 mm; tell the robot they are 44 mm.
    let args = robot_config(dir.path(), &dev, "wheel_diameter_mm = 44\naxle_mm = 54\n");
    let c = reqwest::Client::new();
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_with(&args, &dir.path().join("logs")).await;
    robot_until(&c, &base, "the link", |v| v["link_state"] == "up").await;
    let plan = json!({"start": true, "waypoints": [{"x_mm": 200, "y_mm": 200}, {"x_mm": 400, "y_mm": 200}]});
    let r = c
        .put(format!("{base}/api/v1/robots/r/plan"))
        .json(&plan)
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let v = robot_until(&c, &base, "the run's end", |v| {
        v["plan"]["state"] == "completed"
    })
    .await;
    // 200 mm straight ahead. The robot counts each step as π·44/1000 mm, so it
    // stops after 200 mm / 0.1382 mm = 1447 steps a wheel, not the 1592 that
    // 40 mm wheels need.
    let t = &v["telemetry"];
    let steps = (t["steps_left"].as_f64().expect("steps")
        + t["steps_right"].as_f64().expect("steps"))
        / 2.0;
    let believed_mm = steps * std::f64::consts::PI * 44.0 / 1000.0;
    assert!(
        (believed_mm - 200.0).abs() < 6.0,
        "{steps} steps: {believed_mm} mm at 44 mm wheels; {v}"
    );
    stop(daemon, Signal::SIGINT).await;
}

/// Kills the emulated robot outright and takes its device away, as a robot
/// switched off takes its rfcomm device with it. Left behind, its link would
/// point at whichever pty the system hands out next: another test's robot.
async fn switch_off(emu: Child, dev: &Path) {
    stop(emu, Signal::SIGKILL).await;
    let _ = std::fs::remove_file(dev);
}

/// A robot `r` on `dev` with these extra `[[robots]]` lines; the flags that serve it.
fn robot_config(dir: &Path, dev: &Path, extra: &str) -> [String; 2] {
    let cfg = dir.join("h.toml");
    std::fs::write(
        &cfg,
        format!(
            "[[robots]]\nid = \"r\"\ndevice = {:?}\n{extra}",
            dev.display().to_string()
        ),
    )
    .expect("config");
    ["--config".into(), cfg.display().to_string()]
}

/// Uploads a 700 mm straight with `start` and waits until the robot drives it.
async fn start_driving(c: &reqwest::Client, base: &str) {
    robot_until(c, base, "the link", |v| v["link_state"] == "up").await;
    let plan = json!({"start": true, "waypoints": [{"x_mm": 200, "y_mm": 200}, {"x_mm": 900, "y_mm": 200}]});
    let r = c
        .put(format!("{base}/api/v1/robots/r/plan"))
        .json(&plan)
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    robot_until(c, base, "the run", |v| v["telemetry"]["state"] == "running").await;
}

/// The robot's own clock, as its last telemetry gave it.
async fn robot_ms(c: &reqwest::Client, base: &str) -> u64 {
    let v = get_json(c, format!("{base}/api/v1/robots/r")).await;
    v["telemetry"]["time_ms"]
        .as_u64()
        .unwrap_or_else(|| panic!("robot time in {v}"))
}

/// Serves the robot again and says what state the last daemon left it in.
async fn state_left_behind(c: &reqwest::Client, args: &[String], logs: &Path) -> Value {
    let (daemon, base) = serve_with(args, logs).await;
    let v = robot_until(c, &base, "telemetry", |v| v["telemetry"].is_object()).await;
    stop(daemon, Signal::SIGKILL).await;
    v["telemetry"]["state"].clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_daemon_that_stops_stops_its_robot_unless_told_to_leave_it_running() {
    // The two cases, each its own robot and daemons, side by side.
    tokio::join!(
        left_behind_by_a_shutdown("stop", "stopped"),
        left_behind_by_a_shutdown("continue", "running"),
    );
}

async fn left_behind_by_a_shutdown(on_shutdown: &str, expected: &str) {
    let c = reqwest::Client::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    // Link loss would stop the robot too; here only the shutdown may.
    let extra = format!("on_shutdown = {on_shutdown:?}\non_link_loss = \"continue\"\n");
    let args = robot_config(dir.path(), &dev, &extra);
    let logs = dir.path().join("logs");
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_with(&args, &logs).await;
    start_driving(&c, &base).await;
    assert!(stop(daemon, Signal::SIGINT).await.success());
    let left = state_left_behind(&c, &args, &logs).await;
    assert_eq!(left, expected, "on_shutdown = {on_shutdown}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_whose_daemon_vanishes_stops_by_itself_unless_told_to_continue() {
    // The two cases, each its own robot and daemons, side by side.
    tokio::join!(
        left_behind_by_a_vanished_daemon("stop", "faulted"),
        left_behind_by_a_vanished_daemon("continue", "running"),
    );
}

async fn left_behind_by_a_vanished_daemon(on_link_loss: &str, expected: &str) {
    let c = reqwest::Client::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let args = robot_config(
        dir.path(),
        &dev,
        &format!("on_link_loss = {on_link_loss:?}\n"),
    );
    let logs = dir.path().join("logs");
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_with(&args, &logs).await;
    start_driving(&c, &base).await;
    let killed_at = robot_ms(&c, &base).await;
    // Killed outright: nothing is sent, the robot only notices the silence,
    // after the 1.5 s the hello told it; twice that, and more, on its clock.
    stop(daemon, Signal::SIGKILL).await;
    hilare_tests::robot_time_passes(4_000).await;
    let (daemon, base) = serve_with(&args, &logs).await;
    let v = robot_until(&c, &base, "telemetry", |v| v["telemetry"].is_object()).await;
    stop(daemon, Signal::SIGKILL).await;
    let back_at = v["telemetry"]["time_ms"].as_u64().expect("robot time");
    assert!(
        back_at > killed_at + 3_000,
        "the robot heard a daemon again {} ms after the kill, before its link-loss timeout had surely passed: {v}",
        back_at.saturating_sub(killed_at)
    );
    assert_eq!(
        v["telemetry"]["state"], expected,
        "on_link_loss = {on_link_loss}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_cut_off_by_a_lost_device_is_recorded_as_ended_by_link_loss() {
    let c = reqwest::Client::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_robot(&dev, &dir.path().join("logs")).await;
    start_driving(&c, &base).await;
    switch_off(emu, &dev).await;
    let t0 = Instant::now();
    let runs = loop {
        let runs: Value = get_json(&c, format!("{base}/api/v1/robots/r/runs")).await;
        if runs[0]["active"] == false {
            break runs;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the run never ended: {runs}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(runs[0]["end_state"], "link_lost", "{runs}");
    assert_eq!(runs[0]["reached_final_waypoint"], false, "{runs}");
    stop(daemon, Signal::SIGINT).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plans_params_override_the_robots_configured_ones() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let args = robot_config(
        dir.path(),
        &dev,
        "params = { v_r_mm_s = 30, v_max_mm_s = 31 }\n",
    );
    let c = reqwest::Client::new();
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_with(&args, &dir.path().join("logs")).await;
    let v = robot_until(&c, &base, "the link", |v| v["link_state"] == "up").await;
    assert_eq!(v["v_r_mm_s"], 30.0, "{v}");
    let url = format!("{base}/api/v1/robots/r/plan");
    let wps = json!([{"x_mm": 200, "y_mm": 200}, {"x_mm": 260, "y_mm": 200}]);
    // Harmful ones are refused, saying what is allowed: tested in process
    // (daemon/src/serve/api/tests.rs), on an emulated robot with these params.

    // Only k1 is given: v_r stays the configured 30 mm/s, not the paper's 40.
    let r = c
        .put(&url)
        .json(&json!({"waypoints": wps, "params": {"k1": 0.03}}))
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let v = robot_until(&c, &base, "the upload", |v| v["plan"]["state"] == "ready").await;
    assert_eq!(v["v_r_mm_s"], 30.0, "{v}");
    stop(daemon, Signal::SIGINT).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_cut_off_by_a_robot_restart_ends_once_as_robot_restarted() {
    let c = reqwest::Client::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let cfg = dir.path().join("h.toml");
    // With `continue`, a lost link leaves the run going: only the new boot ends it.
    std::fs::write(
        &cfg,
        format!(
            "[[robots]]\nid = \"r\"\ndevice = {:?}\non_link_loss = \"continue\"\n",
            dev.display().to_string()
        ),
    )
    .expect("config");
    let emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_with(
        &["--config".into(), cfg.display().to_string()],
        &dir.path().join("logs"),
    )
    .await;
    robot_until(&c, &base, "the link", |v| v["link_state"] == "up").await;
    let plan = json!({"start": true, "waypoints": [{"x_mm": 200, "y_mm": 200}, {"x_mm": 900, "y_mm": 200}]});
    let r = c
        .put(format!("{base}/api/v1/robots/r/plan"))
        .json(&plan)
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    robot_until(&c, &base, "a second of the run", |v| {
        v["telemetry"]["state"] == "running"
            && v["telemetry"]["pose"]["x_mm"].as_f64() > Some(240.0)
    })
    .await;
    switch_off(emu, &dev).await;
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let t0 = Instant::now();
    let runs = loop {
        let runs: Value = get_json(&c, format!("{base}/api/v1/robots/r/runs")).await;
        if runs[0]["active"] == false {
            break runs;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the run never ended: {runs}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(runs.as_array().map(Vec::len), Some(1), "ended once: {runs}");
    assert_eq!(runs[0]["end_state"], "robot_restarted", "{runs}");
    let d = runs[0]["duration_s"].as_f64().expect("duration");
    // About a second and a half was driven, on the old boot's clock.
    assert!((0.5..30.0).contains(&d), "{runs}");
    stop(daemon, Signal::SIGINT).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_upload_says_so_beside_the_plan_the_robot_kept() {
    let c = reqwest::Client::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_robot(&dev, &dir.path().join("logs")).await;
    robot_until(&c, &base, "the link", |v| v["link_state"] == "up").await;
    let url = format!("{base}/api/v1/robots/r/plan");
    let r = c
        .put(&url)
        .json(&json!({"waypoints": [{"x_mm": 300, "y_mm": 200}, {"x_mm": 300, "y_mm": 260}]}))
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let kept: Value = r.json().await.expect("json");
    robot_until(&c, &base, "the first plan", |v| {
        v["plan"]["state"] == "ready"
    })
    .await;
    // A long plan, cut off mid-upload by the device going away.
    let long: Vec<Value> = (0..4000)
        .map(|i| json!({"x_mm": 200 + (i % 100) * 5, "y_mm": 200 + (i / 100) * 5}))
        .collect();
    let r = c
        .put(&url)
        .json(&json!({ "waypoints": long }))
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let failed: Value = r.json().await.expect("json");
    robot_until(&c, &base, "the upload under way", |v| {
        v["plan"]["state"] == "uploading"
    })
    .await;
    switch_off(emu, &dev).await;
    let v = robot_until(&c, &base, "the upload's failure", |v| {
        v["plan"]["last_upload"]["state"] == "failed"
    })
    .await;
    let plan = &v["plan"];
    assert_eq!(plan["plan_id"], kept["plan_id"], "the robot's plan: {v}");
    assert_eq!(plan["state"], "ready", "{v}");
    assert_eq!(plan["last_upload"]["plan_id"], failed["plan_id"], "{v}");
    assert!(
        plan["last_upload"]["error"]
            .as_str()
            .is_some_and(|e| !e.is_empty()),
        "and why: {v}"
    );
    stop(daemon, Signal::SIGINT).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frozen_daemon_loses_nothing_the_robot_sent_and_says_it_did_not_run() {
    use futures_util::StreamExt;
    use nix::sys::signal::kill;
    use nix::unistd::Pid;
    let c = reqwest::Client::new();
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let args = robot_config(dir.path(), &dev, "");
    let logs = dir.path().join("logs");
    // The robot is its own process: it keeps its clock, and its samples, while the daemon is stopped.
    let _emu = emulate(&dev, &["--start", "200,200,0"]).await;
    let (daemon, base) = serve_with(&args, &logs).await;
    start_driving(&c, &base).await;
    let events = c
        .get(format!("{base}/api/v1/robots/r/telemetry"))
        .send()
        .await
        .expect("event stream");
    let pid = Pid::from_raw(daemon.id().expect("running") as i32);
    // 1.5 s of wall clock, 7.5 of the robot's at the tests' scale: more than its 1.5 s
    // link-loss timeout, so it stops itself; its samples wait in the pty meanwhile.
    kill(pid, Signal::SIGSTOP).expect("SIGSTOP");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    kill(pid, Signal::SIGCONT).expect("SIGCONT");
    let mut stream = events.bytes_stream();
    let mut seen = String::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while !seen.contains("did not run for") {
        assert!(
            Instant::now() < deadline,
            "no event said the daemon did not run: {}",
            &seen[seen.len().saturating_sub(2000)..]
        );
        if let Ok(Some(Ok(chunk))) =
            tokio::time::timeout(Duration::from_millis(200), stream.next()).await
        {
            seen.push_str(&String::from_utf8_lossy(&chunk));
        }
    }
    drop(stream);
    // What the robot sent meanwhile was read before the link's timers ran: the daemon did not
    // call the link lost for its own silence on waking (it did, and reset the link, dropping
    // what the device held). If the robot gave its host up during the freeze, the link may
    // still go down later, on its next exchange: that is the robot's doing, after the notice.
    let notice = seen.find("did not run for").expect("seen");
    let down = seen.find(r#""state":"down""#);
    assert!(
        down.is_none_or(|d| d > notice),
        "the link was called down before the daemon said it had not run: {}",
        &seen[down.unwrap_or(0).saturating_sub(300)..(notice + 200).min(seen.len())]
    );
    stop(daemon, Signal::SIGKILL).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_daemon_leaves_the_robot_its_pose_and_a_restarted_robot_gets_the_start() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let logs = dir.path().join("logs");
    let c = reqwest::Client::new();
    // Placed at (100, 100) but configured to start at (200, 200): the daemon sets it.
    let emu = emulate(&dev, &["--start", "100,100,0"]).await;
    let args = robot_config(
        dir.path(),
        &dev,
        "start = { x_mm = 200, y_mm = 200, theta_rad = 0 }",
    );
    let x_mm = |v: &Value| v["telemetry"]["pose"]["x_mm"].as_f64().unwrap_or(f64::NAN);
    let (daemon, base) = serve_with(&args, &logs).await;
    robot_until(&c, &base, "the start pose", |v| {
        (x_mm(v) - 200.0).abs() < 1.0
    })
    .await;
    let plan = json!({"start": true, "waypoints": [{"x_mm": 200, "y_mm": 200}, {"x_mm": 300, "y_mm": 200}]});
    let r = c
        .put(format!("{base}/api/v1/robots/r/plan"))
        .json(&plan)
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let v = robot_until(&c, &base, "the run's end", |v| {
        v["plan"]["state"] == "completed"
    })
    .await;
    let driven = x_mm(&v);
    assert!(driven > 280.0, "{v}");
    stop(daemon, Signal::SIGINT).await;

    // The robot kept running (the same boot): a new daemon leaves its odometry as it is.
    let (daemon, base) = serve_with(&args, &logs).await;
    robot_until(&c, &base, "the link", |v| v["link_state"] == "up").await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let v = robot_until(&c, &base, "telemetry", |v| v["telemetry"].is_object()).await;
    assert!(
        (x_mm(&v) - driven).abs() < 2.0,
        "the robot's own pose, not the configured start: {v}"
    );

    // A robot restarted has lost its pose: the start pose goes to its new boot.
    stop(emu, Signal::SIGTERM).await;
    let _emu = emulate(&dev, &["--start", "100,100,0"]).await;
    robot_until(&c, &base, "the start pose on the new boot", |v| {
        (x_mm(v) - 200.0).abs() < 1.0
    })
    .await;
    stop(daemon, Signal::SIGINT).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn samples_lost_on_the_radio_are_counted_in_the_robots_view() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("epuck");
    let c = reqwest::Client::new();
    // One frame in ten lost each way: about a tenth of the 50 Hz samples never arrive.
    let _emu = emulate(&dev, &["--start", "200,200,0", "--loss", "0.1"]).await;
    let (daemon, base) = serve_robot(&dev, &dir.path().join("logs")).await;
    let first = robot_until(&c, &base, "telemetry", |v| v["telemetry"].is_object()).await;
    let t0 = first["telemetry"]["time_ms"].as_u64().expect("time");
    // Ten seconds of the robot's time: 500 samples sent.
    let v = robot_until(&c, &base, "10 s of samples", |v| {
        v["telemetry"]["time_ms"]
            .as_u64()
            .is_some_and(|t| t >= t0 + 10_000)
    })
    .await;
    let missed = v["samples_missed"].as_u64().expect("samples_missed");
    assert!(
        (15..=150).contains(&missed),
        "about 50 of 500 samples missed, counted {missed}: {v}"
    );
    stop(daemon, Signal::SIGINT).await;
}
