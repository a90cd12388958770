//! The messages of the link: one enum each way, postcard-encoded.
//!
//! Numbers on the wire are fixed-size types (`f32`, `u16`, `u32`, `i32`) with
//! their unit in the field name; postcard writes integers as varints and
//! floats as 4 little-endian bytes.

use serde::{Deserialize, Serialize};
// The OpenAPI derive names `String` and `Vec` unqualified, so heapless' are named in full below.
#[cfg(feature = "openapi")]
use std::{string::String, vec::Vec};

use crate::MAX_CHUNK_WAYPOINTS;

/// One point of a plan, in the arena frame.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Waypoint {
    /// X coordinate, millimetres.
    pub x_mm: f32,
    /// Y coordinate, millimetres.
    pub y_mm: f32,
}

impl Waypoint {
    /// A waypoint at (`x_mm`, `y_mm`).
    pub const fn new(x_mm: f32, y_mm: f32) -> Self {
        Self { x_mm, y_mm }
    }
}

/// Position and heading of the robot's axle centre in the arena frame.
///
/// The one pose type: on the wire, in telemetry, in configuration files, in
/// the HTTP API and in JSON output. In a self-describing format (TOML, JSON)
/// the heading may be left out (0) and unknown fields are refused; neither
/// changes postcard.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// X coordinate, millimetres.
    pub x_mm: f32,
    /// Y coordinate, millimetres.
    pub y_mm: f32,
    /// Heading from the X axis, radians, counter-clockwise positive.
    #[serde(default)]
    pub theta_rad: f32,
}

impl Pose {
    /// A pose at (`x_mm`, `y_mm`) heading `theta_rad`.
    pub const fn new(x_mm: f32, y_mm: f32, theta_rad: f32) -> Self {
        Self {
            x_mm,
            y_mm,
            theta_rad,
        }
    }
}

/// How the motor-speed limit (paper Eq 22–24) is enforced.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum MotorLimit {
    /// Scale `v` and `ω` together by `a / (|v| + |W_T·ω/2|)`: keeps the
    /// curvature the controller asked for.
    #[default]
    Scale,
    /// Eq 23 exactly as printed (it subtracts `v_max`), for comparison only.
    PaperPrinted,
}

/// Which way a wheel's stepper may turn (paper Eq 28).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Stepping {
    /// Steps in both directions, so a wheel can turn backwards.
    #[default]
    Bidirectional,
    /// Eq 28 as printed: a wheel asked to turn backwards stands still.
    ForwardOnly,
}

/// What the robot does once it is within `d_t_mm` of the final waypoint.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum FinalApproach {
    /// Keep driving, slowing down, until within `stop_tolerance_mm` of it.
    #[default]
    Precise,
    /// Stop at once, up to `d_t_mm` short of it, as in the paper.
    Paper,
}

/// Which tracking law steers the robot.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ControlLaw {
    /// The paper's: Kanayama's law towards the current waypoint (Eq 7), switching at `d_T`.
    #[default]
    Kanayama,
    /// hilare's: pure pursuit of a point `lookahead_mm` ahead along the path,
    /// across corners, slowing only as much as `ω_max` needs for the curvature.
    Lookahead,
}

/// Parameters of the paper's controller (section 2), settable at run time.
///
/// Gains are for millimetres, seconds and radians, the units the paper's
/// chosen values work with (see `docs/paper-errata.md`).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct ControllerParams {
    /// Gain on the longitudinal error `x_e` (Eq 7), 1/s.
    pub k1: f32,
    /// Gain on the lateral error `y_e` (Eq 7), 1/mm².
    pub k2: f32,
    /// Gain on the heading error `sin θ_e` (Eq 7), 1/mm.
    pub k3: f32,
    /// Reference linear velocity `v_r`.
    pub v_r_mm_s: f32,
    /// Reference angular velocity `ω_r`.
    pub omega_r_rad_s: f32,
    /// User limit `v_max` (Eq 9).
    pub v_max_mm_s: f32,
    /// User limit `v_min` (Eq 10).
    pub v_min_mm_s: f32,
    /// User limit `ω_max` on |ω| (Eq 12).
    pub omega_max_rad_s: f32,
    /// User limit `ω_min` on |ω| (Eq 13).
    pub omega_min_rad_s: f32,
    /// Transition distance `d_T` at which the next waypoint is taken (Eq 8).
    pub d_t_mm: f32,
    /// Largest wheel speed of the motors, `ω_1max = ω_2max` (Eq 17).
    pub wheel_omega_max_rad_s: f32,
    /// Period of the control loop, `T_lag`.
    pub control_period_ms: u16,
    /// How Eq 22–24 is enforced.
    pub motor_limit: MotorLimit,
    /// Whether wheels may step backwards.
    pub stepping: Stepping,
    /// Behaviour at the final waypoint.
    pub final_approach: FinalApproach,
    /// Distance to the final waypoint at which a precise approach ends.
    pub stop_tolerance_mm: f32,
    /// Tracking law.
    pub law: ControlLaw,
    /// Look-ahead distance along the path for [`ControlLaw::Lookahead`].
    pub lookahead_mm: f32,
}

impl ControllerParams {
    /// The paper's chosen parameters (section 4.1, Table 1) with hilare's
    /// corrections of its errata switched on.
    pub const PAPER: Self = Self {
        k1: 0.0247,
        k2: 2.9671,
        k3: 0.552,
        v_r_mm_s: 40.0,
        omega_r_rad_s: 0.0,
        v_max_mm_s: 41.0,
        v_min_mm_s: 0.0,
        omega_max_rad_s: 0.747,
        omega_min_rad_s: 0.0,
        d_t_mm: 27.0,
        // 1000 steps/s of a 1000-step wheel (section 4.1); Table 1's 3.25 is
        // 130 mm/s divided by the diameter instead of the radius.
        wheel_omega_max_rad_s: core::f32::consts::TAU,
        control_period_ms: 5,
        motor_limit: MotorLimit::Scale,
        stepping: Stepping::Bidirectional,
        final_approach: FinalApproach::Precise,
        stop_tolerance_mm: 1.0,
        law: ControlLaw::Kanayama,
        lookahead_mm: 40.0,
    };

    /// The paper's controller with none of hilare's corrections: Eq 23 as
    /// printed, forward-only stepping, stop at `d_T` from the last waypoint.
    pub const PAPER_AS_PRINTED: Self = Self {
        motor_limit: MotorLimit::PaperPrinted,
        stepping: Stepping::ForwardOnly,
        final_approach: FinalApproach::Paper,
        wheel_omega_max_rad_s: 3.25,
        ..Self::PAPER
    };

    /// Checks that every value is within its range ([`Param::range`]) and the limits are consistent.
    pub fn validate(&self) -> Result<(), ParamError> {
        for param in Param::ALL {
            let (lo, hi) = param.range();
            // NaN is in no range, so non-finite values are refused here too.
            if !(lo..=hi).contains(&param.value(self)) {
                return Err(ParamError::OutOfRange(param));
            }
        }
        if self.v_min_mm_s > self.v_max_mm_s {
            return Err(ParamError::VelocityRange);
        }
        if self.omega_min_rad_s > self.omega_max_rad_s {
            return Err(ParamError::AngularVelocityRange);
        }
        if self.stop_tolerance_mm > self.d_t_mm {
            return Err(ParamError::StopToleranceAboveDt);
        }
        if self.control_period_ms == 0 || self.control_period_ms > 1000 {
            return Err(ParamError::ControlPeriod);
        }
        Ok(())
    }
}

/// A numeric controller parameter, for naming it in a refusal.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Param {
    /// `k1`.
    K1,
    /// `k2`.
    K2,
    /// `k3`.
    K3,
    /// `v_r_mm_s`.
    VR,
    /// `omega_r_rad_s`.
    OmegaR,
    /// `v_max_mm_s`.
    VMax,
    /// `v_min_mm_s`.
    VMin,
    /// `omega_max_rad_s`.
    OmegaMax,
    /// `omega_min_rad_s`.
    OmegaMin,
    /// `d_t_mm`.
    DT,
    /// `wheel_omega_max_rad_s`.
    WheelOmegaMax,
    /// `stop_tolerance_mm`.
    StopTolerance,
    /// `lookahead_mm`.
    Lookahead,
}

impl Param {
    /// Every numeric parameter, in the order they are checked.
    pub(crate) const ALL: [Param; 13] = [
        Param::K1,
        Param::K2,
        Param::K3,
        Param::VR,
        Param::OmegaR,
        Param::VMax,
        Param::VMin,
        Param::OmegaMax,
        Param::OmegaMin,
        Param::DT,
        Param::WheelOmegaMax,
        Param::StopTolerance,
        Param::Lookahead,
    ];

    /// Its name in JSON and TOML.
    pub(crate) const fn name(self) -> &'static str {
        match self {
            Param::K1 => "k1",
            Param::K2 => "k2",
            Param::K3 => "k3",
            Param::VR => "v_r_mm_s",
            Param::OmegaR => "omega_r_rad_s",
            Param::VMax => "v_max_mm_s",
            Param::VMin => "v_min_mm_s",
            Param::OmegaMax => "omega_max_rad_s",
            Param::OmegaMin => "omega_min_rad_s",
            Param::DT => "d_t_mm",
            Param::WheelOmegaMax => "wheel_omega_max_rad_s",
            Param::StopTolerance => "stop_tolerance_mm",
            Param::Lookahead => "lookahead_mm",
        }
    }

    /// Allowed values, inclusive.
    ///
    /// Wide enough for the paper's Table 2 search ranges (k ∈ [0, 5],
    /// v_max ∈ [40, 100] mm/s, ω_max ∈ [0, 0.75] rad/s) and for robots
    /// faster than an e-puck; narrow enough that no value leaves a robot
    /// "running" without moving (a zero speed, a motor limit of 1e-30) or
    /// ends a run far from its goal (a stop tolerance of 1e20).
    pub const fn range(self) -> (f32, f32) {
        match self {
            Param::K1 | Param::K2 | Param::K3 => (0.0, 100.0),
            Param::VR | Param::VMax => (1.0, 1000.0),
            Param::VMin => (-1000.0, 1000.0),
            Param::OmegaR => (-20.0, 20.0),
            Param::OmegaMax | Param::OmegaMin => (0.0, 20.0),
            Param::DT | Param::Lookahead => (0.1, 1000.0),
            // A stepper wheel of an e-puck-class robot turns at most a few
            // turns a second (the e-puck's 1000 steps/s is 2π rad/s); below
            // 0.5 rad/s it barely crawls.
            Param::WheelOmegaMax => (0.5, 30.0),
            Param::StopTolerance => (0.01, 1000.0),
        }
    }

    /// Its unit, for messages.
    pub(crate) const fn unit(self) -> &'static str {
        match self {
            Param::K1 => "1/s",
            Param::K2 => "1/mm²",
            Param::K3 => "1/mm",
            Param::VR | Param::VMax | Param::VMin => "mm/s",
            Param::OmegaR | Param::OmegaMax | Param::OmegaMin | Param::WheelOmegaMax => "rad/s",
            Param::DT | Param::StopTolerance | Param::Lookahead => "mm",
        }
    }

    /// Its value in `p`.
    pub const fn value(self, p: &ControllerParams) -> f32 {
        match self {
            Param::K1 => p.k1,
            Param::K2 => p.k2,
            Param::K3 => p.k3,
            Param::VR => p.v_r_mm_s,
            Param::OmegaR => p.omega_r_rad_s,
            Param::VMax => p.v_max_mm_s,
            Param::VMin => p.v_min_mm_s,
            Param::OmegaMax => p.omega_max_rad_s,
            Param::OmegaMin => p.omega_min_rad_s,
            Param::DT => p.d_t_mm,
            Param::WheelOmegaMax => p.wheel_omega_max_rad_s,
            Param::StopTolerance => p.stop_tolerance_mm,
            Param::Lookahead => p.lookahead_mm,
        }
    }
}

impl Default for ControllerParams {
    fn default() -> Self {
        Self::PAPER
    }
}

/// Why a set of controller parameters was refused.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamError {
    /// A value is NaN or infinite (firmware before [`ParamError::OutOfRange`]).
    NotFinite,
    /// k1, k2 or k3 is negative (likewise).
    NegativeGain,
    /// `v_min_mm_s` is above `v_max_mm_s`.
    VelocityRange,
    /// `ω_min` is negative or above `ω_max`.
    AngularVelocityRange,
    /// `d_t_mm`, `stop_tolerance_mm` or `lookahead_mm` is not positive (likewise).
    Distance,
    /// `wheel_omega_max_rad_s` is not positive (likewise).
    MotorLimit,
    /// `control_period_ms` is not in 1..=1000.
    ControlPeriod,
    /// A value is outside its [`Param::range`] (or not finite).
    OutOfRange(Param),
    /// `stop_tolerance_mm` is above `d_t_mm`.
    StopToleranceAboveDt,
}

impl core::fmt::Display for ParamError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::NotFinite => "every controller parameter must be a finite number",
            Self::NegativeGain => "gains k1, k2 and k3 must not be negative",
            Self::VelocityRange => "v_min_mm_s must not exceed v_max_mm_s",
            Self::AngularVelocityRange => "omega_min_rad_s must be between 0 and omega_max_rad_s",
            Self::Distance => "d_t_mm, stop_tolerance_mm and lookahead_mm must be positive",
            Self::MotorLimit => "wheel_omega_max_rad_s must be positive",
            Self::ControlPeriod => "control_period_ms must be between 1 and 1000",
            Self::OutOfRange(p) => {
                let (lo, hi) = p.range();
                return write!(f, "{} must be from {lo} to {hi} {}", p.name(), p.unit());
            }
            Self::StopToleranceAboveDt => {
                "stop_tolerance_mm must not exceed d_t_mm: the run would end farther from its goal than the waypoints are taken"
            }
        })
    }
}

impl core::error::Error for ParamError {}

/// What a host asks of a robot.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub enum HostMsg {
    /// Opens a session; the robot answers with [`RobotMsg::Hello`].
    Hello {
        /// Echoed in the answer so a stale hello is told apart.
        nonce: u32,
        /// What the robot does if this host goes silent while a plan runs.
        link_loss: LinkLoss,
    },
    /// Starts receiving a plan of `count` waypoints into the spare buffer.
    PlanBegin {
        /// Host-chosen identifier of this plan.
        plan_id: u32,
        /// Number of waypoints the plan will have.
        count: u16,
    },
    /// Waypoints `first_index..first_index + waypoints.len()` of a plan.
    PlanChunk {
        /// The plan these belong to.
        plan_id: u32,
        /// Index of the first waypoint in this chunk.
        first_index: u16,
        /// The waypoints themselves.
        waypoints: heapless::Vec<Waypoint, MAX_CHUNK_WAYPOINTS>,
    },
    /// Makes the received plan the robot's plan, if it is whole and the CRC matches.
    PlanCommit {
        /// The plan to commit.
        plan_id: u32,
        /// Number of waypoints, as in `PlanBegin`.
        count: u16,
        /// CRC-32 of all waypoints (see [`crate::plan_crc32`]).
        crc32: u32,
        /// Start running the plan at once.
        start: bool,
    },
    /// Runs the stored plan from its first waypoint.
    Start,
    /// Stops the motors and ends the run.
    Stop,
    /// Holds the motors; the run goes on with `Resume`.
    Pause,
    /// Continues a paused run.
    Resume,
    /// Sets the odometry pose.
    SetPose(Pose),
    /// Replaces the controller parameters.
    SetParams(ControllerParams),
    /// Sets how often telemetry is sent: every `period_ms` (10 to 10000), or never (0).
    SetTelemetry {
        /// Telemetry period; 20 ms is 50 Hz.
        period_ms: u16,
    },
    /// Asks for a [`RobotMsg::Pong`]; also the host's heartbeat.
    Ping {
        /// Echoed in the answer.
        nonce: u32,
    },
    /// Carries only the packet's acknowledgement.
    AckOnly,
    /// Replaces the drive geometry the odometry and wheel speeds use, e.g. with
    /// a robot's measured wheels. The pose is kept; steps per revolution are
    /// the motors' own and stay.
    SetGeometry {
        /// Wheel diameter `d_w`, 10 to 500 mm.
        wheel_diameter_mm: f32,
        /// Distance between the wheels `W_T`, 10 to 500 mm.
        axle_mm: f32,
    },
    /// Adds an offset to the odometry pose, wherever the robot is when it
    /// lands: a ground-truth correction that holds however late it arrives
    /// (an absolute `SetPose` would be off by how far the robot moved since
    /// the host last heard from it).
    ShiftPose {
        /// Added to x, mm (at most [`MAX_SHIFT_MM`] either way).
        dx_mm: f32,
        /// Added to y, mm (at most [`MAX_SHIFT_MM`] either way).
        dy_mm: f32,
        /// Added to the heading, rad (at most π either way).
        dtheta_rad: f32,
    },
}

/// Largest offset in x or y of one [`HostMsg::ShiftPose`], mm.
pub const MAX_SHIFT_MM: f32 = 1000.0;

/// What a robot does on its own when it hears nothing from its host.
///
/// Sent in every hello; the robot keeps the policy of its latest session,
/// also after it dropped that session.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinkLoss {
    /// Silence from the host, in ms, after which a running or paused plan is
    /// stopped (if `stop`); the robot takes at least [`LinkLoss::MIN_TIMEOUT_MS`].
    pub timeout_ms: u16,
    /// Stop the motors and fault the run (`true`), or keep running the plan.
    pub stop: bool,
}

impl LinkLoss {
    /// Shortest timeout a robot applies: two of the host's idle heartbeats
    /// (500 ms apart), so one lost heartbeat never stops a healthy link.
    pub const MIN_TIMEOUT_MS: u16 = 1_000;

    /// Stop after 1.5 s, three of the host's idle heartbeats.
    pub const DEFAULT: Self = Self {
        timeout_ms: 1_500,
        stop: true,
    };

    /// The timeout the robot applies, in ms.
    pub fn effective_timeout_ms(&self) -> u32 {
        self.timeout_ms.max(Self::MIN_TIMEOUT_MS) as u32
    }
}

impl Default for LinkLoss {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Whether `mm` is a plausible wheel diameter or axle length for [`HostMsg::SetGeometry`].
pub fn geometry_length_ok(mm: f32) -> bool {
    mm.is_finite() && (10.0..=500.0).contains(&mm)
}

impl HostMsg {
    /// Whether the message travels on the reliable channel.
    pub(crate) fn is_reliable(&self) -> bool {
        !matches!(self, Self::Hello { .. } | Self::Ping { .. } | Self::AckOnly)
    }
}

/// Acknowledgement of the reverse direction's reliable packets.
///
/// Every packet with a sequence number below `next` has arrived; bit `i` of
/// `sack` says that `next + 1 + i` has arrived too (selective ack).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Ack {
    /// Next sequence number expected in order.
    pub next: u16,
    /// Packets received beyond `next`, one bit each.
    pub sack: u16,
}

/// A host message as sent: reliable ones carry a sequence number.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct HostPacket {
    /// Acknowledges the robot's reliable packets.
    pub ack: Ack,
    /// Sequence number of a reliable packet; `None` for unreliable ones.
    pub seq: Option<u16>,
    /// The request.
    pub msg: HostMsg,
}

/// The plan a robot holds, as reported in its hello.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanInfo {
    /// Identifier given by the host that uploaded it.
    pub plan_id: u32,
    /// Number of waypoints.
    pub count: u16,
    /// CRC-32 of its waypoints.
    pub crc32: u32,
}

/// Where the robot is in running its plan.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// No plan stored.
    #[default]
    NoPlan,
    /// A plan is stored and not running.
    Ready,
    /// Driving the plan.
    Running,
    /// Holding still in the middle of a run.
    Paused,
    /// Reached the final waypoint.
    Completed,
    /// Stopped on request before the end.
    Stopped,
    /// Stopped by a fault.
    Faulted,
}

/// Live state of the robot, sent at the telemetry rate.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct Telemetry {
    /// Robot clock, milliseconds since boot.
    pub time_ms: u32,
    /// Odometry pose.
    pub pose: Pose,
    /// Steps taken by the left wheel since boot, forward positive.
    pub steps_left: i32,
    /// Steps taken by the right wheel since boot, forward positive.
    pub steps_right: i32,
    /// Linear velocity the wheels executed over the last control cycle.
    pub v_mm_s: f32,
    /// Angular velocity the wheels executed over the last control cycle.
    pub omega_rad_s: f32,
    /// Index of the waypoint being tracked.
    pub waypoint_index: u16,
    /// Run state.
    pub state: RunState,
}

/// Why the robot stopped on its own.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// The host went silent for longer than the robot tolerates while running.
    LinkLost,
    /// The final approach did not converge in time.
    ApproachTimeout,
}

/// Something that happened on the robot.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Event {
    /// The robot came within `d_T` of waypoint `index` and moved on.
    WaypointReached {
        /// Index of the waypoint.
        index: u16,
    },
    /// The run ended at the final waypoint.
    PlanCompleted {
        /// The plan that completed.
        plan_id: u32,
    },
    /// The robot stopped because of a fault.
    Fault(Fault),
}

/// Why the robot refused a request.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorCode {
    /// A plan of more waypoints than the robot's capacity, or of none.
    PlanSize {
        /// Waypoints the robot can hold.
        capacity: u16,
    },
    /// A chunk or commit for a plan that is not being received.
    UnknownPlan,
    /// A chunk reaching past the announced count.
    ChunkOutOfRange,
    /// A waypoint coordinate is not finite or beyond ±100 m.
    BadWaypoint,
    /// A commit before every waypoint arrived.
    IncompletePlan {
        /// Waypoints received so far.
        received: u16,
    },
    /// A commit whose CRC does not match the waypoints received.
    CrcMismatch {
        /// CRC over what the robot received.
        actual: u32,
    },
    /// `Start` without a stored plan.
    NoPlan,
    /// `Pause` or `Resume` when no run is in that state.
    NotRunning,
    /// Refused controller parameters.
    InvalidParams(ParamError),
    /// A pose with a non-finite number or a position beyond ±100 m.
    BadPose,
    /// A telemetry period outside 10 to 10000 ms (and not 0).
    BadTelemetryPeriod,
    /// A wheel diameter or axle length outside 10 to 500 mm.
    BadGeometry,
}

impl core::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            Self::PlanSize { capacity } => write!(f, "a plan must have 1 to {capacity} waypoints"),
            Self::UnknownPlan => f.write_str("no upload of that plan is in progress"),
            Self::ChunkOutOfRange => {
                f.write_str("a chunk reaches past the plan's announced length")
            }
            Self::BadWaypoint => f.write_str("a waypoint is not finite or lies beyond ±100 m"),
            Self::IncompletePlan { received } => {
                write!(
                    f,
                    "the plan is incomplete: only {received} waypoints arrived"
                )
            }
            Self::CrcMismatch { actual } => {
                write!(
                    f,
                    "the plan's CRC does not match the waypoints that arrived ({actual:#010x})"
                )
            }
            Self::NoPlan => f.write_str("the robot holds no plan; upload one first"),
            Self::NotRunning => f.write_str(
                "no run is in that state: pause needs a running plan, resume a paused one",
            ),
            Self::InvalidParams(e) => write!(f, "controller parameters refused: {e}"),
            Self::BadPose => f.write_str("the pose must be finite and within ±100 m"),
            Self::BadTelemetryPeriod => {
                f.write_str("the telemetry period must be 0 or 10 to 10000 ms")
            }
            Self::BadGeometry => f.write_str("wheel diameter and axle length must be 10 to 500 mm"),
        }
    }
}

/// What a robot tells a host.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub enum RobotMsg {
    /// Answer to `Hello`: who the robot is and what it can take.
    Hello {
        /// The host's nonce, echoed.
        nonce: u32,
        /// Firmware name and version, e.g. `hilare-sim 0.1.0`.
        firmware_id: heapless::String<24>,
        /// Most waypoints a plan may have.
        plan_capacity: u16,
        /// Longest frame the robot accepts, delimiter included.
        max_frame_len: u16,
        /// Frames the host may have in flight.
        window: u8,
        /// Changes at every boot, so a host tells a restart from a reconnect.
        boot_id: u32,
        /// The plan the robot already holds, if any.
        plan: Option<PlanInfo>,
    },
    /// The request with this sequence number was carried out.
    Done {
        /// Sequence number of the request.
        seq: u16,
    },
    /// The request with this sequence number was refused.
    Refused {
        /// Sequence number of the request.
        seq: u16,
        /// Why.
        error: ErrorCode,
    },
    /// Live state.
    Telemetry(Telemetry),
    /// Something happened.
    Event(Event),
    /// Answer to `Ping`.
    Pong {
        /// The host's nonce, echoed.
        nonce: u32,
    },
    /// A frame from the host could not be read.
    BadFrame(FrameErrorKind),
    /// A reliable packet arrived before any `Hello` since boot: say hello first.
    NeedHello,
    /// Carries only the packet's acknowledgement.
    AckOnly,
}

impl RobotMsg {
    /// Whether the message travels on the reliable channel.
    pub(crate) fn is_reliable(&self) -> bool {
        matches!(
            self,
            Self::Done { .. } | Self::Refused { .. } | Self::Event(_)
        )
    }
}

/// A robot message as sent: reliable ones carry a sequence number.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct RobotPacket {
    /// Acknowledges the host's reliable packets.
    pub ack: Ack,
    /// Sequence number of a reliable packet; `None` for unreliable ones.
    pub seq: Option<u16>,
    /// The message.
    pub msg: RobotMsg,
}

/// Kind of a frame that could not be read, reported back to the sender.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameErrorKind {
    /// Longer than [`crate::MAX_FRAME_LEN`].
    TooLong,
    /// Not valid COBS.
    Cobs,
    /// Shorter than a version byte and a CRC.
    TooShort,
    /// CRC trailer mismatch.
    Crc,
    /// Protocol version differs.
    Version {
        /// Version of the frame received.
        got: u8,
        /// Version this end speaks.
        expected: u8,
    },
    /// The payload is not a message of this protocol.
    Payload,
}
