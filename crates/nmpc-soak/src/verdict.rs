//! Soak verdicts over a run's per-interval series: memory growth, fd leaks, latency drift and
//! the deadline-miss rate, each checked against a target.
//!
//! The first intervals are the warm-up (page faults, caches, allocator pools settling) and are
//! left out of the memory, fd and drift verdicts: `max(ceil(warmup_fraction * n),
//! warmup_min_intervals)` of them, but never so many that fewer than 2 remain.
//!
//! | verdict | value | default target |
//! |---|---|---|
//! | `rss_growth[P]` | RSS growth of process P over the run after warm-up, % of its start, from the least-squares line (slope in bytes/hour in the explanation) | `< 1 %` |
//! | `fd_growth[P]` | open fds of P, last - first after warm-up | `<= 0` |
//! | `p99_drift` | change of the interval p99 over the run after warm-up, % of its start, from the Theil-Sen line (the median of the pairwise slopes); it fails only when the lower end of the slope's 90 % confidence interval (Sen's, from Kendall's tau: a one-sided 95 % bound; its variance widened by Hamed and Rao's factor when neighbouring intervals follow each other, the host's spells) is a rise above the target, so a fall never fails and a rise inside the intervals' own spread passes | lower bound `<= 20 %` |
//! | `misses_per_million` | deadline misses per million ticks over the whole run | none (informational) unless set |
//! | `bounds` | intervals in which a tick broke the scenario's bounds (tracking and observer errors; the monitor checks them from the bounds window's start to the soak's end) | `0` |
//!
//! Only the /proc samples taken while every process was in its loop count: a sample marked
//! [`IntervalPoint::sampled_after_loop`] (the run's last interval, written once the loop had
//! ended, or one taken while a process was exiting) shows the shutdown (a monitor writing its
//! outputs opens files), not the loop, and is left out of the RSS and fd verdicts.
//!
//! Each verdict is [`Outcome::Pass`], [`Outcome::Fail`] or [`Outcome::Inconclusive`]: a value
//! that cannot be computed from the series (too few intervals, no data; for the drift, fewer
//! than [`DRIFT_MIN_POINTS`] intervals after warm-up, too few for a confidence interval) is
//! inconclusive, not a failure: a run too short to tell says so (`launch soak` exits 4, "not
//! completely checked", when no verdict failed and one is inconclusive).

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

/// One interval of a soak, as the verdicts need it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IntervalPoint {
    /// Interval start, s since the soak's start.
    pub start_s: f64,
    /// Loop ticks in the interval.
    pub ticks: u64,
    /// p99 of the loop latency in the interval, us.
    pub p99_us: f64,
    /// Max of the loop latency in the interval, us.
    pub max_us: f64,
    /// Deadline misses in the interval.
    pub misses: u64,
    /// RSS per process (name -> bytes), sampled at the interval's end.
    pub rss_bytes: BTreeMap<String, u64>,
    /// Open fds per process (name -> count), sampled at the interval's end.
    pub fds: BTreeMap<String, u64>,
    /// The pid each process had when sampled (name -> pid; empty when not known): a
    /// respawned process is a new process, its RSS and fds a new series.
    #[serde(default)]
    pub pids: BTreeMap<String, u32>,
    /// Whether the interval's ticks in the bounds window kept the bounds (`None`: none was in
    /// the window).
    #[serde(default)]
    pub bounds_ok: Option<bool>,
    /// The interval broke the bounds only at ticks at most [`MISS_SHADOW_S`] after a tick the
    /// loop missed (the miss's, not the controller's own).
    #[serde(default)]
    pub bounds_broken_after_miss_only: bool,
    /// The RSS and fd samples were taken when a process had left its loop (or the run was
    /// ending): they show the shutdown, not the loop, and the RSS and fd verdicts skip them.
    #[serde(default)]
    pub sampled_after_loop: bool,
}

/// The targets of the verdicts and the warm-up rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoakTargets {
    /// Fraction of the intervals counted as warm-up (default 0.1).
    pub warmup_fraction: f64,
    /// At least this many warm-up intervals (default 2).
    pub warmup_min_intervals: usize,
    /// RSS growth after warm-up must be strictly below this, % (default 1).
    pub rss_growth_pct_max: f64,
    /// fd growth after warm-up must be at most this (default 0).
    pub fd_growth_max: i64,
    /// Intervals averaged at each end for the p99 drift's explanation (default 3; at most half
    /// of the intervals after warm-up); the verdict itself is the Theil-Sen line's.
    pub drift_window: usize,
    /// The p99 drift's lower confidence bound must be at most this, % (default 20): a rise
    /// that is surely (one-sided 95 %) beyond it fails; a fall never does.
    pub p99_drift_pct_max: f64,
    /// Misses per million ticks must be at most this; `None` (default) makes the verdict
    /// informational (it always passes).
    pub misses_per_million_max: Option<f64>,
}

impl Default for SoakTargets {
    fn default() -> Self {
        Self {
            warmup_fraction: 0.1,
            warmup_min_intervals: 2,
            rss_growth_pct_max: 1.0,
            fd_growth_max: 0,
            drift_window: 3,
            p99_drift_pct_max: 20.0,
            misses_per_million_max: None,
        }
    }
}

/// How a verdict's value is compared with its target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Comparison {
    /// value < target.
    #[serde(rename = "<")]
    Below,
    /// value <= target.
    #[serde(rename = "<=")]
    AtMost,
    /// |value| <= target.
    #[serde(rename = "|x|<=")]
    AbsAtMost,
    /// The value's lower confidence bound <= target (the value is the estimate; the bound is
    /// in the explanation): only a rise surely beyond the target fails.
    #[serde(rename = "lower<=")]
    LowerBoundAtMost,
}

impl Comparison {
    /// Whether `value` meets `target`.
    pub fn holds(self, value: f64, target: f64) -> bool {
        match self {
            Self::Below => value < target,
            Self::AtMost => value <= target,
            Self::AbsAtMost => value.abs() <= target,
            Self::LowerBoundAtMost => value <= target,
        }
    }

    /// The comparison as text: `<`, `<=`, `|x|<=` or `lower bound <=`.
    pub fn symbol(self) -> &'static str {
        match self {
            Self::Below => "<",
            Self::AtMost => "<=",
            Self::AbsAtMost => "|x|<=",
            Self::LowerBoundAtMost => "lower bound <=",
        }
    }
}

/// What a verdict (or the whole soak) concluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// The target is met.
    Pass,
    /// The target is not met.
    Fail,
    /// The series cannot tell (too few intervals, no data): not a failure, and not a pass
    /// either, since a soak too short to tell has not checked what it was asked to.
    Inconclusive,
}

impl Outcome {
    /// `pass`, `FAIL` or `inconclusive`, as the explanations and the report write it.
    pub fn label(self) -> &'static str {
        match self {
            Self::Pass => "pass",
            Self::Fail => "FAIL",
            Self::Inconclusive => "inconclusive",
        }
    }

    /// The outcome of several: any failure fails, else any inconclusive one makes it
    /// inconclusive, else it passes (also with none).
    pub fn combine(outcomes: impl IntoIterator<Item = Outcome>) -> Outcome {
        outcomes
            .into_iter()
            .fold(Outcome::Pass, |acc, o| match (acc, o) {
                (Self::Fail, _) | (_, Self::Fail) => Self::Fail,
                (Self::Inconclusive, _) | (_, Self::Inconclusive) => Self::Inconclusive,
                _ => Self::Pass,
            })
    }
}

/// One verdict: pass, fail or inconclusive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// e.g. `rss_growth[plant-proc]`, `p99_drift`.
    pub name: String,
    /// The measured value (`None` when it could not be computed).
    pub value: Option<f64>,
    /// The value's unit (`%`, `fds`, `per million ticks`).
    pub unit: String,
    /// The target (`None`: informational).
    pub target: Option<f64>,
    /// How value and target compare.
    pub comparison: Comparison,
    /// Whether the target is met (an informational verdict passes when it has a value):
    /// `outcome == Pass`.
    pub pass: bool,
    /// Pass, fail, or inconclusive when the series could not tell.
    pub outcome: Outcome,
    /// One sentence: what was measured over what, against what, and why it passed, failed or
    /// could not tell.
    pub explanation: String,
}

/// The RSS trend of one process after warm-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RssTrend {
    /// The process.
    pub process: String,
    /// Samples used (after warm-up).
    pub points: usize,
    /// First sample after warm-up, bytes.
    pub first_bytes: u64,
    /// Last sample, bytes.
    pub last_bytes: u64,
    /// Least-squares slope, bytes per hour.
    pub slope_bytes_per_hour: f64,
    /// The fitted line's value at the first sample's time, bytes.
    pub fitted_start_bytes: f64,
    /// Fitted growth over the samples' span, % of `fitted_start_bytes`.
    pub growth_pct: f64,
}

/// The fd trend of one process after warm-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FdTrend {
    /// The process.
    pub process: String,
    /// First sample after warm-up.
    pub first: u64,
    /// Last sample.
    pub last: u64,
    /// Largest sample after warm-up.
    pub max: u64,
    /// last - first.
    pub growth: i64,
}

/// How the interval p99 changed over the run (after warm-up).
///
/// The verdict is the Theil-Sen line through every interval's p99 (slope: the median of the
/// slopes between every two intervals; intercept: the median of `p99 - slope t`): the means of
/// a few intervals at each end swing with the host's spells (on the AMD EPYC host the interval
/// p99 switched between about 62 and 100 us every few intervals with no trend; three low ones
/// at the start and three high ones at the end read +49 % where the line over all 54 reads
/// +8.1 %, and another soak whose p99 did rise over the run +42.1 %), and a least-squares line
/// is pulled by one interval's spike (a host stall).
///
/// The host's own noise is measured by the spread of the pairwise slopes: Sen's confidence
/// interval on the slope (the pairwise slopes' ranks `(N -+ z sqrt(n (n - 1) (2 n + 5) / 18))
/// / 2`, from the variance of Kendall's tau; z = [`DRIFT_Z`], a 90 % interval). Only its lower
/// end counts for the verdict: a p99 that fell as the host got quieter (a 30 s soak on a host
/// whose p99 went 64.7 -> 36.4 us read -42.7 % and failed `|x| <= 20 %`) is no drift to fail,
/// and a rise whose lower bound is within the target may be the host's spells.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyDrift {
    /// Intervals averaged at each end.
    pub window: usize,
    /// Mean p99 of the first `window` intervals after warm-up, us.
    pub first_p99_us: f64,
    /// Mean p99 of the last `window` intervals, us.
    pub last_p99_us: f64,
    /// Intervals the line was fitted through.
    pub points: usize,
    /// The line's p99 at the first interval after warm-up, us.
    pub fitted_start_p99_us: f64,
    /// The line's slope, us per hour.
    pub slope_us_per_hour: f64,
    /// The line's change from the first to the last interval, % of its start (the median p99
    /// when the line starts at or below zero).
    pub drift_pct: f64,
    /// The change at the lower end of the slope's 90 % interval, % (`None`: too few intervals
    /// for one, fewer than [`DRIFT_MIN_POINTS`]).
    pub drift_low_pct: Option<f64>,
    /// The change at the upper end of the slope's 90 % interval, %.
    pub drift_high_pct: Option<f64>,
    /// Hamed and Rao's variance factor `n / n*` the interval was widened by (1: the intervals
    /// are independent; see [`theil_sen_interval_serial`]).
    #[serde(default = "one")]
    pub serial_factor: f64,
}

fn one() -> f64 {
    1.0
}

/// z of the p99 drift's confidence interval: 1.645, a two-sided 90 % interval whose lower end
/// is a one-sided 95 % bound (a soak that is fine fails on noise about once in 20 at worst).
pub const DRIFT_Z: f64 = 1.645;

/// The fewest intervals after warm-up with which the p99 drift can be told: with 3, Sen's
/// interval at [`DRIFT_Z`] is wider than the 3 pairwise slopes (no bound); with 4, its lower
/// end is the second smallest of 6.
pub const DRIFT_MIN_POINTS: usize = 4;

/// Deadline misses, over the whole run and after warm-up.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MissRate {
    /// Ticks of the run.
    pub ticks: u64,
    /// Misses of the run.
    pub misses: u64,
    /// Misses per million ticks of the run (`None` without ticks).
    pub per_million: Option<f64>,
    /// Ticks after warm-up.
    pub ticks_after_warmup: u64,
    /// Misses after warm-up.
    pub misses_after_warmup: u64,
    /// Misses per million ticks after warm-up.
    pub per_million_after_warmup: Option<f64>,
}

/// All the verdicts of a soak, with the numbers behind them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoakVerdicts {
    /// Intervals in the series.
    pub intervals: usize,
    /// Intervals counted as warm-up.
    pub warmup_intervals: usize,
    /// Start of the first interval after warm-up, s (`None` without one).
    pub analysis_start_s: Option<f64>,
    /// The targets used.
    pub targets: SoakTargets,
    /// RSS trend per process.
    pub rss: Vec<RssTrend>,
    /// fd trend per process.
    pub fds: Vec<FdTrend>,
    /// p99 drift (`None` with fewer than 2 intervals with ticks after warm-up).
    pub latency_drift: Option<LatencyDrift>,
    /// Miss counts.
    pub misses: MissRate,
    /// The verdicts, in the order rss, fd, drift, misses, bounds.
    pub verdicts: Vec<Verdict>,
    /// Whether every verdict passed (`outcome == Pass`).
    pub pass: bool,
    /// Fail when one failed, else inconclusive when one was, else pass.
    pub outcome: Outcome,
}

impl SoakVerdicts {
    /// The verdict named `name`.
    pub fn get(&self, name: &str) -> Option<&Verdict> {
        self.verdicts.iter().find(|v| v.name == name)
    }

    /// The verdicts that failed (not the inconclusive ones).
    pub fn failures(&self) -> impl Iterator<Item = &Verdict> {
        self.verdicts.iter().filter(|v| v.outcome == Outcome::Fail)
    }

    /// Adds `v` (a verdict of the soak's own, e.g. its chaos faults') and recombines the
    /// outcome.
    pub fn push(&mut self, v: Verdict) {
        self.verdicts.push(v);
        self.outcome = Outcome::combine(self.verdicts.iter().map(|v| v.outcome));
        self.pass = self.outcome == Outcome::Pass;
    }

    /// The verdicts that could not tell.
    pub fn inconclusive(&self) -> impl Iterator<Item = &Verdict> {
        self.verdicts
            .iter()
            .filter(|v| v.outcome == Outcome::Inconclusive)
    }
}

/// Warm-up intervals out of `n`: `max(ceil(fraction * n), min_intervals)`, leaving at least 2
/// (none when `n <= 2`).
pub fn warmup_intervals(n: usize, targets: &SoakTargets) -> usize {
    let frac = if targets.warmup_fraction.is_finite() {
        targets.warmup_fraction.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let by_fraction = (frac * n as f64).ceil() as usize;
    by_fraction
        .max(targets.warmup_min_intervals)
        .min(n.saturating_sub(2))
}

/// The points of `points` whose x and y are both finite, in order (what the lines are fitted
/// through).
fn finite_points(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect()
}

/// Least-squares line through `points` (x, y): `Some((slope, intercept))`, or `None` with
/// fewer than 2 points or all x equal. Non-finite points are skipped.
pub fn least_squares(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let pts = finite_points(points);
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx <= 0.0 || !sxx.is_finite() {
        return None;
    }
    let slope = sxy / sxx;
    Some((slope, my - slope * mx))
}

/// The most points [`theil_sen`] takes pairs of: a longer series is first averaged down to
/// this many bins of consecutive points (2.1 million slopes, 16 MB, at most).
pub const THEIL_SEN_MAX_POINTS: usize = 2048;

/// The median of `v` (reordered), `None` when empty; NaNs sort last.
fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let (mid, odd) = (v.len() / 2, v.len() % 2 == 1);
    let (below, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    let m = *m;
    if odd {
        return Some(m);
    }
    let below_max = below.iter().copied().max_by(f64::total_cmp)?;
    Some((below_max + m) / 2.0)
}

/// `points`' finite points, averaged down to [`THEIL_SEN_MAX_POINTS`] bins of consecutive
/// points when there are more.
fn binned(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let finite = finite_points(points);
    if finite.len() <= THEIL_SEN_MAX_POINTS {
        return finite;
    }
    let n = finite.len();
    (0..THEIL_SEN_MAX_POINTS)
        .map(|b| {
            let bin = &finite[b * n / THEIL_SEN_MAX_POINTS..(b + 1) * n / THEIL_SEN_MAX_POINTS];
            let k = bin.len() as f64;
            (
                bin.iter().map(|p| p.0).sum::<f64>() / k,
                bin.iter().map(|p| p.1).sum::<f64>() / k,
            )
        })
        .collect()
}

/// The slopes between every two of `pts` of different x.
fn pairwise_slopes(pts: &[(f64, f64)]) -> Vec<f64> {
    let mut slopes = Vec::with_capacity(pts.len() * pts.len().saturating_sub(1) / 2);
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            let dx = b.0 - a.0;
            if dx != 0.0 {
                slopes.push((b.1 - a.1) / dx);
            }
        }
    }
    slopes
}

/// Theil-Sen line through `points` (x, y): `Some((slope, intercept))` with the slope the
/// median of the slopes between every two points of different x, the intercept the median
/// of `y - slope x`; `None` with fewer than 2 finite points or all x equal. Robust to
/// outliers (up to about 29 % of the points) where [`least_squares`] is not. Non-finite
/// points are skipped; more than [`THEIL_SEN_MAX_POINTS`] are averaged down to that many.
pub fn theil_sen(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let pts = binned(points);
    let slope = median(&mut pairwise_slopes(&pts))?;
    let mut residuals: Vec<f64> = pts.iter().map(|p| p.1 - slope * p.0).collect();
    Some((slope, median(&mut residuals)?))
}

/// Sen's confidence interval on the Theil-Sen slope of `points` at `z` (1.645: 90 %):
/// `Some((low, high))`, the pairwise slopes of ranks `round((N -+ z sigma) / 2)` (0-based, of
/// the N sorted slopes; sigma^2 = n (n - 1) (2 n + 5) / 18, the variance of Kendall's S for
/// n points without ties). `None` when the interval is wider than the slopes (`z sigma >=
/// N`: too few points to bound the slope at all, fewer than 4 at z = 1.645) or with fewer
/// than 2 points. The spread of the pairwise slopes is the series' own noise: a trend inside
/// it is not told apart from the noise. It holds for independent points; for a series whose
/// neighbours follow each other see [`theil_sen_interval_serial`].
pub fn theil_sen_interval(points: &[(f64, f64)], z: f64) -> Option<(f64, f64)> {
    sen_interval(&binned(points), z, 1.0)
}

/// [`theil_sen_interval`] for a series whose points are serially correlated, with the
/// variance of Kendall's S widened by Hamed and Rao's factor `n / n*` (1998, "A modified
/// Mann-Kendall trend test for autocorrelated data", J. Hydrology 204; see
/// [`serial_correlation_factor`]): `(interval, factor)`, the factor also when the interval is
/// `None` (too few points to bound the slope).
///
/// A loop's interval p99 on a shared host comes in spells of minutes (the hypervisor's load
/// changing), so ten-second intervals are far from independent; Sen's plain interval then
/// takes a spell that starts late in the run for a trend (two healthy default hours on one
/// host: -29 % and +34 % with plain intervals of [-38, -21] and [+22, +47] %). The factor
/// counts the spells as the independent pieces they are.
pub fn theil_sen_interval_serial(points: &[(f64, f64)], z: f64) -> (Option<(f64, f64)>, f64) {
    let pts = binned(points);
    let factor = serial_correlation_factor(&pts);
    (sen_interval(&pts, z, factor), factor)
}

/// Sen's interval with Kendall's variance times `variance_factor`.
fn sen_interval(pts: &[(f64, f64)], z: f64, variance_factor: f64) -> Option<(f64, f64)> {
    let mut slopes = pairwise_slopes(pts);
    let (n, big_n) = (pts.len() as f64, slopes.len());
    let c = z * (variance_factor * n * (n - 1.0) * (2.0 * n + 5.0) / 18.0).sqrt();
    if big_n == 0 || !c.is_finite() || c >= big_n as f64 {
        return None;
    }
    slopes.sort_unstable_by(f64::total_cmp);
    let low = ((big_n as f64 - c) / 2.0).round().max(0.0) as usize;
    let high = (((big_n as f64 + c) / 2.0).round() as usize).min(big_n - 1);
    Some((slopes[low], slopes[high]))
}

/// Hamed and Rao's variance factor `n / n*` for the points (in x order): the ranks of the
/// residuals from the Theil-Sen line, their autocorrelation `rho_k` at every lag `k` that is
/// significant at 5 % (outside `(-1 -+ 1.96 sqrt(n - k - 1)) / (n - k)`), and
/// `n / n* = 1 + 2 / (n (n - 1) (n - 2)) sum_k (n - k) (n - k - 1) (n - k - 2) rho_k`. At
/// least 1: a series is never taken for more independent than it has points. 1 with fewer
/// than 3 points or constant residuals.
pub fn serial_correlation_factor(pts: &[(f64, f64)]) -> f64 {
    let n = pts.len();
    if n < 3 {
        return 1.0;
    }
    let Some((slope, _)) = theil_sen(pts) else {
        return 1.0;
    };
    let residuals: Vec<f64> = pts.iter().map(|p| p.1 - slope * p.0).collect();
    let r = ranks(&residuals);
    let mean = (n as f64 + 1.0) / 2.0;
    let den: f64 = r.iter().map(|x| (x - mean) * (x - mean)).sum();
    if den <= 0.0 {
        return 1.0;
    }
    let nf = n as f64;
    let mut sum = 0.0;
    for k in 1..n - 2 {
        let rho = (0..n - k)
            .map(|i| (r[i] - mean) * (r[i + k] - mean))
            .sum::<f64>()
            / den;
        let m = (n - k) as f64;
        let half = 1.96 * (m - 1.0).sqrt();
        if rho < (-1.0 - half) / m || rho > (-1.0 + half) / m {
            sum += m * (m - 1.0) * (m - 2.0) * rho;
        }
    }
    (1.0 + 2.0 * sum / (nf * (nf - 1.0) * (nf - 2.0))).max(1.0)
}

fn mib(bytes: f64) -> f64 {
    bytes / (1024.0 * 1024.0)
}

fn pass_or_fail(pass: bool) -> Outcome {
    if pass {
        Outcome::Pass
    } else {
        Outcome::Fail
    }
}

/// A verdict: `pass` follows `outcome`.
pub(crate) fn verdict(
    name: String,
    value: Option<f64>,
    unit: &str,
    target: Option<f64>,
    comparison: Comparison,
    outcome: Outcome,
    explanation: String,
) -> Verdict {
    Verdict {
        name,
        value,
        unit: unit.into(),
        target,
        comparison,
        pass: outcome == Outcome::Pass,
        outcome,
        explanation,
    }
}

/// What the explanation of a verdict that could not tell ends with.
const TOO_SHORT: &str = "inconclusive: the run is too short to tell; not a failure, \
                         `launch soak` exits 4, not completely checked";

/// The warm-up and the samples after it, as the RSS and fd verdicts see them.
struct Sampled<'a> {
    warmup: usize,
    /// The intervals after warm-up whose samples were taken with every process in its loop.
    in_loop: Vec<&'a IntervalPoint>,
    /// Samples left out: taken after a process had left its loop.
    skipped: usize,
    /// Of a respawned process: how many lives it had (its series is its longest one's).
    lives: usize,
}

impl<'a> Sampled<'a> {
    /// `proc_name`'s samples of its longest life (the longest run of samples with one pid):
    /// a respawn starts a new process, whose RSS and fds say nothing of the old one's growth.
    fn longest_life(&self, proc_name: &str) -> Sampled<'a> {
        let pid = |p: &IntervalPoint| p.pids.get(proc_name).copied();
        let mut runs: Vec<Vec<&'a IntervalPoint>> = Vec::new();
        for &p in self
            .in_loop
            .iter()
            .filter(|p| p.fds.contains_key(proc_name) || p.rss_bytes.contains_key(proc_name))
        {
            match runs.last_mut() {
                Some(r) if pid(r[r.len() - 1]) == pid(p) => r.push(p),
                _ => runs.push(vec![p]),
            }
        }
        let lives = runs.len();
        let longest = runs
            .into_iter()
            .rev()
            .max_by_key(Vec::len)
            .unwrap_or_default();
        Sampled {
            warmup: self.warmup,
            in_loop: longest,
            skipped: self.skipped,
            lives,
        }
    }

    /// "N samples after W warm-up intervals (K taken after a process left its loop left
    /// out)".
    fn describe(&self, n: usize) -> String {
        let skipped = match self.skipped {
            0 => String::new(),
            k => format!(" ({k} taken after a process had left its loop left out)"),
        };
        let lives = match self.lives {
            0 | 1 => String::new(),
            k => format!(
                ", of its longest life of {k} (it was respawned; a new process is a new series)"
            ),
        };
        format!(
            "{n} samples after {} warm-up intervals{skipped}{lives}",
            self.warmup
        )
    }
}

/// The RSS verdict and trend of one process.
fn rss_verdict(proc_name: &str, s: &Sampled, target: f64) -> (Verdict, Option<RssTrend>) {
    let samples: Vec<(f64, u64)> = s
        .in_loop
        .iter()
        .filter_map(|p| p.rss_bytes.get(proc_name).map(|&b| (p.start_s, b)))
        .collect();
    let name = format!("rss_growth[{proc_name}]");
    let xy: Vec<(f64, f64)> = samples.iter().map(|&(t, b)| (t, b as f64)).collect();
    let trend = least_squares(&xy).and_then(|(slope, intercept)| {
        let (t0, b0) = *samples.first()?;
        let (t1, b1) = *samples.last()?;
        let fitted_start = slope * t0 + intercept;
        let base = if fitted_start > 0.0 {
            fitted_start
        } else {
            xy.iter().map(|p| p.1).sum::<f64>() / xy.len() as f64
        };
        (base > 0.0).then(|| RssTrend {
            process: proc_name.to_owned(),
            points: samples.len(),
            first_bytes: b0,
            last_bytes: b1,
            slope_bytes_per_hour: slope * 3600.0,
            fitted_start_bytes: fitted_start,
            growth_pct: slope * (t1 - t0) / base * 100.0,
        })
    });
    let Some(t) = trend else {
        let v = verdict(
            name,
            None,
            "%",
            Some(target),
            Comparison::Below,
            Outcome::Inconclusive,
            format!(
                "{proc_name}: {}, at least 2 at distinct times needed for a growth ({TOO_SHORT})",
                s.describe(samples.len())
            ),
        );
        return (v, None);
    };
    let pass = Comparison::Below.holds(t.growth_pct, target);
    let why = if pass {
        "pass: the fitted line grew less than the target"
    } else {
        "FAIL: the fitted line grew by the target or more, a leak's signature"
    };
    let explanation = format!(
        "{proc_name} RSS {:.2} -> {:.2} MiB over {}; least-squares slope {:+.1} KiB/h, \
         fitted growth {:+.3} % over the run ({why}; target: growth < {target} %)",
        mib(t.first_bytes as f64),
        mib(t.last_bytes as f64),
        s.describe(t.points),
        t.slope_bytes_per_hour / 1024.0,
        t.growth_pct,
    );
    let v = verdict(
        name,
        Some(t.growth_pct),
        "%",
        Some(target),
        Comparison::Below,
        pass_or_fail(pass),
        explanation,
    );
    (v, Some(t))
}

/// The fd verdict and trend of one process.
fn fd_verdict(proc_name: &str, s: &Sampled, target: i64) -> (Verdict, Option<FdTrend>) {
    let samples: Vec<u64> = s
        .in_loop
        .iter()
        .filter_map(|p| p.fds.get(proc_name).copied())
        .collect();
    let name = format!("fd_growth[{proc_name}]");
    let (Some(&first), Some(&last), true) = (samples.first(), samples.last(), samples.len() >= 2)
    else {
        let v = verdict(
            name,
            None,
            "fds",
            Some(target as f64),
            Comparison::AtMost,
            Outcome::Inconclusive,
            format!(
                "{proc_name}: {}, at least 2 needed for a growth ({TOO_SHORT})",
                s.describe(samples.len())
            ),
        );
        return (v, None);
    };
    let growth = last as i64 - first as i64;
    let max = samples.iter().copied().max().unwrap_or(last);
    let pass = growth <= target;
    let why = if pass {
        "pass: no more fds open at the end than at the start"
    } else {
        "FAIL: more fds open at the end of the loop than at its start, a leak's signature"
    };
    let explanation = format!(
        "{proc_name} open fds {first} -> {last} (max {max}) over {} ({why}; target: growth \
         <= {target})",
        s.describe(samples.len()),
    );
    let v = verdict(
        name,
        Some(growth as f64),
        "fds",
        Some(target as f64),
        Comparison::AtMost,
        pass_or_fail(pass),
        explanation,
    );
    let trend = FdTrend {
        process: proc_name.to_owned(),
        first,
        last,
        max,
        growth,
    };
    (v, Some(trend))
}

/// The p99 drift over `after` (the intervals after warm-up): `None` with fewer than 2
/// intervals with ticks, or a line that starts at or below zero with a median p99 of zero.
fn latency_drift(after: &[IntervalPoint], targets: &SoakTargets) -> Option<LatencyDrift> {
    let series: Vec<(f64, f64)> = after
        .iter()
        .filter(|p| p.ticks > 0 && p.p99_us.is_finite() && p.start_s.is_finite())
        .map(|p| (p.start_s, p.p99_us))
        .collect();
    let p99s: Vec<f64> = series.iter().map(|p| p.1).collect();
    let window = targets.drift_window.max(1).min(p99s.len() / 2);
    if window == 0 {
        return None;
    }
    let (slope, intercept) = theil_sen(&series)?;
    let first = p99s[..window].iter().sum::<f64>() / window as f64;
    let last = p99s[p99s.len() - window..].iter().sum::<f64>() / window as f64;
    let (t0, t1) = (series.first()?.0, series.last()?.0);
    let fitted_start = slope * t0 + intercept;
    let base = if fitted_start > 0.0 {
        fitted_start
    } else {
        median(&mut p99s.clone())?
    };
    let pct = |s: f64| s * (t1 - t0) / base * 100.0;
    let (interval, serial_factor) = theil_sen_interval_serial(&series, DRIFT_Z);
    (base > 0.0).then(|| LatencyDrift {
        window,
        first_p99_us: first,
        last_p99_us: last,
        points: series.len(),
        fitted_start_p99_us: fitted_start,
        slope_us_per_hour: slope * 3600.0,
        drift_pct: pct(slope),
        drift_low_pct: interval.map(|(lo, _)| pct(lo)),
        drift_high_pct: interval.map(|(_, hi)| pct(hi)),
        serial_factor,
    })
}

/// The ranks of `v` (1-based, ties averaged).
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            r[k] = rank;
        }
        i = j + 1;
    }
    r
}

/// The p99 drift's verdict: fails only a rise whose lower confidence bound is beyond the
/// target; a fall, or a rise inside the intervals' spread, passes; too few intervals for a
/// bound is inconclusive.
fn drift_verdict(d: Option<&LatencyDrift>, warmup: usize, target: f64) -> Verdict {
    let v = |value, outcome, explanation| {
        verdict(
            "p99_drift".into(),
            value,
            "%",
            Some(target),
            Comparison::LowerBoundAtMost,
            outcome,
            explanation,
        )
    };
    let Some(d) = d else {
        return v(
            None,
            Outcome::Inconclusive,
            format!(
                "fewer than 2 intervals with ticks and a positive p99 after {warmup} warm-up \
                 intervals, no line to fit; at least {DRIFT_MIN_POINTS} needed ({TOO_SHORT})"
            ),
        );
    };
    let line = format!(
        "loop latency p99 over {} intervals after {warmup} warm-up: Theil-Sen slope {:+.1} \
         us/h from {:.2} us, fitted change {:+.1} % over the run (mean of the first {} \
         intervals {:.2} us, of the last {} {:.2} us)",
        d.points,
        d.slope_us_per_hour,
        d.fitted_start_p99_us,
        d.drift_pct,
        d.window,
        d.first_p99_us,
        d.window,
        d.last_p99_us,
    );
    let (Some(low), Some(high)) = (d.drift_low_pct, d.drift_high_pct) else {
        return v(
            Some(d.drift_pct),
            Outcome::Inconclusive,
            format!(
                "{line}; {} intervals are too few for a confidence interval on the slope, at \
                 least {DRIFT_MIN_POINTS} needed ({TOO_SHORT})",
                d.points
            ),
        );
    };
    let (outcome, why) = drift_outcome(low, d.drift_pct, target);
    v(
        Some(d.drift_pct),
        outcome,
        format!(
            "{line}; 90 % interval of the change [{low:+.1}, {high:+.1}] %{} ({why}; target: \
             lower end <= {target} %)",
            serial_note(d.serial_factor, d.points)
        ),
    )
}

/// What the serial correlation did to the interval, for the explanation.
fn serial_note(factor: f64, points: usize) -> String {
    if factor > 1.0 {
        format!(
            ", widened for the intervals' serial correlation (the host's spells: Hamed and \
             Rao's variance factor {factor:.2}, as if {:.0} independent intervals)",
            points as f64 / factor
        )
    } else {
        String::new()
    }
}

/// Fail when the interval's lower end `low` is beyond `target`, else pass, with the reason.
fn drift_outcome(low: f64, estimate: f64, target: f64) -> (Outcome, String) {
    if low > target {
        (
            Outcome::Fail,
            format!(
                "FAIL: even the interval's lower end rises more than {target} %, a rise beyond \
                 the intervals' own spread"
            ),
        )
    } else if estimate <= 0.0 {
        (
            Outcome::Pass,
            "pass: the p99 fell or held; a fall is the host getting quieter, not a drift"
                .to_owned(),
        )
    } else {
        (
            Outcome::Pass,
            format!(
                "pass: the interval's lower end is within {target} %, the rise is within the \
                 intervals' own spread (the host's noise)"
            ),
        )
    }
}

/// The misses' counts and verdict (informational unless the targets set one).
fn miss_verdict(
    points: &[IntervalPoint],
    after: &[IntervalPoint],
    target: Option<f64>,
) -> (Verdict, MissRate) {
    let per_million =
        |misses: u64, ticks: u64| (ticks > 0).then(|| misses as f64 / ticks as f64 * 1e6);
    let ticks: u64 = points.iter().map(|p| p.ticks).sum();
    let misses: u64 = points.iter().map(|p| p.misses).sum();
    let ticks_after: u64 = after.iter().map(|p| p.ticks).sum();
    let misses_after: u64 = after.iter().map(|p| p.misses).sum();
    let rate = MissRate {
        ticks,
        misses,
        per_million: per_million(misses, ticks),
        ticks_after_warmup: ticks_after,
        misses_after_warmup: misses_after,
        per_million_after_warmup: per_million(misses_after, ticks_after),
    };
    let after_text = rate
        .per_million_after_warmup
        .map_or("n/a".to_owned(), |v| format!("{v:.2}"));
    let (outcome, explanation) = match (rate.per_million, target) {
        (None, _) => (
            Outcome::Inconclusive,
            format!("no ticks in the series, no rate ({TOO_SHORT})"),
        ),
        (Some(v), t) => {
            let pass = t.is_none_or(|t| Comparison::AtMost.holds(v, t));
            let why = match t {
                Some(t) if pass => format!("pass: at most the target; target: <= {t}"),
                Some(t) => format!("FAIL: more than the target; target: <= {t}"),
                None => "informational: no target, a host's timing is no leak".to_owned(),
            };
            (
                pass_or_fail(pass),
                format!(
                    "{misses} misses in {ticks} ticks over the whole run = {v:.2} per million \
                     ({after_text} after warm-up) ({why})"
                ),
            )
        }
    };
    let v = verdict(
        "misses_per_million".into(),
        rate.per_million,
        "per million ticks",
        target,
        Comparison::AtMost,
        outcome,
        explanation,
    );
    (v, rate)
}

/// A bound broken at most this long after a tick the loop missed (the plant held its torque
/// for the loop's timing: no command in time, a stale or rejected one, a tick it woke too
/// late to ask for) is the miss's: the loop was held off, and is given this long to come
/// back, the lead a chaos fault's window gives (a 2-10 ms hold of this machine kind comes
/// back in 1-51 ms: the chaos soaks' delay faults). A break later than this after the last
/// miss, or with no miss before it, is the controller's own.
pub const MISS_SHADOW_S: f64 = 0.5;

/// The first intervals of `list`, for an explanation.
fn first_of(list: &[usize]) -> String {
    let first: Vec<String> = list.iter().take(10).map(|i| i.to_string()).collect();
    first.join(", ")
}

/// The bounds' verdict: the loop's accuracy over the whole soak, warm-up included. An
/// interval whose breaks all came within [`MISS_SHADOW_S`] after a missed tick is the misses'
/// (counted by `misses_per_million`, the host's timing or a fault's), shown, not failed.
fn bounds_verdict(points: &[IntervalPoint]) -> Verdict {
    let checked = points.iter().filter(|p| p.bounds_ok.is_some()).count();
    let of = |after_miss: bool| -> Vec<usize> {
        points
            .iter()
            .enumerate()
            .filter(|(_, p)| {
                p.bounds_ok == Some(false) && p.bounds_broken_after_miss_only == after_miss
            })
            .map(|(i, _)| i)
            .collect()
    };
    let (held, broken) = (of(true), of(false));
    let shadow = format!("{MISS_SHADOW_S} s");
    let held_text = if held.is_empty() {
        String::new()
    } else {
        format!(
            "; in {} (first: {}) they broke only within {shadow} after a tick the loop \
             missed (the plant held its torque for the loop's timing: see \
             misses_per_million) and came back within it",
            held.len(),
            first_of(&held)
        )
    };
    let (outcome, explanation) = if checked == 0 {
        (
            Outcome::Inconclusive,
            format!("no interval had a tick in the bounds window, nothing checked ({TOO_SHORT})"),
        )
    } else if broken.is_empty() && held.is_empty() {
        (
            Outcome::Pass,
            format!(
                "the bounds held in all {checked} intervals checked (pass: no tick broke them; \
                 target: 0)"
            ),
        )
    } else if broken.is_empty() {
        (
            Outcome::Pass,
            format!(
                "the bounds held in {} of {checked} intervals checked{held_text} (pass: no \
                 break of the controller's own; target: 0)",
                checked - held.len()
            ),
        )
    } else {
        (
            Outcome::Fail,
            format!(
                "the bounds were broken in {} of {checked} intervals checked with no missed \
                 tick in the {shadow} before, or over {shadow} after the last (first: {}){held_text} \
                 (FAIL: the controller left the scenario's bounds on its own; target: 0)",
                broken.len(),
                first_of(&broken)
            ),
        )
    };
    verdict(
        "bounds".into(),
        (checked > 0).then_some(broken.len() as f64),
        "intervals",
        Some(0.0),
        Comparison::AtMost,
        outcome,
        explanation,
    )
}

/// Computes every verdict of the series `points` (in time order) against `targets`.
pub fn evaluate(points: &[IntervalPoint], targets: &SoakTargets) -> SoakVerdicts {
    let n = points.len();
    let warmup = warmup_intervals(n, targets);
    let after = &points[warmup.min(n)..];
    let analysis_start_s = after.first().map(|p| p.start_s);
    let sampled = Sampled {
        warmup,
        in_loop: after.iter().filter(|p| !p.sampled_after_loop).collect(),
        skipped: after.iter().filter(|p| p.sampled_after_loop).count(),
        lives: 1,
    };
    let mut verdicts = Vec::new();
    let mut rss = Vec::new();
    let processes: BTreeSet<&String> = points.iter().flat_map(|p| p.rss_bytes.keys()).collect();
    for proc_name in processes {
        let life = sampled.longest_life(proc_name);
        let (v, trend) = rss_verdict(proc_name, &life, targets.rss_growth_pct_max);
        verdicts.push(v);
        rss.extend(trend);
    }
    let mut fds = Vec::new();
    let processes: BTreeSet<&String> = points.iter().flat_map(|p| p.fds.keys()).collect();
    for proc_name in processes {
        let life = sampled.longest_life(proc_name);
        let (v, trend) = fd_verdict(proc_name, &life, targets.fd_growth_max);
        verdicts.push(v);
        fds.extend(trend);
    }
    let drift = latency_drift(after, targets);
    verdicts.push(drift_verdict(
        drift.as_ref(),
        warmup,
        targets.p99_drift_pct_max,
    ));
    let (v, rate) = miss_verdict(points, after, targets.misses_per_million_max);
    verdicts.push(v);
    verdicts.push(bounds_verdict(points));
    let outcome = Outcome::combine(verdicts.iter().map(|v| v.outcome));
    SoakVerdicts {
        intervals: n,
        warmup_intervals: warmup,
        analysis_start_s,
        targets: targets.clone(),
        rss,
        fds,
        latency_drift: drift,
        misses: rate,
        verdicts,
        pass: outcome == Outcome::Pass,
        outcome,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PROCS: [&str; 2] = ["plant-proc", "controller-proc"];

    /// `n` one-minute intervals of 600_000 ticks with RSS, fds and p99 from the closures.
    fn series(
        n: usize,
        rss: impl Fn(usize, f64) -> u64,
        fds: impl Fn(usize) -> u64,
        p99: impl Fn(usize) -> f64,
    ) -> Vec<IntervalPoint> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 60.0;
                IntervalPoint {
                    start_s: t,
                    ticks: 600_000,
                    p99_us: p99(i),
                    max_us: p99(i) * 3.0,
                    misses: u64::from(i % 10 == 0),
                    rss_bytes: PROCS.iter().map(|p| (p.to_string(), rss(i, t))).collect(),
                    fds: PROCS.iter().map(|p| (p.to_string(), fds(i))).collect(),
                    pids: BTreeMap::new(),
                    bounds_ok: Some(true),
                    bounds_broken_after_miss_only: false,
                    sampled_after_loop: false,
                }
            })
            .collect()
    }

    const MIB: u64 = 1 << 20;

    /// Deterministic noise in [-1, 1): a linear congruential generator's draws.
    fn lcg(n: usize, seed: u64) -> Vec<f64> {
        let mut x = seed;
        (0..n)
            .map(|_| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            })
            .collect()
    }

    /// Spells of two levels (1 and `high`), switching with probability 1/20 per interval:
    /// a host's load coming and going. The first and last `ends` intervals are low and high.
    fn spells(n: usize, high: f64, ends: usize, seed: u64) -> Vec<f64> {
        let (draws, noise) = (lcg(n, seed), lcg(n, seed + 1));
        let mut on = false;
        (0..n)
            .map(|i| {
                if draws[i] > 0.9 {
                    on = !on;
                }
                let level = match (i < ends, i >= n - ends) {
                    (true, _) => 1.0,
                    (_, true) => high,
                    _ if on => high,
                    _ => 1.0,
                };
                level * (1.0 + 0.1 * noise[i])
            })
            .collect()
    }

    #[test]
    fn spells_widen_the_interval_and_independent_noise_does_not() {
        let noise = lcg(300, 7);
        let independent: Vec<(f64, f64)> = (0..300)
            .map(|i| (i as f64, 100.0 + 20.0 * noise[i]))
            .collect();
        let f = serial_correlation_factor(&independent);
        assert!((1.0..2.0).contains(&f), "{f}");
        let level = spells(300, 1.6, 40, 3);
        let spelled: Vec<(f64, f64)> = (0..300)
            .map(|i| (i as f64 * 10.0, 110.0 * level[i]))
            .collect();
        let f = serial_correlation_factor(&spelled);
        assert!(f > 3.0, "{f}");
        let (plain_lo, _) = theil_sen_interval(&spelled, DRIFT_Z).unwrap();
        let (interval, g) = theil_sen_interval_serial(&spelled, DRIFT_Z);
        let (lo, hi) = interval.unwrap();
        assert_eq!(f, g);
        assert!(lo < plain_lo && hi > lo, "{lo} {hi} {plain_lo}");
        // A line has no residual to correlate.
        let line: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, 2.0 * i as f64)).collect();
        assert_eq!(serial_correlation_factor(&line), 1.0);
        assert_eq!(serial_correlation_factor(&line[..2]), 1.0);
    }

    #[test]
    fn a_soak_of_spells_passes_and_a_drift_under_spells_fails() {
        // Low at the start, high at the end, spells between (the second default hour on the
        // AMD EPYC host: +34 %, Sen's plain interval [+22, +47] %).
        let level = spells(360, 1.6, 90, 5);
        let pts = series(360, |_, _| 20 * MIB, |_| 12, |i| 110.0 * level[i]);
        let v = evaluate(&pts, &SoakTargets::default());
        let d = v.get("p99_drift").unwrap();
        let drift = v.latency_drift.as_ref().unwrap();
        assert_eq!(d.outcome, Outcome::Pass, "{d:?}");
        assert!(d.explanation.contains("Hamed and Rao"), "{}", d.explanation);
        assert!(drift.serial_factor > 3.0, "{drift:?}");
        // Without the widening the same series would fail.
        let after: Vec<(f64, f64)> = pts[v.warmup_intervals..]
            .iter()
            .map(|p| (p.start_s, p.p99_us))
            .collect();
        let (lo, _) = theil_sen_interval(&after, DRIFT_Z).unwrap();
        let span = after.last().unwrap().0 - after[0].0;
        assert!(
            lo * span / drift.fitted_start_p99_us * 100.0 > 20.0,
            "{drift:?}"
        );
        // The same spells on a loop that doubles its p99 over the run: a drift, failed.
        let pts = series(
            360,
            |_, _| 20 * MIB,
            |_| 12,
            |i| 110.0 * level[i] * (1.0 + i as f64 / 359.0),
        );
        let d = evaluate(&pts, &SoakTargets::default());
        assert_eq!(d.get("p99_drift").unwrap().outcome, Outcome::Fail, "{d:?}");
    }

    #[test]
    fn ranks_average_ties() {
        assert_eq!(ranks(&[3.0, 1.0, 3.0, 2.0]), vec![3.5, 1.0, 3.5, 2.0]);
        assert_eq!(ranks(&[]), Vec::<f64>::new());
    }

    #[test]
    fn least_squares_is_exact_on_a_line() {
        let (s, c) = least_squares(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0), (f64::NAN, 0.0)]).unwrap();
        assert!((s - 2.0).abs() < 1e-12 && (c - 1.0).abs() < 1e-12);
        assert!(least_squares(&[(1.0, 1.0)]).is_none());
        assert!(least_squares(&[(1.0, 1.0), (1.0, 2.0)]).is_none());
    }

    #[test]
    fn warmup_rule() {
        let t = SoakTargets::default();
        assert_eq!(warmup_intervals(60, &t), 6); // 10 %
        assert_eq!(warmup_intervals(10, &t), 2); // at least 2
        assert_eq!(warmup_intervals(3, &t), 1); // leaves 2
        assert_eq!(warmup_intervals(2, &t), 0);
        assert_eq!(warmup_intervals(0, &t), 0);
    }

    #[test]
    fn flat_series_passes_everything() {
        // 1 h: RSS noisy around 20 MiB (+-4 KiB), fds constant, p99 about 30 us.
        let pts = series(
            60,
            |i, _| 20 * MIB + (i as u64 * 7919 % 8192),
            |_| 12,
            |i| 30.0 + (i % 3) as f64,
        );
        let v = evaluate(&pts, &SoakTargets::default());
        assert!(v.pass, "{:#?}", v.verdicts);
        assert_eq!(v.warmup_intervals, 6);
        assert_eq!(v.analysis_start_s, Some(360.0));
        assert_eq!(v.verdicts.len(), 2 + 2 + 1 + 1 + 1);
        let r = v.get("rss_growth[plant-proc]").unwrap();
        assert!(r.value.unwrap().abs() < 0.05, "{r:?}");
        assert_eq!(
            v.get("fd_growth[controller-proc]").unwrap().value,
            Some(0.0)
        );
        assert!(v.get("p99_drift").unwrap().value.unwrap().abs() < 5.0);
        // Misses at i = 0, 10, ..., 50: 6 in 36e6 ticks.
        let m = v.get("misses_per_million").unwrap();
        assert!((m.value.unwrap() - 6.0 / 36.0).abs() < 1e-9);
        assert!(m.pass && m.target.is_none());
        assert_eq!(v.misses.misses_after_warmup, 5);
        assert!(m.explanation.contains("informational"));
    }

    #[test]
    fn growing_rss_fails_with_its_slope() {
        // plant-proc grows 1 MiB per hour from 20 MiB: about 4.5 % over the 54 min after
        // warm-up; the slope is exact.
        let pts = series(
            60,
            |_, t| 20 * MIB + (t / 3600.0 * MIB as f64) as u64,
            |_| 12,
            |_| 30.0,
        );
        let v = evaluate(&pts, &SoakTargets::default());
        assert!(!v.pass);
        let r = v.get("rss_growth[plant-proc]").unwrap();
        assert!(!r.pass);
        let trend = &v.rss.iter().find(|t| t.process == "plant-proc").unwrap();
        assert!(
            (trend.slope_bytes_per_hour - MIB as f64).abs() < 10.0,
            "{trend:?}"
        );
        let expected = 1.0 * (59.0 - 6.0) / 60.0 / (20.0 + 0.1) * 100.0;
        assert!(
            (trend.growth_pct - expected).abs() < 0.01,
            "{trend:?} {expected}"
        );
        assert!(r.explanation.contains("FAIL") && r.explanation.contains("KiB/h"));
        // Slow growth (10 KiB/h on 20 MiB) passes.
        let pts = series(
            60,
            |_, t| 20 * MIB + (t / 3600.0 * 10240.0) as u64,
            |_| 12,
            |_| 30.0,
        );
        assert!(evaluate(&pts, &SoakTargets::default()).pass);
    }

    #[test]
    fn a_respawned_process_is_judged_over_its_longest_life_not_across_the_respawn() {
        // The observer is respawned after interval 7: the new process has 3 more fds and
        // 2 MiB more, flat; each life alone is flat.
        let mut pts = series(20, |_, _| 100 * MIB, |_| 70, |_| 50.0);
        for (i, p) in pts.iter_mut().enumerate() {
            let respawned = i > 7;
            for name in PROCS {
                p.pids.insert(name.to_string(), 1);
            }
            p.pids
                .insert("observer".into(), if respawned { 2 } else { 1 });
            p.fds
                .insert("observer".into(), if respawned { 73 } else { 70 });
            let rss = if respawned { 102 } else { 100 };
            p.rss_bytes.insert("observer".into(), rss * MIB);
        }
        let v = evaluate(&pts, &SoakTargets::default());
        for name in ["fd_growth[observer]", "rss_growth[observer]"] {
            let x = v.get(name).unwrap();
            assert_eq!(x.outcome, Outcome::Pass, "{x:?}");
            assert!(
                x.explanation.contains("longest life of 2"),
                "{}",
                x.explanation
            );
        }
        // Without pids the same samples are one series: the step fails.
        for p in &mut pts {
            p.pids.clear();
        }
        let v = evaluate(&pts, &SoakTargets::default());
        assert_eq!(v.get("fd_growth[observer]").unwrap().outcome, Outcome::Fail);
    }

    #[test]
    fn growth_during_warmup_only_is_excluded() {
        // RSS doubles over the first 2 intervals, then is flat.
        let pts = series(
            20,
            |i, _| {
                if i < 2 {
                    (10 + 5 * i as u64) * MIB
                } else {
                    20 * MIB
                }
            },
            |i| if i < 2 { 3 } else { 9 },
            |i| if i < 2 { 300.0 } else { 30.0 },
        );
        let v = evaluate(&pts, &SoakTargets::default());
        assert!(v.pass, "{:#?}", v.verdicts);
    }

    #[test]
    fn fd_leak_fails() {
        let pts = series(30, |_, _| 20 * MIB, |i| 10 + (i as u64) / 5, |_| 30.0);
        let v = evaluate(&pts, &SoakTargets::default());
        let f = v.get("fd_growth[plant-proc]").unwrap();
        assert!(!f.pass);
        // After 3 warm-up intervals: 10 + 3/5 = 10 -> 10 + 29/5 = 15.
        assert_eq!(f.value, Some(5.0));
        assert_eq!(v.fds[0].first, 10);
        assert_eq!(v.fds[0].last, 15);
        assert!(!v.pass);
        assert_eq!(v.failures().count(), 2);
    }

    #[test]
    fn drifting_p99_fails_and_stable_noise_passes() {
        // p99 from 30 us to 45 us linearly: the line's change over the intervals after warm-up.
        let pts = series(
            40,
            |_, _| 20 * MIB,
            |_| 12,
            |i| 30.0 + 15.0 * i as f64 / 39.0,
        );
        let v = evaluate(&pts, &SoakTargets::default());
        let d = v.get("p99_drift").unwrap();
        assert!(!d.pass, "{d:?}");
        let drift = v.latency_drift.as_ref().unwrap();
        assert_eq!(drift.window, 3);
        // After 4 warm-up intervals: the line from i = 4 to 39; the end windows' means (first
        // i = 4, 5, 6; last 37, 38, 39) in the explanation.
        let at = |i: f64| 30.0 + 15.0 * i / 39.0;
        assert_eq!(drift.points, 36);
        assert!(
            (drift.fitted_start_p99_us - at(4.0)).abs() < 1e-9,
            "{drift:?}"
        );
        assert!((drift.drift_pct - (at(39.0) - at(4.0)) / at(4.0) * 100.0).abs() < 1e-9);
        assert!((drift.first_p99_us - at(5.0)).abs() < 1e-9);
        assert!((drift.last_p99_us - at(38.0)).abs() < 1e-9);
        // A 10 % rise passes; so does a 30 % fall (a fall is no drift).
        let pts = series(
            40,
            |_, _| 20 * MIB,
            |_| 12,
            |i| if i < 20 { 30.0 } else { 33.0 },
        );
        assert!(
            evaluate(&pts, &SoakTargets::default())
                .get("p99_drift")
                .unwrap()
                .pass
        );
        let pts = series(
            40,
            |_, _| 20 * MIB,
            |_| 12,
            |i| if i < 20 { 30.0 } else { 21.0 },
        );
        assert!(
            evaluate(&pts, &SoakTargets::default())
                .get("p99_drift")
                .unwrap()
                .pass
        );
        // A single-interval spike in the middle does not count as drift (a least-squares line
        // would read -24 % here).
        let pts = series(
            40,
            |_, _| 20 * MIB,
            |_| 12,
            |i| if i == 20 { 900.0 } else { 30.0 },
        );
        assert!(
            evaluate(&pts, &SoakTargets::default())
                .get("p99_drift")
                .unwrap()
                .pass
        );
    }

    #[test]
    fn spells_of_the_host_are_not_drift_but_a_rise_under_them_is() {
        // The interval p99 switching between two levels in spells of a few intervals, with no
        // trend (as measured on the AMD EPYC host), starting with a low spell and ending with
        // a high one: the end windows' means read +60 %, the line does not.
        let spell = |i: usize| {
            if (i / 3).is_multiple_of(2) {
                62.0
            } else {
                100.0
            }
        };
        let pts = series(40, |_, _| 20 * MIB, |_| 12, |i| spell(i + 2));
        let v = evaluate(&pts, &SoakTargets::default());
        let drift = v.latency_drift.as_ref().unwrap();
        assert!(drift.last_p99_us / drift.first_p99_us > 1.5, "{drift:?}");
        assert!(v.get("p99_drift").unwrap().pass, "{drift:?}");
        // The same spells on a p99 that rises by half over the run: fails.
        let pts = series(
            40,
            |_, _| 20 * MIB,
            |_| 12,
            |i| spell(i + 2) * (1.0 + 0.5 * i as f64 / 39.0),
        );
        let v = evaluate(&pts, &SoakTargets::default());
        assert!(!v.get("p99_drift").unwrap().pass, "{:?}", v.latency_drift);
    }

    #[test]
    fn theil_sen_finds_the_line_through_outliers_and_bins_long_series() {
        let line = |x: f64| 3.0 + 0.5 * x;
        let mut pts: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, line(i as f64))).collect();
        for i in [3, 17, 31, 44] {
            pts[i].1 = 1e6;
        }
        pts.push((f64::NAN, 1.0));
        let (slope, intercept) = theil_sen(&pts).unwrap();
        assert!((slope - 0.5).abs() < 1e-12 && (intercept - 3.0).abs() < 1e-12);
        let (ls, _) = least_squares(&pts).unwrap();
        assert!((ls - 0.5).abs() > 1.0, "least squares is pulled: {ls}");
        // Longer than the cap: binned, the same line.
        let long: Vec<(f64, f64)> = (0..5000).map(|i| (i as f64, line(i as f64))).collect();
        let (slope, intercept) = theil_sen(&long).unwrap();
        assert!((slope - 0.5).abs() < 1e-9 && (intercept - 3.0).abs() < 1e-6);
        assert_eq!(theil_sen(&[(1.0, 2.0)]), None);
        assert_eq!(theil_sen(&[(1.0, 2.0), (1.0, 5.0)]), None);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }

    #[test]
    fn an_interval_that_broke_the_bounds_fails_the_soak_and_is_named() {
        let flat = || series(20, |_, _| 20 * MIB, |_| 12, |_| 30.0);
        let v = evaluate(&flat(), &SoakTargets::default());
        assert!(v.get("bounds").unwrap().pass, "{:?}", v.get("bounds"));
        assert!(v.pass);
        // The arm lost in interval 7 (a divergence late in a soak): the soak fails, whatever
        // the memory and latency say.
        let mut pts = flat();
        for p in &mut pts[7..] {
            p.bounds_ok = Some(false);
        }
        let v = evaluate(&pts, &SoakTargets::default());
        let b = v.get("bounds").unwrap();
        assert!(!b.pass && b.value == Some(13.0), "{b:?}");
        assert!(b.explanation.contains("first: 7"), "{}", b.explanation);
        assert!(!v.pass);
        // No interval with a tick in the window: nothing was checked, which is not a pass.
        let mut pts = flat();
        for p in &mut pts {
            p.bounds_ok = None;
        }
        assert!(
            !evaluate(&pts, &SoakTargets::default())
                .get("bounds")
                .unwrap()
                .pass
        );
    }

    #[test]
    fn bounds_broken_only_in_a_misses_shadow_pass_named_and_one_of_the_controller_fails() {
        let flat = || series(20, |_, _| 20 * MIB, |_| 12, |_| 30.0);
        // Intervals 4 and 11 broke the bounds only just after missed ticks: shown, passed.
        let mut pts = flat();
        for i in [4, 11] {
            pts[i].bounds_ok = Some(false);
            pts[i].bounds_broken_after_miss_only = true;
        }
        let v = evaluate(&pts, &SoakTargets::default());
        let b = v.get("bounds").unwrap();
        assert!(b.pass && b.value == Some(0.0), "{b:?}");
        assert!(
            b.explanation.contains("held in 18 of 20")
                && b.explanation.contains("in 2 (first: 4, 11)")
                && b.explanation.contains("0.5 s after a tick the loop missed"),
            "{}",
            b.explanation
        );
        // One more, interval 15, broke them on its own: the soak fails on it alone.
        pts[15].bounds_ok = Some(false);
        let v = evaluate(&pts, &SoakTargets::default());
        let b = v.get("bounds").unwrap();
        assert!(!b.pass && b.value == Some(1.0), "{b:?}");
        assert!(
            b.explanation.contains("broken in 1 of 20")
                && b.explanation.contains("(first: 15)")
                && b.explanation.contains("in 2 (first: 4, 11)"),
            "{}",
            b.explanation
        );
    }

    #[test]
    fn miss_target_and_too_little_data() {
        let pts = series(30, |_, _| 20 * MIB, |_| 12, |_| 30.0);
        let t = SoakTargets {
            misses_per_million_max: Some(0.1),
            ..SoakTargets::default()
        };
        let v = evaluate(&pts, &t);
        let m = v.get("misses_per_million").unwrap();
        // 3 misses in 18e6 ticks = 0.167 per million > 0.1.
        assert!(!m.pass, "{m:?}");
        assert!(m.explanation.contains("FAIL"));

        let v = evaluate(&pts[..1], &SoakTargets::default());
        assert!(!v.pass);
        assert!(v
            .verdicts
            .iter()
            .filter(|v| v.name != "misses_per_million" && v.name != "bounds")
            .all(|v| !v.pass && v.value.is_none()));
        // One interval is enough to check the bounds.
        assert!(v.get("bounds").unwrap().pass);
        let v = evaluate(&[], &SoakTargets::default());
        assert!(!v.pass);
        assert_eq!(v.verdicts.len(), 3);

        // Serializes and reads back (values of None become null).
        let json = serde_json::to_string(&evaluate(&pts[..1], &t)).unwrap();
        let back: SoakVerdicts = serde_json::from_str(&json).unwrap();
        assert_eq!(back, evaluate(&pts[..1], &t));
        assert!(json.contains("\"comparison\":\"<\""));
    }

    /// The issue's 30 s soak at 5 s intervals: 6 intervals (2 warm-up), the p99 falling as the
    /// host got quieter, every RSS flat, the monitor's fds 75 with one more in the last
    /// interval, sampled while it wrote its outputs after the others had left their loops.
    fn the_issues_short_soak() -> Vec<IntervalPoint> {
        let p99 = [80.0, 70.0, 64.7, 50.2, 41.0, 36.4];
        (0..6)
            .map(|i| {
                let mut procs: Vec<(&str, u64)> = vec![("monitor", 75)];
                if i < 5 {
                    procs.extend(PROCS.iter().map(|p| (*p, 12)));
                }
                IntervalPoint {
                    start_s: 5.0 * i as f64,
                    ticks: 50_000,
                    p99_us: p99[i],
                    max_us: 3.0 * p99[i],
                    misses: 0,
                    rss_bytes: procs
                        .iter()
                        .map(|(p, _)| (p.to_string(), 20 * MIB))
                        .collect(),
                    fds: procs
                        .iter()
                        .map(|&(p, f)| (p.to_string(), f + u64::from(i == 5 && p == "monitor")))
                        .collect(),
                    pids: BTreeMap::new(),
                    bounds_ok: Some(true),
                    bounds_broken_after_miss_only: false,
                    sampled_after_loop: i == 5,
                }
            })
            .collect()
    }

    #[test]
    fn a_falling_p99_passes_and_says_why() {
        let v = evaluate(&the_issues_short_soak(), &SoakTargets::default());
        let d = v.get("p99_drift").unwrap();
        assert!(d.value.unwrap() < -20.0, "{d:?}");
        assert_eq!(d.outcome, Outcome::Pass, "{d:?}");
        assert!(d.explanation.contains("fell"), "{}", d.explanation);
        assert_eq!(v.outcome, Outcome::Pass, "{:#?}", v.verdicts);
        // A long, steady fall too.
        let pts = series(40, |_, _| 20 * MIB, |_| 12, |i| 60.0 - i as f64);
        let v = evaluate(&pts, &SoakTargets::default());
        assert_eq!(v.get("p99_drift").unwrap().outcome, Outcome::Pass);
    }

    #[test]
    fn a_last_sample_taken_after_a_process_left_its_loop_is_not_used() {
        let pts = the_issues_short_soak();
        let v = evaluate(&pts, &SoakTargets::default());
        let f = v.get("fd_growth[monitor]").unwrap();
        assert_eq!((f.outcome, f.value), (Outcome::Pass, Some(0.0)), "{f:?}");
        assert!(f.explanation.contains("3 samples"), "{}", f.explanation);
        assert!(f.explanation.contains("1 taken after"), "{}", f.explanation);
        // The processes that had left show no sample there: their verdicts use 3 too.
        let r = v.get("rss_growth[plant-proc]").unwrap();
        assert!(r.pass && r.explanation.contains("3 samples"), "{r:?}");
        // The same sample not marked counts, and fails (the issue's false verdict).
        let mut unmarked = pts;
        unmarked[5].sampled_after_loop = false;
        let v = evaluate(&unmarked, &SoakTargets::default());
        let f = v.get("fd_growth[monitor]").unwrap();
        assert_eq!((f.outcome, f.value), (Outcome::Fail, Some(1.0)), "{f:?}");
        assert_eq!(v.outcome, Outcome::Fail);
    }

    /// A deterministic noise in [-1, 1): the host's spread.
    fn noise(i: usize) -> f64 {
        ((i as u64 * 2_654_435_761 % 1000) as f64 / 500.0) - 1.0
    }

    #[test]
    fn a_rise_inside_the_noise_passes() {
        // 12 intervals of a p99 that scatters +-40 % around a line rising 25 % over the run:
        // the estimate reads beyond the target (the old |x| <= 20 % failed it), but the
        // interval's lower end does not, since the scatter could make it.
        let pts = series(
            12,
            |_, _| 20 * MIB,
            |_| 12,
            |i| 50.0 * (1.0 + 0.25 * i as f64 / 11.0) * (1.0 + 0.4 * noise(i)),
        );
        let v = evaluate(&pts, &SoakTargets::default());
        let d = v.latency_drift.as_ref().unwrap();
        let low = d.drift_low_pct.unwrap();
        assert!(
            d.drift_pct > 20.0 && low < 20.0 && d.drift_high_pct.unwrap() > d.drift_pct,
            "{d:?}"
        );
        let verdict = v.get("p99_drift").unwrap();
        assert_eq!(verdict.outcome, Outcome::Pass, "{verdict:?}");
        assert!(verdict.explanation.contains("spread"), "{verdict:?}");
    }

    #[test]
    fn a_clear_rise_fails_even_in_a_short_run() {
        // 4 intervals after warm-up rising steadily 40 -> 70 us: every pairwise slope rises.
        let mut pts = the_issues_short_soak();
        for (p, us) in pts.iter_mut().zip([40.0, 40.0, 40.0, 50.0, 60.0, 70.0]) {
            p.p99_us = us;
        }
        let v = evaluate(&pts, &SoakTargets::default());
        let d = v.get("p99_drift").unwrap();
        assert_eq!(d.outcome, Outcome::Fail, "{d:?}");
        assert!(d
            .explanation
            .contains("FAIL: even the interval's lower end"));
        assert_eq!(v.outcome, Outcome::Fail);
        // A long run rising 60 % under +-20 % noise.
        let pts = series(
            40,
            |_, _| 20 * MIB,
            |_| 12,
            |i| 40.0 * (1.0 + 0.6 * i as f64 / 39.0) * (1.0 + 0.2 * noise(i)),
        );
        let v = evaluate(&pts, &SoakTargets::default());
        let d = v.get("p99_drift").unwrap();
        assert_eq!(d.outcome, Outcome::Fail, "{d:?}");
    }

    #[test]
    fn too_few_intervals_is_inconclusive_not_a_failure() {
        // 5 intervals: 2 warm-up, 3 left, too few for a confidence interval on the slope.
        let pts = series(5, |_, _| 20 * MIB, |_| 12, |i| 30.0 + 10.0 * i as f64);
        let v = evaluate(&pts, &SoakTargets::default());
        let d = v.get("p99_drift").unwrap();
        assert_eq!(d.outcome, Outcome::Inconclusive, "{d:?}");
        assert!(!d.pass && d.value.is_some());
        assert!(d.explanation.contains("inconclusive") && d.explanation.contains("exits 4"));
        assert_eq!(v.outcome, Outcome::Inconclusive);
        assert!(!v.pass);
        assert_eq!(v.failures().count(), 0);
        assert_eq!(v.inconclusive().count(), 1);
        // Fewer still: the growth verdicts cannot tell either, and say so.
        let v = evaluate(&pts[..1], &SoakTargets::default());
        let r = v.get("rss_growth[plant-proc]").unwrap();
        assert_eq!(r.outcome, Outcome::Inconclusive, "{r:?}");
        assert_eq!(v.outcome, Outcome::Inconclusive);
        // A failure elsewhere still fails the soak.
        let mut pts = pts;
        pts[1].bounds_ok = Some(false);
        assert_eq!(
            evaluate(&pts, &SoakTargets::default()).outcome,
            Outcome::Fail
        );
    }

    #[test]
    fn sens_interval_brackets_the_slope_and_needs_four_points() {
        let line: Vec<(f64, f64)> = (0..4).map(|i| (i as f64, 2.0 * i as f64)).collect();
        assert_eq!(theil_sen_interval(&line, DRIFT_Z), Some((2.0, 2.0)));
        assert_eq!(theil_sen_interval(&line[..3], DRIFT_Z), None);
        let noisy: Vec<(f64, f64)> = (0..30)
            .map(|i| (i as f64, i as f64 + 5.0 * noise(i)))
            .collect();
        let (lo, hi) = theil_sen_interval(&noisy, DRIFT_Z).unwrap();
        let (slope, _) = theil_sen(&noisy).unwrap();
        assert!(lo < slope && slope < hi && lo > 0.0, "{lo} {slope} {hi}");
        assert_eq!(
            Outcome::combine([Outcome::Pass, Outcome::Inconclusive]),
            Outcome::Inconclusive
        );
        assert_eq!(
            Outcome::combine([Outcome::Inconclusive, Outcome::Fail, Outcome::Pass]),
            Outcome::Fail
        );
    }
}
