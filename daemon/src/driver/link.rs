//! The daemon's serial side, shared by its drivers: the device opened with
//! `tokio-serial`, the link's options and errors, an upload's report.

use std::time::Duration;

use hilare_protocol::link::host::HostLinkConfig;
use hilare_protocol::link::upload::{UploadError, UploadOutcome};
use hilare_protocol::link::LinkStats;
use serde::Serialize;
use tokio_serial::{SerialPortBuilderExt, SerialStream};

/// Why talking to a robot failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The device could not be opened.
    #[error("cannot open {device}: {source} ({hint})")]
    Open {
        /// Device path.
        device: String,
        /// What the OS said.
        source: tokio_serial::Error,
        /// What to check, from what the path is ([`open_hint`]).
        hint: String,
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
            hint: open_hint(device, &source),
            source,
        })
}

/// What to check when `device` could not be opened with `error`, from what the path is:
/// a path that is no serial port at all (`/dev/null`, a file, a folder) is said to be
/// one, rather than sent to the Bluetooth pairing it has nothing to do with.
pub(crate) fn open_hint(device: &str, error: &tokio_serial::Error) -> String {
    const PAIRING: &str =
        "is the robot paired and bound, and may this user open the device? see docs/robots.md";
    let not_a_port = |what: &str| {
        format!("{device} is {what}, not a serial port: give the robot's serial device, e.g. /dev/rfcomm0, or an emulator's pty; see docs/robots.md")
    };
    #[cfg_attr(not(unix), allow(unused_variables))]
    let meta = match std::fs::metadata(device) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return "no such device: is the robot paired and bound (rfcomm), or the emulator running? see docs/robots.md".into()
        }
        Err(_) => return PAIRING.into(),
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = meta.file_type();
        if t.is_dir() {
            return not_a_port("a directory");
        }
        if t.is_file() {
            return not_a_port("a regular file");
        }
        if t.is_fifo() {
            return not_a_port("a named pipe (FIFO)");
        }
        if t.is_socket() {
            return not_a_port("a socket");
        }
        if t.is_block_device() {
            return not_a_port("a block device (a disk)");
        }
        // serialport says "Not a typewriter" (ENOTTY) for a device that takes no terminal settings.
        if t.is_char_device() && error.description == nix::errno::Errno::ENOTTY.desc() {
            return not_a_port("a character device that is not a terminal");
        }
    }
    match error.kind() {
        tokio_serial::ErrorKind::Io(std::io::ErrorKind::PermissionDenied) => {
            "this user may not open it: add the user to the device's group (dialout); see docs/robots.md".into()
        }
        // serialport's kind for EBUSY: the port is held exclusively by someone else.
        tokio_serial::ErrorKind::NoDevice => {
            "another program (a terminal, another hilare) has the port open; see docs/robots.md".into()
        }
        _ => PAIRING.into(),
    }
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

#[cfg(test)]
mod tests {
    /// What opening `device` says, on the daemon's own open path.
    async fn open_error(device: &str) -> String {
        match super::open_port(device, 115_200) {
            Ok(_) => panic!("{device} opened as a serial port"),
            Err(e) => e.to_string(),
        }
    }

    #[tokio::test]
    async fn a_path_that_is_no_serial_port_is_said_to_be_none_without_a_pairing_hint() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("plan.json");
        std::fs::write(&file, "{}").expect("write");
        let fifo = dir.path().join("fifo");
        nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::S_IRWXU).expect("mkfifo");
        let cases = [
            (
                "/dev/null".to_string(),
                "a character device that is not a terminal",
            ),
            (file.display().to_string(), "a regular file"),
            (dir.path().display().to_string(), "a directory"),
            (fifo.display().to_string(), "a named pipe"),
        ];
        for (device, what) in cases {
            let e = open_error(&device).await;
            assert!(
                e.starts_with(&format!("cannot open {device}: "))
                    && e.contains(&format!("{device} is {what}"))
                    && e.contains("not a serial port"),
                "{e}"
            );
            assert!(!e.contains("paired"), "{e}");
        }
        let missing = dir.path().join("rfcomm9").display().to_string();
        let e = open_error(&missing).await;
        assert!(e.contains("no such device") && e.contains("paired"), "{e}");
    }
}
