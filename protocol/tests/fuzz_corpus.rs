//! Replays the fuzz corpus (`fuzz/corpus/frame_decoder`) through the fuzz target's checks.

use std::path::Path;

#[test]
fn frame_decoder_corpus_replays_clean() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/frame_decoder");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("corpus directory exists") {
        let path = entry.expect("readable entry").path();
        let data = std::fs::read(&path).expect("readable corpus file");
        hilare_protocol::fuzzing::fuzz_decode(&data);
        n += 1;
    }
    assert!(n >= 5, "corpus has only {n} inputs");
}

#[test]
fn host_link_corpus_replays_clean() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/host_link");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("corpus directory exists") {
        let path = entry.expect("readable entry").path();
        let data = std::fs::read(&path).expect("readable corpus file");
        hilare_protocol::fuzzing::fuzz_host(&data);
        n += 1;
    }
    assert!(n >= 3, "corpus has only {n} inputs");
}
