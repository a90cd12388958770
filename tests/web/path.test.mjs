// Unit tests of the UI's path geometry (web/path.js), with Node's own test runner; no browser.
import { test } from "node:test";
import assert from "node:assert/strict";
import { pathLength, resample, simplify, strokeToWaypoints, crossTrack, matchTrajectory, firstHeading, bounds } from "../../web/path.js";

const P = (x_mm, y_mm) => ({ x_mm, y_mm });
const near = (a, b, eps = 1e-9) => Math.abs(a - b) <= eps;

test("path length counts from the start pose when one is given", () => {
  const pts = [P(0, 0), P(300, 0), P(300, 400)];
  assert.equal(pathLength(pts), 700);
  assert.equal(pathLength(pts, P(0, -100)), 800);
  assert.equal(pathLength([]), 0);
});

test("resampling spaces points evenly along the line, across corners, and keeps both ends", () => {
  const out = resample([P(0, 0), P(100, 0), P(100, 50)], 20);
  assert.deepEqual(out[0], P(0, 0));
  assert.deepEqual(out[out.length - 1], P(100, 50));
  // 150 mm at 20 mm: points at 0, 20, …, 140 and the end.
  assert.equal(out.length, 9);
  for (let i = 1; i < out.length - 1; i++) {
    const along = out[i].y_mm > 0 ? 100 + out[i].y_mm : out[i].x_mm;
    assert.ok(near(along, 20 * i, 1e-6), `point ${i} at ${along} mm along`);
  }
});

test("resampling drops an end closer than a quarter spacing to the last point, and refuses nonsense spacing", () => {
  const out = resample([P(0, 0), P(41, 0)], 20);
  assert.deepEqual(out.map((p) => p.x_mm), [0, 20, 40]);
  const same = [P(0, 0), P(5, 5)];
  assert.deepEqual(resample(same, 0), same);
  assert.deepEqual(resample(same, NaN), same);
  assert.notEqual(resample(same, 0), same, "a copy, not the caller's array");
});

test("Ramer–Douglas–Peucker keeps the corners of a noisy L and drops the points on its straights", () => {
  const pts = [];
  for (let x = 0; x <= 200; x += 10) pts.push(P(x, (x / 10) % 2 ? 0.5 : -0.5));
  for (let y = 10; y <= 200; y += 10) pts.push(P(200 + ((y / 10) % 2 ? 0.5 : -0.5), y));
  const out = simplify(pts, 2);
  assert.equal(out.length, 3, JSON.stringify(out));
  assert.deepEqual(out[0], pts[0]);
  assert.ok(Math.hypot(out[1].x_mm - 200, out[1].y_mm) < 1, "the corner");
  assert.deepEqual(out[2], pts[pts.length - 1]);
  // Below the noise, every point stays.
  assert.equal(simplify(pts, 0.1).length, pts.length);
});

test("simplification leaves every point within the tolerance of the simplified line", () => {
  const pts = Array.from({ length: 200 }, (_, i) => P(i * 3, 80 * Math.sin(i / 15)));
  const tol = 1.5;
  const out = simplify(pts, tol);
  assert.ok(out.length < pts.length / 3, `${out.length} of ${pts.length}`);
  let j = 0;
  for (const p of pts) {
    while (j < out.length - 2 && p.x_mm > out[j + 1].x_mm) j++;
    assert.ok(crossTrack(p, out[j], out[j + 1]) <= tol + 1e-9 || Math.hypot(p.x_mm - out[j + 1].x_mm, p.y_mm - out[j + 1].y_mm) < 1e-9);
  }
});

test("a freehand stroke becomes waypoints at the spacing, rounded to 0.1 mm", () => {
  const stroke = Array.from({ length: 301 }, (_, i) => P(i + 0.123, 0.04 * Math.sin(i)));
  const out = strokeToWaypoints(stroke, 20, 1.5);
  assert.equal(out.length, 2, "a straight stroke is its two ends");
  const s = Array.from({ length: 301 }, (_, i) => P(i, 100 * Math.sin(i / 48)));
  const wps = strokeToWaypoints(s, 20, 1.5);
  assert.ok(wps.length >= 6 && wps.length <= 20, `${wps.length}`);
  for (const w of wps) assert.ok(near(w.x_mm * 10, Math.round(w.x_mm * 10), 1e-6) && near(w.y_mm * 10, Math.round(w.y_mm * 10), 1e-6));
});

test("cross-track error is the distance to the line through the segment, not to the segment", () => {
  assert.equal(crossTrack(P(50, 7), P(0, 0), P(100, 0)), 7);
  assert.equal(crossTrack(P(250, -3), P(0, 0), P(100, 0)), 3);
  assert.equal(crossTrack(P(3, 4), P(0, 0), P(0, 0)), 5);
});

test("a plan matches a trajectory only when it is those waypoints, within the tolerance", () => {
  const rect = { trajectory: "Rectangular", waypoints: [P(200, 200), P(600, 200), P(600, 500), P(200, 500)] };
  const other = { trajectory: "Other", waypoints: [P(0, 0), P(1, 1), P(2, 2), P(3, 3)] };
  const rows = [other, rect];
  assert.equal(matchTrajectory([P(201, 199), P(603, 200), P(600, 504), P(200, 500)], rows, 5), rect);
  // Four waypoints, but not the rectangle: the old count-based choice compared these.
  assert.equal(matchTrajectory([P(0, 0), P(400, 0), P(400, 300), P(0, 300)], rows, 5), null);
  assert.equal(matchTrajectory([P(200, 200), P(606, 200), P(600, 500), P(200, 500)], rows, 5), null);
  assert.equal(matchTrajectory(rect.waypoints.slice(0, 3), rows, 5), null);
  assert.equal(matchTrajectory([], rows, 5), null);
});

test("the first heading is along the first segment that leaves the start", () => {
  const rect = [P(200, 200), P(600, 200), P(600, 500)];
  assert.equal(firstHeading(P(200, 200), rect), 0, "from the first waypoint: towards the second");
  assert.ok(near(firstHeading(P(600, 100), rect), Math.atan2(100, -400)));
  assert.equal(firstHeading(P(0, 0), []), null);
  // Dropped a few mm off the first waypoint (as a drag on a zoomed-out canvas does): still along the first side.
  assert.equal(firstHeading(P(203, 198), rect), 0);
  assert.equal(firstHeading(P(0, 0), [P(0, 20)]), null);
  assert.ok(near(firstHeading(P(0, 0), [P(0, 20)], 1), Math.PI / 2));
});

test("bounds hold every point", () => {
  assert.deepEqual(bounds([P(3, -1), P(-2, 8), P(0, 0)]), { x0: -2, y0: -1, x1: 3, y1: 8 });
  assert.equal(bounds([]), null);
});
