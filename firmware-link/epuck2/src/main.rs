//! hilare's firmware for the e-puck2: the shared robot core on the STM32F407.
//!
//! Two interrupts do all the work and `main` only sets them up:
//! - SysTick, every 1 ms: steps the motors (Eq 25–30), then runs the link,
//!   the plan store and the controller ([`hilare_epuck2::Board::tick`]);
//! - USART3, at a higher priority: moves bytes between the UART to the ESP32
//!   (which carries the Bluetooth SPP link) and two lock-free queues.
//!
//! The body LED shows a connected host, the front LED a running plan
//! ([`hilare_epuck2::Board::status_leds`]). Pins and clocks, and where each
//! comes from, are in [`hilare_epuck2::pins`].

//!
//! The image's code is in `src/firmware.rs`, shared line for line with the
//! QEMU build (`src/bin/hilare_epuck2_qemu.rs`).
#![no_std]
#![no_main]

mod firmware;
