// hilare's browser UI: draw a path, upload it, watch the robot drive it.
import { call, follow, setToken, ApiError } from "./api.js";
import { pathLength, strokeToWaypoints, crossTrack, closestPaperRow, PAPER } from "./path.js";

const $ = (id) => document.getElementById(id);
const canvas = $("arena");
const ctx = canvas.getContext("2d");

const state = {
  robots: [],
  selected: null,
  robot: null, // last RobotView of the selected robot
  telemetry: null,
  waypoints: [],
  obstacles: [], // rectangles {x0, y0, x1, y1} in mm
  history: [],
  start: { x_mm: 200, y_mm: 200, theta_rad: 0 },
  trail: [],
  plan: null, // waypoints of the plan uploaded or running
  runStart: null,
  view: { scale: 0.9, ox: 60, oy: 0 }, // px per mm, and screen offset of the origin
  mode: "click",
  drag: null,
  stroke: null,
  hover: -1,
  vr: 40,
  unfollow: null,
};

// ---------- view transform ----------
function toScreen(x, y) {
  const r = canvas.getBoundingClientRect();
  return [state.view.ox + x * state.view.scale, r.height - (state.view.oy + y * state.view.scale)];
}
function toWorld(px, py) {
  const r = canvas.getBoundingClientRect();
  return { x_mm: (px - state.view.ox) / state.view.scale, y_mm: (r.height - py - state.view.oy) / state.view.scale };
}
window.hilareDebug = { toScreen, state };

function fit() {
  const r = canvas.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  canvas.width = Math.round(r.width * dpr);
  canvas.height = Math.round(r.height * dpr);
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  // Show about 0..900 × 0..700 mm, the size of the paper's arena for the rectangle.
  state.view.scale = Math.min(r.width / 950, r.height / 750);
  state.view.ox = 30;
  state.view.oy = 30;
  draw();
}

// ---------- drawing ----------
function draw() {
  const r = canvas.getBoundingClientRect();
  ctx.clearRect(0, 0, r.width, r.height);
  drawGrid(r);
  drawObstacles();
  drawPath(state.plan, "#94a3b8", false);
  drawPath(state.waypoints, "#2563eb", true);
  if (state.stroke) {
    ctx.strokeStyle = "#f97316";
    ctx.lineWidth = 2;
    ctx.beginPath();
    state.stroke.forEach((p, i) => { const [x, y] = toScreen(p.x_mm, p.y_mm); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke();
  }
  if (state.trail.length > 1) {
    ctx.strokeStyle = "#16a34a";
    ctx.lineWidth = 2;
    ctx.beginPath();
    state.trail.forEach((p, i) => { const [x, y] = toScreen(p.x_mm, p.y_mm); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke();
  }
  const t = state.telemetry;
  const live = t && state.robot && state.robot.link_state === "up";
  const moving = live && ["running", "paused"].includes(t.state);
  drawRobot(moving ? t.pose : state.start, live ? "#16a34a" : "#64748b");
}

const ROBOT_RADIUS_MM = 37;

function drawObstacles() {
  const all = state.drag && state.drag.kind === "obstacle" ? [...state.obstacles, state.drag.rect] : state.obstacles;
  for (const o of all) {
    const [ax, ay] = toScreen(Math.min(o.x0, o.x1), Math.max(o.y0, o.y1));
    const [bx, by] = toScreen(Math.max(o.x0, o.x1), Math.min(o.y0, o.y1));
    ctx.fillStyle = "#cbd5e1";
    ctx.fillRect(ax, ay, bx - ax, by - ay);
    // The inflated outline the planner keeps the robot's centre out of.
    const m = ROBOT_RADIUS_MM * state.view.scale;
    ctx.setLineDash([4, 3]);
    ctx.strokeStyle = "#94a3b8";
    ctx.strokeRect(ax - m, ay - m, bx - ax + 2 * m, by - ay + 2 * m);
    ctx.setLineDash([]);
  }
  const w = Number($("arena-w").value), h = Number($("arena-h").value);
  if (w > 0 && h > 0) {
    const [ax, ay] = toScreen(0, h), [bx, by] = toScreen(w, 0);
    ctx.strokeStyle = "#475569";
    ctx.strokeRect(ax, ay, bx - ax, by - ay);
  }
}

function obstacleAt(w) {
  return state.obstacles.findIndex((o) => w.x_mm >= Math.min(o.x0, o.x1) && w.x_mm <= Math.max(o.x0, o.x1) && w.y_mm >= Math.min(o.y0, o.y1) && w.y_mm <= Math.max(o.y0, o.y1));
}

function obstaclesChanged() {
  $("obstacle-count").textContent = `${state.obstacles.length} obstacle${state.obstacles.length === 1 ? "" : "s"}`;
  draw();
}

function drawGrid(r) {
  const s = state.view.scale;
  const step = s * 10 > 8 ? 10 : 50;
  const w0 = toWorld(0, r.height), w1 = toWorld(r.width, 0);
  for (let x = Math.floor(w0.x_mm / step) * step; x <= w1.x_mm; x += step) {
    const [px] = toScreen(x, 0);
    ctx.strokeStyle = x % 100 === 0 ? "#d4d9e1" : "#eef1f5";
    ctx.beginPath(); ctx.moveTo(px, 0); ctx.lineTo(px, r.height); ctx.stroke();
  }
  for (let y = Math.floor(w0.y_mm / step) * step; y <= w1.y_mm; y += step) {
    const [, py] = toScreen(0, y);
    ctx.strokeStyle = y % 100 === 0 ? "#d4d9e1" : "#eef1f5";
    ctx.beginPath(); ctx.moveTo(0, py); ctx.lineTo(r.width, py); ctx.stroke();
  }
  ctx.fillStyle = "#64748b";
  ctx.font = "11px system-ui";
  for (let x = Math.ceil(w0.x_mm / 100) * 100; x <= w1.x_mm; x += 100) {
    const [px, py] = toScreen(x, 0);
    ctx.fillText(`${x}`, px + 2, Math.min(py - 2, r.height - 2));
  }
  for (let y = Math.ceil(w0.y_mm / 100) * 100; y <= w1.y_mm; y += 100) {
    const [px, py] = toScreen(0, y);
    ctx.fillText(`${y}`, Math.max(px + 2, 2), py - 2);
  }
}

function drawPath(points, color, editable) {
  if (!points || !points.length) return;
  ctx.strokeStyle = color;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  points.forEach((p, i) => { const [x, y] = toScreen(p.x_mm, p.y_mm); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  ctx.stroke();
  points.forEach((p, i) => {
    const [x, y] = toScreen(p.x_mm, p.y_mm);
    ctx.fillStyle = editable && i === state.hover ? "#dc2626" : color;
    ctx.beginPath(); ctx.arc(x, y, editable ? 4.5 : 3, 0, 2 * Math.PI); ctx.fill();
    if (editable && points.length <= 60) {
      ctx.fillStyle = "#1e3a8a";
      ctx.font = "10px system-ui";
      ctx.fillText(String(i), x + 6, y - 6);
    }
  });
}

function drawRobot(p, color) {
  const [x, y] = toScreen(p.x_mm, p.y_mm);
  const r = Math.max(6, 37 * state.view.scale);
  ctx.save();
  ctx.translate(x, y);
  ctx.rotate(-p.theta_rad);
  ctx.fillStyle = color + "33";
  ctx.strokeStyle = color;
  ctx.lineWidth = 2;
  ctx.beginPath(); ctx.arc(0, 0, r, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  ctx.beginPath(); ctx.moveTo(r, 0); ctx.lineTo(-r * 0.4, r * 0.5); ctx.lineTo(-r * 0.4, -r * 0.5); ctx.closePath();
  ctx.fillStyle = color; ctx.fill();
  ctx.restore();
  // Heading handle, for setting the start heading by dragging.
  const [hx, hy] = headingHandle();
  ctx.fillStyle = "#f59e0b";
  ctx.beginPath(); ctx.arc(hx, hy, 4, 0, 2 * Math.PI); ctx.fill();
}

function headingHandle() {
  const [x, y] = toScreen(state.start.x_mm, state.start.y_mm);
  const d = Math.max(14, 37 * state.view.scale) + 10;
  return [x + d * Math.cos(state.start.theta_rad), y - d * Math.sin(state.start.theta_rad)];
}

// ---------- editing ----------
function remember() {
  state.history.push(JSON.stringify(state.waypoints));
  if (state.history.length > 200) state.history.shift();
}
function changed() {
  const n = state.waypoints.length;
  const len = pathLength(state.waypoints, state.start);
  $("count").textContent = String(n);
  $("length").textContent = `${len.toFixed(0)} mm`;
  $("duration").textContent = `${(len / state.vr).toFixed(1)} s at ${state.vr} mm/s`;
  draw();
}
function hit(px, py) {
  for (let i = state.waypoints.length - 1; i >= 0; i--) {
    const [x, y] = toScreen(state.waypoints[i].x_mm, state.waypoints[i].y_mm);
    if (Math.hypot(px - x, py - y) < 8) return i;
  }
  return -1;
}
function onRobot(px, py) {
  const [x, y] = toScreen(state.start.x_mm, state.start.y_mm);
  return Math.hypot(px - x, py - y) < Math.max(10, 37 * state.view.scale);
}
function local(e) {
  const r = canvas.getBoundingClientRect();
  return [e.clientX - r.left, e.clientY - r.top];
}

canvas.addEventListener("contextmenu", (e) => {
  e.preventDefault();
  if (state.mode === "obstacle") {
    const k = obstacleAt(toWorld(...local(e)));
    if (k >= 0) { state.obstacles.splice(k, 1); obstaclesChanged(); }
    return;
  }
  const i = hit(...local(e));
  if (i >= 0) { remember(); state.waypoints.splice(i, 1); changed(); }
});
canvas.addEventListener("pointerdown", (e) => {
  const [px, py] = local(e);
  canvas.setPointerCapture(e.pointerId);
  if (e.button === 1 || state.mode === "pan") { state.drag = { kind: "pan", px, py }; return; }
  if (e.button !== 0) return;
  const [hx, hy] = headingHandle();
  if (Math.hypot(px - hx, py - hy) < 8) { state.drag = { kind: "heading" }; return; }
  // On the robot: a drag moves the start pose, a plain click still adds a waypoint there.
  if (onRobot(px, py) && hit(px, py) < 0 && state.mode === "click") { state.drag = { kind: "robot", px, py, moved: false }; return; }
  if (state.mode === "draw") { state.stroke = [toWorld(px, py)]; return; }
  if (state.mode === "obstacle") {
    const w = toWorld(px, py);
    state.drag = { kind: "obstacle", rect: { x0: Math.round(w.x_mm), y0: Math.round(w.y_mm), x1: Math.round(w.x_mm), y1: Math.round(w.y_mm) } };
    return;
  }
  const i = hit(px, py);
  if (i >= 0) { remember(); state.drag = { kind: "point", i }; return; }
  remember();
  const w = toWorld(px, py);
  state.waypoints.push({ x_mm: Math.round(w.x_mm), y_mm: Math.round(w.y_mm) });
  changed();
});
canvas.addEventListener("pointermove", (e) => {
  const [px, py] = local(e);
  const d = state.drag;
  if (state.stroke) { state.stroke.push(toWorld(px, py)); draw(); return; }
  if (!d) { const h = hit(px, py); if (h !== state.hover) { state.hover = h; draw(); } return; }
  const w = toWorld(px, py);
  if (d.kind === "pan") { state.view.ox += px - d.px; state.view.oy -= py - d.py; d.px = px; d.py = py; draw(); }
  else if (d.kind === "obstacle") { d.rect.x1 = Math.round(w.x_mm); d.rect.y1 = Math.round(w.y_mm); draw(); }
  else if (d.kind === "point") { state.waypoints[d.i] = { x_mm: Math.round(w.x_mm), y_mm: Math.round(w.y_mm) }; changed(); }
  else if (d.kind === "robot") {
    if (!d.moved && Math.hypot(px - d.px, py - d.py) < 4) return;
    d.moved = true;
    state.start = { ...state.start, x_mm: Math.round(w.x_mm), y_mm: Math.round(w.y_mm) };
    changed();
  }
  else if (d.kind === "heading") {
    state.start = { ...state.start, theta_rad: Math.round(Math.atan2(w.y_mm - state.start.y_mm, w.x_mm - state.start.x_mm) * 1000) / 1000 };
    draw();
  }
});
canvas.addEventListener("pointerup", async () => {
  const d = state.drag;
  state.drag = null;
  if (d && d.kind === "obstacle") {
    const r = d.rect;
    if (Math.abs(r.x1 - r.x0) >= 5 && Math.abs(r.y1 - r.y0) >= 5) state.obstacles.push(r);
    obstaclesChanged();
    return;
  }
  if (state.stroke) {
    const pts = strokeToWaypoints(state.stroke, Number($("spacing").value) || 20, Number($("tolerance").value) || 0);
    state.stroke = null;
    if (pts.length) { remember(); state.waypoints.push(...pts); }
    changed();
    return;
  }
  if (d && d.kind === "robot" && !d.moved) {
    remember();
    const w = toWorld(d.px, d.py);
    state.waypoints.push({ x_mm: Math.round(w.x_mm), y_mm: Math.round(w.y_mm) });
    changed();
    return;
  }
  if (d && (d.kind === "robot" || d.kind === "heading")) await setPose();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  const [px, py] = local(e);
  const before = toWorld(px, py);
  state.view.scale = Math.min(20, Math.max(0.05, state.view.scale * (e.deltaY < 0 ? 1.15 : 1 / 1.15)));
  const [sx, sy] = toScreen(before.x_mm, before.y_mm);
  state.view.ox += px - sx;
  state.view.oy -= py - sy;
  draw();
}, { passive: false });
canvas.addEventListener("keydown", (e) => {
  if ((e.key === "Delete" || e.key === "Backspace") && state.hover >= 0) {
    remember(); state.waypoints.splice(state.hover, 1); state.hover = -1; changed();
  }
  if (e.key === "z" && (e.ctrlKey || e.metaKey)) undo();
});
document.querySelectorAll('input[name="mode"]').forEach((r) => r.addEventListener("change", () => {
  state.mode = r.value;
  canvas.style.cursor = state.mode === "pan" ? "grab" : "crosshair";
}));

function undo() {
  const prev = state.history.pop();
  if (prev !== undefined) { state.waypoints = JSON.parse(prev); changed(); }
}
$("undo").onclick = undo;
$("clear").onclick = () => { remember(); state.waypoints = []; changed(); };
$("save").onclick = () => {
  const blob = new Blob([JSON.stringify({ waypoints: state.waypoints }, null, 1)], { type: "application/json" });
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = "waypoints.json";
  a.click();
  URL.revokeObjectURL(a.href);
};
$("load").onchange = async (e) => {
  const file = e.target.files[0];
  if (!file) return;
  try {
    const data = JSON.parse(await file.text());
    if (!Array.isArray(data.waypoints)) throw new Error('no "waypoints" array');
    const ok = data.waypoints.every((w) => Number.isFinite(w.x_mm) && Number.isFinite(w.y_mm));
    if (!ok) throw new Error("every waypoint needs numbers x_mm and y_mm");
    remember();
    state.waypoints = data.waypoints.map((w) => ({ x_mm: w.x_mm, y_mm: w.y_mm }));
    changed();
    clearError();
  } catch (err) {
    showError(`${file.name} is not a waypoint file: ${err.message}`);
  }
  e.target.value = "";
};

$("clear-obstacles").onclick = () => { state.obstacles = []; obstaclesChanged(); };
$("arena-w").onchange = $("arena-h").onchange = draw;
$("plan-path").onclick = () => act(async () => {
  const goal = state.waypoints[state.waypoints.length - 1];
  if (!goal) throw new Error("click the goal first: the path runs from the robot to the last waypoint");
  const arena = {
    bounds: { x_min_mm: 0, y_min_mm: 0, x_max_mm: Number($("arena-w").value), y_max_mm: Number($("arena-h").value) },
    robot_radius_mm: ROBOT_RADIUS_MM,
    obstacles: state.obstacles.map((o) => ({ polygon: [
      { x_mm: Math.min(o.x0, o.x1), y_mm: Math.min(o.y0, o.y1) }, { x_mm: Math.max(o.x0, o.x1), y_mm: Math.min(o.y0, o.y1) },
      { x_mm: Math.max(o.x0, o.x1), y_mm: Math.max(o.y0, o.y1) }, { x_mm: Math.min(o.x0, o.x1), y_mm: Math.max(o.y0, o.y1) },
    ] })),
  };
  const r = await call("POST", "/api/v1/plan", { arena, from: { x_mm: state.start.x_mm, y_mm: state.start.y_mm }, to: goal });
  remember();
  state.waypoints = r.waypoints;
  changed();
  return r;
});

// ---------- talking to the daemon ----------
function showError(msg) { const el = $("error"); el.textContent = msg; el.hidden = false; }
function clearError() { $("error").hidden = true; }
async function act(fn) {
  try { const r = await fn(); clearError(); return r; }
  catch (e) { showError(e instanceof ApiError ? e.message : String(e)); return undefined; }
}
const rid = () => encodeURIComponent(state.selected);

async function setPose() {
  await act(() => call("PUT", `/api/v1/robots/${rid()}/pose`, state.start));
}
$("upload").onclick = () => act(async () => {
  const start = $("start-after").checked;
  const body = { waypoints: state.waypoints, start };
  const r = await call("PUT", `/api/v1/robots/${rid()}/plan`, body);
  state.plan = state.waypoints.slice();
  $("progress").hidden = false;
  $("progress").value = 0;
  return r;
});
for (const cmd of ["start", "pause", "resume", "stop"]) {
  $(cmd).onclick = () => act(async () => {
    if (cmd === "start") { state.trail = []; state.runStart = null; }
    return call("POST", `/api/v1/robots/${rid()}/${cmd}`);
  });
}
$("token").value = localStorage.getItem("hilare-token") || "";
$("token").onchange = () => { setToken($("token").value.trim()); refresh(); select(state.selected); };

function fmt(x, d = 1) { return Number.isFinite(x) ? x.toFixed(d) : "–"; }

function showRobot(r) {
  state.robot = r;
  if (Number.isFinite(r.v_r_mm_s) && r.v_r_mm_s > 0 && r.v_r_mm_s !== state.vr) {
    // The plan's duration is shown at the selected robot's own reference velocity.
    state.vr = r.v_r_mm_s;
    changed();
  }
  $("robot-id").textContent = r.id;
  $("link").textContent = r.link_state + (r.link_error ? ` — ${r.link_error}` : "");
  $("link").className = r.link_state === "up" ? "" : "bad";
  $("firmware").textContent = r.firmware ? `${r.firmware} (protocol ${r.protocol_version}, capacity ${r.plan_capacity})` : "–";
  const p = r.plan;
  // A failed upload leaves the robot's previous plan in place: say so beside it.
  const lu = p && p.last_upload;
  const lastFailed = lu && lu.state === "failed" && lu.plan_id !== p.plan_id ? `; the last upload (plan ${lu.plan_id}) failed — ${lu.error}` : "";
  $("plan-state").textContent = p ? `${p.state}${p.error ? ` — ${p.error}` : ""} (${p.waypoints_acked}/${p.waypoints_total})${lastFailed}` : "none";
  if (p) {
    $("progress").max = Math.max(1, p.waypoints_total);
    $("progress").value = p.waypoints_acked;
    $("progress").hidden = p.state !== "uploading" && p.waypoints_acked === p.waypoints_total;
    if (p.state === "failed") showError(`upload failed: ${p.error}`);
    else if (lastFailed) showError(`upload of plan ${lu.plan_id} failed: ${lu.error}; the robot kept plan ${p.plan_id}`);
  }
  if (r.link_state !== "up") showError(`robot ${r.id}: link ${r.link_state}${r.link_error ? ` — ${r.link_error}` : ""}`);
}

function onTelemetry(t) {
  state.telemetry = t;
  // While the robot stands still its pose is the start of the next run: keep
  // the draggable start marker on it (except mid-drag).
  if (!["running", "paused"].includes(t.state) && !(state.drag && ["robot", "heading"].includes(state.drag.kind))) {
    state.start = { x_mm: Math.round(t.pose.x_mm), y_mm: Math.round(t.pose.y_mm), theta_rad: Math.round(t.pose.theta_rad * 1000) / 1000 };
  }
  $("pose").textContent = `(${fmt(t.pose.x_mm)}, ${fmt(t.pose.y_mm)}) mm, ${fmt(t.pose.theta_rad, 3)} rad`;
  $("velocity").textContent = `${fmt(t.v_mm_s)} mm/s, ${fmt(t.omega_rad_s, 3)} rad/s`;
  $("waypoint").textContent = `${t.waypoint_index} (${t.state})`;
  if (t.state === "running") {
    if (!state.runStart) state.runStart = { x_mm: t.pose.x_mm, y_mm: t.pose.y_mm };
    const last = state.trail[state.trail.length - 1];
    if (!last || Math.hypot(last.x_mm - t.pose.x_mm, last.y_mm - t.pose.y_mm) > 1) state.trail.push({ x_mm: t.pose.x_mm, y_mm: t.pose.y_mm });
    const plan = state.plan || [];
    const i = Math.min(t.waypoint_index, plan.length - 1);
    if (i >= 0) {
      const a = i === 0 ? state.runStart : plan[i - 1];
      $("xte").textContent = `${fmt(crossTrack(t.pose, a, plan[i]), 2)} mm`;
    }
  }
  draw();
}

function showRun(run) {
  const ours = closestPaperRow(run.waypoints || (state.plan ? state.plan.length : 4));
  const rows = [`<tr class="ours"><td>This run (#${run.run_id}, ${run.end_state || "running"})</td><td>${fmt(run.avg_cross_track_error_mm, 2)} mm</td><td>${fmt(run.avg_linear_velocity_error_mm_s, 2)} mm/s</td></tr>`];
  const g = run.ground_truth;
  if (g) {
    // Odometry cannot see slip: the tracker's figures are the ones to hold against the paper's camera.
    rows.push(`<tr class="ours"><td>This run against ground truth (${g.samples} poses; odometry drift ${fmt(g.odometry_drift_mm, 1)} mm)</td><td>${fmt(g.avg_cross_track_error_mm, 2)} mm</td><td>${fmt(g.avg_linear_velocity_error_mm_s, 2)} mm/s</td></tr>`);
  }
  for (const p of PAPER) {
    rows.push(`<tr${p === ours ? ' class="ours"' : ""}><td>Paper: ${p.kind} (${p.waypoints} waypoints)</td><td>${p.xte} mm</td><td>${p.verr} mm/s</td></tr>`);
  }
  $("result-body").innerHTML = rows.join("");
  $("result").hidden = false;
}

async function loadRuns() {
  const runs = await act(() => call("GET", `/api/v1/robots/${rid()}/runs`));
  if (!runs) return;
  $("runs").innerHTML = runs.slice().reverse().map((r) => `<tr><td>${r.run_id}</td><td>${fmt(r.avg_cross_track_error_mm, 2)}</td><td>${fmt(r.avg_linear_velocity_error_mm_s, 2)}</td><td>${fmt(r.duration_s)}</td><td>${r.end_state || "running"}</td><td><a href="/api/v1/logs/${encodeURIComponent(r.log_file)}" download>MCAP</a></td></tr>`).join("");
}

function onStream(ev) {
  if (ev.type === "telemetry") onTelemetry(ev);
  else if (ev.type === "run") { showRun(ev); loadRuns(); }
  else if (ev.type === "plan" && ev.state === "running") { refreshSelected(); loadRuns(); }
  else if (ev.type === "plan" || ev.type === "link") refreshSelected();
}

async function refreshSelected() {
  if (!state.selected) return;
  try {
    const r = await call("GET", `/api/v1/robots/${rid()}`);
    showRobot(r);
  } catch (e) {
    showError(e.message);
  }
}

async function refresh() {
  try {
    const robots = await call("GET", "/api/v1/robots");
    state.robots = robots;
    const nav = $("robots");
    nav.innerHTML = "";
    for (const r of robots) {
      const b = document.createElement("button");
      b.innerHTML = `<span class="badge ${r.link_state}"></span>${r.id}`;
      b.className = r.id === state.selected ? "selected" : "";
      b.onclick = () => select(r.id);
      nav.appendChild(b);
    }
    if (!state.selected && robots.length) select(robots[0].id);
  } catch (e) {
    showError(e.message);
  }
}

function select(id) {
  if (!id) return;
  state.selected = id;
  state.trail = [];
  if (state.unfollow) state.unfollow();
  state.unfollow = follow(id, onStream, (ok) => { if (!ok) showError(`lost the live stream of ${id}; reconnecting`); });
  refresh();
  refreshSelected();
  loadRuns();
}

window.addEventListener("resize", fit);
fit();
changed();
refresh();
setInterval(() => { refresh(); refreshSelected(); }, 2000);
