//! A lock-free latency histogram: fixed memory, recorded from any task without a lock, with
//! percentiles to within 1/32 of the value (log-linear buckets, as HDR histograms do). The
//! simulator adapter keeps one for its frame → action round trips; the loop benchmark reads them.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Sub-buckets per power of two: values are kept to 1/32 of themselves.
const SUB: u64 = 32;
/// Powers of two above the linear range: up to 2^(5+36) µs, about 25 days.
const OCTAVES: u64 = 36;
const BUCKETS: usize = (SUB + OCTAVES * SUB) as usize;

/// Microsecond latencies.
#[derive(Debug)]
pub struct LatencyHistogram {
    counts: Box<[AtomicU64]>,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self {
            counts: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
        }
    }
}

fn bucket(us: u64) -> usize {
    if us < SUB {
        return us as usize;
    }
    let e = 63 - us.leading_zeros() as u64; // ≥ 5
    let octave = (e - 5).min(OCTAVES - 1);
    let mantissa = (us >> (e - 5)) & (SUB - 1);
    (SUB + octave * SUB + mantissa) as usize
}

/// Smallest value of a bucket, µs.
fn bucket_floor(b: usize) -> u64 {
    let b = b as u64;
    if b < SUB {
        return b;
    }
    let octave = (b - SUB) / SUB;
    let mantissa = (b - SUB) % SUB;
    (SUB + mantissa) << octave
}

impl LatencyHistogram {
    pub fn record(&self, d: Duration) {
        let us = u64::try_from(d.as_micros()).unwrap_or(u64::MAX);
        self.counts[bucket(us)].fetch_add(1, Ordering::Relaxed);
    }

    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    /// Adds every count of `other` (to pool several simulators' figures).
    pub fn merge(&self, other: &LatencyHistogram) {
        for (a, b) in self.counts.iter().zip(other.counts.iter()) {
            a.fetch_add(b.load(Ordering::Relaxed), Ordering::Relaxed);
        }
    }

    /// The `q`-quantile (0..=1) in milliseconds, the middle of its bucket; `None` when empty.
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        let counts: Vec<u64> = self
            .counts
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .collect();
        let total: u64 = counts.iter().sum();
        if total == 0 {
            return None;
        }
        // The smallest value with at least q·total recorded values at or below it.
        let rank = ((q.clamp(0.0, 1.0) * total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (b, &c) in counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                let lo = bucket_floor(b);
                let hi = if b + 1 < BUCKETS {
                    bucket_floor(b + 1)
                } else {
                    lo + 1
                };
                return Some((lo + hi) as f64 * 0.5e-3);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_ordered_and_tight() {
        let mut last = 0;
        for us in (0..2_000_000u64).step_by(7) {
            let b = bucket(us);
            assert!(b >= last, "{us}");
            last = b;
            let lo = bucket_floor(b);
            assert!(lo <= us, "{us} in a bucket starting at {lo}");
            assert!((us - lo) as f64 <= us as f64 / 32.0 + 1.0, "{us} vs {lo}");
        }
        assert!(bucket(u64::MAX) < BUCKETS);
    }

    #[test]
    fn quantiles_of_a_known_distribution() {
        let h = LatencyHistogram::default();
        assert_eq!(h.quantile_ms(0.5), None);
        // 1..=1000 µs, once each: p50 = 0.5 ms, p99 = 0.99 ms, within 1/32.
        for us in 1..=1000 {
            h.record(Duration::from_micros(us));
        }
        let p50 = h.quantile_ms(0.5).unwrap();
        let p99 = h.quantile_ms(0.99).unwrap();
        assert!((p50 - 0.5).abs() < 0.5 / 32.0 + 1e-3, "{p50}");
        assert!((p99 - 0.99).abs() < 0.99 / 32.0 + 1e-3, "{p99}");
        let other = LatencyHistogram::default();
        other.record(Duration::from_secs(1));
        h.merge(&other);
        assert_eq!(h.count(), 1001);
        assert!(h.quantile_ms(1.0).unwrap() > 900.0);
    }
}
