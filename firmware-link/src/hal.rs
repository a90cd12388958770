//! The hardware the core needs, as small traits.

/// One of the two driven wheels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wheel {
    /// Left wheel (the paper's wheel 2).
    Left,
    /// Right wheel (the paper's wheel 1).
    Right,
}

/// Two stepper motors with a direction each.
pub trait Steppers {
    /// Moves `wheel` by one step; `forward` is the direction that drives the robot ahead.
    fn step(&mut self, wheel: Wheel, forward: bool);
}

/// A byte stream to the host (UART, Bluetooth SPP, a pty in the emulator).
pub trait ByteLink {
    /// Reads the bytes available now into `buf` without blocking; returns how many.
    fn read(&mut self, buf: &mut [u8]) -> usize;
    /// Queues one whole frame; returns false if it was dropped for lack of room.
    fn write(&mut self, frame: &[u8]) -> bool;
}
