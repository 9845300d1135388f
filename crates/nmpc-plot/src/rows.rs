//! The rows a run keeps for its figures, in memory bounded whatever the duration.

use nmpc_core::{Row, JOINTS};

/// The rows kept for the figures: every tick of a run of up to [`PLOT_ROWS_MAX`] ticks,
/// every `stride`-th tick of a longer one, so the memory they take does not grow with the
/// duration (at most [`PLOT_ROWS_MAX`] rows of 136 bytes: 17.8 MB). Allocated once.
#[derive(Debug, Clone)]
pub struct PlotRows {
    stride: u64,
    rows: Vec<Row<JOINTS>>,
}

/// The most rows kept for the figures: 2^17 = 131,072, a 13 s run at 10 kHz in full.
pub const PLOT_ROWS_MAX: u64 = 1 << 17;

impl PlotRows {
    /// Room for the rows of ticks `0..n_ticks` (none when `keep` is false).
    pub fn new(n_ticks: u64, keep: bool) -> Self {
        if !keep {
            return Self {
                stride: u64::MAX,
                rows: Vec::new(),
            };
        }
        let stride = n_ticks.div_ceil(PLOT_ROWS_MAX).max(1);
        let cap = n_ticks.div_ceil(stride).min(PLOT_ROWS_MAX);
        Self {
            stride,
            rows: Vec::with_capacity(usize::try_from(cap).unwrap_or(0)),
        }
    }

    /// Keeps row `k` if it is one of every `stride`, while there is room (never allocates):
    /// its first two joints, which the figures draw (a row of the capacity has the paper's
    /// arm's two first).
    #[inline]
    pub fn push<const N: usize>(&mut self, k: u64, row: &Row<N>) {
        if N >= JOINTS && k.is_multiple_of(self.stride) && self.rows.len() < self.rows.capacity() {
            self.rows.push(row.head());
        }
    }

    /// Every how many ticks a row is kept (`u64::MAX`: none).
    pub fn stride(&self) -> u64 {
        self.stride
    }

    /// The rows kept.
    pub fn rows(&self) -> &[Row<JOINTS>] {
        &self.rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t: f64) -> Row<JOINTS> {
        Row::zeros(t)
    }

    #[test]
    fn the_plot_rows_are_bounded_whatever_the_duration() {
        let mut short = PlotRows::new(1000, true);
        for k in 0..1000 {
            short.push(k, &row(k as f64));
        }
        assert_eq!((short.stride(), short.rows().len()), (1, 1000));
        // 1e9 ticks (a 1e5 s run) would be 136 GB of rows: at most PLOT_ROWS_MAX are kept,
        // allocated once.
        let n = 1_000_000_000u64;
        let mut long = PlotRows::new(n, true);
        let cap = long.rows.capacity() as u64;
        assert!(cap <= PLOT_ROWS_MAX, "{cap}");
        assert_eq!(long.stride(), n.div_ceil(PLOT_ROWS_MAX));
        for k in (0..n).step_by(997).take(2_000_000) {
            long.push(k, &row(k as f64));
        }
        assert_eq!(long.rows.capacity() as u64, cap, "never reallocated");
        assert!(long
            .rows()
            .iter()
            .all(|r| (r.t as u64).is_multiple_of(long.stride())));
        let none = PlotRows::new(n, false);
        assert_eq!(none.rows.capacity(), 0);
    }
}
