//! The real `hilare serve` binary, end to end: HTTP, link over a pty, firmware core, MCAP.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

use hilare_daemon::serve::log::records;
use hilare_tests::hilare_bin;

struct Server {
    child: Child,
    base: String,
    live: Option<String>,
    _dir: tempfile::TempDir,
    log_dir: PathBuf,
}

async fn serve(extra: &[&str], env: &[(&str, &str)]) -> Server {
    let dir = tempfile::tempdir().expect("tempdir");
    let log_dir = dir.path().join("logs");
    let mut cmd = Command::new(hilare_bin());
    cmd.args([
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--foxglove",
        "127.0.0.1:0",
        "--log-dir",
    ])
    .arg(&log_dir)
    // Twice the suite's scale: the run's figures are in robot time, and at 10x
    // they still match docs/http-api.md's to 10 % (its clock, the time scale, is
    // also what paces the 50 Hz telemetry the MCAP check counts).
    .args([
        "--time-scale".to_string(),
        (2.0 * hilare_tests::time_scale()).to_string(),
    ])
    .args(extra)
    .stdout(Stdio::piped())
    .stderr(Stdio::null())
    .kill_on_drop(true);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("hilare serve starts");
    let stdout = child.stdout.take().expect("piped");
    let mut lines = BufReader::new(stdout).lines();
    let mut live = None;
    let base = loop {
        let line = tokio::time::timeout(Duration::from_secs(30), lines.next_line())
            .await
            .expect("prints its address in time")
            .expect("stdout readable")
            .expect("a line");
        if let Some(ws) = line.strip_prefix("live view on ") {
            live = Some(ws.trim().to_string());
        }
        if let Some(http) = line.strip_prefix("listening on ") {
            break http.trim().to_string();
        }
    };
    Server {
        child,
        base,
        live,
        _dir: dir,
        log_dir,
    }
}

impl Server {
    fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    async fn stop(mut self) -> (std::process::ExitStatus, PathBuf, tempfile::TempDir) {
        let pid = self.child.id().expect("running") as i32;
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGINT,
        )
        .expect("signal");
        let status = tokio::time::timeout(Duration::from_secs(20), self.child.wait())
            .await
            .expect("stops in time")
            .expect("exit status");
        (status, self.log_dir, self._dir)
    }
}

async fn wait_for(
    client: &reqwest::Client,
    url: &str,
    timeout: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        if let Ok(r) = client.get(url).send().await {
            if let Ok(v) = r.json::<Value>().await {
                if pred(&v) {
                    return v;
                }
            }
        }
        assert!(start.elapsed() < timeout, "timed out waiting on {url}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn rectangle() -> Value {
    json!({"waypoints": [
        {"x_mm": 200, "y_mm": 200}, {"x_mm": 600, "y_mm": 200},
        {"x_mm": 600, "y_mm": 500}, {"x_mm": 200, "y_mm": 500}
    ]})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rectangle_through_the_api_is_run_measured_and_logged() {
    let server = serve(&[], &[]).await;
    let c = reqwest::Client::new();
    let robot = wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1"),
        Duration::from_secs(15),
        |v| v["link_state"] == "up",
    )
    .await;
    assert_eq!(robot["plan_capacity"], 4096);
    assert_eq!(
        robot["v_r_mm_s"], 40.0,
        "the paper's reference velocity is in force"
    );
    assert_eq!(robot["protocol_version"], hilare_protocol::PROTOCOL_VERSION);

    let r = c
        .put(server.url("/api/v1/robots/sim-1/pose"))
        .json(&json!({"x_mm": 200, "y_mm": 200, "theta_rad": 0}))
        .send()
        .await
        .expect("pose");
    assert_eq!(r.status(), 200);
    let r = c
        .put(server.url("/api/v1/robots/sim-1/plan"))
        .json(&rectangle())
        .send()
        .await
        .expect("plan");
    assert_eq!(r.status(), 202);
    let plan_id = r.json::<Value>().await.expect("json")["plan_id"]
        .as_u64()
        .expect("plan_id");
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1/plan"),
        Duration::from_secs(10),
        |v| v["state"] == "ready",
    )
    .await;

    // Follow the SSE stream from before the start until the run ends.
    let resp = c
        .get(server.url("/api/v1/robots/sim-1/telemetry"))
        .send()
        .await
        .expect("sse");
    assert_eq!(resp.headers()["content-type"], "text/event-stream");
    let stream = resp.bytes_stream();
    let r = c
        .post(server.url("/api/v1/robots/sim-1/start"))
        .send()
        .await
        .expect("start");
    assert_eq!(r.status(), 200);
    let mut sse = SseReader::new(stream);
    let mut counts: HashMap<String, usize> = HashMap::new();
    let mut run: Option<Value> = None;
    let deadline = Instant::now() + Duration::from_secs(90);
    while run.is_none() {
        assert!(Instant::now() < deadline, "the run did not end: {counts:?}");
        let (_, event, data) = sse.next().await;
        *counts.entry(event.clone()).or_default() += 1;
        if event == "run" {
            run = Some(data);
        }
    }
    let mut run = run.expect("run");
    // The stream tags each event with its type; the API's run object is the rest.
    assert_eq!(
        run.as_object_mut().and_then(|o| o.remove("type")),
        Some(json!("run"))
    );
    assert!(counts["telemetry"] > 25 * 50, "{counts:?}");
    assert!(
        counts.get("event").copied().unwrap_or(0) >= 5,
        "waypoints and completion: {counts:?}"
    );
    assert_eq!(run["plan_id"].as_u64(), Some(plan_id));
    assert_eq!(run["reached_final_waypoint"], true);
    assert_eq!(run["end_state"], "completed");
    let xte = run["avg_cross_track_error_mm"].as_f64().expect("xte");
    let verr = run["avg_linear_velocity_error_mm_s"]
        .as_f64()
        .expect("verr");
    let duration = run["duration_s"].as_f64().expect("duration");
    // The figures docs/http-api.md and docs/benchmarks.md give for sim-1, to 10 %
    // (the duration, in robot seconds whatever the time scale, to 2 %).
    assert!((xte / 3.57 - 1.0).abs() < 0.10, "cross-track error: {run}");
    assert!((verr / 4.34 - 1.0).abs() < 0.10, "velocity error: {run}");
    assert!((duration / 28.86 - 1.0).abs() < 0.02, "duration: {run}");
    let runs: Value = c
        .get(server.url("/api/v1/robots/sim-1/runs"))
        .send()
        .await
        .expect("runs")
        .json()
        .await
        .expect("json");
    assert_eq!(runs.as_array().map(Vec::len), Some(1));
    let one: Value = c
        .get(server.url("/api/v1/robots/sim-1/runs/1"))
        .send()
        .await
        .expect("run")
        .json()
        .await
        .expect("json");
    assert_eq!(one, run);
    let plan: Value = c
        .get(server.url("/api/v1/robots/sim-1/plan"))
        .send()
        .await
        .expect("plan")
        .json()
        .await
        .expect("json");
    assert_eq!(plan["state"], "completed");
    let log_file = run["log_file"].as_str().expect("log file").to_string();
    for fig in ["path.svg", "velocity.svg"] {
        let r = c
            .get(server.url(&format!("/api/v1/robots/sim-1/runs/1/{fig}")))
            .send()
            .await
            .expect("figure");
        assert_eq!(r.status(), 200, "{fig}");
        assert_eq!(r.headers()["content-type"], "image/svg+xml");
        assert!(r.text().await.expect("svg").contains("<polyline"));
    }
    let logs: Value = c
        .get(server.url("/api/v1/logs"))
        .send()
        .await
        .expect("logs")
        .json()
        .await
        .expect("json");
    assert!(
        logs.as_array()
            .expect("array")
            .iter()
            .any(|l| l["name"] == log_file.as_str()),
        "{logs}"
    );
    drop(sse);

    let (status, log_dir, _keep) = server.stop().await;
    assert!(status.success(), "{status:?}");
    check_mcap(&log_dir.join(&log_file), duration);

    // `hilare report` finds the same run in the log and computes the same metrics.
    let bytes = std::fs::read(log_dir.join(&log_file)).expect("log");
    let runs = hilare_daemon::tools::report::runs(&bytes, "sim-1", None).expect("report");
    assert_eq!(runs.len(), 1);
    let r = &runs[0];
    assert_eq!(r.end_state, "completed");
    assert_eq!(r.waypoints, 4);
    assert!(
        (r.avg_cross_track_error_mm - xte).abs() < 0.01,
        "{} vs {xte}",
        r.avg_cross_track_error_mm
    );
    assert!((r.avg_linear_velocity_error_mm_s - verr).abs() < 0.01);
    assert!((r.duration_s - duration).abs() < 0.05);
    let svg = hilare_daemon::tools::report::path_svg(r);
    assert!(svg.contains("<polyline") && svg.contains("driven path"));
    assert!(hilare_daemon::tools::report::velocity_svg(r).contains("linear velocity error"));
}

fn check_mcap(path: &Path, run_s: f64) {
    let bytes = std::fs::read(path).expect("log file");
    let summary = mcap::Summary::read(&bytes)
        .expect("readable")
        .expect("a clean stop writes the summary");
    let topics: HashMap<String, String> = summary
        .channels
        .values()
        .map(|c| {
            (
                c.topic.clone(),
                c.schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
            )
        })
        .collect();
    assert_eq!(topics["/sim-1/odom"], "foxglove.PoseInFrame");
    assert_eq!(topics["/sim-1/plan"], "foxglove.PosesInFrame");
    assert_eq!(topics["/sim-1/events"], "foxglove.Log");
    assert_eq!(topics["/sim-1/telemetry"], "hilare.Telemetry");
    assert_eq!(topics["/sim-1/plan_mm"], "hilare.Plan");
    assert_eq!(topics["/tf"], "foxglove.FrameTransform");
    let mut odom = 0usize;
    let mut robot_times_ms = Vec::new();
    let mut plans = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("messages") {
        let m = m.expect("message");
        let schema = m.channel.schema.as_ref().expect("schema");
        match m.channel.topic.as_str() {
            "/sim-1/odom" => {
                assert_eq!(m.channel.message_encoding, "protobuf");
                odom += 1;
            }
            "/sim-1/telemetry" => {
                match records::decode(&schema.name, &m.channel.message_encoding, &m.data) {
                    Some(records::Record::Telemetry(t)) => {
                        robot_times_ms.push(u64::from(t.robot_time_ms))
                    }
                    other => panic!("a telemetry sample: {other:?}"),
                }
            }
            "/sim-1/plan_mm" => {
                match records::decode(&schema.name, &m.channel.message_encoding, &m.data) {
                    Some(records::Record::Plan { waypoints, .. }) => plans.push(waypoints),
                    other => panic!("a plan: {other:?}"),
                }
            }
            _ => {}
        }
    }
    assert_eq!(plans.len(), 1);
    let poses: Vec<(f64, f64)> = plans[0]
        .iter()
        .map(|w| (w.x_mm as f64, w.y_mm as f64))
        .collect();
    let expected = [
        (200.0, 200.0),
        (600.0, 200.0),
        (600.0, 500.0),
        (200.0, 500.0),
    ];
    assert_eq!(poses.len(), 4);
    for (p, e) in poses.iter().zip(expected) {
        assert!(
            (p.0 - e.0).abs() < 1e-6 && (p.1 - e.1).abs() < 1e-6,
            "{poses:?}"
        );
    }
    // Odometry with every telemetry sample, one every 20 ms of robot time (50 Hz)
    // for at least the run's duration: counted on the robot's clock, not the
    // wall clock, which a loaded machine (or the time scale) stretches.
    assert_eq!(odom, robot_times_ms.len(), "an odometry pose per sample");
    let span_s = (robot_times_ms.last().expect("telemetry") - robot_times_ms[0]) as f64 / 1e3;
    assert!(span_s > run_s, "{span_s} s of odometry for a {run_s} s run");
    let gaps: Vec<u64> = robot_times_ms.windows(2).map(|w| w[1] - w[0]).collect();
    let off = gaps.iter().filter(|&&g| g != 20).count();
    // A sample may be lost on the way (telemetry is newest-wins), not 1 in 100.
    assert!(
        off * 100 <= gaps.len(),
        "{off} of {} samples not 20 ms after the one before: {:?}",
        gaps.len(),
        gaps.iter()
            .filter(|&&g| g != 20)
            .take(10)
            .collect::<Vec<_>>()
    );
}

async fn problem(r: reqwest::Response, status: u16) -> String {
    assert_eq!(r.status().as_u16(), status, "{:?}", r.url().to_string());
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let v: Value = r.json().await.expect("problem JSON");
    assert_eq!(v["status"], status);
    let detail = v["detail"].as_str().expect("detail").to_string();
    assert!(detail.len() > 10, "{detail}");
    detail
}

/// PUTs JSON `body` to `path` on `addr` as a client that waits for an early
/// answer would: the headers first, the body only if no answer came within
/// 200 ms. Returns the answer.
async fn early_answer(addr: &str, path: &str, body: &str) -> hilare_tests::Answer {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let head = format!(
        "PUT {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).await.expect("headers");
    let mut answer = Vec::new();
    let mut buf = [0u8; 4096];
    let first = tokio::time::timeout(Duration::from_millis(200), s.read(&mut buf)).await;
    match first {
        Ok(n) => answer.extend_from_slice(&buf[..n.expect("read")]),
        // No early answer: send the body (its error, if the server closes, is its answer).
        Err(_) => {
            let _ = s.write_all(body.as_bytes()).await;
        }
    }
    let _ = tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut answer)).await;
    hilare_tests::parse_http_answer(&answer)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversize_bodies_and_conflicts_get_clear_problems() {
    let server = serve(&[], &[]).await;
    // No connection reuse: the server answers an oversized body (413) without
    // reading it and closes that connection, which a pooled client could pick
    // up again for the next request.
    let c = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .build()
        .expect("client");
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1"),
        Duration::from_secs(15),
        |v| v["link_state"] == "up",
    )
    .await;
    let doc: Value = c
        .get(server.url("/api/v1/openapi.json"))
        .send()
        .await
        .expect("doc")
        .json()
        .await
        .expect("json");
    assert!(doc["openapi"].as_str().expect("version").starts_with("3.1"));
    for p in [
        "/api/v1/robots/{id}/plan",
        "/api/v1/robots/{id}/telemetry",
        "/api/v1/robots/{id}/runs/{run_id}",
        "/api/v1/logs/{name}",
    ] {
        assert!(doc["paths"][p].is_object(), "{p} documented");
    }
    assert_eq!(
        c.get(server.url("/healthz"))
            .send()
            .await
            .expect("health")
            .status(),
        200
    );

    // Request validation (unknown robots, bad plans, poses and planning
    // requests, unknown runs and logs) is tested in process, in
    // daemon/src/serve/api/tests.rs; here, what needs the socket or the robot.
    let plan = server.url("/api/v1/robots/sim-1/plan");
    let huge = format!(
        r#"{{"waypoints":[{}]}}"#,
        vec![r#"{"x_mm":1.000000000,"y_mm":2.000000000}"#; 40_000].join(",")
    );
    // Sent the way curl sends it: the headers, then the body only if the
    // server has not answered yet. The server answers from Content-Length
    // without reading the body and closes; a client still writing the body
    // then meets a broken pipe before it reads the answer, as reqwest did.
    let addr = plan
        .trim_start_matches("http://")
        .split('/')
        .next()
        .expect("host:port")
        .to_string();
    let detail = early_answer(&addr, "/api/v1/robots/sim-1/plan", &huge)
        .await
        .problem(413);
    assert!(detail.contains("larger than"), "{detail}");

    // A plan while another is uploading.
    let big: Vec<Value> = (0..4000)
        .map(|i| json!({"x_mm": i % 100, "y_mm": i / 100}))
        .collect();
    let r = c
        .put(&plan)
        .json(&json!({"waypoints": big}))
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    let r = c.put(&plan).json(&rectangle()).send().await.expect("sent");
    assert!(problem(r, 409).await.contains("already being uploaded"));
    wait_for(&c, &plan, Duration::from_secs(30), |v| {
        v["state"] == "ready"
    })
    .await;

    // Path planning: a path for the paper's case.
    let arena: Value =
        serde_json::from_str(include_str!("../../../docs/arenas/paper.json")).expect("arena");
    let r = c
        .post(server.url("/api/v1/plan"))
        .json(&json!({"arena": arena, "from": {"x_mm": 200, "y_mm": 200}, "to": {"x_mm": 700, "y_mm": 1400}}))
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 200);
    let planned: Value = r.json().await.expect("json");
    let n = planned["waypoints"].as_array().map(Vec::len).unwrap_or(0);
    assert!((20..=40).contains(&n), "{n} waypoints");
    let r = c
        .post(server.url("/api/v1/robots/sim-1/resume"))
        .send()
        .await
        .expect("sent");
    assert!(problem(r, 409).await.contains("resume a paused one"));
    let (status, _, _) = server.stop().await;
    assert!(status.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_address_requires_a_token() {
    // What the token guards is tested in process (daemon/src/serve/api/tests.rs).
    let out = std::process::Command::new(hilare_bin())
        .args(["serve", "--listen", "0.0.0.0:0"])
        .env_remove("HILARE_TOKEN")
        .output()
        .expect("runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("without a token"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_robot_never_stalls_the_others_nor_the_server() {
    let server = serve(
        &[
            "--emulated",
            "2",
            "--robot",
            "ghost=/dev/hilare-no-such-device",
        ],
        &[],
    )
    .await;
    let c = reqwest::Client::new();
    for id in ["sim-1", "sim-2"] {
        wait_for(
            &c,
            &server.url(&format!("/api/v1/robots/{id}")),
            Duration::from_secs(15),
            |v| v["link_state"] == "up",
        )
        .await;
    }
    let ghost = wait_for(
        &c,
        &server.url("/api/v1/robots/ghost"),
        Duration::from_secs(10),
        |v| v["link_state"] == "down",
    )
    .await;
    assert!(
        ghost["link_error"]
            .as_str()
            .expect("error")
            .contains("cannot open"),
        "{ghost}"
    );
    let r = c
        .put(server.url("/api/v1/robots/ghost/plan"))
        .json(&rectangle())
        .send()
        .await
        .expect("sent");
    assert!(problem(r, 503).await.contains("not connected"));
    // Both emulated robots upload and run at the same time.
    for id in ["sim-1", "sim-2"] {
        let mut plan = rectangle();
        plan["start"] = json!(true);
        let r = c
            .put(server.url(&format!("/api/v1/robots/{id}/plan")))
            .json(&plan)
            .send()
            .await
            .expect("sent");
        assert_eq!(r.status(), 202);
    }
    for id in ["sim-1", "sim-2"] {
        wait_for(
            &c,
            &server.url(&format!("/api/v1/robots/{id}/plan")),
            Duration::from_secs(10),
            |v| v["state"] == "running",
        )
        .await;
    }
    // The dead robot's retries hold up neither the list nor the live robots:
    // between two answers both have driven on (how fast the server answers is
    // `hilare bench serve`'s to measure, not a test's).
    let before = driven_ms(&c, &server.url("/api/v1/robots")).await;
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-2"),
        Duration::from_secs(10),
        |v| v["telemetry"]["time_ms"].as_u64() > Some(before[1] + 500),
    )
    .await;
    let after = driven_ms(&c, &server.url("/api/v1/robots")).await;
    assert!(
        after[0] > before[0] && after[1] > before[1],
        "{before:?} then {after:?}"
    );
    let (status, _, _) = server.stop().await;
    assert!(status.success());
}

/// The robot list, which must answer while a robot is dead; sim-1's and sim-2's robot clocks.
async fn driven_ms(c: &reqwest::Client, url: &str) -> [u64; 2] {
    let list: Value = c
        .get(url)
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .expect("the list, while a robot is dead")
        .json()
        .await
        .expect("json");
    assert_eq!(list.as_array().map(Vec::len), Some(3), "{list}");
    ["sim-1", "sim-2"].map(|id| {
        list.as_array()
            .and_then(|l| l.iter().find(|r| r["id"] == id))
            .and_then(|r| r["telemetry"]["time_ms"].as_u64())
            .unwrap_or_else(|| panic!("{id}'s telemetry in {list}"))
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_loses_about_a_second_of_log() {
    // The daemon flushes every `log_flush_s` (1 s unless told otherwise);
    // here every 0.2 s, so ten flushes pass in 2 s where four took 4 s.
    let flush_s = 0.2;
    let conf = tempfile::tempdir().expect("tempdir");
    let cfg = conf.path().join("hilare.toml");
    std::fs::write(&cfg, format!("[server]\nlog_flush_s = {flush_s}\n")).expect("config");
    let cfg = cfg.display().to_string();
    let server = serve(&["--config", &cfg], &[]).await;
    let c = reqwest::Client::new();
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1"),
        Duration::from_secs(15),
        |v| v["link_state"] == "up",
    )
    .await;
    let connected = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(10.0 * flush_s)).await;
    let mut server = server;
    server.child.start_kill().expect("SIGKILL");
    let _ = server.child.wait().await;
    let uptime = connected.elapsed().as_secs_f64();
    let file = std::fs::read_dir(&server.log_dir)
        .expect("log dir")
        .filter_map(Result::ok)
        .find(|e| e.file_name().to_string_lossy().ends_with(".mcap"))
        .expect("a log file");
    let bytes = std::fs::read(file.path()).expect("read");
    // No summary after SIGKILL; the closed chunks before it still read back.
    let mut odom = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("header") {
        match m {
            Ok(m) if m.channel.topic == "/sim-1/odom" => odom.push(m.log_time),
            Ok(_) => {}
            Err(_) => break,
        }
    }
    assert!(!odom.is_empty(), "nothing recoverable");
    let span = (odom[odom.len() - 1] - odom[0]) as f64 / 1e9;
    // Less than the second docs/logs.md promises (this test once allowed
    // 2.5 s): one flush interval, and what a loaded machine delays.
    assert!(
        span > uptime - 1.0,
        "recovered {span:.2} s of {uptime:.2} s"
    );
    eprintln!("recovered {span:.2} s of {uptime:.2} s, flushing every {flush_s} s");
    // `hilare recover` finishes it: an indexed reader (as Foxglove's) opens it, nothing lost.
    let out = std::process::Command::new(hilare_bin())
        .arg("recover")
        .arg(file.path())
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("messages kept"));
    let bytes = std::fs::read(file.path()).expect("read");
    let summary = mcap::Summary::read(&bytes)
        .expect("valid")
        .expect("summary written");
    let odom_channel = summary
        .channels
        .values()
        .find(|c| c.topic == "/sim-1/odom")
        .expect("odom")
        .id;
    let kept = summary
        .stats
        .as_ref()
        .and_then(|s| s.channel_message_counts.get(&odom_channel).copied())
        .unwrap_or(0);
    assert_eq!(kept, odom.len() as u64, "every message read before is kept");
}

/// An MCAP's messages by topic (log times), read to its end: an error anywhere fails.
fn messages_by_topic(bytes: &[u8]) -> HashMap<String, Vec<u64>> {
    let mut out: HashMap<String, Vec<u64>> = HashMap::new();
    for m in mcap::MessageStream::new(bytes).expect("an MCAP file") {
        let m = m.expect("every record reads, to the end magic");
        out.entry(m.channel.topic.clone())
            .or_default()
            .push(m.log_time);
    }
    out
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("after 1970")
        .as_nanos() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_log_downloaded_while_it_is_written_is_a_finished_mcap_up_to_the_last_flush() {
    let server = serve(&["--log-format", "foxglove,ros2"], &[]).await;
    let c = reqwest::Client::new();
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1"),
        Duration::from_secs(15),
        |v| v["link_state"] == "up",
    )
    .await;
    let r = c
        .put(server.url("/api/v1/robots/sim-1/plan"))
        .json(&rectangle())
        .send()
        .await
        .expect("plan");
    assert_eq!(r.status(), 202);
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1/plan"),
        Duration::from_secs(10),
        |v| v["state"] == "ready",
    )
    .await;
    let r = c
        .post(server.url("/api/v1/robots/sim-1/start"))
        .send()
        .await
        .expect("start");
    assert_eq!(r.status(), 200);
    // The file the web UI's "MCAP" link of the run in progress points to.
    let runs = wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1/runs"),
        Duration::from_secs(10),
        |v| v[0]["active"] == true,
    )
    .await;
    let name = runs[0]["log_file"].as_str().expect("log file").to_string();
    let ros2_name = name.replace(".mcap", "-ros2.mcap");
    // Samples of the run received, then two flushes at least.
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1/runs"),
        Duration::from_secs(20),
        |v| v[0]["samples"].as_u64() >= Some(100),
    )
    .await;
    tokio::time::sleep(Duration::from_millis(2500)).await;

    let asked_ns = now_ns();
    let r = c
        .get(server.url(&format!("/api/v1/logs/{name}")))
        .send()
        .await
        .expect("download");
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/octet-stream");
    let said = r
        .headers()
        .get("x-hilare-log-snapshot")
        .map(|v| v.to_str().expect("text").to_string());
    let bytes = r.bytes().await.expect("body");
    // An indexed reader (Foxglove's, `mcap info`) needs the summary and footer.
    let summary = mcap::Summary::read(&bytes)
        .expect("a finished MCAP")
        .expect("with its summary");
    let topics = messages_by_topic(&bytes);
    let total: usize = topics.values().map(Vec::len).sum();
    assert_eq!(
        said,
        Some(format!("messages={total}")),
        "said to be a snapshot"
    );
    let stats = summary.stats.as_ref().expect("statistics");
    assert_eq!(stats.message_count, total as u64);
    let counts: HashMap<&String, usize> = topics.iter().map(|(t, m)| (t, m.len())).collect();
    let telemetry = topics
        .get("/sim-1/telemetry")
        .unwrap_or_else(|| panic!("no telemetry in the snapshot: {counts:?}"));
    let last_ns = *telemetry.iter().max().expect("the run's telemetry");
    let behind_s = (asked_ns - last_ns) as f64 / 1e9;
    eprintln!(
        "snapshot of {name}: {total} messages, {} telemetry, the last {behind_s:.2} s before the request",
        telemetry.len()
    );
    // Flushed every second; what a loaded machine adds to that.
    assert!(
        behind_s < 2.0,
        "the snapshot ends {behind_s:.2} s before the request"
    );
    assert!(topics.contains_key("/sim-1/plan"), "{:?}", topics.keys());
    // The file being written is untouched: still growing, still without its end.
    let on_disk = std::fs::read(server.log_dir.join(&name)).expect("the file");
    assert!(!on_disk.ends_with(b"\x89MCAP0\r\n"));

    // The ROS 2 file of the same run keeps its profile.
    let r = c
        .get(server.url(&format!("/api/v1/logs/{ros2_name}")))
        .send()
        .await
        .expect("download");
    assert_eq!(r.status(), 200);
    assert!(r.headers().contains_key("x-hilare-log-snapshot"));
    let bytes = r.bytes().await.expect("body");
    mcap::Summary::read(&bytes)
        .expect("a finished MCAP")
        .expect("with its summary");
    let header = mcap::read::LinearReader::new(&bytes)
        .expect("magic")
        .next()
        .expect("a record")
        .expect("readable");
    match header {
        mcap::records::Record::Header(h) => assert_eq!(h.profile, "ros2"),
        other => panic!("not a header first: {other:?}"),
    }
    let ros2 = messages_by_topic(&bytes);
    assert!(!ros2["/sim_1/odom"].is_empty(), "{:?}", ros2.keys());

    // A finished file is served as it is, byte for byte, and not called a snapshot.
    let copy = "hilare-finished-copy.mcap";
    std::fs::write(server.log_dir.join(copy), &bytes).expect("copy");
    let r = c
        .get(server.url(&format!("/api/v1/logs/{copy}")))
        .send()
        .await
        .expect("download");
    assert_eq!(r.status(), 200);
    assert!(!r.headers().contains_key("x-hilare-log-snapshot"));
    assert_eq!(r.bytes().await.expect("body"), bytes);

    let (status, _, _keep) = server.stop().await;
    assert!(status.success(), "{status:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_live_view_advertises_every_robot_topic() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::Message;

    let server = serve(&["--emulated", "2"], &[]).await;
    let ws = server.live.clone().expect("live view address printed");
    let c = reqwest::Client::new();
    for id in ["sim-1", "sim-2"] {
        wait_for(
            &c,
            &server.url(&format!("/api/v1/robots/{id}")),
            Duration::from_secs(15),
            |v| v["link_state"] == "up",
        )
        .await;
    }
    let mut req = ws.as_str().into_client_request().expect("request");
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.sdk.v1".parse().expect("header"),
    );
    let (mut sock, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("connects");
    let mut topics: HashMap<String, String> = HashMap::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while topics.len() < 4 && Instant::now() < deadline {
        let Ok(Some(Ok(msg))) = tokio::time::timeout(Duration::from_secs(5), sock.next()).await
        else {
            break;
        };
        if let Message::Text(t) = msg {
            let v: Value = serde_json::from_str(&t).expect("JSON control message");
            if v["op"] == "advertise" {
                for ch in v["channels"].as_array().expect("channels") {
                    let topic = ch["topic"].as_str().expect("topic").to_string();
                    if topic.starts_with("/sim-") {
                        topics.insert(topic, ch["schemaName"].as_str().unwrap_or("").to_string());
                    }
                }
            }
        }
    }
    for id in ["sim-1", "sim-2"] {
        assert_eq!(
            topics.get(&format!("/{id}/odom")).map(String::as_str),
            Some("foxglove.PoseInFrame"),
            "{topics:?}"
        );
        assert_eq!(
            topics.get(&format!("/{id}/telemetry")).map(String::as_str),
            Some("hilare.Telemetry"),
            "{topics:?}"
        );
    }
    drop(sock);
    let (status, _, _) = server.stop().await;
    assert!(status.success());
}

/// Reads a Server-Sent Events stream one event at a time.
struct SseReader<S> {
    stream: S,
    buf: String,
}

impl<B: AsRef<[u8]>, S: futures_util::Stream<Item = reqwest::Result<B>> + Unpin> SseReader<S> {
    fn new(stream: S) -> Self {
        Self {
            stream,
            buf: String::new(),
        }
    }

    /// The next event as (id, event name, JSON data); keep-alive comments are skipped.
    async fn next(&mut self) -> (u64, String, Value) {
        loop {
            while let Some(end) = self.buf.find("\n\n") {
                let block: String = self.buf.drain(..end + 2).collect();
                let field = |name: &str| {
                    block
                        .lines()
                        .find_map(|l| l.strip_prefix(name))
                        .map(str::to_string)
                };
                if let (Some(id), Some(event), Some(data)) =
                    (field("id: "), field("event: "), field("data: "))
                {
                    let id = id.parse().expect("numeric id");
                    return (id, event, serde_json::from_str(&data).expect("JSON"));
                }
            }
            let chunk = tokio::time::timeout(Duration::from_secs(10), self.stream.next())
                .await
                .expect("the stream keeps flowing")
                .expect("not closed")
                .expect("bytes");
            self.buf.push_str(&String::from_utf8_lossy(chunk.as_ref()));
        }
    }

    /// The next `n` events.
    async fn take(&mut self, n: usize) -> Vec<(u64, String, Value)> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            out.push(self.next().await);
        }
        out
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reconnecting_stream_gets_what_it_missed() {
    let server = serve(&[], &[]).await;
    let c = reqwest::Client::new();
    let sse = server.url("/api/v1/robots/sim-1/telemetry");
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1"),
        Duration::from_secs(10),
        |v| v["link_state"] == "up",
    )
    .await;
    let mut first = SseReader::new(c.get(&sse).send().await.expect("sse").bytes_stream());
    let seen = first.take(3).await;
    let last = seen.last().expect("events").0;
    assert!(
        seen.windows(2).all(|w| w[0].0 < w[1].0),
        "ids increase: {seen:?}"
    );
    drop(first);

    // While no one listens, a plan is uploaded.
    let r = c
        .put(server.url("/api/v1/robots/sim-1/plan"))
        .json(&rectangle())
        .send()
        .await
        .expect("sent");
    assert_eq!(r.status(), 202);
    wait_for(
        &c,
        &server.url("/api/v1/robots/sim-1/plan"),
        Duration::from_secs(10),
        |v| v["state"] == "ready",
    )
    .await;

    let mut again = SseReader::new(
        c.get(&sse)
            .header("Last-Event-ID", last.to_string())
            .send()
            .await
            .expect("sse")
            .bytes_stream(),
    );
    let got = again.take(4).await;
    let missed: Vec<_> = got
        .iter()
        .take_while(|(_, e, _)| e != "telemetry")
        .collect();
    assert!(
        missed
            .iter()
            .any(|(_, e, d)| e == "plan" && d["state"] == "ready"),
        "the plan's new state is replayed first: {got:?}"
    );
    assert!(missed.iter().all(|(id, _, _)| *id > last), "{got:?}");
    assert!(got.windows(2).all(|w| w[0].0 < w[1].0), "in order: {got:?}");

    // A fresh client gets no history, only what happens from now on.
    let mut fresh = SseReader::new(c.get(&sse).send().await.expect("sse").bytes_stream());
    let now = fresh.take(2).await;
    let newest = got.last().expect("events").0;
    assert!(now.iter().all(|(id, _, _)| *id > newest), "{now:?}");
    assert!(
        now.iter().all(|(_, e, _)| e != "plan"),
        "no replay without an id: {now:?}"
    );
    server.stop().await;
}
