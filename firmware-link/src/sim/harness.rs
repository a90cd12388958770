//! The daemon's link end and an emulated robot joined by two emulated radios,
//! in virtual time: the link tested and benchmarked without a serial port.

use hilare_protocol::link::host::{HostLink, HostLinkConfig, LinkEvent};
use hilare_protocol::link::upload::{UploadError, UploadOutcome, Uploader};
use hilare_protocol::{Millis, Waypoint, MAX_FRAME_LEN};

use super::radio::{Radio, RadioConfig};
use super::{SimConfig, SimRobot};

/// Host, robot and the radios between them.
pub struct LinkHarness {
    /// The host end, as the daemon drives it.
    pub host: HostLink,
    /// The emulated robot.
    pub robot: SimRobot,
    /// Host → robot.
    pub uplink: Radio,
    /// Robot → host.
    pub downlink: Radio,
    /// Every event the host end reported, in order, with [`LinkHarness::now_ms`] at the time.
    pub events: Vec<(u32, LinkEvent)>,
    /// Whether each step hands the host's events to `events` (a test of a
    /// caller that reads late turns it off).
    pub poll_events: bool,
    start: Millis,
    now_ms: u32,
    robot_connected: bool,
}

/// What an upload through the harness measured.
#[derive(Clone, Debug, PartialEq)]
pub struct UploadRun {
    /// How it ended; `None` if it did not end within the time allowed.
    pub result: Option<Result<UploadOutcome, UploadError>>,
    /// Virtual time from the first request to the end.
    pub elapsed_ms: u32,
    /// Frames the host wrote during the upload.
    pub frames_sent: u64,
    /// Bytes the host wrote during the upload.
    pub bytes_sent: u64,
    /// Requests the host sent again.
    pub retransmissions: u64,
}

impl LinkHarness {
    /// A robot and a host joined by radios with `radio` settings each way.
    ///
    /// Host and robot clocks both start at `sim.clock_start`.
    pub fn new(sim: &SimConfig, host: HostLinkConfig, radio: RadioConfig, seed: u64) -> Self {
        Self {
            host: HostLink::new(host, seed as u32 ^ 0x6869_6c61, sim.clock_start),
            robot: SimRobot::new(sim),
            uplink: Radio::new(radio, seed.wrapping_mul(2).wrapping_add(1)),
            downlink: Radio::new(radio, seed.wrapping_mul(2).wrapping_add(2)),
            events: Vec::new(),
            poll_events: true,
            start: sim.clock_start,
            now_ms: 0,
            robot_connected: true,
        }
    }

    /// Virtual milliseconds since the harness was made.
    pub fn now_ms(&self) -> u32 {
        self.now_ms
    }

    /// The host's clock now: the start plus [`LinkHarness::now_ms`], wrapping.
    pub fn now(&self) -> Millis {
        self.start + self.now_ms
    }

    /// Replaces the robot with a freshly booted one (its plan is gone).
    pub fn restart_robot(&mut self, sim: &SimConfig) {
        self.robot = SimRobot::new(sim);
    }

    /// Cuts the wire (both ways) or joins it again.
    pub fn set_connected(&mut self, connected: bool) {
        self.robot_connected = connected;
    }

    /// Advances one millisecond.
    pub fn step_ms(&mut self) {
        self.now_ms += 1;
        let now_ns = self.now_ms as u64 * 1_000_000;
        let now = self.now();
        let mut frame = [0u8; MAX_FRAME_LEN];
        while let Some(n) = self.host.poll_transmit(now, &mut frame) {
            if self.robot_connected {
                self.uplink.send(now_ns, &frame[..n]);
            }
        }
        let mut bytes = Vec::new();
        self.uplink.recv(now_ns, &mut bytes);
        self.robot.host_send(&bytes);
        self.robot.step_ms();
        let out = self.robot.host_take();
        if self.robot_connected {
            self.downlink.send(now_ns, &out);
        }
        bytes.clear();
        self.downlink.recv(now_ns, &mut bytes);
        self.host.push_bytes(now, &bytes);
        while self.poll_events {
            let Some(ev) = self.host.poll_event() else {
                break;
            };
            self.events.push((self.now_ms, ev));
        }
    }

    /// Runs until `done` says so or `max_ms` pass; returns whether `done` did.
    pub fn run_until(&mut self, max_ms: u32, mut done: impl FnMut(&Self) -> bool) -> bool {
        for _ in 0..max_ms {
            if done(self) {
                return true;
            }
            self.step_ms();
        }
        done(self)
    }

    /// Waits for the handshake.
    pub fn connect(&mut self, max_ms: u32) -> bool {
        self.run_until(max_ms, |h| h.host.is_up())
    }

    /// Uploads a plan, calling `during` every millisecond (to inject faults).
    pub fn upload_with(
        &mut self,
        waypoints: &[Waypoint],
        plan_id: u32,
        start: bool,
        max_ms: u32,
        mut during: impl FnMut(&mut Self, &Uploader<&[Waypoint]>),
    ) -> UploadRun {
        let before = self.host.stats();
        let t0 = self.now_ms;
        let mut up = Uploader::new(waypoints, plan_id, start);
        let mut seen = self.events.len();
        for _ in 0..max_ms {
            up.poll(&mut self.host);
            if up.result().is_some() {
                break;
            }
            during(self, &up);
            self.step_ms();
            while seen < self.events.len() {
                let ev = self.events[seen].1.clone();
                up.on_event(&ev, &mut self.host);
                seen += 1;
            }
        }
        let after = self.host.stats();
        UploadRun {
            result: up.result(),
            elapsed_ms: self.now_ms - t0,
            frames_sent: after.frames_sent - before.frames_sent,
            bytes_sent: after.bytes_sent - before.bytes_sent,
            retransmissions: after.retransmissions - before.retransmissions,
        }
    }

    /// Uploads a plan with no fault injection.
    pub fn upload(
        &mut self,
        waypoints: &[Waypoint],
        plan_id: u32,
        start: bool,
        max_ms: u32,
    ) -> UploadRun {
        self.upload_with(waypoints, plan_id, start, max_ms, |_, _| {})
    }
}
