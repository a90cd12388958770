//! Replays the fuzz corpus (`fuzz/corpus/robot_handler`) through the fuzz target's checks.

use std::path::Path;

#[test]
fn robot_handler_corpus_replays_clean() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/robot_handler");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("corpus directory exists") {
        let path = entry.expect("readable entry").path();
        let data = std::fs::read(&path).expect("readable corpus file");
        hilare_firmware_link::fuzzing::fuzz_robot(&data);
        n += 1;
    }
    assert!(n >= 5, "corpus has only {n} inputs");
}
