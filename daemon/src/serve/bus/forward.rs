//! The gateway's side: the HTTP API's seam for robots this daemon does not drive.
//!
//! One middleware in front of the robot routes ([`route`]): a request for a
//! local robot goes on to the handlers untouched; one for a robot another
//! daemon drives is forwarded over the bus (the SSE stream is rebuilt from
//! the bus's samples); one for a robot whose daemon left answers 503, a clash
//! 409, a daemon that does not answer in time 504. The robot and log lists
//! get the fleet's entries added. The handlers themselves know nothing of it.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde_json::Value;
use tokio_stream::wrappers::{BroadcastStream, WatchStream};
use tokio_stream::StreamExt;
use utoipa::ToSchema;
use zenoh::query::{ConsolidationMode, QueryTarget};

use super::owner::{FROM_BUS, LOG_CHUNK};
use super::{keys, Bus, Location, RemoteEvent};
use crate::serve::api::{ApiError, AppState, BODY_LIMIT};
use crate::serve::fleet::RobotView;

/// A robot in `GET /api/v1/robots`: its view, and where it is in the fleet.
#[derive(Serialize, ToSchema)]
pub struct FleetRobotView {
    /// The robot, as the daemon that drives it sees it.
    #[serde(flatten)]
    pub robot: RobotView,
    /// The daemon that drives it (its `[zenoh] name`; this daemon's host name off the bus).
    pub host: String,
    /// Other daemons that drive a robot of the same id (a clash to resolve); empty normally.
    pub clash_with: Vec<String>,
}

/// An MCAP file in `GET /api/v1/logs`, with the daemon that holds it.
#[derive(Serialize, ToSchema)]
pub struct FleetLogFile {
    /// File name.
    pub name: String,
    /// Size in bytes.
    pub size_bytes: u64,
    /// The daemon that holds it; fetch it with `GET /api/v1/logs/{name}?host=HOST`.
    pub host: String,
}

/// Longest the log list waits for the other daemons' lists.
const LOG_LIST_TIMEOUT: Duration = Duration::from_secs(2);

/// Reads are answered at once by the owner; only commands may wait on a robot.
const READ_TIMEOUT: Duration = Duration::from_secs(5);

/// The middleware: local requests go on, remote ones over the bus.
pub async fn route(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    // What the bus itself asks of this daemon is never forwarded again.
    if req.headers().contains_key(FROM_BUS) {
        return next.run(req).await;
    }
    let path = req.uri().path().to_string();
    let is_get = req.method() == Method::GET;
    if is_get && path == "/api/v1/robots" {
        return robot_list(s.bus.as_deref(), next.run(req).await).await;
    }
    if is_get && path == "/api/v1/logs" {
        return log_list(s.bus.as_deref(), next.run(req).await).await;
    }
    let Some(bus) = s.bus.clone() else {
        return next.run(req).await;
    };
    if is_get {
        if let Some(name) = path.strip_prefix("/api/v1/logs/") {
            if let Some(host) = query_param(req.uri().query(), "host") {
                if host != bus.host {
                    return fetch_log(bus, host, name.to_string()).await;
                }
            }
        }
    }
    let Some(rest) = path.strip_prefix("/api/v1/robots/") else {
        return next.run(req).await;
    };
    let (id, sub) = rest.split_once('/').unwrap_or((rest, ""));
    let (id, sub) = (id.to_string(), sub.to_string());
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

async fn json_of(resp: Response) -> Option<Value> {
    let bytes = axum::body::to_bytes(resp.into_body(), usize::MAX)
        .await
        .ok()?;
    serde_json::from_slice(&bytes).ok()
}

/// This daemon's robots with `host` and `clash_with`, then the fleet's.
async fn robot_list(bus: Option<&Bus>, local: Response) -> Response {
    if !local.status().is_success() {
        return local;
    }
    let Some(Value::Array(mut robots)) = json_of(local).await else {
        return ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "the robot list is not JSON",
        )
        .into_response();
    };
    let host = bus.map_or_else(super::config::default_name, |b| b.host.clone());
    for r in &mut robots {
        if let Value::Object(m) = r {
            let id = m
                .get("id")
                .and_then(Value::as_str)
                .unwrap_or_default()
                .to_string();
            let clash = bus.map(|b| b.clash_with(&id, &host)).unwrap_or_default();
            m.insert("host".into(), Value::String(host.clone()));
            m.insert("clash_with".into(), serde_json::json!(clash));
        }
    }
    if let Some(bus) = bus {
        robots.extend(bus.remote_entries());
    }
    axum::Json(robots).into_response()
}

/// This daemon's MCAP files with `host`, then those of every daemon that answers in time.
async fn log_list(bus: Option<&Bus>, local: Response) -> Response {
    if !local.status().is_success() {
        return local;
    }
    let Some(Value::Array(mut files)) = json_of(local).await else {
        return ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "the log list is not JSON",
        )
        .into_response();
    };
    let host = bus.map_or_else(super::config::default_name, |b| b.host.clone());
    for f in &mut files {
        if let Value::Object(m) = f {
            m.insert("host".into(), Value::String(host.clone()));
        }
    }
    let Some(bus) = bus else {
        return axum::Json(files).into_response();
    };
    let replies = bus
        .session
        .get(keys::ALL_LOGS)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(LOG_LIST_TIMEOUT)
        .await;
    if let Ok(replies) = replies {
        while let Ok(reply) = replies.recv_async().await {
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
            if let Ok(Value::Array(theirs)) = serde_json::from_slice(&sample.payload().to_bytes()) {
                for mut f in theirs {
                    if let Value::Object(m) = &mut f {
                        m.insert("host".into(), Value::String(host.to_string()));
                    }
                    files.push(f);
                }
            }
        }
    }
    axum::Json(files).into_response()
}

/// Streams a log file from the daemon that holds it, chunk by chunk.
async fn fetch_log(bus: Arc<Bus>, host: String, name: String) -> Response {
    let key = keys::log_file(&host, &name);
    // The first chunk decides the status: a missing file or daemon is an error, not a cut stream.
    let first = match log_chunk(&bus, &key, 0).await {
        Ok(c) => c,
        Err(e) => return e.into_response(),
    };
    let (bytes, size) = first;
    let stream = chunks(bus, key, bytes, size);
    let disposition = format!("attachment; filename=\"{name}\"");
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        Body::from_stream(stream),
    )
        .into_response()
}

type ChunkState = (Option<Vec<u8>>, u64, Arc<Bus>, String, u64);

/// The file's chunks: the first already fetched, then one query each until `size`.
fn chunks(
    bus: Arc<Bus>,
    key: String,
    first: Vec<u8>,
    size: u64,
) -> impl tokio_stream::Stream<Item = Result<Vec<u8>, std::io::Error>> {
    let seed: ChunkState = (Some(first), 0, bus, key, size);
    futures_util::stream::unfold(seed, |(pending, offset, bus, key, size)| async move {
        let chunk = match pending {
            Some(c) => c,
            None if offset >= size => return None,
            None => match log_chunk(&bus, &key, offset).await {
                Ok((c, _)) => c,
                Err(_) => {
                    let e = std::io::Error::other("the daemon holding the file stopped answering");
                    return Some((Err(e), (None, u64::MAX, bus, key, 0)));
                }
            },
        };
        if chunk.is_empty() {
            return None;
        }
        let next = offset + chunk.len() as u64;
        Some((Ok(chunk), (None, next, bus, key, size)))
    })
}

async fn log_chunk(bus: &Bus, key: &str, offset: u64) -> Result<(Vec<u8>, u64), ApiError> {
    let selector = format!("{key}?offset={offset};len={LOG_CHUNK}");
    let reply = first_reply(bus, &selector, Vec::new(), READ_TIMEOUT).await?;
    match reply {
        Ok((bytes, attachment)) => {
            let size = attachment.and_then(|a| a.parse().ok()).unwrap_or(0);
            Ok((bytes, size))
        }
        Err(problem) => Err(problem),
    }
}

/// The first reply to a query: Ok((payload, attachment)) or the owner's problem.
async fn first_reply(
    bus: &Bus,
    selector: &str,
    body: Vec<u8>,
    timeout: Duration,
) -> Result<Result<(Vec<u8>, Option<String>), ApiError>, ApiError> {
    let mut get = bus
        .session
        .get(selector)
        .target(QueryTarget::BestMatching)
        .timeout(timeout);
    if !body.is_empty() {
        get = get
            .payload(body)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON);
    }
    let replies = get.await.map_err(|e| {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("the bus refused the query: {e}"),
        )
    })?;
    let secs = timeout.as_secs_f64();
    let reply =
        match tokio::time::timeout(timeout + Duration::from_secs(1), replies.recv_async()).await {
            Ok(Ok(r)) => r,
            // The query ended with no reply: nobody answered within its timeout.
            Ok(Err(_)) | Err(_) => {
                return Err(ApiError::new(
                    StatusCode::GATEWAY_TIMEOUT,
                    format!("no answer on the bus to {selector} within {secs} s"),
                ))
            }
        };
    Ok(match reply.result() {
        Ok(sample) => Ok((
            sample.payload().to_bytes().into_owned(),
            sample
                .attachment()
                .and_then(|a| a.try_to_string().ok().map(|s| s.into_owned())),
        )),
        Err(e) => {
            let bytes = e.payload().to_bytes();
            let problem: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
            // Not the owner's problem but Zenoh's own error reply ("Timeout"
            // when the query's time ran out): nobody answered in time.
            if problem.get("status").is_none() {
                return Err(ApiError::new(
                    StatusCode::GATEWAY_TIMEOUT,
                    format!(
                        "no answer on the bus to {selector} within {secs} s ({})",
                        String::from_utf8_lossy(&bytes)
                    ),
                ));
            }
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
    })
}

/// Forwards one robot request to the daemon `host` that drives the robot.
async fn forward(bus: &Bus, host: &str, id: &str, sub: &str, req: Request) -> Response {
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
    match first_reply(bus, &key, body, timeout).await {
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
    let (bytes, _) = first_reply(bus, &selector, Vec::new(), READ_TIMEOUT).await??;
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
            let name = event.get("type")?.as_str()?.to_string();
            Some(RemoteEvent {
                name,
                id: Some(id),
                data: event.to_string(),
            })
        })
        .collect())
}
