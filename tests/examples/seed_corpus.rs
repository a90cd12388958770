//! Writes the seed corpus of the fuzz targets: `cargo run -p hilare-tests --example seed_corpus`.

use std::path::Path;

use hilare_protocol::*;

fn frame<M: serde::Serialize>(msg: &M) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(msg, &mut out).expect("fits");
    out[..n].to_vec()
}

fn host(seq: u16, msg: HostMsg) -> Vec<u8> {
    frame(&HostPacket {
        ack: Ack::default(),
        seq: Some(seq),
        msg,
    })
}

/// A hello, ping or ack-only: no sequence number.
fn host_unreliable(msg: HostMsg) -> Vec<u8> {
    frame(&HostPacket {
        ack: Ack::default(),
        seq: None,
        msg,
    })
}

fn hello() -> Vec<u8> {
    host_unreliable(HostMsg::Hello {
        nonce: 1,
        link_loss: LinkLoss::DEFAULT,
    })
}

/// Pieces for the robot handler: each is [len, wait, bytes…].
fn pieces(parts: &[(Vec<u8>, u8)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (bytes, wait) in parts {
        for chunk in bytes.chunks(255) {
            out.push(chunk.len() as u8);
            out.push(*wait);
            out.extend_from_slice(chunk);
        }
    }
    out
}

fn main() -> std::io::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    let rect = [
        Waypoint::new(200.0, 200.0),
        Waypoint::new(600.0, 200.0),
        Waypoint::new(600.0, 500.0),
        Waypoint::new(200.0, 500.0),
    ];
    let mut upload = hello();
    upload.extend(host(1, HostMsg::SetPose(Pose::new(200.0, 200.0, 0.0))));
    upload.extend(host(
        2,
        HostMsg::PlanBegin {
            plan_id: 7,
            count: 4,
        },
    ));
    upload.extend(host(
        3,
        HostMsg::PlanChunk {
            plan_id: 7,
            first_index: 0,
            waypoints: heapless::Vec::from_slice(&rect).expect("fits"),
        },
    ));
    upload.extend(host(
        4,
        HostMsg::PlanCommit {
            plan_id: 7,
            count: 4,
            crc32: plan_crc32(&rect),
            start: true,
        },
    ));
    let telemetry = frame(&RobotPacket {
        ack: Ack::default(),
        seq: None,
        msg: RobotMsg::Telemetry(Telemetry::default()),
    });
    let seeds_frames: Vec<(&str, Vec<u8>)> = vec![
        ("hello", hello()),
        ("upload", upload.clone()),
        (
            "params",
            host(9, HostMsg::SetParams(ControllerParams::PAPER_AS_PRINTED)),
        ),
        (
            "shift_pose",
            host(
                10,
                HostMsg::ShiftPose {
                    dx_mm: 1.5,
                    dy_mm: -2.0,
                    dtheta_rad: 0.01,
                },
            ),
        ),
        ("telemetry", telemetry),
        ("garbage", vec![0x55; 300]),
        ("empty_frames", vec![0, 0, 0, 1, 0]),
    ];
    let dir = root.join("frame_decoder");
    std::fs::create_dir_all(&dir)?;
    for (name, bytes) in &seeds_frames {
        std::fs::write(dir.join(name), bytes)?;
    }
    let dir = root.join("robot_handler");
    std::fs::create_dir_all(&dir)?;
    let seeds_robot: Vec<(&str, Vec<u8>)> = vec![
        ("hello", pieces(&[(hello(), 10)])),
        (
            "upload_and_run",
            pieces(&[(upload.clone(), 255), (vec![], 255), (vec![], 255)]),
        ),
        (
            "pause_resume_stop",
            pieces(&[
                (upload.clone(), 100),
                (host(5, HostMsg::Pause), 50),
                (host(6, HostMsg::Resume), 50),
                (host(7, HostMsg::Stop), 10),
            ]),
        ),
        (
            // A ground-truth correction while the plan runs, then two the robot refuses.
            "shift_while_running",
            pieces(&[
                (upload.clone(), 100),
                (
                    host(
                        5,
                        HostMsg::ShiftPose {
                            dx_mm: 2.0,
                            dy_mm: -1.0,
                            dtheta_rad: 0.02,
                        },
                    ),
                    50,
                ),
                (
                    host(
                        6,
                        HostMsg::ShiftPose {
                            dx_mm: f32::NAN,
                            dy_mm: 0.0,
                            dtheta_rad: 0.0,
                        },
                    ),
                    50,
                ),
                (
                    host(
                        7,
                        HostMsg::ShiftPose {
                            dx_mm: 0.0,
                            dy_mm: MAX_SHIFT_MM * 2.0,
                            dtheta_rad: 0.0,
                        },
                    ),
                    50,
                ),
            ]),
        ),
        ("garbage", pieces(&[(vec![0xAA; 200], 5), (vec![0; 3], 5)])),
        (
            "start_without_plan",
            pieces(&[
                (hello(), 5),
                (host(0, HostMsg::Start), 5),
                (host_unreliable(HostMsg::Ping { nonce: 3 }), 5),
            ]),
        ),
        (
            // Refused: a request must carry a sequence number.
            "start_without_seq",
            pieces(&[(hello(), 5), (host_unreliable(HostMsg::Start), 5)]),
        ),
        (
            // The host goes silent while the plan runs: the robot stops.
            "link_lost_while_running",
            pieces(&[
                (upload.clone(), 255),
                (vec![], 255),
                (vec![], 255),
                (vec![], 255),
            ]),
        ),
    ];
    for (name, bytes) in &seeds_robot {
        std::fs::write(dir.join(name), bytes)?;
    }
    // Host link: pieces of [time step, 16 bytes from the robot].
    let robot_frames: Vec<Vec<u8>> = vec![
        frame(&RobotPacket {
            ack: Ack::default(),
            seq: None,
            msg: RobotMsg::Hello {
                nonce: 7,
                firmware_id: heapless::String::try_from("seed").expect("fits"),
                plan_capacity: 64,
                max_frame_len: MAX_FRAME_LEN as u16,
                window: 8,
                boot_id: 1,
                plan: None,
            },
        }),
        frame(&RobotPacket {
            ack: Ack { next: 1, sack: 0 },
            seq: Some(0),
            msg: RobotMsg::Done { seq: 0 },
        }),
        frame(&RobotPacket {
            ack: Ack::default(),
            seq: None,
            msg: RobotMsg::Telemetry(Telemetry::default()),
        }),
        frame(&RobotPacket {
            ack: Ack::default(),
            seq: None,
            msg: RobotMsg::NeedHello,
        }),
    ];
    let dir = root.join("host_link");
    std::fs::create_dir_all(&dir)?;
    for (i, chunks) in [vec![0usize, 1, 2], vec![0, 2, 3], vec![0, 1, 1, 2, 2]]
        .iter()
        .enumerate()
    {
        let mut stream = Vec::new();
        for &f in chunks {
            stream.extend_from_slice(&robot_frames[f]);
        }
        let mut seed = Vec::new();
        for piece in stream.chunks(16) {
            seed.push(5u8);
            seed.extend_from_slice(piece);
        }
        std::fs::write(dir.join(format!("session_{i}")), seed)?;
    }
    println!(
        "wrote {} + {} seeds under {}",
        seeds_frames.len(),
        seeds_robot.len(),
        root.display()
    );
    Ok(())
}
