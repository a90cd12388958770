//! Entry point for the fuzz target in `fuzz/` (feature `fuzzing`, which
//! `fuzz/Cargo.toml` turns on) and the corpus replay test below: not part
//! of the API.

use hilare_protocol::{Millis, RunState};

use crate::geometry::Geometry;
use crate::hal::ByteLink;
use crate::robot::Robot;

/// Steppers that do nothing: only the core's arithmetic matters here.
struct NoSteppers;

impl crate::hal::Steppers for NoSteppers {
    fn step(&mut self, _wheel: crate::hal::Wheel, _forward: bool) {}
}

/// A link that reads from a byte slice and counts what is written.
struct SliceLink<'a> {
    input: &'a [u8],
    written: usize,
}

impl ByteLink for SliceLink<'_> {
    fn read(&mut self, buf: &mut [u8]) -> usize {
        let n = buf.len().min(self.input.len());
        buf[..n].copy_from_slice(&self.input[..n]);
        self.input = &self.input[n..];
        n
    }

    fn write(&mut self, frame: &[u8]) -> bool {
        self.written += frame.len();
        true
    }
}

/// Fuzzing entry point: feeds `data` to a robot as host bytes, in pieces
/// separated by runs of time, and checks the robot's invariants. The first
/// byte of each piece says how long it is; the second how many ms pass after.
pub fn fuzz_robot(mut data: &[u8]) {
    let mut robot = Robot::<64>::new(Geometry::EPUCK, "fuzz", 1);
    let mut steppers = NoSteppers;
    // A few seconds before the clock wraps, so long inputs cross it.
    let mut now = Millis::from_ms(u32::MAX - 5_000);
    while let [len, wait, rest @ ..] = data {
        let n = (*len as usize).min(rest.len());
        let mut link = SliceLink {
            input: &rest[..n],
            written: 0,
        };
        robot.poll(now, &mut link);
        for _ in 0..*wait as u32 * 4 {
            now += 1;
            robot.tick(&mut steppers);
            robot.poll(now, &mut link);
        }
        let pose = robot.pose();
        assert!(
            pose.x_mm.is_finite() && pose.y_mm.is_finite() && pose.theta_rad.is_finite(),
            "{pose:?}"
        );
        assert!(robot.plan().len() <= 64);
        if matches!(robot.state(), RunState::Running | RunState::Paused) {
            assert!(robot.plan_info().is_some());
        }
        data = &rest[n..];
    }
}

/// Replays the fuzz corpus (`fuzz/corpus/robot_handler`) through the fuzz target's checks.
#[cfg(test)]
mod corpus {
    extern crate std;
    use std::path::Path;

    #[test]
    fn robot_handler_corpus_replays_clean() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/robot_handler");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).expect("corpus directory exists") {
            let path = entry.expect("readable entry").path();
            let data = std::fs::read(&path).expect("readable corpus file");
            super::fuzz_robot(&data);
            n += 1;
        }
        assert!(n >= 5, "corpus has only {n} inputs");
    }
}
