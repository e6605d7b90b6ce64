//! Discovery through liveliness: every node holds a token at `…/alive/{role}/{id}`; a watcher
//! turns tokens appearing and vanishing into join and leave events, fetching each joining
//! simulator's `SimInfo` by query.

use crate::codec::{self, Limits};
use crate::error::BridgeError;
use crate::keys::{KeySpace, NodeId, ParsedKey, Role, SimKey};
use crate::query::query_one;
use crate::wire::SimInfo;
use std::time::Duration;
use tokio::sync::mpsc;
use zenoh::liveliness::LivelinessToken;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// Declares this node's liveliness token; it lives as long as the returned value (or the
/// session: a crashed process loses it too, which is the point).
pub async fn announce(
    session: &Session,
    ks: &KeySpace,
    role: Role,
    id: &NodeId,
) -> Result<LivelinessToken, BridgeError> {
    session
        .liveliness()
        .declare_token(ks.alive(role, id))
        .await
        .map_err(BridgeError::zenoh)
}

/// A simulator joined (with its description) or left.
#[derive(Debug, Clone)]
pub enum DiscoveryEvent {
    Joined(Box<SimInfo>),
    Left(NodeId),
}

/// Fetches a simulator's description.
pub async fn fetch_sim_info(
    session: &Session,
    ks: &KeySpace,
    id: &NodeId,
    timeout: Duration,
) -> Result<SimInfo, BridgeError> {
    let bytes = query_one(session, &ks.sim(id, SimKey::Info), None, timeout).await?;
    Ok(codec::decode_sim_info(
        &bytes,
        Some(id.as_str()),
        &Limits::default(),
    )?)
}

/// Watches simulators join and leave. Simulators already alive are reported first. The
/// watcher runs until the receiver is dropped.
pub async fn watch_sims(
    session: &Session,
    ks: &KeySpace,
    info_timeout: Duration,
) -> Result<mpsc::Receiver<DiscoveryEvent>, BridgeError> {
    let sub = session
        .liveliness()
        .declare_subscriber(ks.all_alive(Role::Sim))
        .history(true)
        .await
        .map_err(BridgeError::zenoh)?;
    let (tx, rx) = mpsc::channel(64);
    let session = session.clone();
    let ks = ks.clone();
    tokio::spawn(async move {
        while let Ok(sample) = sub.recv_async().await {
            let key = sample.key_expr().as_str();
            let Some(ParsedKey::Alive(Role::Sim, id)) = ks.parse(key) else {
                tracing::debug!(key, "ignoring liveliness token outside the key space");
                continue;
            };
            let event = match sample.kind() {
                SampleKind::Put => {
                    // The info queryable is declared before the token, but routing may lag
                    // the token by a moment: retry a few times before giving up on it.
                    let mut info = None;
                    for attempt in 0..5 {
                        match fetch_sim_info(&session, &ks, &id, info_timeout).await {
                            Ok(i) => {
                                info = Some(i);
                                break;
                            }
                            Err(e) => {
                                tracing::debug!(%id, attempt, "info query failed: {e}");
                                tokio::time::sleep(Duration::from_millis(50 << attempt)).await;
                            }
                        }
                    }
                    match info {
                        Some(i) => DiscoveryEvent::Joined(Box::new(i)),
                        None => {
                            tracing::warn!(%id, "simulator is alive but its info cannot be fetched; ignoring it");
                            continue;
                        }
                    }
                }
                SampleKind::Delete => DiscoveryEvent::Left(id),
            };
            if tx.send(event).await.is_err() {
                break;
            }
        }
    });
    Ok(rx)
}
