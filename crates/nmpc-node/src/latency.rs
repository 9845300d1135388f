//! [`LatencyStats`]: a preallocated HdrHistogram of nanosecond durations for a process's
//! summary line. Recording never allocates, so it may be used inside a loop.

use core::fmt;

use hdrhistogram::Histogram;

/// Largest value tracked, ns (60 s); larger ones saturate to it.
pub const MAX_TRACKED_NS: u64 = 60_000_000_000;

/// Durations in ns: count, percentiles and max.
#[derive(Debug, Clone)]
pub struct LatencyStats {
    hist: Histogram<u64>,
    max: u64,
}

impl Default for LatencyStats {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyStats {
    /// An empty histogram of 1 ns .. 60 s with 3 significant digits (allocates ~200 KB once).
    pub fn new() -> Self {
        Self {
            hist: Histogram::new_with_bounds(1, MAX_TRACKED_NS, 3)
                .expect("static histogram bounds are valid"),
            max: 0,
        }
    }

    /// Records one duration (saturating at [`MAX_TRACKED_NS`]; the exact max is kept apart).
    #[inline]
    pub fn record(&mut self, ns: u64) {
        self.hist.saturating_record(ns);
        self.max = self.max.max(ns);
    }

    /// Values recorded.
    pub fn count(&self) -> u64 {
        self.hist.len()
    }

    /// The value at quantile `q` (0..=1), ns (0 when empty).
    pub fn quantile(&self, q: f64) -> u64 {
        if self.hist.is_empty() {
            0
        } else {
            self.hist.value_at_quantile(q)
        }
    }

    /// The largest value recorded, ns (exact).
    pub fn max(&self) -> u64 {
        self.max
    }
}

/// `p50 12.3 us, p99 45.6 us, max 78.9 us (n 5000)`.
impl fmt::Display for LatencyStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let us = |ns: u64| ns as f64 / 1e3;
        write!(
            f,
            "p50 {:.1} us, p99 {:.1} us, max {:.1} us (n {})",
            us(self.quantile(0.5)),
            us(self.quantile(0.99)),
            us(self.max),
            self.count()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_and_exact_max() {
        let mut s = LatencyStats::new();
        assert_eq!((s.count(), s.quantile(0.5), s.max()), (0, 0, 0));
        for ns in 1..=1000u64 {
            s.record(ns * 1000);
        }
        s.record(0);
        s.record(u64::MAX);
        assert_eq!(s.count(), 1002);
        assert_eq!(s.max(), u64::MAX);
        let p50 = s.quantile(0.5);
        assert!((499_000..=501_000).contains(&p50), "{p50}");
        let p99 = s.quantile(0.99);
        assert!((988_000..=992_000).contains(&p99), "{p99}");
        assert!(s.to_string().starts_with("p50 "), "{s}");
    }
}
