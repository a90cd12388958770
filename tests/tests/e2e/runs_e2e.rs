//! Run records across restarts of `hilare serve`, and `hilare report` over the
//! files of several daemons' runs: the numbers the daemon gave, everywhere.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use hilare_tests::{get_json, hilare_bin, serve, stop};

/// `hilare serve` on `log_dir`, its one emulated robot's link up.
async fn serve_on(log_dir: &Path) -> (tokio::process::Child, String) {
    let (child, base) = serve(&["--log-dir".into(), log_dir.display().to_string()]).await;
    let c = reqwest::Client::new();
    hilare_tests::robot_until(
        &c,
        &base,
        "sim-1",
        "the link up",
        Duration::from_secs(20),
        |v| v["link_state"] == "up",
    )
    .await;
    (child, base)
}

/// A short run of sim-1 (100 mm along x), to its end; returns its record once final.
async fn one_run(c: &reqwest::Client, base: &str) -> Value {
    let robot = format!("{base}/api/v1/robots/sim-1");
    let before = get_json(c, format!("{robot}/runs?limit=1")).await;
    start_run(c, base, 300).await;
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let last = get_json(c, format!("{robot}/runs?limit=1")).await;
        let run = &last[0];
        // Final: ended, and its record stored (a second after, when no late true pose can change it).
        if last != before && run["active"] == false && run["ground_truth_settled"] == true {
            return run.clone();
        }
        assert!(Instant::now() < deadline, "the run did not end: {last}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Starts sim-1 from (200, 200) to (`to_x_mm`, 200).
async fn start_run(c: &reqwest::Client, base: &str, to_x_mm: u32) {
    let robot = format!("{base}/api/v1/robots/sim-1");
    let r = c
        .put(format!("{robot}/pose"))
        .json(&json!({"x_mm": 200, "y_mm": 200, "theta_rad": 0}))
        .send()
        .await
        .expect("pose");
    assert_eq!(r.status(), 200);
    let plan = json!({"waypoints": [{"x_mm": 200, "y_mm": 200}, {"x_mm": to_x_mm, "y_mm": 200}]});
    let r = c
        .put(format!("{robot}/plan"))
        .json(&plan)
        .send()
        .await
        .expect("plan");
    assert_eq!(r.status(), 202);
    let deadline = Instant::now() + Duration::from_secs(20);
    while get_json(c, format!("{robot}/plan")).await["state"] != "ready" {
        assert!(Instant::now() < deadline, "the plan did not become ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let r = c
        .post(format!("{robot}/start"))
        .send()
        .await
        .expect("start");
    assert_eq!(r.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_daemon_shows_the_runs_before_and_numbers_on_and_report_reads_them_all() {
    let dir = tempfile::tempdir().expect("tempdir");
    let log_dir = dir.path().join("logs");
    let c = reqwest::Client::new();

    let (first, base) = serve_on(&log_dir).await;
    let run1 = one_run(&c, &base).await;
    assert_eq!(run1["run_id"], 1);
    assert_eq!(run1["end_state"], "completed");
    // Stopped at once: the stop writes what is still to be written.
    assert!(stop(first, nix::sys::signal::Signal::SIGINT)
        .await
        .success());

    let (second, base) = serve_on(&log_dir).await;
    let runs = get_json(&c, format!("{base}/api/v1/robots/sim-1/runs")).await;
    assert_eq!(
        runs,
        json!([run1.clone()]),
        "the first daemon's run, as it gave it"
    );
    let again = get_json(&c, format!("{base}/api/v1/robots/sim-1/runs/1")).await;
    assert_eq!(again, run1);
    let run2 = one_run(&c, &base).await;
    assert_eq!(
        run2["run_id"], 2,
        "numbered on after the first daemon's: {run2}"
    );
    assert_ne!(
        run1["log_file"], run2["log_file"],
        "each daemon its own file"
    );
    let runs = get_json(&c, format!("{base}/api/v1/robots/sim-1/runs")).await;
    let ids: Vec<&Value> = runs
        .as_array()
        .expect("runs")
        .iter()
        .map(|r| &r["run_id"])
        .collect();
    assert_eq!(ids, [&json!(1), &json!(2)]);
    // Run 3 (40 s long) under way when the daemon is stopped: it stops the robot,
    // and the run is kept, ended `stopped`.
    start_run(&c, &base, 1800).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while get_json(&c, format!("{base}/api/v1/robots/sim-1/runs?limit=1")).await[0]["active"]
        != true
    {
        assert!(Instant::now() < deadline, "run 3 did not start");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(stop(second, nix::sys::signal::Signal::SIGINT)
        .await
        .success());
    let (third, base) = serve_on(&log_dir).await;
    let run3 = get_json(&c, format!("{base}/api/v1/robots/sim-1/runs/3")).await;
    assert_eq!(run3["end_state"], "stopped", "{run3}");
    assert_eq!(run3["active"], false);
    assert!(stop(third, nix::sys::signal::Signal::SIGINT)
        .await
        .success());

    // `hilare report` over the directory, and over the two files given one by one
    // (the later first): runs 1 and 2, as the daemons numbered them.
    let files = [&run1, &run2, &run3].map(|r| {
        log_dir
            .join(r["log_file"].as_str().expect("log_file"))
            .display()
            .to_string()
    });
    let out = dir.path().join("report");
    let report = |args: Vec<String>| {
        let o = std::process::Command::new(hilare_bin())
            .arg("report")
            .args(&args)
            .args(["--json", "--out"])
            .arg(&out)
            .output()
            .expect("hilare report runs");
        assert!(
            o.status.success(),
            "report {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let runs: Value = serde_json::from_slice(&o.stdout).expect("JSON");
        runs.as_array()
            .expect("runs")
            .iter()
            .map(|r| {
                (
                    r["robot"].as_str().unwrap_or_default().to_string(),
                    r["run"].as_u64().unwrap_or_default(),
                    r["start_log_ns"].as_u64().unwrap_or_default(),
                    r["end_state"].as_str().unwrap_or_default().to_string(),
                )
            })
            .collect::<Vec<_>>()
    };
    let expected: Vec<(String, u64, u64, String)> = [&run1, &run2, &run3]
        .iter()
        .map(|r| {
            (
                "sim-1".to_string(),
                r["run_id"].as_u64().expect("id"),
                r["start_log_ns"].as_u64().expect("start"),
                r["end_state"].as_str().expect("ended").to_string(),
            )
        })
        .collect();
    assert_eq!(report(vec![log_dir.display().to_string()]), expected);
    assert_eq!(run2["log_file"], run3["log_file"], "one daemon, one file");
    assert_eq!(
        report(vec![files[1].clone(), files[0].clone()]),
        expected,
        "files read in time order, whatever the order given"
    );
    for n in [1, 2, 3] {
        assert!(out.join(format!("sim-1-run{n}-path.svg")).is_file());
    }
    // The first file alone: its run 1.
    assert_eq!(report(vec![files[0].clone()]), expected[..1]);
}
