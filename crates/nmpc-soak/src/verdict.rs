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
//! | `p99_drift` | change of the interval p99 over the run after warm-up, % of its start, from the Theil-Sen line (the median of the pairwise slopes; the mean p99 of the first and last `drift_window` intervals in the explanation) | `|drift| <= 20 %` |
//! | `misses_per_million` | deadline misses per million ticks over the whole run | none (informational) unless set |
//! | `bounds` | intervals in which a tick broke the scenario's bounds (tracking and observer errors; the monitor checks them from the bounds window's start to the soak's end) | `0` |
//!
//! A verdict whose value cannot be computed (too few intervals, no data) fails.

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
    /// Whether the interval's ticks in the bounds window kept the bounds (`None`: none was in
    /// the window).
    #[serde(default)]
    pub bounds_ok: Option<bool>,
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
    /// |p99 drift| must be at most this, % (default 20).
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
}

impl Comparison {
    /// Whether `value` meets `target`.
    pub fn holds(self, value: f64, target: f64) -> bool {
        match self {
            Self::Below => value < target,
            Self::AtMost => value <= target,
            Self::AbsAtMost => value.abs() <= target,
        }
    }

    /// The comparison as text: `<`, `<=` or `|x|<=`.
    pub fn symbol(self) -> &'static str {
        match self {
            Self::Below => "<",
            Self::AtMost => "<=",
            Self::AbsAtMost => "|x|<=",
        }
    }
}

/// One pass/fail verdict.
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
    /// Whether the target is met (an informational verdict passes when it has a value).
    pub pass: bool,
    /// One sentence: what was measured over what, and against what.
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
}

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
    /// The verdicts, in the order rss, fd, drift, misses.
    pub verdicts: Vec<Verdict>,
    /// Whether every verdict passed.
    pub pass: bool,
}

impl SoakVerdicts {
    /// The verdict named `name`.
    pub fn get(&self, name: &str) -> Option<&Verdict> {
        self.verdicts.iter().find(|v| v.name == name)
    }

    /// The verdicts that failed.
    pub fn failures(&self) -> impl Iterator<Item = &Verdict> {
        self.verdicts.iter().filter(|v| !v.pass)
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

/// Theil-Sen line through `points` (x, y): `Some((slope, intercept))` with the slope the
/// median of the slopes between every two points of different x, the intercept the median
/// of `y - slope x`; `None` with fewer than 2 finite points or all x equal. Robust to
/// outliers (up to about 29 % of the points) where [`least_squares`] is not. Non-finite
/// points are skipped; more than [`THEIL_SEN_MAX_POINTS`] are averaged down to that many.
pub fn theil_sen(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let finite = finite_points(points);
    let pts: Vec<(f64, f64)> = if finite.len() > THEIL_SEN_MAX_POINTS {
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
    } else {
        finite
    };
    let mut slopes = Vec::with_capacity(pts.len() * pts.len().saturating_sub(1) / 2);
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            let dx = b.0 - a.0;
            if dx != 0.0 {
                slopes.push((b.1 - a.1) / dx);
            }
        }
    }
    let slope = median(&mut slopes)?;
    let mut residuals: Vec<f64> = pts.iter().map(|p| p.1 - slope * p.0).collect();
    Some((slope, median(&mut residuals)?))
}

fn mib(bytes: f64) -> f64 {
    bytes / (1024.0 * 1024.0)
}

/// Computes every verdict of the series `points` (in time order) against `targets`.
pub fn evaluate(points: &[IntervalPoint], targets: &SoakTargets) -> SoakVerdicts {
    let n = points.len();
    let warmup = warmup_intervals(n, targets);
    let after = &points[warmup.min(n)..];
    let analysis_start_s = after.first().map(|p| p.start_s);
    let mut verdicts = Vec::new();

    // RSS per process.
    let processes: BTreeSet<&String> = points.iter().flat_map(|p| p.rss_bytes.keys()).collect();
    let mut rss = Vec::new();
    for proc_name in processes {
        let samples: Vec<(f64, u64)> = after
            .iter()
            .filter_map(|p| p.rss_bytes.get(proc_name).map(|&b| (p.start_s, b)))
            .collect();
        let name = format!("rss_growth[{proc_name}]");
        let xy: Vec<(f64, f64)> = samples.iter().map(|&(t, b)| (t, b as f64)).collect();
        let fit = least_squares(&xy);
        let trend = fit.and_then(|(slope, intercept)| {
            let (t0, b0) = *samples.first()?;
            let (t1, b1) = *samples.last()?;
            let fitted_start = slope * t0 + intercept;
            let base = if fitted_start > 0.0 {
                fitted_start
            } else {
                xy.iter().map(|p| p.1).sum::<f64>() / xy.len() as f64
            };
            (base > 0.0).then(|| RssTrend {
                process: proc_name.clone(),
                points: samples.len(),
                first_bytes: b0,
                last_bytes: b1,
                slope_bytes_per_hour: slope * 3600.0,
                fitted_start_bytes: fitted_start,
                growth_pct: slope * (t1 - t0) / base * 100.0,
            })
        });
        let target = targets.rss_growth_pct_max;
        verdicts.push(match &trend {
            Some(t) => {
                let pass = Comparison::Below.holds(t.growth_pct, target);
                Verdict {
                    name,
                    value: Some(t.growth_pct),
                    unit: "%".into(),
                    target: Some(target),
                    comparison: Comparison::Below,
                    pass,
                    explanation: format!(
                        "{proc_name} RSS {:.2} -> {:.2} MiB over {} samples after {warmup} \
                         warm-up intervals; least-squares slope {:+.1} KiB/h, fitted growth \
                         {:+.3} % over the run ({}; target: growth < {target} %)",
                        mib(t.first_bytes as f64),
                        mib(t.last_bytes as f64),
                        t.points,
                        t.slope_bytes_per_hour / 1024.0,
                        t.growth_pct,
                        if pass { "pass" } else { "FAIL" },
                    ),
                }
            }
            None => Verdict {
                name,
                value: None,
                unit: "%".into(),
                target: Some(target),
                comparison: Comparison::Below,
                pass: false,
                explanation: format!(
                    "{proc_name}: {} RSS samples after {warmup} warm-up intervals, at least 2 \
                     at distinct times needed (FAIL: not enough data)",
                    samples.len()
                ),
            },
        });
        if let Some(t) = trend {
            rss.push(t);
        }
    }

    // fds per process.
    let processes: BTreeSet<&String> = points.iter().flat_map(|p| p.fds.keys()).collect();
    let mut fds = Vec::new();
    for proc_name in processes {
        let samples: Vec<u64> = after
            .iter()
            .filter_map(|p| p.fds.get(proc_name).copied())
            .collect();
        let name = format!("fd_growth[{proc_name}]");
        let target = targets.fd_growth_max;
        match (samples.first(), samples.last()) {
            (Some(&first), Some(&last)) if samples.len() >= 2 => {
                let growth = last as i64 - first as i64;
                let max = samples.iter().copied().max().unwrap_or(last);
                let pass = growth <= target;
                verdicts.push(Verdict {
                    name,
                    value: Some(growth as f64),
                    unit: "fds".into(),
                    target: Some(target as f64),
                    comparison: Comparison::AtMost,
                    pass,
                    explanation: format!(
                        "{proc_name} open fds {first} -> {last} (max {max}) over {} samples \
                         after {warmup} warm-up intervals ({}; target: growth <= {target})",
                        samples.len(),
                        if pass { "pass" } else { "FAIL" },
                    ),
                });
                fds.push(FdTrend {
                    process: proc_name.clone(),
                    first,
                    last,
                    max,
                    growth,
                });
            }
            _ => verdicts.push(Verdict {
                name,
                value: None,
                unit: "fds".into(),
                target: Some(target as f64),
                comparison: Comparison::AtMost,
                pass: false,
                explanation: format!(
                    "{proc_name}: {} fd samples after {warmup} warm-up intervals, at least 2 \
                     needed (FAIL: not enough data)",
                    samples.len()
                ),
            }),
        }
    }

    // p99 drift.
    let series: Vec<(f64, f64)> = after
        .iter()
        .filter(|p| p.ticks > 0 && p.p99_us.is_finite() && p.start_s.is_finite())
        .map(|p| (p.start_s, p.p99_us))
        .collect();
    let p99s: Vec<f64> = series.iter().map(|p| p.1).collect();
    let window = targets.drift_window.max(1).min(p99s.len() / 2);
    let latency_drift = (window >= 1)
        .then(|| {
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
            (base > 0.0).then(|| LatencyDrift {
                window,
                first_p99_us: first,
                last_p99_us: last,
                points: series.len(),
                fitted_start_p99_us: fitted_start,
                slope_us_per_hour: slope * 3600.0,
                drift_pct: slope * (t1 - t0) / base * 100.0,
            })
        })
        .flatten();
    let target = targets.p99_drift_pct_max;
    verdicts.push(match &latency_drift {
        Some(d) => {
            let pass = Comparison::AbsAtMost.holds(d.drift_pct, target);
            Verdict {
                name: "p99_drift".into(),
                value: Some(d.drift_pct),
                unit: "%".into(),
                target: Some(target),
                comparison: Comparison::AbsAtMost,
                pass,
                explanation: format!(
                    "loop latency p99 over {} intervals after {warmup} warm-up: Theil-Sen \
                     slope {:+.1} us/h from {:.2} us, fitted change {:+.1} % over the run ({}; \
                     target: |drift| <= {target} %); mean of the first {} intervals {:.2} us, \
                     of the last {} {:.2} us",
                    d.points,
                    d.slope_us_per_hour,
                    d.fitted_start_p99_us,
                    d.drift_pct,
                    if pass { "pass" } else { "FAIL" },
                    d.window,
                    d.first_p99_us,
                    d.window,
                    d.last_p99_us,
                ),
            }
        }
        None => Verdict {
            name: "p99_drift".into(),
            value: None,
            unit: "%".into(),
            target: Some(target),
            comparison: Comparison::AbsAtMost,
            pass: false,
            explanation: format!(
                "{} intervals with ticks and a positive p99 after {warmup} warm-up intervals, \
                 at least 2 needed (FAIL: not enough data)",
                p99s.len()
            ),
        },
    });

    // Misses.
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
    let target = targets.misses_per_million_max;
    let pass = match (rate.per_million, target) {
        (Some(v), Some(t)) => Comparison::AtMost.holds(v, t),
        (Some(_), None) => true,
        (None, _) => false,
    };
    let after_text = rate
        .per_million_after_warmup
        .map_or("n/a".to_owned(), |v| format!("{v:.2}"));
    verdicts.push(Verdict {
        name: "misses_per_million".into(),
        value: rate.per_million,
        unit: "per million ticks".into(),
        target,
        comparison: Comparison::AtMost,
        pass,
        explanation: match (rate.per_million, target) {
            (Some(v), t) => format!(
                "{misses} misses in {ticks} ticks over the whole run = {v:.2} per million \
                 ({after_text} after warm-up) ({})",
                match t {
                    Some(t) if pass => format!("pass; target: <= {t}"),
                    Some(t) => format!("FAIL; target: <= {t}"),
                    None => "informational: no target".to_owned(),
                }
            ),
            (None, _) => "no ticks in the series (FAIL: not enough data)".to_owned(),
        },
    });

    // Bounds: the loop's accuracy over the whole soak, warm-up included.
    let checked = points.iter().filter(|p| p.bounds_ok.is_some()).count();
    let broken: Vec<usize> = points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.bounds_ok == Some(false))
        .map(|(i, _)| i)
        .collect();
    let pass = checked > 0 && broken.is_empty();
    verdicts.push(Verdict {
        name: "bounds".into(),
        value: (checked > 0).then_some(broken.len() as f64),
        unit: "intervals".into(),
        target: Some(0.0),
        comparison: Comparison::AtMost,
        pass,
        explanation: if checked == 0 {
            "no interval had a tick in the bounds window (FAIL: not enough data)".to_owned()
        } else if broken.is_empty() {
            format!("the bounds held in all {checked} intervals checked (pass; target: 0)")
        } else {
            let first: Vec<String> = broken.iter().take(10).map(|i| i.to_string()).collect();
            format!(
                "the bounds were broken in {} of {checked} intervals checked (first: {}) (FAIL; target: 0)",
                broken.len(),
                first.join(", ")
            )
        },
    });

    let pass = verdicts.iter().all(|v| v.pass);
    SoakVerdicts {
        intervals: n,
        warmup_intervals: warmup,
        analysis_start_s,
        targets: targets.clone(),
        rss,
        fds,
        latency_drift,
        misses: rate,
        verdicts,
        pass,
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
                    bounds_ok: Some(true),
                }
            })
            .collect()
    }

    const MIB: u64 = 1 << 20;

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
        // A 10 % rise passes; a 30 % fall fails too (|drift|).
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
            !evaluate(&pts, &SoakTargets::default())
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
}
