//! HTTP API v1 (axum), with its OpenAPI 3.1 document generated from the code.

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, Path, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use hilare_protocol::{coordinate_ok, HostMsg, Pose, MAX_COORDINATE_MM};
use serde::{Deserialize, Serialize};
use tokio_stream::wrappers::{BroadcastStream, WatchStream};
use tokio_stream::{Stream, StreamExt};
use utoipa::{OpenApi, ToSchema};

use super::fleet::{
    Fleet, FleetRobot, Missing, PlanView, RobotView, RunView, StreamEvent, RUNS_KEPT,
};
pub(crate) use super::problem::{ApiError, Problem, BODY_LIMIT};

mod truth_ws;
use crate::tools::plan_file::{ParamsJson, PlanFileError, WaypointJson};

/// Shared state of the handlers.
pub struct AppState {
    /// The robots.
    pub fleet: Fleet,
    /// MCAP directory.
    pub log_dir: PathBuf,
    /// Bearer token, if required.
    pub token: Option<String>,
    /// Log items dropped because the disk could not keep up.
    pub log_dropped: Arc<std::sync::atomic::AtomicU64>,
    /// Log items lost because writes failed (a full disk).
    pub log_lost: Arc<std::sync::atomic::AtomicU64>,
    /// Why the MCAP log is not being written, while it is not.
    pub log_error: tokio::sync::watch::Receiver<Option<String>>,
    /// Turns true when the daemon stops, so open SSE streams end and the
    /// graceful shutdown does not wait on them forever.
    pub shutdown: tokio::sync::watch::Receiver<bool>,
    /// What lies beyond this daemon (the fleet bus's forwarder): robots of
    /// other daemons are reached through it, the lookup's remote case.
    pub remote: Arc<dyn Remote>,
}

/// The API's seam for what this daemon does not hold: a middleware in front of
/// the robot and log routes, after the token check. The fleet bus implements
/// it (`bus::forward::Forwarder`); the API knows nothing of the bus.
pub trait Remote: Send + Sync {
    /// Answers `req` from beyond this daemon, or passes it on to `next`.
    fn route(
        &self,
        s: Arc<AppState>,
        req: Request,
        next: Next,
    ) -> futures_util::future::BoxFuture<'static, Response>;

    /// This daemon's name in the fleet (its host name off the bus).
    fn host(&self) -> String;

    /// The other daemons that drive a robot `id` too.
    fn clash_with(&self, id: &str) -> Vec<String>;

    /// The other daemons' robots, each as its owner's [`FleetRobotView`] put on the bus.
    fn remote_robots(&self) -> Vec<serde_json::Value>;

    /// The other daemons' MCAP files, asked for with the caller's `Authorization`.
    fn remote_logs(
        &self,
        auth: Option<String>,
    ) -> futures_util::future::BoxFuture<'static, Vec<FleetLogFile>>;
}

/// The seam's answer when there is nothing beyond this daemon (a build without the bus).
#[cfg(not(feature = "bus"))]
pub(crate) struct Alone;

#[cfg(not(feature = "bus"))]
impl Remote for Alone {
    fn route(
        &self,
        _s: Arc<AppState>,
        req: Request,
        next: Next,
    ) -> futures_util::future::BoxFuture<'static, Response> {
        Box::pin(next.run(req))
    }

    fn host(&self) -> String {
        crate::serve::names::default_name()
    }

    fn clash_with(&self, _id: &str) -> Vec<String> {
        Vec::new()
    }

    fn remote_robots(&self) -> Vec<serde_json::Value> {
        Vec::new()
    }

    fn remote_logs(
        &self,
        _auth: Option<String>,
    ) -> futures_util::future::BoxFuture<'static, Vec<FleetLogFile>> {
        Box::pin(std::future::ready(Vec::new()))
    }
}

/// An entry of the robot list: this daemon's robot, or another's as its owner gave it.
#[derive(Serialize)]
#[serde(untagged)]
pub(crate) enum FleetEntry {
    /// This daemon's.
    Local(Box<FleetRobotView>),
    /// Another daemon's, as it put it on the bus (its own [`FleetRobotView`]).
    Remote(serde_json::Value),
}

/// The middleware that hands each request to [`AppState::remote`].
async fn remote(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let r = s.remote.clone();
    r.route(s, req, next).await
}

/// A robot in `GET /api/v1/robots`: its view, and where it is in the fleet.
#[derive(Serialize, ToSchema)]
pub(crate) struct FleetRobotView {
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

fn robot<'a>(s: &'a AppState, id: &str) -> Result<&'a Arc<FleetRobot>, ApiError> {
    s.fleet.get(id).ok_or_else(|| {
        let known: Vec<&str> = s.fleet.robots.keys().map(String::as_str).collect();
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no robot {id:?}; known robots: {}", known.join(", ")),
        )
    })
}

/// `GET /healthz` answer.
#[derive(Serialize, ToSchema)]
pub(crate) struct Health {
    /// `ok`, or `degraded` while the MCAP log cannot be written.
    pub status: &'static str,
    /// Why the MCAP log is not being written (e.g. the disk is full), while it is not.
    pub log_error: Option<String>,
    /// Log items (samples, events, plans) dropped since the start because the disk could
    /// not keep up with them (the logging queue was full).
    pub log_items_dropped: u64,
    /// Log items lost since the start because writes failed (a full disk).
    pub log_items_lost: u64,
}

/// Liveness, and whether the log is being written.
#[utoipa::path(get, path = "/healthz", responses((status = 200, body = Health)))]
async fn healthz(State(s): State<Arc<AppState>>) -> Json<Health> {
    let log_error = s.log_error.borrow().clone();
    Json(Health {
        status: if log_error.is_some() {
            "degraded"
        } else {
            "ok"
        },
        log_error,
        log_items_dropped: s.log_dropped.load(std::sync::atomic::Ordering::Relaxed),
        log_items_lost: s.log_lost.load(std::sync::atomic::Ordering::Relaxed),
    })
}

/// Every robot: this daemon's, and on the fleet bus every other daemon's, each with its `host`.
#[utoipa::path(get, path = "/api/v1/robots", responses((status = 200, body = [FleetRobotView])))]
async fn list_robots(State(s): State<Arc<AppState>>) -> Json<Vec<FleetEntry>> {
    let host = s.remote.host();
    let mut list: Vec<FleetEntry> = s
        .fleet
        .robots
        .values()
        .map(|r| {
            let robot = r.view();
            FleetEntry::Local(Box::new(FleetRobotView {
                clash_with: s.remote.clash_with(&robot.id),
                host: host.clone(),
                robot,
            }))
        })
        .collect();
    list.extend(s.remote.remote_robots().into_iter().map(FleetEntry::Remote));
    Json(list)
}

/// One robot.
#[utoipa::path(get, path = "/api/v1/robots/{id}", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = RobotView), (status = 404, body = Problem)))]
async fn get_robot(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<RobotView>, ApiError> {
    Ok(Json(robot(&s, &id)?.view()))
}

/// A plan to upload.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct PlanRequest {
    /// Waypoints, at least one, at most the robot's capacity, within ±100 m.
    pub waypoints: Vec<WaypointJson>,
    /// Controller parameters for this plan, over the robot's configured ones (a `preset`
    /// starts afresh); each must be within its range, else 422. They hold for this plan
    /// only: a plan uploaded without `params` runs with the configured parameters, never
    /// with an earlier upload's. `GET …/plan` shows what the plan runs with.
    pub params: Option<ParamsJson>,
    /// Start the plan once it is committed.
    pub start: Option<bool>,
}

/// Answer to a plan upload.
#[derive(Serialize, ToSchema)]
pub(crate) struct PlanAccepted {
    /// Id of the plan (the CRC-32 of its waypoints); follow it at `GET …/plan`.
    pub plan_id: u32,
}

/// Uploads a plan in the background. It replaces the robot's plan only once all of it is committed.
#[utoipa::path(put, path = "/api/v1/robots/{id}/plan", params(("id" = String, Path, description = "Robot id")),
    request_body = PlanRequest,
    responses((status = 202, body = PlanAccepted), (status = 400, body = Problem), (status = 404, body = Problem),
        (status = 409, body = Problem), (status = 413, body = Problem), (status = 422, body = Problem), (status = 503, body = Problem)))]
async fn put_plan(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    body: Result<Json<PlanRequest>, JsonRejection>,
) -> Result<(StatusCode, Json<PlanAccepted>), ApiError> {
    let r = robot(&s, &id)?;
    let Json(req) = body?;
    let wps = r.check_plan(&req.waypoints).map_err(|e| match e {
        PlanFileError::TooMany { .. }
        | PlanFileError::Empty
        | PlanFileError::BadCoordinate { .. } => {
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string())
        }
        other => ApiError::new(StatusCode::BAD_REQUEST, other.to_string()),
    })?;
    // Overrides apply to the configured parameters, not to those in force, so a
    // plan never inherits an earlier caller's (a `preset` starts afresh).
    let configured = r.configured_params();
    let params = match &req.params {
        Some(p) => p
            .apply(configured)
            .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string()))?,
        None => configured,
    };
    let plan_id = r.start_upload(wps, params, req.start.unwrap_or(false))?;
    Ok((StatusCode::ACCEPTED, Json(PlanAccepted { plan_id })))
}

/// The plan's state and upload progress.
#[utoipa::path(get, path = "/api/v1/robots/{id}/plan", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = PlanView), (status = 404, body = Problem)))]
async fn get_plan(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<PlanView>, ApiError> {
    let r = robot(&s, &id)?;
    r.plan().map(Json).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no plan has been uploaded to robot {id} by this daemon"),
        )
    })
}

/// The waypoints of a robot's plan.
#[derive(Serialize, ToSchema)]
pub(crate) struct PlanWaypoints {
    /// Id of the plan (the CRC-32 of its waypoints), as in `GET …/plan`.
    pub plan_id: u32,
    /// Its waypoints, in order.
    pub waypoints: Vec<WaypointJson>,
}

fn waypoints_json(wps: &[hilare_protocol::Waypoint]) -> Vec<WaypointJson> {
    wps.iter()
        .map(|w| WaypointJson {
            x_mm: w.x_mm as f64,
            y_mm: w.y_mm as f64,
        })
        .collect()
}

/// The waypoints of the robot's plan, whoever uploaded it (while an upload is under way, the plan being sent).
#[utoipa::path(get, path = "/api/v1/robots/{id}/plan/waypoints", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = PlanWaypoints), (status = 404, body = Problem)))]
async fn get_plan_waypoints(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<PlanWaypoints>, ApiError> {
    let (plan_id, wps) = robot(&s, &id)?.plan_waypoints().ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no plan has been uploaded to robot {id} by this daemon"),
        )
    })?;
    Ok(Json(PlanWaypoints {
        plan_id,
        waypoints: waypoints_json(&wps),
    }))
}

/// Answer to a command.
#[derive(Serialize, ToSchema)]
pub(crate) struct Done {
    /// `true`.
    pub ok: bool,
}

async fn command(s: &AppState, id: &str, msg: HostMsg) -> Result<Json<Done>, ApiError> {
    robot(s, id)?.request(msg).await?;
    Ok(Json(Done { ok: true }))
}

/// Runs the stored plan from its first waypoint.
#[utoipa::path(post, path = "/api/v1/robots/{id}/start", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = Done), (status = 404, body = Problem), (status = 409, body = Problem), (status = 503, body = Problem)))]
async fn start(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<Done>, ApiError> {
    command(&s, &id, HostMsg::Start).await
}

/// Stops the run.
#[utoipa::path(post, path = "/api/v1/robots/{id}/stop", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = Done), (status = 404, body = Problem), (status = 503, body = Problem)))]
async fn stop(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<Done>, ApiError> {
    command(&s, &id, HostMsg::Stop).await
}

/// Pauses a running plan.
#[utoipa::path(post, path = "/api/v1/robots/{id}/pause", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = Done), (status = 404, body = Problem), (status = 409, body = Problem), (status = 503, body = Problem)))]
async fn pause(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<Done>, ApiError> {
    command(&s, &id, HostMsg::Pause).await
}

/// Resumes a paused plan.
#[utoipa::path(post, path = "/api/v1/robots/{id}/resume", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, body = Done), (status = 404, body = Problem), (status = 409, body = Problem), (status = 503, body = Problem)))]
async fn resume(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<Done>, ApiError> {
    command(&s, &id, HostMsg::Resume).await
}

/// Domain constants: the robot's radius and the paper's Table 3 with its trajectories.
#[utoipa::path(get, path = "/api/v1/reference", responses((status = 200, body = crate::tools::paper::Reference)))]
async fn get_reference() -> Json<crate::tools::paper::Reference> {
    Json(crate::tools::paper::reference())
}

/// Sets the odometry pose (place the robot at a known pose before a run).
#[utoipa::path(put, path = "/api/v1/robots/{id}/pose", params(("id" = String, Path, description = "Robot id")),
    request_body = Pose,
    responses((status = 200, body = Done), (status = 400, body = Problem), (status = 404, body = Problem), (status = 422, body = Problem), (status = 503, body = Problem)))]
async fn put_pose(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    body: Result<Json<serde_json::Value>, JsonRejection>,
) -> Result<Json<Done>, ApiError> {
    robot(&s, &id)?;
    let Json(body) = body?;
    // serde's derive reads a struct from an array too, by position: `[x, y, θ]`
    // would set a pose nobody named.
    if !body.is_object() {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "the pose must be a JSON object, e.g. {\"x_mm\": 200, \"y_mm\": 200, \"theta_rad\": 0}, not an array or a bare value",
        ));
    }
    let pose: Pose = serde_json::from_value(body).map_err(|e| {
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!("the body is not a pose: {e}; expected {{\"x_mm\": 200, \"y_mm\": 200, \"theta_rad\": 0}}"),
        )
    })?;
    if !(coordinate_ok(pose.x_mm) && coordinate_ok(pose.y_mm) && pose.theta_rad.is_finite()) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!(
                "x_mm and y_mm must be finite and within ±{MAX_COORDINATE_MM} mm, theta_rad finite"
            ),
        ));
    }
    command(&s, &id, HostMsg::SetPose(pose)).await
}

/// Server-Sent Events: `telemetry`, `event`, `link`, `plan` and `run`, each a JSON object.
#[utoipa::path(get, path = "/api/v1/robots/{id}/telemetry", params(("id" = String, Path, description = "Robot id")),
    responses((status = 200, description = "text/event-stream of telemetry and events"), (status = 404, body = Problem)))]
async fn telemetry(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    // A client that reconnects says which event it saw last; what it missed,
    // apart from telemetry, comes first.
    let after = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let (missed, rx) = robot(&s, &id)?.subscribe(after);
    // A client too slow for 50 Hz skips samples (newest wins) instead of stalling the robot.
    let live = BroadcastStream::new(rx).filter_map(|r| r.ok());
    let stopping = WatchStream::from_changes(s.shutdown.clone()).map(|_| None);
    let events = tokio_stream::iter(missed).chain(live).map(Some);
    let until_shutdown = events
        .merge(stopping)
        .take_while(Option::is_some)
        .filter_map(|p| p);
    let stream = until_shutdown.map(|p| {
        let name = match &p.event {
            StreamEvent::Telemetry(_) => "telemetry",
            StreamEvent::Event { .. } => "event",
            StreamEvent::Link { .. } => "link",
            StreamEvent::Plan(_) => "plan",
            StreamEvent::Run(_) => "run",
        };
        // The JSON the history encoded once for every client.
        let ev = SseEvent::default().event(name).id(p.id.to_string());
        Ok(match std::str::from_utf8(&p.json) {
            Ok(json) => ev.data(json),
            Err(_) => ev
                .json_data(&p.event)
                .unwrap_or_else(|_| SseEvent::default().event("error")),
        })
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// Runs in a page of `GET …/runs` unless `limit` says.
pub(crate) const RUNS_PAGE_DEFAULT: usize = 100;

/// The most runs in a page: every run a robot keeps.
pub(crate) const RUNS_PAGE_MAX: usize = RUNS_KEPT;

/// `GET …/runs`' query.
#[derive(Deserialize)]
struct RunsQuery {
    limit: Option<String>,
    before: Option<String>,
}

/// A query parameter as a whole number in `range`, or a 400 that says what it must be.
fn number_param(
    name: &str,
    v: Option<&str>,
    range: std::ops::RangeInclusive<u64>,
) -> Result<Option<u64>, ApiError> {
    let Some(v) = v else { return Ok(None) };
    v.parse::<u64>()
        .ok()
        .filter(|n| range.contains(n))
        .map(Some)
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                format!(
                    "{name}={v:?} is not a whole number from {} to {}",
                    range.start(),
                    range.end()
                ),
            )
        })
}

/// Executed plans with the paper's metrics: the newest first, a page at a time,
/// each page oldest first and the run under way last.
///
/// A page holds the newest `limit` runs (default 100, at most 1000) older than run
/// `before` (without it: the newest of all). While older runs are kept, the answer
/// carries `Link: <…/runs?before=N&limit=L>; rel="next"`, the page of the runs before
/// it. A daemon keeps the last 1000 ended runs of each robot, across restarts; older
/// ones are in the MCAP logs (`hilare report`).
#[utoipa::path(get, path = "/api/v1/robots/{id}/runs", params(("id" = String, Path, description = "Robot id"),
        ("limit" = Option<u32>, Query, description = "Most runs in the page, 1 to 1000 (default 100)"),
        ("before" = Option<u32>, Query, description = "Only runs with a smaller run id (the `Link` header's next page gives it)")),
    responses((status = 200, body = [RunView], headers(("Link" = String, description = "`<URL>; rel=\"next\"`: the page of older runs, when some are kept"))),
        (status = 400, body = Problem), (status = 404, body = Problem)))]
async fn list_runs(
    State(s): State<Arc<AppState>>,
    Path(id): Path<String>,
    query: Result<axum::extract::Query<RunsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let axum::extract::Query(q) = query.map_err(|e| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("bad query: {e}; expected ?limit=N&before=RUN_ID"),
        )
    })?;
    let limit = number_param("limit", q.limit.as_deref(), 1..=RUNS_PAGE_MAX as u64)?
        .map_or(RUNS_PAGE_DEFAULT, |n| n as usize);
    // The document's u32 is an OpenAPI int32 (at most 2^31 - 1): a larger one is refused,
    // as the document says, rather than answered (no run gets such an id in practice).
    let before =
        number_param("before", q.before.as_deref(), 0..=i32::MAX as u64)?.map(|n| n as u32);
    let page = robot(&s, &id)?.runs(before, limit);
    let next = page.runs.first().filter(|_| page.more).map(|first| {
        format!(
            "</api/v1/robots/{id}/runs?before={}&limit={limit}>; rel=\"next\"",
            first.run_id
        )
    });
    let mut resp = Json(page.runs).into_response();
    if let Some(v) = next.and_then(|v| HeaderValue::from_str(&v).ok()) {
        resp.headers_mut().insert(header::LINK, v);
    }
    Ok(resp)
}

/// One run: one of the last 1000 ended, or the one under way.
#[utoipa::path(get, path = "/api/v1/robots/{id}/runs/{run_id}",
    params(("id" = String, Path, description = "Robot id"), ("run_id" = u32, Path, description = "Run id")),
    responses((status = 200, body = RunView), (status = 404, description = "No such run, or one older than the runs kept (then the problem says so: it is in the MCAP logs)", body = Problem)))]
async fn get_run(
    State(s): State<Arc<AppState>>,
    Path((id, run_id)): Path<(String, String)>,
) -> Result<Json<RunView>, ApiError> {
    let r = robot(&s, &id)?;
    let n: u32 = run_id.parse().map_err(|_| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("run id {run_id:?} is not a number"),
        )
    })?;
    r.run(n).map(Json).map_err(|missing| {
        let why = match missing {
            Missing::Forgotten { oldest } => format!(
                "run {n} of robot {id} is no longer kept: this daemon keeps the last {RUNS_KEPT} runs of a robot (the oldest now is run {oldest}); it is in the MCAP logs, for hilare report LOG_DIR"
            ),
            Missing::Unknown => format!("robot {id} has no run {n}"),
        };
        ApiError::new(StatusCode::NOT_FOUND, why)
    })
}

/// A planning request for `POST /api/v1/plan`.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub(crate) struct PlanPathRequest {
    /// The arena and its obstacles.
    pub arena: crate::tools::prm::Arena,
    /// Start position.
    pub from: WaypointJson,
    /// Goal position.
    pub to: WaypointJson,
    /// Seed of the road map (default 1).
    pub seed: Option<u64>,
    /// Spacing of the waypoints (default 70 mm, at least 1 mm; the path must fit in 4096 waypoints).
    pub spacing_mm: Option<f64>,
}

/// Longest a `POST /api/v1/plan` may plan for.
const PLAN_TIME_BUDGET: std::time::Duration = std::time::Duration::from_secs(5);

/// Plans a path around obstacles (probabilistic road map); the waypoints can be PUT as a plan.
///
/// The arena must lie within ±100 m, with at most 256 obstacles (polygons of at most 64
/// vertices); the path at most 4096 waypoints; planning at most 5 s. Beyond these: 422.
#[utoipa::path(post, path = "/api/v1/plan", request_body = PlanPathRequest,
    responses((status = 200, body = crate::tools::prm::PlannedPath), (status = 400, body = Problem), (status = 422, body = Problem),
        (status = 503, description = "Too many searches at once; try again after `Retry-After` seconds", body = Problem)))]
async fn plan_path(
    body: Result<Json<PlanPathRequest>, JsonRejection>,
) -> Result<Json<crate::tools::prm::PlannedPath>, ApiError> {
    let Json(req) = body?;
    let query = crate::tools::prm::PlanQuery {
        from: (req.from.x_mm, req.from.y_mm),
        to: (req.to.x_mm, req.to.y_mm),
        seed: req.seed.unwrap_or(1),
        samples: 400,
        spacing_mm: req.spacing_mm.unwrap_or(70.0),
    };
    // Planning is CPU work; keep it off the async workers, and bounded in time
    // (the arena, obstacles, samples and output are bounded by the planner itself).
    let arena = req.arena;
    let result = crate::serve::heavy::HEAVY
        .run("a path search", move || {
            crate::tools::prm::plan_within(&arena, &query, PLAN_TIME_BUDGET)
        })
        .await?;
    result
        .map(Json)
        .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string()))
}

/// A figure of a run, drawn from its MCAP log like `hilare report` does.
#[utoipa::path(get, path = "/api/v1/robots/{id}/runs/{run_id}/{figure}",
    params(("id" = String, Path, description = "Robot id"), ("run_id" = u32, Path, description = "Run id"),
        ("figure" = String, Path, description = "`path.svg` (planned against driven) or `velocity.svg` (velocity error over time)")),
    responses((status = 200, description = "SVG image", content_type = "image/svg+xml"), (status = 404, body = Problem),
        (status = 503, description = "Too many runs being read at once; try again after `Retry-After` seconds", body = Problem)))]
async fn run_figure(
    State(s): State<Arc<AppState>>,
    Path((id, run_id, figure)): Path<(String, String, String)>,
) -> Result<Response, ApiError> {
    let draw = match figure.as_str() {
        "path.svg" => crate::tools::report::path_svg,
        "velocity.svg" => crate::tools::report::velocity_svg,
        _ => {
            // The run is looked up first, so an unknown run is reported as such.
            let _ = get_run(State(s.clone()), Path((id, run_id))).await?;
            return Err(ApiError::new(
                StatusCode::NOT_FOUND,
                format!("no figure {figure:?}; there are path.svg and velocity.svg"),
            ));
        }
    };
    let svg = read_run(&s, id, run_id, move |found| draw(&found)).await?;
    Ok(([(header::CONTENT_TYPE, "image/svg+xml")], svg).into_response())
}

/// Reads a run back from its MCAP log and makes `out` of it. Streamed on a blocking thread,
/// up to the run's end: a log of hundreds of MiB is never held whole.
async fn read_run<T: Send + 'static>(
    s: &Arc<AppState>,
    id: String,
    run_id: String,
    out: impl FnOnce(crate::tools::report::ReportRun) -> T + Send + 'static,
) -> Result<T, ApiError> {
    let Json(run) = get_run(State(s.clone()), Path((id.clone(), run_id))).await?;
    if run.log_file.is_empty() {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "the run is in no log file: the log could not be written when it began (see /healthz's log_error)",
        ));
    }
    let log_dir = s.log_dir.clone();
    crate::serve::heavy::HEAVY
        .run(
            "reading a run from its log",
            move || -> Result<T, String> {
                let files =
                    crate::tools::report::LogFiles::in_order(run_files(&log_dir, &run.log_file));
                let found = crate::tools::report::run_in_files(&files, &id, run.start_log_ns)
                    .map_err(|e| format!("{e:#}"))?
                    .ok_or_else(|| "the run is not in its log file (yet)".to_string())?;
                Ok(out(found))
            },
        )
        .await?
        .map_err(|e| ApiError::new(StatusCode::NOT_FOUND, e))
}

/// Files after a run's own that it may go on into, at most: the log rotates once a
/// minute at the most often, so a run of 8 minutes or less is always read whole
/// (with the default hourly rotation, any run shorter than 8 hours).
const RUN_FILES_AFTER: usize = 8;

/// A run's log file, then the files of its format the log rotated to after it, in
/// name (time) order: a run read back goes on across a rotation.
fn run_files(log_dir: &std::path::Path, log_file: &str) -> Vec<PathBuf> {
    let ros2 = |n: &str| n.ends_with("-ros2.mcap");
    let mut after: Vec<String> = std::fs::read_dir(log_dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .filter_map(|e| e.file_name().into_string().ok())
                .filter(|n| {
                    n.ends_with(".mcap") && n.as_str() > log_file && ros2(n) == ros2(log_file)
                })
                .collect()
        })
        .unwrap_or_default();
    after.sort();
    std::iter::once(log_file.to_string())
        .chain(after.into_iter().take(RUN_FILES_AFTER))
        .map(|n| log_dir.join(n))
        .collect()
}

/// Where a run went, read back from its MCAP log.
#[derive(Serialize, ToSchema)]
pub(crate) struct RunTrail {
    /// The plan run.
    pub planned: Vec<WaypointJson>,
    /// The driven path (odometry), one point per logged sample, up to what is on disk (about 1 s behind a run still going).
    pub driven: Vec<WaypointJson>,
}

/// A run's planned waypoints and driven path, as JSON (what `path.svg` draws).
#[utoipa::path(get, path = "/api/v1/robots/{id}/runs/{run_id}/trail",
    params(("id" = String, Path, description = "Robot id"), ("run_id" = u32, Path, description = "Run id")),
    responses((status = 200, body = RunTrail), (status = 404, body = Problem),
        (status = 503, description = "Too many runs being read at once; try again after `Retry-After` seconds", body = Problem)))]
async fn run_trail(
    State(s): State<Arc<AppState>>,
    Path((id, run_id)): Path<(String, String)>,
) -> Result<Json<RunTrail>, ApiError> {
    let xy = |p: &[(f64, f64)]| {
        p.iter()
            .map(|&(x_mm, y_mm)| WaypointJson { x_mm, y_mm })
            .collect()
    };
    let trail = read_run(&s, id, run_id, move |found| RunTrail {
        planned: xy(&found.planned_mm()),
        driven: xy(found.driven_mm()),
    })
    .await?;
    Ok(Json(trail))
}

/// An MCAP file.
#[derive(Serialize, Deserialize, ToSchema)]
pub(crate) struct LogFile {
    /// File name, for `GET /api/v1/logs/{name}`.
    pub name: String,
    /// Size in bytes (still growing for the current file).
    pub size_bytes: u64,
}

impl LogFile {
    /// This file as the fleet's log list shows it: with the daemon that holds it.
    pub(crate) fn held_by(self, host: &str) -> FleetLogFile {
        FleetLogFile {
            name: self.name,
            size_bytes: self.size_bytes,
            host: host.to_string(),
        }
    }
}

/// MCAP files, oldest first; on the fleet bus, then every other daemon's, each with its `host`.
#[utoipa::path(get, path = "/api/v1/logs", responses((status = 200, body = [FleetLogFile])))]
async fn list_logs(
    State(s): State<Arc<AppState>>,
    headers: HeaderMap,
) -> Result<Json<Vec<FleetLogFile>>, ApiError> {
    let host = s.remote.host();
    let mut out: Vec<FleetLogFile> = local_log_files(&s.log_dir)
        .await?
        .into_iter()
        .map(|f| f.held_by(&host))
        .collect();
    let auth = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(String::from);
    out.extend(s.remote.remote_logs(auth).await);
    Ok(Json(out))
}

/// This daemon's own MCAP files, oldest first.
pub(crate) async fn local_log_files(dir: &std::path::Path) -> Result<Vec<LogFile>, ApiError> {
    let mut out = Vec::new();
    let mut entries = tokio::fs::read_dir(dir).await.map_err(|e| {
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("cannot read the log directory: {e}"),
        )
    })?;
    while let Ok(Some(entry)) = entries.next_entry().await {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(".mcap") {
            let size_bytes = entry.metadata().await.map(|m| m.len()).unwrap_or(0);
            out.push(LogFile { name, size_bytes });
        }
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Downloads an MCAP file (another daemon's, through it, with `?host=HOST`); the file being
/// written comes as a finished snapshot of what is on disk.
#[utoipa::path(get, path = "/api/v1/logs/{name}", params(("name" = String, Path, description = "File name"),
        ("host" = Option<String>, Query, description = "The daemon that holds it, from the log list (default: this one); not a daemon name (1 to 64 letters, digits, '-', '_', '.'): 400")),
    responses((status = 200, description = "the MCAP file; for a file still being written, a finished snapshot of what is on disk (up to the last flush, about `log_flush_s` ago), with `X-Hilare-Log-Snapshot: messages=N`", content_type = "application/octet-stream"),
        (status = 400, body = Problem), (status = 404, body = Problem),
        (status = 503, description = "Too many snapshots or other heavy requests at once; try again after `Retry-After` seconds", body = Problem)))]
async fn get_log(
    State(s): State<Arc<AppState>>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    if !log_name_ok(&name) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("{name:?} is not a log file name"),
        ));
    }
    let log = open_log(&s.log_dir, &name).await?;
    let disposition = format!("attachment; filename=\"{name}\"");
    let mut resp = (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
            (header::CONTENT_LENGTH, log.bytes.to_string()),
        ],
        Body::from_stream(tokio_util::io::ReaderStream::new(
            tokio::io::AsyncReadExt::take(tokio::fs::File::from_std(log.file), log.bytes),
        )),
    )
        .into_response();
    if let Some(messages) = log.snapshot_messages {
        let h = resp.headers_mut();
        h.insert(
            LOG_SNAPSHOT_HEADER,
            HeaderValue::from_str(&format!("messages={messages}"))
                .unwrap_or(HeaderValue::from_static("messages")),
        );
        // The next download of it differs.
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    Ok(resp)
}

/// Marks a download that is a snapshot of a file still being written, with its message count.
pub(crate) const LOG_SNAPSHOT_HEADER: &str = "x-hilare-log-snapshot";

/// A log file ready to be sent, at its start.
pub(crate) struct LogDownload {
    /// The file itself, or its snapshot (unlinked, gone once closed).
    pub file: std::fs::File,
    /// Bytes to send: a finished file never grows, a snapshot is what was written.
    pub bytes: u64,
    /// For a snapshot of a file still being written, the messages it holds.
    pub snapshot_messages: Option<u64>,
}

/// Opens log file `name` of `dir` for download: a finished file as it is, byte for byte;
/// one without its end (the one being written, in each format) as a finished snapshot of
/// what is on disk, made on the bounded pool of heavy work, since it reads the whole file.
pub(crate) async fn open_log(dir: &std::path::Path, name: &str) -> Result<LogDownload, ApiError> {
    use crate::serve::log::recover;
    let path = dir.join(name);
    let not_found = || {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no log file {name}; see GET /api/v1/logs"),
        )
    };
    let opened = {
        let path = path.clone();
        tokio::task::spawn_blocking(move || -> std::io::Result<_> {
            let file = std::fs::File::open(&path)?;
            let bytes = file.metadata()?.len();
            Ok((file, bytes, recover::is_finished(&path)?))
        })
        .await
        .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    };
    let (file, bytes, finished) = match opened {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(not_found()),
        Err(e) => {
            return Err(ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("cannot read the log file {name}: {e}"),
            ))
        }
    };
    if finished {
        return Ok(LogDownload {
            file,
            bytes,
            snapshot_messages: None,
        });
    }
    drop(file);
    let snap = crate::serve::heavy::HEAVY
        .run("a snapshot of a log file being written", move || {
            recover::snapshot(&path, &std::env::temp_dir())
        })
        .await?
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("cannot make a snapshot of the log file {name}, which is still being written: {e:#}"),
            )
        })?;
    Ok(LogDownload {
        file: snap.file,
        bytes: snap.bytes,
        snapshot_messages: Some(snap.messages),
    })
}

/// Refuses `GET /api/v1/logs/{name}?host=HOST` unless `HOST` is a daemon name and `name`
/// a log file name: the fleet bus splices both, as they came, into a Zenoh key, where
/// `*`, `**`, `/` or `?` would address other keys than the one file.
async fn check_log_target(req: Request, next: Next) -> Response {
    // The route takes GET (and HEAD) only: any other method gets its 405 from the router.
    if !matches!(
        *req.method(),
        axum::http::Method::GET | axum::http::Method::HEAD
    ) {
        return next.run(req).await;
    }
    match log_target_problem(req.uri().path(), req.uri().query()) {
        Some(problem) => problem.into_response(),
        None => next.run(req).await,
    }
}

/// Why a log request's `?host=` (and then its file name) may not go on, if it may not.
///
/// The raw text is checked, not a percent-decoded one: that is what the bus uses, and
/// a daemon name has only characters a URL never needs to encode.
fn log_target_problem(path: &str, query: Option<&str>) -> Option<ApiError> {
    let name = path.strip_prefix("/api/v1/logs/")?;
    let mut has_host = false;
    for pair in query.unwrap_or("").split('&') {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        if key != "host" {
            continue;
        }
        has_host = true;
        if super::names::check_name(value).is_err() {
            return Some(ApiError::new(
                StatusCode::BAD_REQUEST,
                format!(
                    "host {value:?} is not a daemon name (1 to 64 letters, digits, '-', '_' or '.', \
                     not percent-encoded); take it from GET /api/v1/logs"
                ),
            ));
        }
    }
    (has_host && !log_name_ok(name)).then(|| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("{name:?} is not a log file name"),
        )
    })
}

/// Whether `name` is an MCAP file name the daemon may serve (no path, no dot file).
pub(crate) fn log_name_ok(name: &str) -> bool {
    name.ends_with(".mcap")
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// The OpenAPI document.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "hilare",
        description = "Ground station for stepper-driven differential-drive robots"
    ),
    paths(
        healthz,
        truth_ws::ground_truth_ws,
        list_robots,
        get_robot,
        put_plan,
        get_plan,
        start,
        stop,
        pause,
        resume,
        put_pose,
        telemetry,
        list_runs,
        get_run,
        list_logs,
        get_log,
        plan_path,
        run_figure,
        run_trail,
        get_plan_waypoints,
        get_reference
    ),
    components(schemas(
        Problem,
        Health,
        RobotView,
        PlanRequest,
        PlanAccepted,
        PlanView,
        super::fleet::UploadView,
        super::fleet::UploadStateView,
        Done,
        Pose,
        RunView,
        LogFile,
        FleetRobotView,
        FleetLogFile,
        WaypointJson,
        ParamsJson,
        PlanPathRequest,
        crate::tools::prm::PlannedPath,
        crate::tools::prm::Arena,
        PlanWaypoints,
        RunTrail,
        crate::tools::paper::Reference,
        crate::tools::paper::PaperRow
    )),
    modifiers(&ProblemResponses)
)]
pub(crate) struct ApiDoc;

/// Documents the errors every operation can answer, all as `application/problem+json`.
struct ProblemResponses;

impl utoipa::Modify for ProblemResponses {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::{Content, Ref, RefOr, ResponseBuilder};
        let problem = |why: &str| {
            RefOr::T(
                ResponseBuilder::new()
                    .description(why)
                    .content(
                        "application/problem+json",
                        Content::new(Some(Ref::from_schema_name("Problem"))),
                    )
                    .build(),
            )
        };
        let every: &[(&str, &str)] = &[
            (
                "400",
                "Malformed request, e.g. a path segment that is not UTF-8",
            ),
            ("401", "This server needs a bearer token"),
            ("414", "Request target too long"),
            (
                "421",
                "Addressed to a host name this daemon does not answer to",
            ),
            ("431", "Request headers too large"),
            (
                "503",
                "Too many connections (or the robot is not connected)",
            ),
        ];
        let changing: &[(&str, &str)] = &[
            ("403", "Sent by a web page of another origin"),
            ("408", "The body did not arrive in time"),
            ("413", "Body too large"),
            ("415", "A body that is not application/json"),
        ];
        for item in doc.paths.paths.values_mut() {
            let ops = [
                (&mut item.get, false),
                (&mut item.put, true),
                (&mut item.post, true),
            ];
            for (op, changes) in ops {
                let Some(op) = op.as_mut() else { continue };
                let responses = &mut op.responses.responses;
                for r in responses.values_mut() {
                    if let RefOr::T(r) = r {
                        // utoipa files `body = Problem` under application/json.
                        let is_problem = r.content.get("application/json").is_some_and(|c| {
                            matches!(&c.schema, Some(RefOr::Ref(x)) if x.ref_location.ends_with("/Problem"))
                        });
                        if is_problem {
                            if let Some(c) = r.content.shift_remove("application/json") {
                                r.content.insert("application/problem+json".into(), c);
                            }
                        }
                    }
                }
                let extra = every.iter().chain(if changes { changing } else { &[] });
                for (code, why) in extra {
                    responses
                        .entry((*code).to_string())
                        .or_insert_with(|| problem(why));
                }
            }
        }
    }
}

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}

async fn fallback() -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "no such endpoint; see GET /api/v1/openapi.json",
    )
}

/// Whether an `Authorization` header value passes this daemon's token check (any, without a token).
pub(crate) fn authorized(s: &AppState, authorization: Option<&str>) -> bool {
    s.token.as_ref().is_none_or(|token| {
        authorization
            .and_then(bearer)
            .is_some_and(|g| constant_time_eq(g.as_bytes(), token.as_bytes()))
    })
}

async fn require_token(State(s): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        if !authorized(&s, given) {
            let mut resp = ApiError::new(
                StatusCode::UNAUTHORIZED,
                "this server needs a bearer token: send Authorization: Bearer <token>",
            )
            .into_response();
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            return resp;
        }
    }
    next.run(req).await
}

/// The token of an `Authorization: Bearer TOKEN` header; the scheme is case-insensitive (RFC 9110 §11.1).
fn bearer(v: &str) -> Option<&str> {
    let (scheme, token) = v.trim().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The whole API.
pub(crate) fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/api/v1/openapi.json", get(openapi))
        .route("/api/v1/robots", get(list_robots))
        .route("/api/v1/robots/{id}", get(get_robot))
        .route("/api/v1/robots/{id}/plan", put(put_plan).get(get_plan))
        .route("/api/v1/robots/{id}/start", post(start))
        .route("/api/v1/robots/{id}/stop", post(stop))
        .route("/api/v1/robots/{id}/pause", post(pause))
        .route("/api/v1/robots/{id}/resume", post(resume))
        .route("/api/v1/robots/{id}/pose", put(put_pose))
        .route("/api/v1/robots/{id}/telemetry", get(telemetry))
        .route(
            "/api/v1/robots/{id}/ground_truth",
            get(truth_ws::ground_truth_ws),
        )
        .route("/api/v1/robots/{id}/runs", get(list_runs))
        .route("/api/v1/robots/{id}/runs/{run_id}", get(get_run))
        .route("/api/v1/logs", get(list_logs))
        .route("/api/v1/logs/{name}", get(get_log))
        .route("/api/v1/plan", post(plan_path))
        .route(
            "/api/v1/robots/{id}/runs/{run_id}/{figure}",
            get(run_figure),
        )
        .route("/api/v1/robots/{id}/runs/{run_id}/trail", get(run_trail))
        .route(
            "/api/v1/robots/{id}/plan/waypoints",
            get(get_plan_waypoints),
        )
        .route("/api/v1/reference", get(get_reference))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        // The robot lookup's remote case: after the token check, before any handler.
        .layer(middleware::from_fn_with_state(state.clone(), remote))
        // Before the bus, which makes a Zenoh key of `?host=`.
        .layer(middleware::from_fn(check_log_target))
        .layer(middleware::from_fn_with_state(state.clone(), require_token))
        .merge(super::web::router())
        .fallback(fallback)
        .with_state(state)
}

#[cfg(test)]
mod tests;
