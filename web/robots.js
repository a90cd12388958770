// The robots as the daemon reports them: each with its colour, the plan it holds, its trail,
// the robot buttons (updated in place) and the selected robot's panel and controls.

import { call, follow, robotPath } from "./api.js";
import { $, el, fmt, enable } from "./ui.js";
import { crossTrack } from "./path.js";

const COLORS = ["#16a34a", "#9333ea", "#ea580c", "#0891b2", "#db2777", "#ca8a04", "#4f46e5", "#65a30d"];
const MOVING = ["running", "paused"];

/** Keeps a point each time the robot has moved more than 1 mm, as the live trail does. */
function thin(points) {
  const out = [];
  for (const p of points) {
    const last = out[out.length - 1];
    if (!last || Math.hypot(last.x_mm - p.x_mm, last.y_mm - p.y_mm) > 1) out.push(p);
  }
  return out;
}

/** One robot as the UI knows it. */
class RobotModel {
  constructor(id, color) {
    this.id = id;
    this.color = color;
    this.view = null; // the last RobotView
    this.telemetry = null;
    this.plan = null; // {plan_id, waypoints} the robot holds
    this.planFetching = null;
    this.trail = []; // poses of the current (or last) run
    this.lastState = undefined;
    this.streaming = false;
    this.streamedAt = 0; // when the stream last brought plan or link news
    this.gone = false; // no longer in the daemon's list: its daemon left the fleet's bus
  }

  live() {
    return Boolean(!this.gone && this.view && this.view.link_state === "up");
  }

  /** The button's tooltip: the robot, the daemon that drives it, its link. */
  describe() {
    const v = this.view;
    const where = v.host ? ` on ${v.host}` : "";
    if (this.gone) return `${this.id}${where}: gone, its daemon left the fleet`;
    return `${this.id}${where}: link ${v.link_state}`;
  }

  /** The run state the robot reports, from its latest telemetry. */
  runState() {
    return this.telemetry ? this.telemetry.state : null;
  }

  moving() {
    return MOVING.includes(this.runState());
  }

  /** Adds a telemetry sample to the trail; a run that starts (not a resume) begins a new one. */
  track(t) {
    this.telemetry = t;
    if (t.state === "running" && this.lastState !== undefined && !MOVING.includes(this.lastState)) this.trail = [];
    this.lastState = t.state;
    if (t.state !== "running") return;
    const last = this.trail[this.trail.length - 1];
    if (!last || Math.hypot(last.x_mm - t.pose.x_mm, last.y_mm - t.pose.y_mm) > 1) this.trail.push({ x_mm: t.pose.x_mm, y_mm: t.pose.y_mm });
  }
}

export class Fleet {
  /** `hooks`: changed() to redraw, panel() after the selected robot's figures change,
   *  runs(robot, run) when a run starts or ends, planLoaded(robot), selected(robot), error(message),
   *  relist() when the list may have changed and should be read now. */
  constructor(hooks) {
    this.hooks = hooks;
    this.robots = new Map();
    this.selected = null;
    this.unfollow = null;
    this.streamUp = true;
    this.pollError = null; // why the last poll failed, while it fails
  }

  get current() {
    return this.selected ? this.robots.get(this.selected) : null;
  }

  /** Polls every robot: views, poses (trails of the robots not streamed), the plans they hold. */
  async refresh() {
    const asked = performance.now();
    const views = await call("GET", "/api/v1/robots");
    const nav = $("robots");
    const listed = new Set(views.map((v) => v.id));
    // A robot of another daemon that has left the bus drops out of the list: shown gone, not forgotten.
    for (const r of this.robots.values()) {
      if (listed.has(r.id) || r.gone) continue;
      r.gone = true;
      r.button.firstChild.className = "badge gone";
      r.button.title = r.describe();
    }
    views.forEach((v, i) => {
      let r = this.robots.get(v.id);
      const fresh = !r;
      if (fresh) {
        r = new RobotModel(v.id, COLORS[i % COLORS.length]);
        r.lastState = v.telemetry ? v.telemetry.state : undefined;
        this.robots.set(v.id, r);
        r.button = el("button", { type: "button", onclick: () => this.select(v.id) }, el("span", { class: "badge" }), v.id);
        r.button.style.setProperty("--robot", r.color);
        nav.append(r.button);
      }
      // The stream's plan and link news may be newer than this answer: keep them.
      if (r.view && r.streamedAt > asked) {
        v.plan = r.view.plan;
        v.link_state = r.view.link_state;
        v.link_error = r.view.link_error;
      }
      r.view = v;
      r.gone = false;
      // The selected robot's samples come from its stream, or from here while that is down.
      if ((!r.streaming || !this.streamUp) && v.telemetry) r.track(v.telemetry);
      this.syncPlan(r);
      if (fresh) this.restoreTrail(r);
      r.button.firstChild.className = `badge ${v.link_state}`;
      r.button.classList.toggle("selected", v.id === this.selected);
      r.button.setAttribute("aria-pressed", String(v.id === this.selected));
      r.button.title = r.describe();
    });
    if (!this.selected && views.length) this.select(views[0].id);
    this.hooks.changed();
    if (this.current) this.hooks.panel();
  }

  /** Fetches the waypoints of the plan the robot holds when its id changes. */
  syncPlan(r) {
    const id = r.view && r.view.plan ? r.view.plan.plan_id : null;
    if (id === null) { r.plan = null; return; }
    if ((r.plan && r.plan.plan_id === id) || r.planFetching === id) return;
    r.planFetching = id;
    call("GET", robotPath(r.id, "/plan/waypoints"))
      .then((p) => { r.plan = p; this.hooks.planLoaded(r); })
      .catch((e) => this.hooks.error(`plan of ${r.id}: ${e.message}`))
      .finally(() => { r.planFetching = null; });
  }

  /** The trail of the robot's latest run, read back from its log, so a reload shows it again. */
  async restoreTrail(r) {
    try {
      // The newest run only: a page of one.
      const runs = await call("GET", robotPath(r.id, "/runs?limit=1"));
      const last = runs[runs.length - 1];
      if (!last) return;
      const before = r.trail.length;
      const t = await call("GET", robotPath(r.id, `/runs/${last.run_id}/trail`));
      // Samples streamed meanwhile continue the logged path (the log is up to a second behind).
      const driven = thin(t.driven);
      if (last.active) r.trail = driven.concat(r.trail);
      else if (before === 0 && !r.moving()) r.trail = driven;
      this.hooks.changed();
      this.hooks.runs(r, null);
    } catch {
      // A run whose log is gone or not yet flushed has no trail to restore; live samples still draw one.
    }
  }

  select(id) {
    if (!id || !this.robots.has(id) || id === this.selected) return;
    const prev = this.current;
    if (prev) prev.streaming = false;
    if (this.unfollow) this.unfollow();
    this.selected = id;
    const r = this.current;
    r.streaming = true;
    this.streamUp = true;
    this.unfollow = follow(id, (ev) => this.onStream(r, ev), (ok) => { this.streamUp = ok; this.hooks.panel(); });
    for (const m of this.robots.values()) {
      m.button.classList.toggle("selected", m.id === id);
      m.button.setAttribute("aria-pressed", String(m.id === id));
    }
    this.hooks.selected(r);
    this.hooks.panel();
    this.hooks.changed();
  }

  onStream(r, ev) {
    if (ev.type === "telemetry") {
      r.track(ev);
      if (r.view) r.view.telemetry = ev;
      this.hooks.changed();
      this.hooks.panel();
    } else if (ev.type === "plan") {
      r.streamedAt = performance.now();
      if (r.view) r.view.plan = ev;
      this.syncPlan(r);
      this.hooks.panel();
      if (ev.state === "running") this.hooks.runs(r, null);
    } else if (ev.type === "run") {
      this.hooks.runs(r, ev);
    } else if (ev.type === "link") {
      r.streamedAt = performance.now();
      if (r.view) { r.view.link_state = ev.state; r.view.link_error = ev.error; }
      this.hooks.panel();
      // A robot whose daemon left the bus leaves the list: read it now, not at the next poll.
      if (ev.state === "down") this.hooks.relist();
    }
  }

  /** The cross-track error now, against the plan the robot holds. */
  crossTrack(r) {
    const t = r.telemetry;
    const plan = r.plan ? r.plan.waypoints : [];
    if (!t || !MOVING.includes(t.state) || !plan.length) return null;
    const i = Math.min(t.waypoint_index, plan.length - 1);
    const a = i === 0 ? r.trail[0] : plan[i - 1];
    return a ? crossTrack(t.pose, a, plan[i]) : null;
  }
}

/** What stands in the way of each control of robot `r`, or "" when it can act. */
export function controlReasons(r, draftCount, streamUp = true) {
  const why = { upload: "", start: "", pause: "", resume: "", stop: "" };
  if (!r || !r.view) {
    for (const k of Object.keys(why)) why[k] = "no robot selected";
    return why;
  }
  const v = r.view;
  if (r.gone) {
    const gone = `robot ${v.id} is gone: its daemon${v.host ? ` ${v.host}` : ""} left the fleet`;
    for (const k of Object.keys(why)) why[k] = gone;
    return why;
  }
  if (v.link_state !== "up") {
    const down = `robot ${v.id} is not connected (link ${v.link_state})`;
    for (const k of Object.keys(why)) why[k] = down;
    return why;
  }
  const run = r.runState();
  const plan = v.plan;
  const uploading = plan && plan.state === "uploading";
  // Without telemetry, or with its stream down, the robot's state is uncertain: Stop stays available.
  const unknown = run === null || !streamUp;
  if (!draftCount) why.upload = "draw or load a path first";
  else if (uploading) why.upload = "an upload is under way";
  if (!plan) why.start = "upload a plan first";
  else if (plan.state === "failed") why.start = "the upload failed; upload again";
  else if (uploading) why.start = "wait for the upload to finish";
  else if (MOVING.includes(run)) why.start = `the robot is ${run}; stop it first`;
  if (run !== "running") why.pause = "nothing is running";
  if (run !== "paused") why.resume = "nothing is paused";
  if (!unknown && !MOVING.includes(run) && !(plan && MOVING.includes(plan.state))) why.stop = "no run to stop";
  return why;
}

/** Fills the selected robot's panel. */
export function showPanel(fleet, draftCount) {
  const r = fleet.current;
  const v = r && r.view;
  for (const [cmd, reason] of Object.entries(controlReasons(r, draftCount, fleet.streamUp))) enable($(cmd), reason);
  const notice = $("notice");
  if (!v) {
    notice.textContent = fleet.pollError || "";
    notice.hidden = !fleet.pollError;
    return;
  }
  $("robot-id").textContent = v.id;
  $("robot-id").style.color = r.color;
  $("host").textContent = v.host || "–";
  $("link").textContent = r.gone
    ? `gone — daemon ${v.host || "?"}, which drives it, left the fleet`
    : v.link_state + (v.link_error ? ` — ${v.link_error}` : "");
  $("link").className = r.live() ? "" : "bad";
  $("firmware").textContent = v.firmware ? `${v.firmware} (protocol ${v.protocol_version}, capacity ${v.plan_capacity})` : "–";
  const t = r.telemetry;
  $("pose").textContent = t ? `(${fmt(t.pose.x_mm)}, ${fmt(t.pose.y_mm)}) mm, ${fmt(t.pose.theta_rad, 3)} rad` : "–";
  $("velocity").textContent = t ? `${fmt(t.v_mm_s)} mm/s, ${fmt(t.omega_rad_s, 3)} rad/s` : "–";
  $("waypoint").textContent = t ? `${t.waypoint_index} (${t.state})` : "–";
  const xte = fleet.crossTrack(r);
  if (xte !== null) $("xte").textContent = `${fmt(xte, 2)} mm`;
  else if (!r.moving()) $("xte").textContent = "–";
  const p = v.plan;
  // A failed upload leaves the robot's previous plan in place: say so beside it.
  const lu = p && p.last_upload;
  const lastFailed = lu && lu.state === "failed" && lu.plan_id !== p.plan_id ? `; the last upload (plan ${lu.plan_id}) failed — ${lu.error}` : "";
  $("plan-state").textContent = p ? `${p.state}${p.error ? ` — ${p.error}` : ""} (${p.waypoints_acked}/${p.waypoints_total})${lastFailed}` : "none";
  const progress = $("progress");
  progress.max = Math.max(1, p ? p.waypoints_total : 1);
  progress.value = p ? p.waypoints_acked : 0;
  progress.hidden = !p || p.state !== "uploading";
  // Conditions of the robot, not of an action: shown while they last, gone when they end.
  const notes = fleet.pollError ? [fleet.pollError] : [];
  if (r.gone) notes.push(`robot ${v.id} is gone: its daemon ${v.host || ""} left the fleet; it comes back when that daemon does`);
  else if (v.link_state !== "up") notes.push(`robot ${v.id}: link ${v.link_state}${v.link_error ? ` — ${v.link_error}` : ""}`);
  if (!fleet.streamUp) notes.push(`lost the live stream of ${v.id}; reconnecting`);
  if (p && p.state === "failed") notes.push(`upload failed: ${p.error}`);
  else if (lastFailed) notes.push(`upload of plan ${lu.plan_id} failed: ${lu.error}; the robot kept plan ${p.plan_id}`);
  if (v.log_error) notes.push(`the log is not being written: ${v.log_error}`);
  notice.textContent = notes.join("\n");
  notice.hidden = notes.length === 0;
}
