//! Two `hilare serve` daemons on one Zenoh bus over loopback (issue 14):
//! B's robot listed, driven and streamed through A's API, B's logs fetched
//! through A, and B gone from A's list within 2 s of being killed.

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use hilare_tests::{get_json, serve};
use serde_json::{json, Value};

/// A loopback port free at the time of asking.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr")
        .port()
}

fn args(name: &str, log_dir: &std::path::Path, bus: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "--emulated",
        "1",
        "--emulated-prefix",
        name,
        "--zenoh-name",
        name,
        "--zenoh-no-multicast",
        "--log-dir",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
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
                return (event, serde_json::from_str(&data).expect("JSON"));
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
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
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
    let run = loop {
        assert!(
            Instant::now() < deadline,
            "the run did not end ({telemetry} samples)"
        );
        let (event, data) = next_event(&mut stream, &mut buf).await;
        match event.as_str() {
            "telemetry" => {
                telemetry += 1;
                moved |= data["pose"]["x_mm"].as_f64().is_some_and(|x| x > 400.0);
            }
            "run" => break data,
            _ => {}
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
    let bytes = r.bytes().await.expect("body");
    assert!(bytes.starts_with(b"\x89MCAP0\r\n"), "an MCAP file");
    assert!(bytes.len() as u64 >= theirs["size_bytes"].as_u64().expect("size"));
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
