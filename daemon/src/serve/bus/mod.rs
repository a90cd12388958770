//! The fleet bus (issue 14): daemons on several machines joined over Eclipse
//! Zenoh, so that each lists, drives and streams every robot of the fleet.
//!
//! Each daemon publishes its own robots under `hilare/ROBOT/…` and answers
//! their commands as queryables ([`owner`]); it follows the others' through
//! liveliness tokens and subscriptions ([`Directory`]), and its HTTP API
//! forwards a request for a robot it does not drive to the daemon that does
//! ([`forward`]). The layout is in [`keys`] and docs/fleet.md.

pub mod bench;
pub mod config;
pub mod directory;
pub mod forward;
pub mod keys;
pub mod owner;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::Value;
use tokio::sync::broadcast;
use zenoh::sample::SampleKind;

pub use self::config::{BusConfig, ZenohFlags, ZenohSection};
pub use self::directory::{Directory, Location};

/// One event of a remote robot's stream, as its SSE event.
#[derive(Clone, Debug)]
pub struct RemoteEvent {
    /// SSE event name (`telemetry`, `event`, `link`, `plan`, `run`).
    pub name: String,
    /// The owner's SSE id, when it sent one.
    pub id: Option<u64>,
    /// The JSON object, as the owner's own stream sends it.
    pub data: String,
}

/// A remote robot's stream while clients follow it.
struct RemoteStream {
    tx: broadcast::Sender<RemoteEvent>,
    /// Dropping them undeclares them.
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

/// This daemon's place on the bus.
pub struct Bus {
    /// The Zenoh session.
    pub session: zenoh::Session,
    /// This daemon's name on the bus.
    pub host: String,
    /// Longest a forwarded request waits for its answer.
    pub query_timeout: Duration,
    dir: Mutex<Directory>,
    streams: Mutex<HashMap<String, RemoteStream>>,
    tasks: Mutex<Vec<tokio::task::JoinHandle<()>>>,
    tokens: Mutex<Vec<zenoh::liveliness::LivelinessToken>>,
}

/// Items a slow SSE client of a remote robot may lag behind before it skips some.
const STREAM_DEPTH: usize = 256;

fn zerr(what: &str) -> impl FnOnce(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

impl Bus {
    /// Joins the bus and starts following the other daemons.
    pub async fn open(cfg: &BusConfig, local: Vec<String>) -> anyhow::Result<Arc<Self>> {
        let session = zenoh::open(cfg.zenoh_config()?)
            .await
            .map_err(zerr("cannot join the Zenoh bus"))?;
        let bus = Arc::new(Self {
            session,
            host: cfg.name.clone(),
            query_timeout: cfg.query_timeout,
            dir: Mutex::new(Directory::new(&cfg.name, local)),
            streams: Mutex::new(HashMap::new()),
            tasks: Mutex::new(Vec::new()),
            tokens: Mutex::new(Vec::new()),
        });
        bus.follow().await?;
        Ok(bus)
    }

    fn dir(&self) -> std::sync::MutexGuard<'_, Directory> {
        self.dir.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Where robot `id` is.
    pub fn locate(&self, id: &str) -> Location {
        self.dir().locate(id)
    }

    /// The remote robots, for the robot list.
    pub fn remote_entries(&self) -> Vec<Value> {
        self.dir().remote_entries()
    }

    /// The daemons claiming `id` besides `host`.
    pub fn clash_with(&self, id: &str, host: &str) -> Vec<String> {
        self.dir().clash_with(id, host)
    }

    /// Other daemons that drive at least one robot.
    pub fn hosts(&self) -> std::collections::BTreeSet<String> {
        self.dir().hosts()
    }

    /// Subscribes to a remote robot's stream.
    ///
    /// The bus carries a robot's telemetry to a daemon only while one of its
    /// clients follows it, so that the fleet's traffic grows with the robots
    /// watched, not with robots × daemons; the robot list's pose comes from
    /// the once-a-second state instead.
    pub async fn subscribe(
        self: &Arc<Self>,
        robot: &str,
    ) -> anyhow::Result<broadcast::Receiver<RemoteEvent>> {
        {
            let mut s = self.streams.lock().unwrap_or_else(|e| e.into_inner());
            // Streams nobody follows any more stop coming.
            s.retain(|_, st| st.tx.receiver_count() > 0);
            if let Some(st) = s.get(robot) {
                return Ok(st.tx.subscribe());
            }
        }
        let (tx, rx) = broadcast::channel(STREAM_DEPTH);
        let mut subs = Vec::new();
        for (key, telemetry) in [(keys::telemetry(robot), true), (keys::events(robot), false)] {
            let tx = tx.clone();
            let weak = Arc::downgrade(self);
            let robot = robot.to_string();
            let sub = self
                .session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let Ok(text) = sample.payload().try_to_string() else {
                        return;
                    };
                    // Telemetry (50 Hz) is passed on as it came, not parsed.
                    let name = if telemetry {
                        if let Some(bus) = weak.upgrade() {
                            bus.dir().telemetry(&robot, &text);
                        }
                        "telemetry".to_string()
                    } else {
                        serde_json::from_str::<Value>(&text)
                            .ok()
                            .as_ref()
                            .and_then(|v| v.get("type"))
                            .and_then(Value::as_str)
                            .unwrap_or("event")
                            .to_string()
                    };
                    // No SSE client left: nothing to do.
                    let _ = tx.send(RemoteEvent {
                        name,
                        id: sse_id(sample.attachment()),
                        data: text.into_owned(),
                    });
                })
                .await
                .map_err(zerr("cannot subscribe to the robot's stream"))?;
            subs.push(sub);
        }
        let mut s = self.streams.lock().unwrap_or_else(|e| e.into_inner());
        // Another client may have subscribed meanwhile: one stream per robot.
        if let Some(st) = s.get(robot) {
            return Ok(st.tx.subscribe());
        }
        s.insert(robot.to_string(), RemoteStream { tx, _subs: subs });
        Ok(rx)
    }

    fn fan_out(&self, robot: &str, ev: RemoteEvent) {
        let s = self.streams.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(st) = s.get(robot) {
            // No SSE client of it: nothing to do.
            let _ = st.tx.send(ev);
        }
    }

    fn spawn(&self, task: impl std::future::Future<Output = ()> + Send + 'static) {
        let h = tokio::spawn(task);
        self.tasks.lock().unwrap_or_else(|e| e.into_inner()).push(h);
    }

    /// Liveliness and views of the other daemons' robots.
    async fn follow(self: &Arc<Self>) -> anyhow::Result<()> {
        let s = &self.session;
        let alive = s
            .liveliness()
            .declare_subscriber(keys::ALL_ALIVE)
            .history(true)
            .await
            .map_err(zerr("cannot follow the fleet's liveliness"))?;
        let states = s
            .declare_subscriber(keys::ALL_STATE)
            .await
            .map_err(zerr("cannot follow the fleet's robots"))?;
        let weak = Arc::downgrade(self);
        self.spawn(async move {
            while let Ok(sample) = alive.recv_async().await {
                let Some(bus) = weak.upgrade() else { break };
                let Some((robot, host)) = keys::split_alive(sample.key_expr().as_str()) else {
                    continue;
                };
                match sample.kind() {
                    SampleKind::Put => {
                        if let Some(w) = bus.dir().alive(robot, host) {
                            tracing::warn!("{w}");
                        }
                        if host != bus.host {
                            tracing::info!(robot, host, "robot on the bus");
                            bus.fetch_view(robot.to_string());
                        }
                    }
                    SampleKind::Delete => {
                        if host != bus.host {
                            tracing::info!(robot, host, "robot left the bus");
                            bus.dir().dead(robot, host);
                            bus.fan_out(
                                robot,
                                RemoteEvent {
                                    name: "link".into(),
                                    id: None,
                                    data: serde_json::json!({
                                        "type": "link",
                                        "state": "down",
                                        "error": format!("daemon {host}, which drives this robot, left the bus"),
                                    })
                                    .to_string(),
                                },
                            );
                        }
                    }
                }
            }
        });
        let weak = Arc::downgrade(self);
        self.spawn(async move {
            while let Ok(sample) = states.recv_async().await {
                let Some(bus) = weak.upgrade() else { break };
                bus.take_view(&sample);
            }
        });
        Ok(())
    }

    /// A robot's state sample: its view, with the daemon that drives it.
    fn take_view(&self, sample: &zenoh::sample::Sample) {
        let Some((robot, _)) = keys::split(sample.key_expr().as_str()) else {
            return;
        };
        let Ok(v) = serde_json::from_slice::<Value>(&sample.payload().to_bytes()) else {
            return;
        };
        let Some(host) = v.get("host").and_then(Value::as_str).map(String::from) else {
            return;
        };
        if host != self.host {
            self.dir().set_view(robot, &host, v);
        }
    }

    /// Asks a robot that just appeared for its view, not to wait for its next one.
    fn fetch_view(self: &Arc<Self>, robot: String) {
        let weak = Arc::downgrade(self);
        self.spawn(async move {
            let Some(bus) = weak.upgrade() else { return };
            let Ok(replies) = bus
                .session
                .get(keys::state(&robot))
                .timeout(Duration::from_secs(2))
                .await
            else {
                return;
            };
            drop(bus);
            while let Ok(reply) = replies.recv_async().await {
                let Some(bus) = weak.upgrade() else { return };
                if let Ok(sample) = reply.result() {
                    bus.take_view(sample);
                }
            }
        });
    }

    /// Keeps a liveliness token for as long as the bus is open.
    async fn declare_alive(&self, key: String) -> anyhow::Result<()> {
        let t = self
            .session
            .liveliness()
            .declare_token(key)
            .await
            .map_err(zerr("cannot declare a liveliness token"))?;
        self.tokens
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(t);
        Ok(())
    }

    /// Leaves the bus: the tokens go, so the others drop this daemon's robots at once.
    pub async fn close(&self) {
        for t in std::mem::take(&mut *self.tasks.lock().unwrap_or_else(|e| e.into_inner())) {
            t.abort();
        }
        self.tokens
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clear();
        if let Err(e) = self.session.close().await {
            tracing::warn!("leaving the Zenoh bus: {e}");
        }
    }
}

/// The SSE id an owner attaches to a stream sample (ASCII decimal).
fn sse_id(a: Option<&zenoh::bytes::ZBytes>) -> Option<u64> {
    a?.try_to_string().ok()?.trim().parse().ok()
}
