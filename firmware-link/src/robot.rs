//! The hilare robot: the link endpoint and the step generator around the
//! [`RobotCore`], with telemetry and the link-loss policy.

use heapless::Deque;
use hilare_protocol::link::robot::RobotLink;
use hilare_protocol::{
    ErrorCode, Event, HostMsg, LinkLoss, Millis, PlanInfo, Pose, RobotMsg, RunState, Telemetry,
    Waypoint, MAX_FRAME_LEN,
};

use crate::geometry::Geometry;
use crate::hal::{ByteLink, Steppers, Wheel};
use crate::robot_core::{Drive, RobotCore};
use crate::stepgen::{StepGenerator, WheelSteps};

/// Requests the host may keep in flight towards this robot.
pub(crate) const HOST_WINDOW: usize = 16;

/// Results and events this robot keeps in flight towards the host.
pub(crate) const ROBOT_WINDOW: usize = 8;

/// What the last control cycle saw and decided.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct CycleInfo {
    /// Robot clock at the cycle.
    pub time: Millis,
    /// Odometry pose the cycle used.
    pub pose: Pose,
    /// Linear velocity the wheels executed over the cycle before (Eq 30, averaged).
    pub v_executed_mm_s: f32,
    /// Angular velocity the wheels executed over the cycle before.
    pub omega_executed_rad_s: f32,
    /// Linear velocity from the steps counted in the cycle before.
    pub v_counted_mm_s: f32,
    /// Commanded linear velocity.
    pub v_cmd_mm_s: f32,
    /// Commanded angular velocity.
    pub omega_cmd_rad_s: f32,
    /// Segment tracked: previous waypoint and reference.
    pub segment: (Waypoint, Waypoint),
    /// Reference waypoint index.
    pub waypoint_index: u16,
    /// Run state after the cycle.
    pub state: RunState,
    /// Whether the run was under way when the cycle began.
    pub was_running: bool,
}

impl CycleInfo {
    /// Before the first cycle: at the origin, nothing commanded.
    pub(crate) const AT_REST: Self = Self {
        time: Millis::ZERO,
        pose: Pose::new(0.0, 0.0, 0.0),
        v_executed_mm_s: 0.0,
        omega_executed_rad_s: 0.0,
        v_counted_mm_s: 0.0,
        v_cmd_mm_s: 0.0,
        omega_cmd_rad_s: 0.0,
        segment: (Waypoint::new(0.0, 0.0), Waypoint::new(0.0, 0.0)),
        waypoint_index: 0,
        state: RunState::NoPlan,
        was_running: false,
    };
}

/// Everything the robot runs, generic over the plan capacity.
pub struct Robot<const CAP: usize> {
    core: RobotCore<CAP>,
    stepgen: StepGenerator,
    link: RobotLink<HOST_WINDOW, ROBOT_WINDOW>,
    firmware_id: &'static str,
    boot_id: u32,
    now: Millis,
    /// Whether `poll` has read the clock yet: the deadlines start from its first reading.
    clock_read: bool,
    next_control: Millis,
    next_telemetry: Millis,
    link_loss: LinkLoss,
    measured: (f32, f32),
    events: EventQueue,
    cycles: u32,
    last_cycle: CycleInfo,
}

/// Events waiting for a host to take them.
///
/// Bounded; when full, the oldest `WaypointReached` goes first (telemetry
/// tells the progress anyway); a `PlanCompleted` or `Fault` is only ever
/// merged with an identical one already waiting.
struct EventQueue(Deque<Event, EVENT_QUEUE_LEN>);

/// Events the robot keeps for a host that is not taking them.
pub(crate) const EVENT_QUEUE_LEN: usize = 16;

impl EventQueue {
    const fn new() -> Self {
        Self(Deque::new())
    }

    fn push(&mut self, ev: Event) {
        if self.0.is_full() && !self.shed_for(&ev) {
            return;
        }
        let _ = self.0.push_back(ev);
    }

    /// Makes room for `ev`; false if `ev` is already waiting and need not be added.
    fn shed_for(&mut self, ev: &Event) -> bool {
        let shed = |e: &Event| matches!(e, Event::WaypointReached { .. });
        let Some(pos) = self.0.iter().position(shed) else {
            if self.0.iter().any(|e| e == ev) {
                return false;
            }
            // Full of distinct completions and faults, which cannot happen
            // with two fault kinds and a host taking any of them; the oldest
            // completion is the least news.
            let pos = self
                .0
                .iter()
                .position(|e| matches!(e, Event::PlanCompleted { .. }))
                .unwrap_or(0);
            self.remove(pos);
            return true;
        };
        self.remove(pos);
        true
    }

    fn remove(&mut self, pos: usize) {
        let mut kept = Deque::new();
        let mut i = 0;
        while let Some(e) = self.0.pop_front() {
            if i != pos {
                let _ = kept.push_back(e);
            }
            i += 1;
        }
        self.0 = kept;
    }

    /// Puts `older` (oldest first) ahead of what waits.
    fn prepend(&mut self, older: impl Iterator<Item = Event>) {
        let mut newer = core::mem::replace(&mut self.0, Deque::new());
        for ev in older.chain(core::iter::from_fn(|| newer.pop_front())) {
            self.push(ev);
        }
    }

    fn pop(&mut self) -> Option<Event> {
        self.0.pop_front()
    }
}

impl<const CAP: usize> Robot<CAP> {
    /// A robot at rest at the origin with the paper's parameters.
    ///
    /// `boot_id` must differ from one boot to the next (a counter in flash, a
    /// random number), so a host can tell a restart from a reconnect.
    ///
    /// It is a `const fn` so that firmware can place the robot, plan buffers
    /// and all, in a `static` without building it on the stack first.
    pub const fn new(geometry: Geometry, firmware_id: &'static str, boot_id: u32) -> Self {
        Self {
            core: RobotCore::new(geometry),
            stepgen: StepGenerator::new(),
            link: RobotLink::new(),
            firmware_id,
            boot_id,
            now: Millis::ZERO,
            clock_read: false,
            next_control: Millis::ZERO,
            next_telemetry: Millis::ZERO,
            link_loss: LinkLoss::DEFAULT,
            measured: (0.0, 0.0),
            events: EventQueue::new(),
            cycles: 0,
            last_cycle: CycleInfo::AT_REST,
        }
    }

    /// Sets the boot identity announced in the hello, for firmware that only
    /// learns it after the robot was built (a hardware random number).
    pub fn set_boot_id(&mut self, boot_id: u32) {
        self.boot_id = boot_id;
    }

    #[cfg(feature = "sim")]
    /// Controller parameters in force.
    pub(crate) fn params(&self) -> &hilare_protocol::ControllerParams {
        self.core.params()
    }

    /// Odometry pose.
    pub fn pose(&self) -> Pose {
        self.core.pose()
    }

    /// Run state.
    pub fn state(&self) -> RunState {
        self.core.state()
    }

    /// The stored plan's waypoints.
    pub fn plan(&self) -> &[Waypoint] {
        self.core.plan()
    }

    /// The stored plan's identity.
    pub fn plan_info(&self) -> Option<PlanInfo> {
        self.core.plan_info()
    }

    #[cfg(feature = "sim")]
    /// Number of control cycles run so far.
    pub(crate) fn control_cycles(&self) -> u32 {
        self.cycles
    }

    #[cfg(feature = "sim")]
    /// What the last control cycle saw and decided.
    pub(crate) fn last_cycle(&self) -> &CycleInfo {
        &self.last_cycle
    }

    /// The 1 ms timer interrupt: Eq 27–29 on both wheels, then Eq 31.
    pub fn tick<S: Steppers>(&mut self, steppers: &mut S) -> WheelSteps {
        let steps = self.stepgen.tick();
        if steps.right != 0 {
            steppers.step(Wheel::Right, steps.right > 0);
        }
        if steps.left != 0 {
            steppers.step(Wheel::Left, steps.left > 0);
        }
        self.core.apply_steps(steps);
        steps
    }

    /// The main loop: reads the link, runs the control cycle when due, sends telemetry.
    ///
    /// `now` is the robot's millisecond clock, free-running from boot; it
    /// may wrap (after 49.7 days), which [`Millis`] is made for.
    pub fn poll<L: ByteLink>(&mut self, now: Millis, io: &mut L) {
        self.now = now;
        if !self.clock_read {
            // A clock need not start at zero; a deadline of zero could lie
            // 24 days ahead of it.
            self.clock_read = true;
            self.next_control = now;
            self.next_telemetry = now;
        }
        let mut buf = [0u8; 64];
        loop {
            let n = io.read(&mut buf).min(buf.len());
            if n == 0 {
                break;
            }
            for &b in &buf[..n] {
                self.link.push_byte(now, b);
            }
        }
        while let Some(incoming) = self.link.poll_message() {
            if let Some(reply) = self.handle(incoming.seq, incoming.msg) {
                // The link hands a request over only when its answer has
                // room, and unreliable answers always do.
                let _ = self.link.send(reply);
            }
        }
        self.check_link_loss(now);
        if now.reached(self.next_control) {
            self.control_cycle();
            self.next_control = now + self.core.params().control_period_ms as u32;
        }
        if let Some(first) = self.link.take_handed_back() {
            let link = &mut self.link;
            let older =
                core::iter::once(first).chain(core::iter::from_fn(|| link.take_handed_back()));
            self.events.prepend(older);
        }
        while self.link.can_send_own() {
            let Some(ev) = self.events.pop() else {
                break;
            };
            let _ = self.link.send(RobotMsg::Event(ev));
        }
        let period_ms = self.core.telemetry_period_ms();
        if self.link.has_session() && period_ms > 0 && now.reached(self.next_telemetry) {
            let _ = self.link.send(RobotMsg::Telemetry(self.telemetry()));
            self.next_telemetry = now + period_ms as u32;
        }
        let mut out = [0u8; MAX_FRAME_LEN];
        while let Some(n) = self.link.poll_transmit(now, &mut out) {
            if !io.write(&out[..n]) {
                break;
            }
        }
    }

    /// Stops a run whose host has been silent for the policy's timeout.
    ///
    /// The timer runs from the last valid frame of any host, not from the
    /// session, so it also fires after the link dropped the session. A robot
    /// that never heard a frame was driven locally (the simulator) and has
    /// no host to lose.
    fn check_link_loss(&mut self, now: Millis) {
        if !self.link_loss.stop {
            return;
        }
        let Some(heard) = self.link.last_heard() else {
            return;
        };
        let events = &mut self.events;
        if now.saturating_since(heard) >= self.link_loss.effective_timeout_ms()
            && self.core.link_lost(|ev| events.push(ev))
        {
            self.stepgen.halt();
        }
    }

    /// Whether a host has said hello since the last restart or link loss.
    pub fn has_session(&self) -> bool {
        self.link.has_session()
    }

    /// The link endpoint's counters.
    pub fn link_stats(&self) -> hilare_protocol::link::LinkStats {
        self.link.stats()
    }

    /// Live state as sent in telemetry.
    pub fn telemetry(&self) -> Telemetry {
        let (steps_left, steps_right) = self.core.odometry().steps();
        Telemetry {
            time_ms: self.now.as_ms(),
            pose: self.core.pose(),
            steps_left,
            steps_right,
            v_mm_s: self.measured.0,
            omega_rad_s: self.measured.1,
            waypoint_index: self.core.tracker().index(),
            state: self.state(),
        }
    }

    /// One control cycle (Fig 4): choose the reference, compute and apply wheel speeds.
    pub(crate) fn control_cycle(&mut self) {
        let period_s = self.core.params().control_period_ms as f32 * 0.001;
        let counted = self.core.take_cycle_velocity(period_s);
        self.measured = self.stepgen.executed_velocity(self.core.geometry());
        let pose = self.core.pose();
        let was_running = self.core.tracker().state() == RunState::Running;
        let events = &mut self.events;
        let decision = self.core.control(|ev| events.push(ev));
        self.apply_drive();
        self.cycles = self.cycles.wrapping_add(1);
        self.last_cycle = CycleInfo {
            time: self.now,
            pose,
            v_executed_mm_s: self.measured.0,
            omega_executed_rad_s: self.measured.1,
            v_counted_mm_s: counted.0,
            v_cmd_mm_s: decision.v_mm_s,
            omega_cmd_rad_s: decision.omega_rad_s,
            segment: self.core.segment(),
            waypoint_index: self.core.tracker().index(),
            state: self.state(),
            was_running,
        };
    }

    /// Turns what the core wants of the wheels into step rates.
    fn apply_drive(&mut self) {
        match self.core.drive() {
            Drive::Halt => self.stepgen.halt(),
            Drive::Wheels {
                right_rad_s,
                left_rad_s,
            } => self.stepgen.set_wheel_speeds(
                right_rad_s,
                left_rad_s,
                self.core.geometry(),
                self.core.params().stepping,
            ),
        }
    }

    /// Carries out one host message; returns the answer to send, if any.
    ///
    /// `seq` is the request's sequence number (`None` for hello and ping).
    /// A chunk that is stored needs no answer: the link's ack says it arrived.
    pub fn handle(&mut self, seq: Option<u16>, msg: HostMsg) -> Option<RobotMsg> {
        let is_chunk = matches!(msg, HostMsg::PlanChunk { .. });
        let result: Result<(), ErrorCode> = match msg {
            HostMsg::AckOnly => return None,
            HostMsg::Hello { nonce, link_loss } => {
                self.link.start_session();
                self.link_loss = link_loss;
                let mut firmware_id = heapless::String::new();
                for c in self.firmware_id.chars() {
                    if firmware_id.push(c).is_err() {
                        break;
                    }
                }
                return Some(RobotMsg::Hello {
                    nonce,
                    firmware_id,
                    plan_capacity: self.core.plan_capacity(),
                    max_frame_len: MAX_FRAME_LEN as u16,
                    window: self.link.window(),
                    boot_id: self.boot_id,
                    plan: self.core.plan_info(),
                });
            }
            // A heartbeat from a host this boot never said hello to (the robot
            // restarted, or dropped a silent host): tell it to start over.
            HostMsg::Ping { .. } if !self.link.has_session() => return Some(RobotMsg::NeedHello),
            HostMsg::Ping { nonce } => return Some(RobotMsg::Pong { nonce }),
            ref command => {
                let r = self.core.handle(command).unwrap_or(Ok(()));
                // Only a stop changes the wheels between cycles; a start
                // waits for the next cycle to choose its speeds.
                if self.core.drive() == Drive::Halt {
                    self.stepgen.halt();
                }
                if r.is_ok() && matches!(command, HostMsg::SetTelemetry { .. }) {
                    self.next_telemetry = self.now;
                }
                r
            }
        };
        let seq = seq.unwrap_or(0);
        match result {
            Ok(()) if is_chunk => None,
            Ok(()) => Some(RobotMsg::Done { seq }),
            Err(error) => Some(RobotMsg::Refused { seq, error }),
        }
    }
}
