//! A robot on its stock firmware (Advanced Sercom), driven from `hilare serve`:
//! `hilare emulate --protocol asercom` on a pty, the daemon running the controller.

use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use serde_json::{json, Value};

use hilare_tests::{emulate, serve, stop};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stock_robot_runs_the_rectangle_end_to_end() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dev = dir.path().join("stock");
    let emu = emulate(&dev, &["--protocol", "asercom", "--start", "200,200,0"]).await;
    let cfg = dir.path().join("h.toml");
    std::fs::write(
        &cfg,
        format!(
            "[[robots]]\nid = \"stock\"\ndevice = {:?}\nprotocol = \"asercom\"\n# The emulator builds its robot to the paper's Table 1.\nwheel_diameter_mm = 40\naxle_mm = 54\nstart = {{ x_mm = 200, y_mm = 200, theta_rad = 0 }}\n",
            dev.display().to_string()
        ),
    )
    .expect("config");
    let (daemon, base) = serve(&[
        "--config".into(),
        cfg.display().to_string(),
        "--log-dir".into(),
        dir.path().join("logs").display().to_string(),
    ])
    .await;
    let c = reqwest::Client::new();
    let url = |p: &str| format!("{base}{p}");
    let t0 = Instant::now();
    let robot = loop {
        let v: Value = c
            .get(url("/api/v1/robots/stock"))
            .send()
            .await
            .expect("get")
            .json()
            .await
            .expect("json");
        if v["link_state"] == "up" {
            break v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "stock robot never came up: {v}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(
        robot["firmware"], "stock Advanced Sercom",
        "the probe says which firmware answered"
    );
    let plan = json!({"waypoints": [
        {"x_mm": 200, "y_mm": 200}, {"x_mm": 600, "y_mm": 200},
        {"x_mm": 600, "y_mm": 500}, {"x_mm": 200, "y_mm": 500}
    ], "start": true});
    let r = c
        .put(url("/api/v1/robots/stock/plan"))
        .json(&plan)
        .send()
        .await
        .expect("put");
    assert_eq!(r.status(), 202);
    let t0 = Instant::now();
    let run = loop {
        let runs: Value = c
            .get(url("/api/v1/robots/stock/runs"))
            .send()
            .await
            .expect("runs")
            .json()
            .await
            .expect("json");
        if let Some(r) = runs
            .as_array()
            .and_then(|a| a.first())
            .filter(|r| r["active"] == false)
        {
            break r.clone();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "the run did not end: {runs}"
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    assert_eq!(run["reached_final_waypoint"], true, "{run}");
    let xte = run["avg_cross_track_error_mm"].as_f64().expect("xte");
    assert!(xte > 0.5 && xte < 10.0, "{run}");
    let pose: Value = c
        .get(url("/api/v1/robots/stock"))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    let (x, y) = (
        pose["pose"]["x_mm"].as_f64().expect("x"),
        pose["pose"]["y_mm"].as_f64().expect("y"),
    );
    assert!((x - 200.0).hypot(y - 500.0) < 3.0, "ended at ({x}, {y})");
    assert!(stop(daemon, Signal::SIGINT).await.success());
    drop(emu);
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
            let t0 = Instant::now();
            loop {
                let v: Value = c
                    .get(format!("{base}/api/v1/robots/stock"))
                    .send()
                    .await
                    .expect("get")
                    .json()
                    .await
                    .expect("json");
                if pred(&v) {
                    return v;
                }
                assert!(t0.elapsed() < Duration::from_secs(30), "timed out: {v}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    // hilare's protocol to a stock robot: the unanswered hello is explained.
    let flag = format!("stock={}", dev.display());
    let (daemon, base) = serve(&[
        "--robot".into(),
        flag.clone(),
        "--log-dir".into(),
        logs.clone(),
    ])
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
    let (daemon, base) = serve(&[
        "--robot".into(),
        format!("{flag}:asercom"),
        "--log-dir".into(),
        logs,
    ])
    .await;
    robot_until(base, |v| v["link_state"] == "up").await;
    stop(daemon, Signal::SIGINT).await;
}
