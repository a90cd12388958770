//! The gateway's side: the HTTP API's seam for robots this daemon does not drive.
//!
//! One middleware in front of the robot routes ([`route`]): a request for a
//! local robot goes on to the handlers untouched; one for a robot another
//! daemon drives is forwarded over the bus (the SSE stream is rebuilt from
//! the bus's samples); one for a robot whose daemon left answers 503, a clash
//! 409, a daemon that does not answer in time 504. The robot and log lists ask
//! [`Forwarder`] (the API's `Remote`) for the fleet's entries. The handlers
//! themselves know nothing of the bus.

use std::collections::{BTreeMap, BTreeSet};
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde_json::Value;
use tokio_stream::wrappers::{BroadcastStream, WatchStream};
use tokio_stream::StreamExt;
use zenoh::query::{ConsolidationMode, QueryTarget};

use super::owner::{FROM_BUS, LOG_CHUNK};
use super::{keys, Bus, Claim, Location, RemoteEvent};
use crate::serve::api::{AppState, FleetLogFile, LogFile};
use crate::serve::problem::{ApiError, BODY_LIMIT};

/// Longest the log list waits for the other daemons' lists.
const LOG_LIST_TIMEOUT: Duration = Duration::from_secs(2);

/// Reads are answered at once by the owner; only commands may wait on a robot.
const READ_TIMEOUT: Duration = Duration::from_secs(5);

/// The API's remote seam: with a bus, robots and logs of the other daemons;
/// without one, this daemon's lists still name it as their `host`.
pub struct Forwarder {
    /// The bus, when the daemon is on one.
    pub bus: Option<Arc<Bus>>,
}

impl crate::serve::api::Remote for Forwarder {
    fn route(
        &self,
        s: Arc<AppState>,
        req: Request,
        next: Next,
    ) -> futures_util::future::BoxFuture<'static, Response> {
        Box::pin(route(s, self.bus.clone(), req, next))
    }

    fn host(&self) -> String {
        self.bus
            .as_ref()
            .map_or_else(super::config::default_name, |b| b.host.clone())
    }

    fn clash_with(&self, id: &str) -> Vec<String> {
        self.bus
            .as_ref()
            .map(|b| b.clash_with(id, &b.host))
            .unwrap_or_default()
    }

    fn remote_robots(&self) -> Vec<Value> {
        self.bus
            .as_ref()
            .map(|b| b.remote_entries())
            .unwrap_or_default()
    }

    fn remote_logs(
        &self,
        auth: Option<String>,
    ) -> futures_util::future::BoxFuture<'static, Vec<FleetLogFile>> {
        let bus = self.bus.clone();
        Box::pin(async move {
            match bus {
                Some(b) => remote_logs(&b, auth.as_deref()).await,
                None => Vec::new(),
            }
        })
    }
}

/// Local requests go on, remote ones over the bus.
async fn route(s: Arc<AppState>, bus: Option<Arc<Bus>>, req: Request, next: Next) -> Response {
    // What the bus itself asks of this daemon is never forwarded again.
    if req.headers().contains_key(FROM_BUS) {
        return next.run(req).await;
    }
    let path = req.uri().path().to_string();
    let is_get = req.method() == Method::GET;
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(String::from);
    let Some(bus) = bus else {
        return next.run(req).await;
    };
    if is_get {
        if let Some(name) = path.strip_prefix("/api/v1/logs/") {
            if let Some(host) = query_param(req.uri().query(), "host") {
                if host != bus.host {
                    return fetch_log(bus, host, name.to_string(), auth).await;
                }
            }
        }
    }
    let Some(rest) = path.strip_prefix("/api/v1/robots/") else {
        return next.run(req).await;
    };
    let (id, sub) = rest.split_once('/').unwrap_or((rest, ""));
    let (id, sub) = (id.to_string(), sub.to_string());
    // A Stop goes to every daemon that claims the id, whatever else is the case.
    if req.method() == Method::POST && sub == "stop" {
        let claims = bus.claims(&id);
        if !claims.is_empty() {
            let local = match bus.locate(&id) {
                Location::Local => Some(next.run(req).await),
                _ => None,
            };
            return stop_claimants(&bus, &id, &claims, auth.as_deref(), local).await;
        }
    }
    match bus.locate(&id) {
        Location::Local | Location::Unknown => next.run(req).await,
        Location::Gone(host) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("robot {id} is driven by daemon {host}, which has left the bus; try again when it is back"),
        )
        .into_response(),
        Location::Clash(hosts) => ApiError::new(
            StatusCode::CONFLICT,
            format!(
                "robot id {id:?} is driven by several daemons ({}); it must be unique in the fleet: rename all but one",
                hosts.join(", ")
            ),
        )
        .into_response(),
        Location::Remote(host) => {
            if is_get && sub == "telemetry" {
                let after = req
                    .headers()
                    .get("last-event-id")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.trim().parse::<u64>().ok());
                return remote_sse(&s, &bus, &id, after).await;
            }
            forward(&bus, &host, &id, &sub, req).await
        }
    }
}

fn query_param(q: Option<&str>, name: &str) -> Option<String> {
    q?.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=')?;
        (k == name).then(|| v.to_string())
    })
}

/// The MCAP files of every other daemon that answers in time, each counted
/// only from a daemon of the name it is filed under.
async fn remote_logs(bus: &Bus, auth: Option<&str>) -> Vec<FleetLogFile> {
    let mut files = Vec::new();
    let mut get = bus
        .session
        .get(keys::ALL_LOGS)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(LOG_LIST_TIMEOUT);
    if let Some(a) = auth {
        get = get.attachment(a.to_string());
    }
    let Ok(replies) = get.await else {
        return files;
    };
    while let Ok(reply) = replies.recv_async().await {
        let replier = replier(&reply);
        let Ok(sample) = reply.result() else { continue };
        let key = sample.key_expr().as_str();
        let Some(host) = key
            .strip_prefix("hilare/@hosts/")
            .and_then(|k| k.strip_suffix("/logs"))
        else {
            continue;
        };
        if host == bus.host {
            continue;
        }
        if !replier
            .as_ref()
            .is_some_and(|z| bus.daemon_zids(host).contains(z))
        {
            tracing::warn!(
                host,
                replier,
                "a log list came from a peer that is not the daemon it names; ignored"
            );
            continue;
        }
        if let Ok(theirs) = serde_json::from_slice::<Vec<LogFile>>(&sample.payload().to_bytes()) {
            files.extend(theirs.into_iter().map(|f| f.held_by(host)));
        }
    }
    files
}

/// Streams a log file from the daemon that holds it, chunk by chunk.
async fn fetch_log(bus: Arc<Bus>, host: String, name: String, auth: Option<String>) -> Response {
    let from = bus.daemon_zids(&host);
    if from.is_empty() {
        return ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no daemon named {host:?} is on the bus; GET /api/v1/logs lists every daemon's files"),
        )
        .into_response();
    }
    let mut src = Source {
        key: keys::log_file(&host, &name),
        from,
        auth,
        snapshot: None,
    };
    // The first chunk decides the status: a missing file or daemon is an error, not a cut stream.
    let first = match log_chunk(&bus, &src, 0).await {
        Ok(c) => c,
        Err(e) => return e.into_response(),
    };
    let (bytes, of) = first;
    src.snapshot = of.snapshot;
    let size = of.bytes;
    let stream = chunks(bus, src, bytes, size);
    let disposition = format!("attachment; filename=\"{name}\"");
    let mut resp = (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        Body::from_stream(stream),
    )
        .into_response();
    if let Some(messages) = of.messages {
        // As the owner's own API marks it.
        let h = resp.headers_mut();
        if let Ok(v) = HeaderValue::from_str(&format!("messages={messages}")) {
            h.insert(crate::serve::api::LOG_SNAPSHOT_HEADER, v);
        }
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    resp
}

/// Where a log file's chunks come from: its key, the daemon's Zenoh ids, the caller's authority.
struct Source {
    key: String,
    from: BTreeSet<String>,
    auth: Option<String>,
    /// The owner's snapshot the chunks are read from, for a file still being written.
    snapshot: Option<u64>,
}

/// What a log chunk's reply says of the file it is from.
#[derive(Debug, PartialEq)]
struct ChunkOf {
    /// The file's size (the snapshot's, for a file still being written).
    bytes: u64,
    /// The owner's snapshot, for a file still being written.
    snapshot: Option<u64>,
    /// The messages in that snapshot.
    messages: Option<u64>,
}

impl ChunkOf {
    /// Reads a reply's attachment: `SIZE`, or `SIZE;snapshot=ID;messages=N`.
    fn parse(attachment: Option<&str>) -> Self {
        let mut parts = attachment.unwrap_or("").split(';');
        let bytes = parts.next().and_then(|b| b.parse().ok()).unwrap_or(0);
        let (mut snapshot, mut messages) = (None, None);
        for p in parts {
            match p.split_once('=') {
                Some(("snapshot", v)) => snapshot = v.parse().ok(),
                Some(("messages", v)) => messages = v.parse().ok(),
                _ => {}
            }
        }
        Self {
            bytes,
            snapshot,
            messages,
        }
    }
}

type ChunkState = (Option<Vec<u8>>, u64, Arc<Bus>, Source, u64);

/// The file's chunks: the first already fetched, then one query each until `size`.
fn chunks(
    bus: Arc<Bus>,
    src: Source,
    first: Vec<u8>,
    size: u64,
) -> impl tokio_stream::Stream<Item = Result<Vec<u8>, std::io::Error>> {
    let seed: ChunkState = (Some(first), 0, bus, src, size);
    futures_util::stream::unfold(seed, |(pending, offset, bus, src, size)| async move {
        let chunk = match pending {
            Some(c) => c,
            None if offset >= size => return None,
            None => match log_chunk(&bus, &src, offset).await {
                Ok((c, _)) => c,
                Err(_) => {
                    let e = std::io::Error::other("the daemon holding the file stopped answering");
                    return Some((Err(e), (None, u64::MAX, bus, src, 0)));
                }
            },
        };
        if chunk.is_empty() {
            return None;
        }
        let next = offset + chunk.len() as u64;
        Some((Ok(chunk), (None, next, bus, src, size)))
    })
}

async fn log_chunk(bus: &Bus, src: &Source, offset: u64) -> Result<(Vec<u8>, ChunkOf), ApiError> {
    let mut selector = format!("{}?offset={offset};len={LOG_CHUNK}", src.key);
    if let Some(id) = src.snapshot {
        selector.push_str(&format!(";snapshot={id}"));
    }
    let reply = ask(
        bus,
        Query {
            selector: &selector,
            body: Vec::new(),
            auth: src.auth.as_deref(),
            from: &src.from,
            timeout: READ_TIMEOUT,
        },
    )
    .await?;
    match reply {
        Ok((bytes, attachment)) => Ok((bytes, ChunkOf::parse(attachment.as_deref()))),
        Err(problem) => Err(problem),
    }
}

/// One query to the daemons whose Zenoh ids are `from`.
struct Query<'a> {
    selector: &'a str,
    body: Vec<u8>,
    /// The caller's `Authorization` header, carried as the query's attachment.
    auth: Option<&'a str>,
    from: &'a BTreeSet<String>,
    timeout: Duration,
}

/// The Zenoh id of the daemon that sent `reply`, as Zenoh says.
fn replier(reply: &zenoh::query::Reply) -> Option<String> {
    reply.replier_id().map(|id| id.zid().to_string())
}

/// Whether a reply is the daemon's own answer: a sample, or its problem+json;
/// not an error Zenoh made up on the way (its query "Timeout").
fn from_owner(reply: &zenoh::query::Reply) -> bool {
    match reply.result() {
        Ok(_) => true,
        Err(e) => serde_json::from_slice::<Value>(&e.payload().to_bytes())
            .is_ok_and(|p| p.get("status").is_some_and(Value::is_u64)),
    }
}

/// The owner's answer in a reply: Ok((payload, attachment)) or its problem.
fn answer_of(reply: &zenoh::query::Reply) -> Result<(Vec<u8>, Option<String>), ApiError> {
    match reply.result() {
        Ok(sample) => Ok((
            sample.payload().to_bytes().into_owned(),
            sample
                .attachment()
                .and_then(|a| a.try_to_string().ok().map(|s| s.into_owned())),
        )),
        Err(e) => {
            let bytes = e.payload().to_bytes();
            let problem: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
            let status = problem
                .get("status")
                .and_then(Value::as_u64)
                .and_then(|s| u16::try_from(s).ok())
                .and_then(|s| StatusCode::from_u16(s).ok())
                .unwrap_or(StatusCode::BAD_GATEWAY);
            let detail = problem
                .get("detail")
                .and_then(Value::as_str)
                .map(String::from)
                .unwrap_or_else(|| String::from_utf8_lossy(&bytes).into_owned());
            Err(ApiError::new(status, detail))
        }
    }
}

/// Sends a query to every queryable on its key and yields the replies of the daemons
/// in `q.from` only, as (Zenoh id, reply): anyone else's is not heard, however quick.
async fn ask_all(
    bus: &Bus,
    q: &Query<'_>,
) -> Result<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>, ApiError> {
    // Every queryable, not the best-matching one: a peer that declares one on
    // the owner's key must not be the only one asked.
    let mut get = bus
        .session
        .get(q.selector)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(q.timeout);
    if !q.body.is_empty() {
        get = get
            .payload(q.body.clone())
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON);
    }
    if let Some(a) = q.auth {
        get = get.attachment(a.to_string());
    }
    get.await.map_err(|e| {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("the bus refused the query: {e}"),
        )
    })
}

fn no_answer(q: &Query<'_>) -> ApiError {
    ApiError::new(
        StatusCode::GATEWAY_TIMEOUT,
        format!(
            "no answer on the bus to {} within {} s",
            q.selector,
            q.timeout.as_secs_f64()
        ),
    )
}

/// The first reply to a query from one of the daemons in `q.from`:
/// Ok((payload, attachment)) or that daemon's problem; Err when none answered in time.
async fn ask(
    bus: &Bus,
    q: Query<'_>,
) -> Result<Result<(Vec<u8>, Option<String>), ApiError>, ApiError> {
    let replies = ask_all(bus, &q).await?;
    let deadline = tokio::time::Instant::now() + q.timeout + Duration::from_secs(1);
    loop {
        // The query ends with no reply of the owner's: nobody answered in time.
        let Ok(Ok(reply)) = tokio::time::timeout_at(deadline, replies.recv_async()).await else {
            return Err(no_answer(&q));
        };
        match replier(&reply) {
            Some(z) if q.from.contains(&z) && from_owner(&reply) => return Ok(answer_of(&reply)),
            // Zenoh's own error reply ("Timeout"): it names no replier, or the owner's.
            None if reply.result().is_err() => return Err(no_answer(&q)),
            Some(z) if q.from.contains(&z) => return Err(no_answer(&q)),
            other => tracing::warn!(
                query = q.selector,
                replier = other,
                "a reply from a peer that does not own the robot; ignored"
            ),
        }
    }
}

/// Forwards one robot request to the daemon `host` that drives the robot, with its caller's authority.
async fn forward(bus: &Bus, host: &str, id: &str, sub: &str, req: Request) -> Response {
    let auth = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(String::from);
    let from: BTreeSet<String> = bus.claims(id).into_iter().map(|c| c.zid).collect();
    let method = match *req.method() {
        Method::GET => keys::Method::Get,
        Method::PUT => keys::Method::Put,
        Method::POST => keys::Method::Post,
        _ => {
            return ApiError::new(
                StatusCode::METHOD_NOT_ALLOWED,
                "this method is not allowed here",
            )
            .into_response()
        }
    };
    let Some(suffix) = keys::http_to_key(method, sub) else {
        return ApiError::new(
            StatusCode::NOT_FOUND,
            "no such endpoint; see GET /api/v1/openapi.json",
        )
        .into_response();
    };
    if method != keys::Method::Get {
        let json = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|ct| ct.starts_with("application/json"));
        let has_body = req
            .headers()
            .get(header::CONTENT_LENGTH)
            .is_some_and(|v| v != "0");
        if has_body && !json {
            return ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "send the body as JSON with Content-Type: application/json",
            )
            .into_response();
        }
    }
    let body = match axum::body::to_bytes(req.into_body(), BODY_LIMIT).await {
        Ok(b) => b.to_vec(),
        Err(_) => {
            return ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("the request body is larger than {BODY_LIMIT} bytes"),
            )
            .into_response()
        }
    };
    let timeout = if method == keys::Method::Get {
        READ_TIMEOUT
    } else {
        bus.query_timeout
    };
    let key = format!("{}/{id}/{suffix}", keys::ROOT);
    let q = Query {
        selector: &key,
        body,
        auth: auth.as_deref(),
        from: &from,
        timeout,
    };
    match ask(bus, q).await {
        Ok(Ok((bytes, attachment))) => {
            let status = attachment
                .and_then(|a| a.parse::<u16>().ok())
                .and_then(|s| StatusCode::from_u16(s).ok())
                .unwrap_or(StatusCode::OK);
            let ct = if suffix.ends_with(".svg") {
                "image/svg+xml"
            } else {
                "application/json"
            };
            let mut resp = (status, bytes).into_response();
            resp.headers_mut()
                .insert(header::CONTENT_TYPE, HeaderValue::from_static(ct));
            resp
        }
        Ok(Err(problem)) => problem.into_response(),
        Err(timeout) => match bus.locate(id) {
            Location::Gone(h) => ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                format!("robot {id} is driven by daemon {h}, which has left the bus"),
            )
            .into_response(),
            _ => {
                tracing::warn!(
                    robot = id,
                    host,
                    "a forwarded request got no answer in time"
                );
                timeout.into_response()
            }
        },
    }
}

/// How long a Stop waits for the other claimants of an id once one has confirmed it.
const STOP_GRACE: Duration = Duration::from_secs(1);

/// How long a Stop's confirmation waits for the owner's state to show the robot not running.
const CONFIRM_WITHIN: Duration = Duration::from_secs(2);

/// What one daemon did with a Stop.
enum StopOutcome {
    /// It answered, and its own state shows the robot not running.
    Stopped,
    /// It answered with a problem.
    Refused(ApiError),
    /// It answered, but its state still shows the robot running.
    StillRunning,
}

/// Whether the daemon `zid`'s own view of robot `id` shows it not running, within [`CONFIRM_WITHIN`].
async fn confirmed_stopped(bus: &Bus, id: &str, zid: &str, auth: Option<&str>) -> bool {
    let from = BTreeSet::from([zid.to_string()]);
    let key = keys::state(id);
    let until = tokio::time::Instant::now() + CONFIRM_WITHIN;
    loop {
        let q = Query {
            selector: &key,
            body: Vec::new(),
            auth,
            from: &from,
            timeout: READ_TIMEOUT.min(CONFIRM_WITHIN),
        };
        if let Ok(Ok((bytes, _))) = ask(bus, q).await {
            let view: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
            // The robot's own view, not any JSON: a view without its plan is no confirmation.
            let plan = &view["plan"];
            if view["id"] == id
                && (plan.is_null() || plan["state"].as_str().is_some_and(|st| st != "running"))
            {
                return true;
            }
        }
        if tokio::time::Instant::now() >= until {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A Stop for robot `id` sent to every daemon that claims it (a clash never
/// refuses a Stop), each confirmed by that daemon's own state; `local` is
/// this daemon's own answer when it drives a robot of that id too.
///
/// Only the claimants' replies count (by Zenoh id), so a peer that answers
/// for a robot it does not drive cannot make a Stop look done.
async fn stop_claimants(
    bus: &Bus,
    id: &str,
    claims: &[Claim],
    auth: Option<&str>,
    local: Option<Response>,
) -> Response {
    let from: BTreeSet<String> = claims.iter().map(|c| c.zid.clone()).collect();
    let host_of = |zid: &str| {
        claims
            .iter()
            .find(|c| c.zid == zid)
            .map_or_else(|| zid.to_string(), |c| c.host.clone())
    };
    let key = format!("{}/{id}/cmd/stop", keys::ROOT);
    let q = Query {
        selector: &key,
        body: Vec::new(),
        auth,
        from: &from,
        timeout: bus.query_timeout,
    };
    let mut outcomes: BTreeMap<String, StopOutcome> = BTreeMap::new();
    match ask_all(bus, &q).await {
        Ok(replies) => {
            let mut deadline = tokio::time::Instant::now() + q.timeout + Duration::from_secs(1);
            while outcomes.len() < from.len() {
                let Ok(Ok(reply)) = tokio::time::timeout_at(deadline, replies.recv_async()).await
                else {
                    break;
                };
                let Some(zid) = replier(&reply).filter(|z| from.contains(z)) else {
                    if reply.result().is_ok() {
                        tracing::warn!(
                            robot = id,
                            replier = replier(&reply),
                            "a Stop answered by a peer that does not drive the robot; ignored"
                        );
                    }
                    continue;
                };
                if outcomes.contains_key(&zid) || !from_owner(&reply) {
                    continue;
                }
                let outcome = match answer_of(&reply) {
                    Ok(_) => {
                        // One claimant has stopped: the others get a moment more, not the whole timeout.
                        deadline = deadline.min(tokio::time::Instant::now() + STOP_GRACE);
                        StopOutcome::Stopped
                    }
                    Err(p) => StopOutcome::Refused(p),
                };
                outcomes.insert(zid, outcome);
            }
        }
        Err(e) if local.is_none() => return e.into_response(),
        Err(e) => tracing::warn!(robot = id, "a Stop could not go on the bus: {e:?}"),
    }
    for (zid, outcome) in outcomes.iter_mut() {
        if matches!(outcome, StopOutcome::Stopped) && !confirmed_stopped(bus, id, zid, auth).await {
            *outcome = StopOutcome::StillRunning;
        }
    }
    let mut stopped = Vec::new();
    let mut failed = Vec::new();
    let mut first_problem = None;
    if let Some(resp) = local {
        if resp.status().is_success() {
            stopped.push(bus.host.clone());
        } else {
            failed.push(format!(
                "{} (this daemon) answered {}",
                bus.host,
                resp.status()
            ));
            first_problem.get_or_insert(resp);
        }
    }
    for (zid, outcome) in outcomes {
        let host = host_of(&zid);
        match outcome {
            StopOutcome::Stopped => stopped.push(host),
            StopOutcome::Refused(p) => {
                failed.push(format!("{host} refused it"));
                first_problem.get_or_insert(p.into_response());
            }
            StopOutcome::StillRunning => failed.push(format!(
                "{host} answered, but its state still shows the robot running"
            )),
        }
    }
    let no_answer: Vec<String> = from
        .iter()
        .filter(|z| {
            !stopped.contains(&host_of(z)) && !failed.iter().any(|f| f.starts_with(&host_of(z)))
        })
        .map(|z| host_of(z))
        .collect();
    if !no_answer.is_empty() {
        tracing::warn!(
            robot = id,
            ?stopped,
            ?no_answer,
            "a Stop got no answer from some daemons that claim the robot"
        );
    }
    // Done only when every claimant has confirmed: whichever of them drives the
    // robot, it has stopped. Short of that, the answer says who did and who did not.
    match (stopped.is_empty(), failed.is_empty(), no_answer.is_empty()) {
        (false, true, true) if claims.len() == 1 => {
            axum::Json(serde_json::json!({"ok": true})).into_response()
        }
        (false, true, true) => axum::Json(serde_json::json!({
            "ok": true,
            "stopped_by": stopped,
        }))
        .into_response(),
        (true, true, _) => no_answer_problem(id, bus.query_timeout),
        (true, false, true) if failed.len() == 1 && first_problem.is_some() => {
            first_problem.unwrap_or_else(|| no_answer_problem(id, bus.query_timeout))
        }
        (_, failed_none, _) => ApiError::new(
            if failed_none {
                StatusCode::GATEWAY_TIMEOUT
            } else {
                StatusCode::BAD_GATEWAY
            },
            format!(
                "robot {id} is claimed by more than one daemon and not all confirmed the Stop: stopped by [{}]{}{}",
                stopped.join(", "),
                if failed.is_empty() {
                    String::new()
                } else {
                    format!("; {}", failed.join("; "))
                },
                if no_answer.is_empty() {
                    String::new()
                } else {
                    format!("; no answer from {}", no_answer.join(", "))
                }
            ),
        )
        .into_response(),
    }
}

fn no_answer_problem(id: &str, timeout: Duration) -> Response {
    ApiError::new(
        StatusCode::GATEWAY_TIMEOUT,
        format!(
            "no answer to the Stop for robot {id} on the bus within {} s",
            timeout.as_secs_f64()
        ),
    )
    .into_response()
}

/// The SSE stream of a remote robot, from the bus's telemetry and events.
///
/// With `Last-Event-ID: N` (`after`), it starts as the owner's own stream
/// would: the kept events after `N`, asked of the owner, then the live ones.
/// The live subscription is made first, so nothing falls between the two;
/// what both carry is sent once (by id).
async fn remote_sse(s: &AppState, bus: &Arc<Bus>, id: &str, after: Option<u64>) -> Response {
    let rx = match bus.subscribe(id).await {
        Ok(rx) => rx,
        Err(e) => {
            return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, e.to_string()).into_response()
        }
    };
    let missed = match after {
        Some(n) => match replay(bus, id, n).await {
            Ok(m) => m,
            Err(e) => return e.into_response(),
        },
        None => Vec::new(),
    };
    // Live events the replay already carried (or older) are not sent again.
    // Not `after` itself: an owner that restarted numbers its events from 1
    // again, and a client that saw the old owner's would get nothing new.
    let mut last = missed.iter().filter_map(|e| e.id).max();
    let live = BroadcastStream::new(rx)
        .filter_map(|r| r.ok())
        .filter(move |e| match (e.id, last) {
            (Some(i), Some(l)) if i <= l => false,
            (Some(i), _) => {
                last = Some(i);
                true
            }
            // The owner left the bus (this daemon's own `link` event, no id):
            // when it comes back it numbers its events afresh.
            (None, _) => {
                if e.name == "link" {
                    last = None;
                }
                true
            }
        })
        .map(Some);
    let stopping = WatchStream::from_changes(s.shutdown.clone()).map(|_| None);
    let stream = tokio_stream::iter(missed)
        .map(Some)
        .chain(live)
        .merge(stopping)
        .take_while(Option::is_some)
        .filter_map(|e| e)
        .map(|e| {
            let mut ev = SseEvent::default().event(e.name).data(e.data);
            if let Some(id) = e.id {
                ev = ev.id(id.to_string());
            }
            Ok::<_, Infallible>(ev)
        });
    Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// The events the owner kept after SSE id `after` (`hilare/ROBOT/events?after=N`).
async fn replay(bus: &Bus, id: &str, after: u64) -> Result<Vec<RemoteEvent>, ApiError> {
    let selector = format!("{}?after={after}", keys::events(id));
    let from: BTreeSet<String> = bus.claims(id).into_iter().map(|c| c.zid).collect();
    let q = Query {
        selector: &selector,
        body: Vec::new(),
        auth: None,
        from: &from,
        timeout: READ_TIMEOUT,
    };
    let (bytes, _) = ask(bus, q).await??;
    let list: Vec<Value> = serde_json::from_slice(&bytes).map_err(|e| {
        ApiError::new(
            StatusCode::BAD_GATEWAY,
            format!("the owner's replay of {id}'s events is not JSON: {e}"),
        )
    })?;
    Ok(list
        .into_iter()
        .filter_map(|item| {
            let id = item.get("id")?.as_u64()?;
            let event = item.get("event")?;
            let name = super::event_name(Some(event.get("type")?.as_str()?));
            Some(RemoteEvent {
                name,
                id: Some(id),
                data: event.to_string(),
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chunk_reply_says_its_size_and_for_a_live_file_its_snapshot() {
        // What an owner of an earlier version says: the size alone.
        assert_eq!(
            ChunkOf::parse(Some("1234")),
            ChunkOf {
                bytes: 1234,
                snapshot: None,
                messages: None
            }
        );
        assert_eq!(
            ChunkOf::parse(Some("1234;snapshot=5;messages=99")),
            ChunkOf {
                bytes: 1234,
                snapshot: Some(5),
                messages: Some(99)
            }
        );
        assert_eq!(ChunkOf::parse(None).bytes, 0);
    }
}
