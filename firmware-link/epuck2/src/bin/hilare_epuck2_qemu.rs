//! The e-puck2 image for QEMU's STM32F405 board (`-M netduinoplus2`).
//!
//! The same code as the real image (`src/firmware.rs`), built with the `qemu`
//! feature, which changes only what QEMU does not model: the stack leaves the
//! core-coupled RAM QEMU lacks (`memory-netduino.x`), the clock tree is not
//! started (QEMU's RCC never reports a ready oscillator or PLL), and the boot id
//! comes from a reset counter and SysTick timing instead of the RNG, which never
//! has a number ready. How to run it is in `docs/robots.md`.
#![no_std]
#![no_main]

#[path = "../firmware.rs"]
mod firmware;
