//! The robots the daemon serves: one session task and one event task each,
//! so one robot's dead link never stalls another, nor the HTTP server.
//!
//! One file per concern: `view` is what the API shows, `history` the SSE
//! replay, `state` the robot's state machine (a pure function of events,
//! tested without a robot), `runs` run bookkeeping, `upload` upload
//! orchestration, and `robot` the shell that feeds the state machine its
//! session's events and carries out what it decides.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::oneshot;

use super::config::RobotConfig;
use super::log::writer::LogSender;
use super::plan_cache::PlanCache;
use crate::driver::session::SessionCommand;

mod history;
mod losses;
mod robot;
mod run_store;
mod runs;
mod state;
#[cfg(test)]
mod truth_sim;
mod upload;
mod view;

pub(crate) use robot::{FleetRobot, RobotError};
pub(crate) use runs::{Missing, RUNS_KEPT};
#[cfg(any(feature = "bench", feature = "ros2"))]
pub(crate) use view::LinkStateView;
pub(crate) use view::{PlanView, RobotView, RunView, StreamEvent, UploadStateView, UploadView};

/// How long, past the robots' stop, shutdown waits for their run records to be written.
const RUNS_FLUSH_TIMEOUT: Duration = Duration::from_secs(2);

/// All robots, by id.
pub struct Fleet {
    /// The robots.
    pub robots: BTreeMap<String, Arc<FleetRobot>>,
}

impl Fleet {
    /// Starts every configured robot.
    pub fn start(
        configs: &[RobotConfig],
        runtime_dir: &Path,
        log: LogSender,
        log_file: Arc<Mutex<String>>,
        plans: PlanCache,
        runs_dir: &Path,
    ) -> anyhow::Result<Self> {
        let mut robots = BTreeMap::new();
        for c in configs {
            let r = FleetRobot::spawn(
                c.clone(),
                runtime_dir,
                log.clone(),
                log_file.clone(),
                plans.clone(),
                runs_dir,
            )?;
            robots.insert(c.id.clone(), r);
        }
        Ok(Self { robots })
    }

    /// A robot by id.
    pub fn get(&self, id: &str) -> Option<&Arc<FleetRobot>> {
        self.robots.get(id)
    }

    /// Ends every robot's session, each stopping its robot first unless its
    /// `on_shutdown` says `continue`; waits at most `timeout` for them all.
    pub async fn shutdown(&self, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        // All at once: one robot that does not answer must not hold up the others' stop.
        let mut all = tokio::task::JoinSet::new();
        for r in self.robots.values() {
            let r = r.clone();
            all.spawn(async move {
                let (done, wait) = oneshot::channel();
                let sent = tokio::time::timeout_at(
                    deadline,
                    r.commands.send(SessionCommand::Shutdown { done }),
                )
                .await;
                let ended = match sent {
                    // A session that already ended has nothing left to stop.
                    Ok(Err(_)) => true,
                    Ok(Ok(())) => tokio::time::timeout_at(deadline, wait).await.is_ok(),
                    Err(_) => false,
                };
                if !ended {
                    tracing::warn!(robot = %r.config.id, "the robot's session did not end in time; it may still be moving");
                }
            });
        }
        while all.join_next().await.is_some() {}
        // Then their run records, runs the stop just ended too, before the daemon goes.
        let mut all = tokio::task::JoinSet::new();
        for r in self.robots.values() {
            let r = r.clone();
            all.spawn(async move { r.flush_runs().await });
        }
        let flushed = tokio::time::timeout_at(deadline + RUNS_FLUSH_TIMEOUT, async {
            while all.join_next().await.is_some() {}
        });
        if flushed.await.is_err() {
            tracing::warn!("the run records were not all written in time");
        }
    }
}
