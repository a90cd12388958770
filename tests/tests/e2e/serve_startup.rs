//! `hilare serve` told to stop (SIGINT, SIGTERM) while it is still starting: it
//! ends at once, says at which stage, stops the robots it had started and
//! finishes its MCAP log, whatever stage it was in.

use std::process::Stdio;
use std::time::{Duration, Instant};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use tokio::io::AsyncBufReadExt;

/// `hilare serve ARGS` on a free port, stdout and stderr piped, its log at `info`.
fn serve(args: &[&str]) -> tokio::process::Child {
    tokio::process::Command::new(hilare_tests::hilare_bin())
        .args(["serve", "--listen", "127.0.0.1:0", "--no-foxglove"])
        .args(hilare_tests::time_scale_args())
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("serve starts")
}

/// Sends SIGINT and waits at most `limit` for the exit; the status and how long it took.
async fn interrupt(
    child: &mut tokio::process::Child,
    limit: Duration,
) -> (std::process::ExitStatus, Duration) {
    let pid = Pid::from_raw(child.id().expect("running") as i32);
    let t0 = Instant::now();
    kill(pid, Signal::SIGINT).expect("signal");
    let status = tokio::time::timeout(limit, child.wait())
        .await
        .unwrap_or_else(|_| panic!("still running {limit:?} after SIGINT"))
        .expect("status");
    (status, t0.elapsed())
}

async fn read_all(r: Option<impl tokio::io::AsyncRead + Unpin>) -> String {
    let mut s = String::new();
    if let Some(mut r) = r {
        let _ = tokio::io::AsyncReadExt::read_to_string(&mut r, &mut s).await;
    }
    s
}

/// A configuration file that is a FIFO nobody writes blocks its read for ever: Ctrl-C
/// ends the daemon there with a message and an exit code (before, SIGINT killed it
/// outright, saying nothing).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigint_while_the_configuration_is_read_ends_the_daemon_saying_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let fifo = dir.path().join("hilare.toml");
    nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::S_IRWXU).expect("mkfifo");
    let log_dir = dir.path().join("logs");
    let mut d = serve(&[
        "--config",
        fifo.to_str().expect("utf-8"),
        "--log-dir",
        log_dir.to_str().expect("utf-8"),
    ]);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (status, took) = interrupt(&mut d, Duration::from_secs(5)).await;
    let err = read_all(d.stderr.take()).await;
    assert_eq!(
        status.code(),
        Some(1),
        "an exit, not a death by signal: {err}"
    );
    assert!(took < Duration::from_secs(3), "{took:?}");
    assert!(
        err.contains("error: interrupted by SIGINT while reading the configuration"),
        "{err}"
    );
}

/// Ctrl-C while the robots are being started: the daemon ends within seconds, stops
/// those it had started, finishes its MCAP log (with its summary, so it needs no
/// `hilare recover`) and says so; before, SIGINT killed it outright there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigint_while_the_robots_start_stops_them_and_finishes_the_log() {
    let dir = tempfile::tempdir().expect("tempdir");
    let log_dir = dir.path().join("logs");
    // Hundreds of emulated robots take a while to start, one pty and emulator each.
    let mut d = serve(&[
        "--emulated",
        "400",
        "--log-dir",
        log_dir.to_str().expect("utf-8"),
    ]);
    let mut err = tokio::io::BufReader::new(d.stderr.take().expect("piped")).lines();
    let mut seen = Vec::new();
    let started = tokio::time::timeout(Duration::from_secs(60), async {
        while let Ok(Some(l)) = err.next_line().await {
            let found = l.contains("serving robot") && l.contains("robot=sim-20 ");
            seen.push(l);
            if found {
                return true;
            }
        }
        false
    })
    .await;
    assert!(matches!(started, Ok(true)), "robots starting: {seen:?}");
    let (status, took) = interrupt(&mut d, Duration::from_secs(20)).await;
    let mut rest = String::new();
    while let Ok(Some(l)) = err.next_line().await {
        rest.push_str(&l);
        rest.push('\n');
    }
    let out = read_all(d.stdout.take()).await;
    assert_eq!(
        status.code(),
        Some(1),
        "an exit, not a death by signal: {rest}"
    );
    assert!(took < Duration::from_secs(10), "{took:?}");
    assert!(
        rest.contains("error: interrupted by SIGINT while starting the robots"),
        "{rest}"
    );
    assert!(
        rest.contains("start-up abandoned: stopping the robots started so far"),
        "{rest}"
    );
    assert!(
        !rest.contains("serving robot robot=sim-400 "),
        "start-up went on to the end"
    );
    assert!(!out.contains("listening on"), "{out}");
    let files: Vec<_> = std::fs::read_dir(&log_dir)
        .expect("the log folder")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let bytes = std::fs::read(&files[0]).expect("read");
    let summary = mcap::Summary::read(&bytes).expect("a readable file");
    assert!(
        summary.is_some(),
        "the MCAP file was finished, with its summary"
    );
}
