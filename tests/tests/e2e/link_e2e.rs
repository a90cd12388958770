//! The daemon's link end against the emulated robot, through frames and emulated radios.

use hilare_firmware_link::protocol::link::host::{LinkEvent, LinkState};
use hilare_firmware_link::protocol::link::upload::UploadOutcome;
use hilare_firmware_link::protocol::*;
use hilare_firmware_link::sim::SIM_CAPACITY;
use hilare_tests::{connected_harness, rectangle};

/// Queues a request and runs until its result arrives.
fn request(h: &mut hilare_firmware_link::sim::harness::LinkHarness, msg: HostMsg) -> LinkEvent {
    let seq = h.host.send(msg).expect("link up, window free");
    let from = h.events.len();
    let found = h.run_until(2_000, |h| {
        h.events[from..]
            .iter()
            .any(|(_, e)| matches!(e, LinkEvent::Done { seq: s } | LinkEvent::Refused { seq: s, .. } if *s == seq))
    });
    assert!(found, "no answer to request {seq}");
    h.events[from..]
        .iter()
        .map(|(_, e)| e.clone())
        .find(|e| matches!(e, LinkEvent::Done { seq: s } | LinkEvent::Refused { seq: s, .. } if *s == seq))
        .expect("found above")
}

#[test]
fn hello_reports_capacity_window_boot_and_stored_plan() {
    let mut h = connected_harness();
    let info = h.host.robot().cloned().expect("hello");
    assert!(info.firmware_id.starts_with("hilare-sim"));
    assert_eq!(info.plan_capacity as usize, SIM_CAPACITY);
    assert_eq!(info.max_frame_len as usize, MAX_FRAME_LEN);
    assert!(info.window >= 8);
    assert_eq!(info.plan, None);
    let run = h.upload(&rectangle(), 5, false, 5_000);
    assert!(matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))));
    // A new session (as after a daemon restart) learns the plan from the hello.
    h.host.reset(h.now());
    assert!(h.connect(5_000));
    let plan = h.host.robot().and_then(|r| r.plan).expect("plan reported");
    assert_eq!(
        (plan.plan_id, plan.count, plan.crc32),
        (5, 4, plan_crc32(&rectangle()))
    );
}

#[test]
fn rectangle_over_the_link_runs_to_completion_with_telemetry_and_events() {
    let mut h = connected_harness();
    let t0 = h.now_ms();
    let run = h.upload(&rectangle(), 9, true, 5_000);
    assert!(
        matches!(run.result, Some(Ok(UploadOutcome::Committed(_)))),
        "{run:?}"
    );
    h.run_until(60_000, |h| h.robot.robot().state() == RunState::Completed);
    h.run_until(200, |_| false);
    let events: Vec<Event> = h
        .events
        .iter()
        .filter_map(|(_, e)| match e {
            LinkEvent::Event(ev) => Some(*ev),
            _ => None,
        })
        .collect();
    assert_eq!(
        events,
        vec![
            Event::WaypointReached { index: 0 },
            Event::WaypointReached { index: 1 },
            Event::WaypointReached { index: 2 },
            Event::WaypointReached { index: 3 },
            Event::PlanCompleted { plan_id: 9 },
        ]
    );
    let tel: Vec<Telemetry> = h
        .events
        .iter()
        .filter_map(|(_, e)| match e {
            LinkEvent::Telemetry(t) => Some(*t),
            _ => None,
        })
        .collect();
    let span_s = (h.now_ms() - t0) as f64 / 1000.0;
    let rate = tel.len() as f64 / span_s;
    assert!((rate - 50.0).abs() < 1.5, "telemetry at {rate} Hz");
    let last = tel.last().expect("telemetry");
    assert_eq!(last.state, RunState::Completed);
    assert!(
        (last.pose.x_mm - 200.0).hypot(last.pose.y_mm - 500.0) < 2.0,
        "{last:?}"
    );
    let running: Vec<&Telemetry> = tel
        .iter()
        .filter(|t| t.state == RunState::Running)
        .collect();
    assert!(running.len() > 20 * 50, "ran for over 20 s");
    let mid = running[running.len() / 2];
    assert!(mid.v_mm_s > 10.0 && mid.v_mm_s <= 41.0 + 1e-3, "{mid:?}");
    assert!(mid.steps_left > 0 && mid.steps_right > 0);
}

#[test]
fn a_bad_commit_is_refused_and_the_running_plan_keeps_running() {
    let mut h = connected_harness();
    let run = h.upload(&rectangle(), 1, true, 5_000);
    assert!(matches!(run.result, Some(Ok(_))));
    h.run_until(2_000, |_| false);
    let other: Vec<Waypoint> = (0..30)
        .map(|i| Waypoint::new(i as f32 * 10.0, -500.0))
        .collect();
    let count = other.len() as u16;
    assert_eq!(
        request(&mut h, HostMsg::PlanBegin { plan_id: 2, count }),
        LinkEvent::Done { seq: 3 }
    );
    for (i, chunk) in other.chunks(MAX_CHUNK_WAYPOINTS).enumerate() {
        h.host
            .send(HostMsg::PlanChunk {
                plan_id: 2,
                first_index: (i * MAX_CHUNK_WAYPOINTS) as u16,
                waypoints: heapless::Vec::from_slice(chunk).expect("fits"),
            })
            .expect("window");
    }
    let reply = request(
        &mut h,
        HostMsg::PlanCommit {
            plan_id: 2,
            count,
            crc32: plan_crc32(&other) ^ 1,
            start: true,
        },
    );
    assert!(
        matches!(
            reply,
            LinkEvent::Refused {
                error: ErrorCode::CrcMismatch { .. },
                ..
            }
        ),
        "{reply:?}"
    );
    request(&mut h, HostMsg::PlanBegin { plan_id: 3, count });
    let reply = request(
        &mut h,
        HostMsg::PlanCommit {
            plan_id: 3,
            count,
            crc32: plan_crc32(&other),
            start: true,
        },
    );
    assert!(
        matches!(
            reply,
            LinkEvent::Refused {
                error: ErrorCode::IncompletePlan { received: 0 },
                ..
            }
        ),
        "{reply:?}"
    );
    assert_eq!(h.robot.robot().plan_info().map(|p| p.plan_id), Some(1));
    assert_eq!(h.robot.robot().state(), RunState::Running);
    h.run_until(60_000, |h| h.robot.robot().state() == RunState::Completed);
    let p = h.robot.true_pose();
    assert!(
        (p.x_mm - 200.0).hypot(p.y_mm - 500.0) < 2.0,
        "finished the first plan: {p:?}"
    );
}

#[test]
fn bad_requests_are_refused_with_typed_errors() {
    let mut h = connected_harness();
    let reply = request(
        &mut h,
        HostMsg::PlanBegin {
            plan_id: 1,
            count: SIM_CAPACITY as u16 + 1,
        },
    );
    assert!(
        matches!(
            reply,
            LinkEvent::Refused {
                error: ErrorCode::PlanSize { capacity: 4096 },
                ..
            }
        ),
        "{reply:?}"
    );
    assert!(matches!(
        request(&mut h, HostMsg::Start),
        LinkEvent::Refused {
            error: ErrorCode::NoPlan,
            ..
        }
    ));
    assert!(matches!(
        request(&mut h, HostMsg::Resume),
        LinkEvent::Refused {
            error: ErrorCode::NotRunning,
            ..
        }
    ));
    let bad = ControllerParams {
        k1: f32::NAN,
        ..ControllerParams::PAPER
    };
    assert!(matches!(
        request(&mut h, HostMsg::SetParams(bad)),
        LinkEvent::Refused {
            // NaN is in no range: the refusal names the parameter.
            error: ErrorCode::InvalidParams(ParamError::OutOfRange(Param::K1)),
            ..
        }
    ));
    assert!(matches!(
        request(&mut h, HostMsg::SetPose(Pose::new(f32::INFINITY, 0.0, 0.0))),
        LinkEvent::Refused {
            error: ErrorCode::BadPose,
            ..
        }
    ));
    // Garbage on the line is dropped and the link carries on.
    h.robot
        .host_send(&[0x13, 0x37, 0xFF, 0x00, 0x55, 0x55, 0x00]);
    assert!(matches!(
        request(&mut h, HostMsg::Stop),
        LinkEvent::Done { .. }
    ));
    assert!(h.robot.robot().link_stats().bad_frames >= 2);
}

#[test]
fn telemetry_rate_is_configurable() {
    let mut h = connected_harness();
    assert!(matches!(
        request(&mut h, HostMsg::SetTelemetry { period_ms: 100 }),
        LinkEvent::Done { .. }
    ));
    let t0 = h.now_ms();
    h.run_until(5_000, |_| false);
    let n = h
        .events
        .iter()
        .filter(|(t, e)| *t > t0 && matches!(e, LinkEvent::Telemetry(_)))
        .count();
    assert!((49..=51).contains(&n), "10 Hz for 5 s gave {n}");
    assert!(matches!(
        request(&mut h, HostMsg::SetTelemetry { period_ms: 3 }),
        LinkEvent::Refused {
            error: ErrorCode::BadTelemetryPeriod,
            ..
        }
    ));
    assert!(matches!(
        request(&mut h, HostMsg::SetTelemetry { period_ms: 0 }),
        LinkEvent::Done { .. }
    ));
    let t1 = h.now_ms();
    h.run_until(1_000, |_| false);
    assert!(!h
        .events
        .iter()
        .any(|(t, e)| *t > t1 + 50 && matches!(e, LinkEvent::Telemetry(_))));
}

#[test]
fn pause_holds_still_and_resume_continues() {
    let mut h = connected_harness();
    h.upload(&rectangle(), 1, true, 5_000);
    h.run_until(3_000, |_| false);
    assert!(matches!(
        request(&mut h, HostMsg::Pause),
        LinkEvent::Done { .. }
    ));
    let held = h.robot.true_pose();
    h.run_until(2_000, |_| false);
    assert_eq!(h.robot.true_pose(), held);
    assert_eq!(h.robot.robot().state(), RunState::Paused);
    assert!(matches!(
        request(&mut h, HostMsg::Resume),
        LinkEvent::Done { .. }
    ));
    h.run_until(1_000, |_| false);
    assert!(h.robot.true_pose().x_mm > held.x_mm + 20.0);
    assert!(matches!(
        request(&mut h, HostMsg::Stop),
        LinkEvent::Done { .. }
    ));
    let stopped = h.robot.true_pose();
    h.run_until(1_000, |_| false);
    assert_eq!(h.robot.true_pose(), stopped);
    assert_eq!(h.robot.robot().state(), RunState::Stopped);
}

#[test]
fn a_robot_of_another_protocol_version_is_refused_clearly() {
    let mut h = connected_harness();
    // Forge a frame as a robot speaking the next version would send it.
    let mut body = vec![PROTOCOL_VERSION + 1, 0x00, 0x00];
    let crc = crc32(&body);
    body.extend_from_slice(&crc.to_le_bytes());
    let mut frame = vec![0u8; 32];
    let n = cobs::encode(&body, &mut frame);
    frame.truncate(n);
    frame.push(0);
    // A leading delimiter ends whatever partial frame the host was reading.
    frame.insert(0, 0);
    h.host.push_bytes(h.now(), &frame);
    let events: Vec<LinkEvent> = std::iter::from_fn(|| h.host.poll_event()).collect();
    assert!(
        events.contains(&LinkEvent::Incompatible {
            robot_version: PROTOCOL_VERSION + 1
        }),
        "{events:?}"
    );
    assert_eq!(
        h.host.state(),
        LinkState::Incompatible {
            robot_version: PROTOCOL_VERSION + 1
        }
    );
    assert!(
        h.host.send(HostMsg::Start).is_err(),
        "no requests to an incompatible robot"
    );
    let text = DecodeError::Version {
        got: PROTOCOL_VERSION + 1,
    }
    .to_string();
    assert!(
        text.contains(&format!("version {}", PROTOCOL_VERSION + 1))
            && text.contains(&format!("version {PROTOCOL_VERSION}")),
        "{text}"
    );
}
