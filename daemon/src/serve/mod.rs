//! `hilare serve`: robots, HTTP API and MCAP logging in one daemon.

pub(crate) mod api;
// Public only while its own work is under way elsewhere (issue 14).
#[cfg(feature = "bus")]
pub mod bus;
pub mod bus_settings;
pub(crate) mod config;
pub(crate) mod conn;
pub(crate) mod fleet;
pub(crate) mod guard;
pub(crate) mod heavy;
pub(crate) mod live;
pub mod log;
pub(crate) mod names;
pub(crate) mod plan_cache;
pub(crate) mod problem;
#[cfg(feature = "ros2")]
pub(crate) mod ros2;
pub mod ros2_settings;
pub(crate) mod ros_name;
pub(crate) mod truth_input;
pub(crate) mod web;

use std::sync::Arc;

use anyhow::Context;

use self::api::AppState;
use self::config::ServeConfig;
use self::fleet::{Fleet, FleetRobot};
use self::log::writer::McapLogger;

/// Runs the daemon until `stop` (SIGINT or SIGTERM, from [`StopSignal::catch`]), then
/// finishes the MCAP file; a stop during start-up undoes what had started.
pub async fn run(cfg: ServeConfig, stop: StopSignal) -> anyhow::Result<()> {
    run_with(cfg, stop, |addr, _| {
        use std::io::Write;
        // The last line is for scripts and tests that asked for port 0; they
        // may stop reading after it, so nothing follows it and a closed
        // stdout is no error.
        let mut out = std::io::stdout();
        let _ = writeln!(
            out,
            "web UI on http://{addr}/ (API under /api/v1); Ctrl-C stops the daemon"
        );
        let _ = writeln!(out, "listening on http://{addr}");
        let _ = out.flush();
    })
    .await
}

/// Runs the daemon until `stop` completes; `on_bound` learns the address and state once listening.
pub async fn run_until(
    cfg: ServeConfig,
    stop: impl std::future::Future<Output = ()> + Send + 'static,
    on_bound: impl FnOnce(std::net::SocketAddr, Arc<AppState>),
) -> anyhow::Result<()> {
    run_with(cfg, StopSignal::when(stop), on_bound).await
}

/// Why the daemon stops, once it is told to: set once, seen by every stage of
/// start-up and by the server, so a stop is never missed between two of them.
#[derive(Clone)]
pub struct StopSignal(tokio::sync::watch::Receiver<Option<&'static str>>);

/// Start-up ended by a stop: which stage it was in, and what stopped it.
#[derive(Debug, thiserror::Error)]
#[error("interrupted by {by} while {stage}; nothing was served")]
pub struct Interrupted {
    /// What it was doing.
    pub stage: &'static str,
    /// The signal's name.
    pub by: &'static str,
}

impl StopSignal {
    /// Catches SIGINT and SIGTERM from now on (a runtime must be running): before
    /// this, or with a handler installed only once listening, a signal during start-up
    /// killed the daemon outright (robots not stopped, the MCAP log left unfinished),
    /// or was lost if the shell had it ignored.
    pub fn catch() -> anyhow::Result<Self> {
        use tokio::signal::unix::{signal, SignalKind};
        let mut int = signal(SignalKind::interrupt()).context("cannot catch SIGINT")?;
        let mut term = signal(SignalKind::terminate()).context("cannot catch SIGTERM")?;
        Ok(Self::named(async move {
            tokio::select! {
                _ = int.recv() => "SIGINT",
                _ = term.recv() => "SIGTERM",
            }
        }))
    }

    /// A stop when `stop` completes.
    pub fn when(stop: impl std::future::Future<Output = ()> + Send + 'static) -> Self {
        Self::named(async move {
            stop.await;
            "a stop request"
        })
    }

    fn named(stop: impl std::future::Future<Output = &'static str> + Send + 'static) -> Self {
        let (tx, rx) = tokio::sync::watch::channel(None);
        tokio::spawn(async move {
            let by = stop.await;
            let _ = tx.send(Some(by));
            // Kept until every reader is gone, so none of them sees a closed channel.
            tx.closed().await;
        });
        Self(rx)
    }

    /// What stopped the daemon, once something has.
    pub fn fired(&self) -> Option<&'static str> {
        *self.0.borrow()
    }

    /// Waits for the stop; what it was.
    pub async fn wait(&self) -> &'static str {
        let mut rx = self.0.clone();
        let by = rx.wait_for(Option::is_some).await.map(|by| *by);
        match by {
            Ok(by) => by.unwrap_or("a stop request"),
            // The sender went without a stop (the runtime is ending): never.
            Err(_) => std::future::pending().await,
        }
    }

    /// Runs `work`, unless the stop comes first.
    pub async fn during<T>(
        &self,
        stage: &'static str,
        work: impl std::future::Future<Output = T>,
    ) -> Result<T, Interrupted> {
        tokio::select! {
            biased;
            by = self.wait() => Err(Interrupted { stage, by }),
            r = work => Ok(r),
        }
    }

    /// Runs the blocking `work` on its own thread, unless the stop comes first (the
    /// thread is then left to finish, or to end with the process).
    pub async fn during_blocking<T: Send + 'static>(
        &self,
        stage: &'static str,
        work: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
    ) -> anyhow::Result<T> {
        match self
            .during(stage, tokio::task::spawn_blocking(work))
            .await?
        {
            Ok(r) => r,
            Err(e) => Err(anyhow::anyhow!("{stage} failed: {e}")),
        }
    }
}

/// What start-up has started so far, to be undone in order if it does not finish.
#[derive(Default)]
struct Started {
    live: Option<Arc<live::LiveView>>,
    #[cfg(feature = "ros2")]
    ros: Option<Arc<ros2::RosNode>>,
    logger: Option<McapLogger>,
    runtime_dir: Option<std::path::PathBuf>,
    fleet: Option<Fleet>,
    #[cfg(feature = "bus")]
    bus: Option<BusHandle>,
}

impl Started {
    /// Undoes start-up as a shutdown does: robots stopped first, then the ROS 2 node
    /// and the bus, the MCAP file finished last.
    async fn close(self) {
        if let Some(f) = &self.fleet {
            tracing::info!("start-up abandoned: stopping the robots started so far");
            f.shutdown(ROBOTS_STOP_TIMEOUT).await;
        }
        #[cfg(feature = "ros2")]
        if let Some(r) = &self.ros {
            r.shutdown().await;
        }
        #[cfg(feature = "bus")]
        if let Some(b) = &self.bus {
            b.close().await;
        }
        drop(self.fleet);
        if let Some(logger) = self.logger {
            tracing::info!("start-up abandoned: finishing the MCAP file");
            if let Err(e) = logger.finish() {
                tracing::warn!("{e:#}");
            }
        }
        if let Some(l) = self.live {
            l.stop();
        }
        if let Some(d) = self.runtime_dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// Runs the daemon until `stop`; `on_bound` learns the address and state once listening.
async fn run_with(
    cfg: ServeConfig,
    stop: StopSignal,
    on_bound: impl FnOnce(std::net::SocketAddr, Arc<AppState>),
) -> anyhow::Result<()> {
    let mut started = Started::default();
    let listener = match start(&cfg, &stop, &mut started).await {
        Ok(l) => l,
        Err(e) => {
            // Whatever stopped start-up, what it had started is stopped in order.
            started.close().await;
            return Err(e);
        }
    };
    let Started {
        live,
        #[cfg(feature = "ros2")]
        ros,
        logger,
        runtime_dir,
        fleet,
        #[cfg(feature = "bus")]
        bus,
    } = started;
    let (Some(logger), Some(runtime_dir), Some(fleet)) = (logger, runtime_dir, fleet) else {
        anyhow::bail!("start-up ended without its log, runtime folder or robots");
    };
    let addr = listener.local_addr()?;
    #[cfg(not(feature = "bus"))]
    let bus: Option<BusHandle> = None;
    let (state, stopping) = app_state(&cfg, fleet, &logger, bus.clone());
    // The last stages: the bus's and the ROS 2 node's services, on the handlers' state.
    let served: anyhow::Result<()> = async {
        #[cfg(feature = "bus")]
        if let Some(b) = &bus {
            stop.during("serving on the fleet bus", b.serve_local(&state))
                .await??;
        }
        #[cfg(feature = "ros2")]
        if let Some(r) = &ros {
            r.serve(&state)?;
        }
        Ok(())
    }
    .await;
    if let Err(e) = served {
        tracing::info!("start-up abandoned: stopping the robots started so far");
        state.fleet.shutdown(ROBOTS_STOP_TIMEOUT).await;
        #[cfg(feature = "ros2")]
        if let Some(r) = &ros {
            r.shutdown().await;
        }
        #[cfg(feature = "bus")]
        if let Some(b) = &bus {
            b.close().await;
        }
        drop(state);
        let _ = logger.finish();
        if let Some(l) = live {
            l.stop();
        }
        let _ = std::fs::remove_dir_all(&runtime_dir);
        return Err(e);
    }
    // A log that stops (or starts again) being written is news on every robot's stream.
    let mut log_error = logger.error_watch();
    let weak = Arc::downgrade(&state);
    tokio::spawn(async move {
        while log_error.changed().await.is_ok() {
            let now = log_error.borrow_and_update().clone();
            let Some(state) = weak.upgrade() else { break };
            let (level, message) = match now {
                Some(e) => (log::item::Level::Error, e),
                None => (
                    log::item::Level::Info,
                    "the MCAP log is written again, in a new file".to_string(),
                ),
            };
            for r in state.fleet.robots.values() {
                r.daemon_event(level, message.clone());
            }
        }
    });
    tracing::info!(%addr, "HTTP API on http://{addr}/api/v1/robots");
    on_bound(addr, state.clone());
    let fleet_state = state.clone();
    #[cfg(feature = "ros2")]
    let ros_at_stop = ros.clone();
    let stop = async move {
        // Caught since start-up began: a signal that came before this is polled is not lost.
        stop.wait().await;
        // Robots first: nothing the HTTP side still does may delay their stop.
        tracing::info!("shutting down: stopping the robots");
        fleet_state.fleet.shutdown(ROBOTS_STOP_TIMEOUT).await;
        // Then the ROS 2 node, before the HTTP connections' drain, so ROS 2's graph
        // forgets it at once.
        #[cfg(feature = "ros2")]
        if let Some(r) = ros_at_stop {
            r.shutdown().await;
        }
        // Event streams never end by themselves; this ends them.
        let _ = stopping.send(true);
    };
    let service = app(state.clone(), &cfg, addr);
    // `stop` has stopped the robots by the time connections are drained
    // (that drain is capped), so nothing left open on the HTTP side delays it.
    conn::serve(listener, service, cfg.limits, stop).await;
    #[cfg(feature = "bus")]
    if let Some(bus) = bus {
        bus.close().await;
    }
    tracing::info!("shutting down: finishing the MCAP file");
    drop(state);
    let dropped = logger.dropped();
    logger.finish()?;
    if dropped > 0 {
        tracing::warn!(
            dropped,
            "log items dropped because the disk could not keep up"
        );
    }
    if let Some(l) = live {
        l.stop();
    }
    let _ = std::fs::remove_dir_all(&runtime_dir);
    Ok(())
}

/// Start-up up to the bound listener, each stage raced against `stop`; what it started
/// goes into `started` as it goes, for the caller to undo if it fails.
async fn start(
    cfg: &ServeConfig,
    stop: &StopSignal,
    started: &mut Started,
) -> anyhow::Result<tokio::net::TcpListener> {
    if let Some(addr) = cfg.foxglove {
        match stop
            .during(
                "starting the Foxglove live view",
                live::LiveView::start(addr, cfg.web.clone()),
            )
            .await?
        {
            Ok(l) => {
                tracing::info!(addr = %l.addr(), "Foxglove live view: open Foxglove and connect to ws://{}", l.addr());
                println!("live view on ws://{}", l.addr());
                started.live = Some(l);
            }
            Err(e) => {
                // The API and the logs matter more than the live view: carry on without it.
                tracing::warn!("{e:#}; continuing without the live view");
            }
        }
    }
    let mut feeds: Vec<log::writer::LiveFeed> = Vec::new();
    if let Some(l) = &started.live {
        feeds.push(log::writer::LiveFeed {
            format: log::LogFormat::Foxglove,
            sink: l.clone(),
        });
    }
    #[cfg(feature = "ros2")]
    if let Some(r) = &cfg.ros2 {
        let (r, robots) = (r.clone(), cfg.robots.clone());
        let node = stop
            .during_blocking("starting the ROS 2 node", move || {
                ros2::RosNode::start(&r, &robots)
            })
            .await?;
        feeds.push(log::writer::LiveFeed {
            format: log::LogFormat::Ros2,
            sink: node.clone(),
        });
        started.ros = Some(node);
    }
    let log_cfg = cfg.clone();
    let logger = stop
        .during_blocking("opening the MCAP log", move || start_log(&log_cfg, feeds))
        .await?;
    tracing::info!(file = %logger.current_file(), dir = %cfg.log_dir.display(), "logging to MCAP");
    let logger = started.logger.insert(logger);
    clean_stale_runtime_dirs(&std::env::temp_dir());
    let runtime_dir = std::env::temp_dir().join(format!("hilare-{}", std::process::id()));
    std::fs::create_dir_all(&runtime_dir)
        .with_context(|| format!("cannot create {}", runtime_dir.display()))?;
    started.runtime_dir = Some(runtime_dir.clone());
    // Robot by robot, so a stop among many (a thousand emulated ones take seconds)
    // ends start-up at once, with those started so far stopped.
    let fleet = started.fleet.insert(Fleet {
        robots: Default::default(),
    });
    let plans = plan_cache::PlanCache::open(cfg.log_dir.join("plans"));
    for c in &cfg.robots {
        if let Some(by) = stop.fired() {
            return Err(Interrupted {
                stage: "starting the robots",
                by,
            }
            .into());
        }
        let r = FleetRobot::spawn(
            c.clone(),
            &runtime_dir,
            logger.sender(),
            logger.current_file_handle(),
            plans.clone(),
            &cfg.log_dir.join("runs"),
        )?;
        tracing::info!(robot = %r.config.id, kind = ?r.config.kind, "serving robot");
        // Advertised now, so a client connected before the first message misses nothing.
        if let Some(l) = &started.live {
            l.advertise_robot(&r.config.id);
        }
        fleet.robots.insert(c.id.clone(), r);
        tokio::task::yield_now().await;
    }
    let listener = stop
        .during(
            "binding the HTTP port",
            tokio::net::TcpListener::bind(cfg.listen),
        )
        .await?
        .with_context(|| format!("cannot listen on {}", cfg.listen))?;
    #[cfg(feature = "bus")]
    if let Some(b) = &cfg.bus {
        let ids = fleet.robots.keys().cloned().collect();
        let port = listener.local_addr()?.port();
        let bus = stop
            .during("joining the fleet bus", bus::Bus::open(b, ids, port))
            .await??;
        tracing::info!(name = %bus.host, "on the fleet bus (Zenoh)");
        started.bus = Some(bus);
    }
    Ok(listener)
}

/// Opens the MCAP files `cfg` asks for; `live` gets what is logged as well.
pub(crate) fn start_log(
    cfg: &ServeConfig,
    live: Vec<log::writer::LiveFeed>,
) -> anyhow::Result<McapLogger> {
    let names = ros_name::RosNames::new(
        cfg.robots
            .iter()
            .map(|r| (r.id.clone(), r.ros_name.clone())),
    );
    McapLogger::start_formats(
        &cfg.log_dir,
        &cfg.log_formats,
        names,
        cfg.rotate_bytes,
        cfg.rotate_age,
        live,
        cfg.log_flush,
    )
}

/// Starts `cfg`'s robots, logging to `logger`; an emulated robot's pty goes in `runtime_dir`.
/// (The daemon itself starts them one by one, between looks at its stop.)
#[cfg(test)]
pub(crate) fn start_fleet(
    cfg: &ServeConfig,
    logger: &McapLogger,
    runtime_dir: &std::path::Path,
) -> anyhow::Result<Fleet> {
    Fleet::start(
        &cfg.robots,
        runtime_dir,
        logger.sender(),
        logger.current_file_handle(),
        plan_cache::PlanCache::open(cfg.log_dir.join("plans")),
        &cfg.log_dir.join("runs"),
    )
}

/// The handlers' state, and the sender that ends the open event streams when it turns true.
pub(crate) fn app_state(
    cfg: &ServeConfig,
    fleet: Fleet,
    logger: &McapLogger,
    bus: Option<BusHandle>,
) -> (Arc<AppState>, tokio::sync::watch::Sender<bool>) {
    let (stopping, shutdown) = tokio::sync::watch::channel(false);
    let state = Arc::new(AppState {
        fleet,
        log_dir: cfg.log_dir.clone(),
        token: cfg.token.clone(),
        log_dropped: logger.dropped_handle(),
        log_lost: logger.lost_handle(),
        log_error: logger.error_watch(),
        shutdown,
        remote: remote(bus),
    });
    (state, stopping)
}

/// The daemon's place on the fleet bus, in a build that has one.
#[cfg(feature = "bus")]
pub(crate) type BusHandle = Arc<bus::Bus>;

/// A build without the fleet bus has no place on one: no value of it exists.
#[cfg(not(feature = "bus"))]
#[derive(Clone)]
pub(crate) enum BusHandle {}

/// What the API hands what this daemon does not hold: the bus, on one.
#[cfg(feature = "bus")]
fn remote(bus: Option<BusHandle>) -> Arc<dyn api::Remote> {
    Arc::new(bus::forward::Forwarder { bus })
}

/// Without the bus everything is this daemon's.
#[cfg(not(feature = "bus"))]
fn remote(_bus: Option<BusHandle>) -> Arc<dyn api::Remote> {
    Arc::new(api::Alone)
}

/// What the listener serves when bound to `bound`: the API behind every check of [`guard`].
pub(crate) fn app(
    state: Arc<AppState>,
    cfg: &ServeConfig,
    bound: std::net::SocketAddr,
) -> axum::Router {
    let guard = guard::Guard {
        bound,
        web: cfg.web.clone(),
        body_timeout: cfg.limits.body_timeout,
    };
    guard::protect(api::router(state), guard)
}

/// How long shutdown waits for every robot to confirm its stop.
const ROBOTS_STOP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);

/// Removes the `hilare-PID` runtime directories that daemons killed outright left in `tmp`.
///
/// Only those whose process is gone: a live one (another daemon, or a pid
/// reused since) is left alone.
pub(crate) fn clean_stale_runtime_dirs(tmp: &std::path::Path) {
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return;
    };
    for e in entries.filter_map(Result::ok) {
        let name = e.file_name();
        let Some(pid) = name
            .to_str()
            .and_then(|n| n.strip_prefix("hilare-"))
            .and_then(|p| p.parse::<i32>().ok())
            .filter(|&p| p > 0)
        else {
            continue;
        };
        let gone = matches!(
            nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None),
            Err(nix::errno::Errno::ESRCH)
        );
        if gone && e.file_type().is_ok_and(|t| t.is_dir()) {
            match std::fs::remove_dir_all(e.path()) {
                Ok(()) => {
                    tracing::info!(dir = %e.path().display(), "removed the runtime directory of a daemon that is gone")
                }
                Err(err) => {
                    tracing::warn!(dir = %e.path().display(), "cannot remove a stale runtime directory: {err}")
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn only_the_runtime_dirs_of_dead_daemons_are_removed() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dead = tmp.path().join("hilare-999999999");
        let alive = tmp.path().join(format!("hilare-{}", std::process::id()));
        let other = tmp.path().join("hilare-notes");
        for d in [&dead, &alive, &other] {
            std::fs::create_dir(d).expect("mkdir");
            std::fs::write(d.join("sim-1"), "").expect("a pty link");
        }
        super::clean_stale_runtime_dirs(tmp.path());
        assert!(!dead.exists(), "a killed daemon's directory is removed");
        assert!(alive.exists(), "a running daemon's directory is kept");
        assert!(other.exists(), "what is not ours is kept");
    }
}
