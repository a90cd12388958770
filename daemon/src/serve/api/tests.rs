//! The API in process: a daemon's real state (its MCAP log, its robots as `[server]`
//! and `[[robots]]` resolve them, one emulated robot unless told otherwise) behind the
//! same checks the listener serves (`serve::app`), sent requests with
//! `tower::ServiceExt::oneshot`. Request validation is tested here; what needs a
//! process, a socket, the fleet bus or a real device is in `tests/tests/e2e`.

use std::time::{Duration, Instant};

use axum::http::{header, HeaderMap};
use http_body_util::BodyExt;
use serde_json::{json, Value};
use tower::ServiceExt;

use super::*;
use crate::serve::config::{ServeConfig, ServeFlags};
use crate::serve::log::writer::McapLogger;

fn refused(path: &str, query: &str) -> bool {
    log_target_problem(path, Some(query)).is_some_and(|p| p.status() == StatusCode::BAD_REQUEST)
}

#[test]
fn a_log_host_must_be_a_daemon_name_before_it_reaches_the_bus() {
    let file = "/api/v1/logs/hilare-1.mcap";
    for bad in [
        "host=*",
        "host=**",
        "host=a/b",
        "host=room-a?offset=5",
        "host=room-a%3Foffset%3D5",
        "host=%2A",
        "host=",
        "host",
        "x=1&host=*",
        "host=room-a&host=*",
    ] {
        assert!(refused(file, bad), "{bad}");
    }
    for ok in ["host=room-a", "host=lab.b_2", "x=*"] {
        assert!(log_target_problem(file, Some(ok)).is_none(), "{ok}");
    }
    assert!(log_target_problem(file, None).is_none());
    assert!(
        refused("/api/v1/logs/**", "host=room-a"),
        "a file name for the bus is checked too"
    );
    assert!(log_target_problem("/api/v1/robots/x", Some("host=*")).is_none());
}

/// The emulated robots run this many times faster than real time, as the
/// end-to-end tests' do (`hilare_tests::time_scale`): a link comes up in milliseconds.
const TIME_SCALE: f64 = 5.0;

/// A daemon as `hilare serve --config FILE --log-dir DIR --no-foxglove` builds it,
/// without the listener: requests go straight to what the listener would serve.
struct Rig {
    app: Router,
    /// The address the daemon would be bound to (`[server] listen`, 127.0.0.1:8080):
    /// the `Host` a client sends, and what the origin checks compare with.
    addr: std::net::SocketAddr,
    // Kept so the event streams and the log stay open while the test runs.
    _stopping: tokio::sync::watch::Sender<bool>,
    _logger: McapLogger,
    _dir: tempfile::TempDir,
}

impl Rig {
    /// The default daemon: one emulated robot, `sim-1`, and no token.
    async fn new() -> Self {
        Self::start("", None).await
    }

    /// A daemon with `config` as its config file and `token` as `HILARE_TOKEN`.
    async fn start(config: &str, token: Option<&str>) -> Self {
        Self::start_in(tempfile::tempdir().expect("tempdir"), config, token).await
    }

    /// The same in `dir`, whose `logs/` a daemon before it may have left.
    async fn start_in(dir: tempfile::TempDir, config: &str, token: Option<&str>) -> Self {
        let file = dir.path().join("hilare.toml");
        std::fs::write(&file, config).expect("config file");
        let cfg = ServeConfig::resolve(&ServeFlags {
            config: Some(file),
            log_dir: Some(dir.path().join("logs")),
            env_token: token.map(String::from),
            no_foxglove: true,
            time_scale: Some(TIME_SCALE),
            ..ServeFlags::default()
        })
        .expect("a valid config");
        let logger = crate::serve::start_log(&cfg, Vec::new()).expect("the MCAP log starts");
        // Not the daemon's `hilare-PID`: tests in one process would share it.
        let runtime_dir = dir.path().join("run");
        std::fs::create_dir(&runtime_dir).expect("runtime dir");
        let fleet =
            crate::serve::start_fleet(&cfg, &logger, &runtime_dir).expect("the robots start");
        let (state, stopping) = crate::serve::app_state(&cfg, fleet, &logger, None);
        Self {
            app: crate::serve::app(state, &cfg, cfg.listen),
            addr: cfg.listen,
            _stopping: stopping,
            _logger: logger,
            _dir: dir,
        }
    }

    /// The answer to `req`, read whole.
    async fn send(&self, req: Request) -> Answer {
        let resp = self
            .app
            .clone()
            .oneshot(req)
            .await
            .expect("a router never fails");
        let status = resp.status().as_u16();
        let headers = resp.headers().clone();
        let body = resp
            .into_body()
            .collect()
            .await
            .expect("the body reads")
            .to_bytes();
        Answer {
            status,
            headers,
            body: String::from_utf8_lossy(&body).into_owned(),
        }
    }

    /// Sends `head` (a request line and header lines, as the end-to-end tests
    /// write them) with `Host: ADDR` unless it has one, and `body` with its
    /// `Content-Length` if it is not empty, as a client sends them.
    async fn raw(&self, head: &str, body: &[u8]) -> Answer {
        let mut lines = head.trim_end().split("\r\n");
        let start = lines.next().expect("a request line");
        let mut words = start.split(' ');
        let (method, target) = (
            words.next().expect("a method"),
            words.next().expect("a target"),
        );
        let mut req = axum::http::Request::builder().method(method).uri(target);
        let mut has_host = false;
        for line in lines {
            let (name, value) = line.split_once(':').expect("a header line");
            has_host |= name.trim().eq_ignore_ascii_case("host");
            req = req.header(name.trim(), value.trim());
        }
        if !has_host {
            req = req.header(header::HOST, self.addr.to_string());
        }
        if !body.is_empty() {
            req = req.header(header::CONTENT_LENGTH, body.len());
        }
        self.send(req.body(Body::from(body.to_vec())).expect("a request"))
            .await
    }

    /// `GET path`.
    async fn get(&self, path: &str) -> Answer {
        self.raw(&format!("GET {path} HTTP/1.1"), b"").await
    }

    /// `PUT path` with `body` typed as JSON.
    async fn put(&self, path: &str, body: &str) -> Answer {
        let head = format!("PUT {path} HTTP/1.1\r\nContent-Type: application/json");
        self.raw(&head, body.as_bytes()).await
    }

    /// `POST path` with `body` typed as JSON.
    async fn post(&self, path: &str, body: &Value) -> Answer {
        let head = format!("POST {path} HTTP/1.1\r\nContent-Type: application/json");
        self.raw(&head, body.to_string().as_bytes()).await
    }

    /// Waits until robot `id`'s link is up, as the API tells.
    async fn link_up(&self, id: &str) {
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            let a = self.get(&format!("/api/v1/robots/{id}")).await;
            if a.status == 200 && a.body.contains("\"link_state\":\"up\"") {
                return;
            }
            assert!(Instant::now() < deadline, "the link did not come up: {a:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

/// An answer, read whole.
#[derive(Debug)]
struct Answer {
    status: u16,
    headers: HeaderMap,
    body: String,
}

impl Answer {
    /// The value of header `name`, if sent.
    fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }

    /// Asserts a problem+json answer with `status`; returns its detail.
    fn problem(&self, status: u16) -> String {
        assert_eq!(self.status, status, "{self:?}");
        assert_eq!(
            self.header("content-type"),
            Some("application/problem+json"),
            "{self:?}"
        );
        let v: Value = serde_json::from_str(&self.body).expect("problem JSON");
        assert_eq!(v["status"], status);
        let detail = v["detail"].as_str().expect("detail").to_string();
        assert!(detail.len() > 20, "{detail}");
        detail
    }

    /// The body as JSON.
    fn json(&self) -> Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("{e}: {self:?}"))
    }
}

fn rectangle() -> Value {
    json!({"waypoints": [
        {"x_mm": 200, "y_mm": 200}, {"x_mm": 600, "y_mm": 200},
        {"x_mm": 600, "y_mm": 500}, {"x_mm": 200, "y_mm": 500}
    ]})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_robot_gets_404_naming_the_known_ones_on_every_robot_endpoint() {
    let rig = Rig::new().await;
    for (m, p) in [
        ("GET", "/api/v1/robots/nope"),
        ("GET", "/api/v1/robots/nope/plan"),
        ("POST", "/api/v1/robots/nope/start"),
        ("POST", "/api/v1/robots/nope/stop"),
        ("POST", "/api/v1/robots/nope/pause"),
        ("POST", "/api/v1/robots/nope/resume"),
        ("GET", "/api/v1/robots/nope/telemetry"),
        ("GET", "/api/v1/robots/nope/runs"),
        ("GET", "/api/v1/robots/nope/runs/1"),
    ] {
        let d = rig
            .raw(&format!("{m} {p} HTTP/1.1"), b"")
            .await
            .problem(404);
        assert!(d.contains("sim-1"), "lists the known robots");
    }
    rig.put("/api/v1/robots/nope/plan", &rectangle().to_string())
        .await
        .problem(404);
    rig.put(
        "/api/v1/robots/nope/pose",
        &json!({"x_mm":0,"y_mm":0,"theta_rad":0}).to_string(),
    )
    .await
    .problem(404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_that_is_not_one_gets_a_clear_problem() {
    let rig = Rig::new().await;
    // The robot's capacity (4096 waypoints) is known once its link is up.
    rig.link_up("sim-1").await;
    let plan = "/api/v1/robots/sim-1/plan";
    rig.put(plan, r#"{"waypoints":["#).await.problem(400);
    rig.put(plan, r#"{"waypoints":[]}"#).await.problem(422);
    let d = rig
        .put(plan, r#"{"waypoints":[{"x_mm":1e300,"y_mm":0}]}"#)
        .await
        .problem(422);
    assert!(d.contains("x_mm"), "{d}");
    rig.put(plan, r#"{"waypoints":[{"x_mm":200000,"y_mm":0}]}"#)
        .await
        .problem(422);
    rig.put(plan, r#"{"waypoints":[{"x_mm":1,"y_mm":0,"z_mm":0}]}"#)
        .await
        .problem(422);
    rig.put(
        plan,
        r#"{"waypoints":[{"x_mm":1,"y_mm":0}],"params":{"d_t_mm":-1}}"#,
    )
    .await
    .problem(422);
    let many: Vec<Value> = (0..4097).map(|i| json!({"x_mm": i, "y_mm": 0})).collect();
    let d = rig
        .put(plan, &json!({"waypoints": many}).to_string())
        .await
        .problem(422);
    assert!(d.contains("4096"), "{d}");
    // A body that is not typed as JSON.
    rig.raw(
        &format!("PUT {plan} HTTP/1.1"),
        rectangle().to_string().as_bytes(),
    )
    .await
    .problem(415);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn harmful_params_are_refused_saying_what_is_allowed() {
    // The configured parameters of device_e2e's robot, whose plans override them.
    let rig = Rig::start(
        "[[robots]]\nid = \"r\"\nemulated = true\nparams = { v_r_mm_s = 30, v_max_mm_s = 31 }\n",
        None,
    )
    .await;
    let wps = json!([{"x_mm": 200, "y_mm": 200}, {"x_mm": 260, "y_mm": 200}]);
    for (params, says) in [
        (
            json!({"v_max_mm_s": 0}),
            "v_max_mm_s must be from 1 to 1000 mm/s (given 0)",
        ),
        (
            json!({"wheel_omega_max_rad_s": 1e-30}),
            "wheel_omega_max_rad_s must be from 0.5 to 30 rad/s",
        ),
        (
            json!({"stop_tolerance_mm": 1e20}),
            "stop_tolerance_mm must be from",
        ),
    ] {
        let r = rig
            .put(
                "/api/v1/robots/r/plan",
                &json!({"waypoints": wps, "params": params}).to_string(),
            )
            .await;
        assert_eq!(r.status, 422, "{params}");
        let body = r.json();
        let detail = body["detail"].as_str().unwrap_or_default();
        assert!(detail.contains(says), "{params}: {detail}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_over_the_limit_is_refused_unread() {
    let rig = Rig::new().await;
    // Refused on its Content-Length: a body that never arrives is never waited
    // for. That the answer then reaches a client still sending the body is the
    // listener's, tested end to end (serve_e2e).
    let never = Body::from_stream(futures_util::stream::pending::<Result<Vec<u8>, Infallible>>());
    let req = axum::http::Request::put("/api/v1/robots/sim-1/plan")
        .header(header::HOST, rig.addr.to_string())
        .header(header::CONTENT_TYPE, "application/json")
        .header(header::CONTENT_LENGTH, BODY_LIMIT + 1)
        .body(never)
        .expect("a request");
    let a = tokio::time::timeout(Duration::from_secs(10), rig.send(req))
        .await
        .expect("answered without the body");
    assert!(a.problem(413).contains("larger than"), "{a:?}");
    assert_eq!(a.header("connection"), Some("close"), "{a:?}");
    // Without a length, once more than the limit has come.
    let chunks = (0..=BODY_LIMIT / 4096).map(|_| Ok::<_, Infallible>(vec![b' '; 4096]));
    let req = axum::http::Request::put("/api/v1/robots/sim-1/plan")
        .header(header::HOST, rig.addr.to_string())
        .header(header::CONTENT_TYPE, "application/json")
        .header(header::TRANSFER_ENCODING, "chunked")
        .body(Body::from_stream(futures_util::stream::iter(chunks)))
        .expect("a request");
    assert!(rig.send(req).await.problem(413).contains("larger than"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pose_that_is_not_one_gets_422() {
    let rig = Rig::new().await;
    let pose = "/api/v1/robots/sim-1/pose";
    let rig = &rig;
    let put = move |v: Value| async move { rig.put(pose, &v.to_string()).await };
    put(json!({"x_mm": 1e9, "y_mm": 0, "theta_rad": 0}))
        .await
        .problem(422);
    put(json!({"x_mm": 1})).await.problem(422);
    // serde would read an array by position as (x_mm, y_mm, theta_rad): refused.
    for array in [json!([200, 200, 0]), json!([200, 200])] {
        let detail = put(array).await.problem(422);
        assert!(detail.contains("not an array"), "{detail}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn planning_refuses_an_impossible_or_unbounded_request_at_once() {
    let rig = Rig::new().await;
    let arena: Value =
        serde_json::from_str(include_str!("../../../../docs/arenas/paper.json")).expect("arena");
    let d = rig
        .post(
            "/api/v1/plan",
            &json!({"arena": arena, "from": {"x_mm": 200, "y_mm": 200}, "to": {"x_mm": 500, "y_mm": 700}}),
        )
        .await
        .problem(422);
    assert!(d.contains("inside an obstacle"), "{d}");
    // Out-of-bounds planning is refused at once and the daemon carries on:
    // a 1e9 mm arena once aborted it, a 1e7 mm one returned 14 M waypoints.
    for (side, detail) in [(1e9, "within ±100000 mm"), (1e7, "within ±100000 mm")] {
        let d = rig
            .post(
                "/api/v1/plan",
                &json!({"arena": {"bounds": {"x_min_mm": 0, "y_min_mm": 0, "x_max_mm": side, "y_max_mm": side}},
                    "from": {"x_mm": 100, "y_mm": 100}, "to": {"x_mm": side - 100.0, "y_mm": side - 100.0}}),
            )
            .await
            .problem(422);
        assert!(d.contains(detail), "{d}");
    }
    let d = rig
        .post(
            "/api/v1/plan",
            &json!({"arena": {"bounds": {"x_min_mm": 0, "y_min_mm": 0, "x_max_mm": 100000, "y_max_mm": 100000}},
                "from": {"x_mm": 100, "y_mm": 100}, "to": {"x_mm": 99900, "y_mm": 99900}, "spacing_mm": 1}),
        )
        .await
        .problem(422);
    assert!(d.contains("more than the 4096 a robot holds"), "{d}");
    assert_eq!(rig.get("/healthz").await.status, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_runs_logs_and_endpoints_get_problems() {
    let rig = Rig::new().await;
    rig.get("/api/v1/robots/sim-1/runs/abc").await.problem(400);
    rig.get("/api/v1/robots/sim-1/runs/99").await.problem(404);
    rig.get("/api/v1/robots/sim-1/runs/99/path.svg")
        .await
        .problem(404);
    rig.get("/api/v1/logs/..%2Fsecret.mcap").await.problem(400);
    rig.get("/api/v1/logs/none.mcap").await.problem(404);
    rig.get("/api/v1/nothing").await.problem(404);
}

/// A directory whose `logs/runs/sim-1.jsonl` holds the records of runs 1 to `n`,
/// as a daemon before this one left them.
fn ran_before(n: u32) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    let runs = dir.path().join("logs").join("runs");
    std::fs::create_dir_all(&runs).expect("runs dir");
    let mut text = String::new();
    for run_id in 1..=n {
        let run = json!({"ended": {
            "run_id": run_id, "plan_id": 7, "active": false,
            "avg_cross_track_error_mm": 1.0, "avg_linear_velocity_error_mm_s": 2.0,
            "max_cross_track_error_mm": 3.0, "duration_s": 4.0,
            "reached_final_waypoint": true, "end_state": "completed",
            "log_file": "hilare-20260101T000000-000.mcap", "samples": 200,
            "start_log_ns": 1_000_000_000 * u64::from(run_id),
            "ground_truth": null, "ground_truth_settled": true, "correction": null
        }});
        text.push_str(&run.to_string());
        text.push('\n');
    }
    std::fs::write(runs.join("sim-1.jsonl"), text).expect("run records");
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_come_a_page_at_a_time_with_a_link_to_the_older_ones() {
    let rig = Rig::start_in(ran_before(250), "", None).await;
    let ids = |a: &Answer| -> Vec<u64> {
        assert_eq!(a.status, 200, "{a:?}");
        a.json()
            .as_array()
            .expect("an array of runs")
            .iter()
            .map(|r| r["run_id"].as_u64().expect("run_id"))
            .collect()
    };
    let first = rig.get("/api/v1/robots/sim-1/runs").await;
    assert_eq!(
        ids(&first),
        (151..=250).collect::<Vec<_>>(),
        "the newest 100, oldest first"
    );
    let next = first.header("link").expect("a Link to the older runs");
    assert_eq!(
        next,
        "</api/v1/robots/sim-1/runs?before=151&limit=100>; rel=\"next\""
    );
    let second = rig
        .get("/api/v1/robots/sim-1/runs?before=151&limit=100")
        .await;
    assert_eq!(ids(&second), (51..=150).collect::<Vec<_>>());
    let third = rig
        .get("/api/v1/robots/sim-1/runs?before=51&limit=100")
        .await;
    assert_eq!(ids(&third), (1..=50).collect::<Vec<_>>());
    assert_eq!(third.header("link"), None, "no runs older than run 1");
    let one = rig.get("/api/v1/robots/sim-1/runs?limit=1").await;
    assert_eq!(ids(&one), [250]);
    assert!(one
        .header("link")
        .is_some_and(|l| l.contains("before=250&limit=1")));
    for bad in [
        "limit=0",
        "limit=1001",
        "limit=x",
        "before=-1",
        "before=4294967296",
        // Beyond the document's int32, as schemathesis sends.
        "before=2147483648",
    ] {
        let detail = rig
            .get(&format!("/api/v1/robots/sim-1/runs?{bad}"))
            .await
            .problem(400);
        assert!(detail.contains("whole number"), "{bad}: {detail}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_older_than_the_runs_kept_gets_a_404_that_says_it_is_in_the_logs() {
    let rig = Rig::start_in(ran_before(1_200), "", None).await;
    let kept = rig.get("/api/v1/robots/sim-1/runs?limit=1000").await.json();
    let kept = kept.as_array().expect("runs");
    assert_eq!(kept.len(), 1000);
    assert_eq!(kept[0]["run_id"], 201);
    assert_eq!(
        rig.get("/api/v1/robots/sim-1/runs/201").await.json()["run_id"],
        201
    );
    let detail = rig.get("/api/v1/robots/sim-1/runs/200").await.problem(404);
    assert!(
        detail.contains("no longer kept") && detail.contains("MCAP logs"),
        "{detail}"
    );
    assert!(detail.contains("run 201"), "says the oldest kept: {detail}");
    let detail = rig.get("/api/v1/robots/sim-1/runs/1201").await.problem(404);
    assert!(detail.contains("has no run 1201"), "{detail}");
}

/// The token of the daemons below: 16 characters at least, as `hilare serve` wants.
const TOKEN: &str = "s3cret-token-for-tests-only";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_its_token_the_api_answers_401() {
    let rig = Rig::start("", Some(TOKEN)).await;
    let d = rig.get("/api/v1/robots").await.problem(401);
    assert!(d.contains("Bearer"), "{d}");
    rig.raw(
        "GET /api/v1/robots HTTP/1.1\r\nAuthorization: Bearer wrong-token-wrong-token",
        b"",
    )
    .await
    .problem(401);
    let r = rig
        .raw(
            &format!("GET /api/v1/robots HTTP/1.1\r\nAuthorization: Bearer {TOKEN}"),
            b"",
        )
        .await;
    assert_eq!(r.status, 200, "{r:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bearer_scheme_is_case_insensitive() {
    let rig = Rig::start("", Some(TOKEN)).await;
    for scheme in ["Bearer", "bearer", "BEARER"] {
        let r = rig
            .raw(
                &format!("GET /api/v1/robots HTTP/1.1\r\nAuthorization: {scheme} {TOKEN}"),
                b"",
            )
            .await;
        assert_eq!(r.status, 200, "{scheme}: {r:?}");
    }
    rig.raw(
        "GET /api/v1/robots HTTP/1.1\r\nAuthorization: Basic abc",
        b"",
    )
    .await
    .problem(401);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn web_pages_of_other_origins_cannot_drive_the_robots() {
    let rig = Rig::start(
        "[server]\ncors_origins = [\"http://lab-dashboard:3000\"]\n",
        None,
    )
    .await;
    rig.link_up("sim-1").await;
    for cmd in ["start", "stop", "pause", "resume"] {
        let post = format!("POST /api/v1/robots/sim-1/{cmd} HTTP/1.1");
        // What a page's fetch or form sends, with and without a body.
        let d = rig
            .raw(&format!("{post}\r\nOrigin: http://evil.example"), b"")
            .await
            .problem(403);
        assert!(d.contains("evil.example"), "{d}");
        rig.raw(
            &format!("{post}\r\nOrigin: http://evil.example\r\nContent-Type: text/plain"),
            b"x",
        )
        .await
        .problem(403);
        rig.raw(&format!("{post}\r\nSec-Fetch-Site: cross-site"), b"")
            .await
            .problem(403);
        rig.raw(&format!("{post}\r\nOrigin: null"), b"")
            .await
            .problem(403);
        // Without an Origin (curl, scripts), bodies must still be JSON.
        for ct in [
            "text/plain",
            "application/x-www-form-urlencoded",
            "multipart/form-data; boundary=x",
        ] {
            let d = rig
                .raw(&format!("{post}\r\nContent-Type: {ct}"), b"a=b")
                .await
                .problem(415);
            assert!(d.contains("application/json"), "{d}");
        }
        rig.raw(
            &format!("{post}\r\nContent-Type: application/x-www-form-urlencoded"),
            b"",
        )
        .await
        .problem(415);
        rig.raw(&post, b"no type").await.problem(415);
    }
    // The daemon's own pages, under any loopback alias, and tools without an Origin.
    let port = rig.addr.port();
    for origin in [
        format!("http://127.0.0.1:{port}"),
        format!("http://localhost:{port}"),
        "http://lab-dashboard:3000".to_string(),
    ] {
        let r = rig
            .raw(
                &format!("POST /api/v1/robots/sim-1/stop HTTP/1.1\r\nOrigin: {origin}\r\nSec-Fetch-Site: same-origin"),
                b"",
            )
            .await;
        assert_eq!(r.status, 200, "{origin}: {r:?}");
    }
    let r = rig
        .raw("POST /api/v1/robots/sim-1/stop HTTP/1.1", b"")
        .await;
    assert_eq!(r.status, 200, "{r:?}");
    let r = rig
        .raw(
            "PUT /api/v1/robots/sim-1/pose HTTP/1.1\r\nContent-Type: application/json; charset=utf-8",
            br#"{"x_mm": 200, "y_mm": 200, "theta_rad": 0}"#,
        )
        .await;
    assert_eq!(r.status, 200, "{r:?}");

    // CORS: nothing for other origins; the configured one is allowed.
    let pre = "OPTIONS /api/v1/robots/sim-1/start HTTP/1.1\r\nAccess-Control-Request-Method: POST\r\nAccess-Control-Request-Headers: authorization, content-type";
    let r = rig
        .raw(&format!("{pre}\r\nOrigin: http://evil.example"), b"")
        .await;
    assert_eq!(r.header("access-control-allow-origin"), None, "{r:?}");
    let r = rig
        .raw(&format!("{pre}\r\nOrigin: http://lab-dashboard:3000"), b"")
        .await;
    assert!(r.status < 300, "{r:?}");
    assert_eq!(
        r.header("access-control-allow-origin"),
        Some("http://lab-dashboard:3000")
    );
    let methods = r.header("access-control-allow-methods").unwrap_or("");
    assert!(methods.contains("POST") && methods.contains("PUT"), "{r:?}");
    let allowed = r
        .header("access-control-allow-headers")
        .unwrap_or("")
        .to_ascii_lowercase();
    assert!(
        allowed.contains("authorization") && allowed.contains("content-type"),
        "{r:?}"
    );
    let r = rig
        .raw(
            "GET /api/v1/robots HTTP/1.1\r\nOrigin: http://lab-dashboard:3000",
            b"",
        )
        .await;
    assert_eq!(
        r.header("access-control-allow-origin"),
        Some("http://lab-dashboard:3000")
    );
    let r = rig
        .raw(
            "GET /api/v1/robots HTTP/1.1\r\nOrigin: http://evil.example",
            b"",
        )
        .await;
    assert_eq!(r.header("access-control-allow-origin"), None, "{r:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_this_machines_names_reach_the_daemon() {
    let rig = Rig::start("[server]\nallowed_hosts = [\"lab-pc\"]\n", None).await;
    // A rebound name: the page's own origin, so no Origin check would catch it.
    let rebound = "Host: evil.example:8080\r\nOrigin: http://evil.example:8080";
    let d = rig
        .raw(&format!("GET /api/v1/robots HTTP/1.1\r\n{rebound}"), b"")
        .await
        .problem(421);
    assert!(d.contains("allowed_hosts"), "{d}");
    rig.raw(
        &format!("POST /api/v1/robots/sim-1/start HTTP/1.1\r\n{rebound}"),
        b"",
    )
    .await
    .problem(421);
    rig.raw(&format!("GET / HTTP/1.1\r\n{rebound}"), b"")
        .await
        .problem(421);
    for host in [
        "localhost",
        "127.0.0.1",
        "[::1]:1234",
        "lab-pc:8080",
        "LAB-PC",
    ] {
        let r = rig
            .raw(&format!("GET /api/v1/robots HTTP/1.1\r\nHost: {host}"), b"")
            .await;
        assert_eq!(r.status, 200, "{host}: {r:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_log_host_that_is_no_daemon_name_is_refused() {
    let rig = Rig::new().await;
    let logs = rig.get("/api/v1/logs").await.json();
    let name = logs[0]["name"].as_str().expect("a log file").to_string();
    // Each was spliced into a Zenoh key (a wildcard, a chunk more, a selector's parameters).
    for host in [
        "*",
        "**",
        "a/b",
        "room-a?offset=5",
        "room-a%3Foffset%3D5",
        "%2A%2A",
    ] {
        let d = rig
            .get(&format!("/api/v1/logs/{name}?host={host}"))
            .await
            .problem(400);
        assert!(d.contains("not a daemon name"), "{host}: {d}");
    }
    // A daemon name goes on: off the bus, the file is this daemon's.
    let ok = rig.get(&format!("/api/v1/logs/{name}?host=room-a")).await;
    assert_eq!(ok.status, 200, "{:?}", ok.headers);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_method_on_a_log_gets_405_before_its_host_is_checked() {
    // Found by schemathesis: TRACE with an empty ?host= got the host's 400.
    let rig = Rig::new().await;
    for method in ["TRACE", "POST", "DELETE"] {
        let r = rig
            .raw(&format!("{method} /api/v1/logs/x.mcap?host= HTTP/1.1"), b"")
            .await;
        assert_eq!(r.status, 405, "{method}: {r:?}");
    }
    let r = rig.get("/api/v1/logs/x.mcap?host=").await;
    assert_eq!(r.status, 400, "GET still checks it: {r:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cross_site_page_cannot_open_the_ground_truth_websocket() {
    // A tokenless daemon on loopback: any page the operator opens could feed poses.
    let rig = Rig::start(
        "[[robots]]\nid = \"sim-1\"\nemulated = true\nground_truth = { source = \"websocket\", correct = true }\n",
        None,
    )
    .await;
    let upgrade = "GET /api/v1/robots/sim-1/ground_truth HTTP/1.1\r\nConnection: Upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==";
    for origin in [
        "Origin: http://evil.example",
        "Origin: null",
        "Origin: http://evil.example\r\nSec-Fetch-Site: cross-site",
    ] {
        let r = rig.raw(&format!("{upgrade}\r\n{origin}"), b"").await;
        assert_eq!(r.status, 403, "{origin}: {r:?}");
        assert!(r.body.contains("WebSocket"), "{origin}: {}", r.body);
    }
}
