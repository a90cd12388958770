// The arena canvas: the mm ↔ pixel transform, fitting, and drawing a scene
// (arena, obstacles, every robot with its plan and trail, the path being edited).

const DRAFT = "#2563eb";
const HANDLE = "#f59e0b";

/** Pixel distance of the heading handle from the robot's centre. */
export function handleDistancePx(radiusPx) {
  return Math.max(18, radiusPx) + 16;
}

export class View {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.scale = 0.5; // px per mm
    this.ox = 30; // screen x of x = 0
    this.oy = 30; // screen distance of y = 0 from the bottom
  }

  size() {
    const r = this.canvas.getBoundingClientRect();
    return { w: r.width, h: r.height };
  }

  toScreen(x, y) {
    return [this.ox + x * this.scale, this.size().h - (this.oy + y * this.scale)];
  }

  toWorld(px, py) {
    return { x_mm: (px - this.ox) / this.scale, y_mm: (this.size().h - py - this.oy) / this.scale };
  }

  /** Matches the backing store to the element's size and the screen's pixel ratio. */
  resize() {
    const { w, h } = this.size();
    const dpr = window.devicePixelRatio || 1;
    this.canvas.width = Math.round(w * dpr);
    this.canvas.height = Math.round(h * dpr);
    this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  }

  /** Shows the box {x0, y0, x1, y1} (mm) whole, centred, with room for the axis labels. */
  fit(box) {
    const { w, h } = this.size();
    const margin = 24;
    const bw = Math.max(box.x1 - box.x0, 1), bh = Math.max(box.y1 - box.y0, 1);
    this.scale = Math.max(0.02, Math.min((w - 2 * margin) / bw, (h - 2 * margin) / bh));
    this.ox = (w - bw * this.scale) / 2 - box.x0 * this.scale;
    this.oy = (h - bh * this.scale) / 2 - box.y0 * this.scale;
  }

  zoom(px, py, factor) {
    const before = this.toWorld(px, py);
    this.scale = Math.min(20, Math.max(0.02, this.scale * factor));
    const [sx, sy] = this.toScreen(before.x_mm, before.y_mm);
    this.ox += px - sx;
    this.oy -= py - sy;
  }

  pan(dx, dy) {
    this.ox += dx;
    this.oy -= dy;
  }

  /** Screen position of the start pose's heading handle. */
  handle(start, radiusMm) {
    const [x, y] = this.toScreen(start.x_mm, start.y_mm);
    const d = handleDistancePx(radiusMm * this.scale);
    return [x + d * Math.cos(start.theta_rad), y - d * Math.sin(start.theta_rad)];
  }

  draw(scene) {
    const { ctx } = this;
    const { w, h } = this.size();
    ctx.clearRect(0, 0, w, h);
    this.grid(w, h);
    this.arena(scene.arena);
    this.obstacles(scene.obstacles, scene.radiusMm);
    // Unselected robots first, so the selected one is drawn on top.
    const robots = [...scene.robots].sort((a, b) => Number(a.selected) - Number(b.selected));
    for (const r of robots) this.plan(r.plan, r.color, r.selected);
    for (const r of robots) this.polyline(r.trail, r.color, r.selected ? 2.5 : 1.5);
    this.draft(scene.draft, scene.hover, scene.draftHeld);
    if (scene.stroke) this.polyline(scene.stroke, "#f97316", 2);
    for (const r of robots) if (r.pose) this.robot(r.pose, r.color, r.selected, r.live, scene.radiusMm, r.id);
    if (scene.start) this.headingHandle(scene.start, scene.radiusMm);
  }

  grid(w, h) {
    const { ctx } = this;
    const step = this.scale * 10 > 8 ? 10 : this.scale * 50 > 8 ? 50 : 100;
    const w0 = this.toWorld(0, h), w1 = this.toWorld(w, 0);
    ctx.lineWidth = 1;
    for (let x = Math.floor(w0.x_mm / step) * step; x <= w1.x_mm; x += step) {
      const [px] = this.toScreen(x, 0);
      ctx.strokeStyle = x % 100 === 0 ? "#d4d9e1" : "#eef1f5";
      ctx.beginPath(); ctx.moveTo(px, 0); ctx.lineTo(px, h); ctx.stroke();
    }
    for (let y = Math.floor(w0.y_mm / step) * step; y <= w1.y_mm; y += step) {
      const [, py] = this.toScreen(0, y);
      ctx.strokeStyle = y % 100 === 0 ? "#d4d9e1" : "#eef1f5";
      ctx.beginPath(); ctx.moveTo(0, py); ctx.lineTo(w, py); ctx.stroke();
    }
    // Labels every 100 mm, or fewer when zoomed out; kept on screen when the axis is not.
    const label = this.scale * 100 >= 40 ? 100 : this.scale * 200 >= 40 ? 200 : 500;
    ctx.fillStyle = "#64748b";
    ctx.font = "11px system-ui";
    for (let x = Math.ceil(w0.x_mm / label) * label; x <= w1.x_mm; x += label) {
      const [px, py] = this.toScreen(x, 0);
      ctx.fillText(`${x}`, px + 2, Math.max(12, Math.min(py - 2, h - 3)));
    }
    for (let y = Math.ceil(w0.y_mm / label) * label; y <= w1.y_mm; y += label) {
      const [px, py] = this.toScreen(0, y);
      if (y !== 0) ctx.fillText(`${y}`, Math.max(px + 2, 2), py - 2);
    }
  }

  arena(a) {
    if (!(a.w > 0 && a.h > 0)) return;
    const [ax, ay] = this.toScreen(0, a.h), [bx, by] = this.toScreen(a.w, 0);
    this.ctx.strokeStyle = "#475569";
    this.ctx.lineWidth = 1.5;
    this.ctx.strokeRect(ax, ay, bx - ax, by - ay);
  }

  obstacles(list, radiusMm) {
    const { ctx } = this;
    for (const o of list) {
      const [ax, ay] = this.toScreen(Math.min(o.x0, o.x1), Math.max(o.y0, o.y1));
      const [bx, by] = this.toScreen(Math.max(o.x0, o.x1), Math.min(o.y0, o.y1));
      ctx.fillStyle = "#cbd5e1";
      ctx.fillRect(ax, ay, bx - ax, by - ay);
      // The inflated outline the planner keeps the robot's centre out of.
      const m = radiusMm * this.scale;
      ctx.setLineDash([4, 3]);
      ctx.strokeStyle = "#94a3b8";
      ctx.lineWidth = 1;
      ctx.strokeRect(ax - m, ay - m, bx - ax + 2 * m, by - ay + 2 * m);
      ctx.setLineDash([]);
    }
  }

  polyline(points, color, width) {
    if (!points || points.length < 2) return;
    const { ctx } = this;
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.beginPath();
    points.forEach((p, i) => { const [x, y] = this.toScreen(p.x_mm, p.y_mm); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke();
  }

  /** A robot's plan: its colour, dashed, with a dot per waypoint. */
  plan(points, color, selected) {
    if (!points || !points.length) return;
    const { ctx } = this;
    ctx.setLineDash([7, 4]);
    this.polyline(points, color, selected ? 2 : 1.25);
    ctx.setLineDash([]);
    ctx.fillStyle = color;
    for (const p of points) {
      const [x, y] = this.toScreen(p.x_mm, p.y_mm);
      ctx.beginPath(); ctx.arc(x, y, selected ? 3.5 : 2.5, 0, 2 * Math.PI); ctx.fill();
    }
  }

  /** The path being edited: numbered, the hovered waypoint in red. When it is the plan the
   *  robot holds (`held`), only its points are drawn, so the plan's own line shows. */
  draft(points, hover, held) {
    if (!points.length) return;
    const { ctx } = this;
    if (!held) this.polyline(points, DRAFT, 1.5);
    points.forEach((p, i) => {
      const [x, y] = this.toScreen(p.x_mm, p.y_mm);
      ctx.fillStyle = i === hover ? "#dc2626" : DRAFT;
      ctx.beginPath(); ctx.arc(x, y, 4.5, 0, 2 * Math.PI); ctx.fill();
      if (points.length <= 60) {
        ctx.fillStyle = "#1e3a8a";
        ctx.font = "10px system-ui";
        ctx.fillText(String(i), x + 6, y - 6);
      }
    });
  }

  robot(p, color, selected, live, radiusMm, id) {
    const { ctx } = this;
    const [x, y] = this.toScreen(p.x_mm, p.y_mm);
    const r = Math.max(7, radiusMm * this.scale);
    ctx.save();
    ctx.translate(x, y);
    if (selected) {
      ctx.strokeStyle = color + "55";
      ctx.lineWidth = 6;
      ctx.beginPath(); ctx.arc(0, 0, r + 4, 0, 2 * Math.PI); ctx.stroke();
    }
    ctx.rotate(-p.theta_rad);
    ctx.globalAlpha = live ? 1 : 0.45;
    ctx.fillStyle = color + "33";
    ctx.strokeStyle = color;
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(0, 0, r, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(r, 0); ctx.lineTo(-r * 0.4, r * 0.5); ctx.lineTo(-r * 0.4, -r * 0.5); ctx.closePath();
    ctx.fillStyle = color; ctx.fill();
    ctx.restore();
    ctx.fillStyle = "#1c2330";
    ctx.font = selected ? "bold 11px system-ui" : "11px system-ui";
    ctx.fillText(id, x + r + 3, y + r + 10);
  }

  /** The start heading's handle: a line from the centre and a disc big enough for a finger. */
  headingHandle(start, radiusMm) {
    const { ctx } = this;
    const [x, y] = this.toScreen(start.x_mm, start.y_mm);
    const [hx, hy] = this.handle(start, radiusMm);
    ctx.strokeStyle = HANDLE;
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(hx, hy); ctx.stroke();
    ctx.fillStyle = HANDLE;
    ctx.strokeStyle = "#fff";
    ctx.beginPath(); ctx.arc(hx, hy, 8, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  }
}
