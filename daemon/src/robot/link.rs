//! The daemon's serial side: a device opened with `tokio-serial`, driven by
//! the sans-IO [`HostLink`] of `hilare-protocol`.

use std::time::{Duration, Instant};

use hilare_protocol::link::host::{HostLink, HostLinkConfig, LinkEvent, LinkState, RobotInfo};
use hilare_protocol::link::upload::{UploadError, UploadOutcome, Uploader};
use hilare_protocol::link::LinkStats;
use hilare_protocol::{Millis, Waypoint, MAX_FRAME_LEN};
use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_serial::{SerialPortBuilderExt, SerialStream};

use crate::robot::clock::LinkClock;

/// Why talking to a robot failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The device could not be opened.
    #[error("cannot open {device}: {source} (is the robot paired and bound, and may this user open the device? see docs/robots.md)")]
    Open {
        /// Device path.
        device: String,
        /// What the OS said.
        source: tokio_serial::Error,
    },
    /// Reading or writing failed.
    #[error("serial I/O failed: {0}")]
    Io(#[from] std::io::Error),
    /// The device went away (unplugged, out of range, pty closed).
    #[error("the device closed; the robot keeps the plan it had")]
    DeviceClosed,
    /// No answer in time.
    #[error("no answer from the robot within {0:?}; is it switched on and in range?")]
    Timeout(Duration),
    /// The robot speaks another protocol version.
    #[error("the robot speaks protocol version {robot_version}, this daemon speaks version {}; update the older of the two", hilare_protocol::PROTOCOL_VERSION)]
    Incompatible {
        /// The robot's version.
        robot_version: u8,
    },
    /// The upload failed.
    #[error("{0}")]
    Upload(UploadError),
    /// The robot refused a request.
    #[error("the robot refused the request: {0}")]
    Refused(hilare_protocol::ErrorCode),
    /// The link went down while a request was outstanding.
    #[error("the link went down: {0}")]
    Down(hilare_protocol::link::host::DownReason),
}

/// Settings of one serial link.
#[derive(Clone, Copy, Debug)]
pub struct LinkOptions {
    /// Serial speed.
    pub baud: u32,
    /// Most requests in flight (1 = stop-and-wait); the robot's window if `None`.
    pub window: Option<u8>,
    /// Whether the robot stops a running plan on its own when it stops hearing
    /// from this daemon (after `HostLinkConfig::robot_link_loss_timeout_ms`).
    pub stop_on_link_loss: bool,
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self {
            baud: 115_200,
            window: None,
            stop_on_link_loss: true,
        }
    }
}

/// One robot on one serial device.
pub struct SerialLink {
    port: SerialStream,
    link: HostLink,
    /// The link's clock: real time, as a real robot's, unless a test runs
    /// an emulated robot faster ([`SerialLink::open_at`]).
    clock: LinkClock,
    rx: Vec<u8>,
    baud: u32,
    /// Events not yet taken by the caller.
    pub events: Vec<LinkEvent>,
}

/// What an upload did, as `hilare upload --json` prints it.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct UploadReport {
    /// Waypoints in the plan.
    pub waypoints: usize,
    /// `committed` or `already_held` (nothing sent).
    pub outcome: &'static str,
    /// The plan's id.
    pub plan_id: u32,
    /// CRC-32 of the plan.
    pub crc32: u32,
    /// Frames written during the upload.
    pub frames_sent: u64,
    /// Bytes written during the upload.
    pub bytes_sent: u64,
    /// Requests sent again.
    pub retransmissions: u64,
    /// Time from the first request to the commit's acknowledgement, on the
    /// link's clock (the wall clock, unless a test runs the link faster).
    pub elapsed_s: f64,
    /// Time the bytes sent take on the wire: bytes × 10 / baud.
    pub wire_time_s: f64,
}

/// Opens a serial device for a robot link.
pub fn open_port(device: &str, baud: u32) -> Result<SerialStream, LinkError> {
    tokio_serial::new(device, baud)
        .open_native_async()
        .map_err(|source| LinkError::Open {
            device: device.to_string(),
            source,
        })
}

/// What a failed read from or write to a robot's device means.
pub fn device_error(e: std::io::Error) -> LinkError {
    // EIO, ENODEV, ENXIO: a pty whose other side closed, or a USB/rfcomm device that vanished.
    if matches!(e.raw_os_error(), Some(5) | Some(19) | Some(6)) {
        LinkError::DeviceClosed
    } else {
        LinkError::Io(e)
    }
}

impl LinkOptions {
    /// The host link's settings for these options.
    pub fn host_config(&self) -> HostLinkConfig {
        HostLinkConfig {
            baud: self.baud,
            window_limit: self
                .window
                .unwrap_or(hilare_protocol::link::MAX_WINDOW as u8)
                .max(1),
            robot_stops_on_link_loss: self.stop_on_link_loss,
            ..HostLinkConfig::default()
        }
    }
}

/// A nonce for a new link, different for each process and each call.
pub fn fresh_nonce() -> u32 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    std::process::id().rotate_left(16) ^ t
}

impl UploadReport {
    /// The report of an upload that ended with `outcome`, from the link's
    /// counters before and after it.
    pub fn new(
        outcome: UploadOutcome,
        waypoints: usize,
        before: LinkStats,
        after: LinkStats,
        elapsed_s: f64,
        baud: u32,
    ) -> Self {
        let (name, info) = match outcome {
            UploadOutcome::Committed(i) => ("committed", i),
            UploadOutcome::AlreadyHeld(i) => ("already_held", i),
        };
        let bytes_sent = after.bytes_sent - before.bytes_sent;
        Self {
            waypoints,
            outcome: name,
            plan_id: info.plan_id,
            crc32: info.crc32,
            frames_sent: after.frames_sent - before.frames_sent,
            bytes_sent,
            retransmissions: after.retransmissions - before.retransmissions,
            elapsed_s,
            wire_time_s: bytes_sent as f64 * 10.0 / baud.max(1) as f64,
        }
    }
}

impl SerialLink {
    /// Opens `device` and starts the handshake.
    pub fn open(device: &str, opts: LinkOptions) -> Result<Self, LinkError> {
        Self::open_at(device, opts, 1.0)
    }

    /// [`SerialLink::open`] with the link's timers on a clock running `time_scale`
    /// times real time: for tests, against an emulated robot at the same scale.
    pub fn open_at(device: &str, opts: LinkOptions, time_scale: f64) -> Result<Self, LinkError> {
        let port = open_port(device, opts.baud)?;
        Ok(Self {
            port,
            link: HostLink::new(opts.host_config(), fresh_nonce(), Millis::ZERO),
            clock: LinkClock::start(time_scale),
            rx: vec![0; 1024],
            baud: opts.baud.max(1),
            events: Vec::new(),
        })
    }

    fn now(&self) -> Millis {
        // The link's clock wraps after 49.7 days; `Millis` is made for that.
        Millis::from_ms(self.clock.ms() as u32)
    }

    /// The link state machine.
    pub fn link(&self) -> &HostLink {
        &self.link
    }

    /// Counters of the link.
    pub fn stats(&self) -> LinkStats {
        self.link.stats()
    }

    /// Writes what is due, then waits for bytes or the link's next deadline, at most until `deadline`.
    pub async fn pump(&mut self, deadline: Instant) -> Result<(), LinkError> {
        let mut frame = [0u8; MAX_FRAME_LEN];
        let now = self.now();
        while let Some(n) = self.link.poll_transmit(now, &mut frame) {
            // A write to a pty whose other side closed fails with EIO, as a read does.
            self.port
                .write_all(&frame[..n])
                .await
                .map_err(device_error)?;
        }
        let wake_in_ms = self.link.poll_timeout(now).saturating_since(now);
        let wake = (Instant::now() + self.clock.wall(wake_in_ms as u64)).min(deadline);
        tokio::select! {
            r = self.port.read(&mut self.rx) => match r {
                Ok(0) => return Err(LinkError::DeviceClosed),
                Ok(n) => {
                    let now = self.now();
                    self.link.push_bytes(now, &self.rx[..n]);
                }
                Err(e) => return Err(device_error(e)),
            },
            _ = tokio::time::sleep_until(wake.into()) => {}
        }
        while let Some(ev) = self.link.poll_event() {
            self.events.push(ev);
        }
        Ok(())
    }

    /// Waits for the handshake.
    pub async fn connect(&mut self, timeout: Duration) -> Result<RobotInfo, LinkError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let LinkState::Incompatible { robot_version } = self.link.state() {
                return Err(LinkError::Incompatible { robot_version });
            }
            if let (true, Some(info)) = (self.link.is_up(), self.link.robot()) {
                return Ok(info.clone());
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Timeout(timeout));
            }
            self.pump(deadline).await?;
        }
    }

    /// Uploads a plan; `progress(acked, total)` is called as waypoints are acknowledged.
    pub async fn upload(
        &mut self,
        waypoints: &[Waypoint],
        plan_id: u32,
        start: bool,
        timeout: Duration,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<UploadReport, LinkError> {
        let before = self.link.stats();
        let started_ms = self.clock.ms();
        let deadline = Instant::now() + timeout;
        let mut up = Uploader::new(waypoints, plan_id, start);
        let mut seen = self.events.len();
        let mut last_progress = usize::MAX;
        let result = loop {
            up.poll(&mut self.link);
            if let Some(r) = up.result() {
                break r;
            }
            if up.waypoints_acked() != last_progress {
                last_progress = up.waypoints_acked();
                progress(last_progress, up.waypoints_total());
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Timeout(timeout));
            }
            self.pump(deadline).await?;
            while seen < self.events.len() {
                let ev = self.events[seen].clone();
                up.on_event(&ev, &mut self.link);
                seen += 1;
            }
        };
        let outcome = result.map_err(LinkError::Upload)?;
        progress(up.waypoints_total(), up.waypoints_total());
        Ok(UploadReport::new(
            outcome,
            waypoints.len(),
            before,
            self.link.stats(),
            self.clock.ms().saturating_sub(started_ms) as f64 / 1000.0,
            self.baud,
        ))
    }

    /// Sends one request and waits for its result.
    pub async fn request(
        &mut self,
        msg: hilare_protocol::HostMsg,
        timeout: Duration,
    ) -> Result<(), LinkError> {
        let deadline = Instant::now() + timeout;
        let seq = loop {
            match self.link.send(msg.clone()) {
                Ok(seq) => break seq,
                Err(hilare_protocol::link::host::SendError::WindowFull) => {}
                Err(_) => {
                    return Err(LinkError::Down(
                        hilare_protocol::link::host::DownReason::Silent,
                    ))
                }
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Timeout(timeout));
            }
            self.pump(deadline).await?;
        };
        let mut seen = self.events.len();
        loop {
            while seen < self.events.len() {
                match self.events[seen] {
                    LinkEvent::Done { seq: s } if s == seq => return Ok(()),
                    LinkEvent::Refused { seq: s, error } if s == seq => {
                        return Err(LinkError::Refused(error))
                    }
                    LinkEvent::Down(reason) => return Err(LinkError::Down(reason)),
                    _ => {}
                }
                seen += 1;
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Timeout(timeout));
            }
            self.pump(deadline).await?;
        }
    }

    /// Takes the events gathered so far.
    pub fn take_events(&mut self) -> Vec<LinkEvent> {
        std::mem::take(&mut self.events)
    }
}
