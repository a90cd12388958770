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
use self::fleet::Fleet;
use self::log::writer::McapLogger;

/// Runs the daemon until SIGINT or SIGTERM, then finishes the MCAP file.
pub async fn run(cfg: ServeConfig) -> anyhow::Result<()> {
    run_until(cfg, shutdown(), |addr, _| {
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
    let live = match cfg.foxglove {
        Some(addr) => match live::LiveView::start(addr, cfg.web.clone()).await {
            Ok(l) => {
                tracing::info!(addr = %l.addr(), "Foxglove live view: open Foxglove and connect to ws://{}", l.addr());
                println!("live view on ws://{}", l.addr());
                Some(l)
            }
            Err(e) => {
                // The API and the logs matter more than the live view: carry on without it.
                tracing::warn!("{e:#}; continuing without the live view");
                None
            }
        },
        None => None,
    };
    let mut feeds: Vec<log::writer::LiveFeed> = Vec::new();
    if let Some(l) = &live {
        feeds.push(log::writer::LiveFeed {
            format: log::LogFormat::Foxglove,
            sink: l.clone(),
        });
    }
    #[cfg(feature = "ros2")]
    let ros = match &cfg.ros2 {
        Some(r) => {
            let node = ros2::RosNode::start(r, &cfg.robots)?;
            feeds.push(log::writer::LiveFeed {
                format: log::LogFormat::Ros2,
                sink: node.clone(),
            });
            Some(node)
        }
        None => None,
    };
    let logger = start_log(&cfg, feeds)?;
    tracing::info!(file = %logger.current_file(), dir = %cfg.log_dir.display(), "logging to MCAP");
    clean_stale_runtime_dirs(&std::env::temp_dir());
    let runtime_dir = std::env::temp_dir().join(format!("hilare-{}", std::process::id()));
    std::fs::create_dir_all(&runtime_dir)
        .with_context(|| format!("cannot create {}", runtime_dir.display()))?;
    let fleet = start_fleet(&cfg, &logger, &runtime_dir)?;
    for r in fleet.robots.values() {
        tracing::info!(robot = %r.config.id, kind = ?r.config.kind, "serving robot");
        // Advertised now, so a client connected before the first message misses nothing.
        if let Some(l) = &live {
            l.advertise_robot(&r.config.id);
        }
    }
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("cannot listen on {}", cfg.listen))?;
    let addr = listener.local_addr()?;
    #[cfg(feature = "bus")]
    let bus = match &cfg.bus {
        Some(b) => {
            let ids = fleet.robots.keys().cloned().collect();
            let bus = bus::Bus::open(b, ids, addr.port()).await?;
            tracing::info!(name = %bus.host, "on the fleet bus (Zenoh)");
            Some(bus)
        }
        None => None,
    };
    #[cfg(not(feature = "bus"))]
    let bus: Option<BusHandle> = None;
    let (state, stopping) = app_state(&cfg, fleet, &logger, bus.clone());
    #[cfg(feature = "bus")]
    if let Some(bus) = &bus {
        bus.serve_local(&state).await?;
    }
    #[cfg(feature = "ros2")]
    if let Some(r) = &ros {
        r.serve(&state)?;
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
        stop.await;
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

async fn shutdown() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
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
