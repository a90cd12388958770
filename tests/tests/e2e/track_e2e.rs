//! `hilare track` end to end: synthetic camera frames (tag36h11 tags rendered at known poses
//! through a distorted, tilted camera, blurred and noisy) in a directory, the real `hilare
//! track` reading them and sending UDP poses to the real `hilare serve`, whose MCAP log must
//! hold the rendered poses as `/trk/ground_truth`; a frame missing a corner tag gives none.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hilare_daemon::serve::log::records;
use hilare_daemon::tools::track::source::write_png;
use hilare_daemon::tools::track::synth::{lab, render, Degradation};
use hilare_tests::{hilare_bin, robot_until, serve, stop};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tracked_frames_reach_the_daemon_as_its_ground_truth() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().expect("tempdir");
    let udp_port = {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("free port");
        s.local_addr().expect("addr").port()
    };
    let cfg = dir.path().join("hilare.toml");
    std::fs::write(
        &cfg,
        format!(
            "[[robots]]\nid = \"trk\"\nemulated = true\nstart = {{ x_mm = 200, y_mm = 200 }}\nground_truth = {{ source = \"udp\", port = {udp_port} }}\n"
        ),
    )
    .expect("write config");

    // The frames: the first misses corner tag 2 (a robot parked on it), so gives no pose.
    let camera = lab::camera(640, 480);
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).expect("mkdir");
    let poses: Vec<(f64, f64, f64)> = (0..8)
        .map(|i| {
            (
                250.0 + 60.0 * i as f64,
                300.0 + 15.0 * i as f64,
                0.2 * i as f64 - 0.7,
            )
        })
        .collect();
    let mut first = lab::scene(&poses[..1]);
    first.remove(2);
    let blurred = |seed| Degradation {
        blur_px: 0.8,
        noise: 3.0,
        seed,
    };
    write_png(
        &render(&camera, &first, 2, blurred(100)),
        &frames.join("frame-000.png"),
    )
    .expect("png");
    for (i, p) in poses.iter().enumerate() {
        let f = render(&camera, &lab::scene(&[*p]), 2, blurred(i as u64));
        write_png(&f, &frames.join(format!("frame-{:03}.png", i + 1))).expect("png");
    }
    let c = camera.calibration;
    let calibration = dir.path().join("camera.toml");
    std::fs::write(
        &calibration,
        format!(
            "width = {}\nheight = {}\nfx = {}\nfy = {}\ncx = {}\ncy = {}\nk1 = {}\nk2 = {}\np1 = {}\np2 = {}\nk3 = {}\n",
            c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.k1, c.k2, c.p1, c.p2, c.k3
        ),
    )
    .expect("write calibration");
    let track_cfg = dir.path().join("track.toml");
    let mut corners = String::new();
    for t in lab::corners() {
        corners += &format!(
            "  {{ tag = {}, x_mm = {}, y_mm = {} }},\n",
            t.tag, t.x_mm, t.y_mm
        );
    }
    std::fs::write(
        &track_cfg,
        format!(
            "[arena]\ncorners = [\n{corners}]\n\n[[robots]]\nid = \"trk\"\ntag = 10\nheight_mm = {}\nsize_mm = {}\nudp = \"127.0.0.1:{udp_port}\"\n",
            lab::ROBOT_HEIGHT_MM,
            lab::ROBOT_SIZE_MM
        ),
    )
    .expect("write tracker config");

    let rendered = t0.elapsed();
    let log_dir = dir.path().join("logs");
    let (server, base) = serve(&[
        "--config".into(),
        cfg.to_string_lossy().into_owned(),
        "--log-dir".into(),
        log_dir.to_string_lossy().into_owned(),
    ])
    .await;
    let client = reqwest::Client::new();
    robot_until(
        &client,
        &base,
        "trk",
        "link up",
        Duration::from_secs(20),
        |v| v["link_state"] == "up",
    )
    .await;
    let linked = t0.elapsed();
    let before_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("clock")
        .as_secs_f64();
    let out = tokio::process::Command::new(hilare_bin())
        .arg("track")
        .arg("--config")
        .arg(&track_cfg)
        .arg("--calibration")
        .arg(&calibration)
        .arg("--frames")
        .arg(&frames)
        .args(["--fps", "20", "--json"])
        .output()
        .await
        .expect("hilare track runs");
    let tracked = t0.elapsed();
    // Where the test's time goes (a loaded machine stretches the CPU-bound parts).
    eprintln!("frames rendered after {rendered:?}, link up after {linked:?}, hilare track done after {tracked:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "hilare track failed: {stderr}");
    assert!(stderr.contains("corner tag(s) [2] not found"), "{stderr}");
    assert!(
        stderr.contains("9 frames, 8 with the arena's corner tags known, 8 poses sent"),
        "{stderr}"
    );
    // The poses were sent; stop once the daemon has taken them all (the
    // log's count of them is checked below).
    let n = poses.len() as u64;
    robot_until(
        &client,
        &base,
        "trk",
        "the tracker's poses",
        Duration::from_secs(10),
        |v| v["ground_truth"]["received"].as_u64() >= Some(n),
    )
    .await;
    assert!(stop(server, nix::sys::signal::Signal::SIGINT)
        .await
        .success());

    let file = std::fs::read_dir(&log_dir)
        .expect("log dir")
        .map(|e| e.expect("entry").path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("an MCAP log");
    let bytes = std::fs::read(file).expect("log file");
    let logged: Vec<_> = mcap::MessageStream::new(&bytes)
        .expect("messages")
        .map(|m| m.expect("message"))
        .filter(|m| m.channel.topic == "/trk/ground_truth")
        .map(|m| {
            let schema = m.channel.schema.as_ref().expect("schema");
            records::decode_pose(&schema.name, &m.channel.message_encoding, &m.data)
                .expect("a pose")
        })
        .collect();
    assert_eq!(
        logged.len(),
        poses.len(),
        "one pose a frame with the corners: {logged:?}"
    );
    let mut last_ns = 0;
    for ((t_ns, got), want) in logged.iter().zip(&poses) {
        let e_mm = (got.x_mm as f64 - want.0).hypot(got.y_mm as f64 - want.1);
        let d = got.theta_rad as f64 - want.2;
        let e_rad = d.sin().atan2(d.cos()).abs();
        println!("logged {got:?} for {want:?}: {e_mm:.2} mm, {e_rad:.4} rad");
        assert!(e_mm < 2.0, "{got:?} vs {want:?}");
        assert!(e_rad < 0.03, "{got:?} vs {want:?}");
        // Stamped at capture (here: when read), in order, after the tracker started.
        assert!(*t_ns as f64 * 1e-9 >= before_s && *t_ns > last_ns, "{t_ns}");
        last_ns = *t_ns;
    }
    // And --json printed the same poses for whoever watches.
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.lines().count(), poses.len(), "{stdout}");
    assert!(
        stdout.lines().all(|l| l.contains("\"robot\":\"trk\"")),
        "{stdout}"
    );
}
