//! Byte queues between the UART interrupt and the robot core.
//!
//! The USART3 interrupt moves single bytes: each received byte goes into the
//! receive queue, and while the transmit queue has bytes it feeds the data
//! register. The robot core runs in the 1 ms tick and sees the two queues as a
//! [`ByteLink`]. Both queues are single-producer single-consumer rings, so the
//! two interrupts share them without locks.

use heapless::spsc::{Consumer, Producer};
use hilare_firmware_link::hal::ByteLink;

/// Bytes the receive queue holds: at 115200 baud 11.5 bytes arrive per
/// millisecond, so this covers the tick being late by 40 ms.
pub const RX_QUEUE_LEN: usize = 512;

/// Bytes the transmit queue holds: several whole frames.
pub const TX_QUEUE_LEN: usize = 1024;

/// The robot core's end of the two queues.
pub struct QueueLink<'a> {
    rx: Consumer<'a, u8>,
    tx: Producer<'a, u8>,
    dropped_frames: u32,
}

impl<'a> QueueLink<'a> {
    /// Joins the consumer of received bytes and the producer of bytes to send.
    pub fn new(rx: Consumer<'a, u8>, tx: Producer<'a, u8>) -> Self {
        Self {
            rx,
            tx,
            dropped_frames: 0,
        }
    }

    /// Whether bytes wait to be sent, so the UART's transmit interrupt must be on.
    pub fn has_pending_tx(&self) -> bool {
        !self.tx.is_empty()
    }

    /// Frames refused because the transmit queue had no room for all of them.
    #[cfg(test)]
    pub(crate) fn dropped_frames(&self) -> u32 {
        self.dropped_frames
    }
}

impl ByteLink for QueueLink<'_> {
    fn read(&mut self, buf: &mut [u8]) -> usize {
        let mut n = 0;
        while n < buf.len() {
            match self.rx.dequeue() {
                Some(b) => {
                    buf[n] = b;
                    n += 1;
                }
                None => break,
            }
        }
        n
    }

    fn write(&mut self, frame: &[u8]) -> bool {
        // A frame is queued whole or not at all: half a frame on the wire is a
        // CRC error for the host, while a missing one is a clean loss that the
        // link's retransmission repairs.
        if self.tx.capacity() - self.tx.len() < frame.len() {
            self.dropped_frames = self.dropped_frames.wrapping_add(1);
            return false;
        }
        for &b in frame {
            // Room was checked above and only this end adds bytes.
            let _ = self.tx.enqueue(b);
        }
        true
    }
}

/// What the UART interrupt does with one received byte.
///
/// Returns false when the receive queue was full and the byte was lost; the
/// frame it belonged to then fails its CRC and is sent again.
pub fn on_rx_byte(rx: &mut Producer<'_, u8>, byte: u8) -> bool {
    rx.enqueue(byte).is_ok()
}

/// What the UART interrupt does when the data register is empty: the next
/// byte to write, or `None` to switch the transmit interrupt off.
pub fn on_tx_empty(tx: &mut Consumer<'_, u8>) -> Option<u8> {
    tx.dequeue()
}

#[cfg(test)]
mod tests {
    use heapless::spsc::Queue;

    use super::*;

    #[test]
    fn frames_are_queued_whole_or_refused() {
        let mut rxq: Queue<u8, 16> = Queue::new();
        let mut txq: Queue<u8, 16> = Queue::new();
        let (_rx_p, rx_c) = rxq.split();
        let (tx_p, mut tx_c) = txq.split();
        let mut link = QueueLink::new(rx_c, tx_p);
        assert!(link.write(&[1; 10]));
        assert!(!link.write(&[2; 10]), "only 5 bytes are free");
        assert_eq!(link.dropped_frames(), 1);
        assert!(link.write(&[3; 5]));
        let mut out = std::vec::Vec::new();
        while let Some(b) = on_tx_empty(&mut tx_c) {
            out.push(b);
        }
        assert_eq!(out.len(), 15);
        assert!(out[..10].iter().all(|b| *b == 1) && out[10..].iter().all(|b| *b == 3));
        assert!(!link.has_pending_tx());
    }

    #[test]
    fn received_bytes_come_out_in_order_and_overflow_is_reported() {
        let mut rxq: Queue<u8, 8> = Queue::new();
        let mut txq: Queue<u8, 8> = Queue::new();
        let (mut rx_p, rx_c) = rxq.split();
        let (tx_p, _tx_c) = txq.split();
        let mut link = QueueLink::new(rx_c, tx_p);
        for b in 0..7 {
            assert!(on_rx_byte(&mut rx_p, b));
        }
        assert!(
            !on_rx_byte(&mut rx_p, 99),
            "the eighth byte finds the queue full"
        );
        let mut buf = [0u8; 4];
        assert_eq!(link.read(&mut buf), 4);
        assert_eq!(buf, [0, 1, 2, 3]);
        assert_eq!(link.read(&mut buf), 3);
        assert_eq!(&buf[..3], &[4, 5, 6]);
        assert_eq!(link.read(&mut buf), 0);
    }

    extern crate std;
}
