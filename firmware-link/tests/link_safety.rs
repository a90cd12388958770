//! The link's safety cases, in virtual time: a clock that wraps, requests
//! without sequence numbers, full windows on either end, and a host that
//! goes away while a plan runs.
#![cfg(feature = "sim")]

use hilare_firmware_link::protocol::link::host::{HostLink, HostLinkConfig, LinkEvent};
use hilare_firmware_link::protocol::link::reliable::Receiver;
use hilare_firmware_link::protocol::link::upload::UploadOutcome;
use hilare_firmware_link::protocol::*;
use hilare_firmware_link::sim::harness::LinkHarness;
use hilare_firmware_link::sim::radio::RadioConfig;
use hilare_firmware_link::sim::{SimConfig, SimRobot};

/// A host written by hand, so a test can send what a well-behaved
/// `HostLink` never would, and withhold acks.
struct RawHost {
    decoder: FrameDecoder,
    rx: Receiver<RobotMsg, 16>,
    acking: bool,
    answers: Vec<RobotMsg>,
    bad_frames: Vec<FrameErrorKind>,
    telemetry: Vec<Telemetry>,
}

impl RawHost {
    fn new() -> Self {
        Self {
            decoder: FrameDecoder::new(),
            rx: Receiver::new(),
            acking: true,
            answers: Vec::new(),
            bad_frames: Vec::new(),
            telemetry: Vec::new(),
        }
    }

    fn ack(&self) -> Ack {
        if self.acking {
            self.rx.ack()
        } else {
            Ack::default()
        }
    }

    fn send(&self, robot: &mut SimRobot, seq: Option<u16>, msg: HostMsg) {
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(
            &HostPacket {
                ack: self.ack(),
                seq,
                msg,
            },
            &mut out,
        )
        .expect("fits");
        robot.host_send(&out[..n]);
    }

    /// Reads what the robot sent; reliable messages are recorded once each.
    fn read(&mut self, robot: &mut SimRobot) {
        self.read_bytes(robot.host_take());
    }

    fn read_bytes(&mut self, bytes: Vec<u8>) {
        for b in bytes {
            let Some(Ok(pkt)) = self.decoder.push::<RobotPacket>(b) else {
                continue;
            };
            match pkt.seq {
                Some(seq) if self.acking => {
                    self.rx.on_packet(seq, pkt.msg);
                    while let Some(m) = self.rx.pop() {
                        self.answers.push(m);
                    }
                }
                Some(_) => {}
                None => match pkt.msg {
                    RobotMsg::BadFrame(k) => self.bad_frames.push(k),
                    RobotMsg::Telemetry(t) => self.telemetry.push(t),
                    m @ RobotMsg::Hello { .. } => self.answers.push(m),
                    _ => {}
                },
            }
        }
    }

    fn run(&mut self, robot: &mut SimRobot, ms: u32) {
        for _ in 0..ms {
            robot.step_ms();
            self.read(robot);
        }
    }

    fn hello(robot: &mut SimRobot) -> Self {
        let mut h = Self::new();
        h.send(
            robot,
            None,
            HostMsg::Hello {
                nonce: 5,
                link_loss: LinkLoss::DEFAULT,
            },
        );
        h.run(robot, 20);
        assert!(
            matches!(h.answers.first(), Some(RobotMsg::Hello { nonce: 5, .. })),
            "{:?}",
            h.answers
        );
        h.answers.clear();
        h
    }
}

fn plan() -> Vec<Waypoint> {
    vec![Waypoint::new(300.0, 0.0), Waypoint::new(300.0, 300.0)]
}

fn upload_raw(h: &mut RawHost, robot: &mut SimRobot, start: bool) {
    let wps = plan();
    h.send(
        robot,
        Some(0),
        HostMsg::PlanBegin {
            plan_id: 3,
            count: wps.len() as u16,
        },
    );
    h.send(
        robot,
        Some(1),
        HostMsg::PlanChunk {
            plan_id: 3,
            first_index: 0,
            waypoints: heapless::Vec::from_slice(&wps).expect("fits"),
        },
    );
    h.send(
        robot,
        Some(2),
        HostMsg::PlanCommit {
            plan_id: 3,
            count: wps.len() as u16,
            crc32: plan_crc32(&wps),
            start,
        },
    );
    h.run(robot, 50);
}

#[test]
fn a_request_without_a_sequence_number_is_refused_and_not_executed() {
    let mut robot = SimRobot::new(&SimConfig::default());
    let mut h = RawHost::hello(&mut robot);
    upload_raw(&mut h, &mut robot, false);
    assert_eq!(robot.robot().state(), RunState::Ready);
    let answered = h.answers.len();
    let bad_before = robot.robot().link_stats().bad_frames;
    h.send(&mut robot, None, HostMsg::Start);
    h.run(&mut robot, 500);
    assert_eq!(robot.robot().state(), RunState::Ready, "not executed");
    assert_eq!(robot.true_pose(), Pose::default(), "nothing moved");
    assert_eq!(h.answers.len(), answered, "no Done for it: {:?}", h.answers);
    assert_eq!(h.bad_frames, vec![FrameErrorKind::Payload]);
    assert_eq!(robot.robot().link_stats().bad_frames, bad_before + 1);
    // The same request with a sequence number is carried out.
    h.send(&mut robot, Some(3), HostMsg::Start);
    h.run(&mut robot, 50);
    assert_eq!(robot.robot().state(), RunState::Running);
}

#[test]
fn every_request_is_answered_though_the_robots_window_was_full() {
    let mut robot = SimRobot::new(&SimConfig::default());
    let mut h = RawHost::hello(&mut robot);
    // Telemetry off, so only answers come back.
    h.send(&mut robot, Some(0), HostMsg::SetTelemetry { period_ms: 0 });
    h.run(&mut robot, 20);
    assert_eq!(h.answers, vec![RobotMsg::Done { seq: 0 }]);
    h.answers.clear();
    // The host stops acking: the robot's 8-packet window fills with answers.
    h.acking = false;
    let request = |seq: u16| {
        if seq % 3 == 0 {
            HostMsg::Resume // refused: nothing is paused
        } else {
            HostMsg::SetTelemetry { period_ms: 0 }
        }
    };
    for seq in 1..=16u16 {
        h.send(&mut robot, Some(seq), request(seq));
    }
    h.run(&mut robot, 1_000);
    // The host acks again and sends more; like the real host, it sends a
    // request again until it is answered (the robot drops what is beyond
    // its window, and ignores what it already has).
    h.acking = true;
    for _ in 0..100 {
        for seq in 1..=24u16 {
            let answered = h.answers.iter().any(|m| {
                matches!(m, RobotMsg::Done { seq: s } | RobotMsg::Refused { seq: s, .. } if *s == seq)
            });
            if !answered {
                h.send(&mut robot, Some(seq), request(seq));
            }
        }
        // Acks ride on the host's own packets; an idle host acks with AckOnly.
        h.send(&mut robot, None, HostMsg::AckOnly);
        h.run(&mut robot, 50);
    }
    let mut answered: Vec<u16> = h
        .answers
        .iter()
        .filter_map(|m| match m {
            RobotMsg::Done { seq } | RobotMsg::Refused { seq, .. } => Some(*seq),
            _ => None,
        })
        .collect();
    answered.sort_unstable();
    assert_eq!(answered, (1..=24).collect::<Vec<u16>>(), "{:?}", h.answers);
    for m in &h.answers {
        if let RobotMsg::Refused { seq, .. } = m {
            assert_eq!(seq % 3, 0);
        }
    }
}

/// A host end and a robot joined directly (no pacing), stepped without
/// reading the host's events.
fn step_unpolled(host: &mut HostLink, robot: &mut SimRobot, now: &mut Millis) {
    *now += 1;
    let mut frame = [0u8; MAX_FRAME_LEN];
    while let Some(n) = host.poll_transmit(*now, &mut frame) {
        robot.host_send(&frame[..n]);
    }
    robot.step_ms();
    let bytes = robot.host_take();
    host.push_bytes(*now, &bytes);
}

#[test]
fn a_host_that_does_not_read_its_events_for_long_loses_no_control_event() {
    let mut robot = SimRobot::new(&SimConfig::default());
    let cfg = HostLinkConfig {
        baud: 0,
        ..HostLinkConfig::default()
    };
    let mut host = HostLink::new(cfg, 9, Millis::ZERO);
    let mut now = Millis::ZERO;
    let mut events = Vec::new();
    while !host.is_up() && now.as_ms() < 2_000 {
        step_unpolled(&mut host, &mut robot, &mut now);
    }
    // Up, then a plan that runs for about 15 s with telemetry at 50 Hz.
    let wps = plan();
    let mut up = hilare_firmware_link::protocol::link::upload::Uploader::new(&wps, 3, true);
    while up.result().is_none() && now.as_ms() < 5_000 {
        up.poll(&mut host);
        step_unpolled(&mut host, &mut robot, &mut now);
        while let Some(ev) = host.poll_event() {
            up.on_event(&ev, &mut host);
            events.push(ev);
        }
    }
    assert!(up.result().is_some_and(|r| r.is_ok()), "{:?}", up.result());
    assert_eq!(robot.robot().state(), RunState::Running);
    // 80 requests and the run's events, while nobody reads the events.
    let mut sent = Vec::new();
    for _ in 0..30_000 {
        if sent.len() < 80 && host.can_send() {
            sent.push(
                host.send(HostMsg::SetTelemetry { period_ms: 20 })
                    .expect("room"),
            );
        }
        step_unpolled(&mut host, &mut robot, &mut now);
    }
    assert_eq!(sent.len(), 80);
    // Now the caller reads again.
    for _ in 0..3_000 {
        step_unpolled(&mut host, &mut robot, &mut now);
        while let Some(ev) = host.poll_event() {
            events.push(ev);
        }
    }
    let control: Vec<LinkEvent> = events
        .into_iter()
        .filter(|e| !matches!(e, LinkEvent::Telemetry(_)))
        .collect();
    let dones: Vec<u16> = control
        .iter()
        .filter_map(|e| match e {
            LinkEvent::Done { seq } => Some(*seq),
            _ => None,
        })
        .collect();
    // The upload's begin and commit, then every request, in order.
    assert!(dones.len() >= 82, "{} answers: {control:?}", dones.len());
    assert_eq!(&dones[dones.len() - 80..], &sent[..], "{control:?}");
    assert!(dones[..dones.len() - 80].iter().all(|s| *s < sent[0]));
    let run_events: Vec<Event> = control
        .iter()
        .filter_map(|e| match e {
            LinkEvent::Event(ev) => Some(*ev),
            _ => None,
        })
        .collect();
    assert_eq!(
        run_events,
        vec![
            Event::WaypointReached { index: 0 },
            Event::WaypointReached { index: 1 },
            Event::PlanCompleted { plan_id: 3 },
        ]
    );
    assert!(matches!(control.first(), Some(LinkEvent::Up(_))));
    assert!(
        !control.iter().any(|e| matches!(e, LinkEvent::Down(_))),
        "{control:?}"
    );
}

#[test]
fn the_host_keeps_transmitting_across_the_wrap_of_its_millisecond_clock() {
    let start = Millis::from_ms(u32::MAX - 3_000);
    let mut robot = SimRobot::new(&SimConfig {
        clock_start: start,
        ..SimConfig::default()
    });
    let mut host = HostLink::new(HostLinkConfig::default(), 9, start);
    let mut now = start;
    let mut last_frame = now;
    let mut longest_gap = 0u32;
    for _ in 0..10_000 {
        now += 1;
        let mut frame = [0u8; MAX_FRAME_LEN];
        while let Some(n) = host.poll_transmit(now, &mut frame) {
            robot.host_send(&frame[..n]);
            longest_gap = longest_gap.max(now.since(last_frame));
            last_frame = now;
        }
        robot.step_ms();
        let bytes = robot.host_take();
        host.push_bytes(now, &bytes);
        while host.poll_event().is_some() {}
    }
    assert!(host.is_up());
    assert!(
        longest_gap <= 500,
        "the host fell silent for {longest_gap} ms"
    );
    assert!(now.since(last_frame) <= 500);
}

fn wrap_harness(stop: bool) -> LinkHarness {
    let host = HostLinkConfig {
        robot_stops_on_link_loss: stop,
        ..HostLinkConfig::default()
    };
    let sim = SimConfig {
        // Five seconds before both clocks wrap.
        clock_start: Millis::from_ms(u32::MAX - 5_000),
        ..SimConfig::default()
    };
    let radio = RadioConfig {
        latency_ms: 10,
        ..RadioConfig::default()
    };
    let mut h = LinkHarness::new(&sim, host, radio, 3);
    assert!(h.connect(2_000), "handshake");
    h
}

#[test]
fn a_session_that_spans_the_clock_wrap_uploads_runs_and_stays_up() {
    let mut h = wrap_harness(true);
    let wps = zigzag_far(300);
    let run = h.upload(&wps, 21, false, 30_000);
    assert!(
        matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
        "{run:?}"
    );
    assert!(
        h.now().is_before(Millis::from_ms(u32::MAX - 1_000)),
        "uploaded before the wrap"
    );
    // Start it, then idle across the wrap with only heartbeats and telemetry.
    let start = h.host.send(HostMsg::Start).expect("up");
    let frames_before = h.host.stats().frames_sent;
    h.run_until(20_000, |_| false);
    assert!(h.now().as_ms() > 10_000, "the clocks wrapped");
    assert!(h.robot.now().as_ms() > 10_000);
    assert!(h.host.is_up());
    assert!(!h
        .events
        .iter()
        .any(|(_, e)| matches!(e, LinkEvent::Down(_))));
    assert!(h
        .events
        .iter()
        .any(|(_, e)| *e == LinkEvent::Done { seq: start }));
    // At least the heartbeats, every 500 ms, and the robot ran without a fault.
    assert!(h.host.stats().frames_sent - frames_before >= 40);
    assert_eq!(h.robot.robot().state(), RunState::Running);
    // The last 10 s are all after the wrap: telemetry at 50 Hz throughout.
    let since = h.now_ms() - 10_000;
    let late_telemetry = h
        .events
        .iter()
        .filter(|(t, e)| *t > since && matches!(e, LinkEvent::Telemetry(_)))
        .count();
    assert!(
        late_telemetry > 450,
        "{late_telemetry} telemetry samples in the last 10 s"
    );
    // Requests still go through after the wrap.
    let seq = h.host.send(HostMsg::Pause).expect("up");
    assert!(h.run_until(1_000, |h| h
        .events
        .iter()
        .any(|(_, e)| *e == LinkEvent::Done { seq })));
    assert_eq!(h.robot.robot().state(), RunState::Paused);
}

/// A plan that keeps the robot driving for a minute or more.
fn zigzag_far(n: usize) -> Vec<Waypoint> {
    (0..n)
        .map(|i| Waypoint::new(((i + 1) % 2) as f32 * 400.0, i.div_ceil(2) as f32 * 50.0))
        .collect()
}

fn running(stop: bool) -> LinkHarness {
    let mut h = wrap_harness(stop);
    let run = h.upload(&zigzag_far(20), 4, true, 10_000);
    assert!(matches!(run.result, Some(Ok(_))), "{run:?}");
    assert!(h.run_until(100, |h| h.robot.robot().state() == RunState::Running));
    h
}

#[test]
fn a_robot_whose_host_goes_silent_stops_and_tells_the_next_host() {
    let mut h = running(true);
    h.run_until(2_000, |_| false);
    let moved = h.robot.true_pose();
    // Cut right after the host's next frame, so the robot's timer starts
    // from a known moment.
    let sent = h.host.stats().frames_sent;
    assert!(h.run_until(1_000, |h| h.host.stats().frames_sent > sent));
    h.set_connected(false);
    let cut = h.now_ms();
    let stopped = h.run_until(5_000, |h| h.robot.robot().state() == RunState::Faulted);
    let after_ms = h.now_ms() - cut;
    assert!(stopped, "still {:?}", h.robot.robot().state());
    // 1500 ms of silence after the last frame arrived (10 ms radio latency
    // and its bytes), plus at most one control period (5 ms).
    assert!(
        (1_505..=1_525).contains(&after_ms),
        "stopped {after_ms} ms after the cut"
    );
    let at_stop = h.robot.true_pose();
    assert_ne!(at_stop, moved, "it had been driving");
    h.run_until(3_000, |_| false);
    assert_eq!(h.robot.true_pose(), at_stop, "the wheels stay still");
    assert_eq!(
        h.robot.robot().plan_info().map(|p| p.plan_id),
        Some(4),
        "the plan is kept"
    );
    // The host comes back (its link went down meanwhile) and hears of the fault.
    h.set_connected(true);
    let from = h.events.len();
    assert!(h.run_until(5_000, |h| h.events[from..]
        .iter()
        .any(|(_, e)| *e == LinkEvent::Event(Event::Fault(Fault::LinkLost)))));
    assert!(h.host.is_up());
    assert!(h.events[..from]
        .iter()
        .any(|(_, e)| matches!(e, LinkEvent::Down(_))));
    h.run_until(200, |_| false);
    let tel = h.events[from..].iter().rev().find_map(|(_, e)| match e {
        LinkEvent::Telemetry(t) => Some(*t),
        _ => None,
    });
    assert_eq!(tel.map(|t| t.state), Some(RunState::Faulted));
    // A later Start runs the stored plan again.
    let seq = h.host.send(HostMsg::Start).expect("up");
    let from = h.events.len();
    assert!(h.run_until(1_000, |h| h.events[from..]
        .iter()
        .any(|(_, e)| *e == LinkEvent::Done { seq })));
    assert_eq!(h.robot.robot().state(), RunState::Running);
}

#[test]
fn a_robot_stops_on_link_loss_also_after_it_dropped_the_session() {
    // A long timeout and a one-way cut: the robot's frames still reach the
    // host but nothing comes back, so the robot gives up its session (its
    // events go unacknowledged) well before the timeout; the timer must
    // fire all the same.
    let host = HostLinkConfig {
        robot_link_loss_timeout_ms: 60_000,
        ..HostLinkConfig::default()
    };
    let mut h = LinkHarness::new(&SimConfig::default(), host, RadioConfig::default(), 4);
    assert!(h.connect(2_000));
    let run = h.upload(&zigzag_far(20), 4, true, 10_000);
    assert!(matches!(run.result, Some(Ok(_))), "{run:?}");
    h.uplink = hilare_firmware_link::sim::radio::Radio::new(
        RadioConfig {
            loss: 1.0,
            ..RadioConfig::default()
        },
        1,
    );
    let cut = h.now_ms();
    assert!(h.run_until(59_000, |h| !h.robot.robot().has_session()));
    assert_eq!(
        h.robot.robot().state(),
        RunState::Running,
        "no session, still driving"
    );
    let dropped_ms = h.now_ms() - cut;
    let faulted = h.run_until(40_000, |h| h.robot.robot().state() == RunState::Faulted);
    let after_ms = h.now_ms() - cut;
    assert!(
        faulted,
        "{:?} {after_ms} ms after the cut, session dropped at {dropped_ms}",
        h.robot.robot().state()
    );
    // The host's last frame went out at most a heartbeat (500 ms) before the cut.
    assert!(
        (59_490..=60_010).contains(&after_ms),
        "stopped {after_ms} ms after the cut"
    );
}

#[test]
fn with_continue_a_robot_drives_its_plan_to_the_end_without_a_host() {
    let mut h = wrap_harness(false);
    let short = vec![Waypoint::new(150.0, 0.0), Waypoint::new(150.0, 150.0)];
    let run = h.upload(&short, 5, true, 10_000);
    assert!(matches!(run.result, Some(Ok(_))), "{run:?}");
    h.set_connected(false);
    assert!(h.run_until(60_000, |h| h.robot.robot().state() != RunState::Running));
    assert_eq!(h.robot.robot().state(), RunState::Completed);
    assert!(h.now_ms() > 8_000, "it drove on well past the timeout");
}

#[test]
fn a_host_that_keeps_heartbeating_never_triggers_the_link_loss_stop() {
    let mut h = running(true);
    let seq = h.host.send(HostMsg::Pause).expect("up");
    assert!(h.run_until(1_000, |h| h
        .events
        .iter()
        .any(|(_, e)| *e == LinkEvent::Done { seq })));
    // Telemetry off: a long idle stretch with only pings, acks and pongs.
    let seq = h
        .host
        .send(HostMsg::SetTelemetry { period_ms: 0 })
        .expect("up");
    assert!(h.run_until(1_000, |h| h
        .events
        .iter()
        .any(|(_, e)| *e == LinkEvent::Done { seq })));
    h.run_until(60_000, |_| false);
    assert_eq!(h.robot.robot().state(), RunState::Paused);
    assert!(h.host.is_up());
    assert!(!h
        .events
        .iter()
        .any(|(_, e)| matches!(e, LinkEvent::Event(Event::Fault(_)) | LinkEvent::Down(_))));
}

#[test]
fn a_robot_whose_answers_are_lost_stops_though_it_still_hears_hellos() {
    // The robot's frames no longer reach the host (a dead receive wire, a
    // one-sided fade); the host's do reach the robot. The host gives up after
    // its link timeout and goes back to hellos, which the robot hears and
    // answers in vain: it must stop all the same.
    let mut h = running(true);
    h.downlink = hilare_firmware_link::sim::radio::Radio::new(
        RadioConfig {
            loss: 1.0,
            ..RadioConfig::default()
        },
        2,
    );
    let cut = h.now_ms();
    assert!(h.run_until(10_000, |h| h.robot.robot().state() != RunState::Running));
    assert_eq!(h.robot.robot().state(), RunState::Faulted);
    let after_ms = h.now_ms() - cut;
    // The host's link timeout (3 s) plus the robot's (1.5 s), and a heartbeat.
    assert!(
        after_ms <= 3_000 + 1_500 + 600,
        "stopped {after_ms} ms after the cut"
    );
}

#[test]
fn a_stop_is_carried_out_at_once_though_the_robots_events_go_unacknowledged() {
    let mut robot = SimRobot::new(&SimConfig::default());
    // Waypoints every 5 mm: a `WaypointReached` event about every 125 ms.
    let dense: Vec<Waypoint> = (1..=200)
        .map(|i| Waypoint::new(5.0 * i as f32, 0.0))
        .collect();
    robot
        .load_plan(&dense, &hilare_protocol::ControllerParams::PAPER)
        .expect("plan");
    let mut h = RawHost::hello(&mut robot);
    h.send(&mut robot, Some(0), HostMsg::SetTelemetry { period_ms: 0 });
    h.send(&mut robot, Some(1), HostMsg::Start);
    h.run(&mut robot, 20);
    assert_eq!(robot.robot().state(), RunState::Running);
    // The host's acks stop getting through: the robot's events pile up in
    // its window, retransmitted, while the host still sends (heartbeats).
    h.acking = false;
    for _ in 0..6 {
        h.send(&mut robot, None, HostMsg::Ping { nonce: 5 });
        h.run(&mut robot, 500);
    }
    assert_eq!(robot.robot().state(), RunState::Running);
    h.send(&mut robot, Some(2), HostMsg::Stop);
    h.run(&mut robot, 5);
    assert_eq!(
        robot.robot().state(),
        RunState::Stopped,
        "the Stop waited behind the robot's own events"
    );
}

#[test]
fn a_robot_whose_host_is_frozen_sends_its_samples_up_to_its_stop_and_after() {
    // A host that stops reading (its process stopped) while the robot drives:
    // whatever the robot writes waits in the serial device. The robot keeps
    // its session through its 1.5 s link-loss stop (20 transmissions of an
    // event, backing off to 2 s, outlast it many times), and its samples
    // cover the stop, for the host to read when it runs again.
    let mut robot = SimRobot::new(&SimConfig::default());
    let mut h = RawHost::hello(&mut robot);
    upload_raw(&mut h, &mut robot, true);
    // Frozen before the first waypoint: its event goes out unacknowledged.
    let mut ms = 0;
    while robot.true_pose().x_mm < 250.0 {
        // A heartbeat, acking what came, as a running host sends.
        h.send(&mut robot, None, HostMsg::AckOnly);
        h.run(&mut robot, 10);
        ms += 10;
        assert!(ms < 20_000, "never near the first waypoint");
    }
    assert_eq!(robot.robot().state(), RunState::Running);
    h.telemetry.clear();
    let frozen_at = robot.now().as_ms();
    let mut held = Vec::new();
    for _ in 0..3_000 {
        robot.step_ms();
        held.extend(robot.host_take());
        assert!(robot.robot().has_session(), "the session outlasts the stop");
    }
    assert_eq!(
        robot.robot().state(),
        RunState::Faulted,
        "it stopped itself"
    );
    // The host runs again and reads what the device held.
    let bytes_per_s = held.len() as f64 / 3.0;
    h.read_bytes(held);
    let times: Vec<u32> = h.telemetry.iter().map(|t| t.time_ms - frozen_at).collect();
    let faulted = h
        .telemetry
        .iter()
        .position(|t| t.state == RunState::Faulted)
        .unwrap_or_else(|| panic!("no sample of the stop: samples at {times:?}"));
    assert!(faulted > 0 && h.telemetry[faulted - 1].state == RunState::Running);
    // 50 Hz throughout the drive, up to the stop and after, none missing.
    let gaps = times
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or(u32::MAX);
    assert!(gaps <= 25, "a gap of {gaps} ms in {times:?}");
    assert!(times[0] <= 25 && times[faulted] >= 1_480, "{times:?}");
    assert!(*times.last().unwrap_or(&0) >= 2_950, "{times:?}");
    // What a device must hold for that: bytes a second of the robot's time.
    assert!(bytes_per_s < 5_000.0, "{bytes_per_s} bytes/s");
}
