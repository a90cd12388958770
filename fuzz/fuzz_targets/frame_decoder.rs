//! Any bytes into the frame decoder, as both ends read them: never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    hilare_protocol::fuzzing::fuzz_decode(data);
});
