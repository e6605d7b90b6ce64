//! The bridge's error type.

use crate::codec::WireError;
use crate::keys::KeyError;

/// Everything that can go wrong in the bridge. Decode failures of received messages are not
/// errors of the receiving node: they are counted by [`crate::rejects::Rejects`] and dropped.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Key(#[from] KeyError),
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("zenoh configuration: {0}")]
    Config(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("query on {key} got no reply within {timeout_ms} ms")]
    Timeout { key: String, timeout_ms: u64 },
    #[error("query on {key}: nobody answers")]
    NoReply { key: String },
    #[error("{key} replied with error {code}: {message}")]
    Remote {
        key: String,
        code: String,
        message: String,
    },
}

impl BridgeError {
    pub fn zenoh(e: impl std::fmt::Display) -> Self {
        BridgeError::Zenoh(e.to_string())
    }
}
