//! Publishers and subscribers with equibridge's QoS: frames are droppable, actions are not.
//!
//! Frames use congestion control DROP at data priority, so a slow learner never blocks a
//! simulator; actions and control use BLOCK at interactive priority, above frames. Receivers
//! get a bounded queue: when the consumer falls behind, new samples are dropped and counted
//! rather than buffered without limit.

use crate::error::BridgeError;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use tokio::sync::mpsc;
use zenoh::bytes::ZBytes;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Session;

/// What a stream carries, which decides its QoS.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Camera frame bundles: droppable, data priority.
    Frames,
    /// Actions to apply: reliable, blocking, interactive priority.
    Actions,
}

impl Stream {
    fn qos(self) -> (CongestionControl, Priority) {
        match self {
            Stream::Frames => (CongestionControl::Drop, Priority::Data),
            Stream::Actions => (CongestionControl::Block, Priority::InteractiveHigh),
        }
    }
}

/// Declares a publisher with the stream's QoS.
pub async fn publisher(
    session: &Session,
    key: String,
    stream: Stream,
) -> Result<Publisher<'static>, BridgeError> {
    let (cc, prio) = stream.qos();
    session
        .declare_publisher(key)
        .congestion_control(cc)
        .priority(prio)
        .await
        .map_err(BridgeError::zenoh)
}

/// Waits up to `timeout` for a publisher to have a matching subscriber, since puts made before
/// routing is established are lost. Returns whether one matched.
pub async fn wait_matching(publisher: &Publisher<'_>, timeout: std::time::Duration) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        if publisher
            .matching_status()
            .await
            .map(|m| m.matching())
            .unwrap_or(false)
        {
            return true;
        }
        if tokio::time::Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
}

/// A received sample: its key and its payload bytes. While it lives, its bytes count against
/// its queue's byte budget.
#[derive(Debug)]
pub struct Received {
    pub key: String,
    pub payload: ZBytes,
    queued: Arc<AtomicUsize>,
}

impl Drop for Received {
    fn drop(&mut self) {
        self.queued.fetch_sub(self.payload.len(), Ordering::Relaxed);
    }
}

/// Bytes one queue may hold in samples not yet consumed (or still held by the consumer).
pub const QUEUE_BYTES: usize = 8 * crate::codec::DEFAULT_MAX_MESSAGE;

impl Received {
    /// The payload as one contiguous slice (copies only when Zenoh delivered it in pieces).
    pub fn bytes(&self) -> std::borrow::Cow<'_, [u8]> {
        self.payload.to_bytes()
    }
}

/// A subscriber feeding a queue bounded in samples and in bytes ([`QUEUE_BYTES`]); samples
/// that find it full, and samples over the protocol's message cap, are dropped and counted
/// before they are queued.
pub struct BoundedSubscriber {
    pub rx: mpsc::Receiver<Received>,
    dropped: Arc<AtomicU64>,
    _sub: Subscriber<()>,
}

impl BoundedSubscriber {
    /// Samples dropped because the consumer was behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
    /// A shared handle on the drop counter.
    pub fn dropped_counter(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }
}

/// Subscribes to `key` (wildcards allowed) with a queue of `capacity` samples.
pub async fn subscribe_bounded(
    session: &Session,
    key: String,
    capacity: usize,
) -> Result<BoundedSubscriber, BridgeError> {
    subscribe_counted(session, key, capacity, None).await
}

/// As [`subscribe_bounded`], and samples over the message cap are also recorded in `rejects`
/// as `oversized` (they never reach a decoder, so nothing else would count them).
pub async fn subscribe_counted(
    session: &Session,
    key: String,
    capacity: usize,
    rejects: Option<Arc<crate::rejects::Rejects>>,
) -> Result<BoundedSubscriber, BridgeError> {
    let (tx, rx) = mpsc::channel(capacity.max(1));
    let dropped = Arc::new(AtomicU64::new(0));
    let d = dropped.clone();
    let queued = Arc::new(AtomicUsize::new(0));
    let sub = session
        .declare_subscriber(key)
        .callback(move |sample| {
            let len = sample.payload().len();
            let held = queued.fetch_add(len, Ordering::Relaxed);
            // Counted first, so the drop below gives the bytes back whatever happens.
            let r = Received {
                key: sample.key_expr().as_str().to_string(),
                payload: sample.payload().clone(),
                queued: queued.clone(),
            };
            let cap = crate::codec::DEFAULT_MAX_MESSAGE;
            if len > cap {
                if let Some(rj) = &rejects {
                    rj.record(
                        sample.key_expr().as_str(),
                        &crate::codec::WireError::Oversized { size: len, cap },
                    );
                }
            }
            if len > cap || held + len > QUEUE_BYTES || tx.try_send(r).is_err() {
                d.fetch_add(1, Ordering::Relaxed);
            }
        })
        .await
        .map_err(BridgeError::zenoh)?;
    Ok(BoundedSubscriber {
        rx,
        dropped,
        _sub: sub,
    })
}
