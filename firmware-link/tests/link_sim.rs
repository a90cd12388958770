//! The reliable link in virtual time: the host end, two emulated radios and the emulated robot.
#![cfg(feature = "sim")]

use hilare_firmware_link::protocol::link::host::{DownReason, HostLinkConfig, LinkEvent};
use hilare_firmware_link::protocol::link::upload::{UploadError, UploadOutcome};
use hilare_firmware_link::protocol::{plan_crc32, Pose, RunState, Waypoint};
use hilare_firmware_link::sim::harness::LinkHarness;
use hilare_firmware_link::sim::radio::RadioConfig;
use hilare_firmware_link::sim::SimConfig;

fn zigzag(n: usize) -> Vec<Waypoint> {
    (0..n)
        .map(|i| {
            Waypoint::new(
                200.0 + (i % 20) as f32 * 10.0,
                200.0 + (i / 20) as f32 * 10.0,
            )
        })
        .collect()
}

fn harness(radio: RadioConfig, seed: u64) -> LinkHarness {
    let host = HostLinkConfig {
        baud: radio.baud,
        ..HostLinkConfig::default()
    };
    let mut h = LinkHarness::new(&SimConfig::default(), host, radio, seed);
    assert!(h.connect(5_000), "handshake");
    h
}

fn radio(latency_ms: u32, loss: f64, corrupt: f64) -> RadioConfig {
    RadioConfig {
        baud: 115_200,
        latency_ms,
        loss,
        corrupt,
    }
}

fn wire_s(bytes: u64) -> f64 {
    bytes as f64 * 10.0 / 115_200.0
}

#[test]
fn clean_link_uploads_1000_waypoints_near_wire_speed() {
    let mut h = harness(radio(30, 0.0, 0.0), 1);
    let wps = zigzag(1000);
    let run = h.upload(&wps, 77, false, 60_000);
    assert!(
        matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
        "{run:?}"
    );
    assert_eq!(h.robot.robot().plan(), &wps[..]);
    let ratio = run.elapsed_ms as f64 / 1000.0 / wire_s(run.bytes_sent);
    println!("clean: {run:?} ratio {ratio:.3}");
    assert!(ratio < 1.5, "upload took {ratio:.2}× its wire time");
    assert_eq!(run.retransmissions, 0);
}

#[test]
fn five_percent_loss_still_commits_the_whole_plan() {
    for seed in 1..4 {
        let mut h = harness(radio(30, 0.05, 0.0), seed);
        let wps = zigzag(1000);
        let run = h.upload(&wps, 5, false, 120_000);
        let ratio = run.elapsed_ms as f64 / 1000.0 / wire_s(run.bytes_sent);
        println!("loss seed {seed}: {run:?} ratio {ratio:.3}");
        assert!(
            matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
            "{run:?}"
        );
        assert_eq!(h.robot.robot().plan(), &wps[..]);
        assert!(run.retransmissions > 0);
    }
}

#[test]
fn corrupted_bytes_never_corrupt_the_plan() {
    let mut h = harness(radio(10, 0.0, 0.002), 9);
    let wps = zigzag(500);
    let run = h.upload(&wps, 6, false, 120_000);
    assert!(
        matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
        "{run:?}"
    );
    assert_eq!(h.robot.robot().plan(), &wps[..]);
    assert!(h.uplink.stats().bytes_corrupted > 0);
    assert_eq!(
        h.robot.robot().plan_info().map(|p| p.crc32),
        Some(plan_crc32(&wps))
    );
}

#[test]
fn a_two_second_stall_is_ridden_out() {
    let mut h = harness(radio(30, 0.0, 0.0), 2);
    let wps = zigzag(1000);
    let mut stalled = false;
    let run = h.upload_with(&wps, 8, false, 60_000, |h, up| {
        if !stalled && up.waypoints_acked() > 300 {
            stalled = true;
            let until = (h.now_ms() as u64 + 2_000) * 1_000_000;
            h.uplink.stall_until(until);
            h.downlink.stall_until(until);
        }
    });
    assert!(stalled);
    assert!(
        matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
        "{run:?}"
    );
    assert_eq!(h.robot.robot().plan(), &wps[..]);
    assert!(
        !h.events
            .iter()
            .any(|(_, e)| matches!(e, LinkEvent::Down(_))),
        "a 2 s stall is under the link timeout"
    );
}

#[test]
fn cut_link_fails_the_upload_and_the_old_plan_keeps_running() {
    // A robot told to carry on without its host, so that only the failed
    // upload could stop the plan (link_safety.rs has the stop policy).
    let radio = radio(30, 0.0, 0.0);
    let host = HostLinkConfig {
        baud: radio.baud,
        robot_stops_on_link_loss: false,
        ..HostLinkConfig::default()
    };
    let mut h = LinkHarness::new(&SimConfig::default(), host, radio, 3);
    assert!(h.connect(5_000), "handshake");
    let first = vec![Waypoint::new(0.0, 0.0), Waypoint::new(2000.0, 0.0)];
    let run = h.upload(&first, 1, true, 10_000);
    assert!(
        matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
        "{run:?}"
    );
    assert_eq!(h.robot.robot().state(), RunState::Running);
    let wps = zigzag(1000);
    let run = h.upload_with(&wps, 2, true, 60_000, |h, up| {
        if up.waypoints_acked() > 200 {
            h.set_connected(false);
        }
    });
    assert_eq!(
        run.result,
        Some(Err(UploadError::LinkLost(DownReason::Silent))),
        "{run:?}"
    );
    assert_eq!(h.robot.robot().plan_info().map(|p| p.plan_id), Some(1));
    assert_eq!(
        h.robot.robot().state(),
        RunState::Running,
        "the old plan was never interrupted"
    );
    // The link comes back by itself once the wire does, and learns which plan the robot holds.
    h.set_connected(true);
    assert!(h.connect(5_000));
    assert_eq!(
        h.host.robot().and_then(|r| r.plan).map(|p| p.plan_id),
        Some(1)
    );
}

#[test]
fn robot_restart_mid_upload_fails_it_and_nothing_partial_runs() {
    let mut h = harness(radio(30, 0.0, 0.0), 4);
    let wps = zigzag(1000);
    let mut restarted = false;
    let run = h.upload_with(&wps, 3, true, 60_000, |h, up| {
        if !restarted && up.waypoints_acked() > 400 {
            restarted = true;
            h.restart_robot(&SimConfig {
                boot_id: 2,
                ..SimConfig::default()
            });
        }
    });
    assert_eq!(
        run.result,
        Some(Err(UploadError::LinkLost(DownReason::RobotRestarted))),
        "{run:?}"
    );
    assert_eq!(h.robot.robot().plan_info(), None);
    assert_eq!(h.robot.robot().state(), RunState::NoPlan);
    for _ in 0..2_000 {
        h.step_ms();
    }
    assert_eq!(h.robot.true_pose(), Pose::default(), "nothing ran");
    assert!(h.host.is_up(), "reconnected to the new boot");
    assert_eq!(h.host.robot().map(|r| r.boot_id), Some(2));
}

#[test]
fn same_plan_is_not_sent_again_and_oversize_is_refused_before_sending() {
    let mut h = harness(radio(5, 0.0, 0.0), 5);
    let wps = zigzag(100);
    let first = h.upload(&wps, 10, false, 10_000);
    assert!(matches!(
        first.result,
        Some(Ok(UploadOutcome::Committed(_)))
    ));
    let again = h.upload(&wps, 10, false, 10_000);
    assert!(
        matches!(again.result, Some(Ok(UploadOutcome::AlreadyHeld(_)))),
        "{again:?}"
    );
    assert_eq!(again.frames_sent, 0);
    let huge = zigzag(4097);
    let run = h.upload(&huge, 11, false, 10_000);
    assert_eq!(
        run.result,
        Some(Err(UploadError::TooLarge {
            count: 4097,
            capacity: 4096
        }))
    );
    assert_eq!(run.bytes_sent, 0);
}

#[test]
fn telemetry_keeps_flowing_during_an_upload() {
    let mut h = harness(radio(30, 0.05, 0.0), 6);
    let t0 = h.now_ms();
    let wps = zigzag(1000);
    let run = h.upload(&wps, 12, false, 60_000);
    assert!(matches!(run.result, Some(Ok(_))));
    let tel: Vec<u32> = h
        .events
        .iter()
        .filter(|(t, e)| *t >= t0 && matches!(e, LinkEvent::Telemetry(_)))
        .map(|(t, _)| *t)
        .collect();
    let span = (h.now_ms() - t0) as f64 / 1000.0;
    let rate = tel.len() as f64 / span;
    assert!(
        rate > 45.0,
        "telemetry at {rate:.1} Hz during the upload (5 % loss)"
    );
}

#[test]
fn an_idle_robot_that_restarts_is_noticed_by_the_heartbeat() {
    let mut h = harness(radio(30, 0.0, 0.0), 7);
    let boot = h.host.robot().map(|r| r.boot_id);
    h.restart_robot(&SimConfig {
        boot_id: 99,
        ..SimConfig::default()
    });
    let t0 = h.now_ms();
    assert!(h
        .run_until(3_000, |h| h.events.iter().any(
            |(t, e)| *t > t0 && *e == LinkEvent::Down(DownReason::RobotRestarted)
        )));
    assert!(h.connect(2_000));
    assert_ne!(h.host.robot().map(|r| r.boot_id), boot);
    assert_eq!(h.host.robot().map(|r| r.boot_id), Some(99));
}

#[test]
fn stop_and_wait_is_much_slower_than_the_window() {
    let wps = zigzag(240);
    let mut times = Vec::new();
    for window in [16u8, 1] {
        let radio = radio(30, 0.0, 0.0);
        let host = HostLinkConfig {
            baud: radio.baud,
            window_limit: window,
            ..HostLinkConfig::default()
        };
        let mut h = LinkHarness::new(&SimConfig::default(), host, radio, 8);
        assert!(h.connect(5_000));
        let run = h.upload(&wps, 1, false, 60_000);
        assert!(matches!(run.result, Some(Ok(_))), "{run:?}");
        times.push(run.elapsed_ms);
    }
    // 22 frames: one round trip (~75 ms) each without a window.
    assert!(times[1] > 4 * times[0], "{times:?}");
}
