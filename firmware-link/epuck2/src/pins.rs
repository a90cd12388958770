//! Pins, clocks and peripherals of the e-puck2's main processor (STM32F407VG).
//!
//! Sources, all in the e-puck2 stock firmware (`e-puck2/e-puck2_main-processor`):
//! - motor coil inputs: `ChibiOS_ext/os/hal/boards/epuck2/board.h`, `GPIOE_MOT_L_IN1`..`GPIOE_MOT_R_IN4`;
//! - UART to the ESP32 radio: `board.h` (`GPIOD_UART_TX` = PD8, `GPIOD_UART_RX` = PD9,
//!   alternate function 7) and `src/serial_comm.c` (`sdStart(&SD3, ..)` at 115200 baud, 8N1, no flow control);
//! - clocks: `board.h` (`STM32_HSECLK` 24 MHz, `STM32_HSE_BYPASS`: an external clock signal, not
//!   a crystal) and `src/mcuconf.h` (PLL M=24, N=336, P=2, Q=7: 168 MHz system clock, 48 MHz for
//!   the RNG; AHB 168 MHz, APB1 42 MHz, APB2 84 MHz);
//! - the UART pins have pull-ups (board.h `PIN_PUPDR_PULLUP(GPIOD_UART_RX)`), so the line idles
//!   high while the ESP32 is not driving it;
//! - memory: `stm32f407xG_no_bootloader.ld` (flash from 0x0800_0000, 128 KiB SRAM at 0x2000_0000,
//!   the last 128 KiB flash sector kept for the stock firmware's settings).

/// One stepper's four H-bridge inputs, as GPIOE pin numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct MotorPins {
    /// `IN1`..`IN4`, in the order of the phase table's columns.
    pub inputs: [u8; 4],
}

/// Left motor: `GPIOE_MOT_L_IN1` = PE9, `IN2` = PE8, `IN3` = PE11, `IN4` = PE10 (board.h).
pub(crate) const LEFT_MOTOR: MotorPins = MotorPins {
    inputs: [9, 8, 11, 10],
};

/// Right motor: `GPIOE_MOT_R_IN1` = PE13, `IN2` = PE12, `IN3` = PE14, `IN4` = PE15 (board.h).
pub(crate) const RIGHT_MOTOR: MotorPins = MotorPins {
    inputs: [13, 12, 14, 15],
};

/// Outputs the firmware does not use, held where the stock board set-up
/// leaves them (board.h `VAL_GPIOx_ODR`), instead of floating: IR emitter
/// pulses low, the four ring LEDs off (they light when low), the audio
/// amplifier off, SPI chip selects released.
#[cfg(test)]
pub(crate) const IDLE_OUTPUTS: [(char, u8, bool); 12] = [
    ('B', 12, false), // PULSE_0
    ('B', 14, false), // PULSE_1
    ('E', 2, false),  // PULSE_2
    ('E', 3, false),  // PULSE_3
    ('D', 5, true),   // LED1
    ('D', 6, true),   // LED3
    ('D', 10, true),  // LED5
    ('D', 11, true),  // LED7
    ('D', 7, false),  // AUDIO_PWR
    ('A', 15, true),  // SPI1_CS_ESP32
    ('B', 10, true),  // SPI1_CS_ENC_L
    ('D', 12, true),  // SPI1_CS_ENC_R
];

/// The radio link's baud rate (serial_comm.c).
pub const UART_BAUD: u32 = 115_200;

/// External clock frequency (board.h `STM32_HSECLK`).
pub const HSE_HZ: u32 = 24_000_000;

/// The 24 MHz clock comes in on OSC_IN from an oscillator: bypass the crystal
/// driver (board.h defines `STM32_HSE_BYPASS`).
pub const HSE_BYPASS: bool = true;

/// APB1 clock, which USART3 runs from (mcuconf.h `STM32_PPRE1_DIV4`).
pub const PCLK1_HZ: u32 = 42_000_000;

/// APB2 clock (mcuconf.h `STM32_PPRE2_DIV2`).
pub const PCLK2_HZ: u32 = 84_000_000;

/// System clock the stock firmware runs at, and so do we (mcuconf.h).
pub const SYSCLK_HZ: u32 = 168_000_000;

/// SysTick reload for the 1 ms step tick at [`SYSCLK_HZ`].
pub const SYSTICK_RELOAD: u32 = SYSCLK_HZ / 1000 - 1;

// SysTick's counter is 24 bits wide.
const _: () = assert!(SYSTICK_RELOAD < (1 << 24));

/// All eight motor pins of GPIOE as a mask.
pub(crate) const fn motor_pin_mask() -> u16 {
    let mut mask = 0u16;
    let mut i = 0;
    while i < 4 {
        mask |= 1 << LEFT_MOTOR.inputs[i];
        mask |= 1 << RIGHT_MOTOR.inputs[i];
        i += 1;
    }
    mask
}

/// The GPIOE `BSRR` word that switches every motor input off (coils unpowered).
pub const fn all_coils_off_bsrr() -> u32 {
    (motor_pin_mask() as u32) << 16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motor_pins_are_the_eight_distinct_pins_pe8_to_pe15() {
        assert_eq!(motor_pin_mask(), 0xFF00);
        assert_eq!(all_coils_off_bsrr(), 0xFF00_0000);
    }

    #[test]
    fn idle_outputs_never_touch_the_motor_uart_led_or_swd_pins() {
        let used = [
            ('B', 2),
            ('D', 14),
            ('D', 8),
            ('D', 9),
            ('A', 13),
            ('A', 14),
        ];
        for (port, pin, _) in IDLE_OUTPUTS {
            assert!(!used.contains(&(port, pin)), "P{port}{pin}");
            assert!(
                !(port == 'E' && motor_pin_mask() & (1 << pin) != 0),
                "PE{pin}"
            );
        }
    }

    #[test]
    fn systick_gives_one_millisecond() {
        assert_eq!((SYSTICK_RELOAD + 1) as u64 * 1000, SYSCLK_HZ as u64);
    }
}
