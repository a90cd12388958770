// The runs of the selected robot: the table (live figures while one is going, links to its
// figures and log) and "Last run", compared with the paper only on the paper's trajectories.

import { call, robotPath, hasToken, openWithToken } from "./api.js";
import { $, el, fmt } from "./ui.js";
import { matchTrajectory } from "./path.js";

/** A link to a guarded file; with a token set it is fetched with it, as a plain link cannot. */
function fileLink(label, href, filename, onError) {
  return el("a", {
    href,
    download: filename || null,
    target: filename ? null : "_blank",
    onclick: (e) => {
      if (!hasToken()) return;
      e.preventDefault();
      openWithToken(href, filename).catch((err) => onError(err.message));
    },
  }, label);
}

/** A run's log: it stays on the daemon that drives the robot, which `host` names. */
function logPath(r, name) {
  const host = r.view && r.view.host;
  return `/api/v1/logs/${encodeURIComponent(name)}${host ? `?host=${encodeURIComponent(host)}` : ""}`;
}

/** Figures of a run still going, or of one that ended; nothing before its first sample. */
function figure(run, x, d) {
  return run.samples > 0 ? fmt(x, d) : "–";
}

/** Runs the table shows: the newest, as one page of the API (which keeps 1000 a robot). */
export const RUNS_SHOWN = 50;

export class Runs {
  constructor(hooks) {
    this.hooks = hooks; // error(message), reference() → the API's constants or null
    this.loading = null;
    this.shownFor = null;
  }

  /** Reloads the table of robot `r`; shows its last finished run (or `ended`, just ended). */
  async load(r, ended) {
    if (!r) return;
    // One page, the newest runs: the API's pages are oldest first within, the active run last.
    const runs = await call("GET", robotPath(r.id, `/runs?limit=${RUNS_SHOWN}`));
    if (this.hooks.selectedId() !== r.id) return;
    const body = $("runs");
    body.replaceChildren(...runs.slice().reverse().map((run) => this.row(r, run)));
    this.active = runs.some((run) => run.active);
    const last = ended || runs.filter((run) => !run.active).pop();
    if (last) this.showLast(r, last);
    else { $("result").hidden = true; }
  }

  row(r, run) {
    const base = robotPath(r.id, `/runs/${run.run_id}`);
    const links = run.samples > 0
      ? [fileLink("path", `${base}/path.svg`, null, this.hooks.error), " · ",
        fileLink("velocity", `${base}/velocity.svg`, null, this.hooks.error), " · "]
      : [];
    return el("tr", { class: run.active ? "active" : null },
      el("td", { text: String(run.run_id) }),
      el("td", { text: figure(run, run.avg_cross_track_error_mm, 2) }),
      el("td", { text: figure(run, run.avg_linear_velocity_error_mm_s, 2) }),
      el("td", { text: figure(run, run.duration_s, 1) }),
      el("td", { text: run.active ? "running" : run.end_state || "–" }),
      el("td", {}, ...links, run.log_file
        ? fileLink("MCAP", logPath(r, run.log_file), run.log_file, this.hooks.error)
        // The log could not be written as it began (a full disk).
        : el("span", { title: "the log could not be written when this run began" }, "not logged")));
  }

  /** The run's figures, and the paper's for the same trajectory when the plan run is one of them. */
  showLast(r, run) {
    const ref = this.hooks.reference();
    const plan = r.plan && r.plan.plan_id === run.plan_id ? r.plan.waypoints : null;
    const paper = ref && plan ? matchTrajectory(plan, ref.paper_table3, ref.match_tolerance_mm) : null;
    const rows = [el("tr", { class: "ours" },
      el("td", { text: `This run (#${run.run_id}, ${run.end_state || "running"})` }),
      el("td", { text: `${figure(run, run.avg_cross_track_error_mm, 2)} mm` }),
      el("td", { text: `${figure(run, run.avg_linear_velocity_error_mm_s, 2)} mm/s` }))];
    const g = run.ground_truth;
    if (g) {
      // Odometry cannot see slip: the tracker's figures are the ones to hold against the paper's camera.
      rows.push(el("tr", { class: "ours" },
        el("td", { text: `This run against ground truth (${g.samples} poses, ${fmt(g.coverage * 100, 0)} % covered; final position error ${fmt(g.final_position_error_mm, 1)} mm, odometry drift ${fmt(g.odometry_drift_mm, 1)} mm)` }),
        el("td", { text: `${fmt(g.avg_cross_track_error_mm, 2)} mm` }),
        el("td", { text: `${fmt(g.avg_linear_velocity_error_mm_s, 2)} mm/s` })));
    }
    if (paper) {
      rows.push(el("tr", {},
        el("td", { text: `Paper: ${paper.trajectory} (${paper.paper_waypoints} waypoints)` }),
        el("td", { text: `${paper.avg_cross_track_error_mm} mm` }),
        el("td", { text: `${paper.avg_linear_velocity_error_mm_s} mm/s` })));
    }
    $("result-body").replaceChildren(...rows);
    $("result-note").textContent = paper
      ? `The plan is the paper's ${paper.trajectory.toLowerCase()} trajectory: Table 3 measured it on a real e-puck with a camera.${paper.note ? ` (${paper.note})` : ""}`
      : "The plan is none of the paper's trajectories, so there is nothing in the paper to compare with.";
    $("result").hidden = false;
  }
}
