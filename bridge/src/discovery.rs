//! Discovery through liveliness: every node holds a token at `…/alive/{role}/{id}`; a watcher
//! turns tokens appearing and vanishing into join and leave events, fetching each joining
//! simulator's `SimInfo` by query.

use crate::codec::{self, Limits};
use crate::error::BridgeError;
use crate::keys::{KeySpace, NodeId, ParsedKey, Role, SimKey};
use crate::query::query_one;
use crate::wire::SimInfo;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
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
///
/// Each joining simulator's `SimInfo` is fetched in a task of its own, so tokens without an
/// info queryable (or a slow simulator) delay nobody else. A simulator that leaves while its
/// info is being fetched is never reported as joined.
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
    // Token generation per simulator: a fetch reports its result only if no later put or
    // delete of the same token came in meanwhile.
    let generations: Arc<Mutex<HashMap<String, u64>>> = Arc::default();
    tokio::spawn(async move {
        while let Ok(sample) = sub.recv_async().await {
            let key = sample.key_expr().as_str();
            let Some(ParsedKey::Alive(Role::Sim, id)) = ks.parse(key) else {
                tracing::debug!(key, "ignoring liveliness token outside the key space");
                continue;
            };
            let generation = {
                // A poisoned lock only means a fetch task panicked; the map is still sound.
                let mut g = generations.lock().unwrap_or_else(|p| p.into_inner());
                let n = g.entry(id.to_string()).or_insert(0);
                *n += 1;
                *n
            };
            match sample.kind() {
                SampleKind::Put => {
                    let (session, ks, tx, generations) =
                        (session.clone(), ks.clone(), tx.clone(), generations.clone());
                    tokio::spawn(async move {
                        let Some(info) = fetch_with_retries(&session, &ks, &id, info_timeout).await
                        else {
                            tracing::warn!(%id, "simulator is alive but its info cannot be fetched; ignoring it");
                            return;
                        };
                        let current = generations
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .get(id.as_str())
                            .copied();
                        if current == Some(generation) {
                            let _ = tx.send(DiscoveryEvent::Joined(Box::new(info))).await;
                        }
                    });
                }
                SampleKind::Delete => {
                    if tx.send(DiscoveryEvent::Left(id)).await.is_err() {
                        break;
                    }
                }
            }
        }
    });
    Ok(rx)
}

/// The info queryable is declared before the token, but routing may lag the token by a
/// moment: a few tries with growing pauses before giving up on a simulator.
async fn fetch_with_retries(
    session: &Session,
    ks: &KeySpace,
    id: &NodeId,
    timeout: Duration,
) -> Option<SimInfo> {
    for attempt in 0..5 {
        match fetch_sim_info(session, ks, id, timeout).await {
            Ok(i) => return Some(i),
            Err(e) => {
                tracing::debug!(%id, attempt, "info query failed: {e}");
                tokio::time::sleep(Duration::from_millis(50 << attempt)).await;
            }
        }
    }
    None
}
