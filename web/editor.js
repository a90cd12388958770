// Editing on the canvas: waypoints (click, drag, delete, freehand), obstacles, the start
// pose and its heading, panning and zooming. Holds only what the user is editing.

import { strokeToWaypoints, firstHeading } from "./path.js";

const round = (w) => ({ x_mm: Math.round(w.x_mm), y_mm: Math.round(w.y_mm) });

export class Editor {
  /** `hooks`: changed() after any edit, setPose(start) when the user places the robot,
   *  canPlace() whether the start pose may be moved now, radiusMm(), spacing(), tolerance(). */
  constructor(canvas, view, hooks) {
    this.canvas = canvas;
    this.view = view;
    this.hooks = hooks;
    this.waypoints = [];
    this.obstacles = []; // rectangles {x0, y0, x1, y1}, mm
    this.history = [];
    this.start = null; // {x_mm, y_mm, theta_rad}: the selected robot's pose while it stands
    this.mode = "click";
    this.drag = null;
    this.stroke = null;
    this.hover = -1;
    this.listen();
  }

  /** Whether the user is moving the start pose (telemetry must not move it under them). */
  placing() {
    return Boolean(this.drag && (this.drag.kind === "robot" || this.drag.kind === "heading"));
  }

  remember() {
    this.history.push(JSON.stringify(this.waypoints));
    if (this.history.length > 200) this.history.shift();
  }

  undo() {
    const prev = this.history.pop();
    if (prev !== undefined) { this.waypoints = JSON.parse(prev); this.hooks.changed(); }
  }

  clear() {
    this.remember();
    this.waypoints = [];
    this.hooks.changed();
  }

  replace(waypoints) {
    this.remember();
    this.waypoints = waypoints.map((w) => ({ x_mm: w.x_mm, y_mm: w.y_mm }));
    this.hooks.changed();
  }

  obstacleAt(w) {
    return this.obstacles.findIndex((o) => w.x_mm >= Math.min(o.x0, o.x1) && w.x_mm <= Math.max(o.x0, o.x1)
      && w.y_mm >= Math.min(o.y0, o.y1) && w.y_mm <= Math.max(o.y0, o.y1));
  }

  /** Obstacles to draw, with the one being dragged out. */
  drawnObstacles() {
    return this.drag && this.drag.kind === "obstacle" ? [...this.obstacles, this.drag.rect] : this.obstacles;
  }

  hit(px, py, slop) {
    for (let i = this.waypoints.length - 1; i >= 0; i--) {
      const [x, y] = this.view.toScreen(this.waypoints[i].x_mm, this.waypoints[i].y_mm);
      if (Math.hypot(px - x, py - y) < slop) return i;
    }
    return -1;
  }

  onRobot(px, py) {
    if (!this.start) return false;
    const [x, y] = this.view.toScreen(this.start.x_mm, this.start.y_mm);
    return Math.hypot(px - x, py - y) < Math.max(12, this.hooks.radiusMm() * this.view.scale);
  }

  local(e) {
    const r = this.canvas.getBoundingClientRect();
    return [e.clientX - r.left, e.clientY - r.top];
  }

  listen() {
    const c = this.canvas;
    c.addEventListener("contextmenu", (e) => this.contextMenu(e));
    c.addEventListener("pointerdown", (e) => this.down(e));
    c.addEventListener("pointermove", (e) => this.move(e));
    c.addEventListener("pointerup", () => this.up());
    c.addEventListener("pointercancel", () => { this.drag = null; this.stroke = null; this.hooks.changed(); });
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.view.zoom(...this.local(e), e.deltaY < 0 ? 1.15 : 1 / 1.15);
      this.hooks.changed();
    }, { passive: false });
    c.addEventListener("keydown", (e) => {
      if ((e.key === "Delete" || e.key === "Backspace") && this.hover >= 0) {
        this.remember(); this.waypoints.splice(this.hover, 1); this.hover = -1; this.hooks.changed();
      }
      if (e.key === "z" && (e.ctrlKey || e.metaKey)) this.undo();
    });
  }

  contextMenu(e) {
    e.preventDefault();
    const [px, py] = this.local(e);
    if (this.mode === "obstacle") {
      const k = this.obstacleAt(this.view.toWorld(px, py));
      if (k >= 0) { this.obstacles.splice(k, 1); this.hooks.changed(); }
      return;
    }
    const i = this.hit(px, py, 8);
    if (i >= 0) { this.remember(); this.waypoints.splice(i, 1); this.hooks.changed(); }
  }

  down(e) {
    const [px, py] = this.local(e);
    // A finger is wider than a mouse pointer.
    const slop = e.pointerType === "touch" ? 22 : 12;
    this.canvas.setPointerCapture(e.pointerId);
    if (e.button === 1 || this.mode === "pan") { this.drag = { kind: "pan", px, py }; return; }
    if (e.button !== 0) return;
    if (this.start && this.hooks.canPlace()) {
      const [hx, hy] = this.view.handle(this.start, this.hooks.radiusMm());
      if (Math.hypot(px - hx, py - hy) < slop) { this.drag = { kind: "heading" }; return; }
      // On the robot: a drag moves the start pose, a plain click still adds a waypoint there.
      if (this.mode === "click" && this.onRobot(px, py) && this.hit(px, py, 8) < 0) {
        this.drag = { kind: "robot", px, py, moved: false };
        return;
      }
    }
    const w = this.view.toWorld(px, py);
    if (this.mode === "draw") { this.stroke = [w]; return; }
    if (this.mode === "obstacle") {
      const r = round(w);
      this.drag = { kind: "obstacle", rect: { x0: r.x_mm, y0: r.y_mm, x1: r.x_mm, y1: r.y_mm } };
      return;
    }
    const i = this.hit(px, py, slop - 4);
    this.remember();
    if (i >= 0) { this.drag = { kind: "point", i }; return; }
    this.waypoints.push(round(w));
    this.hooks.changed();
  }

  move(e) {
    const [px, py] = this.local(e);
    const d = this.drag;
    if (this.stroke) { this.stroke.push(this.view.toWorld(px, py)); this.hooks.changed(); return; }
    if (!d) {
      const h = this.hit(px, py, 8);
      if (h !== this.hover) { this.hover = h; this.hooks.changed(); }
      return;
    }
    const w = this.view.toWorld(px, py);
    if (d.kind === "pan") { this.view.pan(px - d.px, py - d.py); d.px = px; d.py = py; }
    else if (d.kind === "obstacle") { const r = round(w); d.rect.x1 = r.x_mm; d.rect.y1 = r.y_mm; }
    else if (d.kind === "point") this.waypoints[d.i] = round(w);
    else if (d.kind === "robot") {
      if (!d.moved && Math.hypot(px - d.px, py - d.py) < 4) return;
      d.moved = true;
      const r = round(w);
      // Placed by hand, the robot faces along the path's first segment, not its old heading.
      const heading = firstHeading(r, this.waypoints);
      this.start = { ...r, theta_rad: heading === null ? this.start.theta_rad : Math.round(heading * 1000) / 1000 };
    } else if (d.kind === "heading") {
      const t = Math.atan2(w.y_mm - this.start.y_mm, w.x_mm - this.start.x_mm);
      this.start = { ...this.start, theta_rad: Math.round(t * 1000) / 1000 };
    }
    this.hooks.changed();
  }

  up() {
    const d = this.drag;
    this.drag = null;
    if (d && d.kind === "obstacle") {
      const r = d.rect;
      if (Math.abs(r.x1 - r.x0) >= 5 && Math.abs(r.y1 - r.y0) >= 5) this.obstacles.push(r);
      this.hooks.changed();
      return;
    }
    if (this.stroke) {
      const pts = strokeToWaypoints(this.stroke, this.hooks.spacing(), this.hooks.tolerance());
      this.stroke = null;
      if (pts.length) { this.remember(); this.waypoints.push(...pts); }
      this.hooks.changed();
      return;
    }
    if (d && d.kind === "robot" && !d.moved) {
      this.remember();
      this.waypoints.push(round(this.view.toWorld(d.px, d.py)));
      this.hooks.changed();
      return;
    }
    if (d && (d.kind === "robot" || d.kind === "heading")) this.hooks.setPose(this.start);
  }
}
