//! hilare's end-to-end tests, one binary: the real `hilare` binaries (serve,
//! emulate, upload, simulate, track), QEMU running the e-puck2 image, and the
//! daemon's link against the emulated robot. One binary rather than one per
//! file, so the suite links once and the test harness runs its threads (one
//! per core) across every file, not only within one. Run one file's tests with
//! `cargo test -p hilare-tests --test e2e stock_e2e::`.

mod cli_link;
mod device_e2e;
mod disk_full;
mod fleet_doors;
mod fleet_e2e;
mod link_e2e;
mod qemu_e2e;
mod runs_e2e;
mod serve_e2e;
mod serve_edges;
mod serve_startup;
mod simulate_cli;
mod stock_e2e;
mod track_e2e;
mod truth_e2e;
