//! The live-parameter service: a node registers typed parameters; queries on
//! `…/params/{node}/{name}` (wildcards allowed) read them, and a query carrying a value
//! validates and sets one, replying with the new value or a clear error. The owner sees every
//! change through [`ParamStore::subscribe`] and applies it at its next safe point.

use crate::codec::{self, Limits};
use crate::error::BridgeError;
use crate::keys::{check_param_name, KeySpace, NodeId};
use crate::query::{query_all, reply_error, reply_ok, ReplyPayload};
use crate::wire::{ParamKind, ParamReply, ParamRequest, ParamValue, SCHEMA_VERSION};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::broadcast;
use zenoh::key_expr::KeyExpr;
use zenoh::Session;

/// Why a parameter could not be registered or set.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ParamError {
    #[error("no parameter {0:?}")]
    Unknown(String),
    #[error("parameter {name:?} is a {expected}, got {got}")]
    Type {
        name: String,
        expected: &'static str,
        got: String,
    },
    #[error("parameter {name:?}: {value} is outside [{min}, {max}]")]
    OutOfRange {
        name: String,
        value: String,
        min: String,
        max: String,
    },
    #[error("parameter {name:?}: {value:?} is not one of {choices:?}")]
    NotAChoice {
        name: String,
        value: String,
        choices: Vec<String>,
    },
    #[error("invalid parameter name {0:?}")]
    BadName(String),
    #[error("parameter {0:?} is registered twice")]
    Duplicate(String),
}

impl ParamError {
    fn code(&self) -> &'static str {
        match self {
            ParamError::Unknown(_) => "unknown_param",
            ParamError::Type { .. } => "type_mismatch",
            ParamError::OutOfRange { .. } | ParamError::NotAChoice { .. } => "out_of_range",
            ParamError::BadName(_) | ParamError::Duplicate(_) => "bad_request",
        }
    }
}

/// One change, as the owner sees it.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamChange {
    pub name: String,
    pub value: ParamValue,
}

#[derive(Clone, Debug)]
struct Entry {
    value: ParamValue,
    kind: ParamKind,
    description: String,
}

fn kind_name(k: &ParamKind) -> &'static str {
    match k {
        ParamKind::Float { .. } => "float",
        ParamKind::Int { .. } => "integer",
        ParamKind::Bool => "bool",
        ParamKind::Str { .. } => "string",
    }
}

/// Checks `value` against `kind`, coercing integers to floats for float parameters.
fn validate(name: &str, kind: &ParamKind, value: ParamValue) -> Result<ParamValue, ParamError> {
    let type_err = |v: &ParamValue| ParamError::Type {
        name: name.to_string(),
        expected: kind_name(kind),
        got: v.to_string(),
    };
    match (kind, value) {
        (ParamKind::Float { min, max }, v @ (ParamValue::Float(_) | ParamValue::Int(_))) => {
            let x = match v {
                ParamValue::Float(x) => x,
                ParamValue::Int(i) => i as f64,
                _ => unreachable!("matched above"),
            };
            if !x.is_finite() || x < *min || x > *max {
                return Err(ParamError::OutOfRange {
                    name: name.into(),
                    value: x.to_string(),
                    min: min.to_string(),
                    max: max.to_string(),
                });
            }
            Ok(ParamValue::Float(x))
        }
        (ParamKind::Int { min, max }, ParamValue::Int(i)) => {
            if i < *min || i > *max {
                return Err(ParamError::OutOfRange {
                    name: name.into(),
                    value: i.to_string(),
                    min: min.to_string(),
                    max: max.to_string(),
                });
            }
            Ok(ParamValue::Int(i))
        }
        (ParamKind::Bool, v @ ParamValue::Bool(_)) => Ok(v),
        (ParamKind::Str { choices }, ParamValue::Str(s)) => {
            if !choices.is_empty() && !choices.contains(&s) {
                return Err(ParamError::NotAChoice {
                    name: name.into(),
                    value: s,
                    choices: choices.clone(),
                });
            }
            Ok(ParamValue::Str(s))
        }
        (_, v) => Err(type_err(&v)),
    }
}

/// A node's parameters. Cheap to clone; all clones share the values.
#[derive(Clone, Debug)]
pub struct ParamStore {
    inner: Arc<Mutex<BTreeMap<String, Entry>>>,
    changes: broadcast::Sender<ParamChange>,
}

impl Default for ParamStore {
    fn default() -> Self {
        let (changes, _) = broadcast::channel(256);
        ParamStore {
            inner: Arc::default(),
            changes,
        }
    }
}

impl ParamStore {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, Entry>> {
        // Entries are replaced whole under the lock, so a poisoned map is still consistent.
        match self.inner.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        }
    }

    /// Registers a parameter with its initial value, which must itself be valid.
    pub fn register(
        &self,
        name: &str,
        kind: ParamKind,
        value: ParamValue,
        description: &str,
    ) -> Result<(), ParamError> {
        check_param_name(name).map_err(|_| ParamError::BadName(name.into()))?;
        let value = validate(name, &kind, value)?;
        let mut m = self.lock();
        if m.contains_key(name) {
            return Err(ParamError::Duplicate(name.into()));
        }
        m.insert(
            name.to_string(),
            Entry {
                value,
                kind,
                description: description.to_string(),
            },
        );
        Ok(())
    }

    pub fn register_float(
        &self,
        name: &str,
        value: f64,
        min: f64,
        max: f64,
        description: &str,
    ) -> Result<(), ParamError> {
        self.register(
            name,
            ParamKind::Float { min, max },
            ParamValue::Float(value),
            description,
        )
    }

    pub fn register_int(
        &self,
        name: &str,
        value: i64,
        min: i64,
        max: i64,
        description: &str,
    ) -> Result<(), ParamError> {
        self.register(
            name,
            ParamKind::Int { min, max },
            ParamValue::Int(value),
            description,
        )
    }

    pub fn register_bool(
        &self,
        name: &str,
        value: bool,
        description: &str,
    ) -> Result<(), ParamError> {
        self.register(name, ParamKind::Bool, ParamValue::Bool(value), description)
    }

    pub fn register_str(
        &self,
        name: &str,
        value: &str,
        choices: &[&str],
        description: &str,
    ) -> Result<(), ParamError> {
        self.register(
            name,
            ParamKind::Str {
                choices: choices.iter().map(|s| s.to_string()).collect(),
            },
            ParamValue::Str(value.into()),
            description,
        )
    }

    /// Validates and sets a value, notifying subscribers; returns the stored value.
    pub fn set(&self, name: &str, value: ParamValue) -> Result<ParamValue, ParamError> {
        let stored = {
            let mut m = self.lock();
            let e = m
                .get_mut(name)
                .ok_or_else(|| ParamError::Unknown(name.into()))?;
            e.value = validate(name, &e.kind, value)?;
            e.value.clone()
        };
        // Nobody listening is fine: the owner may read values directly instead.
        let _ = self.changes.send(ParamChange {
            name: name.to_string(),
            value: stored.clone(),
        });
        Ok(stored)
    }

    pub fn get(&self, name: &str) -> Option<ParamValue> {
        self.lock().get(name).map(|e| e.value.clone())
    }

    pub fn get_f64(&self, name: &str) -> Option<f64> {
        match self.get(name)? {
            ParamValue::Float(x) => Some(x),
            ParamValue::Int(i) => Some(i as f64),
            _ => None,
        }
    }

    pub fn get_i64(&self, name: &str) -> Option<i64> {
        match self.get(name)? {
            ParamValue::Int(i) => Some(i),
            _ => None,
        }
    }

    pub fn get_bool(&self, name: &str) -> Option<bool> {
        match self.get(name)? {
            ParamValue::Bool(b) => Some(b),
            _ => None,
        }
    }

    pub fn get_str(&self, name: &str) -> Option<String> {
        match self.get(name)? {
            ParamValue::Str(s) => Some(s),
            _ => None,
        }
    }

    /// Every change from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<ParamChange> {
        self.changes.subscribe()
    }

    pub fn names(&self) -> Vec<String> {
        self.lock().keys().cloned().collect()
    }

    fn reply_for(&self, node: &NodeId, name: &str) -> Option<ParamReply> {
        self.lock().get(name).map(|e| ParamReply {
            version: SCHEMA_VERSION,
            node: node.to_string(),
            name: name.to_string(),
            value: e.value.clone(),
            kind: e.kind.clone(),
            description: e.description.clone(),
        })
    }
}

/// Serves a store on `…/params/{node}/*` until dropped.
pub struct ParamServer {
    task: tokio::task::JoinHandle<()>,
}

impl Drop for ParamServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Starts serving `store` for `node`: reads on `…/params/{node}/*`, sets on
/// `…/params/{node}/*/set`.
pub async fn serve(
    session: &Session,
    ks: &KeySpace,
    node: &NodeId,
    store: ParamStore,
) -> Result<ParamServer, BridgeError> {
    let reads = session
        .declare_queryable(ks.node_params(node))
        .await
        .map_err(BridgeError::zenoh)?;
    let sets = session
        .declare_queryable(ks.node_param_sets(node))
        .await
        .map_err(BridgeError::zenoh)?;
    let ks = ks.clone();
    let node = node.clone();
    let task = tokio::spawn(async move {
        loop {
            tokio::select! {
                Ok(q) = reads.recv_async() => handle_query(&ks, &node, &store, &q, false).await,
                Ok(q) = sets.recv_async() => handle_query(&ks, &node, &store, &q, true).await,
                else => break,
            }
        }
    });
    Ok(ParamServer { task })
}

async fn handle_query(
    ks: &KeySpace,
    node: &NodeId,
    store: &ParamStore,
    query: &zenoh::query::Query,
    is_set: bool,
) {
    // The parameter part of the key: `…/{name}` for a read, `…/{name}/set` for a set.
    let query_key = query.key_expr().as_str();
    let name_key = if is_set {
        query_key.strip_suffix("/set").unwrap_or(query_key)
    } else {
        query_key
    };
    let mut matching = Vec::new();
    // Parsed once: it came from a query key, so it is a valid key expression.
    let wanted = KeyExpr::try_from(name_key).ok();
    for name in store.names() {
        // Names were validated at registration, so their keys are valid key expressions.
        let Ok(key) = ks.param(node, &name) else {
            continue;
        };
        let Ok(ke) = KeyExpr::try_from(key.clone()) else {
            continue;
        };
        if wanted.as_ref().is_some_and(|q| ke.intersects(q)) {
            matching.push((name, key));
        }
    }
    let request = match query.payload() {
        None => None,
        Some(p) if p.is_empty() => None,
        Some(p) => match codec::decode_plain::<ParamRequest>(&p.to_bytes(), &Limits::default()) {
            Ok(r) => r.value,
            Err(e) => {
                reply_error(query, "bad_request", e.to_string()).await;
                return;
            }
        },
    };
    if is_set && request.is_none() {
        reply_error(query, "bad_request", "a set needs a value").await;
        return;
    }
    if !is_set && request.is_some() {
        reply_error(
            query,
            "bad_request",
            format!("{node}: a set goes to {name_key}/set (reads and sets have keys of their own, so that access control can tell them apart)"),
        )
        .await;
        return;
    }
    match request {
        None => {
            // A wildcard read that matches nothing of this node stays silent: other nodes answer.
            // A concrete one names this node, so silence would read as "nobody there".
            if matching.is_empty() && !name_key.contains('*') {
                let name = name_key.rsplit('/').next().unwrap_or("");
                let e = ParamError::Unknown(name.into());
                reply_error(query, e.code(), format!("{node}: {e}")).await;
                return;
            }
            for (name, key) in matching {
                if let Some(r) = store.reply_for(node, &name) {
                    reply_ok(query, &key, codec::encode(&r)).await;
                }
            }
        }
        Some(value) => {
            let concrete = !name_key.contains('*');
            match (matching.len(), concrete) {
                (0, true) => {
                    let name = name_key.rsplit('/').next().unwrap_or("");
                    let e = ParamError::Unknown(name.into());
                    reply_error(query, e.code(), format!("{node}: {e}")).await;
                }
                (0, false) => {}
                (1, true) => {
                    let (name, key) = &matching[0];
                    match store.set(name, value) {
                        Ok(_) => {
                            tracing::info!(%node, name, "parameter set over Zenoh");
                            if let Some(r) = store.reply_for(node, name) {
                                // A reply's key must match the query's: the set key.
                                reply_ok(query, &format!("{key}/set"), codec::encode(&r)).await;
                            }
                        }
                        Err(e) => reply_error(query, e.code(), format!("{node}: {e}")).await,
                    }
                }
                _ => {
                    reply_error(
                        query,
                        "bad_request",
                        "setting a parameter needs one concrete node/name, not a wildcard",
                    )
                    .await
                }
            }
        }
    }
}

/// Reads every parameter matching `selector` (from [`KeySpace::param_selector`]).
pub async fn get(
    session: &Session,
    selector: &str,
    timeout: Duration,
) -> Result<Vec<ParamReply>, BridgeError> {
    let mut out = Vec::new();
    for r in query_all(session, selector, None, timeout).await? {
        match r {
            ReplyPayload::Ok { payload, .. } => out.push(codec::decode_plain::<ParamReply>(
                &payload,
                &Limits::default(),
            )?),
            ReplyPayload::Err(e) => return Err(e),
        }
    }
    out.sort_by(|a, b| (&a.node, &a.name).cmp(&(&b.node, &b.name)));
    Ok(out)
}

/// Sets one parameter; returns the value the node stored, or its error.
pub async fn set(
    session: &Session,
    ks: &KeySpace,
    node: &NodeId,
    name: &str,
    value: ParamValue,
    timeout: Duration,
) -> Result<ParamReply, BridgeError> {
    let key = ks.param_set(node, name)?;
    let req = ParamRequest {
        version: SCHEMA_VERSION,
        value: Some(value),
    };
    let bytes = crate::query::query_one(session, &key, Some(codec::encode(&req)), timeout).await?;
    Ok(codec::decode_plain::<ParamReply>(
        &bytes,
        &Limits::default(),
    )?)
}

/// Parses user text into a value of the parameter's kind (`0.5`, `3`, `true`, `rural`).
pub fn parse_value(text: &str) -> ParamValue {
    if let Ok(b) = text.parse::<bool>() {
        ParamValue::Bool(b)
    } else if let Ok(i) = text.parse::<i64>() {
        ParamValue::Int(i)
    } else if let Ok(x) = text.parse::<f64>() {
        ParamValue::Float(x)
    } else {
        ParamValue::Str(text.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation() {
        let s = ParamStore::new();
        s.register_float("lr", 1e-4, 0.0, 1.0, "learning rate")
            .unwrap();
        s.register_int("batch", 64, 1, 4096, "batch size").unwrap();
        s.register_str("theme", "rural", &["rural", "urban"], "theme")
            .unwrap();
        s.register_bool("on", true, "switch").unwrap();
        assert_eq!(
            s.set("lr", ParamValue::Int(1)).unwrap(),
            ParamValue::Float(1.0)
        );
        assert!(matches!(
            s.set("lr", ParamValue::Float(2.0)),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(
            s.set("lr", ParamValue::Float(f64::NAN)),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(
            s.set("batch", ParamValue::Float(3.5)),
            Err(ParamError::Type { .. })
        ));
        assert!(matches!(
            s.set("theme", ParamValue::Str("moon".into())),
            Err(ParamError::NotAChoice { .. })
        ));
        assert!(matches!(
            s.set("nope", ParamValue::Bool(true)),
            Err(ParamError::Unknown(_))
        ));
        assert!(matches!(
            s.register_bool("on", false, ""),
            Err(ParamError::Duplicate(_))
        ));
        assert!(matches!(
            s.register_bool("a/b", false, ""),
            Err(ParamError::BadName(_))
        ));
        assert!(s.register_float("x", 5.0, 0.0, 1.0, "").is_err());
        let mut rx = s.subscribe();
        s.set("batch", ParamValue::Int(32)).unwrap();
        assert_eq!(
            rx.try_recv().unwrap(),
            ParamChange {
                name: "batch".into(),
                value: ParamValue::Int(32)
            }
        );
        assert_eq!(s.get_i64("batch"), Some(32));
    }

    #[test]
    fn parses_user_values() {
        assert_eq!(parse_value("true"), ParamValue::Bool(true));
        assert_eq!(parse_value("3"), ParamValue::Int(3));
        assert_eq!(parse_value("0.5"), ParamValue::Float(0.5));
        assert_eq!(parse_value("urban"), ParamValue::Str("urban".into()));
    }
}
