//! `hilare track`: frames in (a V4L2 camera or image files), each robot's pose out as one UDP
//! datagram in the ground-truth format of `docs/ground-truth.md`, stamped with the frame's
//! capture time.

use std::net::UdpSocket;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;

use crate::cli::TrackCmd;
use crate::tools::track::source::{self, Camera, TimedFrame};
use crate::tools::track::{Calibration, TrackConfig, TrackError, Tracker};

pub(super) fn run(cmd: TrackCmd) -> anyhow::Result<()> {
    super::init_tracing();
    let config = TrackConfig::load(&cmd.config)?;
    if let Some(dir) = &cmd.write_tags {
        return write_tags(&config, dir);
    }
    let Some(calibration) = &cmd.calibration else {
        anyhow::bail!("--calibration FILE is needed to track");
    };
    let calibration = Calibration::load(calibration)?;
    if config.robots.iter().all(|r| r.udp.is_none()) && !cmd.json {
        tracing::warn!(
            "no robot has `udp = \"HOST:PORT\"` and --json is not given: poses go nowhere"
        );
    }
    let socket = UdpSocket::bind("0.0.0.0:0").context("cannot open a UDP socket")?;
    let mut tracker = Tracker::new(calibration, config.clone())?;
    let mut out = Output {
        socket,
        json: cmd.json,
        config,
        frames: 0,
        tracked: 0,
        poses: 0,
        missing: 0,
        last_missing: None,
        placed: false,
    };
    if let Some(device) = &cmd.device {
        let mut camera = Camera::open(
            device,
            calibration.width,
            calibration.height,
            Duration::from_millis(cmd.latency_ms as u64),
        )?;
        tracing::info!(device = %device.display(), "tracking from the camera");
        loop {
            let f = camera.next_frame()?;
            out.frame(&mut tracker, &f)?;
        }
    }
    let files = source::image_files(&cmd.frames)?;
    let period = (cmd.fps > 0.0).then(|| Duration::from_secs_f64(1.0 / cmd.fps));
    let began = Instant::now();
    for (i, path) in files.iter().enumerate() {
        if let Some(p) = period {
            let due = began + p * i as u32;
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let frame = source::read_image(path)?;
        let f = TimedFrame {
            frame,
            captured: SystemTime::now(),
            label: path.display().to_string(),
        };
        out.frame(&mut tracker, &f)?;
    }
    eprintln!(
        "{} frames, {} with the arena's corner tags known, {} poses sent",
        out.frames, out.tracked, out.poses
    );
    if out.tracked == 0 {
        if let Some(e) = out.last_missing {
            anyhow::bail!("no frame gave a pose: {e}");
        }
    }
    Ok(())
}

/// Pixels a cell in the printable tags: 10 cells, 1000 px, to print at any size.
const PRINT_CELL_PX: usize = 100;

fn write_tags(config: &TrackConfig, dir: &std::path::Path) -> anyhow::Result<()> {
    use crate::tools::track::synth::TagBitmap;
    use crate::tools::track::GrayFrame;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let tags = config
        .arena
        .corners
        .iter()
        .map(|c| (c.tag, "corner".to_string()))
        .chain(
            config
                .robots
                .iter()
                .map(|r| (r.tag, format!("robot {}", r.id))),
        );
    for (tag, what) in tags {
        let b = TagBitmap::tag36h11(tag).context("not a tag36h11 id")?;
        let side = b.cells * PRINT_CELL_PX;
        let pixels = (0..side * side)
            .map(|i| {
                let (r, c) = (i / side / PRINT_CELL_PX, i % side / PRINT_CELL_PX);
                if b.white[r * b.cells + c] {
                    255
                } else {
                    0
                }
            })
            .collect();
        let frame = GrayFrame {
            width: side as u32,
            height: side as u32,
            pixels,
        };
        let path = dir.join(format!("tag-{tag}.png"));
        source::write_png(&frame, &path)?;
        println!(
            "{} ({what}): print so that the black square is the size in the config; its top edge is the image's top",
            path.display()
        );
    }
    Ok(())
}

struct Output {
    socket: UdpSocket,
    json: bool,
    config: TrackConfig,
    frames: u64,
    tracked: u64,
    poses: u64,
    missing: u64,
    last_missing: Option<TrackError>,
    placed: bool,
}

impl Output {
    fn frame(&mut self, tracker: &mut Tracker, f: &TimedFrame) -> anyhow::Result<()> {
        self.frames += 1;
        let t_s = f
            .captured
            .duration_since(UNIX_EPOCH)
            .context("the clock is before 1970")?
            .as_secs_f64();
        let result = match tracker.process(&f.frame)? {
            Ok(r) => r,
            Err(e @ TrackError::CornersMissing { .. }) => {
                self.missing += 1;
                // The first, then every hundredth: a robot parked on a corner tag must not flood the log.
                if self.missing == 1 || self.missing % 100 == 0 {
                    tracing::warn!(frame = %f.label, missed = self.missing, "{e}");
                }
                self.last_missing = Some(e);
                return Ok(());
            }
            Err(e) => return Err(anyhow::anyhow!("{}: {e}", f.label)),
        };
        self.tracked += 1;
        if !self.placed {
            if let Some(p) = tracker.plane() {
                let [x, y, z] = p.camera_mm;
                tracing::info!(
                    "corner tags found: the camera is {z:.0} mm above the floor, over ({x:.0}, {y:.0}) mm"
                );
                self.placed = true;
            }
        }
        for (robot, why) in &result.refused {
            tracing::warn!(frame = %f.label, %robot, "sighting refused: {why}");
        }
        for p in &result.poses {
            let msg = serde_json::json!({
                "t_s": t_s, "x_mm": p.x_mm, "y_mm": p.y_mm, "theta_rad": p.theta_rad,
            })
            .to_string();
            if let Some(addr) = self
                .config
                .robots
                .iter()
                .find(|r| r.id == p.robot)
                .and_then(|r| r.udp)
            {
                if let Err(e) = self.socket.send_to(msg.as_bytes(), addr) {
                    tracing::warn!(robot = %p.robot, %addr, "cannot send the pose: {e}");
                }
            }
            if self.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "t_s": t_s, "robot": p.robot, "tag": p.tag,
                        "x_mm": p.x_mm, "y_mm": p.y_mm, "theta_rad": p.theta_rad,
                    })
                );
            }
            self.poses += 1;
        }
        Ok(())
    }
}
