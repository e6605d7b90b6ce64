//! The key space: every key expression equibridge uses, built and parsed here and nowhere else.
//!
//! ```text
//! {prefix}/sim/{sim_id}/info        queryable  SimInfo
//! {prefix}/sim/{sim_id}/frames      pub/sub    FrameBundle
//! {prefix}/sim/{sim_id}/action      pub/sub    Action
//! {prefix}/sim/{sim_id}/control     queryable  ControlRequest -> ControlReply
//! {prefix}/sim/{sim_id}/stats       queryable  SimStats (counters)
//! {prefix}/alive/{role}/{id}        liveliness token
//! {prefix}/params/{node_id}/{name}  queryable  read: no payload -> ParamReply
//! {prefix}/params/{node_id}/{name}/set  queryable  ParamRequest -> ParamReply
//! ```

use std::fmt;

/// Default versioned prefix.
pub const DEFAULT_PREFIX: &str = "equibridge/v1";

/// Errors building or parsing keys.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum KeyError {
    #[error("invalid node id {0:?}: expected 1 to 64 characters from [A-Za-z0-9_-]")]
    InvalidId(String),
    #[error("invalid parameter name {0:?}: expected 1 to 64 characters from [A-Za-z0-9_.-]")]
    InvalidParamName(String),
    #[error("invalid prefix {0:?}: expected non-empty '/'-separated chunks without wildcards")]
    InvalidPrefix(String),
    #[error("unknown role {0:?} (expected sim, learner or tool)")]
    UnknownRole(String),
}

fn valid_chunk(s: &str, extra: &[u8]) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || extra.contains(&b))
}

/// A node id: `[A-Za-z0-9_-]{1,64}`, so that it is always exactly one key chunk.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(String);

impl NodeId {
    pub fn new(id: impl Into<String>) -> Result<Self, KeyError> {
        let id = id.into();
        if valid_chunk(&id, &[]) {
            Ok(NodeId(id))
        } else {
            Err(KeyError::InvalidId(id))
        }
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for NodeId {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, KeyError> {
        NodeId::new(s)
    }
}

/// Validates a parameter name (`[A-Za-z0-9_.-]{1,64}`; dots group names, e.g. `loss.lambda2`).
pub fn check_param_name(name: &str) -> Result<(), KeyError> {
    if valid_chunk(name, b".") {
        Ok(())
    } else {
        Err(KeyError::InvalidParamName(name.to_string()))
    }
}

/// What a node is, for its liveliness token.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    Sim,
    Learner,
    /// Command-line tools (`equibridge params`, benchmarks).
    Tool,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Sim => "sim",
            Role::Learner => "learner",
            Role::Tool => "tool",
        }
    }
}

impl std::str::FromStr for Role {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, KeyError> {
        match s {
            "sim" => Ok(Role::Sim),
            "learner" => Ok(Role::Learner),
            "tool" => Ok(Role::Tool),
            other => Err(KeyError::UnknownRole(other.to_string())),
        }
    }
}

/// Per-simulator streams and services.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimKey {
    Info,
    Frames,
    Action,
    Control,
    Stats,
}

impl SimKey {
    fn as_str(self) -> &'static str {
        match self {
            SimKey::Info => "info",
            SimKey::Frames => "frames",
            SimKey::Action => "action",
            SimKey::Control => "control",
            SimKey::Stats => "stats",
        }
    }
}

/// A key under the prefix, parsed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ParsedKey {
    Sim(NodeId, SimKey),
    Alive(Role, NodeId),
    Param(NodeId, String),
    /// A parameter's set key (`…/params/{node}/{name}/set`).
    ParamSet(NodeId, String),
}

/// The key space under one prefix.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KeySpace {
    prefix: String,
}

impl Default for KeySpace {
    fn default() -> Self {
        KeySpace {
            prefix: DEFAULT_PREFIX.to_string(),
        }
    }
}

impl KeySpace {
    pub fn new(prefix: &str) -> Result<Self, KeyError> {
        let p = prefix.trim_end_matches('/');
        let ok = !p.is_empty()
            && p.split('/')
                .all(|c| !c.is_empty() && !c.contains(['*', '$', '?', '#']) && c.is_ascii());
        if ok {
            Ok(KeySpace {
                prefix: p.to_string(),
            })
        } else {
            Err(KeyError::InvalidPrefix(prefix.to_string()))
        }
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    pub fn sim(&self, id: &NodeId, key: SimKey) -> String {
        format!("{}/sim/{}/{}", self.prefix, id, key.as_str())
    }

    /// `{prefix}/sim/*/{key}`: every simulator's `key`.
    pub fn all_sims(&self, key: SimKey) -> String {
        format!("{}/sim/*/{}", self.prefix, key.as_str())
    }

    pub fn alive(&self, role: Role, id: &NodeId) -> String {
        format!("{}/alive/{}/{}", self.prefix, role.as_str(), id)
    }

    /// `{prefix}/alive/{role}/*`.
    pub fn all_alive(&self, role: Role) -> String {
        format!("{}/alive/{}/*", self.prefix, role.as_str())
    }

    pub fn param(&self, node: &NodeId, name: &str) -> Result<String, KeyError> {
        check_param_name(name)?;
        Ok(format!("{}/params/{}/{}", self.prefix, node, name))
    }

    /// `{prefix}/params/{node}/{name}/set`: where a set goes. Reads and sets have keys of their
    /// own so that access control (which sees keys, not payloads) can allow one and not the
    /// other.
    pub fn param_set(&self, node: &NodeId, name: &str) -> Result<String, KeyError> {
        Ok(format!("{}/set", self.param(node, name)?))
    }

    /// `{prefix}/params/{node}/*/set`: the set keys of one node.
    pub fn node_param_sets(&self, node: &NodeId) -> String {
        format!("{}/params/{}/*/set", self.prefix, node)
    }

    /// `{prefix}/params/{node}/*`: all parameters of one node.
    pub fn node_params(&self, node: &NodeId) -> String {
        format!("{}/params/{}/*", self.prefix, node)
    }

    /// A parameter selector from user text: `node/name`, `node/*`, `*/lr` or `*` (all nodes).
    /// Wildcards are passed to Zenoh as they are.
    pub fn param_selector(&self, spec: &str) -> Result<String, KeyError> {
        let (node, name) = spec.split_once('/').unwrap_or((spec, "*"));
        if node != "*" && node != "**" {
            NodeId::new(node)?;
        }
        if name != "*" && name != "**" {
            check_param_name(name)?;
        }
        Ok(format!("{}/params/{}/{}", self.prefix, node, name))
    }

    /// Parses a concrete key under this prefix. `None` for keys outside the prefix or not in
    /// the key space (callers ignore those with a debug log).
    pub fn parse(&self, key: &str) -> Option<ParsedKey> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix('/')?;
        let parts: Vec<&str> = rest.split('/').collect();
        match parts.as_slice() {
            ["sim", id, k] => {
                let k = match *k {
                    "info" => SimKey::Info,
                    "frames" => SimKey::Frames,
                    "action" => SimKey::Action,
                    "control" => SimKey::Control,
                    "stats" => SimKey::Stats,
                    _ => return None,
                };
                Some(ParsedKey::Sim(NodeId::new(*id).ok()?, k))
            }
            ["alive", role, id] => {
                Some(ParsedKey::Alive(role.parse().ok()?, NodeId::new(*id).ok()?))
            }
            ["params", node, name] => {
                check_param_name(name).ok()?;
                Some(ParsedKey::Param(NodeId::new(*node).ok()?, name.to_string()))
            }
            ["params", node, name, "set"] => {
                check_param_name(name).ok()?;
                Some(ParsedKey::ParamSet(
                    NodeId::new(*node).ok()?,
                    name.to_string(),
                ))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_validated() {
        assert!(NodeId::new("ground-0_A").is_ok());
        assert!(NodeId::new("a".repeat(64)).is_ok());
        for bad in ["", "a/b", "a*", "sp ace", "é", &"a".repeat(65)] {
            assert_eq!(
                NodeId::new(bad),
                Err(KeyError::InvalidId(bad.to_string())),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn keys_round_trip() {
        let ks = KeySpace::new("lab/x/v1/").unwrap();
        let id = NodeId::new("g1").unwrap();
        for k in [
            SimKey::Info,
            SimKey::Frames,
            SimKey::Action,
            SimKey::Control,
            SimKey::Stats,
        ] {
            assert_eq!(
                ks.parse(&ks.sim(&id, k)),
                Some(ParsedKey::Sim(id.clone(), k))
            );
        }
        assert_eq!(ks.sim(&id, SimKey::Frames), "lab/x/v1/sim/g1/frames");
        assert_eq!(
            ks.parse(&ks.alive(Role::Learner, &id)),
            Some(ParsedKey::Alive(Role::Learner, id.clone()))
        );
        assert_eq!(
            ks.parse(&ks.param(&id, "loss.lambda2").unwrap()),
            Some(ParsedKey::Param(id.clone(), "loss.lambda2".into()))
        );
        assert_eq!(
            ks.parse(&ks.param_set(&id, "speed").unwrap()),
            Some(ParsedKey::ParamSet(id.clone(), "speed".into()))
        );
        assert_eq!(ks.parse("lab/x/v1/sim/g1/unknown"), None);
        assert_eq!(ks.parse("other/sim/g1/info"), None);
        assert_eq!(ks.parse("lab/x/v1/sim/bad*/info"), None);
    }

    #[test]
    fn prefixes_and_selectors() {
        assert!(KeySpace::new("").is_err());
        assert!(KeySpace::new("a/*/b").is_err());
        assert!(KeySpace::new("a//b").is_err());
        let ks = KeySpace::default();
        assert_eq!(
            ks.param_selector("learner/lr").unwrap(),
            "equibridge/v1/params/learner/lr"
        );
        assert_eq!(
            ks.param_selector("g1").unwrap(),
            "equibridge/v1/params/g1/*"
        );
        assert_eq!(
            ks.param_selector("*/lr").unwrap(),
            "equibridge/v1/params/*/lr"
        );
        assert!(ks.param_selector("bad id/lr").is_err());
        assert!(ks.param(&NodeId::new("n").unwrap(), "a/b").is_err());
    }
}
