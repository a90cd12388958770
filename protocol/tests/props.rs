//! Property tests of the framing: round trips, and total decoding of any bytes.

use hilare_protocol::*;
use proptest::prelude::*;

fn waypoint() -> impl Strategy<Value = Waypoint> {
    (-1.0e5f32..1.0e5, -1.0e5f32..1.0e5).prop_map(|(x, y)| Waypoint::new(x, y))
}

fn pose() -> impl Strategy<Value = Pose> {
    (-1.0e5f32..1.0e5, -1.0e5f32..1.0e5, -7.0f32..7.0).prop_map(|(x, y, t)| Pose::new(x, y, t))
}

fn host_msg() -> impl Strategy<Value = HostMsg> {
    prop_oneof![
        (any::<u32>(), any::<u16>(), any::<bool>()).prop_map(|(nonce, timeout_ms, stop)| {
            HostMsg::Hello {
                nonce,
                link_loss: LinkLoss { timeout_ms, stop },
            }
        }),
        (any::<u32>(), any::<u16>())
            .prop_map(|(plan_id, count)| HostMsg::PlanBegin { plan_id, count }),
        (
            any::<u32>(),
            any::<u16>(),
            prop::collection::vec(waypoint(), 0..=MAX_CHUNK_WAYPOINTS)
        )
            .prop_map(|(plan_id, first_index, wps)| HostMsg::PlanChunk {
                plan_id,
                first_index,
                waypoints: heapless::Vec::from_slice(&wps).expect("bounded by strategy"),
            }),
        (any::<u32>(), any::<u16>(), any::<u32>(), any::<bool>()).prop_map(
            |(plan_id, count, crc32, start)| HostMsg::PlanCommit {
                plan_id,
                count,
                crc32,
                start
            }
        ),
        Just(HostMsg::Start),
        Just(HostMsg::Stop),
        Just(HostMsg::Pause),
        Just(HostMsg::Resume),
        pose().prop_map(HostMsg::SetPose),
        (0.0f32..5.0, 0.0f32..5.0, 0.0f32..5.0, 40.0f32..100.0).prop_map(|(k1, k2, k3, v)| {
            HostMsg::SetParams(ControllerParams {
                k1,
                k2,
                k3,
                v_max_mm_s: v,
                ..ControllerParams::PAPER
            })
        }),
        any::<u32>().prop_map(|nonce| HostMsg::Ping { nonce }),
        any::<u16>().prop_map(|period_ms| HostMsg::SetTelemetry { period_ms }),
        Just(HostMsg::AckOnly),
        (-1e3f32..1e3, -1e3f32..1e3).prop_map(|(w, a)| HostMsg::SetGeometry {
            wheel_diameter_mm: w,
            axle_mm: a,
        }),
        // Past the robot's bounds too: the wire carries what the robot refuses.
        (-2e3f32..2e3, -2e3f32..2e3, -7.0f32..7.0).prop_map(|(dx, dy, dth)| {
            HostMsg::ShiftPose {
                dx_mm: dx,
                dy_mm: dy,
                dtheta_rad: dth,
            }
        }),
    ]
}

fn robot_msg() -> impl Strategy<Value = RobotMsg> {
    prop_oneof![
        any::<u16>().prop_map(|seq| RobotMsg::Done { seq }),
        (any::<u16>(), any::<u32>()).prop_map(|(seq, actual)| RobotMsg::Refused {
            seq,
            error: ErrorCode::CrcMismatch { actual }
        }),
        (
            any::<u32>(),
            pose(),
            any::<i32>(),
            any::<i32>(),
            any::<u16>()
        )
            .prop_map(|(time_ms, pose, steps_left, steps_right, waypoint_index)| {
                RobotMsg::Telemetry(Telemetry {
                    time_ms,
                    pose,
                    steps_left,
                    steps_right,
                    v_mm_s: 40.0,
                    omega_rad_s: 0.5,
                    waypoint_index,
                    state: RunState::Running,
                })
            }),
        any::<u16>().prop_map(|index| RobotMsg::Event(Event::WaypointReached { index })),
        (any::<u32>(), "[a-z0-9 .-]{0,24}", any::<u16>(), any::<u8>()).prop_map(
            |(nonce, id, plan_capacity, window)| RobotMsg::Hello {
                nonce,
                firmware_id: heapless::String::try_from(id.as_str()).expect("bounded"),
                plan_capacity,
                max_frame_len: MAX_FRAME_LEN as u16,
                window,
                boot_id: nonce ^ 7,
                plan: None,
            }
        ),
    ]
}

fn encode<M: serde::Serialize>(msg: &M) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(msg, &mut out).expect("every message fits in a frame");
    out[..n].to_vec()
}

fn decode_all<M: serde::de::DeserializeOwned>(bytes: &[u8]) -> Vec<Result<M, DecodeError>> {
    let mut dec = FrameDecoder::new();
    bytes.iter().filter_map(|&b| dec.push::<M>(b)).collect()
}

proptest! {
    #[test]
    fn host_packets_round_trip(seq in any::<u16>(), msg in host_msg()) {
        let pkt = HostPacket { ack: Ack { next: seq, sack: seq ^ 0x5a5a }, seq: Some(seq), msg };
        let bytes = encode(&pkt);
        prop_assert!(bytes.len() <= MAX_FRAME_LEN);
        prop_assert_eq!(decode_all::<HostPacket>(&bytes), vec![Ok(pkt)]);
    }

    #[test]
    fn robot_packets_round_trip(seq in any::<u16>(), msg in robot_msg()) {
        let pkt = RobotPacket { ack: Ack { next: seq.wrapping_add(3), sack: seq }, seq: (seq % 2 == 0).then_some(seq), msg };
        let bytes = encode(&pkt);
        prop_assert!(bytes.len() <= MAX_FRAME_LEN);
        prop_assert_eq!(decode_all::<RobotPacket>(&bytes), vec![Ok(pkt)]);
    }

    #[test]
    fn random_bytes_never_panic_and_resync(noise in prop::collection::vec(any::<u8>(), 0..2000), msg in host_msg()) {
        let pkt = HostPacket { ack: Ack::default(), seq: Some(1), msg };
        let mut stream = noise;
        // A delimiter ends whatever the noise left half-done; the next frame must come through.
        stream.push(0);
        stream.extend(encode(&pkt));
        let results = decode_all::<HostPacket>(&stream);
        prop_assert_eq!(results.last(), Some(&Ok(pkt)));
    }

    #[test]
    fn garbled_stream_yields_only_sent_messages(
        msgs in prop::collection::vec(host_msg(), 1..20),
        flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 0..10),
        drops in prop::collection::vec(any::<prop::sample::Index>(), 0..10),
    ) {
        let sent: Vec<HostPacket> = msgs
            .into_iter()
            .enumerate()
            .map(|(i, msg)| HostPacket { ack: Ack::default(), seq: Some(i as u16), msg })
            .collect();
        let mut stream: Vec<u8> = sent.iter().flat_map(encode).collect();
        for (at, mask) in flips {
            let i = at.index(stream.len());
            stream[i] ^= mask;
        }
        for at in drops {
            if !stream.is_empty() {
                let i = at.index(stream.len());
                stream.remove(i);
            }
        }
        let mut delivered = 0;
        for pkt in decode_all::<HostPacket>(&stream).into_iter().flatten() {
            prop_assert!(sent.contains(&pkt), "decoded a packet that was never sent: {:?}", pkt);
            delivered += 1;
        }
        prop_assert!(delivered <= sent.len());
    }

    #[test]
    fn untouched_frames_survive_neighbouring_damage(msgs in prop::collection::vec(host_msg(), 3..10), victim in any::<prop::sample::Index>()) {
        let sent: Vec<HostPacket> = msgs
            .into_iter()
            .enumerate()
            .map(|(i, msg)| HostPacket { ack: Ack::default(), seq: Some(i as u16), msg })
            .collect();
        let frames: Vec<Vec<u8>> = sent.iter().map(encode).collect();
        let v = victim.index(frames.len());
        let mut stream = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            if i == v {
                // Truncate the victim: its tail merges with nothing, since the next frame's bytes follow its lost delimiter.
                stream.extend(&f[..f.len() / 2]);
                stream.push(0);
            } else {
                stream.extend(f);
            }
        }
        let ok: Vec<HostPacket> = decode_all::<HostPacket>(&stream).into_iter().filter_map(Result::ok).collect();
        let expected: Vec<HostPacket> = sent.iter().enumerate().filter(|(i, _)| *i != v).map(|(_, p)| p.clone()).collect();
        prop_assert_eq!(ok, expected);
    }
}
