//! Counting and rate-limited logging of rejected input, so bad messages never crash a node
//! and never flood its log.

use crate::codec::{RejectKind, WireError};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Per-kind reject counters of one node, shared by its receive paths.
#[derive(Debug)]
pub struct Rejects {
    counts: [AtomicU64; RejectKind::ALL.len()],
    unknown_keys: AtomicU64,
    last_log: Mutex<[Option<Instant>; RejectKind::ALL.len()]>,
    log_every: Duration,
}

impl Default for Rejects {
    fn default() -> Self {
        Rejects {
            counts: Default::default(),
            unknown_keys: AtomicU64::new(0),
            last_log: Mutex::new([None; RejectKind::ALL.len()]),
            log_every: Duration::from_secs(1),
        }
    }
}

impl Rejects {
    /// Counts a reject and logs its reason, at most once per second per kind.
    pub fn record(&self, key: &str, err: &WireError) {
        let k = err.kind() as usize;
        let n = self.counts[k].fetch_add(1, Ordering::Relaxed) + 1;
        let now = Instant::now();
        // A poisoned lock only means another thread panicked while logging; counting matters more.
        let mut last = match self.last_log.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        if last[k].is_none_or(|t| now.duration_since(t) >= self.log_every) {
            last[k] = Some(now);
            tracing::warn!(
                key,
                kind = err.kind().as_str(),
                total = n,
                "rejected message: {err}"
            );
        }
    }

    /// Counts a message on a key outside the key space (ignored with a debug log).
    pub fn unknown_key(&self, key: &str) {
        self.unknown_keys.fetch_add(1, Ordering::Relaxed);
        tracing::debug!(key, "ignoring message on unknown key");
    }

    pub fn count(&self, kind: RejectKind) -> u64 {
        self.counts[kind as usize].load(Ordering::Relaxed)
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    pub fn unknown_keys(&self) -> u64 {
        self.unknown_keys.load(Ordering::Relaxed)
    }

    /// `(kind, count)` for every kind with a non-zero count.
    pub fn summary(&self) -> Vec<(&'static str, u64)> {
        RejectKind::ALL
            .iter()
            .map(|k| (k.as_str(), self.count(*k)))
            .filter(|(_, n)| *n > 0)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_per_kind() {
        let r = Rejects::default();
        r.record("k", &WireError::Malformed("x".into()));
        r.record("k", &WireError::Malformed("y".into()));
        r.record("k", &WireError::NonFinite("a"));
        assert_eq!(r.count(RejectKind::Malformed), 2);
        assert_eq!(r.count(RejectKind::NonFinite), 1);
        assert_eq!(r.total(), 3);
        assert_eq!(r.summary(), vec![("malformed", 2), ("non_finite", 1)]);
    }
}
