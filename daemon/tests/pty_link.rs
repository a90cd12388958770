//! The daemon's serial link against the emulated robot over a real pty pair,
//! through emulated radio impairments.
//!
//! Both ends run [`time_scale`] times faster than real time, on clocks of the
//! same rate: the link's timers, the emulated radio's baud-rate pacing and its
//! stalls are all in link time, so every figure checked here (wire time,
//! elapsed time, a 2 s stall) reads the same as in real time.

use std::path::PathBuf;
use std::time::Duration;

use hilare_daemon::robot::emulate::{Control, Emulator, EmulatorConfig, Pty};
use hilare_daemon::robot::link::{LinkError, LinkOptions, SerialLink};
use hilare_protocol::link::host::DownReason;
use hilare_protocol::link::upload::UploadError;
use hilare_protocol::{plan_crc32, Waypoint};

fn zigzag(n: usize, offset: f32) -> Vec<Waypoint> {
    (0..n)
        .map(|i| Waypoint::new(offset + (i % 20) as f32 * 10.0, (i / 20) as f32 * 10.0))
        .collect()
}

struct Rig {
    _dir: tempfile::TempDir,
    path: PathBuf,
    emulator: Emulator,
}

/// How many times faster than real time the links here run:
/// `HILARE_TEST_TIME_SCALE` as for the workspace's end-to-end tests, default 5.
fn time_scale() -> f64 {
    std::env::var("HILARE_TEST_TIME_SCALE")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s > 0.0)
        .unwrap_or(5.0)
}

fn rig(cfg: EmulatorConfig) -> Rig {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("robot");
    let pty = Pty::open(Some(&path)).expect("pty");
    let cfg = EmulatorConfig {
        time_scale: time_scale(),
        ..cfg
    };
    let emulator = Emulator::spawn(cfg, pty);
    Rig {
        _dir: dir,
        path,
        emulator,
    }
}

async fn connected(path: &std::path::Path) -> SerialLink {
    let device = path.to_str().expect("utf-8");
    let mut link =
        SerialLink::open_at(device, LinkOptions::default(), time_scale()).expect("open pty");
    link.connect(Duration::from_secs(5))
        .await
        .expect("handshake");
    link
}

const T: Duration = Duration::from_secs(60);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clean_link_commits_1000_waypoints() {
    let r = rig(EmulatorConfig {
        latency_ms: 30,
        ..EmulatorConfig::default()
    });
    let mut link = connected(&r.path).await;
    let wps = zigzag(1000, 0.0);
    let rep = link
        .upload(&wps, 1, false, T, |_, _| {})
        .await
        .expect("uploads");
    assert_eq!(rep.outcome, "committed");
    assert_eq!(rep.crc32, plan_crc32(&wps));
    assert!(
        rep.wire_time_s > 0.8 && rep.elapsed_s > rep.wire_time_s * 0.9,
        "{rep:?}"
    );
    // A fresh session learns that the robot holds exactly this plan, and a second upload is skipped.
    drop(link);
    let mut link = connected(&r.path).await;
    let held = link.link().robot().and_then(|i| i.plan).expect("plan held");
    assert_eq!(
        (held.plan_id, held.count, held.crc32),
        (1, 1000, plan_crc32(&wps))
    );
    let again = link
        .upload(&wps, 1, false, T, |_, _| {})
        .await
        .expect("skipped");
    assert_eq!(again.outcome, "already_held");
    assert_eq!(again.bytes_sent, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn five_percent_loss_and_corruption_still_commit_the_exact_plan() {
    for (loss, corrupt) in [(0.05, 0.0), (0.0, 0.002)] {
        let r = rig(EmulatorConfig {
            latency_ms: 30,
            loss,
            corrupt,
            seed: 11,
            ..EmulatorConfig::default()
        });
        let mut link = connected(&r.path).await;
        let wps = zigzag(600, 5.0);
        let rep = link
            .upload(&wps, 2, false, T, |_, _| {})
            .await
            .expect("uploads");
        assert_eq!(rep.outcome, "committed", "{loss} {corrupt}");
        assert!(rep.retransmissions > 0, "{rep:?}");
        drop(link);
        let link = connected(&r.path).await;
        assert_eq!(
            link.link().robot().and_then(|i| i.plan).map(|p| p.crc32),
            Some(plan_crc32(&wps))
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_two_second_stall_is_ridden_out() {
    let r = rig(EmulatorConfig {
        latency_ms: 30,
        ..EmulatorConfig::default()
    });
    let mut link = connected(&r.path).await;
    let wps = zigzag(1000, 0.0);
    let mut stalled = false;
    let emulator = &r.emulator;
    let rep = link
        .upload(&wps, 3, false, T, |acked, _| {
            if !stalled && acked > 200 {
                stalled = true;
                emulator.control(Control::Stall { ms: 2_000 });
            }
        })
        .await
        .expect("uploads despite the stall");
    assert!(stalled);
    assert_eq!(rep.outcome, "committed");
    assert!(rep.elapsed_s > 2.0, "{rep:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pty_closed_mid_upload_fails_clearly_and_the_old_plan_is_kept() {
    let r = rig(EmulatorConfig::default());
    let mut link = connected(&r.path).await;
    let old = zigzag(50, 0.0);
    link.upload(&old, 10, false, T, |_, _| {})
        .await
        .expect("first plan");
    let new = zigzag(1000, 100.0);
    let emulator = &r.emulator;
    let mut closed = false;
    let err = link
        .upload(&new, 11, false, T, |acked, _| {
            if !closed && acked > 200 {
                closed = true;
                emulator.control(Control::ClosePty);
            }
        })
        .await
        .expect_err("cannot finish without the device");
    assert!(
        matches!(
            err,
            LinkError::DeviceClosed | LinkError::Upload(UploadError::LinkLost(_))
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("keeps"),
        "the message says the robot keeps its plan: {err}"
    );
    drop(link);
    // The device comes back: the robot still holds the first plan, not a mix.
    let pty = Pty::open(Some(&r.path)).expect("pty");
    r.emulator.control(Control::ReplacePty(pty));
    let link = connected(&r.path).await;
    let held = link.link().robot().and_then(|i| i.plan).expect("plan held");
    assert_eq!((held.plan_id, held.crc32), (10, plan_crc32(&old)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robot_restart_mid_upload_fails_it_and_no_partial_plan_exists() {
    let r = rig(EmulatorConfig::default());
    let mut link = connected(&r.path).await;
    let boot = link.link().robot().map(|i| i.boot_id);
    let wps = zigzag(1000, 0.0);
    let emulator = &r.emulator;
    let mut restarted = false;
    let err = link
        .upload(&wps, 20, true, T, |acked, _| {
            if !restarted && acked > 300 {
                restarted = true;
                emulator.control(Control::RestartRobot);
            }
        })
        .await
        .expect_err("restart interrupts the upload");
    assert!(
        matches!(
            err,
            LinkError::Upload(UploadError::LinkLost(DownReason::RobotRestarted))
        ),
        "{err}"
    );
    let info = link
        .connect(Duration::from_secs(5))
        .await
        .expect("reconnects by itself");
    assert_ne!(Some(info.boot_id), boot, "a new boot");
    assert_eq!(info.plan, None, "the half-sent plan is gone, not kept");
}
