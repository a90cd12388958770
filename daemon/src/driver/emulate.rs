//! `hilare emulate`: the emulated robot behind a pseudo-terminal, in real time.
//!
//! The robot core of `hilare-firmware-link` runs in virtual time that follows
//! the wall clock (times `time_scale`, which tests raise to run faster than
//! real time), slipping behind it rather than leaping when starved; the bytes between it and the pty pass
//! through two emulated radios, one each way, so the serial side sees what a
//! Bluetooth link would give it: baud-rate pacing, latency, lost frames and
//! flipped bits.

use std::fs::File;
use std::io::{self, Read, Write};
use std::os::fd::{AsFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Mutex};
use std::time::Duration;

use hilare_firmware_link::sim::radio::{Radio, RadioConfig, RadioStats};
use hilare_firmware_link::sim::{SimConfig, SimRobot};
use hilare_protocol::Pose;
use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::sys::termios;

/// How the emulated robot and its link behave.
#[derive(Clone, Debug, PartialEq)]
pub struct EmulatorConfig {
    /// Serial speed of the emulated link.
    pub baud: u32,
    /// One-way latency.
    pub latency_ms: u32,
    /// Probability a frame is lost, each way.
    pub loss: f64,
    /// Probability a byte has a bit flipped, each way.
    pub corrupt: f64,
    /// Seed of the radios.
    pub seed: u64,
    /// Robot start pose.
    pub start: Pose,
    /// Virtual seconds per wall second.
    pub time_scale: f64,
    /// Which firmware the emulated robot runs.
    pub protocol: RobotProtocol,
    /// Stock robots only: probability that a byte is lost, each way.
    pub byte_loss: f64,
    /// Stock robots only: every this many answers, one is held back (0: never).
    pub stall_every: u32,
    /// Stock robots only: how long a held-back answer waits, ms.
    pub stall_ms: u32,
    /// Stock robots only: the first set-speed byte after this robot time is lost.
    pub drop_set_speed_at_ms: Option<u64>,
    /// Wheel slip: largest fraction of a step lost (as `hilare simulate --slip`).
    pub slip: f32,
    /// Standard deviation of each step's length, as a fraction of a step.
    pub noise: f32,
    /// Seed of the slip and noise.
    pub world_seed: u64,
}

/// The firmware a robot runs, and so the protocol it speaks.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Default,
    serde::Deserialize,
    serde::Serialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum RobotProtocol {
    /// hilare's own firmware: plans run on the robot.
    #[default]
    Hilare,
    /// The stock firmware (Advanced Sercom): the daemon runs the controller.
    Asercom,
}

/// The emulated robot of either kind.
// One per emulator: the size of its variants does not matter.
#[allow(clippy::large_enum_variant)]
enum Emulated {
    Hilare(SimRobot),
    Stock(hilare_firmware_link::sim::asercom::StockRobot),
}

impl Emulated {
    fn new(emu: &EmulatorConfig, config: &SimConfig) -> Self {
        use hilare_firmware_link::sim::asercom::{Impairments, StockRobot};
        match emu.protocol {
            RobotProtocol::Hilare => Self::Hilare(SimRobot::new(config)),
            RobotProtocol::Asercom => Self::Stock(StockRobot::with_impairments(
                config,
                Impairments {
                    byte_loss: emu.byte_loss,
                    corrupt: 0.0,
                    stall_every: emu.stall_every,
                    stall_ms: emu.stall_ms,
                    drop_set_speed_at_ms: emu.drop_set_speed_at_ms,
                    // The boot without its process nonce: the same faults in every run.
                    seed: emu.seed.wrapping_mul(2).wrapping_add(3)
                        ^ (config.boot_id ^ process_boot_nonce()) as u64,
                },
            )),
        }
    }

    /// A stock robot's lost set-speed byte, if `drop_set_speed_at_ms` took it.
    fn dropped_set_speed(&self) -> Option<(u64, (i16, i16))> {
        match self {
            Self::Hilare(_) => None,
            Self::Stock(r) => r.dropped_set_speed(),
        }
    }

    /// Wheel speeds the motors run at, steps/s, for a stock robot.
    fn motor_speeds(&self) -> Option<(i16, i16)> {
        match self {
            Self::Hilare(_) => None,
            Self::Stock(r) => Some(r.speeds()),
        }
    }

    fn true_pose(&self) -> Pose {
        match self {
            Self::Hilare(r) => r.true_pose(),
            Self::Stock(r) => r.true_pose(),
        }
    }

    fn host_send(&mut self, bytes: &[u8]) {
        match self {
            Self::Hilare(r) => r.host_send(bytes),
            Self::Stock(r) => r.host_send(bytes),
        }
    }

    fn host_take(&mut self) -> Vec<u8> {
        match self {
            Self::Hilare(r) => r.host_take(),
            Self::Stock(r) => r.host_take(),
        }
    }

    fn step_ms(&mut self) {
        match self {
            Self::Hilare(r) => r.step_ms(),
            Self::Stock(r) => r.step_ms(),
        }
    }
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            baud: 115_200,
            latency_ms: 0,
            loss: 0.0,
            corrupt: 0.0,
            seed: 0,
            start: Pose::default(),
            time_scale: 1.0,
            protocol: RobotProtocol::Hilare,
            byte_loss: 0.0,
            stall_every: 0,
            stall_ms: 0,
            drop_set_speed_at_ms: None,
            slip: 0.0,
            noise: 0.0,
            world_seed: 0,
        }
    }
}

/// A pseudo-terminal whose slave side is linked at a path of the user's choosing.
pub struct Pty {
    master: File,
    // Held open so the master never sees EIO while no client has the device open.
    _slave: OwnedFd,
    /// The slave device, e.g. `/dev/pts/3`.
    pub device: PathBuf,
    /// The symlink made to it, removed on drop.
    pub link: Option<PathBuf>,
}

impl Pty {
    /// Creates a raw pty and links its slave device at `link` (replacing an old link there).
    pub fn open(link: Option<&Path>) -> io::Result<Self> {
        let pair = nix::pty::openpty(None, None).map_err(io::Error::from)?;
        let mut t = termios::tcgetattr(pair.slave.as_fd()).map_err(io::Error::from)?;
        termios::cfmakeraw(&mut t);
        termios::tcsetattr(pair.slave.as_fd(), termios::SetArg::TCSANOW, &t)
            .map_err(io::Error::from)?;
        let device = nix::unistd::ttyname(pair.slave.as_fd()).map_err(io::Error::from)?;
        let flags = fcntl(&pair.master, FcntlArg::F_GETFL).map_err(io::Error::from)?;
        fcntl(
            &pair.master,
            FcntlArg::F_SETFL(OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK),
        )
        .map_err(io::Error::from)?;
        if let Some(link) = link {
            match std::fs::symlink_metadata(link) {
                Ok(m) if m.file_type().is_symlink() => std::fs::remove_file(link)?,
                Ok(_) => {
                    return Err(io::Error::new(
                        io::ErrorKind::AlreadyExists,
                        format!(
                            "{} exists and is not a symlink; not replacing it",
                            link.display()
                        ),
                    ))
                }
                Err(_) => {}
            }
            std::os::unix::fs::symlink(&device, link)?;
        }
        Ok(Self {
            master: File::from(pair.master),
            _slave: pair.slave,
            device,
            link: link.map(Path::to_path_buf),
        })
    }

    /// The path a client should open: the link if there is one, else the device.
    pub fn path(&self) -> &Path {
        self.link.as_deref().unwrap_or(&self.device)
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        if let Some(link) = &self.link {
            let _ = std::fs::remove_file(link);
        }
    }
}

/// Faults a test (or a user at the keyboard) can inject into a running emulator.
pub enum Control {
    /// Reboot the robot: its plan and session are gone.
    RestartRobot,
    /// Hold every byte back, both ways, for this long.
    Stall {
        /// Stall length.
        ms: u32,
    },
    /// Close the pty, as when the device disappears.
    ClosePty,
    /// Serve a new pty (the device came back).
    ReplacePty(Pty),
    /// End the emulator.
    Stop,
}

/// What the emulator did, reported when it ends.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EmulatorStats {
    /// Virtual time run.
    pub simulated_ms: u64,
    /// Host → robot radio.
    pub uplink: RadioStats,
    /// Robot → host radio.
    pub downlink: RadioStats,
    /// Robot boots (1 + restarts).
    pub boots: u32,
    /// A stock robot's motor speeds at the end (left, right), steps/s.
    pub final_speeds: Option<(i16, i16)>,
    /// A stock robot's lost set-speed byte: when (robot ms) and the motor speeds then.
    pub dropped_set_speed: Option<(u64, (i16, i16))>,
    /// Where the robot really was at the end.
    pub true_pose: Pose,
}

/// A running emulator.
///
/// Every emulator of a process is stepped by one thread (`hilare-emulator`),
/// not one each: an emulated robot's CPU is mostly waking up, and a daemon of
/// ten robots then wakes once where it woke ten times.
pub struct Emulator {
    control: mpsc::Sender<Control>,
    // In a Mutex only so that an Emulator is Sync, as a thread's JoinHandle was.
    done: Option<Mutex<mpsc::Receiver<io::Result<EmulatorStats>>>>,
    path: PathBuf,
}

impl Emulator {
    /// Starts the emulator on `pty`, stepped by the process's emulator thread.
    pub fn spawn(config: EmulatorConfig, pty: Pty) -> Self {
        Self::spawn_tracked(config, pty, None)
    }

    /// The same, with the robot's true pose sent to `tracker` as an emulated tracker sees it.
    pub fn spawn_tracked(config: EmulatorConfig, pty: Pty, tracker: Option<TrackerFeed>) -> Self {
        let (tx, rx) = mpsc::channel();
        let (done_tx, done) = mpsc::channel();
        let path = pty.path().to_path_buf();
        let machine = Machine::new(config, pty, rx, tracker);
        let done = stepper::join(machine, done_tx).then(|| Mutex::new(done));
        Self {
            control: tx,
            done,
            path,
        }
    }

    /// The device path clients open.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Injects a fault.
    pub fn control(&self, c: Control) {
        let _ = self.control.send(c);
    }

    /// Stops the emulator and returns what it did.
    pub fn stop(mut self) -> io::Result<EmulatorStats> {
        self.finish()
    }

    fn finish(&mut self) -> io::Result<EmulatorStats> {
        let _ = self.control.send(Control::Stop);
        match self.done.take() {
            Some(d) => d
                .into_inner()
                .unwrap_or_else(|e| e.into_inner())
                .recv()
                .map_err(|_| io::Error::other("the emulator thread panicked"))?,
            None => Err(io::Error::other("the emulator thread could not be started")),
        }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        if self.done.is_some() {
            let _ = self.finish();
        }
    }
}

/// Most robot time the emulator runs at once to catch up with the wall clock.
const MAX_LEAP_MS: u64 = 50;

/// Differs from one emulator process to the next (wall clock and pid), as a real
/// robot's boot id differs from one power-up to the next: a `hilare emulate` run
/// again is a robot restarted, and must not pass for the boot the daemon knew.
fn process_boot_nonce() -> u32 {
    static NONCE: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
    *NONCE.get_or_init(|| {
        let ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos() ^ d.as_secs() as u32);
        (ns ^ std::process::id().rotate_left(20)) & 0xFFFF_FF00
    })
}

fn sim_config(config: &EmulatorConfig, boot: u32) -> SimConfig {
    // Boot 0 means "none" (a stock robot's): never given to a boot.
    let boot_id = match boot ^ (config.seed as u32).rotate_left(16) ^ process_boot_nonce() {
        0 => 1,
        id => id,
    };
    SimConfig {
        start: config.start,
        boot_id,
        slip: config.slip,
        noise: config.noise,
        seed: config.world_seed.wrapping_add(boot as u64 - 1),
        ..SimConfig::default()
    }
}

/// Where the emulated tracker's sightings go: the robot's true pose, seen
/// from outside, stamped with its capture time on the daemon's clock.
pub struct TrackerFeed {
    /// How the tracker sees.
    pub config: crate::truth::emulated::EmulatedTrackerConfig,
    /// The daemon's side; a full channel loses sightings, as a busy network would.
    pub sink: tokio::sync::mpsc::Sender<crate::truth::TimedPose>,
}

/// What an emulator needs next, after its turn.
enum Next {
    /// It has stopped: what it did.
    Stopped(EmulatorStats),
    /// Wake it when the host writes to its pty or after this many ms.
    Wait(u8),
    /// Wake it after [`TICK`] (bytes waiting for the pty, no pty, or a stock robot).
    Tick,
}

/// One emulated robot between turns: the robot, its radios, its pty and its clocks.
struct Machine {
    config: EmulatorConfig,
    control: mpsc::Receiver<Control>,
    tracker: Option<(
        crate::truth::emulated::EmulatedTracker,
        tokio::sync::mpsc::Sender<crate::truth::TimedPose>,
    )>,
    uplink: Radio,
    downlink: Radio,
    boots: u32,
    robot: Emulated,
    pty: Option<Pty>,
    clock: crate::driver::clock::LinkClock,
    /// Virtual time 0 on the daemon's clock, to stamp the tracker's captures.
    started_unix_ns: u64,
    sim_ms: u64,
    /// Robot time given up rather than caught up on (see MAX_LEAP_MS).
    slipped_ms: u64,
    bytes: Vec<u8>,
    pending_out: Vec<u8>,
}

impl Machine {
    fn new(
        config: EmulatorConfig,
        pty: Pty,
        control: mpsc::Receiver<Control>,
        feed: Option<TrackerFeed>,
    ) -> Self {
        let tracker = feed.map(|f| {
            (
                crate::truth::emulated::EmulatedTracker::new(f.config),
                f.sink,
            )
        });
        let radio = RadioConfig {
            baud: config.baud,
            latency_ms: config.latency_ms,
            loss: config.loss,
            corrupt: config.corrupt,
        };
        let uplink = Radio::new(radio, config.seed.wrapping_mul(2).wrapping_add(1));
        let downlink = Radio::new(radio, config.seed.wrapping_mul(2).wrapping_add(2));
        let robot = Emulated::new(&config, &sim_config(&config, 1));
        let clock = crate::driver::clock::LinkClock::start(config.time_scale);
        Self {
            control,
            tracker,
            uplink,
            downlink,
            boots: 1,
            robot,
            pty: Some(pty),
            clock,
            started_unix_ns: crate::serve::log::item::now_ns(),
            sim_ms: 0,
            slipped_ms: 0,
            bytes: Vec::new(),
            pending_out: Vec::new(),
            config,
        }
    }

    /// The pty to wait on.
    fn wait_fd(&self) -> Option<std::os::fd::BorrowedFd<'_>> {
        self.pty.as_ref().map(|p| p.master.as_fd())
    }

    /// Runs the robot up to the wall clock and moves the bytes between it and the pty.
    fn turn(&mut self) -> Next {
        while let Ok(c) = self.control.try_recv() {
            match c {
                Control::Stop => {
                    return Next::Stopped(EmulatorStats {
                        simulated_ms: self.sim_ms,
                        uplink: self.uplink.stats(),
                        downlink: self.downlink.stats(),
                        boots: self.boots,
                        final_speeds: self.robot.motor_speeds(),
                        dropped_set_speed: self.robot.dropped_set_speed(),
                        true_pose: self.robot.true_pose(),
                    })
                }
                Control::RestartRobot => {
                    self.boots += 1;
                    self.robot = Emulated::new(&self.config, &sim_config(&self.config, self.boots));
                }
                Control::Stall { ms } => {
                    let until = (self.sim_ms + ms as u64) * 1_000_000;
                    self.uplink.stall_until(until);
                    self.downlink.stall_until(until);
                }
                Control::ClosePty => self.pty = None,
                Control::ReplacePty(p) => self.pty = Some(p),
            }
        }
        let clock_ms = self.clock.ms();
        // A starved emulator thread slips behind the wall clock rather than
        // leaping: a leap is host silence the host never made, in robot time,
        // and a long one stops the plan on a link loss that never happened
        // (at ten times real time, 150 ms of a loaded machine's wall clock).
        self.slipped_ms = self
            .slipped_ms
            .max(clock_ms.saturating_sub(self.sim_ms + MAX_LEAP_MS));
        let target_ms = clock_ms - self.slipped_ms;
        if let Some(p) = self.pty.as_mut() {
            let mut buf = [0u8; 4096];
            loop {
                match p.master.read(&mut buf) {
                    Ok(0) => break,
                    // Stamped with the time they were read, not the time the
                    // emulator has got to: one that lags (a loaded machine)
                    // would otherwise act on them in the past, which no robot
                    // does, and the host would see its robot move faster
                    // than it can.
                    Ok(n) => self
                        .uplink
                        .send(target_ms.max(self.sim_ms) * 1_000_000, &buf[..n]),
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                    Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                    // EIO: no client has the slave open right now.
                    Err(_) => break,
                }
            }
        }
        while self.sim_ms < target_ms {
            self.sim_ms += 1;
            let sim_ms = self.sim_ms;
            let now_ns = sim_ms * 1_000_000;
            self.bytes.clear();
            self.uplink.recv(now_ns, &mut self.bytes);
            self.robot.host_send(&self.bytes);
            self.robot.step_ms();
            if let Some((t, sink)) = self.tracker.as_mut() {
                t.observe(sim_ms, self.robot.true_pose());
                while let Some(s) = t.poll(sim_ms) {
                    // Robot time lags the wall clock by what the emulator slipped
                    // (a starved thread): add it back, so a capture is stamped
                    // when it happened on the daemon's clock, as odometry is.
                    let wall = self.clock.wall(s.capture_ms + self.slipped_ms);
                    let t_ns = self.started_unix_ns + wall.as_nanos() as u64;
                    let _ = sink.try_send(crate::truth::TimedPose { t_ns, pose: s.pose });
                }
            }
            self.downlink.send(now_ns, &self.robot.host_take());
            self.downlink.recv(now_ns, &mut self.pending_out);
        }
        if let Some(p) = self.pty.as_mut() {
            while !self.pending_out.is_empty() {
                match p.master.write(&self.pending_out) {
                    Ok(n) => {
                        self.pending_out.drain(..n);
                    }
                    Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                    Err(_) => break,
                }
            }
        }
        // Bytes nobody reads are lost, as over the air; keep a bounded backlog.
        if self.pending_out.len() > 64 * 1024 || self.pty.is_none() {
            self.pending_out.clear();
        }
        if !matches!(self.robot, Emulated::Hilare(_))
            || !self.pending_out.is_empty()
            || self.pty.is_none()
        {
            return Next::Tick;
        }
        let in_flight_until_ns = self
            .uplink
            .busy_until_ns()
            .max(self.downlink.busy_until_ns())
            + u64::from(self.config.latency_ms) * 1_000_000;
        let now_ns = self.sim_ms * 1_000_000;
        if in_flight_until_ns < now_ns {
            return Next::Wait(IDLE_WAIT_MS);
        }
        // Bytes on the air: back when they have all landed (the host's
        // writes wake it at once), and at most as late as an idle robot's.
        let wall_ms = (in_flight_until_ns - now_ns) as f64 / 1e6 / self.config.time_scale.max(1e-3);
        Next::Wait((wall_ms.ceil() as u8).clamp(1, IDLE_WAIT_MS))
    }
}

/// The process's emulator thread: it steps every emulator, then waits on all their ptys at once.
mod stepper {
    use std::io;
    use std::sync::{mpsc, Mutex};

    use nix::poll::{poll, PollFd, PollFlags, PollTimeout};

    use super::{EmulatorStats, Machine, Next, IDLE_WAIT_MS, TICK};

    type Joining = (Machine, mpsc::Sender<io::Result<EmulatorStats>>);

    /// The running thread's inbox; `None` while no emulator runs.
    static INBOX: Mutex<Option<mpsc::Sender<Joining>>> = Mutex::new(None);

    /// Hands `machine` to the emulator thread (started if need be); false if none could start.
    pub(super) fn join(machine: Machine, done: mpsc::Sender<io::Result<EmulatorStats>>) -> bool {
        let mut inbox = INBOX.lock().unwrap_or_else(|e| e.into_inner());
        let mut joining = (machine, done);
        if let Some(tx) = inbox.as_ref() {
            match tx.send(joining) {
                Ok(()) => return true,
                // The thread has gone (it panicked): start another.
                Err(mpsc::SendError(j)) => joining = j,
            }
        }
        let (tx, rx) = mpsc::channel();
        let _ = tx.send(joining);
        let started = std::thread::Builder::new()
            .name("hilare-emulator".into())
            .spawn(move || run(rx))
            .is_ok();
        *inbox = started.then_some(tx);
        started
    }

    fn run(inbox: mpsc::Receiver<Joining>) {
        let mut machines: Vec<Joining> = Vec::new();
        loop {
            machines.extend(inbox.try_iter());
            if machines.is_empty() {
                // Leave only with nothing on the way: `join` sends under this lock.
                let mut slot = INBOX.lock().unwrap_or_else(|e| e.into_inner());
                machines.extend(inbox.try_iter());
                if machines.is_empty() {
                    *slot = None;
                    return;
                }
            }
            let mut wait_ms = IDLE_WAIT_MS;
            let mut tick = false;
            let mut i = 0;
            while i < machines.len() {
                match machines[i].0.turn() {
                    Next::Stopped(stats) => {
                        // Its pty closed before `stop` returns, as when it had a thread.
                        let (machine, done) = machines.swap_remove(i);
                        drop(machine);
                        let _ = done.send(Ok(stats));
                    }
                    Next::Wait(ms) => {
                        wait_ms = wait_ms.min(ms);
                        i += 1;
                    }
                    Next::Tick => {
                        tick = true;
                        i += 1;
                    }
                }
            }
            if tick {
                std::thread::sleep(TICK);
                continue;
            }
            let mut fds: Vec<PollFd<'_>> = machines
                .iter()
                .filter_map(|(m, _)| m.wait_fd())
                .map(|fd| PollFd::new(fd, PollFlags::POLLIN))
                .collect();
            // Readable (or timed out): the next turn reads it at once.
            let polled = poll(&mut fds, PollTimeout::from(wait_ms));
            let hung = fds.iter().any(|f| {
                f.revents()
                    .is_some_and(|r| r.intersects(PollFlags::POLLHUP | PollFlags::POLLERR))
            });
            // Hung up or failed: no waiting on it, but no spinning either.
            if hung || polled.is_err() {
                std::thread::sleep(TICK);
            }
        }
    }
}

/// The emulator's step while bytes wait for the pty (or the robot is a stock one).
const TICK: Duration = Duration::from_micros(500);

/// Longest an idle emulator sleeps: what the robot sends of its own accord
/// (telemetry, events) leaves at most this late. Most of an emulated robot's
/// CPU is waking up, not physics: 2,000 wake-ups a second each at [`TICK`],
/// 200,000 for the fleet benchmark's 100 robots on two cores.
const IDLE_WAIT_MS: u8 = 2;
