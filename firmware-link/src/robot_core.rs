//! What a robot does with a plan, whoever carries it: the plan store,
//! the waypoint tracker, odometry and the meaning of every host command.
//!
//! The hilare firmware and its emulator run it on board behind the link
//! ([`crate::Robot`]); the daemon's driver for the stock e-puck2 firmware
//! runs it on the host and sends the wheel speeds it asks for. It is fed
//! steps and commands and asked for a control cycle when one is due; it
//! reads no clock, so every rule here is tested in virtual time once.
//!
//! Its output is [`Drive`]: the caller turns a [`Drive::Halt`] into stopped
//! wheels at once (Stop, Pause, a new plan, a lost link) and
//! [`Drive::Wheels`] into step rates or motor speeds.

use hilare_protocol::{
    coordinate_ok, geometry_length_ok, ControllerParams, ErrorCode, Event, Fault, HostMsg,
    PlanInfo, Pose, RunState, Waypoint, MAX_SHIFT_MM,
};

use crate::control::wheel_speeds;
use crate::geometry::Geometry;
use crate::odometry::Odometry;
use crate::plan::{Committed, PlanStore};
use crate::stepgen::WheelSteps;
use crate::tracker::{Decision, Tracker};

/// Default telemetry period: 50 Hz.
pub(crate) const DEFAULT_TELEMETRY_PERIOD_MS: u16 = 20;

/// What the wheels are to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Drive {
    /// Stand still, now: nothing is running, or a command stopped it.
    Halt,
    /// Turn at these speeds until the next control cycle.
    Wheels {
        /// Right wheel, rad/s, forward positive.
        right_rad_s: f32,
        /// Left wheel, rad/s, forward positive.
        left_rad_s: f32,
    },
}

/// Plan, tracker, odometry and command handling of one robot, generic over
/// the plan capacity.
///
/// Invariant: unless the run state is `Running`, [`RobotCore::drive`] is
/// [`Drive::Halt`].
pub struct RobotCore<const CAP: usize> {
    geometry: Geometry,
    params: ControllerParams,
    plans: PlanStore<CAP>,
    tracker: Tracker,
    odom: Odometry,
    drive: Drive,
    telemetry_period_ms: u16,
}

impl<const CAP: usize> RobotCore<CAP> {
    /// A robot at rest at the origin with no plan and the paper's parameters.
    ///
    /// A `const fn`, so firmware can keep it, plan buffers and all, in a `static`.
    pub const fn new(geometry: Geometry) -> Self {
        Self {
            geometry,
            params: ControllerParams::PAPER,
            plans: PlanStore::new(),
            tracker: Tracker::new(),
            odom: Odometry::at_origin(&geometry),
            drive: Drive::Halt,
            telemetry_period_ms: DEFAULT_TELEMETRY_PERIOD_MS,
        }
    }

    /// The drive geometry.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// Controller parameters in force.
    pub(crate) fn params(&self) -> &ControllerParams {
        &self.params
    }

    /// Odometry pose.
    pub fn pose(&self) -> Pose {
        self.odom.pose()
    }

    /// The odometry.
    pub fn odometry(&self) -> &Odometry {
        &self.odom
    }

    /// Run state.
    pub fn state(&self) -> RunState {
        if self.plans.info().is_none() {
            RunState::NoPlan
        } else {
            self.tracker.state()
        }
    }

    /// The stored plan's waypoints.
    pub(crate) fn plan(&self) -> &[Waypoint] {
        self.plans.waypoints()
    }

    /// The stored plan's identity.
    pub fn plan_info(&self) -> Option<PlanInfo> {
        self.plans.info()
    }

    /// Most waypoints a plan may have.
    pub(crate) fn plan_capacity(&self) -> u16 {
        self.plans.capacity()
    }

    /// The waypoint tracker.
    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// The segment being tracked: previous waypoint (or start) and the reference.
    pub fn segment(&self) -> (Waypoint, Waypoint) {
        self.tracker.segment(self.plans.waypoints())
    }

    /// What the wheels are to do now.
    pub fn drive(&self) -> Drive {
        self.drive
    }

    /// Telemetry period the host asked for, ms (0 = none).
    pub fn telemetry_period_ms(&self) -> u16 {
        self.telemetry_period_ms
    }

    /// Eq 31 for steps the wheels took together (one timer tick).
    pub(crate) fn apply_steps(&mut self, steps: WheelSteps) {
        self.odom.apply(steps);
    }

    /// Eq 31 for steps counted since the last reading, interleaving the two
    /// wheels so that odometry sees them move together, as they did.
    pub fn apply_counted_steps(&mut self, left: i32, right: i32) {
        let n = left.unsigned_abs().max(right.unsigned_abs()) as i64;
        let (dl, dr) = (left as i64, right as i64);
        let (mut done_l, mut done_r) = (0i64, 0i64);
        for k in 1..=n {
            let (want_l, want_r) = (dl * k / n, dr * k / n);
            self.odom.apply(WheelSteps {
                left: (want_l - done_l) as i8,
                right: (want_r - done_r) as i8,
            });
            done_l = want_l;
            done_r = want_r;
        }
    }

    /// Eq 30 averaged over a control cycle: `(v, ω)` from the steps applied since the last call.
    pub fn take_cycle_velocity(&mut self, period_s: f32) -> (f32, f32) {
        self.odom.take_cycle_velocity(period_s)
    }

    /// One control cycle (Fig 4): chooses the reference and sets [`RobotCore::drive`].
    ///
    /// `emit` gets the waypoints reached, the completion and any fault.
    pub fn control(&mut self, mut emit: impl FnMut(Event)) -> Decision {
        let pose = self.odom.pose();
        let decision = self.tracker.control(
            &pose,
            self.plans.waypoints(),
            &self.params,
            &self.geometry,
            &mut emit,
        );
        if decision.completed {
            if let Some(info) = self.plans.info() {
                emit(Event::PlanCompleted {
                    plan_id: info.plan_id,
                });
            }
        }
        self.drive = if self.tracker.state() == RunState::Running {
            let (right_rad_s, left_rad_s) =
                wheel_speeds(decision.v_mm_s, decision.omega_rad_s, &self.geometry);
            Drive::Wheels {
                right_rad_s,
                left_rad_s,
            }
        } else {
            Drive::Halt
        };
        decision
    }

    /// The host is gone: a running or paused run ends with a
    /// [`Fault::LinkLost`] (given to `emit`) and the wheels stop. Whether a
    /// run ended; the plan stays and `Start` runs it again.
    pub fn link_lost(&mut self, mut emit: impl FnMut(Event)) -> bool {
        if !self.tracker.fault() {
            return false;
        }
        self.drive = Drive::Halt;
        emit(Event::Fault(Fault::LinkLost));
        true
    }

    /// Carries out one host command.
    ///
    /// `None` for the messages of the link itself (hello, ping, ack), which
    /// the robot's link endpoint answers.
    pub fn handle(&mut self, msg: &HostMsg) -> Option<Result<(), ErrorCode>> {
        Some(match *msg {
            HostMsg::AckOnly | HostMsg::Hello { .. } | HostMsg::Ping { .. } => return None,
            HostMsg::PlanBegin { plan_id, count } => self.plans.begin(plan_id, count),
            HostMsg::PlanChunk {
                plan_id,
                first_index,
                ref waypoints,
            } => self.plans.chunk(plan_id, first_index, waypoints),
            HostMsg::PlanCommit {
                plan_id,
                count,
                crc32,
                start,
            } => self.commit(plan_id, count, crc32, start).map(|_| ()),
            HostMsg::Start => {
                if self.plans.info().is_none() {
                    Err(ErrorCode::NoPlan)
                } else {
                    self.tracker.start(&self.odom.pose());
                    Ok(())
                }
            }
            HostMsg::Stop => {
                self.tracker.stop();
                self.drive = Drive::Halt;
                Ok(())
            }
            HostMsg::Pause => {
                if self.tracker.pause() {
                    self.drive = Drive::Halt;
                    Ok(())
                } else {
                    Err(ErrorCode::NotRunning)
                }
            }
            HostMsg::Resume => {
                if self.tracker.resume() {
                    Ok(())
                } else {
                    Err(ErrorCode::NotRunning)
                }
            }
            HostMsg::SetGeometry {
                wheel_diameter_mm,
                axle_mm,
            } => {
                if geometry_length_ok(wheel_diameter_mm) && geometry_length_ok(axle_mm) {
                    self.geometry.wheel_diameter_mm = wheel_diameter_mm;
                    self.geometry.axle_mm = axle_mm;
                    self.odom.set_geometry(&self.geometry);
                    Ok(())
                } else {
                    Err(ErrorCode::BadGeometry)
                }
            }
            HostMsg::SetPose(pose) => {
                if coordinate_ok(pose.x_mm)
                    && coordinate_ok(pose.y_mm)
                    && pose.theta_rad.is_finite()
                {
                    self.odom.set_pose(pose);
                    Ok(())
                } else {
                    Err(ErrorCode::BadPose)
                }
            }
            HostMsg::ShiftPose {
                dx_mm,
                dy_mm,
                dtheta_rad,
            } => {
                let now = self.odom.pose();
                let shifted = Pose::new(
                    now.x_mm + dx_mm,
                    now.y_mm + dy_mm,
                    crate::control::wrap_angle(now.theta_rad + dtheta_rad),
                );
                let shift_ok = |d: f32| d.is_finite() && d.abs() <= MAX_SHIFT_MM;
                if shift_ok(dx_mm)
                    && shift_ok(dy_mm)
                    && dtheta_rad.is_finite()
                    && dtheta_rad.abs() <= core::f32::consts::PI
                    && coordinate_ok(shifted.x_mm)
                    && coordinate_ok(shifted.y_mm)
                {
                    self.odom.set_pose(shifted);
                    Ok(())
                } else {
                    Err(ErrorCode::BadPose)
                }
            }
            HostMsg::SetTelemetry { period_ms } => {
                if period_ms == 0 || (10..=10_000).contains(&period_ms) {
                    self.telemetry_period_ms = period_ms;
                    Ok(())
                } else {
                    Err(ErrorCode::BadTelemetryPeriod)
                }
            }
            HostMsg::SetParams(params) => match params.validate() {
                Ok(()) => {
                    self.params = params;
                    Ok(())
                }
                Err(e) => Err(ErrorCode::InvalidParams(e)),
            },
        })
    }

    /// Stores a whole plan at once, as a host that holds it does (begin,
    /// one chunk, commit); started if `start`.
    pub fn store_plan(
        &mut self,
        plan_id: u32,
        waypoints: &[Waypoint],
        start: bool,
    ) -> Result<PlanInfo, ErrorCode> {
        let count = u16::try_from(waypoints.len()).map_err(|_| ErrorCode::PlanSize {
            capacity: self.plans.capacity(),
        })?;
        self.plans.begin(plan_id, count)?;
        self.plans.chunk(plan_id, 0, waypoints)?;
        let crc32 = hilare_protocol::plan_crc32(waypoints);
        self.commit(plan_id, count, crc32, start)
    }

    fn commit(
        &mut self,
        plan_id: u32,
        count: u16,
        crc32: u32,
        start: bool,
    ) -> Result<PlanInfo, ErrorCode> {
        let c = self.plans.commit(plan_id, count, crc32)?;
        let fresh = matches!(c, Committed::New(_));
        if fresh {
            // The new plan replaces the old one, which stops here.
            self.tracker.plan_loaded();
            self.drive = Drive::Halt;
        }
        let running = matches!(self.tracker.state(), RunState::Running | RunState::Paused);
        if start && (fresh || !running) {
            self.tracker.start(&self.odom.pose());
        }
        Ok(c.info())
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use crate::stepgen::StepGenerator;
    use hilare_protocol::{Millis, Stepping};

    const CAP: usize = 16;

    /// A square of 200 mm from (0, 0) heading along X.
    fn square() -> [Waypoint; 4] {
        [
            Waypoint::new(200.0, 0.0),
            Waypoint::new(200.0, 200.0),
            Waypoint::new(0.0, 200.0),
            Waypoint::new(0.0, 0.0),
        ]
    }

    /// The core on ideal wheels, in virtual milliseconds: a step generator
    /// turns its [`Drive`] into steps, which go back in as odometry.
    struct Rig {
        core: RobotCore<CAP>,
        wheels: StepGenerator,
        now: Millis,
        next_control: Millis,
        events: std::vec::Vec<Event>,
    }

    impl Rig {
        fn new() -> Self {
            Self {
                core: RobotCore::new(Geometry::EPUCK),
                wheels: StepGenerator::new(),
                now: Millis::ZERO,
                next_control: Millis::ZERO,
                events: std::vec::Vec::new(),
            }
        }

        fn apply_drive(&mut self) {
            match self.core.drive() {
                Drive::Halt => self.wheels.halt(),
                Drive::Wheels {
                    right_rad_s,
                    left_rad_s,
                } => self.wheels.set_wheel_speeds(
                    right_rad_s,
                    left_rad_s,
                    &Geometry::EPUCK,
                    Stepping::Bidirectional,
                ),
            }
        }

        fn command(&mut self, msg: HostMsg) -> Result<(), ErrorCode> {
            let r = self.core.handle(&msg).expect("a robot command");
            self.apply_drive();
            r
        }

        fn step_ms(&mut self) {
            self.now += 1;
            let steps = self.wheels.tick();
            self.core.apply_steps(steps);
            if self.now.reached(self.next_control) {
                let events = &mut self.events;
                self.core.control(|e| events.push(e));
                self.apply_drive();
                self.next_control = self.now + self.core.params().control_period_ms as u32;
            }
        }

        fn run_ms(&mut self, ms: u32) {
            for _ in 0..ms {
                self.step_ms();
            }
        }

        fn moving(&self) -> bool {
            self.wheels.executed_velocity(&Geometry::EPUCK) != (0.0, 0.0)
        }
    }

    #[test]
    fn a_stored_plan_runs_to_completion_in_virtual_time() {
        let mut r = Rig::new();
        assert_eq!(r.command(HostMsg::Start), Err(ErrorCode::NoPlan));
        let info = r.core.store_plan(7, &square(), true).expect("stored");
        assert_eq!(info.count, 4);
        assert_eq!(r.core.state(), RunState::Running);
        for _ in 0..60_000 {
            r.step_ms();
            if r.core.state() == RunState::Completed {
                break;
            }
        }
        assert_eq!(
            r.core.state(),
            RunState::Completed,
            "after {} ms",
            r.now.as_ms()
        );
        let reached: std::vec::Vec<_> = r
            .events
            .iter()
            .filter_map(|e| match e {
                Event::WaypointReached { index } => Some(*index),
                _ => None,
            })
            .collect();
        assert_eq!(reached, [0, 1, 2, 3]);
        assert_eq!(r.events.last(), Some(&Event::PlanCompleted { plan_id: 7 }));
        let p = r.core.pose();
        assert!(libm::hypotf(p.x_mm, p.y_mm) < 10.0, "ends home: {p:?}");
        assert_eq!(r.core.drive(), Drive::Halt);
    }

    #[test]
    fn stop_and_pause_halt_the_wheels_at_once_and_resume_goes_on() {
        let mut r = Rig::new();
        r.core.store_plan(1, &square(), true).expect("stored");
        r.run_ms(1_000);
        assert!(r.moving());
        assert_eq!(r.command(HostMsg::Pause), Ok(()));
        assert!(
            !r.moving(),
            "paused within the command, not at the next cycle"
        );
        assert_eq!(r.core.state(), RunState::Paused);
        let paused_at = r.core.pose();
        r.run_ms(500);
        assert_eq!(r.core.pose(), paused_at, "a paused robot stands still");
        assert_eq!(r.command(HostMsg::Resume), Ok(()));
        r.run_ms(500);
        assert!(r.moving());
        assert_eq!(r.command(HostMsg::Stop), Ok(()));
        assert!(!r.moving());
        assert_eq!(r.core.state(), RunState::Stopped);
        assert_eq!(r.command(HostMsg::Resume), Err(ErrorCode::NotRunning));
        assert_eq!(r.command(HostMsg::Pause), Err(ErrorCode::NotRunning));
        let stopped_at = r.core.pose();
        r.run_ms(500);
        assert_eq!(r.core.pose(), stopped_at);
        assert_eq!(r.command(HostMsg::Start), Ok(()), "the plan stays");
        assert_eq!(r.core.tracker().index(), 0, "and starts over");
    }

    #[test]
    fn a_lost_link_faults_the_run_and_stops_the_wheels() {
        let mut r = Rig::new();
        assert!(!r.core.link_lost(|_| panic!("nothing to fault")));
        r.core.store_plan(1, &square(), true).expect("stored");
        r.run_ms(1_000);
        let mut faults = std::vec::Vec::new();
        assert!(r.core.link_lost(|e| faults.push(e)));
        r.apply_drive();
        assert_eq!(faults, [Event::Fault(Fault::LinkLost)]);
        assert_eq!(r.core.state(), RunState::Faulted);
        assert!(!r.moving());
        r.run_ms(500);
        assert!(!r.moving(), "and does not drive on by itself");
        assert!(!r.core.link_lost(|_| panic!("faulted once")));
    }

    #[test]
    fn a_new_plan_stops_the_old_run_and_a_half_received_one_never_runs() {
        let mut r = Rig::new();
        r.core.store_plan(1, &square(), true).expect("stored");
        r.run_ms(1_000);
        let plan = [Waypoint::new(0.0, 100.0), Waypoint::new(0.0, 200.0)];
        r.command(HostMsg::PlanBegin {
            plan_id: 2,
            count: 2,
        })
        .expect("begins");
        let mut chunk = heapless::Vec::new();
        chunk.push(plan[0]).expect("room");
        r.command(HostMsg::PlanChunk {
            plan_id: 2,
            first_index: 0,
            waypoints: chunk,
        })
        .expect("stored");
        let commit = HostMsg::PlanCommit {
            plan_id: 2,
            count: 2,
            crc32: hilare_protocol::plan_crc32(&plan),
            start: false,
        };
        assert_eq!(
            r.command(commit.clone()),
            Err(ErrorCode::IncompletePlan { received: 1 })
        );
        assert!(r.moving(), "the old run goes on");
        assert_eq!(r.core.plan_info().map(|i| i.plan_id), Some(1));
        let mut rest = heapless::Vec::new();
        rest.push(plan[1]).expect("room");
        r.command(HostMsg::PlanChunk {
            plan_id: 2,
            first_index: 1,
            waypoints: rest,
        })
        .expect("stored");
        assert_eq!(r.command(commit.clone()), Ok(()));
        assert!(!r.moving(), "the new plan stopped the old run");
        assert_eq!(r.core.state(), RunState::Ready);
        assert_eq!(r.core.plan(), &plan);
        assert_eq!(
            r.command(commit),
            Ok(()),
            "a repeated commit is no new plan"
        );
        assert_eq!(r.core.state(), RunState::Ready);
    }

    #[test]
    fn a_shift_moves_odometry_from_wherever_it_is() {
        let mut r = Rig::new();
        assert_eq!(
            r.command(HostMsg::SetPose(Pose::new(100.0, 50.0, 3.0))),
            Ok(())
        );
        assert_eq!(
            r.command(HostMsg::ShiftPose {
                dx_mm: 2.5,
                dy_mm: -4.0,
                dtheta_rad: 0.5,
            }),
            Ok(())
        );
        let p = r.core.pose();
        assert!(
            (p.x_mm - 102.5).abs() < 1e-4 && (p.y_mm - 46.0).abs() < 1e-4,
            "{p:?}"
        );
        // 3.5 rad is past π: the heading wraps.
        let want = 3.5 - 2.0 * core::f32::consts::PI;
        assert!((p.theta_rad - want).abs() < 1e-4, "{p:?}");
        for bad in [
            (f32::NAN, 0.0, 0.0),
            (0.0, MAX_SHIFT_MM + 1.0, 0.0),
            (0.0, 0.0, 4.0),
            (0.0, 0.0, -4.0),
            (0.0, 0.0, f32::INFINITY),
        ] {
            assert_eq!(
                r.command(HostMsg::ShiftPose {
                    dx_mm: bad.0,
                    dy_mm: bad.1,
                    dtheta_rad: bad.2,
                }),
                Err(ErrorCode::BadPose),
                "{bad:?}"
            );
            assert_eq!(r.core.pose(), p, "a refused shift moves nothing");
        }
        // Within a shift's bound, but it would put the robot beyond the arena's.
        let edge = Pose::new(hilare_protocol::MAX_COORDINATE_MM - 1.0, 0.0, 0.0);
        assert_eq!(r.command(HostMsg::SetPose(edge)), Ok(()));
        assert_eq!(
            r.command(HostMsg::ShiftPose {
                dx_mm: 2.0,
                dy_mm: 0.0,
                dtheta_rad: 0.0,
            }),
            Err(ErrorCode::BadPose)
        );
        assert_eq!(r.core.pose(), edge);
    }

    #[test]
    fn bad_values_are_refused_and_change_nothing() {
        let mut r = Rig::new();
        let before = r.core.pose();
        assert_eq!(
            r.command(HostMsg::SetPose(Pose::new(f32::NAN, 0.0, 0.0))),
            Err(ErrorCode::BadPose)
        );
        assert_eq!(r.core.pose(), before);
        assert_eq!(
            r.command(HostMsg::SetTelemetry { period_ms: 5 }),
            Err(ErrorCode::BadTelemetryPeriod)
        );
        assert_eq!(r.core.telemetry_period_ms(), DEFAULT_TELEMETRY_PERIOD_MS);
        assert_eq!(
            r.command(HostMsg::SetGeometry {
                wheel_diameter_mm: 0.0,
                axle_mm: 53.0
            }),
            Err(ErrorCode::BadGeometry)
        );
        let mut bad = ControllerParams::PAPER;
        bad.v_r_mm_s = f32::NAN;
        assert!(matches!(
            r.command(HostMsg::SetParams(bad)),
            Err(ErrorCode::InvalidParams(_))
        ));
        assert_eq!(r.core.params(), &ControllerParams::PAPER);
        assert_eq!(
            r.core
                .store_plan(1, &[Waypoint::new(f32::INFINITY, 0.0)], true),
            Err(ErrorCode::BadWaypoint)
        );
        assert_eq!(
            r.core.store_plan(1, &[], true),
            Err(ErrorCode::PlanSize {
                capacity: CAP as u16
            })
        );
        assert_eq!(r.core.state(), RunState::NoPlan);
        assert!(r.core.handle(&HostMsg::Ping { nonce: 1 }).is_none());
    }

    #[test]
    fn counted_steps_move_the_pose_as_ticks_do() {
        let mut ticked = RobotCore::<CAP>::new(Geometry::EPUCK);
        let mut counted = RobotCore::<CAP>::new(Geometry::EPUCK);
        for k in 0..300 {
            ticked.apply_steps(WheelSteps {
                left: 1,
                right: if k % 3 == 0 { 0 } else { 1 },
            });
        }
        counted.apply_counted_steps(300, 200);
        let (a, b) = (ticked.pose(), counted.pose());
        assert_eq!(counted.odometry().steps(), (300, 200));
        assert!(
            libm::hypotf(a.x_mm - b.x_mm, a.y_mm - b.y_mm) < 0.5
                && (a.theta_rad - b.theta_rad).abs() < 1e-3,
            "{a:?} against {b:?}"
        );
    }
}
