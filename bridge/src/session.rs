//! Zenoh session set-up from the command line, shared by every equibridge command, in the
//! style of zenoh's examples: `-c FILE`, `--cfg KEY:VALUE`, `-m`, `-e`, `-l`,
//! `--no-multicast-scouting`, plus `--prefix` for the key space.

use crate::error::BridgeError;
use crate::keys::{KeySpace, DEFAULT_PREFIX};
use std::path::PathBuf;
use zenoh::{Config, Session};

/// Port of the default one-machine rendezvous (see [`ZenohArgs::open`]).
pub const RENDEZVOUS_PORT: u16 = 7447;

/// Zenoh's limit on a reassembled message.
const MAX_MESSAGE_KEY: &str = "transport/link/rx/max_message_size";
const ZENOH_DEFAULT_MAX_MESSAGE: &str = "1073741824";
/// The protocol's cap ([`crate::codec::DEFAULT_MAX_MESSAGE`]) and room for Zenoh's headers.
pub const ZENOH_MAX_MESSAGE: usize = crate::codec::DEFAULT_MAX_MESSAGE + (1 << 20);

/// Zenoh flags every subcommand takes.
#[derive(clap::Args, Clone, Debug, Default, PartialEq)]
pub struct ZenohArgs {
    /// A Zenoh configuration file (JSON5), e.g. configs/zenoh/peer.json5.
    #[arg(
        id = "zenoh_config",
        short = 'c',
        long = "zenoh-config",
        value_name = "FILE"
    )]
    pub config: Option<PathBuf>,
    /// Zenoh mode.
    #[arg(short = 'm', long, value_parser = ["peer", "client", "router"])]
    pub mode: Option<String>,
    /// Endpoints to connect to, e.g. tcp/10.0.0.2:7447 (repeatable).
    #[arg(short = 'e', long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(short = 'l', long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Disable multicast scouting.
    #[arg(long)]
    pub no_multicast_scouting: bool,
    /// Any Zenoh configuration key, as KEY:VALUE with a JSON5 value (repeatable), e.g.
    /// --cfg 'transport/shared_memory/enabled:false'.
    #[arg(long = "cfg", value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
    /// Key-space prefix shared by every node of an experiment.
    #[arg(long, default_value = DEFAULT_PREFIX, env = "EQUIBRIDGE_PREFIX")]
    pub prefix: String,
}

/// File paths a Zenoh configuration may hold, resolved against the configuration file's
/// folder when relative (Zenoh itself reads them relative to the working directory, so a
/// config would work only from the folder it was written for).
const PATH_KEYS: [&str; 6] = [
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
    "transport/auth/usrpwd/dictionary_file",
];

fn resolve_paths(config: &mut Config, base: &std::path::Path) -> Result<(), String> {
    for key in PATH_KEYS {
        let Ok(json) = config.get_json(key) else {
            continue;
        };
        let Ok(serde_json::Value::String(p)) = serde_json::from_str(&json) else {
            continue;
        };
        let path = std::path::Path::new(&p);
        if path.is_relative() {
            let full = base.join(path);
            let v = serde_json::to_string(&full.to_string_lossy()).map_err(|e| e.to_string())?;
            config
                .insert_json5(key, &v)
                .map_err(|e| format!("{key}: {e}"))?;
        }
    }
    Ok(())
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".to_string())
}

impl ZenohArgs {
    /// A loopback-only profile for tests: no scouting, only `tcp/127.0.0.1`.
    pub fn loopback(prefix: &str, listen_port: Option<u16>, connect_ports: &[u16]) -> Self {
        ZenohArgs {
            mode: Some("peer".into()),
            listen: listen_port
                .map(|p| vec![format!("tcp/127.0.0.1:{p}")])
                .unwrap_or_default(),
            connect: connect_ports
                .iter()
                .map(|p| format!("tcp/127.0.0.1:{p}"))
                .collect(),
            no_multicast_scouting: true,
            prefix: prefix.into(),
            ..Default::default()
        }
    }

    pub fn key_space(&self) -> Result<KeySpace, BridgeError> {
        Ok(KeySpace::new(&self.prefix)?)
    }

    /// The flags as command-line arguments, to start child processes on the same network.
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(c) = &self.config {
            a.extend(["-c".into(), c.display().to_string()]);
        }
        if let Some(m) = &self.mode {
            a.extend(["-m".into(), m.clone()]);
        }
        for e in &self.connect {
            a.extend(["-e".into(), e.clone()]);
        }
        for l in &self.listen {
            a.extend(["-l".into(), l.clone()]);
        }
        if self.no_multicast_scouting {
            a.push("--no-multicast-scouting".into());
        }
        for c in &self.cfg {
            a.extend(["--cfg".into(), c.clone()]);
        }
        a.extend(["--prefix".into(), self.prefix.clone()]);
        a
    }

    /// The Zenoh configuration these flags describe.
    pub fn to_config(&self) -> Result<Config, BridgeError> {
        let cfg_err = |e: zenoh::Error| BridgeError::Config(e.to_string());
        let mut config = match &self.config {
            Some(path) => {
                let mut c = Config::from_file(path)
                    .map_err(|e| BridgeError::Config(format!("{}: {e}", path.display())))?;
                resolve_paths(&mut c, path.parent().unwrap_or(std::path::Path::new(".")))
                    .map_err(|e| BridgeError::Config(format!("{}: {e}", path.display())))?;
                c
            }
            None => Config::default(),
        };
        self.rewrite_acl_prefix(&mut config)?;
        if let Some(mode) = &self.mode {
            config
                .insert_json5("mode", &format!("{mode:?}"))
                .map_err(cfg_err)?;
        }
        if !self.connect.is_empty() {
            config
                .insert_json5("connect/endpoints", &json_list(&self.connect))
                .map_err(cfg_err)?;
        }
        if !self.listen.is_empty() {
            config
                .insert_json5("listen/endpoints", &json_list(&self.listen))
                .map_err(cfg_err)?;
        }
        if self.no_multicast_scouting {
            config
                .insert_json5("scouting/multicast/enabled", "false")
                .map_err(cfg_err)?;
        }
        // Zenoh's clients try their router once and give up. Nodes of one experiment are
        // often started together, so a client here keeps trying for a while unless the user
        // chose a connect timeout.
        if config
            .get_json("connect/timeout_ms")
            .is_ok_and(|v| v == "null")
        {
            config
                .insert_json5(
                    "connect/timeout_ms",
                    &format!("{{ router: -1, peer: -1, client: {CLIENT_CONNECT_TIMEOUT_MS} }}"),
                )
                .map_err(cfg_err)?;
        }
        // Zenoh reassembles messages up to 1 GiB by default, so a peer could make every node
        // buffer far more than the protocol's cap before the codec sees a byte. Unless the
        // user chose a limit, reassembly stops just above the cap.
        if config
            .get_json(MAX_MESSAGE_KEY)
            .is_ok_and(|v| v == ZENOH_DEFAULT_MAX_MESSAGE)
        {
            config
                .insert_json5(MAX_MESSAGE_KEY, &ZENOH_MAX_MESSAGE.to_string())
                .map_err(cfg_err)?;
        }
        for kv in &self.cfg {
            let (k, v) = kv
                .split_once(':')
                .ok_or_else(|| BridgeError::Config(format!("--cfg {kv:?}: expected KEY:VALUE")))?;
            config
                .insert_json5(k, v)
                .map_err(|e| BridgeError::Config(format!("--cfg {kv:?}: {e}")))?;
        }
        Ok(config)
    }

    /// Access-control rules are written for the default prefix: a node started with another
    /// `--prefix` applies them to its own key space instead (as users expect of one flag).
    fn rewrite_acl_prefix(&self, config: &mut Config) -> Result<(), BridgeError> {
        let prefix = self.prefix.trim_end_matches('/');
        if prefix == DEFAULT_PREFIX {
            return Ok(());
        }
        let Ok(rules) = config.get_json("access_control/rules") else {
            return Ok(());
        };
        let mut rules: serde_json::Value = serde_json::from_str(&rules)
            .map_err(|e| BridgeError::Config(format!("access_control/rules: {e}")))?;
        let Some(list) = rules.as_array_mut() else {
            return Ok(());
        };
        for rule in list {
            if let Some(keys) = rule.get_mut("key_exprs").and_then(|k| k.as_array_mut()) {
                for k in keys {
                    if let Some(rest) = k.as_str().and_then(|t| t.strip_prefix(DEFAULT_PREFIX)) {
                        *k = serde_json::Value::String(format!("{prefix}{rest}"));
                    }
                }
            }
        }
        config
            .insert_json5("access_control/rules", &rules.to_string())
            .map_err(|e| BridgeError::Config(format!("access_control/rules: {e}")))
    }

    /// Whether the user said anything about where this node listens or connects.
    fn has_topology(&self) -> bool {
        self.config.is_some()
            || !self.connect.is_empty()
            || !self.listen.is_empty()
            || self.mode.as_deref().is_some_and(|m| m != "peer")
            || self
                .cfg
                .iter()
                .any(|c| c.starts_with("listen") || c.starts_with("connect"))
    }

    /// Opens the session. Without any topology flag, nodes on one machine find each other with
    /// no multicast (which containers and CI often lack): the first node listens on
    /// `tcp/127.0.0.1:7447`, later ones connect to it and listen on an ephemeral port, and
    /// Zenoh's gossip introduces them to each other.
    pub async fn open(&self) -> Result<Session, BridgeError> {
        let config = self.to_config()?;
        if self.has_topology() {
            let secured = [
                "transport/link/tls/root_ca_certificate",
                "transport/auth/usrpwd/user",
            ]
            .iter()
            .any(|k| config.get_json(k).is_ok_and(|v| v != "null"));
            return zenoh::open(config).await.map_err(|e| {
                // Zenoh reports a refused certificate or password as a connect timeout.
                if secured {
                    BridgeError::Zenoh(format!(
                        "{e} (with TLS or a user/password: does the router's certificate name the host or address you connect to (scripts/certs), and are this user and password in its users file?)"
                    ))
                } else {
                    BridgeError::zenoh(e)
                }
            });
        }
        let rendezvous = format!("tcp/127.0.0.1:{RENDEZVOUS_PORT}");
        let mut first = config.clone();
        first
            .insert_json5(
                "listen/endpoints",
                &json_list(std::slice::from_ref(&rendezvous)),
            )
            .map_err(|e| BridgeError::Config(e.to_string()))?;
        match zenoh::open(first).await {
            Ok(s) => Ok(s),
            Err(e) => {
                tracing::debug!("rendezvous port taken ({e}); connecting to it instead");
                let mut later = config;
                later
                    .insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#)
                    .and_then(|_| {
                        later.insert_json5("connect/endpoints", &json_list(&[rendezvous]))
                    })
                    .map_err(|e| BridgeError::Config(e.to_string()))?;
                zenoh::open(later).await.map_err(BridgeError::zenoh)
            }
        }
    }
}

/// A TCP port on 127.0.0.1 that was free a moment ago, for tests and local tools that start
/// several nodes.
///
/// It is drawn below the kernel's ephemeral range on purpose: a port from `bind(0)` lies inside
/// that range, and until the node meant to listen on it has bound it, any other process's
/// `bind(0)` (a Zenoh peer's default `tcp/[::]:0` listener, say) may take it — then the
/// listener fails and a client meant for it reaches a stranger.
pub fn free_tcp_port() -> std::io::Result<u16> {
    use rand::Rng;
    let low = ephemeral_range_start().unwrap_or(32768);
    if low > PRIVATE_PORTS_FROM {
        let mut rng = rand::thread_rng();
        for _ in 0..256 {
            let port = rng.gen_range(PRIVATE_PORTS_FROM..low);
            if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
                return Ok(port);
            }
        }
    }
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// How long a client keeps trying to reach its router at start (Zenoh's default is one try).
pub const CLIENT_CONNECT_TIMEOUT_MS: i64 = 10_000;

/// Below the usual registered services (Zenoh's 7447 included) and above the ones that need root.
const PRIVATE_PORTS_FROM: u16 = 20000;

/// The first port of the kernel's ephemeral range (Linux); `None` elsewhere.
fn ephemeral_range_start() -> Option<u16> {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        z: ZenohArgs,
    }

    #[test]
    fn free_ports_avoid_the_ephemeral_range() {
        let low = ephemeral_range_start().unwrap_or(32768);
        let ports: Vec<u16> = (0..20).map(|_| free_tcp_port().unwrap()).collect();
        for p in &ports {
            assert!(
                (PRIVATE_PORTS_FROM..low).contains(p),
                "{p} outside the private range"
            );
        }
        let mut distinct = ports.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert!(distinct.len() > 15, "draws repeat: {ports:?}");
    }

    #[test]
    fn flags_become_config() {
        let cli = Cli::parse_from([
            "x",
            "-m",
            "client",
            "-e",
            "tcp/127.0.0.1:9000",
            "-l",
            "tcp/127.0.0.1:9001",
            "--no-multicast-scouting",
            "--cfg",
            "transport/shared_memory/enabled:false",
            "--prefix",
            "lab/v1",
        ]);
        let c = cli.z.to_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        assert!(c
            .get_json("connect/endpoints")
            .unwrap()
            .contains("127.0.0.1:9000"));
        assert!(c
            .get_json("listen/endpoints")
            .unwrap()
            .contains("127.0.0.1:9001"));
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(
            c.get_json("transport/shared_memory/enabled").unwrap(),
            "false"
        );
        assert_eq!(cli.z.key_space().unwrap().prefix(), "lab/v1");
        // Reassembly stops just above the protocol's cap, unless the user says otherwise.
        assert_eq!(
            c.get_json(MAX_MESSAGE_KEY).unwrap(),
            ZENOH_MAX_MESSAGE.to_string()
        );
        let own = ZenohArgs {
            cfg: vec![format!("{MAX_MESSAGE_KEY}:1000000")],
            ..Default::default()
        };
        assert_eq!(
            own.to_config().unwrap().get_json(MAX_MESSAGE_KEY).unwrap(),
            "1000000"
        );
        // The flags survive a trip through to_args, so child processes join the same network.
        let again = Cli::parse_from(std::iter::once("x".to_string()).chain(cli.z.to_args()));
        assert_eq!(again.z, cli.z);
    }

    #[test]
    fn bad_cfg_is_a_clear_error() {
        let z = ZenohArgs {
            cfg: vec!["no-colon".into()],
            ..Default::default()
        };
        assert!(z.to_config().unwrap_err().to_string().contains("KEY:VALUE"));
        let z = ZenohArgs {
            config: Some("/nonexistent.json5".into()),
            ..Default::default()
        };
        assert!(z
            .to_config()
            .unwrap_err()
            .to_string()
            .contains("nonexistent"));
    }
}
