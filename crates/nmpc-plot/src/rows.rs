//! The rows a run keeps for its figures, in memory bounded whatever the duration and the
//! joint count.

use std::borrow::Cow;

use nmpc_core::{Row, JOINTS};

/// The rows of a run of `n` joints, flat: row `k` is `t` then the first `n` entries of q, q',
/// q^, v^, qr, qr', u and eta^ (the CSV's column order), `1 + 8 n` values. Flat, not
/// `Row<MAX_JOINTS>`, so that an arm of 7 joints keeps 57 values a row instead of 97 and the
/// paper's arm its 17 (the figures' memory is a budget of values, [`PlotRows`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunRows {
    joints: usize,
    values: Vec<f64>,
}

/// One row of [`RunRows`], by reference.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowRef<'a> {
    v: &'a [f64],
    n: usize,
}

impl RowRef<'_> {
    #[inline]
    fn at(&self, block: usize, i: usize) -> f64 {
        self.v[1 + block * self.n + i]
    }
    pub(crate) fn t(&self) -> f64 {
        self.v[0]
    }
    pub(crate) fn q(&self, i: usize) -> f64 {
        self.at(0, i)
    }
    pub(crate) fn dq(&self, i: usize) -> f64 {
        self.at(1, i)
    }
    pub(crate) fn qhat(&self, i: usize) -> f64 {
        self.at(2, i)
    }
    pub(crate) fn dqhat(&self, i: usize) -> f64 {
        self.at(3, i)
    }
    pub(crate) fn qr(&self, i: usize) -> f64 {
        self.at(4, i)
    }
    pub(crate) fn u(&self, i: usize) -> f64 {
        self.at(6, i)
    }
    pub(crate) fn eta(&self, i: usize) -> f64 {
        self.at(7, i)
    }
    /// `Row::diverged` of the row's values.
    pub(crate) fn diverged(&self, limit: f64) -> bool {
        self.v.iter().any(|x| !x.is_finite() || x.abs() > limit)
    }
}

impl RunRows {
    /// No rows of `joints` joints, with room for `rows` (allocated once, here).
    pub fn with_capacity(joints: usize, rows: usize) -> Self {
        Self {
            joints,
            values: Vec::with_capacity(rows.saturating_mul(Self::width_of(joints))),
        }
    }

    /// The values of a row of `joints` joints.
    fn width_of(joints: usize) -> usize {
        1 + 8 * joints
    }

    fn width(&self) -> usize {
        Self::width_of(self.joints)
    }

    /// The rows' joint count n.
    pub fn joints(&self) -> usize {
        self.joints
    }

    /// How many rows there are.
    pub fn len(&self) -> usize {
        self.values.len() / self.width()
    }

    /// True when there is no row.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Appends the first n joints of `row` (nothing when it has fewer). Allocates only when
    /// the capacity is full.
    #[inline]
    pub fn push<const N: usize>(&mut self, row: &Row<N>) {
        let n = self.joints;
        if n > N {
            return;
        }
        self.values.push(row.t);
        for v in row.vectors() {
            self.values.extend_from_slice(&v.as_slice()[..n]);
        }
    }

    /// The rows, in order.
    pub(crate) fn iter(&self) -> impl Iterator<Item = RowRef<'_>> + Clone + '_ {
        let n = self.joints;
        self.values
            .chunks_exact(self.width())
            .map(move |v| RowRef { v, n })
    }

    /// Row `k` (`k < len()`).
    pub(crate) fn row(&self, k: usize) -> RowRef<'_> {
        let w = self.width();
        RowRef {
            v: &self.values[k * w..(k + 1) * w],
            n: self.joints,
        }
    }
}

impl<const N: usize> From<&[Row<N>]> for RunRows {
    fn from(rows: &[Row<N>]) -> Self {
        let mut out = Self::with_capacity(N, rows.len());
        for r in rows {
            out.push(r);
        }
        out
    }
}

/// What the run figures draw from: [`RunRows`] as they are, or a slice of rows of `N` joints
/// (copied once, flat).
pub trait AsRunRows {
    /// The rows, flat.
    fn run_rows(&self) -> Cow<'_, RunRows>;
}

impl AsRunRows for RunRows {
    fn run_rows(&self) -> Cow<'_, RunRows> {
        Cow::Borrowed(self)
    }
}

impl<const N: usize> AsRunRows for [Row<N>] {
    fn run_rows(&self) -> Cow<'_, RunRows> {
        Cow::Owned(RunRows::from(self))
    }
}

impl<const N: usize> AsRunRows for Vec<Row<N>> {
    fn run_rows(&self) -> Cow<'_, RunRows> {
        self.as_slice().run_rows()
    }
}

/// The rows kept for the figures: every tick of a run of up to [`PLOT_ROWS_MAX`] ticks (the
/// paper's arm; fewer for more joints, [`PlotRows::max_rows`]), every `stride`-th tick of a
/// longer one, so the memory they take grows with neither the duration nor the joint count
/// (at most `PLOT_ROWS_MAX` x 17 values: 17.8 MB). Allocated once.
#[derive(Debug, Clone)]
pub struct PlotRows {
    stride: u64,
    /// The most rows kept (what was allocated for).
    max_rows: usize,
    rows: RunRows,
}

/// The most rows kept for the figures of the paper's arm: 2^17 = 131,072, a 13 s run at
/// 10 kHz in full.
pub const PLOT_ROWS_MAX: u64 = 1 << 17;

/// The values the figures keep at most: [`PLOT_ROWS_MAX`] rows of the paper's two joints.
const PLOT_VALUES_MAX: u64 = PLOT_ROWS_MAX * (1 + 8 * JOINTS as u64);

impl PlotRows {
    /// Room for the rows of the paper's arm (two joints) of ticks `0..n_ticks` (none when
    /// `keep` is false).
    pub fn new(n_ticks: u64, keep: bool) -> Self {
        Self::for_joints(n_ticks, JOINTS, keep)
    }

    /// Room for the rows of an arm of `joints` joints of ticks `0..n_ticks` (none when `keep`
    /// is false): of one row in `stride`, at most [`PlotRows::max_rows`] of them.
    pub fn for_joints(n_ticks: u64, joints: usize, keep: bool) -> Self {
        if !keep {
            return Self {
                stride: u64::MAX,
                max_rows: 0,
                rows: RunRows::with_capacity(joints, 0),
            };
        }
        let most = Self::max_rows(joints);
        let stride = n_ticks.div_ceil(most).max(1);
        let cap = n_ticks.div_ceil(stride).min(most);
        let max_rows = usize::try_from(cap).unwrap_or(0);
        Self {
            stride,
            max_rows,
            rows: RunRows::with_capacity(joints, max_rows),
        }
    }

    /// The most rows kept of an arm of `joints` joints: [`PLOT_ROWS_MAX`] for the paper's
    /// two, as many as fit in the same values for more (39,091 for 7 joints, 22,971 for 12).
    pub fn max_rows(joints: usize) -> u64 {
        let width = 1 + 8 * joints as u64;
        (PLOT_VALUES_MAX / width).min(PLOT_ROWS_MAX)
    }

    /// Keeps row `k` if it is one of every `stride`, while there is room (never allocates):
    /// its first n joints, which the figures draw (a row of the capacity has the arm's n
    /// first; a row of fewer joints is not kept).
    #[inline]
    pub fn push<const N: usize>(&mut self, k: u64, row: &Row<N>) {
        if self.rows.joints() <= N
            && k.is_multiple_of(self.stride)
            && self.rows.len() < self.max_rows
        {
            self.rows.push(row);
        }
    }

    /// Every how many ticks a row is kept (`u64::MAX`: none).
    pub fn stride(&self) -> u64 {
        self.stride
    }

    /// The rows kept.
    pub fn rows(&self) -> &RunRows {
        &self.rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::njoint::MAX_JOINTS;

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
        let cap = long.rows.values.capacity();
        assert!(cap as u64 <= PLOT_VALUES_MAX, "{cap}");
        assert_eq!(long.stride(), n.div_ceil(PLOT_ROWS_MAX));
        for k in (0..n).step_by(997).take(2_000_000) {
            long.push(k, &row(k as f64));
        }
        assert_eq!(long.rows.values.capacity(), cap, "never reallocated");
        assert!(long
            .rows()
            .iter()
            .all(|r| (r.t() as u64).is_multiple_of(long.stride())));
        let none = PlotRows::new(n, false);
        assert_eq!(none.rows.values.capacity(), 0);
    }

    #[test]
    fn an_arm_keeps_its_n_joints_in_the_same_memory() {
        // 60,000 ticks of 7 joints: 39,091 rows fit, so every 2nd is kept.
        assert_eq!(PlotRows::max_rows(7), 39_091);
        assert_eq!(PlotRows::max_rows(MAX_JOINTS), 22_971);
        assert_eq!(PlotRows::max_rows(JOINTS), PLOT_ROWS_MAX);
        let mut rows = PlotRows::for_joints(60_000, 7, true);
        assert_eq!(rows.stride(), 2);
        let cap = rows.rows.values.capacity();
        assert!(cap as u64 <= PLOT_VALUES_MAX, "{cap}");
        for k in 0..60_000u64 {
            let mut r = Row::<MAX_JOINTS>::zeros(k as f64);
            for i in 0..MAX_JOINTS {
                r.q[i] = i as f64;
                r.eta[i] = -(i as f64);
            }
            rows.push(k, &r);
        }
        assert_eq!(rows.rows.values.capacity(), cap, "never reallocated");
        let kept = rows.rows();
        assert_eq!((kept.len(), kept.joints()), (30_000, 7));
        let last = kept.row(kept.len() - 1);
        assert_eq!(last.t(), 59_998.0);
        assert_eq!((last.q(6), last.eta(6), last.u(6)), (6.0, -6.0, 0.0));
        // A row of the paper's two joints is not an arm of 7's.
        rows.push(60_000, &row(60_000.0));
        assert_eq!(rows.rows().len(), 30_000);
    }

    #[test]
    fn flat_rows_read_back_as_the_rows() {
        let mut r = Row::<3>::zeros(0.5);
        for i in 0..3 {
            let x = i as f64;
            (r.q[i], r.dq[i], r.qhat[i], r.dqhat[i]) = (x, 10.0 + x, 20.0 + x, 30.0 + x);
            (r.qr[i], r.dqr[i], r.u[i], r.eta[i]) = (40.0 + x, 50.0 + x, 60.0 + x, 70.0 + x);
        }
        let flat = RunRows::from(&[r][..]);
        let b = flat.row(0);
        assert_eq!(b.t(), 0.5);
        for i in 0..3 {
            assert_eq!(
                [
                    b.q(i),
                    b.dq(i),
                    b.qhat(i),
                    b.dqhat(i),
                    b.qr(i),
                    b.u(i),
                    b.eta(i)
                ],
                [r.q[i], r.dq[i], r.qhat[i], r.dqhat[i], r.qr[i], r.u[i], r.eta[i]]
            );
        }
        assert!(!b.diverged(1e8));
        r.dqr[2] = f64::NAN;
        assert!(RunRows::from(&[r][..]).row(0).diverged(1e8));
    }
}
