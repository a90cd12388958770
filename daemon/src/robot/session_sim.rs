//! The session's sans-IO core joined to an emulated robot by two emulated
//! radios, in virtual time: the tests and `hilare bench stop` drive the
//! daemon's own session logic without a serial port or a wall clock.

use hilare_firmware_link::sim::radio::{Radio, RadioConfig};
use hilare_firmware_link::sim::{SimConfig, SimRobot};
use hilare_protocol::{
    FrameDecoder, HostMsg, HostPacket, Millis, Pose, RunState, Waypoint, MAX_FRAME_LEN,
};
use tokio::sync::{oneshot, watch};

use crate::robot::link::{LinkOptions, UploadReport};
use crate::robot::session::{CommandError, SessionCommand, SessionCore, SessionEvent};

/// Where an upload's result arrives.
pub type UploadReply = oneshot::Receiver<Result<UploadReport, CommandError>>;

/// The session core, an emulated robot and a radio each way, stepped 1 ms at a time.
pub struct SessionHarness {
    /// The daemon's session logic.
    pub core: SessionCore,
    /// The emulated robot.
    pub robot: SimRobot,
    /// Host → robot.
    pub uplink: Radio,
    /// Robot → host.
    pub downlink: Radio,
    /// Virtual time since the start.
    pub now_ms: u32,
    /// What both clocks read at the start.
    pub clock_start: Millis,
    /// Decodes what reaches the robot, to see when each request arrives.
    pub sniffer: FrameDecoder,
    /// (arrival ms, message) of every host frame the robot received.
    pub arrivals: Vec<(u32, HostMsg)>,
    /// Every event the session reported, in order.
    pub events: Vec<SessionEvent>,
}

impl SessionHarness {
    /// A robot at the paper's start pose behind `radio` each way.
    pub fn new(radio: RadioConfig, seed: u64) -> Self {
        Self::with_options(
            radio,
            seed,
            LinkOptions {
                baud: radio.baud,
                ..LinkOptions::default()
            },
        )
    }

    /// The same with the session's link options given.
    pub fn with_options(radio: RadioConfig, seed: u64, opts: LinkOptions) -> Self {
        Self::with_clocks(radio, seed, opts, Millis::ZERO)
    }

    /// The same with both clocks starting at `clock_start` (e.g. just before they wrap).
    pub fn with_clocks(
        radio: RadioConfig,
        seed: u64,
        opts: LinkOptions,
        clock_start: Millis,
    ) -> Self {
        let sim = SimConfig {
            start: Pose::new(200.0, 200.0, 0.0),
            clock_start,
            ..SimConfig::default()
        };
        Self {
            clock_start,
            core: SessionCore::new(opts.host_config(), 7, clock_start),
            robot: SimRobot::new(&sim),
            uplink: Radio::new(radio, seed * 2 + 1),
            downlink: Radio::new(radio, seed * 2 + 2),
            now_ms: 0,
            sniffer: FrameDecoder::new(),
            arrivals: Vec::new(),
            events: Vec::new(),
        }
    }

    /// Virtual time as the session reads it.
    pub fn now(&self) -> Millis {
        self.clock_start + self.now_ms
    }

    /// Advances one millisecond.
    pub fn step_ms(&mut self) {
        self.now_ms += 1;
        let now_ns = self.now_ms as u64 * 1_000_000;
        let mut frame = [0u8; MAX_FRAME_LEN];
        while let Some(n) = self.core.poll_transmit(self.now(), &mut frame) {
            self.uplink.send(now_ns, &frame[..n]);
        }
        let mut bytes = Vec::new();
        self.uplink.recv(now_ns, &mut bytes);
        for &b in &bytes {
            if let Some(Ok(p)) = self.sniffer.push::<HostPacket>(b) {
                self.arrivals.push((self.now_ms, p.msg));
            }
        }
        self.robot.host_send(&bytes);
        self.robot.step_ms();
        let out = self.robot.host_take();
        self.downlink.send(now_ns, &out);
        bytes.clear();
        self.downlink.recv(now_ns, &mut bytes);
        self.core.push_bytes(self.now(), &bytes);
        while let Some(ev) = self.core.poll_event() {
            self.events.push(ev);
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

    /// Hands the session a request.
    pub fn request(&mut self, msg: HostMsg) -> oneshot::Receiver<Result<(), CommandError>> {
        let (reply, rx) = oneshot::channel();
        self.core
            .command(self.now(), SessionCommand::Request { msg, reply });
        rx
    }

    /// Hands the session an upload.
    pub fn upload(
        &mut self,
        waypoints: Vec<Waypoint>,
        start: bool,
    ) -> (UploadReply, watch::Receiver<(usize, usize)>) {
        let plan_id = hilare_protocol::plan_crc32(&waypoints);
        let (progress, prx) = watch::channel((0, waypoints.len()));
        let (reply, rx) = oneshot::channel();
        self.core.command(
            self.now(),
            SessionCommand::Upload {
                waypoints,
                plan_id,
                start,
                params: None,
                progress,
                reply,
            },
        );
        (rx, prx)
    }

    /// Uploads and starts `waypoints`, and waits until the upload is confirmed.
    pub fn upload_and_run(&mut self, waypoints: Vec<Waypoint>) {
        let (mut rx, _) = self.upload(waypoints, true);
        let mut result = None;
        assert!(self.run_until(5_000, |_| {
            result = rx.try_recv().ok();
            result.is_some()
        }));
        assert!(matches!(result, Some(Ok(_))), "{result:?}");
        assert_eq!(self.robot.robot().state(), RunState::Running);
    }

    /// Virtual ms from `since` until `msg` reached the robot, if it did.
    pub fn arrived_after(&self, since: u32, msg: &HostMsg) -> Option<u32> {
        self.arrivals
            .iter()
            .find(|(t, m)| *t >= since && m == msg)
            .map(|(t, _)| t - since)
    }
}
