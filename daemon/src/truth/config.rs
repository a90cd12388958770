//! The `[[robots]]` settings of emulation and ground truth, read and checked.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use serde::Deserialize;

use super::emulated::EmulatedTrackerConfig;

/// How an emulated robot's wheels meet the floor (as `hilare simulate` has them).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EmulationConfig {
    /// Largest fraction of a step lost to slip.
    pub slip: f32,
    /// Standard deviation of each step's length, as a fraction of a step.
    pub noise: f32,
    /// Seed of the slip and noise; `None`: one derived from the robot's id.
    pub seed: Option<u64>,
}

impl EmulationConfig {
    /// Checks the values given for robot `id`.
    pub fn resolve(
        id: &str,
        emulated: bool,
        slip: Option<f32>,
        noise: Option<f32>,
        seed: Option<u64>,
    ) -> anyhow::Result<Self> {
        if !emulated && (slip.is_some() || noise.is_some() || seed.is_some()) {
            anyhow::bail!(
                "robot {id:?}: slip, noise and seed are for emulated robots (emulated = true); a real robot's floor is what it is"
            );
        }
        let slip = slip.unwrap_or(0.0);
        anyhow::ensure!(
            slip.is_finite() && (0.0..=1.0).contains(&slip),
            "robot {id:?}: slip = {slip} must be a fraction between 0 and 1"
        );
        let noise = noise.unwrap_or(0.0);
        anyhow::ensure!(
            noise.is_finite() && (0.0..=1.0).contains(&noise),
            "robot {id:?}: noise = {noise} must be a fraction of a step between 0 and 1"
        );
        Ok(Self { slip, noise, seed })
    }
}

/// Where the true poses come from.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// The emulated robot's own world, seen by an emulated tracker.
    Emulated,
    /// A tracker connected to `/api/v1/robots/{id}/ground_truth`.
    Websocket,
    /// A tracker sending one JSON pose a UDP datagram to `port`.
    Udp,
}

/// The `ground_truth` table of a `[[robots]]` entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundTruthToml {
    /// `emulated`, `websocket` or `udp`.
    pub source: SourceKind,
    /// Emulated: poses a second (default 100).
    pub rate_hz: Option<f64>,
    /// Emulated: capture-to-delivery time; others: the latency assumed for
    /// poses that carry no capture time (default 30 for emulated, else 0).
    pub latency_ms: Option<u32>,
    /// Emulated: standard deviation of the position noise, mm (default 0.5).
    pub noise_mm: Option<f32>,
    /// Emulated: standard deviation of the heading noise, rad (default 0.005).
    pub noise_rad: Option<f32>,
    /// Emulated: probability a pose is lost (default 0).
    pub dropout: Option<f64>,
    /// UDP: port to receive on.
    pub port: Option<u16>,
    /// UDP: address to receive on (default 127.0.0.1; `0.0.0.0` for a tracker on another machine).
    pub bind: Option<IpAddr>,
    /// Feed the true pose back to the robot during runs (default false).
    #[serde(default)]
    pub correct: bool,
    /// At most one correction this often, ms (default 1000, at least 100).
    pub correct_period_ms: Option<u32>,
}

/// A resolved ground-truth source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TruthSource {
    /// The emulated tracker.
    Emulated(EmulatedTrackerConfig),
    /// The WebSocket endpoint.
    Websocket,
    /// A UDP socket.
    Udp(SocketAddr),
}

/// A robot's ground truth, resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruthConfig {
    /// Where poses come from.
    pub source: TruthSource,
    /// Latency assumed for poses without a capture time.
    pub latency_ms: u32,
    /// Corrections during runs, at most one this often, if on.
    pub correct_period_ms: Option<u32>,
}

impl GroundTruthToml {
    /// Checks the table of robot `id`.
    pub fn resolve(
        &self,
        id: &str,
        emulated: bool,
        seed: Option<u64>,
    ) -> anyhow::Result<GroundTruthConfig> {
        let emulated_only = [
            ("rate_hz", self.rate_hz.is_some()),
            ("noise_mm", self.noise_mm.is_some()),
            ("noise_rad", self.noise_rad.is_some()),
            ("dropout", self.dropout.is_some()),
        ];
        if self.source != SourceKind::Emulated {
            if let Some((name, _)) = emulated_only.iter().find(|(_, given)| *given) {
                anyhow::bail!(
                    "robot {id:?}: ground_truth.{name} is a setting of the emulated tracker (source = \"emulated\")"
                );
            }
        }
        if self.source != SourceKind::Udp && (self.port.is_some() || self.bind.is_some()) {
            anyhow::bail!("robot {id:?}: ground_truth.port and bind are for source = \"udp\"");
        }
        let latency_ms = self.latency_ms.unwrap_or(match self.source {
            SourceKind::Emulated => 30,
            _ => 0,
        });
        anyhow::ensure!(
            latency_ms <= 10_000,
            "robot {id:?}: ground_truth.latency_ms = {latency_ms} is more than 10 s"
        );
        let source = match self.source {
            SourceKind::Emulated => {
                anyhow::ensure!(
                    emulated,
                    "robot {id:?}: ground_truth source = \"emulated\" needs an emulated robot (emulated = true); a real robot needs a tracker (\"websocket\" or \"udp\")"
                );
                let d = EmulatedTrackerConfig::default();
                let rate_hz = self.rate_hz.unwrap_or(d.rate_hz);
                anyhow::ensure!(
                    rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 1000.0,
                    "robot {id:?}: ground_truth.rate_hz = {rate_hz} must be in (0, 1000]"
                );
                let noise_mm = self.noise_mm.unwrap_or(d.noise_mm);
                anyhow::ensure!(
                    noise_mm.is_finite() && (0.0..=100.0).contains(&noise_mm),
                    "robot {id:?}: ground_truth.noise_mm = {noise_mm} must be between 0 and 100"
                );
                let noise_rad = self.noise_rad.unwrap_or(d.noise_rad);
                anyhow::ensure!(
                    noise_rad.is_finite() && (0.0..=1.0).contains(&noise_rad),
                    "robot {id:?}: ground_truth.noise_rad = {noise_rad} must be between 0 and 1"
                );
                let dropout = self.dropout.unwrap_or(d.dropout);
                anyhow::ensure!(
                    dropout.is_finite() && (0.0..1.0).contains(&dropout),
                    "robot {id:?}: ground_truth.dropout = {dropout} must be a probability below 1"
                );
                TruthSource::Emulated(EmulatedTrackerConfig {
                    rate_hz,
                    latency_ms,
                    noise_mm,
                    noise_rad,
                    dropout,
                    seed: seed.unwrap_or(0).wrapping_mul(31).wrapping_add(17),
                })
            }
            SourceKind::Websocket => TruthSource::Websocket,
            SourceKind::Udp => {
                let port = self.port.ok_or_else(|| {
                    anyhow::anyhow!("robot {id:?}: ground_truth source = \"udp\" needs a port")
                })?;
                TruthSource::Udp(SocketAddr::new(
                    self.bind.unwrap_or(IpAddr::V4(Ipv4Addr::LOCALHOST)),
                    port,
                ))
            }
        };
        let period = self.correct_period_ms.unwrap_or(1000);
        anyhow::ensure!(
            (100..=60_000).contains(&period),
            "robot {id:?}: ground_truth.correct_period_ms = {period} must be between 100 and 60000"
        );
        Ok(GroundTruthConfig {
            source,
            latency_ms,
            correct_period_ms: self.correct.then_some(period),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::config::{RobotKind, ServeConfig, ServeFlags};

    fn resolve(body: &str) -> anyhow::Result<ServeConfig> {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("t.toml");
        std::fs::write(&p, body).expect("write");
        ServeConfig::resolve(&ServeFlags {
            config: Some(p),
            ..ServeFlags::default()
        })
    }

    #[test]
    fn emulated_robots_with_slip_and_their_trackers_are_read_and_checked() {
        let c = resolve(
            "[[robots]]\nid = \"s\"\nemulated = true\nslip = 0.02\nnoise = 0.05\nseed = 1\nground_truth = { source = \"emulated\", rate_hz = 50, noise_mm = 1 }\n",
        )
        .expect("valid");
        let r = &c.robots[0];
        assert_eq!(r.kind, RobotKind::Emulated);
        assert_eq!(
            r.emulation,
            EmulationConfig {
                slip: 0.02,
                noise: 0.05,
                seed: Some(1)
            }
        );
        let g = r.ground_truth.expect("has truth");
        assert_eq!(g.latency_ms, 30, "the emulated tracker's default latency");
        let TruthSource::Emulated(t) = g.source else {
            panic!("{g:?}")
        };
        assert_eq!((t.rate_hz, t.noise_mm, t.dropout), (50.0, 1.0, 0.0));
        let c = resolve(
            "[[robots]]\nid = \"u\"\ndevice = \"/dev/x\"\nground_truth = { source = \"udp\", port = 9870 }\n",
        )
        .expect("valid");
        assert_eq!(
            c.robots[0].ground_truth.map(|g| g.source),
            Some(TruthSource::Udp("127.0.0.1:9870".parse().expect("addr")))
        );
        for (body, says) in [
            ("[[robots]]\nid = \"a\"\n", "no device given"),
            ("[[robots]]\nid = \"a\"\ndevice = \"/dev/x\"\nemulated = true\n", "not both"),
            ("[[robots]]\nid = \"a\"\ndevice = \"/dev/x\"\nslip = 0.1\n", "for emulated robots"),
            ("[[robots]]\nid = \"a\"\nemulated = true\nslip = 1.5\n", "slip = 1.5"),
            (
                "[[robots]]\nid = \"a\"\ndevice = \"/dev/x\"\nground_truth = { source = \"emulated\" }\n",
                "needs an emulated robot",
            ),
            (
                "[[robots]]\nid = \"a\"\nemulated = true\nground_truth = { source = \"udp\" }\n",
                "needs a port",
            ),
            (
                "[[robots]]\nid = \"a\"\nemulated = true\nground_truth = { source = \"websocket\", rate_hz = 5 }\n",
                "ground_truth.rate_hz is a setting of the emulated tracker",
            ),
            (
                "[[robots]]\nid = \"a\"\nemulated = true\nground_truth = { source = \"emulated\", rate_hz = 0 }\n",
                "rate_hz = 0",
            ),
            (
                "[[robots]]\nid = \"a\"\nemulated = true\nground_truth = { source = \"emulated\", dropout = 1 }\n",
                "dropout = 1",
            ),
        ] {
            let e = resolve(body).expect_err(body);
            assert!(format!("{e:#}").contains(says), "{body}: {e:#}");
        }
    }
}
