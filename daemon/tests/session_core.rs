//! The session's sans-IO core against the emulated robot, in virtual time:
//! a Stop never waits behind an upload, and a shutdown stops the robot.

use hilare_daemon::link::LinkOptions;
use hilare_daemon::session::{CommandError, SessionCommand, SessionCore, SessionEvent};
use hilare_firmware_link::sim::radio::{Radio, RadioConfig};
use hilare_firmware_link::sim::{SimConfig, SimRobot};
use hilare_protocol::link::host::LinkEvent;
use hilare_protocol::{FrameDecoder, HostMsg, HostPacket, Pose, RunState, Waypoint, MAX_FRAME_LEN};
use tokio::sync::{oneshot, watch};

/// Where an upload's result arrives.
type UploadReply = oneshot::Receiver<Result<hilare_daemon::link::UploadReport, CommandError>>;

/// The session core, an emulated robot and a radio each way, stepped 1 ms at a time.
struct Bench {
    core: SessionCore,
    robot: SimRobot,
    uplink: Radio,
    downlink: Radio,
    now_ms: u32,
    /// Decodes what reaches the robot, to see when each request arrives.
    sniffer: FrameDecoder,
    /// (arrival ms, message) of every host frame the robot received.
    arrivals: Vec<(u32, HostMsg)>,
    events: Vec<SessionEvent>,
}

impl Bench {
    fn new(radio: RadioConfig, seed: u64) -> Self {
        let sim = SimConfig {
            start: Pose::new(200.0, 200.0, 0.0),
            ..SimConfig::default()
        };
        let opts = LinkOptions {
            baud: radio.baud,
            window: None,
        };
        Self {
            core: SessionCore::new(opts.host_config(), 7, 0),
            robot: SimRobot::new(&sim),
            uplink: Radio::new(radio, seed * 2 + 1),
            downlink: Radio::new(radio, seed * 2 + 2),
            now_ms: 0,
            sniffer: FrameDecoder::new(),
            arrivals: Vec::new(),
            events: Vec::new(),
        }
    }

    fn step_ms(&mut self) {
        self.now_ms += 1;
        let now_ns = self.now_ms as u64 * 1_000_000;
        let mut frame = [0u8; MAX_FRAME_LEN];
        while let Some(n) = self.core.poll_transmit(self.now_ms, &mut frame) {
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
        self.core.push_bytes(self.now_ms, &bytes);
        while let Some(ev) = self.core.poll_event() {
            self.events.push(ev);
        }
    }

    fn run_until(&mut self, max_ms: u32, mut done: impl FnMut(&Self) -> bool) -> bool {
        for _ in 0..max_ms {
            if done(self) {
                return true;
            }
            self.step_ms();
        }
        done(self)
    }

    fn request(&mut self, msg: HostMsg) -> oneshot::Receiver<Result<(), CommandError>> {
        let (reply, rx) = oneshot::channel();
        self.core
            .command(self.now_ms, SessionCommand::Request { msg, reply });
        rx
    }

    fn upload(
        &mut self,
        waypoints: Vec<Waypoint>,
        start: bool,
    ) -> (UploadReply, watch::Receiver<(usize, usize)>) {
        let plan_id = hilare_protocol::plan_crc32(&waypoints);
        let (progress, prx) = watch::channel((0, waypoints.len()));
        let (reply, rx) = oneshot::channel();
        self.core.command(
            self.now_ms,
            SessionCommand::Upload {
                waypoints,
                plan_id,
                start,
                progress,
                reply,
            },
        );
        (rx, prx)
    }

    /// Uploads and starts `waypoints`, and waits until the upload is confirmed.
    fn upload_and_run(&mut self, waypoints: Vec<Waypoint>) {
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
    fn arrived_after(&self, since: u32, msg: &HostMsg) -> Option<u32> {
        self.arrivals
            .iter()
            .find(|(t, m)| *t >= since && m == msg)
            .map(|(t, _)| t - since)
    }
}

fn rectangle() -> Vec<Waypoint> {
    [
        (600.0, 200.0),
        (600.0, 500.0),
        (200.0, 500.0),
        (200.0, 200.0),
    ]
    .iter()
    .map(|&(x, y)| Waypoint::new(x, y))
    .collect()
}

/// 4096 waypoints along a zigzag: an upload of several seconds at 115200 baud.
fn large_plan() -> Vec<Waypoint> {
    (0..4096)
        .map(|i| Waypoint::new(200.0 + (i % 64) as f32 * 5.0, 200.0 + (i / 64) as f32 * 5.0))
        .collect()
}

fn answered<T>(
    rx: &mut oneshot::Receiver<Result<T, CommandError>>,
) -> Option<Result<T, CommandError>> {
    rx.try_recv().ok()
}

/// Time a 128-byte frame takes on the wire at `baud`.
fn frame_time_ms(baud: u32) -> f64 {
    MAX_FRAME_LEN as f64 * 10.0 * 1000.0 / baud as f64
}

#[test]
fn stop_reaches_the_robot_within_a_frame_time_whatever_the_upload() {
    for (latency_ms, loss, seed) in [(0, 0.0, 1), (30, 0.0, 2), (30, 0.05, 3)] {
        let radio = RadioConfig {
            latency_ms,
            loss,
            ..RadioConfig::default()
        };
        let mut b = Bench::new(radio, seed);
        assert!(b.run_until(3_000, |b| b.core.link().is_up()), "handshake");
        // A plan runs, then a large one is being uploaded when the user presses Stop.
        b.upload_and_run(rectangle());
        let (mut big, progress) = b.upload(large_plan(), true);
        assert!(
            b.run_until(10_000, |_| progress.borrow().0 >= 1200),
            "upload under way"
        );
        let asked_ms = b.now_ms;
        let mut stop = b.request(HostMsg::Stop);
        assert!(b.run_until(5_000, |b| b
            .arrived_after(asked_ms, &HostMsg::Stop)
            .is_some()));
        // On a lossy radio the first copy may be lost and come again after a
        // timeout, so the bound is checked where nothing is lost.
        let bound_ms = frame_time_ms(radio.baud) + 10.0 + latency_ms as f64;
        if loss == 0.0 {
            let t = b
                .arrived_after(asked_ms, &HostMsg::Stop)
                .unwrap_or(u32::MAX) as f64;
            assert!(
                t <= bound_ms,
                "latency {latency_ms} ms: the stop took {t} ms to reach the robot, bound {bound_ms:.1} ms"
            );
        }
        assert!(b.run_until(5_000, |b| b.robot.robot().state() == RunState::Stopped));
        b.run_until(2_000, |_| false);
        assert_eq!(
            answered(&mut stop).map(|r| r.is_ok()),
            Some(true),
            "stop confirmed"
        );
        match answered(&mut big) {
            Some(Err(CommandError::Refused(m))) => assert!(m.contains("abandoned"), "{m}"),
            other => panic!("the upload must be abandoned by the stop, got {other:?}"),
        }
        // The half-sent plan never runs: the robot keeps the rectangle, stopped.
        let info = b.robot.robot().plan_info().expect("a plan");
        assert_eq!(info.count, 4, "still the rectangle");
        let steps = b.robot.robot().telemetry().steps_left;
        b.run_until(1_000, |_| false);
        assert_eq!(
            b.robot.robot().telemetry().steps_left,
            steps,
            "wheels still"
        );
    }
}

#[test]
fn a_pause_during_an_upload_also_goes_out_at_once() {
    let mut b = Bench::new(RadioConfig::default(), 4);
    assert!(b.run_until(3_000, |b| b.core.link().is_up()));
    b.upload_and_run(rectangle());
    let (_big, progress) = b.upload(large_plan(), false);
    assert!(b.run_until(10_000, |_| progress.borrow().0 >= 600));
    let asked_ms = b.now_ms;
    let mut pause = b.request(HostMsg::Pause);
    assert!(b.run_until(1_000, |b| b.robot.robot().state() == RunState::Paused));
    let t = b.arrived_after(asked_ms, &HostMsg::Pause).expect("arrived") as f64;
    assert!(t <= frame_time_ms(115_200) + 10.0, "pause took {t} ms");
    b.run_until(500, |_| false);
    assert_eq!(answered(&mut pause).map(|r| r.is_ok()), Some(true));
}

#[test]
fn requests_during_an_upload_are_answered_and_the_upload_completes() {
    let mut b = Bench::new(
        RadioConfig {
            latency_ms: 20,
            ..RadioConfig::default()
        },
        5,
    );
    assert!(b.run_until(3_000, |b| b.core.link().is_up()));
    let (mut up, progress) = b.upload(large_plan(), false);
    assert!(b.run_until(10_000, |_| progress.borrow().0 >= 500));
    let mut pose = b.request(HostMsg::SetPose(Pose::new(100.0, 100.0, 0.0)));
    assert!(
        b.run_until(1_000, |b| b.robot.robot().pose().x_mm == 100.0),
        "set at once"
    );
    assert!(b.run_until(30_000, |b| b
        .robot
        .robot()
        .plan_info()
        .is_some_and(|p| p.count == 4096)));
    b.run_until(200, |_| false);
    assert_eq!(answered(&mut pose).map(|r| r.is_ok()), Some(true));
    let report = answered(&mut up).expect("answered").expect("committed");
    assert_eq!(report.outcome, "committed");
    // Keeping one frame ready and a window slot free costs little throughput.
    assert!(
        report.elapsed_s < 1.3 * report.wire_time_s + 0.5,
        "upload {:.2} s over wire time {:.2} s",
        report.elapsed_s,
        report.wire_time_s
    );
}

#[test]
fn shutdown_stops_a_running_robot_and_then_ends_the_session() {
    let mut b = Bench::new(RadioConfig::default(), 6);
    assert!(b.run_until(3_000, |b| b.core.link().is_up()));
    b.upload_and_run(rectangle());
    let (done, mut done_rx) = oneshot::channel();
    b.core.shutdown(b.now_ms, true, done);
    let mut late = b.request(HostMsg::Start);
    assert!(b.run_until(2_000, |b| b.core.is_finished()));
    assert_eq!(b.robot.robot().state(), RunState::Stopped);
    assert!(done_rx.try_recv().is_ok(), "told when done");
    assert!(matches!(
        answered(&mut late),
        Some(Err(CommandError::NotConnected(_)))
    ));
}

#[test]
fn shutdown_with_continue_leaves_the_robot_running() {
    let mut b = Bench::new(RadioConfig::default(), 7);
    assert!(b.run_until(3_000, |b| b.core.link().is_up()));
    b.upload_and_run(rectangle());
    let (done, _rx) = oneshot::channel();
    b.core.shutdown(b.now_ms, false, done);
    assert!(b.core.is_finished(), "nothing to wait for");
    b.run_until(200, |_| false);
    assert_eq!(b.robot.robot().state(), RunState::Running);
}

#[test]
fn control_events_reach_the_consumer_even_amid_telemetry() {
    let mut b = Bench::new(RadioConfig::default(), 8);
    assert!(b.run_until(3_000, |b| b.core.link().is_up()));
    let (_up, _) = b.upload(rectangle(), true);
    assert!(b.run_until(40_000, |b| b.robot.robot().state() == RunState::Completed));
    b.run_until(500, |_| false);
    let completed = b
        .events
        .iter()
        .filter(|e| {
            matches!(
                e,
                SessionEvent::Link(LinkEvent::Event(
                    hilare_protocol::Event::PlanCompleted { .. }
                ))
            )
        })
        .count();
    assert_eq!(completed, 1);
}
