//! The `[zenoh]` table and `--zenoh*` flags, resolved into a Zenoh configuration.

use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

/// `[zenoh]` in the TOML file.
#[derive(Debug, Default, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// Join the bus (a `[zenoh]` table joins it unless this is `false`).
    pub enabled: Option<bool>,
    /// `peer` (default) or `client` (through a `zenohd` router).
    pub mode: Option<String>,
    /// Endpoints to connect to, e.g. `tcp/10.0.0.2:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Find peers by UDP multicast on the LAN (Zenoh's default: on).
    pub multicast_scouting: Option<bool>,
    /// A full Zenoh configuration (JSON5) for TLS, authentication, routers…;
    /// the keys above override it.
    pub config_file: Option<PathBuf>,
    /// This daemon's name on the bus (default: the host name); unique per daemon.
    pub name: Option<String>,
    /// Seconds a forwarded command may wait for the owning daemon (default 20).
    pub query_timeout_s: Option<f64>,
}

/// What the command line says about the bus.
#[derive(Debug, Default, Clone)]
pub struct ZenohFlags {
    /// `--zenoh`.
    pub enabled: bool,
    /// `--zenoh-connect` (repeatable).
    pub connect: Vec<String>,
    /// `--zenoh-listen` (repeatable).
    pub listen: Vec<String>,
    /// `--zenoh-name`.
    pub name: Option<String>,
    /// `--zenoh-no-multicast`.
    pub no_multicast: bool,
}

/// The bus settings, resolved.
#[derive(Debug, Clone)]
pub struct BusConfig {
    /// `peer` or `client`.
    pub mode: String,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// UDP multicast scouting.
    pub multicast_scouting: Option<bool>,
    /// Full Zenoh configuration to start from.
    pub config_file: Option<PathBuf>,
    /// This daemon's name on the bus.
    pub name: String,
    /// How long a forwarded command may take.
    pub query_timeout: Duration,
}

/// Lease of a Zenoh link: a daemon whose link goes silent this long is gone.
/// Zenoh's default is 10 s; issue 14 wants a dead daemon gone within 2 s.
pub const LEASE_MS: u64 = 1_500;

/// Whether `s` may be one chunk of a key: what a robot id may be, and dots.
pub fn check_name(s: &str) -> Result<(), String> {
    let ok = !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "daemon name {s:?} must be 1 to 64 letters, digits, '-', '_' or '.'; set [zenoh] name or --zenoh-name"
        ))
    }
}

/// The host name as a bus name (letters, digits, '-', '_', '.'), or `hilare`.
pub fn default_name() -> String {
    let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .unwrap_or_default();
    let clean: String = raw
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .take(64)
        .collect();
    if clean.is_empty() {
        "hilare".into()
    } else {
        clean
    }
}

impl BusConfig {
    /// The bus settings, or `None` when the daemon stays off the bus.
    pub fn resolve(
        file: Option<&ZenohSection>,
        flags: &ZenohFlags,
    ) -> anyhow::Result<Option<Self>> {
        let on = flags.enabled
            || !flags.connect.is_empty()
            || !flags.listen.is_empty()
            || file.is_some_and(|f| f.enabled != Some(false));
        if !on {
            return Ok(None);
        }
        let f = file.cloned().unwrap_or_default();
        let mode = f.mode.clone().unwrap_or_else(|| "peer".into());
        anyhow::ensure!(
            mode == "peer" || mode == "client",
            "[zenoh] mode = {mode:?}: use \"peer\" or \"client\""
        );
        let connect = if flags.connect.is_empty() {
            f.connect.clone()
        } else {
            flags.connect.clone()
        };
        let listen = if flags.listen.is_empty() {
            f.listen.clone()
        } else {
            flags.listen.clone()
        };
        for e in connect.iter().chain(&listen) {
            anyhow::ensure!(
                e.parse::<zenoh::config::EndPoint>().is_ok(),
                "[zenoh] endpoint {e:?} is not a Zenoh endpoint; write it as \"tcp/HOST:PORT\""
            );
        }
        let name = flags.name.clone().or(f.name).unwrap_or_else(default_name);
        check_name(&name).map_err(anyhow::Error::msg)?;
        let query_timeout = match f.query_timeout_s {
            None => Duration::from_secs(20),
            Some(s) if s.is_finite() && s > 0.0 && s <= 600.0 => Duration::from_secs_f64(s),
            Some(s) => anyhow::bail!("[zenoh] query_timeout_s = {s} must be in (0, 600]"),
        };
        Ok(Some(Self {
            mode,
            connect,
            listen,
            multicast_scouting: if flags.no_multicast {
                Some(false)
            } else {
                f.multicast_scouting
            },
            config_file: f.config_file,
            name,
            query_timeout,
        }))
    }

    /// The Zenoh configuration: the file's, if any, with these settings over it.
    pub fn zenoh_config(&self) -> anyhow::Result<zenoh::Config> {
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| {
                anyhow::anyhow!("{} is not a valid Zenoh configuration: {e}", p.display())
            })?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| anyhow::anyhow!("Zenoh configuration {key} = {value}: {e}"))
        };
        set(&mut c, "mode", serde_json::to_string(&self.mode)?)?;
        if !self.connect.is_empty() {
            set(
                &mut c,
                "connect/endpoints",
                serde_json::to_string(&self.connect)?,
            )?;
        }
        if !self.listen.is_empty() {
            set(
                &mut c,
                "listen/endpoints",
                serde_json::to_string(&self.listen)?,
            )?;
        }
        if let Some(m) = self.multicast_scouting {
            set(&mut c, "scouting/multicast/enabled", m.to_string())?;
        }
        if self.config_file.is_none() {
            set(&mut c, "transport/link/tx/lease", LEASE_MS.to_string())?;
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_unless_asked_for() {
        assert!(BusConfig::resolve(None, &ZenohFlags::default())
            .expect("valid")
            .is_none());
        let off = ZenohSection {
            enabled: Some(false),
            ..ZenohSection::default()
        };
        assert!(BusConfig::resolve(Some(&off), &ZenohFlags::default())
            .expect("valid")
            .is_none());
    }

    #[test]
    fn flags_override_the_table() {
        let file = ZenohSection {
            connect: vec!["tcp/10.0.0.2:7447".into()],
            listen: vec!["tcp/0.0.0.0:7447".into()],
            name: Some("room-a".into()),
            ..ZenohSection::default()
        };
        let flags = ZenohFlags {
            connect: vec!["tcp/127.0.0.1:7500".into()],
            no_multicast: true,
            ..ZenohFlags::default()
        };
        let c = BusConfig::resolve(Some(&file), &flags)
            .expect("valid")
            .expect("on");
        assert_eq!(c.connect, ["tcp/127.0.0.1:7500"]);
        assert_eq!(c.listen, ["tcp/0.0.0.0:7447"]);
        assert_eq!(c.name, "room-a");
        assert_eq!(c.multicast_scouting, Some(false));
        let z = c.zenoh_config().expect("a Zenoh config");
        assert_eq!(
            z.get_json("connect/endpoints").expect("set"),
            r#"["tcp/127.0.0.1:7500"]"#
        );
        assert_eq!(
            z.get_json("scouting/multicast/enabled").expect("set"),
            "false"
        );
    }

    #[test]
    fn bad_settings_are_refused_with_what_to_write() {
        let bad_mode = ZenohSection {
            mode: Some("router".into()),
            ..ZenohSection::default()
        };
        let e = BusConfig::resolve(Some(&bad_mode), &ZenohFlags::default()).expect_err("refused");
        assert!(e.to_string().contains("\"peer\" or \"client\""), "{e}");
        let bad_endpoint = ZenohFlags {
            connect: vec!["127.0.0.1:7447".into()],
            ..ZenohFlags::default()
        };
        let e = BusConfig::resolve(None, &bad_endpoint).expect_err("refused");
        assert!(e.to_string().contains("tcp/HOST:PORT"), "{e}");
        let bad_name = ZenohFlags {
            enabled: true,
            name: Some("a/b".into()),
            ..ZenohFlags::default()
        };
        assert!(BusConfig::resolve(None, &bad_name).is_err());
    }
}
