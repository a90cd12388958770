//! Two `hilare serve` daemons on one Zenoh bus over loopback (issue 14):
//! B's robot listed, driven and streamed through A's API, B's logs fetched
//! through A, and B gone from A's list within 2 s of being killed. Every
//! fleet here is set up as docs/fleet.md says: `hilare fleet init DIR`, then
//! `--fleet DIR` with `tls/` endpoints (issue 24).

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use hilare_tests::{get_json, serve_at, time_scale};
use serde_json::{json, Value};

/// A loopback port free at the time of asking.
pub(crate) fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr")
        .port()
}

/// `hilare serve` at twice the suite's time scale, as serve_e2e: the bus's
/// lease and timeouts are wall-clock, but the run must complete and stream
/// its telemetry, and the robot's 1.5 s link-loss timeout shrinks with the
/// scale (at 20x a 75 ms stall of the owner on a busy machine faulted it).
async fn serve(args: &[String]) -> (tokio::process::Child, String) {
    serve_at(2.0 * time_scale(), args).await
}

/// A new fleet's credentials in `dir`/fleet, made as a lab makes them: `hilare fleet init`.
pub(crate) fn fleet_init(dir: &std::path::Path) -> std::path::PathBuf {
    let fleet = dir.join("fleet");
    let out = std::process::Command::new(hilare_tests::hilare_bin())
        .arg("fleet")
        .arg("init")
        .arg(&fleet)
        .output()
        .expect("hilare fleet init");
    assert!(
        out.status.success(),
        "fleet init: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    fleet
}

/// A daemon NAME with one emulated robot NAME-1, a member of the fleet in `log_dir`'s
/// parent (made by [`fleet_init`]), on the bus endpoints `bus`.
fn args(name: &str, log_dir: &std::path::Path, bus: &[&str]) -> Vec<String> {
    let fleet = log_dir
        .parent()
        .expect("a log dir inside the test's dir")
        .join("fleet");
    let mut a: Vec<String> = [
        "--emulated",
        "1",
        "--emulated-prefix",
        name,
        "--zenoh-name",
        name,
        "--fleet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.push(fleet.display().to_string());
    a.push("--log-dir".into());
    a.push(log_dir.display().to_string());
    a.extend(bus.iter().map(|s| s.to_string()));
    a
}

async fn list(c: &reqwest::Client, base: &str) -> Vec<Value> {
    match get_json(c, format!("{base}/api/v1/robots")).await {
        Value::Array(v) => v,
        other => panic!("not a list: {other}"),
    }
}

fn find<'a>(robots: &'a [Value], id: &str) -> Option<&'a Value> {
    robots.iter().find(|r| r["id"] == id)
}

/// The next SSE event with an id, as (event name, JSON data).
async fn next_event<B: AsRef<[u8]>>(
    stream: &mut (impl futures_util::Stream<Item = reqwest::Result<B>> + Unpin),
    buf: &mut String,
) -> (String, Value) {
    let (_, event, data) = next_event_id(stream, buf).await;
    (event, data)
}

/// The next SSE event, as (SSE id, event name, JSON data).
async fn next_event_id<B: AsRef<[u8]>>(
    stream: &mut (impl futures_util::Stream<Item = reqwest::Result<B>> + Unpin),
    buf: &mut String,
) -> (Option<u64>, String, Value) {
    loop {
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let field = |name: &str| {
                block
                    .lines()
                    .find_map(|l| l.strip_prefix(name))
                    .map(str::to_string)
            };
            if let (Some(event), Some(data)) = (field("event: "), field("data: ")) {
                let id = field("id: ").and_then(|i| i.trim().parse().ok());
                return (id, event, serde_json::from_str(&data).expect("JSON"));
            }
        }
        let chunk = tokio::time::timeout(Duration::from_secs(10), stream.next())
            .await
            .expect("the stream keeps flowing")
            .expect("not closed")
            .expect("bytes");
        buf.push_str(&String::from_utf8_lossy(chunk.as_ref()));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_of_another_daemon_is_listed_driven_streamed_and_gone_when_it_dies() {
    let dir = tempfile::tempdir().expect("tempdir");
    fleet_init(dir.path());
    let port = free_port();
    let listen = format!("tls/127.0.0.1:{port}");
    let (a, base_a) = serve(&args(
        "alpha",
        &dir.path().join("a"),
        &["--zenoh-listen", &listen],
    ))
    .await;
    let (b, base_b) = serve(&args(
        "bravo",
        &dir.path().join("b"),
        &["--zenoh-connect", &listen],
    ))
    .await;
    let c = reqwest::Client::new();

    // A lists its own robot and B's, each with the daemon that drives it.
    let t0 = Instant::now();
    let remote = loop {
        let robots = list(&c, &base_a).await;
        if let Some(r) = find(&robots, "bravo-1").filter(|r| r["link_state"] == "up") {
            assert_eq!(
                find(&robots, "alpha-1").map(|r| r["host"].clone()),
                Some(json!("alpha"))
            );
            break r.clone();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "A never listed bravo-1: {robots:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(remote["host"], "bravo");
    assert_eq!(remote["clash_with"], json!([]));
    assert_eq!(remote["plan_capacity"], 4096);

    // Through A: pose, the rectangle, its progress.
    let robot = format!("{base_a}/api/v1/robots/bravo-1");
    let r = c
        .put(format!("{robot}/pose"))
        .json(&json!({"x_mm": 200, "y_mm": 200, "theta_rad": 0}))
        .send()
        .await
        .expect("pose");
    assert_eq!(r.status(), 200);
    let bad = c
        .put(format!("{robot}/plan"))
        .json(&json!({"waypoints": []}))
        .send()
        .await
        .expect("plan");
    assert_eq!(bad.status(), 422, "B's own checks answer, through A");
    assert_eq!(bad.headers()["content-type"], "application/problem+json");
    let r = c
        .put(format!("{robot}/plan"))
        .json(&json!({"waypoints": [
            {"x_mm": 200, "y_mm": 200}, {"x_mm": 600, "y_mm": 200},
            {"x_mm": 600, "y_mm": 500}, {"x_mm": 200, "y_mm": 500}
        ]}))
        .send()
        .await
        .expect("plan");
    assert_eq!(r.status(), 202);
    let plan_id = r.json::<Value>().await.expect("json")["plan_id"].clone();
    let t0 = Instant::now();
    loop {
        let p = get_json(&c, format!("{robot}/plan")).await;
        if p["state"] == "ready" {
            assert_eq!(p["plan_id"], plan_id);
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "the plan never got ready: {p}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // A's SSE stream of B's robot, from before the start to the run's end.
    let resp = c
        .get(format!("{robot}/telemetry"))
        .send()
        .await
        .expect("sse");
    assert_eq!(resp.status(), 200);
    assert_eq!(resp.headers()["content-type"], "text/event-stream");
    let mut stream = resp.bytes_stream();
    let r = c
        .post(format!("{robot}/start"))
        .send()
        .await
        .expect("start");
    assert_eq!(r.status(), 200);
    let mut buf = String::new();
    let mut telemetry = 0usize;
    let mut moved = false;
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut others = Vec::new();
    let mut last = Value::Null;
    let run = loop {
        assert!(
            Instant::now() < deadline,
            "the run did not end ({telemetry} samples, the last {last}; other events: {others:?})"
        );
        let (event, data) = next_event(&mut stream, &mut buf).await;
        match event.as_str() {
            "telemetry" => {
                telemetry += 1;
                moved |= data["pose"]["x_mm"].as_f64().is_some_and(|x| x > 400.0);
                last = data;
            }
            "run" => break data,
            _ => others.push((event, data)),
        }
    };
    assert!(
        telemetry > 25 * 50,
        "B's telemetry at about 50 Hz on A: {telemetry}"
    );
    assert!(moved, "the samples show the robot driving the rectangle");
    assert_eq!(run["plan_id"], plan_id);
    assert_eq!(run["end_state"], "completed");
    assert_eq!(run["reached_final_waypoint"], true);
    // B, which drives it, recorded the same run.
    let runs_b = get_json(&c, format!("{base_b}/api/v1/robots/bravo-1/runs")).await;
    assert_eq!(runs_b[0]["plan_id"], plan_id);
    let runs_a = get_json(&c, format!("{robot}/runs")).await;
    assert_eq!(runs_a, runs_b, "A shows B's runs as B does");

    // B's MCAP files, listed and fetched through A.
    let logs = get_json(&c, format!("{base_a}/api/v1/logs")).await;
    let theirs = logs
        .as_array()
        .expect("list")
        .iter()
        .find(|f| f["host"] == "bravo")
        .unwrap_or_else(|| panic!("no log of B in A's list: {logs}"))
        .clone();
    let name = theirs["name"].as_str().expect("name");
    let r = c
        .get(format!("{base_a}/api/v1/logs/{name}?host=bravo"))
        .send()
        .await
        .expect("log");
    assert_eq!(r.status(), 200);
    // B is still writing it: B makes a finished snapshot of it, which any reader opens.
    let said = r
        .headers()
        .get("x-hilare-log-snapshot")
        .map(|v| v.to_str().expect("text").to_string());
    let bytes = r.bytes().await.expect("body");
    assert!(bytes.starts_with(b"\x89MCAP0\r\n"), "an MCAP file");
    let summary = mcap::Summary::read(&bytes)
        .expect("a finished MCAP")
        .expect("with its summary");
    let messages = summary.stats.as_ref().expect("statistics").message_count;
    assert_eq!(said, Some(format!("messages={messages}")));
    let odom = summary
        .channels
        .values()
        .find(|ch| ch.topic == "/bravo-1/odom")
        .expect("B's robot's odometry")
        .id;
    assert!(
        summary
            .stats
            .as_ref()
            .expect("statistics")
            .channel_message_counts[&odom]
            > 25 * 50,
        "the run's odometry"
    );
    let r = c
        .get(format!("{base_a}/api/v1/logs/nope.mcap?host=bravo"))
        .send()
        .await
        .expect("log");
    assert_eq!(r.status(), 404);

    // B dies: A drops its robot within 2 s, and says why when asked for it.
    let mut b = b;
    b.start_kill().expect("kill B");
    let _ = b.wait().await;
    let t0 = Instant::now();
    loop {
        let robots = list(&c, &base_a).await;
        if find(&robots, "bravo-1").is_none() {
            assert!(find(&robots, "alpha-1").is_some());
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(2),
            "A still lists bravo-1 {:?} after B was killed",
            t0.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let gone_after = t0.elapsed();
    let r = c.post(format!("{robot}/stop")).send().await.expect("stop");
    assert_eq!(r.status(), 503);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.expect("problem");
    assert!(
        p["detail"].as_str().is_some_and(|d| d.contains("bravo")),
        "{p}"
    );
    eprintln!("bravo-1 gone from A's list {gone_after:?} after B was killed");
    drop(a);
}

/// A and B on one bus, A listening; waits until A lists B's robot with its link up.
async fn pair(
    dir: &std::path::Path,
    extra_a: &[&str],
) -> (tokio::process::Child, String, tokio::process::Child, String) {
    if !dir.join("fleet").exists() {
        fleet_init(dir);
    }
    let listen = format!("tls/127.0.0.1:{}", free_port());
    let mut bus_a = vec!["--zenoh-listen", listen.as_str()];
    bus_a.extend_from_slice(extra_a);
    let (a, base_a) = serve(&args("alpha", &dir.join("a"), &bus_a)).await;
    let (b, base_b) = serve(&args(
        "bravo",
        &dir.join("b"),
        &["--zenoh-connect", &listen],
    ))
    .await;
    let c = reqwest::Client::new();
    let t0 = Instant::now();
    while find(&list(&c, &base_a).await, "bravo-1").is_none_or(|r| r["link_state"] != "up") {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "A never listed bravo-1 up"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    (a, base_a, b, base_b)
}

fn signal(child: &tokio::process::Child, s: nix::sys::signal::Signal) {
    let pid = child.id().expect("running") as i32;
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), s).expect("signal");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_daemon_that_stops_answering_gives_504_then_503_when_its_lease_ends_and_comes_back() {
    use nix::sys::signal::Signal;
    let dir = tempfile::tempdir().expect("tempdir");
    // A forwarded command waits 0.5 s, less than the bus's 1.5 s lease: a
    // frozen owner is still on the bus when the command gives up.
    let conf = dir.path().join("a.toml");
    std::fs::write(&conf, "[zenoh]\nquery_timeout_s = 0.5\n").expect("config");
    let conf = conf.display().to_string();
    let (a, base_a, b, _) = pair(dir.path(), &["--config", &conf]).await;
    let c = reqwest::Client::new();
    let robot = format!("{base_a}/api/v1/robots/bravo-1");

    // B frozen (SIGSTOP): its liveliness token stays until its lease ends, but it answers nothing.
    signal(&b, Signal::SIGSTOP);
    let t0 = Instant::now();
    let r = c.post(format!("{robot}/stop")).send().await.expect("stop");
    let waited = t0.elapsed();
    assert_eq!(r.status(), 504, "B is on the bus but does not answer");
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.expect("problem");
    assert_eq!(p["status"], 504);
    assert!(
        waited >= Duration::from_millis(450) && waited < Duration::from_secs(5),
        "the command waited its query timeout (0.5 s), not {waited:?}"
    );

    // Its lease (1.5 s) ends: B is gone, a command is refused at once with 503.
    let t0 = Instant::now();
    while find(&list(&c, &base_a).await, "bravo-1").is_some() {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "A still lists frozen B's robot"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let t0 = Instant::now();
    let r = c.post(format!("{robot}/stop")).send().await.expect("stop");
    assert_eq!(r.status(), 503, "B has left the bus");
    assert!(t0.elapsed() < Duration::from_millis(400), "503 at once");
    let p: Value = r.json().await.expect("problem");
    assert!(
        p["detail"].as_str().is_some_and(|d| d.contains("bravo")),
        "{p}"
    );

    // B thaws: it joins again, and A drives its robot again.
    signal(&b, Signal::SIGCONT);
    let t0 = Instant::now();
    loop {
        let r = c.get(&robot).send().await.expect("get");
        if r.status() == 200 {
            assert_eq!(r.json::<Value>().await.expect("json")["id"], "bravo-1");
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "B never came back ({})",
            r.status()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    drop((a, b));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_robots_stream_resumes_from_last_event_id_as_its_owners_does() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (a, base_a, b, base_b) = pair(dir.path(), &[]).await;
    let c = reqwest::Client::new();
    let robot = format!("{base_a}/api/v1/robots/bravo-1");

    // A client follows B's robot through A, and goes away after a telemetry sample.
    let resp = c
        .get(format!("{robot}/telemetry"))
        .send()
        .await
        .expect("sse");
    let mut stream = resp.bytes_stream();
    let mut buf = String::new();
    let seen = loop {
        if let (Some(id), event, _) = next_event_id(&mut stream, &mut buf).await {
            if event == "telemetry" {
                break id;
            }
        }
    };
    drop(stream);

    // Meanwhile a plan is uploaded: events the client missed.
    let r = c
        .put(format!("{robot}/plan"))
        .json(&json!({"waypoints": [{"x_mm": 0, "y_mm": 0}, {"x_mm": 300, "y_mm": 0}]}))
        .send()
        .await
        .expect("plan");
    assert_eq!(r.status(), 202);
    let t0 = Instant::now();
    while get_json(&c, format!("{robot}/plan")).await["state"] != "ready" {
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "the plan never got ready"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // What B's own stream replays for that Last-Event-ID: its events up to the first live sample.
    let from = |base: String| {
        let c = c.clone();
        async move {
            let resp = c
                .get(format!("{base}/api/v1/robots/bravo-1/telemetry"))
                .header("Last-Event-ID", seen.to_string())
                .send()
                .await
                .expect("sse");
            assert_eq!(resp.status(), 200);
            resp.bytes_stream()
        }
    };
    let mut own = from(base_b.clone()).await;
    let mut buf = String::new();
    let mut replayed = Vec::new();
    loop {
        let (id, event, data) = next_event_id(&mut own, &mut buf).await;
        if event == "telemetry" {
            break;
        }
        replayed.push((id.expect("an id"), event, data));
    }
    assert!(
        replayed.iter().any(|(_, e, _)| e == "plan"),
        "B replays the plan's events: {replayed:?}"
    );
    let last = replayed.iter().map(|(i, _, _)| *i).max().expect("some");

    // Through A, the same Last-Event-ID: the same events, then live ones, none twice.
    let mut via_a = from(base_a.clone()).await;
    let mut buf = String::new();
    let mut got = Vec::new();
    let mut ids = Vec::new();
    let mut telemetry_after = 0;
    while telemetry_after < 25 {
        let (id, event, data) = next_event_id(&mut via_a, &mut buf).await;
        let id = id.expect("every event has the owner's id");
        ids.push(id);
        if id <= last && event != "telemetry" {
            got.push((id, event, data));
        } else if id > last && event == "telemetry" {
            telemetry_after += 1;
        }
    }
    assert!(
        ids[0] > seen,
        "nothing from before Last-Event-ID {seen}: {ids:?}"
    );
    assert!(
        ids.windows(2).all(|w| w[0] < w[1]),
        "ids strictly increase (no duplicate, no reordering): {ids:?}"
    );
    assert_eq!(got, replayed, "A replays what B does, in order");
    drop((a, b));
}
