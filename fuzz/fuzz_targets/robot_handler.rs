//! Any bytes from the host into the robot core, interleaved with time: never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    hilare_firmware_link::fuzzing::fuzz_robot(data);
});
