//! Entry points for the fuzz targets in `fuzz/` (feature `fuzzing`, which
//! `fuzz/Cargo.toml` turns on) and the corpus replay tests below: not part
//! of the API.

use serde::{de::DeserializeOwned, Serialize};

use crate::frame::{encode_frame, FrameDecoder};
use crate::link::host::{HostLink, HostLinkConfig};
use crate::link::MAX_WINDOW;
use crate::{HostMsg, Millis, MAX_FRAME_LEN};

/// Fuzzing entry point: decodes `data` as both ends would and checks that
/// every frame accepted re-encodes to the same message. Panics on a bug.
pub fn fuzz_decode(data: &[u8]) {
    use crate::messages::{HostPacket, RobotPacket};
    fn check<M>(data: &[u8])
    where
        M: Serialize + DeserializeOwned + PartialEq + core::fmt::Debug,
    {
        let mut dec = FrameDecoder::new();
        for &b in data {
            if let Some(Ok(msg)) = dec.push::<M>(b) {
                let mut out = [0u8; MAX_FRAME_LEN];
                let n = encode_frame(&msg, &mut out).expect("a decoded message re-encodes");
                let mut again = FrameDecoder::new();
                let back = out[..n].iter().find_map(|&b| again.push::<M>(b));
                // NaN payloads are valid f32 but never equal themselves; compare bytes then.
                if let Some(Ok(back)) = back {
                    let mut out2 = [0u8; MAX_FRAME_LEN];
                    let n2 = encode_frame(&back, &mut out2).expect("re-encodes");
                    assert_eq!(&out[..n], &out2[..n2]);
                } else {
                    panic!("re-encoded frame did not decode: {back:?}");
                }
            }
        }
    }
    check::<HostPacket>(data);
    check::<RobotPacket>(data);
}

/// Fuzzing entry point: any bytes from a "robot" into a connected host end,
/// interleaved with time and requests; checks the host's invariants.
pub fn fuzz_host(data: &[u8]) {
    // Starts a little before the clock wraps, so every input crosses it.
    let mut now = Millis::from_ms(u32::MAX - 2_000);
    let mut link = HostLink::new(HostLinkConfig::default(), 7, now);
    let mut out = [0u8; MAX_FRAME_LEN];
    for piece in data.chunks(17) {
        let (head, bytes) = piece.split_at(1);
        now += head[0] as u32 * 3;
        link.push_bytes(now, bytes);
        if head[0] & 1 == 1 {
            let _ = link.send(HostMsg::Stop);
        }
        let mut frames = 0;
        while let Some(n) = link.poll_transmit(now, &mut out) {
            assert!(n <= MAX_FRAME_LEN);
            frames += 1;
            assert!(frames <= 64, "poll_transmit must run dry");
        }
        while link.poll_event().is_some() {}
        let t = link.poll_timeout(now);
        assert!(now.is_before(t), "timeout in the future");
        assert!(link.in_flight() as usize <= MAX_WINDOW);
    }
}

/// Replays the fuzz corpus (`fuzz/corpus/`) through the fuzz targets' checks.
#[cfg(test)]
mod corpus {
    use std::path::Path;

    /// Runs every input of `fuzz/corpus/{name}` through `check`; there must be at least `min`.
    fn replay(name: &str, min: usize, check: fn(&[u8])) {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fuzz/corpus")
            .join(name);
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).expect("corpus directory exists") {
            let path = entry.expect("readable entry").path();
            check(&std::fs::read(&path).expect("readable corpus file"));
            n += 1;
        }
        assert!(n >= min, "corpus {name} has only {n} inputs");
    }

    #[test]
    fn frame_decoder_corpus_replays_clean() {
        replay("frame_decoder", 5, super::fuzz_decode);
    }

    /// Seeds written at another protocol version would all stop at the
    /// version byte and test nothing beyond it: rerun
    /// `cargo run -p hilare-tests --example seed_corpus` after a bump.
    #[test]
    fn the_seeds_speak_this_protocol_version() {
        use crate::frame::FrameDecoder;
        use crate::messages::{HostPacket, RobotPacket};
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/frame_decoder");
        for seed in ["hello", "upload", "params", "shift_pose", "telemetry"] {
            let bytes = std::fs::read(dir.join(seed)).expect("the seed exists");
            let (mut host, mut robot) = (FrameDecoder::new(), FrameDecoder::new());
            let decoded = bytes.iter().any(|&b| {
                matches!(host.push::<HostPacket>(b), Some(Ok(_)))
                    | matches!(robot.push::<RobotPacket>(b), Some(Ok(_)))
            });
            assert!(
                decoded,
                "seed {seed} does not decode at this protocol version"
            );
        }
    }

    #[test]
    fn host_link_corpus_replays_clean() {
        replay("host_link", 3, super::fuzz_host);
    }
}
