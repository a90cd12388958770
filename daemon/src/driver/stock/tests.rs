//! The stock driver against the emulated stock robot, in virtual time.

use super::*;
use crate::driver::command::{LinkLossPolicy, SessionEvent};
use hilare_firmware_link::sim::asercom::Impairments;
use hilare_firmware_link::sim::SimConfig;
use hilare_protocol::asercom::{control_packet, SET_SPEED};
use hilare_protocol::link::host::LinkEvent;
use hilare_protocol::Fault;
use hilare_protocol::{Event, HostMsg, Waypoint};
use hilare_protocol::{Pose, RunState};

fn rectangle() -> Vec<Waypoint> {
    crate::tools::paper::paper_rectangle().1
}

fn rig(imp: Impairments, rtt_ms: u32, policy: LinkLossPolicy) -> StockHarness {
    let sim = SimConfig {
        start: Pose::new(200.0, 200.0, 0.0),
        ..SimConfig::default()
    };
    let mut rig = StockHarness::stock(sim.geometry, &sim, imp, rtt_ms, PIPELINE_DEPTH, policy);
    assert!(
        rig.run_until(2_000, |r| r.host.is_up()),
        "the link comes up"
    );
    rig.request(HostMsg::SetPose(sim.start)).expect("pose");
    rig
}

/// Bytes that reach the robot after what the driver has sent so far.
fn inject(r: &mut StockHarness, bytes: &[u8]) {
    let t = r.now_ns();
    r.uplink.send(t, bytes);
}

fn faults(rig: &StockHarness) -> usize {
    rig.events
        .iter()
        .map(|(_, e)| e)
        .filter(|e| {
            matches!(
                e,
                SessionEvent::Link(LinkEvent::Event(Event::Fault(Fault::LinkLost)))
            )
        })
        .count()
}

#[test]
fn the_link_comes_up_only_once_the_firmware_said_what_it_is() {
    let r = rig(Impairments::default(), 0, LinkLossPolicy::Stop);
    let ups: Vec<_> = r
        .events
        .iter()
        .map(|(_, e)| e)
        .filter_map(|e| match e {
            SessionEvent::Link(LinkEvent::Up(info)) => Some(info.firmware_id.to_string()),
            _ => None,
        })
        .collect();
    assert_eq!(ups, ["Version 2.0 January 2018"]);
    assert_eq!(r.host.stats().new_baselines, 0, "the banner is no reset");
}

#[test]
fn a_lost_set_speed_byte_is_resynced_and_the_run_completes() {
    let imp = Impairments {
        drop_set_speed_at_ms: Some(4_000),
        ..Impairments::default()
    };
    let mut r = rig(imp, 20, LinkLossPolicy::Stop);
    r.upload(rectangle(), true).expect("upload");
    // Deaf on the first straight: 318 steps/s is 0x3E 0x01, no CR or LF.
    assert!(r.run_until(5_000, |r| r.robot.in_text_line()));
    assert!(
        r.run_until(500, |r| r.robot.speeds() == (0, 0)),
        "the driver notices and stops the robot with text S"
    );
    assert!(
        r.run_until(60_000, StockHarness::completed),
        "and the run goes on"
    );
    let s = r.host.stats();
    assert!(s.missed >= 1 && s.resyncs >= 2, "{s:?}");
    assert_eq!(faults(&r), 0, "a quick resync is no link loss");
    assert!(r.odometry_error_mm() < 2.0, "{}", r.odometry_error_mm());
}

#[test]
fn stalls_and_byte_loss_lose_no_step() {
    for seed in 1..=6 {
        stalls_and_byte_loss_lose_no_step_with(seed);
    }
}

fn stalls_and_byte_loss_lose_no_step_with(seed: u64) {
    let imp = Impairments {
        byte_loss: 0.002,
        stall_every: 50,
        stall_ms: 400,
        seed,
        ..Impairments::default()
    };
    let mut r = rig(imp, 20, LinkLossPolicy::Stop);
    r.upload(rectangle(), true).expect("upload");
    assert!(
        r.run_until(120_000, StockHarness::completed),
        "seed {seed}: {:?}, {:?}",
        r.host.stats(),
        r.host.run_state()
    );
    // Let the last readings come in with the robot at rest.
    r.run_until(2_000, |_| false);
    let s = r.host.stats();
    assert!(s.missed + s.implausible >= 5, "the impairments bit: {s:?}");
    assert_eq!(s.new_baselines, 0, "{s:?}");
    let (l, rr) = r.robot.counts();
    let odo = r.host.robot.core.odometry().steps();
    assert_eq!(
        odo,
        (l, rr),
        "every step the robot made, counted once (seed {seed})"
    );
    assert!(r.odometry_error_mm() < 3.0, "{}", r.odometry_error_mm());
}

#[test]
fn corrupted_answers_are_loss_of_sync_not_odometry() {
    let imp = Impairments {
        corrupt: 0.003,
        seed: 5,
        ..Impairments::default()
    };
    let mut r = rig(imp, 20, LinkLossPolicy::Continue);
    r.upload(rectangle(), true).expect("upload");
    assert!(r.run_until(120_000, StockHarness::completed));
    r.run_until(2_000, |_| false);
    let s = r.host.stats();
    assert!(s.implausible >= 1, "{s:?}");
    let (l, rr) = r.robot.counts();
    let (ol, or) = r.host.robot.core.odometry().steps();
    assert!(
        (ol - l).abs() < 50 && (or - rr).abs() < 50,
        "odometry {ol},{or} against the robot's {l},{rr}"
    );
    assert!(r.odometry_error_mm() < 10.0, "{}", r.odometry_error_mm());
}

#[test]
fn link_loss_with_stop_ends_the_run_and_the_robot_does_not_resume() {
    let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Stop);
    r.upload(rectangle(), true).expect("upload");
    r.run_until(3_000, |_| false);
    r.set_connected(false);
    r.run_until(3_000, |_| false);
    assert_ne!(
        r.robot.speeds(),
        (0, 0),
        "out of range, nothing can stop it"
    );
    assert_eq!(
        faults(&r),
        1,
        "the run ended with a fault the daemon records"
    );
    assert_eq!(r.host.run_state(), RunState::Faulted);
    assert!(!r.host.is_up());
    r.set_connected(true);
    assert!(
        r.run_until(1_000, |r| r.robot.speeds() == (0, 0)),
        "stopped as soon as bytes get through"
    );
    assert!(
        r.run_until(1_000, |r| r.host.is_up()),
        "and the link is back"
    );
    r.run_until(3_000, |_| false);
    assert_eq!(r.robot.speeds(), (0, 0), "it does not drive on");
    assert!(!r.completed());
}

#[test]
fn link_loss_with_continue_resumes_the_run() {
    let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Continue);
    r.upload(rectangle(), true).expect("upload");
    r.run_until(3_000, |_| false);
    r.set_connected(false);
    r.run_until(3_000, |_| false);
    r.set_connected(true);
    assert!(r.run_until(60_000, StockHarness::completed));
    assert_eq!(faults(&r), 0);
    assert!(r.host.stats().link_losses == 1);
    assert!(r.odometry_error_mm() < 2.0, "{}", r.odometry_error_mm());
}

#[test]
fn stop_reaches_the_robot_whatever_state_its_firmware_is_in() {
    let states: [&[u8]; 4] = [&[], &[0x3E, 0x01], &[SET_SPEED, 0x3E], b"\r"];
    for s in states {
        let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Stop);
        r.upload(rectangle(), true).expect("upload");
        r.run_until(2_000, |_| false);
        inject(&mut r, s);
        r.run_until(15, |_| false);
        assert_ne!(r.robot.speeds(), (0, 0));
        r.request(HostMsg::Stop).expect("stop");
        assert!(
            r.run_until(30, |r| r.robot.speeds() == (0, 0)),
            "stopped within one round trip after {s:?}"
        );
        r.run_until(2_000, |_| false);
        assert_eq!(r.robot.speeds(), (0, 0), "and stays stopped after {s:?}");
    }
}

#[test]
fn shutdown_stops_a_deaf_robot() {
    let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Stop);
    r.upload(rectangle(), true).expect("upload");
    r.run_until(2_000, |_| false);
    inject(&mut r, &control_packet(300, 300)[1..3]);
    r.run_until(15, |_| false);
    assert!(r.robot.in_text_line());
    r.host.send_stop_sequence();
    assert!(r.run_until(100, |r| r.host.stop_confirmed()));
    assert_eq!(r.robot.speeds(), (0, 0));
}

#[test]
fn a_garbled_p_line_starts_a_new_baseline_and_says_so() {
    let mut r = rig(Impairments::default(), 20, LinkLossPolicy::Continue);
    r.upload(rectangle(), true).expect("upload");
    r.run_until(3_000, |_| false);
    inject(&mut r, b"P,0,0\r");
    r.run_until(500, |_| false);
    assert_eq!(r.host.stats().new_baselines, 1);
    assert!(r
        .events
        .iter()
        .any(|(_, e)| matches!(e, SessionEvent::Notice(m) if m.contains("new baseline"))));
    assert!(r.run_until(60_000, StockHarness::completed));
}

#[test]
fn pipelining_keeps_20_ms_cycles_up_to_a_40_ms_round_trip() {
    for (rtt, depth, min_hz) in [(0, 2, 49.0), (40, 2, 45.0), (40, 1, 0.0)] {
        let sim = SimConfig::default();
        let mut r = StockHarness::stock(
            sim.geometry,
            &sim,
            Impairments::default(),
            rtt,
            depth,
            LinkLossPolicy::Stop,
        );
        assert!(r.run_until(2_000, |r| r.host.is_up()));
        let before = r.host.stats().exchanges;
        r.run_until(10_000, |_| false);
        let hz = (r.host.stats().exchanges - before) as f64 / 10.0;
        if depth == 1 {
            assert!(hz < 25.0, "stop-and-wait at {rtt} ms: {hz} Hz");
        } else {
            assert!(hz >= min_hz, "{rtt} ms round trip: {hz} Hz");
        }
    }
}

/// What the stock driver says, in its first 8 s, of a device whose robot is `robot`.
fn unanswered_by<R: hilare_firmware_link::sim::rig::Robot>(
    robot: R,
) -> Vec<(u32, crate::driver::command::Heard)> {
    use hilare_firmware_link::sim::radio::{Radio, RadioConfig};
    use hilare_firmware_link::sim::rig::Rig;
    let wire = RadioConfig {
        baud: 115_200,
        ..RadioConfig::default()
    };
    let mut driver = Driver::new(SimConfig::default().geometry, LinkLossPolicy::Stop, 1);
    crate::driver::HostDriver::open(&mut driver, 0);
    let mut rig = Rig::with_parts(
        driver,
        robot,
        Radio::new(wire, 1),
        Radio::new(wire, 2),
        hilare_protocol::Millis::ZERO,
    );
    rig.run_until(8_000, |_| false);
    assert!(!rig.host.is_up());
    rig.events
        .iter()
        .filter_map(|(t, e)| match e {
            SessionEvent::Unanswered { heard, .. } => Some((*t, *heard)),
            _ => None,
        })
        .collect()
}

#[test]
fn a_robot_running_hilares_firmware_behind_asercom_is_said_unanswered_once() {
    use crate::driver::command::Heard;
    // The real hilare firmware, emulated: the stock driver's text holds no frame delimiter,
    // so it hears no frame and says nothing.
    let said = unanswered_by(hilare_firmware_link::sim::SimRobot::new(
        &SimConfig::default(),
    ));
    assert_eq!(said.len(), 1, "said once: {said:?}");
    assert_eq!(said[0].1, Heard::Nothing);
    assert!((5_000..6_000).contains(&said[0].0), "after 5 s: {said:?}");
}

#[test]
fn hilare_frames_behind_asercom_are_told_from_other_bytes() {
    use crate::driver::command::Heard;
    /// A robot that only talks: its bytes every 100 ms, whatever it hears.
    struct Talker(Vec<u8>, u32);
    impl hilare_firmware_link::sim::rig::Robot for Talker {
        fn hear(&mut self, _: &[u8]) {}
        fn step_ms(&mut self) {
            self.1 += 1;
        }
        fn answer(&mut self, out: &mut Vec<u8>) {
            if self.1 % 100 == 0 {
                out.extend_from_slice(&self.0);
            }
        }
    }
    // A hilare robot still in an earlier daemon's session streams its frames (0x00-delimited).
    let mut frame = [0u8; hilare_protocol::MAX_FRAME_LEN];
    let n = hilare_protocol::encode_frame(&7u32, &mut frame).expect("a frame");
    let heard = unanswered_by(Talker(frame[..n].to_vec(), 0));
    assert_eq!(heard[0].1, Heard::HilareFrames);
    let other = unanswered_by(Talker(b"AT+OK\r\n".to_vec(), 0));
    assert!(
        matches!(other[0].1, Heard::Other { bytes } if bytes > 0),
        "{other:?}"
    );
}

#[test]
fn a_silent_device_behind_asercom_is_said_to_give_nothing() {
    use crate::driver::command::Heard;
    /// A robot switched off: it hears and says nothing.
    struct Off;
    impl hilare_firmware_link::sim::rig::Robot for Off {
        fn hear(&mut self, _: &[u8]) {}
        fn step_ms(&mut self) {}
        fn answer(&mut self, _: &mut Vec<u8>) {}
    }
    let said = unanswered_by(Off);
    assert_eq!(
        said.iter().map(|s| s.1).collect::<Vec<_>>(),
        vec![Heard::Nothing]
    );
}

/// Which bytes a [`Picky`] link loses, on top of the emulator's own impairments.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Lose {
    /// Nothing more.
    Nothing,
    /// The `n`-th byte the host sends (from 0).
    UpByte(usize),
    /// The `n`-th byte the robot answers (from 0).
    DownByte(usize),
    /// The `n`-th set-speed command byte (0xBC) the host sends (from 0).
    SetSpeed(usize),
}

/// The emulated stock robot behind a link that loses exactly the bytes [`Lose`] names.
struct Picky {
    robot: hilare_firmware_link::sim::asercom::StockRobot,
    lose: Lose,
    up: usize,
    down: usize,
    set_speeds: usize,
    /// A trailing 0xBC waiting for the byte after it.
    held: Option<u8>,
    now_ms: u64,
    /// The byte after each 0xBC the host sent.
    after_set_speed: Vec<u8>,
    /// When a byte was lost on purpose, and the byte after it (uplink).
    lost: Option<(u64, Option<u8>)>,
}

impl Picky {
    fn new(sim: &SimConfig, imp: Impairments, lose: Lose) -> Self {
        Self {
            robot: hilare_firmware_link::sim::asercom::StockRobot::with_impairments(sim, imp),
            lose,
            up: 0,
            down: 0,
            set_speeds: 0,
            held: None,
            now_ms: 0,
            after_set_speed: Vec::new(),
            lost: None,
        }
    }

    fn pass_up(&mut self, bytes: &[u8]) {
        let mut out = Vec::with_capacity(bytes.len() + 1);
        let mut all: Vec<u8> = self.held.take().into_iter().collect();
        all.extend_from_slice(bytes);
        let mut i = 0;
        while i < all.len() {
            let b = all[i];
            let next = all.get(i + 1).copied();
            if b == SET_SPEED && next.is_none() && !bytes.is_empty() && i + 1 == all.len() {
                // Wait for the byte after it (it is on the wire, under a millisecond away).
                self.held = Some(b);
                break;
            }
            let lose = self.lost.is_none()
                && match self.lose {
                    Lose::UpByte(n) => self.up == n,
                    Lose::SetSpeed(n) => b == SET_SPEED && self.set_speeds == n,
                    _ => false,
                };
            if b == SET_SPEED {
                self.set_speeds += 1;
                if let Some(n) = next {
                    self.after_set_speed.push(n);
                }
            }
            self.up += 1;
            if lose {
                self.lost = Some((self.now_ms, next));
            } else {
                out.push(b);
            }
            i += 1;
        }
        self.robot.host_send(&out);
    }
}

impl hilare_firmware_link::sim::rig::Robot for Picky {
    fn hear(&mut self, bytes: &[u8]) {
        self.pass_up(bytes);
    }
    fn step_ms(&mut self) {
        self.now_ms += 1;
        self.robot.step_ms();
    }
    fn answer(&mut self, out: &mut Vec<u8>) {
        for b in self.robot.host_take() {
            let lose = self.lost.is_none() && self.lose == Lose::DownByte(self.down);
            self.down += 1;
            if lose {
                self.lost = Some((self.now_ms, None));
            } else {
                out.push(b);
            }
        }
    }
}

type PickyRig = hilare_firmware_link::sim::rig::Rig<Driver, Picky>;

/// How a run through a [`Picky`] link ended.
#[derive(Debug)]
struct Outcome {
    /// Odometry's step counts less the robot's.
    steps_off: (i32, i32),
    err_mm: f64,
    completed: bool,
    /// What the driver said (new baselines).
    notices: Vec<String>,
    stats: super::driver::DriverStats,
    lost: Option<(u64, Option<u8>)>,
}

fn picky_rig(imp: Impairments, lose: Lose) -> PickyRig {
    use hilare_firmware_link::sim::radio::{Radio, RadioConfig};
    let sim = SimConfig {
        start: Pose::new(200.0, 200.0, 0.0),
        ..SimConfig::default()
    };
    let wire = RadioConfig {
        baud: 115_200,
        latency_ms: 10,
        ..RadioConfig::default()
    };
    let mut driver = Driver::new(sim.geometry, LinkLossPolicy::Continue, PIPELINE_DEPTH);
    crate::driver::HostDriver::open(&mut driver, 0);
    let mut r = hilare_firmware_link::sim::rig::Rig::with_parts(
        driver,
        Picky::new(&sim, imp, lose),
        Radio::new(wire, 1),
        Radio::new(wire, 2),
        hilare_protocol::Millis::ZERO,
    );
    assert!(r.run_until(3_000, |r| r.host.is_up()), "the link comes up");
    let (rtx, _rrx) = tokio::sync::oneshot::channel();
    let now = r.host_ms();
    crate::driver::HostDriver::command(
        &mut r.host,
        now,
        crate::driver::command::SessionCommand::Request {
            msg: HostMsg::SetPose(sim.start),
            reply: rtx,
        },
    );
    r
}

fn picky_run(imp: Impairments, lose: Lose) -> Outcome {
    let mut r = picky_rig(imp, lose);
    let (ptx, _prx) = tokio::sync::watch::channel((0, 0));
    let (rtx, _rrx) = tokio::sync::oneshot::channel();
    let now = r.host_ms();
    crate::driver::HostDriver::command(
        &mut r.host,
        now,
        crate::driver::command::SessionCommand::Upload {
            waypoints: rectangle(),
            plan_id: 1,
            start: true,
            params: None,
            progress: ptx,
            reply: rtx,
        },
    );
    let done = |r: &PickyRig| {
        r.events.iter().any(|(_, e)| {
            matches!(
                e,
                SessionEvent::Link(LinkEvent::Event(Event::PlanCompleted { .. }))
            )
        })
    };
    let completed = r.run_until(150_000, done);
    // At rest: the last readings in, and any resynchronisation a late loss caused done.
    r.run_until(3_000, |_| false);
    let mut still_ms = 0;
    r.run_until(10_000, |r| {
        still_ms = if r.robot.robot.speeds() == (0, 0) {
            still_ms + 1
        } else {
            0
        };
        still_ms > 500
    });
    let (a, b) = (r.host.pose(), r.robot.robot.true_pose());
    let (l, rr) = r.robot.robot.counts();
    let odo = r.host.robot.core.odometry().steps();
    Outcome {
        steps_off: (odo.0 - l, odo.1 - rr),
        err_mm: ((a.x_mm - b.x_mm) as f64).hypot((a.y_mm - b.y_mm) as f64),
        completed,
        notices: r
            .events
            .iter()
            .filter_map(|(_, e)| match e {
                SessionEvent::Notice(m) => Some(m.clone()),
                _ => None,
            })
            .collect(),
        stats: r.host.stats(),
        lost: r.robot.lost,
    }
}

/// The clean run's bytes, for the sweeps: set-speed bytes sent, bytes each way.
fn clean_counts() -> (usize, usize, usize) {
    let mut r = picky_rig(Impairments::default(), Lose::Nothing);
    let (ptx, _prx) = tokio::sync::watch::channel((0, 0));
    let (rtx, _rrx) = tokio::sync::oneshot::channel();
    let now = r.host_ms();
    crate::driver::HostDriver::command(
        &mut r.host,
        now,
        crate::driver::command::SessionCommand::Upload {
            waypoints: rectangle(),
            plan_id: 1,
            start: true,
            params: None,
            progress: ptx,
            reply: rtx,
        },
    );
    let done = |r: &PickyRig| {
        r.events.iter().any(|(_, e)| {
            matches!(
                e,
                SessionEvent::Link(LinkEvent::Event(Event::PlanCompleted { .. }))
            )
        })
    };
    assert!(r.run_until(150_000, done));
    // No set-speed byte is followed by one that, read as the start of a
    // text line or binary command, sets the counters (text `P`, binary -'P').
    let setters = [b'P', b'p', 0xB0];
    assert!(
        !r.robot.after_set_speed.iter().any(|b| setters.contains(b)),
        "the rectangle's speeds hold no byte that sets the counters"
    );
    (r.robot.set_speeds, r.robot.up, r.robot.down)
}

#[test]
fn one_lost_byte_anywhere_costs_the_odometry_nothing() {
    // Every 40th set-speed byte, every 250th byte sent, every 150th answered,
    // each in a run of the rectangle of its own.
    let (set_speeds, up, down) = clean_counts();
    let cases = (0..set_speeds)
        .step_by(40)
        .map(Lose::SetSpeed)
        .chain((0..up).step_by(250).map(Lose::UpByte))
        .chain((0..down).step_by(150).map(Lose::DownByte));
    let mut worst = (0.0, Lose::Nothing);
    for lose in cases {
        let o = picky_run(Impairments::default(), lose);
        assert!(o.lost.is_some() && o.completed, "{lose:?}: {o:?}");
        assert_eq!(
            o.steps_off,
            (0, 0),
            "every step counted once, {lose:?}: {o:?}"
        );
        assert_eq!(o.stats.new_baselines, 0, "{lose:?}: {o:?}");
        if o.err_mm > worst.0 {
            worst = (o.err_mm, lose);
        }
    }
    // Measured: 0.11 mm at worst over 163 runs (what the clean run ends
    // with, 0.1 mm; 0.16 mm before each exchange read the speeds back).
    assert!(worst.0 < 0.5, "{worst:?}");
}

#[test]
fn byte_loss_and_stall_patterns_lose_no_step() {
    // 0.2 % of the bytes lost each way, and no stalls, or short frequent
    // ones, or ones past the answer timeout (250 ms), the resync's (600 ms)
    // or both: wherever they fall against the 20 ms polls, 8 seeds each.
    let stalls = [
        (0, 0),
        (7, 30),
        (13, 120),
        (50, 250),
        (50, 400),
        (29, 700),
        (50, 1000),
    ];
    let mut worst = (0.0, 0, 0);
    for (every, ms) in stalls {
        for seed in 1..=8 {
            let imp = Impairments {
                byte_loss: 0.002,
                stall_every: every,
                stall_ms: ms,
                seed,
                ..Impairments::default()
            };
            let o = picky_run(imp, Lose::Nothing);
            let what = format!("stall {every}/{ms} ms, seed {seed}: {o:?}");
            assert!(o.completed, "{what}");
            assert!(o.stats.new_baselines == 0 && o.notices.is_empty(), "{what}");
            assert_eq!(o.steps_off, (0, 0), "every step counted once, {what}");
            if o.err_mm > worst.0 {
                worst = (o.err_mm, every, ms);
            }
        }
    }
    // Measured: 1.4 mm at worst (a long resync integrated as one arc in a
    // turn; 2.0 mm before each exchange read the speeds back).
    assert!(worst.0 < 3.0, "{worst:?}");
}

/// The longest the robot's wheels ran, during a run of the rectangle behind
/// `imp`, at speeds the driver did not want in the 400 ms before, ms, and when it began.
fn longest_uncommanded_ms(imp: Impairments) -> (u32, u32) {
    let mut r = picky_rig(imp, Lose::Nothing);
    let (ptx, _prx) = tokio::sync::watch::channel((0, 0));
    let (rtx, _rrx) = tokio::sync::oneshot::channel();
    let now = r.host_ms();
    crate::driver::HostDriver::command(
        &mut r.host,
        now,
        crate::driver::command::SessionCommand::Upload {
            waypoints: rectangle(),
            plan_id: 1,
            start: true,
            params: None,
            progress: ptx,
            reply: rtx,
        },
    );
    let (mut since, mut longest) = (None, (0, 0));
    let mut done_at = None;
    // What the driver wanted over the last 400 ms: the robot runs it a
    // round trip and a cycle late, or, deaf after a lost 0xBC, until the
    // resync 250 ms on stops it.
    let mut wanted = std::collections::VecDeque::new();
    while done_at.is_none_or(|t| r.now_ms() < t + 3_000) && r.now_ms() < 150_000 {
        r.step_ms();
        wanted.push_back(r.host.robot.speeds());
        if wanted.len() > 400 {
            wanted.pop_front();
        }
        let got = r.robot.robot.speeds();
        let given = |w: &(i16, i16)| (w.0 - got.0).abs() <= 1 && (w.1 - got.1).abs() <= 1;
        if got != (0, 0) && !wanted.iter().any(given) {
            let t0 = *since.get_or_insert(r.now_ms());
            if r.now_ms() - t0 > longest.0 {
                longest = (r.now_ms() - t0, t0);
            }
        } else {
            since = None;
        }
        if done_at.is_none()
            && r.events.iter().any(|(_, e)| {
                matches!(
                    e,
                    SessionEvent::Link(LinkEvent::Event(Event::PlanCompleted { .. }))
                )
            })
        {
            done_at = Some(r.now_ms());
        }
    }
    longest
}

#[test]
fn a_lost_byte_never_leaves_the_robot_driving_speeds_it_was_not_given() {
    // A byte lost from a packet's speeds makes the firmware take the next
    // command byte as a speed's high byte: a wheel at full speed. The next
    // packet puts that right within a cycle, unless the driver sends none.
    for seed in 1..=12 {
        let imp = Impairments {
            byte_loss: 0.002,
            seed,
            ..Impairments::default()
        };
        let (ms, at) = longest_uncommanded_ms(imp);
        // Measured: 45 ms at worst; 228 ms before each exchange read the speeds back.
        assert!(ms <= 60, "seed {seed}: {ms} ms from {at} ms");
    }
}

#[test]
fn no_speed_sent_can_set_the_counters_if_its_set_speed_byte_is_lost() {
    use super::driver::{exchange_packet, COUNTER_SETTERS};
    for l in -1100..=1100i16 {
        let (p, (sl, sr)) = exchange_packet(l, -l);
        assert!(
            (sl - l).abs() <= 1 && (sr + l).abs() <= 1,
            "{l}: {sl}, {sr}"
        );
        assert_eq!(p[1..5], [sl.to_le_bytes(), sr.to_le_bytes()].concat()[..]);
        for b in [p[1], p[3]] {
            assert!(!COUNTER_SETTERS.contains(&b), "{l}: {p:02x?}");
        }
    }
    // What it guards against: the emulated firmware reading 336 steps/s
    // (0x0150) without its 0xBC starts a `P` line, which sets the counters.
    let sim = SimConfig::default();
    let mut robot = hilare_firmware_link::sim::asercom::StockRobot::with_impairments(
        &sim,
        Impairments::default(),
    );
    robot.host_send(b"D,100,100\r");
    for _ in 0..100 {
        robot.step_ms();
    }
    assert!(robot.counts().0 > 0, "{:?}", robot.counts());
    robot.host_send(&control_packet(336, 336)[1..]);
    robot.host_send(&hilare_protocol::asercom::resync_sequence());
    assert_eq!(robot.counts(), (0, 0));
}
