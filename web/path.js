// Pure geometry of paths: lengths, resampling and simplification of strokes.

/** Length of a polyline of {x_mm, y_mm}, from an optional start point. */
export function pathLength(points, start) {
  let total = 0;
  let prev = start || points[0];
  for (const p of points) {
    if (prev) total += Math.hypot(p.x_mm - prev.x_mm, p.y_mm - prev.y_mm);
    prev = p;
  }
  return total;
}

/** Points every `spacing` mm along a polyline, first and last kept. */
export function resample(points, spacing) {
  if (points.length < 2 || !(spacing > 0)) return points.slice();
  const out = [points[0]];
  let carry = 0;
  for (let i = 1; i < points.length; i++) {
    const a = points[i - 1], b = points[i];
    const seg = Math.hypot(b.x_mm - a.x_mm, b.y_mm - a.y_mm);
    let t = spacing - carry;
    while (t <= seg) {
      const f = t / seg;
      out.push({ x_mm: a.x_mm + (b.x_mm - a.x_mm) * f, y_mm: a.y_mm + (b.y_mm - a.y_mm) * f });
      t += spacing;
    }
    carry = seg - (t - spacing);
  }
  const last = points[points.length - 1];
  const end = out[out.length - 1];
  if (Math.hypot(last.x_mm - end.x_mm, last.y_mm - end.y_mm) > spacing * 0.25) out.push(last);
  return out;
}

function distanceToSegment(p, a, b) {
  const dx = b.x_mm - a.x_mm, dy = b.y_mm - a.y_mm;
  const len2 = dx * dx + dy * dy;
  if (len2 === 0) return Math.hypot(p.x_mm - a.x_mm, p.y_mm - a.y_mm);
  const t = Math.max(0, Math.min(1, ((p.x_mm - a.x_mm) * dx + (p.y_mm - a.y_mm) * dy) / len2));
  return Math.hypot(p.x_mm - (a.x_mm + t * dx), p.y_mm - (a.y_mm + t * dy));
}

/** Ramer–Douglas–Peucker: drops points closer than `tolerance` mm to the simplified line. */
export function simplify(points, tolerance) {
  if (points.length < 3 || !(tolerance > 0)) return points.slice();
  const keep = new Array(points.length).fill(false);
  keep[0] = keep[points.length - 1] = true;
  const stack = [[0, points.length - 1]];
  while (stack.length) {
    const [i, j] = stack.pop();
    let worst = -1, at = -1;
    for (let k = i + 1; k < j; k++) {
      const d = distanceToSegment(points[k], points[i], points[j]);
      if (d > worst) { worst = d; at = k; }
    }
    if (worst > tolerance) {
      keep[at] = true;
      stack.push([i, at], [at, j]);
    }
  }
  return points.filter((_, k) => keep[k]);
}

/** A freehand stroke as waypoints: evenly spaced, then with collinear points removed. */
export function strokeToWaypoints(stroke, spacing, tolerance) {
  const pts = stroke.map((p) => ({ x_mm: Math.round(p.x_mm * 10) / 10, y_mm: Math.round(p.y_mm * 10) / 10 }));
  return simplify(resample(pts, spacing), tolerance).map((p) => ({
    x_mm: Math.round(p.x_mm * 10) / 10,
    y_mm: Math.round(p.y_mm * 10) / 10,
  }));
}

/** Distance from p to the line through a and b (the paper's cross-track error). */
export function crossTrack(p, a, b) {
  const dx = b.x_mm - a.x_mm, dy = b.y_mm - a.y_mm;
  const len = Math.hypot(dx, dy);
  if (len < 1e-9) return Math.hypot(p.x_mm - a.x_mm, p.y_mm - a.y_mm);
  return Math.abs(dx * (p.y_mm - a.y_mm) - dy * (p.x_mm - a.x_mm)) / len;
}

/** The trajectory of `rows` (each with `waypoints`) that `plan` is, each waypoint within
 *  `toleranceMm` of its counterpart, or null: a plan is compared with the paper only when
 *  it is one of the paper's trajectories, not because it has as many waypoints. */
export function matchTrajectory(plan, rows, toleranceMm) {
  if (!plan || !plan.length) return null;
  return rows.find((r) => r.waypoints.length === plan.length
    && r.waypoints.every((w, i) => Math.hypot(w.x_mm - plan[i].x_mm, w.y_mm - plan[i].y_mm) <= toleranceMm)) || null;
}

/** Heading (rad) from `from` along the first segment of `points` that leaves it: the way a run
 *  begins, so a start placed by hand does not open with a U-turn. A waypoint within `minMm`
 *  counts as where the robot already is (27 mm: the paper's d_T, within which the controller
 *  takes a waypoint as reached). Null without such a segment. */
export function firstHeading(from, points, minMm = 27) {
  let prev = from;
  for (const p of points) {
    if (Math.hypot(p.x_mm - prev.x_mm, p.y_mm - prev.y_mm) >= minMm) return Math.atan2(p.y_mm - prev.y_mm, p.x_mm - prev.x_mm);
    prev = p;
  }
  return null;
}

/** The smallest box holding every point, or null. */
export function bounds(points) {
  if (!points.length) return null;
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  for (const p of points) {
    x0 = Math.min(x0, p.x_mm); y0 = Math.min(y0, p.y_mm);
    x1 = Math.max(x1, p.x_mm); y1 = Math.max(y1, p.y_mm);
  }
  return { x0, y0, x1, y1 };
}
