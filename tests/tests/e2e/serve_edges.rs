//! The real `hilare serve` against a hostile web page and hostile clients:
//! cross-site requests, DNS rebinding, the live view's origins, the token,
//! connection limits and slow readers.

use std::process::Stdio;
use std::time::{Duration, Instant};

use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;
use tokio::process::{Child, Command};

use hilare_tests::{parse_http_answer, Answer};

struct Server {
    child: Child,
    /// `127.0.0.1:PORT`.
    addr: String,
    live: Option<String>,
    _dir: tempfile::TempDir,
}

async fn serve(config: &str, extra: &[&str]) -> Server {
    serve_at(hilare_tests::time_scale(), config, extra).await
}

/// [`serve`] with its emulated robot at `scale` times real time.
async fn serve_at(scale: f64, config: &str, extra: &[&str]) -> Server {
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = dir.path().join("hilare.toml");
    std::fs::write(&cfg, config).expect("config");
    let mut child = Command::new(hilare_tests::hilare_bin())
        .args(["serve", "--listen", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .arg("--log-dir")
        .arg(dir.path().join("logs"))
        .args(["--time-scale".to_string(), scale.to_string()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("hilare serve starts");
    let mut lines = BufReader::new(child.stdout.take().expect("piped")).lines();
    let mut live = None;
    let addr = loop {
        let line = tokio::time::timeout(Duration::from_secs(30), lines.next_line())
            .await
            .expect("prints its address in time")
            .expect("stdout")
            .expect("a line");
        if let Some(ws) = line.strip_prefix("live view on ") {
            live = Some(ws.trim().to_string());
        }
        if let Some(http) = line.strip_prefix("listening on http://") {
            break http.trim().to_string();
        }
    };
    // Keep draining stdout so the daemon never blocks on a full pipe.
    tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    Server {
        child,
        addr,
        live,
        _dir: dir,
    }
}

impl Server {
    async fn stop(mut self) -> std::process::ExitStatus {
        let pid = self.child.id().expect("running") as i32;
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid),
            nix::sys::signal::Signal::SIGINT,
        )
        .expect("signal");
        tokio::time::timeout(Duration::from_secs(20), self.child.wait())
            .await
            .expect("stops in time")
            .expect("exit status")
    }

    fn port(&self) -> u16 {
        self.addr
            .rsplit_once(':')
            .and_then(|(_, p)| p.parse().ok())
            .expect("port")
    }
}

/// Sends `head` (with `Host: ADDR` unless it has one, and `Connection: close`)
/// and `body` as they are, and reads the whole answer.
async fn raw(addr: &str, head: &str, body: &[u8]) -> Answer {
    let mut s = TcpStream::connect(addr).await.expect("connects");
    let mut req = head.trim_end().to_string();
    if !req.to_ascii_lowercase().contains("\r\nhost:") {
        req.push_str(&format!("\r\nHost: {addr}"));
    }
    if !body.is_empty() {
        req.push_str(&format!("\r\nContent-Length: {}", body.len()));
    }
    req.push_str("\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.expect("write");
    s.write_all(body).await.expect("write body");
    let mut out = Vec::new();
    tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut out))
        .await
        .expect("answered in time")
        .expect("read");
    parse_http_answer(&out)
}

async fn wait_link_up(addr: &str) {
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let a = raw(addr, "GET /api/v1/robots/sim-1 HTTP/1.1", b"").await;
        if a.status == 200 && a.body.contains("\"link_state\":\"up\"") {
            return;
        }
        assert!(Instant::now() < deadline, "the link did not come up: {a:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn web_pages_of_other_origins_cannot_drive_the_robots() {
    let server = serve(
        "[server]\ncors_origins = [\"http://lab-dashboard:3000\"]\n",
        &["--no-foxglove"],
    )
    .await;
    let a = server.addr.clone();
    wait_link_up(&a).await;
    for cmd in ["start", "stop", "pause", "resume"] {
        let post = format!("POST /api/v1/robots/sim-1/{cmd} HTTP/1.1");
        // What a page's fetch or form sends, with and without a body.
        let d = raw(&a, &format!("{post}\r\nOrigin: http://evil.example"), b"")
            .await
            .problem(403);
        assert!(d.contains("evil.example"), "{d}");
        raw(
            &a,
            &format!("{post}\r\nOrigin: http://evil.example\r\nContent-Type: text/plain"),
            b"x",
        )
        .await
        .problem(403);
        raw(&a, &format!("{post}\r\nSec-Fetch-Site: cross-site"), b"")
            .await
            .problem(403);
        raw(&a, &format!("{post}\r\nOrigin: null"), b"")
            .await
            .problem(403);
        // Without an Origin (curl, scripts), bodies must still be JSON.
        for ct in [
            "text/plain",
            "application/x-www-form-urlencoded",
            "multipart/form-data; boundary=x",
        ] {
            let d = raw(&a, &format!("{post}\r\nContent-Type: {ct}"), b"a=b")
                .await
                .problem(415);
            assert!(d.contains("application/json"), "{d}");
        }
        raw(
            &a,
            &format!("{post}\r\nContent-Type: application/x-www-form-urlencoded"),
            b"",
        )
        .await
        .problem(415);
        raw(&a, &post, b"no type").await.problem(415);
    }
    // The daemon's own pages, under any loopback alias, and tools without an Origin.
    let port = server.port();
    for origin in [
        format!("http://127.0.0.1:{port}"),
        format!("http://localhost:{port}"),
        "http://lab-dashboard:3000".to_string(),
    ] {
        let r = raw(
            &a,
            &format!("POST /api/v1/robots/sim-1/stop HTTP/1.1\r\nOrigin: {origin}\r\nSec-Fetch-Site: same-origin"),
            b"",
        )
        .await;
        assert_eq!(r.status, 200, "{origin}: {r:?}");
    }
    let r = raw(&a, "POST /api/v1/robots/sim-1/stop HTTP/1.1", b"").await;
    assert_eq!(r.status, 200, "{r:?}");
    let r = raw(
        &a,
        "PUT /api/v1/robots/sim-1/pose HTTP/1.1\r\nContent-Type: application/json; charset=utf-8",
        br#"{"x_mm": 200, "y_mm": 200, "theta_rad": 0}"#,
    )
    .await;
    assert_eq!(r.status, 200, "{r:?}");

    // CORS: nothing for other origins; the configured one is allowed.
    let pre = "OPTIONS /api/v1/robots/sim-1/start HTTP/1.1\r\nAccess-Control-Request-Method: POST\r\nAccess-Control-Request-Headers: authorization, content-type";
    let r = raw(&a, &format!("{pre}\r\nOrigin: http://evil.example"), b"").await;
    assert_eq!(r.header("access-control-allow-origin"), None, "{r:?}");
    let r = raw(
        &a,
        &format!("{pre}\r\nOrigin: http://lab-dashboard:3000"),
        b"",
    )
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
    let r = raw(
        &a,
        "GET /api/v1/robots HTTP/1.1\r\nOrigin: http://lab-dashboard:3000",
        b"",
    )
    .await;
    assert_eq!(
        r.header("access-control-allow-origin"),
        Some("http://lab-dashboard:3000")
    );
    let r = raw(
        &a,
        "GET /api/v1/robots HTTP/1.1\r\nOrigin: http://evil.example",
        b"",
    )
    .await;
    assert_eq!(r.header("access-control-allow-origin"), None, "{r:?}");
    assert!(server.stop().await.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_this_machines_names_reach_the_daemon() {
    let server = serve(
        "[server]\nallowed_hosts = [\"lab-pc\"]\n",
        &["--no-foxglove"],
    )
    .await;
    let a = server.addr.clone();
    wait_link_up(&a).await;
    // A rebound name: the page's own origin, so no Origin check would catch it.
    let rebound = "Host: evil.example:8080\r\nOrigin: http://evil.example:8080";
    let d = raw(
        &a,
        &format!("GET /api/v1/robots HTTP/1.1\r\n{rebound}"),
        b"",
    )
    .await
    .problem(421);
    assert!(d.contains("allowed_hosts"), "{d}");
    raw(
        &a,
        &format!("POST /api/v1/robots/sim-1/start HTTP/1.1\r\n{rebound}"),
        b"",
    )
    .await
    .problem(421);
    raw(&a, &format!("GET / HTTP/1.1\r\n{rebound}"), b"")
        .await
        .problem(421);
    for host in [
        "localhost",
        "127.0.0.1",
        "[::1]:1234",
        "lab-pc:8080",
        "LAB-PC",
    ] {
        let r = raw(
            &a,
            &format!("GET /api/v1/robots HTTP/1.1\r\nHost: {host}"),
            b"",
        )
        .await;
        assert_eq!(r.status, 200, "{host}: {r:?}");
    }
    assert!(server.stop().await.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_view_refuses_web_pages_but_not_native_clients() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let server = serve("", &["--foxglove", "127.0.0.1:0"]).await;
    let ws = server.live.clone().expect("live view address");
    let connect = |origin: Option<&'static str>, host: Option<&'static str>| {
        let ws = ws.clone();
        async move {
            let mut req = ws.as_str().into_client_request().expect("request");
            let h = req.headers_mut();
            h.insert(
                "Sec-WebSocket-Protocol",
                "foxglove.sdk.v1".parse().expect("header"),
            );
            if let Some(o) = origin {
                h.insert("Origin", o.parse().expect("origin"));
            }
            if let Some(host) = host {
                h.insert("Host", host.parse().expect("host"));
            }
            tokio_tungstenite::connect_async(req).await.map(|_| ())
        }
    };
    for origin in ["http://evil.example", "null", "https://evil.example"] {
        match connect(Some(origin), None).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
                assert_eq!(resp.status(), 403, "{origin}")
            }
            other => panic!("{origin}: {other:?}"),
        }
    }
    assert!(
        connect(Some("http://evil.example:8765"), Some("evil.example:8765"))
            .await
            .is_err(),
        "a rebound name is refused"
    );
    for origin in [None, Some("file://"), Some("app://foxglove")] {
        connect(origin, None)
            .await
            .unwrap_or_else(|e| panic!("{origin:?} is a native client: {e}"));
    }
    assert!(server.stop().await.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_token_is_refused_and_the_scheme_is_case_insensitive() {
    let run = Command::new(hilare_tests::hilare_bin())
        .args(["serve", "--listen", "0.0.0.0:0", "--no-foxglove"])
        .env("HILARE_TOKEN", "x")
        .stdout(Stdio::null())
        .kill_on_drop(true)
        .output();
    let out = tokio::time::timeout(Duration::from_secs(20), run)
        .await
        .expect("refuses at once instead of serving")
        .expect("runs");
    assert!(!out.status.success(), "a one-letter token on 0.0.0.0");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("HILARE_TOKEN is shorter than 16"), "{err}");

    let token = "s3cret-token-for-tests-only";
    let dir = tempfile::tempdir().expect("tempdir");
    let mut child = Command::new(hilare_tests::hilare_bin())
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--no-foxglove",
            "--log-dir",
        ])
        .arg(dir.path())
        .env("HILARE_TOKEN", token)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("starts");
    let mut lines = BufReader::new(child.stdout.take().expect("piped")).lines();
    let addr = loop {
        let l = lines.next_line().await.expect("stdout").expect("line");
        if let Some(a) = l.strip_prefix("listening on http://") {
            break a.trim().to_string();
        }
    };
    for scheme in ["Bearer", "bearer", "BEARER"] {
        let r = raw(
            &addr,
            &format!("GET /api/v1/robots HTTP/1.1\r\nAuthorization: {scheme} {token}"),
            b"",
        )
        .await;
        assert_eq!(r.status, 200, "{scheme}: {r:?}");
    }
    raw(
        &addr,
        "GET /api/v1/robots HTTP/1.1\r\nAuthorization: Basic abc",
        b"",
    )
    .await
    .problem(401);
    let _ = child.start_kill();
}

/// Reads from `s` until the server closes it; how long that took.
async fn closed_within(s: &mut TcpStream, limit: Duration) -> Duration {
    let start = Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(limit, s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return start.elapsed(),
            Ok(Ok(_)) => {}
            Err(_) => panic!("the server kept the connection open for {limit:?}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_idle_clients_are_cut_off_and_the_cap_holds() {
    let server = serve(
        "[server]\nheader_timeout_s = 1\nbody_timeout_s = 1\nsend_timeout_s = 2\nmax_connections = 8\n",
        &["--no-foxglove"],
    )
    .await;
    let a = server.addr.clone();
    wait_link_up(&a).await;
    // Partial headers; an idle socket, before and after a request; a partial
    // body. Each on its own connection, all at once: every one is cut off
    // after its own timeout, whatever the others do. With four more idle
    // ones they fill the cap of 8.
    let mut partial_headers = TcpStream::connect(&a).await.expect("connect");
    partial_headers
        .write_all(b"GET /api/v1/robots HTTP/1.1\r\nHost: x")
        .await
        .expect("write");
    let mut idle_after_request = TcpStream::connect(&a).await.expect("connect");
    idle_after_request
        .write_all(format!("GET /healthz HTTP/1.1\r\nHost: {a}\r\n\r\n").as_bytes())
        .await
        .expect("write");
    let mut partial_body = TcpStream::connect(&a).await.expect("connect");
    partial_body.write_all(
        format!("PUT /api/v1/robots/sim-1/pose HTTP/1.1\r\nHost: {a}\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n{{\"x_mm\"")
            .as_bytes(),
    )
    .await
    .expect("write");
    let mut idle = Vec::new();
    for _ in 0..5 {
        idle.push(TcpStream::connect(&a).await.expect("connect"));
    }
    // More connections than the cap: the one over it is told so at once (the
    // server accepts in order, so the eight above hold the slots).
    let over = raw(&a, "GET /api/v1/robots HTTP/1.1", b"").await;
    assert!(over.problem(503).contains("max_connections"));
    let limit = Duration::from_secs(15);
    let headers = async { closed_within(&mut partial_headers, limit).await };
    let after_request = async { closed_within(&mut idle_after_request, limit).await };
    // A partial body gets a 408 problem, then the connection is closed.
    let body = async {
        let mut out = Vec::new();
        tokio::time::timeout(limit, partial_body.read_to_end(&mut out))
            .await
            .expect("closed in time")
            .expect("read");
        let d = parse_http_answer(&out).problem(408);
        assert!(d.contains("did not arrive"), "{d}");
    };
    let idle_ones = async {
        for s in &mut idle {
            closed_within(s, limit).await;
        }
    };
    tokio::join!(headers, after_request, body, idle_ones);
    // Once they have timed out, the API answers again.
    let r = raw(&a, "GET /api/v1/robots HTTP/1.1", b"").await;
    assert_eq!(r.status, 200, "{r:?}");

    assert!(server.stop().await.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_event_stream_nobody_reads_is_ended() {
    // No figure depends on the robot's clock here: at 4x the test's scale its
    // telemetry fills the socket buffers 4x sooner.
    let server = serve_at(
        4.0 * hilare_tests::time_scale(),
        "[server]\nsend_timeout_s = 0.5\n",
        &["--no-foxglove"],
    )
    .await;
    let a = server.addr.clone();
    wait_link_up(&a).await;
    // An event stream nobody reads is ended, and its slot freed.
    let sock = tokio::net::TcpSocket::new_v4().expect("socket");
    sock.set_recv_buffer_size(4096).expect("small buffer");
    let mut s = sock
        .connect(a.parse().expect("addr"))
        .await
        .expect("connect");
    s.write_all(
        format!("GET /api/v1/robots/sim-1/telemetry HTTP/1.1\r\nHost: {a}\r\n\r\n").as_bytes(),
    )
    .await
    .expect("write");
    // Not reading at all: a write fails once the server has closed its end.
    let stalled = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let probe = raw(&a, "GET /api/v1/robots/sim-1 HTTP/1.1", b"").await;
        assert_eq!(probe.status, 200, "the daemon still answers others");
        if s.write_all(b"\r\n").await.is_err() {
            break;
        }
        assert!(
            stalled.elapsed() < Duration::from_secs(90),
            "an unread event stream is still open after {:?}",
            stalled.elapsed()
        );
    }
    // What was left for it is no more than the socket buffers held.
    let mut left = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(5), s.read_to_end(&mut left)).await;
    assert!(left.len() < 8 << 20, "{} bytes queued", left.len());
    assert!(server.stop().await.success());
}
