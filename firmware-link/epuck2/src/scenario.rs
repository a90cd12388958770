//! A scripted session against the board, for measuring its 1 ms tick.
//!
//! A host end (the daemon's link state machine, which is `no_std` too) and
//! the [`Board`] are joined by the UART queues and an ideal 115200 baud wire.
//! The script connects, uploads a plan of the largest size, starts it and
//! lets it run. Every tick is timed with a stopwatch the caller supplies:
//! SysTick counts under QEMU, nothing at all in host tests.

use heapless::spsc::{Consumer, Producer, Queue};
use hilare_firmware_link::protocol::link::host::{HostLink, HostLinkConfig};
use hilare_firmware_link::protocol::link::upload::{UploadOutcome, Uploader};
use hilare_firmware_link::protocol::{Millis, RunState, Waypoint, MAX_FRAME_LEN};

use crate::board::Board;
use crate::coils::CoilPort;
use crate::serial::{on_rx_byte, on_tx_empty, QueueLink, RX_QUEUE_LEN, TX_QUEUE_LEN};

/// Bytes a 115200 baud 8N1 line carries per millisecond, rounded down.
pub(crate) const BYTES_PER_MS: usize = 11;

/// Timings of the ticks of one phase, in the stopwatch's units.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickStats {
    /// Ticks timed.
    pub ticks: u32,
    /// Sum of their durations.
    pub total: u64,
    /// Longest tick.
    pub max: u32,
    /// Board time of the longest tick, in ms.
    pub max_at_ms: u32,
}

impl TickStats {
    fn add(&mut self, d: u32, at_ms: u32) {
        self.ticks += 1;
        self.total += d as u64;
        if d > self.max {
            self.max = d;
            self.max_at_ms = at_ms;
        }
    }

    /// Mean tick duration.
    pub fn mean(&self) -> f64 {
        if self.ticks == 0 {
            0.0
        } else {
            self.total as f64 / self.ticks as f64
        }
    }
}

/// What the script saw.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScenarioReport {
    /// Until the hello was answered.
    pub connect: TickStats,
    /// From the first plan frame to the commit's answer.
    pub upload: TickStats,
    /// While the plan runs.
    pub run: TickStats,
    /// Whether the upload was committed.
    pub uploaded: bool,
    /// Whether the robot was running at the end.
    pub running: bool,
    /// Milliseconds the upload took.
    pub upload_ms: u32,
    /// Frames towards the robot that were dropped.
    pub frames_lost: u32,
}

struct NoCoils;

impl CoilPort for NoCoils {
    fn write_bsrr(&mut self, _word: u32) {}
}

/// The two queues between the UART and the board.
pub struct Queues {
    rx: Queue<u8, RX_QUEUE_LEN>,
    tx: Queue<u8, TX_QUEUE_LEN>,
}

impl Queues {
    /// Empty queues, usable in a `static`.
    pub const fn new() -> Self {
        Self {
            rx: Queue::new(),
            tx: Queue::new(),
        }
    }
}

impl Default for Queues {
    fn default() -> Self {
        Self::new()
    }
}

/// The daemon's link end joined to a board by the UART queues and an ideal
/// 115200 baud wire: each millisecond, host frames go onto the wire and
/// [`BYTES_PER_MS`] bytes cross each way around one board tick.
pub(crate) struct Wire<'q> {
    /// The host end, as the daemon drives it.
    pub host: HostLink,
    uplink: heapless::Deque<u8, 1024>,
    link: QueueLink<'q>,
    rx_in: Producer<'q, u8>,
    tx_out: Consumer<'q, u8>,
    drop_every: u32,
    frames: u32,
    /// Frames towards the robot dropped so far.
    pub frames_lost: u32,
    /// Bytes that found the board's receive queue full.
    pub rx_overflows: u32,
}

impl<'q> Wire<'q> {
    /// A wire over `queues` that loses every `drop_every`-th frame towards the robot (0: none).
    pub(crate) fn new(queues: &'q mut Queues, drop_every: u32) -> Self {
        let (rx_in, rx_out) = queues.rx.split();
        let (tx_in, tx_out) = queues.tx.split();
        Self {
            host: HostLink::new(HostLinkConfig::default(), 0x7e57, Millis::ZERO),
            uplink: heapless::Deque::new(),
            link: QueueLink::new(rx_out, tx_in),
            rx_in,
            tx_out,
            drop_every,
            frames: 0,
            frames_lost: 0,
            rx_overflows: 0,
        }
    }

    /// One millisecond with `board` driving `port`; `time` runs the board's
    /// tick and says how long it took. The host's events wait in `host`.
    pub(crate) fn step<P: CoilPort>(
        &mut self,
        board: &mut Board,
        port: &mut P,
        time: &mut dyn FnMut(&mut dyn FnMut()) -> u32,
    ) -> u32 {
        let now = board.now() + 1;
        let mut frame = [0u8; MAX_FRAME_LEN];
        while self.uplink.capacity() - self.uplink.len() >= MAX_FRAME_LEN {
            let Some(n) = self.host.poll_transmit(now, &mut frame) else {
                break;
            };
            self.frames += 1;
            if self.drop_every > 0 && self.frames % self.drop_every == 0 {
                self.frames_lost += 1;
                continue;
            }
            for &b in &frame[..n] {
                let _ = self.uplink.push_back(b);
            }
        }
        for _ in 0..BYTES_PER_MS {
            match self.uplink.pop_front() {
                Some(b) => {
                    if !on_rx_byte(&mut self.rx_in, b) {
                        self.rx_overflows += 1;
                    }
                }
                None => break,
            }
        }
        let link = &mut self.link;
        let d = time(&mut || board.tick(port, link));
        let mut down = [0u8; BYTES_PER_MS];
        let mut n = 0;
        while n < BYTES_PER_MS {
            match on_tx_empty(&mut self.tx_out) {
                Some(b) => {
                    down[n] = b;
                    n += 1;
                }
                None => break,
            }
        }
        self.host.push_bytes(now, &down[..n]);
        d
    }
}

/// Runs the script: connect, upload `plan` and start it, run `run_ms`.
///
/// Every `drop_every`-th frame towards the robot is lost (0: none), so that
/// chunks arrive out of order and the plan store catches up after each gap.
/// `time` runs the closure it is given (one board tick) and returns how long
/// it took.
pub fn run(
    board: &mut Board,
    queues: &mut Queues,
    plan: &[Waypoint],
    run_ms: u32,
    drop_every: u32,
    mut time: impl FnMut(&mut dyn FnMut()) -> u32,
) -> ScenarioReport {
    let mut wire = Wire::new(queues, drop_every);
    let mut report = ScenarioReport::default();
    let mut up: Option<Uploader<&[Waypoint]>> = None;
    let mut upload_start_ms = 0;
    let mut run_left_ms = run_ms;
    // Bounded: the script never runs more than a few minutes of board time.
    for _ in 0..(120_000 + run_ms) {
        if let Some(u) = up.as_mut() {
            u.poll(&mut wire.host);
        }
        let d = wire.step(board, &mut NoCoils, &mut time);
        let at = board.now().as_ms();
        while let Some(ev) = wire.host.poll_event() {
            if let Some(u) = up.as_mut() {
                u.on_event(&ev, &mut wire.host);
            }
        }
        match (&up, report.uploaded) {
            (None, _) => {
                report.connect.add(d, at);
                if wire.host.is_up() {
                    up = Some(Uploader::new(plan, 0x4096, true));
                    upload_start_ms = at;
                }
            }
            (Some(u), false) => {
                report.upload.add(d, at);
                match u.result() {
                    Some(Ok(UploadOutcome::Committed(_))) => {
                        report.uploaded = true;
                        report.upload_ms = at.wrapping_sub(upload_start_ms);
                    }
                    Some(_) => break,
                    None => {}
                }
            }
            (Some(_), true) => {
                report.run.add(d, at);
                run_left_ms -= 1;
                if run_left_ms == 0 {
                    break;
                }
            }
        }
    }
    report.frames_lost = wire.frames_lost;
    report.running = board.robot().state() == RunState::Running;
    report
}

/// A plan of `N` waypoints 10 mm apart: back and forth in 400 mm rows, 50 mm apart.
pub fn lawnmower<const N: usize>() -> [Waypoint; N] {
    let mut w = [Waypoint::new(0.0, 0.0); N];
    let per_row = 40;
    for (i, p) in w.iter_mut().enumerate() {
        let row = i / per_row;
        let k = (i % per_row + 1) as f32 * 10.0;
        let x = if row % 2 == 0 { k } else { 410.0 - k };
        *p = Waypoint::new(x, row as f32 * 50.0);
    }
    w
}

#[cfg(test)]
mod tests {
    extern crate std;
    use std::boxed::Box;

    use super::*;
    use crate::board::PLAN_CAPACITY;

    #[test]
    fn the_script_uploads_the_largest_plan_and_runs_it() {
        let mut board = Box::new(Board::new());
        let mut queues = Box::new(Queues::new());
        let plan: Box<[Waypoint; PLAN_CAPACITY]> = Box::new(lawnmower());
        let r = run(&mut board, &mut queues, &plan[..], 3000, 0, |tick| {
            tick();
            1
        });
        assert_eq!(r.frames_lost, 0);
        assert!(r.uploaded, "{r:?}");
        assert!(r.running, "{r:?}");
        assert_eq!(r.run.ticks, 3000);
        // 4096 waypoints are about 33 kB of frames: three seconds at 11 kB/s.
        assert!((2500..6000).contains(&r.upload_ms), "{r:?}");
        assert!(
            board.robot().pose().x_mm > 50.0,
            "it drove along the first row"
        );
    }

    #[test]
    fn the_script_survives_lost_frames() {
        let mut board = Box::new(Board::new());
        let mut queues = Box::new(Queues::new());
        let plan: Box<[Waypoint; PLAN_CAPACITY]> = Box::new(lawnmower());
        let r = run(&mut board, &mut queues, &plan[..], 100, 20, |tick| {
            tick();
            1
        });
        assert!(r.frames_lost > 10, "{r:?}");
        assert!(r.uploaded && r.running, "{r:?}");
        assert_eq!(board.robot().plan(), &plan[..]);
    }
}
