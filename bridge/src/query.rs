//! Request/reply helpers: every query has a deadline, every error reply carries an
//! [`ErrorReply`], and replies are decoded through the validating codec.

use crate::codec::{self, Limits};
use crate::error::BridgeError;
use crate::wire::{ErrorReply, SCHEMA_VERSION};
use std::time::Duration;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::{ConsolidationMode, Query, QueryTarget};
use zenoh::Session;

/// One reply of a query: the key it came from, and its payload or the remote error.
#[derive(Debug)]
pub enum ReplyPayload {
    Ok { key: String, payload: Vec<u8> },
    Err(BridgeError),
}

/// Sends a query to `selector` with an optional payload and collects every reply until all
/// answered or `timeout` passed.
pub async fn query_all(
    session: &Session,
    selector: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<Vec<ReplyPayload>, BridgeError> {
    let mut get = session
        .get(selector)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .congestion_control(CongestionControl::Block)
        .priority(Priority::InteractiveHigh)
        .timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get.await.map_err(BridgeError::zenoh)?;
    let mut out = Vec::new();
    let mut timed_out = false;
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => out.push(ReplyPayload::Ok {
                key: sample.key_expr().as_str().to_string(),
                payload: sample.payload().to_bytes().into_owned(),
            }),
            Err(err) => {
                let bytes = err.payload().to_bytes();
                // Zenoh itself signals an expired deadline with a bare "Timeout" error reply.
                if &*bytes == b"Timeout" {
                    timed_out = true;
                    continue;
                }
                let e = match codec::decode_plain::<ErrorReply>(&bytes, &Limits::default()) {
                    Ok(er) => BridgeError::Remote {
                        key: selector.to_string(),
                        code: er.code,
                        message: er.message,
                    },
                    Err(_) => BridgeError::Remote {
                        key: selector.to_string(),
                        code: "unknown".into(),
                        message: String::from_utf8_lossy(&bytes).into_owned(),
                    },
                };
                out.push(ReplyPayload::Err(e));
            }
        }
    }
    if out.is_empty() {
        return Err(if timed_out {
            BridgeError::Timeout {
                key: selector.to_string(),
                timeout_ms: timeout.as_millis() as u64,
            }
        } else {
            BridgeError::NoReply {
                key: selector.to_string(),
            }
        });
    }
    Ok(out)
}

/// Sends a query expecting one answer; returns the first successful reply's payload, or the
/// first error.
pub async fn query_one(
    session: &Session,
    key: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<Vec<u8>, BridgeError> {
    let mut first_err = None;
    for r in query_all(session, key, payload, timeout).await? {
        match r {
            ReplyPayload::Ok { payload, .. } => return Ok(payload),
            ReplyPayload::Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    Err(first_err.unwrap_or(BridgeError::NoReply {
        key: key.to_string(),
    }))
}

/// Replies to a query with a successful payload on `key`.
pub async fn reply_ok(query: &Query, key: &str, payload: Vec<u8>) {
    if let Err(e) = query.reply(key, payload).await {
        tracing::debug!(key, "reply failed: {e}");
    }
}

/// Replies to a query with an [`ErrorReply`].
pub async fn reply_error(query: &Query, code: &str, message: impl Into<String>) {
    let msg = ErrorReply {
        version: SCHEMA_VERSION,
        code: code.to_string(),
        message: message.into(),
    };
    if let Err(e) = query.reply_err(codec::encode(&msg)).await {
        tracing::debug!("error reply failed: {e}");
    }
}
