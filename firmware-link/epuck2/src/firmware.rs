use core::cell::RefCell;
use core::panic::PanicInfo;

use cortex_m::interrupt::{self as irq, Mutex};
use cortex_m::peripheral::scb::SystemHandler;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::NVIC;
use cortex_m_rt::{entry, exception, ExceptionFrame};
use heapless::spsc::{Consumer, Producer, Queue};
use stm32f4xx_hal::gpio::{Output, Pin};
#[cfg(not(feature = "qemu"))]
use stm32f4xx_hal::hal_02::blocking::rng::Read as _;
use stm32f4xx_hal::pac::{self, interrupt, Interrupt};
use stm32f4xx_hal::prelude::*;
#[cfg(not(feature = "qemu"))]
use stm32f4xx_hal::rcc::Config as ClockConfig;
use stm32f4xx_hal::serial::{self, Rx, Serial, Tx};
use stm32f4xx_hal::watchdog::IndependentWatchdog;

use hilare_epuck2::coils::CoilPort;
use hilare_epuck2::pins;
use hilare_epuck2::serial::{on_rx_byte, on_tx_empty, QueueLink, RX_QUEUE_LEN, TX_QUEUE_LEN};
use hilare_epuck2::{Board, StatusLeds};

/// Interrupt priorities (upper four bits count on the STM32F4; lower is more urgent).
const USART3_PRIORITY: u8 = 0x40;
const SYSTICK_PRIORITY: u8 = 0xC0;

/// The watchdog resets the robot if the 1 ms tick stops for this long.
const WATCHDOG_MS: u32 = 100;

/// Writes GPIOE's bit set/reset register.
struct MotorPort;

impl CoilPort for MotorPort {
    fn write_bsrr(&mut self, word: u32) {
        // SAFETY: BSRR is write-only and each write changes just the pins
        // whose bits are set, atomically; no other code drives PE8–PE15.
        unsafe { (*pac::GPIOE::ptr()).bsrr().write(|w| w.bits(word)) };
    }
}

/// What the 1 ms tick owns.
struct TickParts {
    link: QueueLink<'static>,
    watchdog: IndependentWatchdog,
    boot_id: u32,
    led_body: Pin<'B', 2, Output>,
    led_front: Pin<'D', 14, Output>,
    leds: StatusLeds,
}

/// What the UART interrupt owns.
struct UartParts {
    rx: Rx<pac::USART3>,
    tx: Tx<pac::USART3>,
    rx_in: Producer<'static, u8>,
    tx_out: Consumer<'static, u8>,
}

/// Handed from `main` to each interrupt once; after that each owns its part.
static TICK_PARTS: Mutex<RefCell<Option<TickParts>>> = Mutex::new(RefCell::new(None));
static UART_PARTS: Mutex<RefCell<Option<UartParts>>> = Mutex::new(RefCell::new(None));

#[entry]
fn main() -> ! {
    let dp = pac::Peripherals::take().expect("peripherals are taken once, here");
    let mut cp = cortex_m::Peripherals::take().expect("core peripherals are taken once, here");

    #[cfg(not(feature = "qemu"))]
    let mut rcc = start_clocks(dp.RCC);
    // QEMU's RCC reads 0, so the PLL would never report ready; its core clock
    // is 168 MHz regardless (SysTick's reload is the same), and its UART
    // ignores the baud rate, so the HAL's reset-default clock figures do.
    #[cfg(feature = "qemu")]
    let mut rcc = dp.RCC.constrain();

    // Motor inputs first, all low: no coil is powered until a step.
    let gpioe = dp.GPIOE.split(&mut rcc);
    let _ = (
        gpioe.pe8.into_push_pull_output_in_state(false.into()),
        gpioe.pe9.into_push_pull_output_in_state(false.into()),
        gpioe.pe10.into_push_pull_output_in_state(false.into()),
        gpioe.pe11.into_push_pull_output_in_state(false.into()),
        gpioe.pe12.into_push_pull_output_in_state(false.into()),
        gpioe.pe13.into_push_pull_output_in_state(false.into()),
        gpioe.pe14.into_push_pull_output_in_state(false.into()),
        gpioe.pe15.into_push_pull_output_in_state(false.into()),
    );
    MotorPort.write_bsrr(pins::all_coils_off_bsrr());

    // Everything else this firmware does not use is held where the stock
    // board set-up holds it (pins::IDLE_OUTPUTS), not left floating.
    let gpioa = dp.GPIOA.split(&mut rcc);
    let gpiob = dp.GPIOB.split(&mut rcc);
    let gpiod = dp.GPIOD.split(&mut rcc);
    let _ = (
        gpiob.pb12.into_push_pull_output_in_state(false.into()),
        gpiob.pb14.into_push_pull_output_in_state(false.into()),
        gpioe.pe2.into_push_pull_output_in_state(false.into()),
        gpioe.pe3.into_push_pull_output_in_state(false.into()),
        gpiod.pd5.into_push_pull_output_in_state(true.into()),
        gpiod.pd6.into_push_pull_output_in_state(true.into()),
        gpiod.pd10.into_push_pull_output_in_state(true.into()),
        gpiod.pd11.into_push_pull_output_in_state(true.into()),
        gpiod.pd7.into_push_pull_output_in_state(false.into()),
        gpioa.pa15.into_push_pull_output_in_state(true.into()),
        gpiob.pb10.into_push_pull_output_in_state(true.into()),
        gpiod.pd12.into_push_pull_output_in_state(true.into()),
    );
    let led_body = gpiob.pb2.into_push_pull_output_in_state(false.into());
    let led_front = gpiod.pd14.into_push_pull_output_in_state(false.into());

    // A new identity every boot, so the host tells a restart from a reconnect.
    #[cfg(not(feature = "qemu"))]
    let boot_id = {
        let mut rng = dp.RNG.constrain(&mut rcc);
        let mut id = [0u8; 4];
        rng.read(&mut id)
            .expect("the RNG runs from the 48 MHz PLL clock");
        u32::from_le_bytes(id)
    };
    #[cfg(feature = "qemu")]
    let boot_id = qemu_boot_id(&mut cp.SYST);

    let uart_tx = gpiod.pd8.into_alternate::<7>().internal_pull_up(true);
    let uart_rx = gpiod.pd9.into_alternate::<7>().internal_pull_up(true);
    let uart = Serial::new(
        dp.USART3,
        (uart_tx, uart_rx),
        serial::Config::default().baudrate(pins::UART_BAUD.bps()),
        &mut rcc,
    )
    .expect("115200 baud is reachable from the 42 MHz APB1 clock");
    let (tx, mut rx) = uart.split();
    rx.listen();

    let rx_queue: &'static mut Queue<u8, RX_QUEUE_LEN> =
        cortex_m::singleton!(: Queue<u8, RX_QUEUE_LEN> = Queue::new()).expect("made once");
    let tx_queue: &'static mut Queue<u8, TX_QUEUE_LEN> =
        cortex_m::singleton!(: Queue<u8, TX_QUEUE_LEN> = Queue::new()).expect("made once");
    let (rx_in, rx_out) = rx_queue.split();
    let (tx_in, tx_out) = tx_queue.split();

    let mut watchdog = IndependentWatchdog::new(dp.IWDG);
    watchdog.stop_on_debug(&dp.DBGMCU, true);
    watchdog.start(WATCHDOG_MS.millis());

    irq::free(|cs| {
        TICK_PARTS.borrow(cs).replace(Some(TickParts {
            link: QueueLink::new(rx_out, tx_in),
            watchdog,
            boot_id,
            led_body,
            led_front,
            leds: StatusLeds::default(),
        }));
        UART_PARTS.borrow(cs).replace(Some(UartParts {
            rx,
            tx,
            rx_in,
            tx_out,
        }));
    });

    // SAFETY: priorities are set before either interrupt can run, and
    // unmasking USART3 only lets its handler run, which takes its parts above.
    unsafe {
        cp.NVIC.set_priority(Interrupt::USART3, USART3_PRIORITY);
        cp.SCB
            .set_priority(SystemHandler::SysTick, SYSTICK_PRIORITY);
        NVIC::unmask(Interrupt::USART3);
    }
    let mut syst = cp.SYST;
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(systick_reload());
    syst.clear_current();
    syst.enable_interrupt();
    syst.enable_counter();

    loop {
        cortex_m::asm::wfi();
    }
}

#[exception]
fn SysTick() {
    // A const-built static: the 70 KB board never touches the stack.
    static mut BOARD: Board = Board::new();
    static mut PARTS: Option<TickParts> = None;

    if PARTS.is_none() {
        *PARTS = irq::free(|cs| TICK_PARTS.borrow(cs).take());
        if let Some(parts) = PARTS.as_ref() {
            BOARD.set_boot_id(parts.boot_id);
        }
    }
    let Some(parts) = PARTS.as_mut() else {
        return;
    };
    BOARD.tick(&mut MotorPort, &mut parts.link);
    #[cfg(feature = "qemu")]
    publish_clock();
    let leds = BOARD.status_leds();
    if leds != parts.leds {
        parts.led_body.set_state(leds.body.into());
        parts.led_front.set_state(leds.front.into());
        parts.leds = leds;
    }
    if parts.link.has_pending_tx() {
        // The UART handler starts sending; pending it is one atomic store.
        NVIC::pend(Interrupt::USART3);
    }
    parts.watchdog.feed();
}

#[interrupt]
fn USART3() {
    static mut PARTS: Option<UartParts> = None;

    if PARTS.is_none() {
        *PARTS = irq::free(|cs| UART_PARTS.borrow(cs).take());
    }
    let Some(parts) = PARTS.as_mut() else {
        return;
    };
    loop {
        match parts.rx.read() {
            // A full queue loses the byte: that frame fails its CRC and the
            // link sends it again.
            Ok(byte) => {
                let _ = on_rx_byte(&mut parts.rx_in, byte);
            }
            // Overrun, framing or noise: the read cleared it and the frame is
            // lost the same way.
            Err(nb::Error::Other(_)) => {}
            Err(nb::Error::WouldBlock) => break,
        }
    }
    while parts.tx.is_tx_empty() {
        match on_tx_empty(&mut parts.tx_out) {
            Some(byte) => {
                let _ = parts.tx.write(byte);
            }
            None => {
                parts.tx.unlisten();
                return;
            }
        }
    }
    parts.tx.listen();
}

/// The clock tree of the e-puck2: 168 MHz from the PLL on its 24 MHz HSE.
#[cfg(not(feature = "qemu"))]
fn start_clocks(rcc: pac::RCC) -> stm32f4xx_hal::rcc::Rcc {
    let mut clocks = ClockConfig::hse(pins::HSE_HZ.Hz())
        .sysclk(pins::SYSCLK_HZ.Hz())
        .hclk(pins::SYSCLK_HZ.Hz())
        .pclk1(pins::PCLK1_HZ.Hz())
        .pclk2(pins::PCLK2_HZ.Hz())
        .require_pll48clk();
    if pins::HSE_BYPASS {
        // Without this the HSE waits for a crystal that is not there, forever.
        clocks = clocks.bypass_hse_oscillator();
    }
    let rcc = rcc.freeze(clocks);
    assert_eq!(rcc.clocks.sysclk().raw(), pins::SYSCLK_HZ);
    assert_eq!(rcc.clocks.pclk1().raw(), pins::PCLK1_HZ);
    rcc
}

/// SysTick's reload for the 1 ms tick: one millisecond of the core clock.
#[cfg(not(feature = "qemu"))]
fn systick_reload() -> u32 {
    pins::SYSTICK_RELOAD
}

/// In QEMU, the tick every `1/scale` ms of QEMU's clock, for the time scale
/// the host left at `TIME_SCALE_ADDR` (0, none: real time); see `qemu.rs`.
#[cfg(feature = "qemu")]
fn systick_reload() -> u32 {
    // SAFETY: an aligned word of QEMU's SRAM that memory-netduino.x keeps
    // out of every region, so nothing in the image aliases it. Volatile:
    // only QEMU's loader writes it, before the first instruction.
    let scale = unsafe {
        core::ptr::read_volatile(hilare_epuck2::qemu::TIME_SCALE_ADDR as usize as *const u32)
    };
    hilare_epuck2::qemu::systick_reload(scale)
}

/// In QEMU, the ticks since boot where the host reads them (`qemu.rs`).
#[cfg(feature = "qemu")]
fn publish_clock() {
    static mut TICKS: u32 = 0;
    // SAFETY: only this handler, which never preempts itself, touches TICKS
    // and the word, which memory-netduino.x keeps out of every region.
    unsafe {
        let ticks = core::ptr::addr_of_mut!(TICKS);
        ticks.write(ticks.read().wrapping_add(1));
        core::ptr::write_volatile(
            hilare_epuck2::qemu::CLOCK_ADDR as usize as *mut u32,
            ticks.read(),
        );
    }
}

/// Boots counted since QEMU started, kept where the start-up code does not
/// zero it: QEMU keeps RAM across a `SYSRESETREQ` and the section is NOLOAD,
/// so neither the reset nor the reloaded image clears it.
#[cfg(feature = "qemu")]
#[link_section = ".uninit.BOOT_COUNT"]
static mut BOOT_COUNT: core::mem::MaybeUninit<u32> = core::mem::MaybeUninit::uninit();

/// A boot id without QEMU's RNG, which never sets DRDY.
///
/// Two parts, because each fails where the other holds: the reset counter
/// makes every reset within one QEMU process a different id (it goes through
/// a bijection, so distinct counts never collide), but starts at 0 in every
/// new process; the SysTick count after start-up is host timing noise (QEMU
/// runs SysTick from the host clock without `-icount`, so how often a loop
/// runs in 10 ms of it, and where the count stands when it ends, depend on the
/// host's scheduling), so it tells QEMU processes apart: three QEMU runs of
/// three boots each gave nine different ids. Not a security feature, just
/// what the host needs: a number that changes on each boot.
#[cfg(feature = "qemu")]
fn qemu_boot_id(syst: &mut cortex_m::peripheral::SYST) -> u32 {
    // SAFETY: read and written once, here, before any interrupt is enabled.
    // Volatile, because the compiler must not assume what a NOLOAD word holds:
    // it is real RAM, whatever the last boot (or power-on) left there.
    let count = unsafe {
        let slot = core::ptr::addr_of_mut!(BOOT_COUNT).cast::<u32>();
        let next = slot.read_volatile().wrapping_add(1);
        slot.write_volatile(next);
        next
    };
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(0x00FF_FFFF);
    syst.clear_current();
    syst.enable_counter();
    // 10 ms of the 168 MHz count: long enough for the host's scheduling to
    // change how many times the loop runs (0.6 ms was seen to repeat).
    let mut spin = 0u32;
    // Cleared, the count reads 0 until the next clock loads the reload value.
    while cortex_m::peripheral::SYST::get_current() == 0 {}
    while cortex_m::peripheral::SYST::get_current() > 0x00FF_FFFF - 1_680_000 {
        spin = spin.wrapping_add(1);
    }
    let noise = cortex_m::peripheral::SYST::get_current() ^ spin.rotate_left(16);
    syst.disable_counter();
    mix(count) ^ noise
}

/// A bijection on u32 that spreads every input bit over the output
/// (the finaliser of MurmurHash3).
#[cfg(feature = "qemu")]
fn mix(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x85eb_ca6b);
    x ^= x >> 13;
    x = x.wrapping_mul(0xc2b2_ae35);
    x ^ (x >> 16)
}

/// Every coil off, then a reset: a robot that stops stops with its motors
/// unpowered, and comes back with a new boot id the host notices.
fn stop_and_reset() -> ! {
    irq::disable();
    MotorPort.write_bsrr(pins::all_coils_off_bsrr());
    cortex_m::peripheral::SCB::sys_reset()
}

#[panic_handler]
fn panic(_info: &PanicInfo) -> ! {
    stop_and_reset()
}

#[exception]
unsafe fn HardFault(_frame: &ExceptionFrame) -> ! {
    stop_and_reset()
}
