//! Waypoint selector and run state (Fig 4), with the final approach.

use hilare_protocol::{
    ControlLaw, ControllerParams, Event, Fault, FinalApproach, Pose, RunState, Waypoint,
};

fn dist(a: &Waypoint, b: &Waypoint) -> f32 {
    libm::hypotf(b.x_mm - a.x_mm, b.y_mm - a.y_mm)
}

/// Position of `p`'s projection on the line a→b, as a fraction of |ab| (0 at a, 1 at b).
fn project(p: &Waypoint, a: &Waypoint, b: &Waypoint) -> f32 {
    let (dx, dy) = (b.x_mm - a.x_mm, b.y_mm - a.y_mm);
    let l2 = dx * dx + dy * dy;
    if l2 < 1e-9 {
        return 1.0;
    }
    ((p.x_mm - a.x_mm) * dx + (p.y_mm - a.y_mm) * dy) / l2
}

fn lerp(a: &Waypoint, b: &Waypoint, t: f32) -> Waypoint {
    Waypoint::new(
        a.x_mm + (b.x_mm - a.x_mm) * t,
        a.y_mm + (b.y_mm - a.y_mm) * t,
    )
}

use crate::control::{
    command, motor_limit, motor_linear_limit_mm_s, posture_error, waypoint_reached,
};
use crate::geometry::Geometry;

/// How long a precise final approach may take before the robot gives up.
pub(crate) const APPROACH_TIMEOUT_MS: u32 = 20_000;

/// What one control cycle decided.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Decision {
    /// Commanded linear velocity.
    pub v_mm_s: f32,
    /// Commanded angular velocity.
    pub omega_rad_s: f32,
    /// The run ended in this cycle, at the final waypoint.
    pub completed: bool,
    /// The run ended in this cycle by a fault.
    pub fault: Option<Fault>,
}

/// Which waypoint is the reference, and whether the robot is running.
#[derive(Clone, Copy, Debug, Default)]
pub struct Tracker {
    state: RunState,
    index: u16,
    prev: Waypoint,
    approaching: bool,
    approach_ms: u32,
}

impl Tracker {
    /// A tracker with no plan.
    pub(crate) const fn new() -> Self {
        Self {
            state: RunState::NoPlan,
            index: 0,
            prev: Waypoint::new(0.0, 0.0),
            approaching: false,
            approach_ms: 0,
        }
    }

    /// Run state.
    pub(crate) fn state(&self) -> RunState {
        self.state
    }

    /// Index of the reference waypoint.
    pub fn index(&self) -> u16 {
        self.index
    }

    /// Whether the precise final approach is under way.
    #[cfg(test)]
    pub(crate) fn approaching(&self) -> bool {
        self.approaching
    }

    /// The segment being tracked: previous waypoint (or start) and the reference.
    pub(crate) fn segment(&self, plan: &[Waypoint]) -> (Waypoint, Waypoint) {
        let target = plan.get(self.index as usize).copied().unwrap_or(self.prev);
        (self.prev, target)
    }

    /// A plan was stored: ready to run it, nothing moving.
    pub(crate) fn plan_loaded(&mut self) {
        *self = Self {
            state: RunState::Ready,
            ..Self::default()
        };
    }

    /// Starts the plan from its first waypoint, with `pose` as the previous one.
    pub(crate) fn start(&mut self, pose: &Pose) {
        *self = Self {
            state: RunState::Running,
            index: 0,
            prev: Waypoint::new(pose.x_mm, pose.y_mm),
            approaching: false,
            approach_ms: 0,
        };
    }

    /// Stops the run; returns false if nothing was running or paused.
    pub(crate) fn stop(&mut self) -> bool {
        match self.state {
            RunState::Running | RunState::Paused => {
                self.state = RunState::Stopped;
                true
            }
            _ => false,
        }
    }

    /// Ends a running or paused run on a fault the caller detected (the
    /// tracker's own are in [`Tracker::control`]); returns false if nothing
    /// was running or paused. The plan stays; `start` runs it again.
    pub(crate) fn fault(&mut self) -> bool {
        match self.state {
            RunState::Running | RunState::Paused => {
                self.state = RunState::Faulted;
                true
            }
            _ => false,
        }
    }

    /// Pauses a running plan; returns false if it was not running.
    pub(crate) fn pause(&mut self) -> bool {
        let ok = self.state == RunState::Running;
        if ok {
            self.state = RunState::Paused;
        }
        ok
    }

    /// Resumes a paused plan; returns false if it was not paused.
    pub(crate) fn resume(&mut self) -> bool {
        let ok = self.state == RunState::Paused;
        if ok {
            self.state = RunState::Running;
        }
        ok
    }

    /// One control cycle: Eq 8 to choose the reference, then Eq 5–24.
    pub(crate) fn control(
        &mut self,
        pose: &Pose,
        plan: &[Waypoint],
        params: &ControllerParams,
        geometry: &Geometry,
        mut emit: impl FnMut(Event),
    ) -> Decision {
        if self.state != RunState::Running || plan.is_empty() {
            return Decision::default();
        }
        if params.law == ControlLaw::Lookahead && !self.approaching {
            if let Some(d) = self.lookahead(pose, plan, params, geometry, &mut emit) {
                return d;
            }
        }
        let last = plan.len() - 1;
        loop {
            let i = (self.index as usize).min(last);
            let target = plan[i];
            let err = posture_error(pose, &target);
            let d = err.distance_mm();
            if i < last {
                if waypoint_reached(&err, params.d_t_mm) {
                    emit(Event::WaypointReached { index: i as u16 });
                    self.prev = target;
                    self.index += 1;
                    continue;
                }
                return self.decide(&err, params.v_r_mm_s, params, geometry);
            }
            let done = match params.final_approach {
                FinalApproach::Paper => waypoint_reached(&err, params.d_t_mm),
                FinalApproach::Precise => d <= params.stop_tolerance_mm,
            };
            if done {
                emit(Event::WaypointReached { index: i as u16 });
                self.state = RunState::Completed;
                self.approaching = false;
                return Decision {
                    completed: true,
                    ..Decision::default()
                };
            }
            let mut v_r = params.v_r_mm_s;
            if params.final_approach == FinalApproach::Precise && d <= params.d_t_mm {
                self.approaching = true;
            }
            if self.approaching {
                // Slow down in proportion to the distance left: the robot
                // closes in exponentially instead of overshooting.
                v_r *= (d / params.d_t_mm).min(1.0);
                self.approach_ms += params.control_period_ms as u32;
                if self.approach_ms > APPROACH_TIMEOUT_MS {
                    self.state = RunState::Faulted;
                    emit(Event::Fault(Fault::ApproachTimeout));
                    return Decision {
                        fault: Some(Fault::ApproachTimeout),
                        ..Decision::default()
                    };
                }
            }
            return self.decide(&err, v_r, params, geometry);
        }
    }

    /// hilare's look-ahead law; `None` hands the final approach to the paper's law.
    fn lookahead(
        &mut self,
        pose: &Pose,
        plan: &[Waypoint],
        params: &ControllerParams,
        geometry: &Geometry,
        emit: &mut impl FnMut(Event),
    ) -> Option<Decision> {
        let last = plan.len() - 1;
        let here = Waypoint::new(pose.x_mm, pose.y_mm);
        // Move on once the robot is abeam of the segment's end.
        while (self.index as usize) < last {
            let b = plan[self.index as usize];
            if project(&here, &self.prev, &b) < 1.0 {
                break;
            }
            emit(Event::WaypointReached { index: self.index });
            self.prev = b;
            self.index += 1;
        }
        let i = self.index as usize;
        if i == last && dist(&here, &plan[last]) <= params.d_t_mm {
            // Near the goal: the paper's law and the configured final behaviour finish the run.
            return None;
        }
        // The carrot: `lookahead_mm` along the path from the robot's projection.
        let t = project(&here, &self.prev, &plan[i]).clamp(0.0, 1.0);
        let mut from = lerp(&self.prev, &plan[i], t);
        let mut left = params.lookahead_mm;
        let mut j = i;
        let carrot = loop {
            let seg = dist(&from, &plan[j]);
            if left <= seg || j == last {
                break if seg > 0.0 {
                    lerp(&from, &plan[j], (left / seg).min(1.0))
                } else {
                    plan[j]
                };
            }
            left -= seg;
            from = plan[j];
            j += 1;
        };
        let (s, c) = libm::sincosf(pose.theta_rad);
        let (dx, dy) = (carrot.x_mm - pose.x_mm, carrot.y_mm - pose.y_mm);
        let (xl, yl) = (c * dx + s * dy, -s * dx + c * dy);
        let w_max = params.omega_max_rad_s;
        let (v, w) = if xl <= 0.0 {
            // The carrot is behind: turn on the spot towards it.
            (0.0, if yl < 0.0 { -w_max } else { w_max })
        } else {
            let kappa = 2.0 * yl / (xl * xl + yl * yl);
            let v = params
                .v_r_mm_s
                .min(params.v_max_mm_s)
                .max(params.v_min_mm_s);
            let w = v * kappa;
            if libm::fabsf(w) > w_max {
                // Slow down just enough for the curvature at ω_max.
                (
                    w_max / libm::fabsf(kappa),
                    if w < 0.0 { -w_max } else { w_max },
                )
            } else {
                (v, w)
            }
        };
        let (v, w) = motor_limit(
            v,
            w,
            motor_linear_limit_mm_s(geometry, params),
            geometry.axle_mm,
            params.motor_limit,
            params.v_max_mm_s,
        );
        Some(Decision {
            v_mm_s: v,
            omega_rad_s: w,
            ..Decision::default()
        })
    }

    fn decide(
        &self,
        err: &crate::control::PostureError,
        v_r: f32,
        params: &ControllerParams,
        geometry: &Geometry,
    ) -> Decision {
        let (v, w) = command(err, v_r, params, geometry);
        Decision {
            v_mm_s: v,
            omega_rad_s: w,
            ..Decision::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn switches_to_next_waypoint_within_d_t() {
        let plan = [Waypoint::new(100.0, 0.0), Waypoint::new(100.0, 100.0)];
        let mut t = Tracker::new();
        t.plan_loaded();
        t.start(&Pose::new(0.0, 0.0, 0.0));
        let p = ControllerParams::PAPER;
        let g = Geometry::EPUCK;
        let mut events = heapless::Vec::<Event, 4>::new();
        let d = t.control(&Pose::new(72.0, 0.0, 0.0), &plan, &p, &g, |e| {
            events.push(e).expect("room")
        });
        assert_eq!(t.index(), 0, "28 mm away is outside d_T");
        assert!(d.v_mm_s > 0.0);
        t.control(&Pose::new(74.0, 0.0, 0.0), &plan, &p, &g, |e| {
            events.push(e).expect("room")
        });
        assert_eq!(t.index(), 1);
        assert_eq!(events.as_slice(), &[Event::WaypointReached { index: 0 }]);
        assert_eq!(t.segment(&plan), (plan[0], plan[1]));
    }

    #[test]
    fn paper_mode_stops_at_d_t_precise_mode_keeps_going() {
        let plan = [Waypoint::new(100.0, 0.0)];
        let g = Geometry::EPUCK;
        let at = Pose::new(80.0, 0.0, 0.0);
        let mut t = Tracker::new();
        t.start(&Pose::default());
        let paper = ControllerParams::PAPER_AS_PRINTED;
        assert!(t.control(&at, &plan, &paper, &g, |_| {}).completed);
        assert_eq!(t.state(), RunState::Completed);

        let mut t = Tracker::new();
        t.start(&Pose::default());
        let d = t.control(&at, &plan, &ControllerParams::PAPER, &g, |_| {});
        assert!(!d.completed && t.approaching());
        assert!(
            d.v_mm_s > 0.0 && d.v_mm_s < 40.0,
            "slows on approach: {}",
            d.v_mm_s
        );
        let d = t.control(
            &Pose::new(99.5, 0.0, 0.0),
            &plan,
            &ControllerParams::PAPER,
            &g,
            |_| {},
        );
        assert!(d.completed);
    }

    #[test]
    fn paused_and_stopped_command_nothing() {
        let plan = [Waypoint::new(100.0, 0.0)];
        let g = Geometry::EPUCK;
        let mut t = Tracker::new();
        t.start(&Pose::default());
        assert!(t.pause());
        assert_eq!(
            t.control(
                &Pose::default(),
                &plan,
                &ControllerParams::PAPER,
                &g,
                |_| {}
            ),
            Decision::default()
        );
        assert!(!t.pause());
        assert!(t.resume());
        assert!(t.stop());
        assert_eq!(t.state(), RunState::Stopped);
        assert!(!t.resume());
    }
}
