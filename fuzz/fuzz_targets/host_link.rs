//! Any bytes from a robot into the daemon's link end, with time and requests: never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    hilare_protocol::fuzzing::fuzz_host(data);
});
