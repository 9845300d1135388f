//! The soak report: totals, one row per interval and the verdicts, as JSON and Markdown, and
//! its figures (drawn with `nmpc-plot`):
//!
//! - [`LATENCY_PLOT`]: p50 / p99 / p99.9 / max of the loop latency per interval over time
//!   (log y, us);
//! - [`RSS_PLOT`]: RSS per process over time (MiB);
//! - [`DISTRIBUTION_PLOT`]: the whole run's loop-latency percentile distribution, when the
//!   report was built with the run's merged histogram.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use nmpc_plot::{plot_latency, plot_series, LatencySeries, PlotError};
use serde::{Deserialize, Serialize};

use crate::verdict::{evaluate, IntervalPoint, Outcome, SoakTargets, SoakVerdicts};

/// File name of the per-interval percentile plot.
pub const LATENCY_PLOT: &str = "soak_latency.png";
/// File name of the RSS plot.
pub const RSS_PLOT: &str = "soak_rss.png";
/// File name of the whole-run latency distribution plot.
pub const DISTRIBUTION_PLOT: &str = "soak_latency_distribution.png";
/// File name of the JSON report.
pub const JSON_REPORT: &str = "soak_report.json";
/// File name of the Markdown report.
pub const MARKDOWN_REPORT: &str = "soak_report.md";

/// The percentiles of the whole-run distribution kept in [`SoakTotals::percentiles`].
pub const TOTAL_PERCENTILES: [f64; 8] = [0.0, 50.0, 90.0, 99.0, 99.9, 99.99, 99.999, 100.0];

/// Why the report could not be written; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A file or directory could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The JSON could not be produced.
    #[error("cannot serialize {}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: serde_json::Error,
    },
    /// A figure could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// One row of the per-interval table.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IntervalRow {
    /// 0-based interval number.
    pub index: usize,
    /// Start, s since the soak's start.
    pub start_s: f64,
    /// Length, s.
    pub length_s: f64,
    /// Loop ticks (the loop-latency histogram's count).
    pub ticks: u64,
    /// Loop latency p50, us.
    pub p50_us: f64,
    /// Loop latency p99, us.
    pub p99_us: f64,
    /// Loop latency p99.9, us.
    pub p999_us: f64,
    /// Loop latency max, us.
    pub max_us: f64,
    /// Deadline misses.
    pub misses: u64,
    /// RSS per process, bytes.
    pub rss_bytes: BTreeMap<String, u64>,
    /// Open fds per process.
    pub fds: BTreeMap<String, u64>,
    /// The pid of each process when sampled (a respawn shows as a new pid).
    #[serde(default)]
    pub pids: BTreeMap<String, u32>,
    /// Whether every tick of the interval inside the bounds window kept the scenario's bounds
    /// (`None`: no tick of it was in the window).
    #[serde(default)]
    pub bounds_ok: Option<bool>,
    /// The interval broke the bounds only within [`crate::verdict::MISS_SHADOW_S`] after a
    /// tick the loop missed.
    #[serde(default)]
    pub bounds_broken_after_miss_only: bool,
    /// The RSS and fds were sampled after a process had left its loop (the run's last
    /// interval, or a process exiting): shown, marked `(s)`, but left out of the verdicts.
    #[serde(default)]
    pub sampled_after_loop: bool,
}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    if h.is_empty() {
        0.0
    } else {
        h.value_at_quantile(q) as f64 / 1000.0
    }
}

impl IntervalRow {
    /// The row of interval `index` from its loop-latency histogram (ns): ticks = count,
    /// percentiles and max converted to us (0 for an empty histogram).
    pub fn from_histogram(
        index: usize,
        start_s: f64,
        length_s: f64,
        loop_latency_ns: &Histogram<u64>,
        misses: u64,
        rss_bytes: BTreeMap<String, u64>,
        fds: BTreeMap<String, u64>,
    ) -> Self {
        let h = loop_latency_ns;
        Self {
            index,
            start_s,
            length_s,
            ticks: h.len(),
            p50_us: us(h, 0.5),
            p99_us: us(h, 0.99),
            p999_us: us(h, 0.999),
            max_us: if h.is_empty() {
                0.0
            } else {
                h.max() as f64 / 1000.0
            },
            misses,
            rss_bytes,
            fds,
            pids: BTreeMap::new(),
            bounds_ok: None,
            bounds_broken_after_miss_only: false,
            sampled_after_loop: false,
        }
    }

    /// The same row with the interval's bounds verdict, and whether its breaks were all
    /// within the shadow of a missed tick.
    pub fn with_bounds(mut self, bounds_ok: Option<bool>, after_miss_only: bool) -> Self {
        self.bounds_ok = bounds_ok;
        self.bounds_broken_after_miss_only = after_miss_only && bounds_ok == Some(false);
        self
    }

    /// Sets the pids the row's samples were taken of.
    pub fn with_pids(mut self, pids: BTreeMap<String, u32>) -> Self {
        self.pids = pids;
        self
    }

    /// The same row, its RSS and fds marked as sampled after a process had left its loop.
    pub fn with_sampled_after_loop(mut self, after_loop: bool) -> Self {
        self.sampled_after_loop = after_loop;
        self
    }

    /// The row as the verdicts see it.
    pub fn point(&self) -> IntervalPoint {
        IntervalPoint {
            start_s: self.start_s,
            ticks: self.ticks,
            p99_us: self.p99_us,
            max_us: self.max_us,
            misses: self.misses,
            rss_bytes: self.rss_bytes.clone(),
            fds: self.fds.clone(),
            pids: self.pids.clone(),
            bounds_ok: self.bounds_ok,
            bounds_broken_after_miss_only: self.bounds_broken_after_miss_only,
            sampled_after_loop: self.sampled_after_loop,
        }
    }
}

/// The run's totals.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SoakTotals {
    /// From the first interval's start to the last one's end, s.
    pub duration_s: f64,
    /// Intervals.
    pub intervals: usize,
    /// Ticks.
    pub ticks: u64,
    /// Deadline misses.
    pub misses: u64,
    /// Misses per million ticks (`None` without ticks).
    pub misses_per_million: Option<f64>,
    /// Whole-run loop latency p50, us (`None` without the merged histogram).
    pub p50_us: Option<f64>,
    /// Whole-run p99, us.
    pub p99_us: Option<f64>,
    /// Whole-run p99.9, us.
    pub p999_us: Option<f64>,
    /// Whole-run p99.99, us.
    pub p9999_us: Option<f64>,
    /// Whole-run max, us (from the histogram, else the largest interval max).
    pub max_us: Option<f64>,
    /// (percentile, us) at [`TOTAL_PERCENTILES`] (empty without the merged histogram).
    pub percentiles: Vec<(f64, f64)>,
    /// Largest RSS sample per process, bytes.
    pub peak_rss_bytes: BTreeMap<String, u64>,
    /// Last fd sample per process.
    pub final_fds: BTreeMap<String, u64>,
}

/// The soak report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoakReport {
    /// What was soaked (run id, scenario, host...).
    pub title: String,
    /// The loop's latency budget, us, drawn on the distribution plot (`None`: not drawn).
    pub budget_us: Option<f64>,
    /// Totals.
    pub totals: SoakTotals,
    /// One row per interval.
    pub intervals: Vec<IntervalRow>,
    /// The verdicts.
    pub verdicts: SoakVerdicts,
    /// A chaos soak's faults (`launch soak --chaos`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chaos: Option<crate::chaos::ChaosReport>,
}

/// The files [`SoakReport::write_all`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SoakOutputs {
    /// [`JSON_REPORT`].
    pub json: PathBuf,
    /// [`MARKDOWN_REPORT`].
    pub markdown: PathBuf,
    /// The figures.
    pub plots: Vec<PathBuf>,
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn md_cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

fn opt_us(v: Option<f64>) -> String {
    v.map_or("n/a".to_owned(), |v| format!("{v:.2}"))
}

impl SoakReport {
    /// Builds the report of `rows` (in time order): totals (whole-run percentiles from
    /// `overall_loop_latency_ns`, the merged loop-latency histogram in ns, when given) and
    /// the verdicts against `targets`.
    pub fn build(
        title: &str,
        rows: Vec<IntervalRow>,
        overall_loop_latency_ns: Option<&Histogram<u64>>,
        targets: &SoakTargets,
    ) -> Self {
        let points: Vec<IntervalPoint> = rows.iter().map(IntervalRow::point).collect();
        let verdicts = evaluate(&points, targets);
        let ticks: u64 = rows.iter().map(|r| r.ticks).sum();
        let misses: u64 = rows.iter().map(|r| r.misses).sum();
        let duration_s = match (rows.first(), rows.last()) {
            (Some(a), Some(b)) => b.start_s + b.length_s - a.start_s,
            _ => 0.0,
        };
        let mut peak_rss_bytes = BTreeMap::new();
        let mut final_fds = BTreeMap::new();
        for r in &rows {
            for (p, &b) in &r.rss_bytes {
                let e = peak_rss_bytes.entry(p.clone()).or_insert(0);
                *e = b.max(*e);
            }
            for (p, &f) in &r.fds {
                final_fds.insert(p.clone(), f);
            }
        }
        let h = overall_loop_latency_ns.filter(|h| !h.is_empty());
        let q = |q: f64| h.map(|h| us(h, q));
        let interval_max = rows
            .iter()
            .map(|r| r.max_us)
            .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
        let totals = SoakTotals {
            duration_s,
            intervals: rows.len(),
            ticks,
            misses,
            misses_per_million: (ticks > 0).then(|| misses as f64 / ticks as f64 * 1e6),
            p50_us: q(0.5),
            p99_us: q(0.99),
            p999_us: q(0.999),
            p9999_us: q(0.9999),
            max_us: h.map(|h| h.max() as f64 / 1000.0).or(interval_max),
            percentiles: h.map_or_else(Vec::new, |h| {
                TOTAL_PERCENTILES
                    .iter()
                    .map(|&p| (p, us(h, p / 100.0)))
                    .collect()
            }),
            peak_rss_bytes,
            final_fds,
        };
        Self {
            title: title.to_owned(),
            budget_us: None,
            totals,
            intervals: rows,
            verdicts,
            chaos: None,
        }
    }

    /// Adds a chaos soak's faults and their verdict (`chaos_recovery`).
    pub fn with_chaos(mut self, chaos: crate::chaos::ChaosReport) -> Self {
        self.verdicts.push(chaos.verdict());
        self.chaos = Some(chaos);
        self
    }

    /// Sets the latency budget drawn on the distribution plot.
    pub fn with_budget_us(mut self, budget_us: f64) -> Self {
        self.budget_us = Some(budget_us);
        self
    }

    /// The report as pretty-printed JSON.
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string_pretty(self)
    }

    /// The report as Markdown: the overall verdict, the totals, the verdicts table and the
    /// per-interval table.
    pub fn to_markdown(&self) -> String {
        let v = &self.verdicts;
        let failed = v.failures().count();
        let inconclusive = v.inconclusive().count();
        let mut md = String::new();
        let _ = writeln!(md, "# Soak report: {}\n", self.title);
        let _ = writeln!(
            md,
            "**Verdict: {}** ({} verdicts, {} failed, {} inconclusive)\n",
            v.outcome.label().to_uppercase(),
            v.verdicts.len(),
            failed,
            inconclusive
        );
        self.totals_md(&mut md);
        self.verdicts_md(&mut md);
        if let Some(c) = &self.chaos {
            md.push('\n');
            md.push_str(&c.to_markdown());
        }
        self.intervals_md(&mut md);
        md
    }

    /// The report's totals table.
    fn totals_md(&self, md: &mut String) {
        let (t, v) = (&self.totals, &self.verdicts);
        md.push_str("## Totals\n\n| quantity | value |\n|---|---|\n");
        let _ = writeln!(md, "| duration | {:.1} s |", t.duration_s);
        let _ = writeln!(
            md,
            "| intervals | {} ({} warm-up) |",
            t.intervals, v.warmup_intervals
        );
        let _ = writeln!(md, "| ticks | {} |", t.ticks);
        let _ = writeln!(
            md,
            "| deadline misses | {} ({} per million ticks) |",
            t.misses,
            t.misses_per_million
                .map_or("n/a".to_owned(), |m| format!("{m:.2}"))
        );
        let _ = writeln!(
            md,
            "| loop latency p50 / p99 / p99.9 / p99.99 / max | {} / {} / {} / {} / {} us |",
            opt_us(t.p50_us),
            opt_us(t.p99_us),
            opt_us(t.p999_us),
            opt_us(t.p9999_us),
            opt_us(t.max_us)
        );
        for (p, &b) in &t.peak_rss_bytes {
            let _ = writeln!(md, "| peak RSS {} | {:.2} MiB |", md_cell(p), mib(b));
        }
        for (p, &f) in &t.final_fds {
            let _ = writeln!(md, "| final open fds {} | {f} |", md_cell(p));
        }
    }

    /// The verdicts table.
    fn verdicts_md(&self, md: &mut String) {
        md.push_str(
            "\n## Verdicts\n\n| verdict | value | target | result | explanation |\n\
             |---|---|---|---|---|\n",
        );
        for x in &self.verdicts.verdicts {
            let value = x
                .value
                .map_or("n/a".to_owned(), |val| format!("{val:.3} {}", x.unit));
            let target = x.target.map_or("none".to_owned(), |tg| {
                format!("{} {tg} {}", x.comparison.symbol(), x.unit)
            });
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} |",
                md_cell(&x.name),
                md_cell(&value),
                md_cell(&target),
                match x.outcome {
                    Outcome::Fail => "**FAIL**",
                    o => o.label(),
                },
                md_cell(&x.explanation)
            );
        }
    }

    /// The per-interval table and its notes.
    fn intervals_md(&self, md: &mut String) {
        let (t, v) = (&self.totals, &self.verdicts);
        let procs_rss: Vec<&String> = t.peak_rss_bytes.keys().collect();
        let procs_fds: Vec<&String> = t.final_fds.keys().collect();
        md.push_str(
            "\n## Intervals\n\n| # | start [s] | ticks | p50 [us] | p99 [us] | p99.9 [us] | \
             max [us] | misses |",
        );
        for p in &procs_rss {
            let _ = write!(md, " RSS {} [MiB] |", md_cell(p));
        }
        for p in &procs_fds {
            let _ = write!(md, " fds {} |", md_cell(p));
        }
        md.push_str("\n|---|---|---|---|---|---|---|---|");
        md.push_str(&"---|".repeat(procs_rss.len() + procs_fds.len()));
        md.push('\n');
        for r in &self.intervals {
            let warm = match (r.index < v.warmup_intervals, r.sampled_after_loop) {
                (true, true) => " (w, s)",
                (true, false) => " (w)",
                (false, true) => " (s)",
                (false, false) => "",
            };
            let _ = write!(
                md,
                "| {}{warm} | {:.1} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
                r.index, r.start_s, r.ticks, r.p50_us, r.p99_us, r.p999_us, r.max_us, r.misses
            );
            for p in &procs_rss {
                match r.rss_bytes.get(*p) {
                    Some(&b) => {
                        let _ = write!(md, " {:.2} |", mib(b));
                    }
                    None => md.push_str(" - |"),
                }
            }
            for p in &procs_fds {
                match r.fds.get(*p) {
                    Some(f) => {
                        let _ = write!(md, " {f} |");
                    }
                    None => md.push_str(" - |"),
                }
            }
            md.push('\n');
        }
        if v.warmup_intervals > 0 {
            md.push_str("\n(w): warm-up interval, left out of the RSS, fd and drift verdicts.\n");
        }
        if self.intervals.iter().any(|r| r.sampled_after_loop) {
            md.push_str(
                "\n(s): RSS and fds sampled after a process had left its loop (the shutdown, \
                 not the loop), left out of the RSS and fd verdicts.\n",
            );
        }
    }

    /// Draws the figures into `dir` (created if missing): [`LATENCY_PLOT`] and [`RSS_PLOT`]
    /// when there are intervals (the RSS one only with RSS samples), [`DISTRIBUTION_PLOT`]
    /// when the totals have percentiles. Returns the files written.
    pub fn write_plots(&self, dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
        let mut written = Vec::new();
        let rows = &self.intervals;
        if !rows.is_empty() {
            let col = |name: &str, f: fn(&IntervalRow) -> f64| {
                (
                    name.to_owned(),
                    rows.iter().map(|r| (r.start_s, f(r))).collect::<Vec<_>>(),
                )
            };
            let series = [
                col("p50", |r| r.p50_us),
                col("p99", |r| r.p99_us),
                col("p99.9", |r| r.p999_us),
                col("max", |r| r.max_us),
            ];
            let path = dir.join(LATENCY_PLOT);
            plot_series(
                &path,
                &format!("{}: loop latency per interval", self.title),
                "loop latency [us]",
                &series,
                true,
            )?;
            written.push(path);

            let series: Vec<(String, Vec<(f64, f64)>)> = self
                .totals
                .peak_rss_bytes
                .keys()
                .map(|p| {
                    let pts = rows
                        .iter()
                        .filter_map(|r| r.rss_bytes.get(p).map(|&b| (r.start_s, mib(b))))
                        .collect();
                    (p.clone(), pts)
                })
                .collect();
            if !series.is_empty() {
                let path = dir.join(RSS_PLOT);
                plot_series(
                    &path,
                    &format!("{}: RSS per process", self.title),
                    "RSS [MiB]",
                    &series,
                    false,
                )?;
                written.push(path);
            }
        }
        if !self.totals.percentiles.is_empty() {
            let path = dir.join(DISTRIBUTION_PLOT);
            plot_latency(
                &[LatencySeries {
                    name: "loop".to_owned(),
                    percentiles: self.totals.percentiles.clone(),
                }],
                &format!("{}: loop latency over the whole soak", self.title),
                self.budget_us,
                &path,
            )?;
            written.push(path);
        }
        Ok(written)
    }

    /// Writes [`JSON_REPORT`], [`MARKDOWN_REPORT`] and the figures into `dir` (created if
    /// missing).
    pub fn write_all(&self, dir: &Path) -> Result<SoakOutputs, ReportError> {
        nmpc_fs::ensure_dir(dir).map_err(|source| ReportError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let json = dir.join(JSON_REPORT);
        let text = self.to_json().map_err(|source| ReportError::Json {
            path: json.clone(),
            source,
        })?;
        nmpc_fs::write_file(&json, (text + "\n").as_bytes()).map_err(|source| ReportError::Io {
            path: json.clone(),
            source,
        })?;
        let markdown = dir.join(MARKDOWN_REPORT);
        nmpc_fs::write_file(&markdown, self.to_markdown().as_bytes()).map_err(|source| {
            ReportError::Io {
                path: markdown.clone(),
                source,
            }
        })?;
        let plots = self.write_plots(dir)?;
        Ok(SoakOutputs {
            json,
            markdown,
            plots,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The healthy hours on the AMD EPYC host kept in docs/measured (memory flat, bounds held,
    /// the loop unchanged), re-judged: their p99 went -29 %, +34 %, -27 % and -5 % with the
    /// host's spells, and the drift verdict passes each (the second failed on Sen's plain
    /// interval, [+21.7, +47.0] %: the spells' serial correlation widens it).
    #[test]
    fn the_recorded_healthy_hours_pass_the_drift_verdict() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/measured");
        for (run, factor_min) in [
            ("soak-1h-epyc", 1.5),
            ("soak-1h-epyc-2", 3.0),
            ("soak-chaos-1h-epyc", 1.0),
            ("soak-1h-epyc-3", 3.0),
        ] {
            let path = root.join(run).join("soak_report.json");
            let text = std::fs::read_to_string(&path).unwrap();
            let old: SoakReport = serde_json::from_str(&text).unwrap();
            let points: Vec<_> = old.intervals.iter().map(IntervalRow::point).collect();
            let mut targets = old.verdicts.targets.clone();
            targets.warmup_min_intervals = old.verdicts.warmup_intervals;
            let v = crate::verdict::evaluate(&points, &targets);
            let d = v.get("p99_drift").unwrap();
            assert!(d.pass, "{run}: {d:?}");
            let drift = v.latency_drift.unwrap();
            assert!(drift.serial_factor >= factor_min, "{run}: {drift:?}");
            assert_eq!(drift.points, 324, "{run}");
        }
    }

    fn rows(n: usize, leak_fds: bool) -> (Vec<IntervalRow>, Histogram<u64>) {
        let mut all = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
        let rows = (0..n)
            .map(|i| {
                let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
                for k in 0..10_000u64 {
                    h.record(20_000 + (k * 37 + i as u64) % 15_000).unwrap();
                }
                h.record(250_000 + i as u64 * 1000).unwrap();
                all.add(&h).unwrap();
                let rss = [
                    ("plant-proc".to_owned(), 20 << 20),
                    ("monitor".to_owned(), (60 << 20) + (i as u64 % 2) * 4096),
                ]
                .into_iter()
                .collect();
                let fds = [
                    ("plant-proc".to_owned(), 14 + u64::from(leak_fds) * i as u64),
                    ("monitor".to_owned(), 20),
                ]
                .into_iter()
                .collect();
                IntervalRow::from_histogram(
                    i,
                    i as f64 * 10.0,
                    10.0,
                    &h,
                    (i % 4 == 0) as u64,
                    rss,
                    fds,
                )
                .with_bounds(Some(true), false)
            })
            .collect();
        (rows, all)
    }

    #[test]
    fn row_from_histogram() {
        let (rows, _) = rows(1, false);
        let r = &rows[0];
        assert_eq!(r.ticks, 10_001);
        assert!((r.p50_us - 27.5).abs() < 0.1, "{r:?}");
        assert!((r.max_us - 250.0).abs() < 0.2, "{r:?}");
        assert!(r.p99_us < r.p999_us && r.p999_us < r.max_us);
        let empty = Histogram::<u64>::new(3).unwrap();
        let e =
            IntervalRow::from_histogram(0, 0.0, 1.0, &empty, 0, BTreeMap::new(), BTreeMap::new());
        assert_eq!((e.ticks, e.p99_us, e.max_us), (0, 0.0, 0.0));
    }

    #[test]
    fn json_shape_and_round_trip() {
        let (rows, all) = rows(12, false);
        let report = SoakReport::build("run-1 soak", rows, Some(&all), &SoakTargets::default())
            .with_budget_us(100.0);
        assert!(report.verdicts.pass, "{:#?}", report.verdicts.verdicts);
        let json = report.to_json().unwrap();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["title"], "run-1 soak");
        assert_eq!(v["totals"]["intervals"], 12);
        assert_eq!(v["totals"]["ticks"], 12 * 10_001);
        assert_eq!(v["totals"]["misses"], 3);
        assert_eq!(v["totals"]["duration_s"], 120.0);
        assert_eq!(v["totals"]["percentiles"].as_array().unwrap().len(), 8);
        assert_eq!(v["totals"]["peak_rss_bytes"]["monitor"], (60 << 20) + 4096);
        assert_eq!(v["intervals"].as_array().unwrap().len(), 12);
        assert_eq!(v["intervals"][3]["index"], 3);
        assert!(v["intervals"][0]["p99_us"].is_f64());
        assert_eq!(v["intervals"][0]["fds"]["plant-proc"], 14);
        assert_eq!(v["verdicts"]["pass"], true);
        assert_eq!(v["verdicts"]["verdicts"].as_array().unwrap().len(), 7);
        let first = &v["verdicts"]["verdicts"][0];
        for key in ["name", "value", "target", "pass", "explanation"] {
            assert!(first.get(key).is_some(), "{key} in {first}");
        }
        let back: SoakReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back, report);
        let max = report.totals.max_us.unwrap();
        assert!((max - 261.0).abs() < 0.3, "{max}");
    }

    #[test]
    fn markdown_shape() {
        let (rows, all) = rows(12, true);
        let report = SoakReport::build("run-2", rows, Some(&all), &SoakTargets::default());
        let md = report.to_markdown();
        assert!(md.starts_with("# Soak report: run-2\n"));
        assert!(
            md.contains("**Verdict: FAIL** (7 verdicts, 1 failed, 0 inconclusive)"),
            "{md}"
        );
        assert!(
            md.contains("| fd_growth[plant-proc] | 9.000 fds | <= 0 fds | **FAIL** |"),
            "{md}"
        );
        assert!(md.contains("| p99_drift |"));
        // The drift's target is its confidence interval's lower end.
        assert!(md.contains("| lower bound <= 20 % | pass |"), "{md}");
        let header = md
            .lines()
            .find(|l| l.starts_with("| # | start [s]"))
            .unwrap();
        assert_eq!(
            header,
            "| # | start [s] | ticks | p50 [us] | p99 [us] | p99.9 [us] | max [us] | misses | \
             RSS monitor [MiB] | RSS plant-proc [MiB] | fds monitor | fds plant-proc |"
        );
        let columns = header.matches(" |").count();
        let table: Vec<&str> = md
            .lines()
            .skip_while(|l| !l.starts_with("| # |"))
            .take_while(|l| l.starts_with('|'))
            .collect();
        assert_eq!(table.len(), 2 + 12);
        assert!(table[1].starts_with("|---|"));
        assert!(
            table[2].starts_with("| 0 (w) | 0.0 | 10001 |"),
            "{}",
            table[2]
        );
        assert!(table[4].starts_with("| 2 | 20.0 |"), "{}", table[4]);
        for row in &table[2..] {
            assert_eq!(row.matches(" |").count(), columns, "{row}");
        }
        for line in md.lines().filter(|l| {
            l.starts_with("| rss_growth")
                || l.starts_with("| fd_")
                || l.starts_with("| p99_")
                || l.starts_with("| misses")
        }) {
            assert_eq!(line.split(" | ").count(), 5, "{line}");
        }
    }

    #[test]
    fn plots_and_files_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let (rows, all) = rows(8, false);
        let report = SoakReport::build("run-3", rows, Some(&all), &SoakTargets::default())
            .with_budget_us(100.0);
        let out = report.write_all(&dir.path().join("soak")).unwrap();
        assert_eq!(out.plots.len(), 3);
        for p in &out.plots {
            let bytes = std::fs::read(p).unwrap();
            assert!(
                bytes.len() > 1000 && bytes.starts_with(b"\x89PNG"),
                "{}",
                p.display()
            );
        }
        let names: Vec<_> = out
            .plots
            .iter()
            .map(|p| p.file_name().unwrap().to_str().unwrap().to_owned())
            .collect();
        assert_eq!(names, [LATENCY_PLOT, RSS_PLOT, DISTRIBUTION_PLOT]);
        let back: SoakReport =
            serde_json::from_str(&std::fs::read_to_string(&out.json).unwrap()).unwrap();
        assert_eq!(back, report);
        assert!(std::fs::read_to_string(&out.markdown)
            .unwrap()
            .contains("## Intervals"));

        // Without a merged histogram: no distribution plot, max from the intervals.
        let (rows, _) = self::rows(3, false);
        let report = SoakReport::build("run-4", rows, None, &SoakTargets::default());
        assert!(report.totals.p99_us.is_none());
        assert!(report.totals.max_us.is_some());
        let plots = report.write_plots(dir.path()).unwrap();
        assert_eq!(plots.len(), 2);
        // An empty report draws nothing and does not fail.
        let report = SoakReport::build("empty", Vec::new(), None, &SoakTargets::default());
        assert!(report.write_plots(dir.path()).unwrap().is_empty());
        // Nothing to judge is not a pass, nor a failure: nothing was checked.
        assert!(report.to_markdown().contains("**Verdict: INCONCLUSIVE**"));
    }
}
