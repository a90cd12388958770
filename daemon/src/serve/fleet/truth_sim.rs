//! `truth_e2e`'s slip test in virtual time: the fleet's state machine fed by
//! the session's sans-IO core and an emulated robot on a slippery floor, in
//! the one virtual-time rig, watched by the emulated tracker, its corrections
//! sent back through the session. The end-to-end test runs the same at five
//! times real time on the wall clock, where a starved emulator thread pauses
//! the robot's time and the true speed with it; here no wall clock takes
//! part, so these figures hold whatever the machine does.

use hilare_firmware_link::sim::radio::{Radio, RadioConfig};
use hilare_firmware_link::sim::rig::Rig;
use hilare_firmware_link::sim::{SimConfig, SimRobot};
use hilare_protocol::link::host::LinkEvent;
use hilare_protocol::{ControllerParams, HostMsg, Millis, Pose, Waypoint};
use tokio::sync::oneshot;

use super::state::{Effect, Input, RobotState};
use super::view::RunView;
use crate::driver::clock::LinkTimeline;
use crate::driver::command::{CommandError, SessionEvent};
use crate::driver::emulate::RobotProtocol;
use crate::driver::hilare::SessionCore;
use crate::driver::link::LinkOptions;
use crate::driver::session::{LinkLossPolicy, ShutdownPolicy};
use crate::driver::session_sim::{SessionHarness, SessionRig};
use crate::serve::config::{RobotConfig, RobotKind};
use crate::truth::config::{EmulationConfig, GroundTruthConfig, TruthSource};
use crate::truth::correct::CorrectorConfig;
use crate::truth::emulated::{EmulatedTracker, EmulatedTrackerConfig};
use crate::truth::{TimedPose, TruthInputStats};

const MS: u64 = 1_000_000;

/// Virtual time 0 on the daemon's clock.
const T0: u64 = 1_765_000_000_000 * MS;

/// The most virtual time a run may take, with its settling.
const LIMIT_MS: u32 = 40_000;

/// `truth_e2e`'s rectangle, 200 x 150 mm.
fn rectangle() -> Vec<Waypoint> {
    [
        (200.0, 200.0),
        (400.0, 200.0),
        (400.0, 350.0),
        (200.0, 350.0),
    ]
    .map(|(x, y)| Waypoint::new(x, y))
    .to_vec()
}

/// A robot as `truth_e2e` configures it: emulated, at (200, 200), its floor
/// `emulation`, watched by the emulated tracker (100 Hz, 30 ms late, 0.5 mm
/// of noise), correcting once a second if `correct`.
fn config(id: &str, emulation: EmulationConfig, correct: bool) -> RobotConfig {
    RobotConfig {
        id: id.into(),
        ros_name: crate::serve::ros_name::default_ros_name(id),
        kind: RobotKind::Emulated,
        start: Some(Pose::new(200.0, 200.0, 0.0)),
        params: ControllerParams::PAPER,
        protocol: RobotProtocol::Hilare,
        geometry: None,
        on_link_loss: LinkLossPolicy::Stop,
        on_shutdown: ShutdownPolicy::Stop,
        emulation,
        ground_truth: Some(GroundTruthConfig {
            source: TruthSource::Emulated(EmulatedTrackerConfig {
                rate_hz: 100.0,
                latency_ms: 30,
                noise_mm: 0.5,
                seed: emulation
                    .seed
                    .unwrap_or(0)
                    .wrapping_mul(31)
                    .wrapping_add(17),
                ..EmulatedTrackerConfig::default()
            }),
            latency_ms: 30,
            correct: correct.then(CorrectorConfig::default),
        }),
        time_scale: 1.0,
    }
}

/// Runs `truth_e2e`'s rectangle on a robot so configured, carrying out the
/// state's corrections; its run once settled, and what its ground-truth input saw.
fn settled_run(config: RobotConfig) -> (RunView, TruthInputStats) {
    let TruthSource::Emulated(tracker) = config.ground_truth.expect("a tracker").source else {
        panic!("the emulated tracker");
    };
    let sim = SimConfig {
        start: config.start.unwrap_or_default(),
        slip: config.emulation.slip,
        noise: config.emulation.noise,
        seed: config.emulation.seed.unwrap_or(0),
        ..SimConfig::default()
    };
    let radio = RadioConfig {
        baud: 115_200,
        latency_ms: 0,
        loss: 0.0,
        corrupt: 0.0,
    };
    let mut rig: SessionHarness = Rig::with_parts(
        SessionCore::new(LinkOptions::default().host_config(), 7, Millis::ZERO),
        SimRobot::new(&sim),
        Radio::new(radio, 1),
        Radio::new(radio, 2),
        Millis::ZERO,
    );
    let mut tracker = EmulatedTracker::new(tracker);
    let mut state = RobotState::new(config, LinkTimeline::REAL_TIME);
    let mut corrections: Vec<oneshot::Receiver<Result<(), CommandError>>> = Vec::new();
    let mut upload = None;
    let waypoints = std::sync::Arc::new(rectangle());
    let plan_id = hilare_protocol::plan_crc32(waypoints.iter());
    for _ in 0..LIMIT_MS {
        rig.step_ms();
        let now_ms = rig.now_ms() as u64;
        let now_ns = T0 + now_ms * MS;
        let mut fx = Vec::new();
        for (_, ev) in std::mem::take(&mut rig.events) {
            match ev {
                SessionEvent::Link(LinkEvent::Up(info)) => {
                    fx.extend(state.apply(Input::LinkUp(info)));
                    state.check_upload(waypoints.len()).expect("may upload");
                    state.apply(Input::UploadSent {
                        plan_id,
                        waypoints: waypoints.clone(),
                        params: ControllerParams::PAPER,
                    });
                    upload = Some(rig.upload(waypoints.to_vec(), true).0);
                }
                SessionEvent::Link(LinkEvent::Telemetry(telemetry)) => {
                    fx.extend(state.apply(Input::Telemetry {
                        telemetry,
                        log_ns: now_ns,
                        log_file: "hilare-sim.mcap".into(),
                    }))
                }
                _ => {}
            }
        }
        if let Some(Ok(report)) = upload.as_mut().map(oneshot::Receiver::try_recv) {
            report.expect("uploaded");
            upload = None;
            state.apply(Input::UploadCommitted {
                plan_id,
                waypoints: waypoints.clone(),
                params: None,
                start: true,
                summary: "uploaded".into(),
            });
        }
        tracker.observe(now_ms, rig.robot.true_pose());
        while let Some(s) = tracker.poll(now_ms) {
            let pose = TimedPose {
                t_ns: T0 + s.capture_ms * MS,
                pose: s.pose,
            };
            fx.extend(state.apply(Input::GroundTruth { pose, now_ns }));
        }
        for e in fx {
            if let Effect::CorrectPose(d) = e {
                corrections.push(rig.request(HostMsg::ShiftPose {
                    dx_mm: d.dx_mm,
                    dy_mm: d.dy_mm,
                    dtheta_rad: d.dtheta_rad,
                }));
            }
        }
        corrections.retain_mut(|reply| match reply.try_recv() {
            Err(oneshot::error::TryRecvError::Empty) => true,
            answered => {
                let result = answered.unwrap_or_else(|_| Err(CommandError::session_ended()));
                state.apply(Input::CorrectionApplied {
                    result: result.map_err(|e| e.to_string()),
                    now_ns,
                });
                false
            }
        });
        if now_ms % 100 == 0 {
            if let Some(run) = state
                .runs_at(now_ns, None, usize::MAX)
                .runs
                .into_iter()
                .find(|r| !r.active && r.ground_truth_settled)
            {
                let stats = state.view(None).ground_truth.expect("a tracker");
                return (run, stats);
            }
        }
    }
    panic!(
        "no settled run in {LIMIT_MS} ms: {:?}",
        state.runs_at(T0, None, usize::MAX).runs
    );
}

fn truth(run: &RunView) -> crate::truth::GroundTruthMetrics {
    run.ground_truth
        .unwrap_or_else(|| panic!("no ground truth: {run:?}"))
}

fn f(v: Option<f64>) -> f64 {
    v.unwrap_or_else(|| panic!("no figure"))
}

#[test]
fn slip_shows_in_the_true_metrics_and_not_in_odometry_in_virtual_time() {
    let floor = EmulationConfig {
        slip: 0.02,
        noise: 0.05,
        seed: Some(1),
    };
    let grip = EmulationConfig {
        seed: Some(1),
        ..EmulationConfig::default()
    };
    let (slippy, _) = settled_run(config("slippy", floor, false));
    let (grippy, _) = settled_run(config("grippy", grip, false));
    let (fixed, input) = settled_run(config("fixed", floor, true));
    println!("slippy: {slippy:?}\ngrippy: {grippy:?}\nfixed: {fixed:?}");
    // truth_e2e's checks, one for one.
    for run in [&slippy, &grippy] {
        assert_eq!(
            run.end_state,
            Some(crate::run::RunEnd::Completed),
            "{run:?}"
        );
        let t = truth(run);
        let samples = t.samples as f64;
        let expected = 100.0 * run.duration_s;
        assert!(
            (samples - expected).abs() < 0.15 * expected,
            "a pose every 10 ms of the run: {samples} in {} s",
            run.duration_s
        );
        assert!(t.coverage > 0.95, "{t:?}");
        let (v_true, v_odom) = (
            f(t.avg_linear_velocity_error_mm_s),
            run.avg_linear_velocity_error_mm_s,
        );
        assert!(
            (v_true - v_odom).abs() < 1.5,
            "{v_true} vs {v_odom}: {run:?}"
        );
    }
    let (odom_s, truth_s) = (slippy.avg_cross_track_error_mm, truth(&slippy));
    let (odom_g, truth_g) = (grippy.avg_cross_track_error_mm, truth(&grippy));
    let xte_g = f(truth_g.avg_cross_track_error_mm);
    assert!((xte_g - odom_g).abs() < 0.6, "{xte_g} vs {odom_g}");
    assert!(f(truth_g.odometry_drift_mm) < 2.0, "{truth_g:?}");
    assert!(f(truth_g.final_position_error_mm) < 3.0, "{truth_g:?}");
    assert!((odom_s - odom_g).abs() < 1.0, "{odom_s} vs {odom_g}");
    let xte_s = f(truth_s.avg_cross_track_error_mm);
    assert!(xte_s > odom_s + 0.5, "true {xte_s} vs odometric {odom_s}");
    assert!(xte_s < 12.0, "{truth_s:?}");
    let drift = f(truth_s.odometry_drift_mm);
    assert!(drift > 3.0, "slip makes odometry drift: {truth_s:?}");
    let fin = f(truth_s.final_position_error_mm);
    assert!((fin - drift).abs() < 3.0, "{truth_s:?}");
    assert_eq!(
        fixed.end_state,
        Some(crate::run::RunEnd::Completed),
        "{fixed:?}"
    );
    assert!(input.corrections >= 5, "{input:?}");
    assert!(input.correction_stopped.is_none(), "{input:?}");
    let drift_f = f(truth(&fixed).odometry_drift_mm);
    assert!(
        drift_f < drift / 2.0,
        "corrected drift {drift_f} vs {drift}"
    );
}
