//! `hilare serve`: robots, HTTP API and MCAP logging in one daemon.

pub mod api;
pub mod config;
pub mod conn;
pub mod fleet;
pub mod guard;
pub mod live;
pub mod mcap_log;
pub mod plan_cache;
pub mod web;

use std::sync::Arc;

use anyhow::Context;

use self::api::AppState;
use self::config::ServeConfig;
use self::fleet::Fleet;
use self::mcap_log::McapLogger;

/// Runs the daemon until SIGINT or SIGTERM, then finishes the MCAP file.
pub async fn run(cfg: ServeConfig) -> anyhow::Result<()> {
    run_until(cfg, shutdown(), |addr, _| {
        // Printed for scripts and tests that asked for port 0.
        println!("listening on http://{addr}");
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
    let logger = McapLogger::start(&cfg.log_dir, cfg.rotate_bytes, cfg.rotate_age, live.clone())?;
    tracing::info!(file = %logger.current_file(), dir = %cfg.log_dir.display(), "logging to MCAP");
    let runtime_dir = std::env::temp_dir().join(format!("hilare-{}", std::process::id()));
    std::fs::create_dir_all(&runtime_dir)
        .with_context(|| format!("cannot create {}", runtime_dir.display()))?;
    let fleet = Fleet::start(
        &cfg.robots,
        &runtime_dir,
        logger.sender(),
        logger.current_file_handle(),
        plan_cache::PlanCache::new(cfg.log_dir.join("plans")),
    )?;
    for r in fleet.robots.values() {
        tracing::info!(robot = %r.config.id, kind = ?r.config.kind, "serving robot");
    }
    let (stopping, shutdown) = tokio::sync::watch::channel(false);
    let state = Arc::new(AppState {
        fleet,
        log_dir: cfg.log_dir.clone(),
        token: cfg.token.clone(),
        log_dropped: logger.dropped_handle(),
        shutdown,
    });
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("cannot listen on {}", cfg.listen))?;
    let addr = listener.local_addr()?;
    tracing::info!(%addr, "HTTP API on http://{addr}/api/v1/robots");
    on_bound(addr, state.clone());
    let fleet_state = state.clone();
    let stop = async move {
        stop.await;
        // Robots first: nothing the HTTP side still does may delay their stop.
        tracing::info!("shutting down: stopping the robots");
        fleet_state.fleet.shutdown(ROBOTS_STOP_TIMEOUT).await;
        // Event streams never end by themselves; this ends them.
        let _ = stopping.send(true);
    };
    let guard = guard::Guard {
        bound: addr,
        web: cfg.web.clone(),
        body_timeout: cfg.limits.body_timeout,
    };
    let app = guard::protect(api::router(state.clone()), guard);
    // `stop` has stopped the robots by the time connections are drained
    // (that drain is capped), so nothing left open on the HTTP side delays it.
    conn::serve(listener, app, cfg.limits, stop).await;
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

/// How long shutdown waits for every robot to confirm its stop.
const ROBOTS_STOP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);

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
