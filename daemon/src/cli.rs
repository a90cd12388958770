//! Command-line interface of `hilare`.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use hilare_protocol::Pose;

/// hilare: ground station for stepper-driven differential-drive robots.
#[derive(Debug, Parser)]
#[command(name = "hilare", version, about)]
pub(crate) struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
// Parsed once per process: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Command {
    /// Run the daemon: robots, HTTP API and MCAP logs (one emulated robot if nothing is configured).
    Serve(ServeCmd),
    /// Run one plan on the emulated robot in virtual time and report the paper's metrics.
    Simulate(SimulateCmd),
    /// Run the emulated robot behind a pseudo-terminal, in real time, until interrupted.
    Emulate(EmulateCmd),
    /// Upload one plan to a robot over a serial device.
    Upload(UploadCmd),
    /// Tune the controller's gains and limits with MOPSO on a trajectory (the paper's section 3).
    Tune(TuneCmd),
    /// Plan a path around obstacles with a probabilistic road map; prints waypoint JSON.
    Plan(PlanCmd),
    /// The paper's metrics and SVG figures for every run in an MCAP log.
    Report(ReportCmd),
    /// Finish an MCAP log left unfinished by a daemon killed outright (summary and index).
    Recover(RecoverCmd),
    /// Overhead-camera tracker: AprilTag robots' poses from a V4L2 camera or image files, sent to a daemon.
    #[cfg(feature = "tracker")]
    Track(TrackCmd),
    /// Measure performance.
    #[cfg(feature = "bench")]
    #[command(subcommand)]
    Bench(BenchCmd),
    /// A fleet's credentials for the bus (Zenoh over TLS with client certificates).
    #[cfg(feature = "bus")]
    #[command(subcommand)]
    Fleet(FleetCmd),
}

#[cfg(feature = "bus")]
/// `hilare fleet`.
#[derive(Debug, Subcommand)]
pub(crate) enum FleetCmd {
    /// Write a new fleet's credentials into DIR (a new or empty folder): its CA, one member
    /// certificate and key for every daemon, and `client.json5` for plain Zenoh clients.
    Init {
        /// The folder to write; copy it to every daemon's machine and join with `--fleet DIR`.
        dir: PathBuf,
    },
}

#[cfg(feature = "tracker")]
/// `hilare track`.
#[derive(Debug, clap::Args)]
pub(crate) struct TrackCmd {
    /// Tracker configuration: corner tags, robots' tags and where their poses go (docs/ground-truth.md).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Camera calibration (TOML: width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3).
    #[arg(long, value_name = "FILE", required_unless_present = "write_tags")]
    pub calibration: Option<PathBuf>,
    /// V4L2 camera to capture from.
    #[arg(long, value_name = "PATH", conflicts_with = "frames", required_unless_present_any = ["frames", "write_tags"])]
    pub device: Option<PathBuf>,
    /// Write a printable PNG of every tag the config names (tag-ID.png) to this directory, and exit.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["device", "frames"])]
    pub write_tags: Option<PathBuf>,
    /// Image files (PNG, PGM), or directories of them read in name order, instead of a camera.
    #[arg(long, value_name = "PATH", num_args = 1..)]
    pub frames: Vec<PathBuf>,
    /// Frames a second to read files at (0: as fast as they are tracked).
    #[arg(long, default_value_t = 0.0, value_parser = parse_rate)]
    pub fps: f64,
    /// Camera only: time from exposure to the frame's arrival, taken off its arrival time to
    /// stamp its capture time.
    #[arg(long, default_value_t = 0)]
    pub latency_ms: u32,
    /// Print every pose as a JSON line on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `hilare recover`.
#[derive(Debug, clap::Args)]
pub(crate) struct RecoverCmd {
    /// The MCAP file, rewritten in place.
    pub file: PathBuf,
}

/// `hilare emulate`.
#[derive(Debug, clap::Args)]
pub(crate) struct EmulateCmd {
    /// Where to link the pty's device (a symlink, replaced if it exists).
    #[arg(long, value_name = "PATH")]
    pub pty: PathBuf,
    /// Serial speed of the emulated link.
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// One-way latency of the emulated link.
    #[arg(long, default_value_t = 0)]
    pub latency_ms: u32,
    /// Probability that a frame is lost, each way.
    #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
    pub loss: f64,
    /// Probability that a byte has a bit flipped, each way.
    #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
    pub corrupt: f64,
    /// Seed of the impairments.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start pose of the robot.
    #[arg(long, value_name = "X,Y,THETA_RAD", default_value = "0,0,0", value_parser = parse_pose, allow_hyphen_values = true)]
    pub start: Pose,
    /// Robot seconds per wall-clock second (for tests; the daemon it talks to must
    /// run its link at the same scale: `hilare serve --time-scale`).
    #[arg(long, default_value_t = 1.0, value_parser = parse_time_scale)]
    pub time_scale: f64,
    /// Firmware to emulate: hilare's own, or the stock Advanced Sercom firmware.
    #[arg(long, value_enum, default_value_t = crate::driver::emulate::RobotProtocol::Hilare)]
    pub protocol: crate::driver::emulate::RobotProtocol,
    /// Stock firmware only: probability that a byte is lost, each way.
    #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
    pub byte_loss: f64,
    /// Stock firmware only: hold back every N-th answer (0: never).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub stall_every: u32,
    /// Stock firmware only: how long a held-back answer waits.
    #[arg(long, default_value_t = 0)]
    pub stall_ms: u32,
    /// Stock firmware only: lose the first set-speed command byte received after this robot time.
    #[arg(long, value_name = "MS")]
    pub drop_set_speed_at_ms: Option<u64>,
}

/// `hilare report`.
#[derive(Debug, clap::Args)]
pub(crate) struct ReportCmd {
    /// MCAP files and directories (each directory's .mcap files), read as one log in
    /// time order; a `-ros2.mcap` file whose Foxglove twin is given too is skipped.
    #[arg(required = true, value_name = "FILE_OR_DIR")]
    pub files: Vec<PathBuf>,
    /// Only this robot [default: every robot in the file].
    #[arg(long)]
    pub robot: Option<String>,
    /// Reference velocity the velocity error is measured against [default: the one
    /// the log recorded, or 40 for logs that recorded none].
    #[arg(long)]
    pub v_r_mm_s: Option<f64>,
    /// Where to write the SVG figures.
    #[arg(long, value_name = "DIR", default_value = "report")]
    pub out: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// `hilare plan`.
#[derive(Debug, clap::Args)]
pub(crate) struct PlanCmd {
    /// Arena file: {"bounds":{…}, "obstacles":[{"polygon":[…]}|{"circle":{…}}], "robot_radius_mm":37}.
    #[arg(long, value_name = "FILE")]
    pub arena: PathBuf,
    /// Start position.
    #[arg(long, value_name = "X,Y", value_parser = parse_xy, allow_hyphen_values = true)]
    pub from: (f64, f64),
    /// Goal position.
    #[arg(long, value_name = "X,Y", value_parser = parse_xy, allow_hyphen_values = true)]
    pub to: (f64, f64),
    /// Seed of the road map.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Samples in the road map.
    #[arg(long, default_value_t = 400)]
    pub samples: usize,
    /// Spacing of the output waypoints.
    #[arg(long, default_value_t = 70.0)]
    pub spacing_mm: f64,
    /// Print the path with its length and statistics, not just the waypoint JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_xy(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("expected X,Y, got {s:?}"))?;
    let x: f64 = a
        .trim()
        .parse()
        .map_err(|_| format!("{a:?} is not a number"))?;
    let y: f64 = b
        .trim()
        .parse()
        .map_err(|_| format!("{b:?} is not a number"))?;
    if !(x.is_finite() && y.is_finite()) {
        return Err(format!("{s:?} is not two finite numbers"));
    }
    Ok((x, y))
}

/// `hilare tune`.
#[derive(Debug, clap::Args)]
pub(crate) struct TuneCmd {
    /// Trajectory to tune on (waypoint JSON; its "params" are the base for what is not tuned).
    #[arg(long, value_name = "FILE")]
    pub waypoints: PathBuf,
    /// Start pose.
    #[arg(long, value_name = "X,Y,THETA_RAD", default_value = "0,0,0", value_parser = parse_pose, allow_hyphen_values = true)]
    pub start: Pose,
    /// Evaluation budget (simulated runs).
    #[arg(long, default_value_t = 20_000)]
    pub evaluations: usize,
    /// Size of the Pareto front kept.
    #[arg(long, default_value_t = 50)]
    pub archive: usize,
    /// Swarm size.
    #[arg(long, default_value_t = 100)]
    pub particles: usize,
    /// Seed; the same seed gives the same front.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where to write front.json, front.csv, front.svg and params.json.
    #[arg(long, value_name = "DIR", default_value = "tune-out")]
    pub out: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// `hilare upload`.
#[derive(Debug, clap::Args)]
pub(crate) struct UploadCmd {
    /// Serial device: /dev/rfcomm0, /dev/tty.e-puck2_01234-…, COM5, or an emulator's pty.
    #[arg(long, value_name = "PATH")]
    pub device: String,
    /// Serial speed.
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// Plan file (same JSON as `simulate`); its "params", if any, are sent first.
    #[arg(long, value_name = "FILE")]
    pub waypoints: PathBuf,
    /// Start the plan once it is committed, and follow the run to its end: a line of
    /// progress each second of it, then how it ended and its metrics (as a run record's);
    /// the exit code is 0 only if it completed. Ctrl-C stops the robot, then exits.
    #[arg(long)]
    pub start: bool,
    /// What the robot does when it stops hearing from this command, told in the hello:
    /// `stop` 1.5 s after the last frame it heard (ending the run `link_lost`), or
    /// `continue` its plan to the end without a host.
    #[arg(long, value_enum, default_value_t = OnLinkLoss::Stop)]
    pub on_link_loss: OnLinkLoss,
    /// With --start: leave once the plan has started instead of following it. Needs
    /// --on-link-loss continue, since with `stop` the robot stops 1.5 s after this command
    /// leaves; then nothing stops the robot before its plan's end but a Stop from another
    /// hilare (`serve`, or Ctrl-C of a following `upload --start`) or its switch.
    #[arg(long, requires = "start")]
    pub detach: bool,
    /// Print one JSON object instead of a progress bar and summary (with --start, the
    /// run's record under "run").
    #[arg(long)]
    pub json: bool,
    /// Most frames in flight (1 = stop-and-wait, as MAVLink's mission protocol) [default: as many as the robot allows].
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=16))]
    pub window: Option<u8>,
    /// Give up the upload after this long (the run that follows it has no limit).
    #[arg(long, default_value_t = 60.0, value_parser = parse_seconds)]
    pub timeout_s: f64,
    /// Tests only, hidden: the link's clock runs this many times faster than the wall
    /// clock, for a `hilare emulate --time-scale` at the same scale.
    #[arg(long, default_value_t = 1.0, value_parser = parse_time_scale, hide = true)]
    pub time_scale: f64,
}

/// What a robot does when its host goes silent (`hilare upload --on-link-loss`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum OnLinkLoss {
    /// Stop the motors and fault the run.
    Stop,
    /// Drive the plan to its end.
    Continue,
}

/// `hilare serve`.
#[derive(Debug, clap::Args)]
pub(crate) struct ServeCmd {
    /// TOML configuration (robots and server settings); flags override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Address to listen on; anything but loopback needs a token [default: 127.0.0.1:8080].
    #[arg(long, value_name = "ADDR:PORT")]
    pub listen: Option<std::net::SocketAddr>,
    /// Directory for MCAP files [default: logs].
    #[arg(long, value_name = "DIR")]
    pub log_dir: Option<PathBuf>,
    /// MCAP formats to write, one file each: foxglove, ros2, or foxglove,ros2 [default: foxglove].
    #[arg(long, value_name = "FORMAT", value_delimiter = ',', value_enum)]
    pub log_format: Vec<crate::serve::log::LogFormat>,
    /// A robot on a serial device, e.g. epuck-4711=/dev/rfcomm0@115200, `:asercom` for a stock one (repeatable).
    #[arg(long = "robot", value_name = "ID=DEVICE[@BAUD][:asercom]", value_parser = crate::serve::config::parse_robot_flag)]
    pub robots: Vec<crate::serve::config::RobotFlag>,
    /// Emulated robots to start, named sim-1, sim-2, … [default: 1 when no robot is configured, else 0].
    #[arg(long, value_name = "N")]
    pub emulated: Option<u32>,
    /// Name the emulated robots PREFIX-1, PREFIX-2, …; on a fleet bus ids must be unique [default: sim].
    #[arg(long, value_name = "PREFIX")]
    pub emulated_prefix: Option<String>,
    /// File with the bearer token every request must carry (or set HILARE_TOKEN).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Foxglove WebSocket live view address, loopback only [default: 127.0.0.1:8765].
    #[arg(long, value_name = "ADDR:PORT", conflicts_with = "no_foxglove")]
    pub foxglove: Option<std::net::SocketAddr>,
    /// No Foxglove live view.
    #[arg(long)]
    pub no_foxglove: bool,
    /// Tests only, hidden: every robot link's clock, and the emulated robots, run this many
    /// times faster than the wall clock; a robot on a device must be a `hilare emulate
    /// --time-scale` at the same scale (a real robot's link would time out).
    #[arg(long, default_value_t = 1.0, value_parser = parse_time_scale, hide = true)]
    pub time_scale: f64,
    /// Join the fleet bus (Zenoh) with the `[zenoh]` table's settings; it takes the fleet's
    /// credentials (`--fleet DIR`) or, on a closed network only, `--zenoh-insecure`.
    #[arg(long)]
    pub zenoh: bool,
    /// Join the fleet bus with the credentials `hilare fleet init DIR` wrote (implies --zenoh).
    #[arg(long, value_name = "DIR")]
    pub fleet: Option<PathBuf>,
    /// Join the bus with no credentials at all: anyone who reaches it drives every robot.
    /// For a closed network only; logged loudly (implies --zenoh).
    #[arg(long, conflicts_with = "fleet")]
    pub zenoh_insecure: bool,
    /// A Zenoh endpoint to connect to, e.g. tls/10.0.0.2:7447 (repeatable; implies --zenoh).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_connect: Vec<String>,
    /// A Zenoh endpoint to listen on, e.g. tls/0.0.0.0:7447 (repeatable; implies --zenoh); a
    /// fleet listens on its address over QUIC and TLS [default: 127.0.0.1:7447 when nothing
    /// is given to connect to (peer mode, no Zenoh file)].
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_listen: Vec<String>,
    /// This daemon's name on the bus, unique in the fleet [default: HOSTNAME-HTTPPORT].
    #[arg(long, value_name = "NAME")]
    pub zenoh_name: Option<String>,
    /// No UDP multicast scouting (the default; kept for old scripts).
    #[arg(long)]
    pub zenoh_no_multicast: bool,
    /// Be a ROS 2 node: every robot's odometry, plan and diagnostics on ROS 2 topics, paths
    /// and Start/Stop from ROS 2 (docs/ros2.md); discovery on this host unless configured.
    #[arg(long)]
    pub ros2: bool,
    /// The ROS 2 domain (implies --ros2) [default: ROS_DOMAIN_ID, else 0].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(0..=232))]
    pub ros2_domain_id: Option<u16>,
    /// Take paths, poses and Start/Stop/Pause/Resume from ROS 2 (implies --ros2): DDS has no
    /// credentials, so any participant that reaches this host may then drive the robots.
    #[arg(long)]
    pub ros2_commands: bool,
}

/// `hilare simulate`.
#[derive(Debug, clap::Args)]
pub(crate) struct SimulateCmd {
    /// Plan file: {"waypoints":[{"x_mm":…,"y_mm":…},…], "params":{…}?}.
    #[arg(long, value_name = "FILE")]
    pub waypoints: PathBuf,
    /// Start pose of the robot.
    #[arg(long, value_name = "X,Y,THETA_RAD", default_value = "0,0,0", value_parser = parse_pose, allow_hyphen_values = true)]
    pub start: Pose,
    /// Controller parameters (JSON object, or a file with a "params" object); overrides the plan
    /// file's [default: the plan file's, else the paper's].
    #[arg(long, value_name = "FILE")]
    pub params: Option<PathBuf>,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    pub json: bool,
    /// Write the pose at every control cycle to this CSV file.
    #[arg(long, value_name = "FILE.csv")]
    pub trace: Option<PathBuf>,
    /// Wheel slip: each step loses a uniform random fraction up to this (0 to 1).
    #[arg(long, default_value_t = 0.0, value_parser = parse_fraction)]
    pub slip: f32,
    /// Step length noise: standard deviation as a fraction of a step.
    #[arg(long, default_value_t = 0.0, value_parser = parse_fraction)]
    pub noise: f32,
    /// Seed of the slip and noise generator.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Wheel diameter of the emulated robot, which its odometry also uses (hilare's e-puck2
    /// firmware uses 41) [default: 40, the paper's Table 1].
    #[arg(long, value_name = "MM", value_parser = parse_length_mm)]
    pub wheel_diameter_mm: Option<f32>,
    /// Distance between the emulated robot's wheels (the firmware's 53) [default: 54, Table 1].
    #[arg(long, value_name = "MM", value_parser = parse_length_mm)]
    pub axle_mm: Option<f32>,
}

#[cfg(feature = "bench")]
/// `hilare bench …`.
#[derive(Debug, Subcommand)]
pub(crate) enum BenchCmd {
    /// `hilare track` on synthetic frames: accuracy (mm, rad) and time a frame at 1280×720 and 640×480.
    #[cfg(feature = "tracker")]
    Track {
        /// Frames per setting, three robots each.
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Seed of the poses and the noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also write each setting's first frame (PNG) and where its tags were rendered (truth.json) here.
        #[arg(long, value_name = "DIR")]
        save: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Simulated seconds per wall second of one emulated robot on one core.
    Sim {
        /// Run for at least this many wall-clock seconds.
        #[arg(long, default_value_t = 3.0, value_parser = parse_seconds)]
        seconds: f64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Plan upload time over wire time for the same bytes, in virtual time.
    Upload(BenchUploadCmd),
    /// How long a Stop takes to reach the robot while a large plan uploads, in virtual time.
    Stop {
        /// One-way latency.
        #[arg(long, default_value_t = 30)]
        latency_ms: u32,
        /// Probability that a frame is lost, each way.
        #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
        loss: f64,
        /// Stops measured, each at another point of the upload (seeds 1 to N).
        #[arg(long, default_value_t = 20)]
        runs: u32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The rectangle on an emulated stock robot at several round trips, in virtual time.
    Stock {
        /// Round trips to measure, ms.
        #[arg(long, value_delimiter = ',', default_value = "0,20,40,100")]
        rtt_ms: Vec<u32>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// CPU of many emulated robots streaming into MCAP, and HTTP latency under load.
    Serve {
        /// Emulated robots.
        #[arg(long, default_value_t = 100)]
        robots: u32,
        /// Seconds per measuring window.
        #[arg(long, default_value_t = 10.0, value_parser = parse_seconds)]
        seconds: f64,
        /// Concurrent HTTP clients.
        #[arg(long, default_value_t = 8)]
        clients: u32,
        /// Run it twice, without and then with the ROS 2 node (on a private domain, this
        /// host only), and print the node's extra CPU per robot.
        #[cfg(feature = "ros2")]
        #[arg(long)]
        ros2: bool,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Daemons on one Zenoh bus and one gateway following all their robots:
    /// rate per robot, latency the bus adds, the gateway's CPU and bytes.
    #[cfg(feature = "bus")]
    Fleet {
        /// Daemons driving emulated robots.
        #[arg(long, default_value_t = 10)]
        daemons: u32,
        /// Emulated robots per daemon.
        #[arg(long, default_value_t = 10)]
        robots: u32,
        /// Seconds measured (after 2 s of warm-up).
        #[arg(long, default_value_t = 10.0, value_parser = parse_seconds)]
        seconds: f64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

#[cfg(feature = "bench")]
/// `hilare bench upload`.
#[derive(Debug, clap::Args)]
pub(crate) struct BenchUploadCmd {
    /// Waypoints in the plan.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u16).range(1..=4096))]
    pub waypoints: u16,
    /// Serial speed.
    #[arg(long, default_value_t = 115_200)]
    pub baud: u32,
    /// One-way latency.
    #[arg(long, default_value_t = 30)]
    pub latency_ms: u32,
    /// Probability that a frame is lost, each way.
    #[arg(long, default_value_t = 0.0, value_parser = parse_probability)]
    pub loss: f64,
    /// Only this window (1 = stop-and-wait) [default: both the robot's window and 1, each measured].
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=16))]
    pub window: Option<u8>,
    /// Runs per setting, seeds 1 to N.
    #[arg(long, default_value_t = 5)]
    pub runs: u32,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Parses `X,Y,THETA_RAD`.
pub(crate) fn parse_pose(s: &str) -> Result<Pose, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        return Err(format!("expected X,Y,THETA_RAD (three numbers), got {s:?}"));
    }
    let mut v = [0f32; 3];
    for (slot, part) in v.iter_mut().zip(&parts) {
        let x: f32 = part
            .parse()
            .map_err(|_| format!("{part:?} is not a number"))?;
        if !x.is_finite() {
            return Err(format!("{part:?} is not a finite number"));
        }
        *slot = x;
    }
    Ok(Pose::new(v[0], v[1], v[2]))
}

fn parse_probability(s: &str) -> Result<f64, String> {
    let x: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(0.0..=1.0).contains(&x) {
        return Err(format!("{s} is not a probability between 0 and 1"));
    }
    Ok(x)
}

/// A duration in seconds a flag gives: finite, more than 0, at most a day (a negative or
/// infinite one would panic where it becomes a `Duration`).
fn parse_seconds(s: &str) -> Result<f64, String> {
    let x: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(x.is_finite() && x > 0.0 && x <= 86_400.0) {
        return Err(format!(
            "{s} is not a number of seconds between 0 and 86400"
        ));
    }
    Ok(x)
}

/// A rate a flag gives, per second: 0 (none) or finite and positive, at most 10000.
#[cfg_attr(not(feature = "tracker"), allow(dead_code))]
fn parse_rate(s: &str) -> Result<f64, String> {
    let x: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(x.is_finite() && (0.0..=10_000.0).contains(&x)) {
        return Err(format!("{s} is not a rate between 0 and 10000 a second"));
    }
    Ok(x)
}

fn parse_time_scale(s: &str) -> Result<f64, String> {
    let x: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(x.is_finite() && x > 0.0 && x <= 1000.0) {
        return Err(format!("{s} is not a time scale between 0 and 1000"));
    }
    Ok(x)
}

fn parse_length_mm(s: &str) -> Result<f32, String> {
    let x: f32 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !hilare_protocol::geometry_length_ok(x) {
        return Err(format!("{s} is not a length between 10 and 500 mm"));
    }
    Ok(x)
}

fn parse_fraction(s: &str) -> Result<f32, String> {
    let x: f32 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(0.0..=1.0).contains(&x) {
        return Err(format!("{s} is not between 0 and 1"));
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_parsing() {
        assert_eq!(parse_pose("200,200,0"), Ok(Pose::new(200.0, 200.0, 0.0)));
        assert_eq!(parse_pose("-1.5, 2, 3.1"), Ok(Pose::new(-1.5, 2.0, 3.1)));
        assert!(parse_pose("1,2").is_err());
        assert!(parse_pose("1,2,x").is_err());
        assert!(parse_pose("1,2,inf").is_err());
    }

    #[test]
    fn seconds_and_rates_that_would_panic_as_durations_are_refused_by_the_parser() {
        use clap::Parser;
        for args in [
            &[
                "hilare",
                "upload",
                "--device",
                "/dev/x",
                "--waypoints",
                "p.json",
                "--timeout-s",
                "inf",
            ][..],
            &[
                "hilare",
                "upload",
                "--device",
                "/dev/x",
                "--waypoints",
                "p.json",
                "--timeout-s=-1",
            ],
            &["hilare", "bench", "serve", "--seconds", "nan"],
            &["hilare", "bench", "serve", "--seconds", "1e300"],
        ] {
            let e = Cli::try_parse_from(args).expect_err("refused");
            assert!(
                e.to_string().contains("seconds between 0 and 86400"),
                "{args:?}: {e}"
            );
        }
        assert_eq!(parse_seconds("2.5"), Ok(2.5));
        assert!(parse_rate("inf").is_err() && parse_rate("-3").is_err());
        assert_eq!(parse_rate("0"), Ok(0.0));
    }

    #[test]
    fn serve_help_shows_the_defaults_and_hides_the_test_only_flag() {
        use clap::CommandFactory;
        let mut cli = Cli::command();
        let serve = cli.find_subcommand_mut("serve").expect("serve");
        let help = serve.render_long_help().to_string();
        for default in [
            "[default: 127.0.0.1:8080]",
            "[default: logs]",
            "[default: 127.0.0.1:8765]",
        ] {
            assert!(help.contains(default), "{default} in {help}");
        }
        assert!(!help.contains("time-scale"), "{help}");
    }

    /// Every option that takes a value and may be left out says what leaving it out means,
    /// as clap's `[default: …]` or in its help; only those whose absence is plainly "none"
    /// (no file, no such fault) are exempt.
    #[test]
    fn every_subcommands_help_shows_each_options_default() {
        use clap::CommandFactory;
        // Absent means none: no file, no such fault, no tags written, no frames saved; and
        // track's camera and calibration, required unless frames or --write-tags stand in.
        const NONE_MEANS_NONE: &[&str] = &[
            "config",
            "token_file",
            "fleet",
            "trace",
            "drop_set_speed_at_ms",
            "write_tags",
            "save",
            "calibration",
            "device",
        ];
        fn walk(cmd: &mut clap::Command, path: String, missing: &mut Vec<String>) {
            let help = cmd.render_long_help().to_string();
            for arg in cmd.get_arguments() {
                let id = arg.get_id().as_str();
                let multiple = matches!(arg.get_action(), clap::ArgAction::Append);
                if !arg.get_action().takes_values()
                    || arg.is_required_set()
                    || arg.is_positional()
                    || arg.is_hide_set()
                    || multiple
                    || !arg.get_default_values().is_empty()
                    || NONE_MEANS_NONE.contains(&id)
                {
                    continue;
                }
                let long = arg.get_long().unwrap_or(id);
                // The option's entry: from its name to the next option's.
                let entry = help
                    .find(&format!("--{long} "))
                    .map(|at| {
                        let rest = &help[at..];
                        let end = ["\n  -", "\n      --"]
                            .iter()
                            .filter_map(|next| rest.find(next))
                            .min()
                            .unwrap_or(rest.len());
                        &rest[..end]
                    })
                    .unwrap_or("");
                if !entry.contains("[default") {
                    missing.push(format!("{path} --{long}"));
                }
            }
            for sub in cmd.get_subcommands_mut() {
                let name = format!("{path} {}", sub.get_name());
                walk(sub, name, missing);
            }
        }
        let mut missing = Vec::new();
        walk(&mut Cli::command(), "hilare".into(), &mut missing);
        assert!(missing.is_empty(), "no default shown: {missing:?}");
    }

    #[test]
    fn cli_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}
