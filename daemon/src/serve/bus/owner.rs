//! The owner's side: what this daemon puts on the bus for each robot it
//! drives, and how it answers the queries for them.
//!
//! A query is answered by this daemon's own HTTP API (the same handlers, the
//! same checks, the same problems), so a command sent over the bus behaves
//! exactly as one sent over HTTP to the owner. It carries the caller's
//! authority, not this daemon's: the query's attachment is the caller's
//! `Authorization` header (a gateway passes on its client's), so where this
//! daemon has an HTTP token, a bus member without it can read what the bus
//! publishes (robot views, streams) but drive nothing and fetch no log.

use std::sync::{Arc, Weak};
use std::time::Duration;

use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use serde_json::Value;
use tokio::sync::broadcast::error::RecvError;
use tower::ServiceExt;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::Query;

use super::{keys, zerr, Bus};
use crate::serve::api::{self, AppState};
use crate::serve::fleet::{FleetRobot, StreamEvent};

/// Marks a request the bus made of this daemon's own API: it is never forwarded again.
pub const FROM_BUS: &str = "x-hilare-bus";

/// How often each robot's view is put even when nothing happened (for late joiners).
const STATE_EVERY: Duration = Duration::from_secs(1);

/// Largest answer put in one reply: a run's figure, a plan, a list.
const REPLY_LIMIT: usize = 16 * 1024 * 1024;

/// Largest chunk of a log file one query returns.
pub const LOG_CHUNK: u64 = 1024 * 1024;

impl Bus {
    /// Publishes this daemon's robots and answers their queries (and its logs').
    pub async fn serve_local(self: &Arc<Self>, state: &Arc<AppState>) -> anyhow::Result<()> {
        for robot in state.fleet.robots.values() {
            let id = robot.config.id.clone();
            let q = self
                .session
                .declare_queryable(keys::robot_all(&id))
                .await
                .map_err(zerr("cannot declare a queryable"))?;
            let weak = Arc::downgrade(state);
            let bus = Arc::downgrade(self);
            self.spawn(async move {
                while let Ok(query) = q.recv_async().await {
                    let (weak, bus) = (weak.clone(), bus.clone());
                    tokio::spawn(async move {
                        if let (Some(state), Some(bus)) = (weak.upgrade(), bus.upgrade()) {
                            answer(&bus, &state, query).await;
                        }
                    });
                }
            });
            self.spawn(publish(self.clone(), robot.clone()));
            self.declare_alive(keys::alive(&id, &self.host, &self.zid))
                .await?;
        }
        let logs = self
            .session
            .declare_queryable(format!("{}/**", keys::logs(&self.host)))
            .await
            .map_err(zerr("cannot declare the logs queryable"))?;
        let weak: Weak<AppState> = Arc::downgrade(state);
        let host = self.host.clone();
        self.spawn(async move {
            while let Ok(query) = logs.recv_async().await {
                let (weak, host) = (weak.clone(), host.clone());
                tokio::spawn(async move {
                    if let Some(state) = weak.upgrade() {
                        answer_logs(&host, &state, query).await;
                    }
                });
            }
        });
        Ok(())
    }

    /// The robot's view as put on the bus: the API's, with the daemon that drives it.
    pub fn view_json(&self, robot: &FleetRobot) -> Value {
        let mut v = json_value(&robot.view());
        if let Value::Object(m) = &mut v {
            m.insert("host".into(), Value::String(self.host.clone()));
            m.insert(
                "clash_with".into(),
                serde_json::json!(self.clash_with(&robot.config.id, &self.host)),
            );
        }
        v
    }
}

/// `t` as JSON, as its own encoding writes it: through the text, since
/// `serde_json::to_value` widens an `f32` (0.0247 would become 0.024700000882148743,
/// unlike the owner's own API).
fn json_value(t: &impl serde::Serialize) -> Value {
    serde_json::to_vec(t)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(Value::Null)
}

/// Puts one robot's stream, plan, runs and view on the bus until it ends.
async fn publish(bus: Arc<Bus>, robot: Arc<FleetRobot>) {
    let id = robot.config.id.clone();
    let s = &bus.session;
    // Telemetry that cannot go out in time is dropped, newest wins; events are not.
    let telemetry = s
        .declare_publisher(keys::telemetry(&id))
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .await;
    let events = s
        .declare_publisher(keys::events(&id))
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(CongestionControl::Block)
        .await;
    let (Ok(telemetry), Ok(events)) = (telemetry, events) else {
        tracing::warn!(robot = %id, "cannot publish the robot on the bus");
        return;
    };
    let (_, mut rx) = robot.subscribe(None);
    let mut tick = tokio::time::interval(STATE_EVERY);
    loop {
        tokio::select! {
            r = rx.recv() => match r {
                Ok(p) => {
                    // Shared with the SSE streams, not encoded again.
                    let bytes = p.json.clone();
                    let sse_id = p.id.to_string();
                    if matches!(p.event, StreamEvent::Telemetry(_)) {
                        let _ = telemetry.put(bytes).attachment(sse_id).await;
                        continue;
                    }
                    let _ = events.put(bytes).attachment(sse_id).await;
                    match &p.event {
                        StreamEvent::Plan(v) => put_json(s, keys::plan(&id), v).await,
                        StreamEvent::Run(v) => put_json(s, keys::run(&id, v.run_id), v).await,
                        _ => {}
                    }
                    put_json(s, keys::state(&id), &bus.view_json(&robot)).await;
                }
                Err(RecvError::Lagged(_)) => continue,
                Err(RecvError::Closed) => break,
            },
            _ = tick.tick() => put_json(s, keys::state(&id), &bus.view_json(&robot)).await,
        }
    }
}

async fn put_json(s: &zenoh::Session, key: String, v: &impl serde::Serialize) {
    if let Ok(bytes) = serde_json::to_vec(v) {
        let _ = s.put(key, bytes).encoding(Encoding::APPLICATION_JSON).await;
    }
}

/// Answers `query` under `key` with `v` as JSON and status 200 (nothing if `v` cannot be encoded).
async fn reply_json(query: &Query, key: zenoh::key_expr::KeyExpr<'_>, v: &impl serde::Serialize) {
    if let Ok(bytes) = serde_json::to_vec(v) {
        let _ = query
            .reply(key, bytes)
            .encoding(Encoding::APPLICATION_JSON)
            .attachment("200")
            .await;
    }
}

/// Answers one query on `hilare/ROBOT/**` by this daemon's own API.
async fn answer(bus: &Bus, state: &Arc<AppState>, query: Query) {
    let ke = query.key_expr().clone();
    if ke.is_wild() {
        // `hilare/*/state`, `hilare/**`: each robot answers with its view.
        for robot in state.fleet.robots.values() {
            let key = keys::state(&robot.config.id);
            let Ok(k) = zenoh::key_expr::KeyExpr::new(key.as_str()) else {
                continue;
            };
            if ke.intersects(&k) {
                reply_json(&query, k, &bus.view_json(robot)).await;
            }
        }
        return;
    }
    let Some((id, sub)) = keys::split(ke.as_str()) else {
        return;
    };
    let Some(robot) = state.fleet.get(id) else {
        return;
    };
    if sub == "state" {
        reply_json(&query, ke.clone(), &bus.view_json(robot)).await;
        return;
    }
    if sub == "telemetry" {
        match robot.view().telemetry {
            Some(t) => reply_json(&query, ke.clone(), &StreamEvent::Telemetry(t)).await,
            None => reply_problem(&query, StatusCode::NOT_FOUND, "no telemetry yet").await,
        }
        return;
    }
    if sub == "events" {
        // `hilare/ROBOT/events?after=N`: what a client that saw event N missed,
        // as the owner's own SSE replays it for `Last-Event-ID: N`.
        let after = query
            .parameters()
            .get("after")
            .and_then(|v| v.trim().parse::<u64>().ok())
            .unwrap_or(0);
        let missed: Vec<Value> = robot
            .subscribe(Some(after))
            .0
            .into_iter()
            .map(|p| {
                let event = serde_json::from_slice(&p.json).unwrap_or(Value::Null);
                serde_json::json!({"id": p.id, "event": event})
            })
            .collect();
        reply_json(&query, ke.clone(), &missed).await;
        return;
    }
    let Some((method, path)) = keys::key_to_http(sub) else {
        reply_problem(
            &query,
            StatusCode::NOT_FOUND,
            &format!("no query {sub:?}; see docs/fleet.md for the key layout"),
        )
        .await;
        return;
    };
    let uri = if path.is_empty() {
        format!("/api/v1/robots/{id}")
    } else {
        format!("/api/v1/robots/{id}/{path}")
    };
    let body = query
        .payload()
        .map(|p| p.to_bytes().into_owned())
        .unwrap_or_default();
    let method = match method {
        keys::Method::Get => "GET",
        keys::Method::Put => "PUT",
        keys::Method::Post => "POST",
    };
    let auth = authorization(&query);
    let (status, ct, bytes) = match call_api(state, method, &uri, body, auth.as_deref()).await {
        Ok(r) => r,
        Err(e) => {
            reply_problem(&query, StatusCode::INTERNAL_SERVER_ERROR, &e).await;
            return;
        }
    };
    if status.is_success() {
        let _ = query
            .reply(ke.clone(), bytes)
            .encoding(Encoding::from(ct))
            .attachment(status.as_u16().to_string())
            .await;
    } else {
        let _ = query.reply_err(bytes).encoding(Encoding::from(ct)).await;
    }
}

/// The caller's `Authorization` header a query carries as its attachment, if any.
pub fn authorization(query: &Query) -> Option<String> {
    query
        .attachment()
        .and_then(|a| a.try_to_string().ok())
        .map(|a| a.into_owned())
}

/// Runs one request through this daemon's own API with the caller's
/// `Authorization` (none: the request has none); (status, content type, body).
pub async fn call_api(
    state: &Arc<AppState>,
    method: &str,
    uri: &str,
    body: Vec<u8>,
    auth: Option<&str>,
) -> Result<(StatusCode, String, Vec<u8>), String> {
    let mut req = Request::builder()
        .method(method)
        .uri(uri)
        .header(FROM_BUS, "1");
    if !body.is_empty() {
        req = req.header(header::CONTENT_TYPE, "application/json");
    }
    if let Some(a) = auth {
        req = req.header(header::AUTHORIZATION, a);
    }
    let req = req.body(Body::from(body)).map_err(|e| e.to_string())?;
    let resp = api::router(state.clone())
        .oneshot(req)
        .await
        .map_err(|e| e.to_string())?;
    let status = resp.status();
    let ct = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("application/octet-stream")
        .to_string();
    let bytes = axum::body::to_bytes(resp.into_body(), REPLY_LIMIT)
        .await
        .map_err(|e| format!("the answer is too large for the bus: {e}"))?;
    Ok((status, ct, bytes.to_vec()))
}

/// Replies with a problem+json error.
pub async fn reply_problem(query: &Query, status: StatusCode, detail: &str) {
    let body = serde_json::json!({
        "type": "about:blank",
        "title": status.canonical_reason().unwrap_or("Error"),
        "status": status.as_u16(),
        "detail": detail,
    });
    let _ = query
        .reply_err(body.to_string())
        .encoding(Encoding::from("application/problem+json"))
        .await;
}

/// Answers `hilare/@hosts/HOST/logs` (the list) and `…/logs/NAME?offset=N` (a chunk).
async fn answer_logs(host: &str, state: &Arc<AppState>, query: Query) {
    let ke = query.key_expr().clone();
    let list_key = keys::logs(host);
    let is_list = ke.as_str() == list_key || ke.is_wild();
    let chunk_prefix = format!("{list_key}/");
    let name = if is_list {
        ""
    } else {
        match ke.as_str().strip_prefix(&chunk_prefix) {
            Some(n) => n,
            None => return,
        }
    };
    if !api::authorized(state, authorization(&query).as_deref()) {
        reply_problem(
            &query,
            StatusCode::UNAUTHORIZED,
            "this daemon needs a bearer token: send Authorization: Bearer <token> as the query's attachment",
        )
        .await;
        return;
    }
    if is_list {
        // This daemon's own files only: the list a caller gets merges every daemon's.
        match api::local_log_files(&state.log_dir).await {
            Ok(files) => {
                if let (Ok(k), Ok(bytes)) = (
                    zenoh::key_expr::KeyExpr::new(list_key),
                    serde_json::to_vec(&files),
                ) {
                    let _ = query
                        .reply(k, bytes)
                        .encoding(Encoding::APPLICATION_JSON)
                        .attachment("200")
                        .await;
                }
            }
            Err(e) => reply_problem(&query, e.status(), e.detail()).await,
        }
        return;
    }
    if !api::log_name_ok(name) {
        reply_problem(
            &query,
            StatusCode::BAD_REQUEST,
            &format!("{name:?} is not a log file name"),
        )
        .await;
        return;
    }
    let offset: u64 = query
        .parameters()
        .get("offset")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    // The later chunks of a snapshot come from that snapshot, never a new one: the file
    // being written changes between two queries.
    let kept = match query.parameters().get("snapshot") {
        Some(id) => match id.parse().ok().and_then(|id| SNAPSHOTS.get(id, name)) {
            Some(k) => k,
            None => {
                reply_problem(
                    &query,
                    StatusCode::NOT_FOUND,
                    &format!(
                        "snapshot {id} of {name} on {host} is gone (each is kept {} s after its last chunk was asked for); download the file again",
                        SNAPSHOT_IDLE.as_secs()
                    ),
                )
                .await;
                return;
            }
        },
        None => match api::open_log(&state.log_dir, name).await {
            Ok(log) => match log.snapshot_messages {
                None => Kept {
                    id: None,
                    file: Arc::new(log.file),
                    bytes: log.bytes,
                    messages: 0,
                },
                Some(messages) => match SNAPSHOTS.keep(name, log.file, log.bytes, messages) {
                    Ok(k) => k,
                    Err(e) => return reply_problem(&query, e.status(), e.detail()).await,
                },
            },
            Err(e) => return reply_problem(&query, e.status(), e.detail()).await,
        },
    };
    let file = kept.file.clone();
    let bytes = kept.bytes;
    let chunk = tokio::task::spawn_blocking(move || read_chunk(&file, bytes, offset)).await;
    match chunk {
        Ok(Ok(data)) => {
            if let Some(id) = kept.id {
                if offset + data.len() as u64 >= bytes {
                    // Its last chunk is sent: the room it takes goes back at once.
                    SNAPSHOTS.drop_one(id);
                }
            }
            let _ = query
                .reply(ke.clone(), data)
                .encoding(Encoding::APPLICATION_OCTET_STREAM)
                .attachment(kept.attachment())
                .await;
        }
        Ok(Err(e)) => {
            reply_problem(&query, StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()).await
        }
        Err(e) => reply_problem(&query, StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()).await,
    }
}

/// How long a snapshot of a log being written is kept after its last chunk was asked for.
pub const SNAPSHOT_IDLE: Duration = Duration::from_secs(60);

/// Most snapshots kept at once: each takes the room of its file in the temporary directory.
const SNAPSHOTS_KEPT: usize = 8;

/// The snapshots of logs being written that a gateway is fetching, chunk by chunk.
static SNAPSHOTS: std::sync::LazyLock<Snapshots> = std::sync::LazyLock::new(Snapshots::default);

#[derive(Default)]
struct Snapshots {
    kept: std::sync::Mutex<std::collections::HashMap<u64, (String, Kept, std::time::Instant)>>,
    next: std::sync::atomic::AtomicU64,
}

/// A file a log query reads from: the log itself, or a snapshot of it.
#[derive(Clone)]
struct Kept {
    /// The snapshot's id; `None` for a finished file, read as it is.
    id: Option<u64>,
    file: Arc<std::fs::File>,
    bytes: u64,
    messages: u64,
}

impl Kept {
    /// The reply's attachment: the size, and for a snapshot its id and message count.
    fn attachment(&self) -> String {
        match self.id {
            None => self.bytes.to_string(),
            Some(id) => format!("{};snapshot={id};messages={}", self.bytes, self.messages),
        }
    }
}

impl Snapshots {
    /// Keeps a new snapshot of `name`, or says the daemon holds too many.
    fn keep(
        &self,
        name: &str,
        file: std::fs::File,
        bytes: u64,
        messages: u64,
    ) -> Result<Kept, api::ApiError> {
        let id = self.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let kept = Kept {
            id: Some(id),
            file: Arc::new(file),
            bytes,
            messages,
        };
        let mut map = self.kept.lock().unwrap_or_else(|p| p.into_inner());
        map.retain(|_, (_, _, used)| used.elapsed() < SNAPSHOT_IDLE);
        if map.len() >= SNAPSHOTS_KEPT {
            return Err(api::ApiError::busy(
                format!("{SNAPSHOTS_KEPT} snapshots of logs being written are being fetched from this daemon; try again in 5 s"),
                5,
            ));
        }
        map.insert(
            id,
            (name.to_string(), kept.clone(), std::time::Instant::now()),
        );
        Ok(kept)
    }

    /// Snapshot `id`, if it is of `name` and still kept.
    fn get(&self, id: u64, name: &str) -> Option<Kept> {
        let mut map = self.kept.lock().unwrap_or_else(|p| p.into_inner());
        map.retain(|_, (_, _, used)| used.elapsed() < SNAPSHOT_IDLE);
        let (of, kept, used) = map.get_mut(&id)?;
        if of != name {
            return None;
        }
        *used = std::time::Instant::now();
        Some(kept.clone())
    }

    fn drop_one(&self, id: u64) {
        self.kept
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&id);
    }
}

/// Up to [`LOG_CHUNK`] bytes of `file` (of `bytes` bytes) from `offset`.
fn read_chunk(file: &std::fs::File, bytes: u64, offset: u64) -> std::io::Result<Vec<u8>> {
    use std::os::unix::fs::FileExt;
    let len = bytes.saturating_sub(offset).min(LOG_CHUNK) as usize;
    let mut buf = vec![0u8; len];
    let mut done = 0;
    while done < len {
        // Positioned reads: one snapshot is read by several queries at once.
        match file.read_at(&mut buf[done..], offset + done as u64)? {
            0 => break,
            n => done += n,
        }
    }
    buf.truncate(done);
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn scratch_file(bytes: &[u8]) -> std::fs::File {
        let mut f = tempfile::tempfile().expect("tempfile");
        f.write_all(bytes).expect("write");
        f
    }

    #[test]
    fn a_snapshot_is_read_whole_in_chunks_by_its_id_and_let_go_after_its_last() {
        let data: Vec<u8> = (0..(2 * LOG_CHUNK + 123))
            .map(|i| (i % 251) as u8)
            .collect();
        let store = Snapshots::default();
        let kept = store
            .keep("a.mcap", scratch_file(&data), data.len() as u64, 7)
            .expect("kept");
        let id = kept.id.expect("a snapshot has an id");
        assert_eq!(
            kept.attachment(),
            format!("{};snapshot={id};messages=7", data.len())
        );
        assert!(store.get(id, "b.mcap").is_none(), "another file's id");
        let mut got = Vec::new();
        while (got.len() as u64) < kept.bytes {
            let k = store.get(id, "a.mcap").expect("still kept");
            let chunk = read_chunk(&k.file, k.bytes, got.len() as u64).expect("reads");
            assert!(!chunk.is_empty() && chunk.len() as u64 <= LOG_CHUNK);
            got.extend_from_slice(&chunk);
        }
        assert_eq!(got, data);
        store.drop_one(id);
        assert!(store.get(id, "a.mcap").is_none());
    }

    #[test]
    fn beyond_its_share_of_snapshots_a_daemon_says_it_is_busy() {
        let store = Snapshots::default();
        for _ in 0..SNAPSHOTS_KEPT {
            store
                .keep("a.mcap", scratch_file(b"x"), 1, 0)
                .expect("room");
        }
        let e = store
            .keep("a.mcap", scratch_file(b"x"), 1, 0)
            .err()
            .expect("full");
        assert_eq!(e.status(), StatusCode::SERVICE_UNAVAILABLE);
    }
}
