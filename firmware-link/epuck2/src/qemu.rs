//! The QEMU image's time scale: its 1 ms tick every `1/scale` ms of QEMU's clock.
//!
//! Tests run the image (`hilare-epuck2-qemu`, feature `qemu`) faster than real
//! time, as they run the emulated robots and the daemon's links
//! (`hilare serve --time-scale N`). Without `-icount`, QEMU's SysTick counts the
//! host's clock at the 168 MHz core clock, so a reload `scale` times shorter
//! makes every tick, and with it everything the firmware times (steps,
//! controller, telemetry, link timers, the link-loss stop), `scale` times
//! faster, and the same in robot milliseconds. The image reads the scale at
//! boot from a word of SRAM that no section uses ([`TIME_SCALE_ADDR`], kept out
//! of every region by `memory-netduino.x`), where QEMU's generic loader writes
//! it before the first instruction and again at every system reset:
//!
//! ```text
//! qemu-system-arm -M netduinoplus2 ... -device loader,addr=0x2002fff0,data=5,data-len=4
//! ```
//!
//! The image writes its tick count to the next word ([`CLOCK_ADDR`]), so that
//! a test can wait for robot time to pass while no daemon speaks to it.
//!
//! Without the loader the word is 0 (QEMU's RAM starts zeroed and the firmware
//! never writes it): real time. The image for the e-puck2 (feature `board`)
//! has no time scale; its tick is [`SYSTICK_RELOAD`].

use crate::pins::{SYSCLK_HZ, SYSTICK_RELOAD};

/// Where the QEMU image reads its time scale: the first word of the 16 bytes
/// at the top of QEMU's 192 KiB of SRAM that `memory-netduino.x` keeps out of
/// every region.
pub const TIME_SCALE_ADDR: u32 = 0x2002_FFF0;

/// Where the QEMU image keeps its clock, the ticks since boot (robot
/// milliseconds, wrapping), for a host that has no link to it to read through
/// QEMU's monitor (`xp /1wx 0x2002fff4`): the second word of the same 16 bytes.
pub const CLOCK_ADDR: u32 = TIME_SCALE_ADDR + 4;

/// The largest time scale the image takes: its tick then comes every 200 µs,
/// which holds the slowest tick measured (22,463 instructions, 134 µs at
/// 168 MHz, `docs/benchmarks.md`); at 8 or more (125 µs) it would not.
pub const MAX_TIME_SCALE: u32 = 5;

/// SysTick's reload for a tick every `1/scale` ms, from the word at
/// [`TIME_SCALE_ADDR`]: 0 (none written) and anything above
/// [`MAX_TIME_SCALE`] are real time, [`SYSTICK_RELOAD`], as the daemon takes
/// a nonsense time scale for real time.
pub const fn systick_reload(scale: u32) -> u32 {
    if scale == 0 || scale > MAX_TIME_SCALE {
        SYSTICK_RELOAD
    } else {
        SYSCLK_HZ / 1000 / scale - 1
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::format;

    use super::*;

    #[test]
    fn scale_one_and_no_scale_are_the_robots_millisecond() {
        assert_eq!(systick_reload(0), SYSTICK_RELOAD);
        assert_eq!(systick_reload(1), SYSTICK_RELOAD);
        assert_eq!(systick_reload(MAX_TIME_SCALE + 1), SYSTICK_RELOAD);
        assert_eq!(systick_reload(u32::MAX), SYSTICK_RELOAD);
    }

    #[test]
    fn a_scale_divides_the_tick() {
        // 168,000 core clocks a millisecond; at 5 times, 33,600 a tick.
        assert_eq!(systick_reload(5), 33_599);
        for scale in 1..=MAX_TIME_SCALE {
            let period = (systick_reload(scale) + 1) as f64;
            let want = SYSCLK_HZ as f64 / 1000.0 / scale as f64;
            assert!((period - want).abs() <= 1.0, "scale {scale}: {period}");
        }
    }

    #[test]
    fn the_memory_layout_keeps_the_scale_word_out_of_every_region() {
        // The reserved region is where the loader writes, and RAM ends below it.
        let layout = include_str!("../memory-netduino.x");
        let line = |name: &str| {
            layout
                .lines()
                .find(|l| l.trim_start().starts_with(name))
                .unwrap_or_else(|| panic!("{name} in memory-netduino.x"))
        };
        let reserved = line("HOST_WORDS");
        assert!(
            reserved.contains(&format!("ORIGIN = 0x{TIME_SCALE_ADDR:08X}")),
            "{reserved}"
        );
        assert!(reserved.contains("LENGTH = 16"), "{reserved}");
        let ram = line("RAM");
        assert!(ram.contains("ORIGIN = 0x20010000"), "{ram}");
        assert!(ram.contains("LENGTH = 128K - 16"), "{ram}");
        // 0x20010000 + 128 KiB - 16 is the reserved region's start.
        assert_eq!(0x2001_0000 + 128 * 1024 - 16, TIME_SCALE_ADDR);
    }
}
