//! Gives the firmware binary its memory layout and cortex-m-rt's linker script.

use std::{env, fs, path::PathBuf};

fn main() {
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=memory-qemu.x");
    println!("cargo:rerun-if-changed=memory-netduino.x");
    let bare_metal = env::var("CARGO_CFG_TARGET_OS").is_ok_and(|os| os == "none");
    let board = env::var_os("CARGO_FEATURE_BOARD").is_some();
    let netduino = env::var_os("CARGO_FEATURE_QEMU").is_some();
    let bench = env::var_os("CARGO_FEATURE_QEMU_BENCH").is_some();
    let layouts = [
        (board, "memory.x"),
        (netduino, "memory-netduino.x"),
        (bench, "memory-qemu.x"),
    ];
    let mut chosen = layouts.iter().filter(|(on, _)| *on).map(|(_, file)| *file);
    let (true, Some(layout)) = (bare_metal, chosen.next()) else {
        // Host builds are the library and its tests; nothing to link.
        return;
    };
    assert!(
        chosen.next().is_none(),
        "features `board` (the e-puck2), `qemu` (QEMU's netduinoplus2) and `qemu-bench` (QEMU's mps2-an386) lay out memory differently; build one at a time"
    );
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    fs::copy(layout, out.join("memory.x")).expect("the memory layout is next to build.rs");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rustc-link-arg-bins=--nmagic");
    println!("cargo:rustc-link-arg-bins=-Tlink.x");
}
