//! HdrHistogram's percentile-distribution text (`.hgrm`), as Java's
//! `AbstractHistogram.outputPercentileDistribution(out, 5, 1000.0)` writes it for a histogram
//! of ns, so that HdrHistogram's plotter and log tools read it:
//!
//! ```text
//!        Value     Percentile TotalCount 1/(1-Percentile)
//!
//!       12.345 0.000000000000          1           1.00
//!       ...
//!       98.765 1.000000000000      20000
//! #[Mean    =       20.123, StdDeviation   =        3.456]
//! #[Max     =       98.765, Total count    =        20000]
//! #[Buckets =           22, SubBuckets     =         2048]
//! ```
//!
//! Values are divided by the unit ratio (1000: ns -> us) and printed with as many decimals
//! as the histogram has significant digits.

use std::io::{self, Write};

use hdrhistogram::Histogram;

/// Percentile ticks per half distance to 100 %, HdrHistogram's customary 5.
pub const TICKS_PER_HALF_DISTANCE: u32 = 5;

/// ns per us: the unit ratio of the files the monitor writes (values in us).
pub const NS_PER_US: f64 = 1000.0;

/// HdrHistogram's `subBucketCount` for `sigfig` significant digits: the power of two at or
/// above `2 * 10^sigfig` (2048 for 3).
pub fn sub_bucket_count(sigfig: u8) -> u64 {
    (2 * 10u64.pow(u32::from(sigfig))).next_power_of_two()
}

/// Writes the percentile distribution of `h` with values divided by `unit_ratio`.
pub fn write_distribution(
    h: &Histogram<u64>,
    ticks_per_half_distance: u32,
    unit_ratio: f64,
    mut out: impl Write,
) -> io::Result<()> {
    let digits = usize::from(h.sigfig());
    writeln!(
        out,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    )?;
    let mut total = 0u64;
    for v in h.iter_quantiles(ticks_per_half_distance) {
        total += v.count_since_last_iteration();
        let value = v.value_iterated_to() as f64 / unit_ratio;
        let q = v.quantile_iterated_to();
        if q < 1.0 {
            writeln!(
                out,
                "{value:12.digits$} {q:2.12} {total:10} {:14.2}",
                1.0 / (1.0 - q)
            )?;
        } else {
            writeln!(out, "{value:12.digits$} {q:2.12} {total:10}")?;
        }
    }
    let (mean, stdev, max) = if h.is_empty() {
        (0.0, 0.0, 0.0)
    } else {
        (
            h.mean() / unit_ratio,
            h.stdev() / unit_ratio,
            h.max() as f64 / unit_ratio,
        )
    };
    writeln!(
        out,
        "#[Mean    = {mean:12.digits$}, StdDeviation   = {stdev:12.digits$}]"
    )?;
    writeln!(
        out,
        "#[Max     = {max:12.digits$}, Total count    = {:12}]",
        h.len()
    )?;
    writeln!(
        out,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        h.buckets(),
        sub_bucket_count(h.sigfig())
    )?;
    Ok(())
}

/// One data line of a `.hgrm` file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    /// The value (in the file's unit).
    pub value: f64,
    /// The percentile as a fraction, 0..=1.
    pub percentile: f64,
    /// Values at or below `value`.
    pub total_count: u64,
}

/// A `.hgrm` file read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// The data lines.
    pub lines: Vec<Line>,
    /// The footer's mean.
    pub mean: f64,
    /// The footer's max.
    pub max: f64,
    /// The footer's total count.
    pub total_count: u64,
}

/// Reads a percentile distribution written by [`write_distribution`] (or by HdrHistogram);
/// `None` when it is malformed.
pub fn parse(text: &str) -> Option<Parsed> {
    let mut lines = Vec::new();
    let (mut mean, mut max, mut total_count) = (None, None, None);
    let mut it = text.lines();
    let header: Vec<&str> = it.next()?.split_whitespace().collect();
    if header != ["Value", "Percentile", "TotalCount", "1/(1-Percentile)"] {
        return None;
    }
    for line in it {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix("#[") {
            let rest = rest.strip_suffix(']')?;
            for field in rest.split(',') {
                let (k, v) = field.split_once('=')?;
                let v = v.trim();
                match k.trim() {
                    "Mean" => mean = Some(v.parse().ok()?),
                    "Max" => max = Some(v.parse().ok()?),
                    "Total count" => total_count = Some(v.parse().ok()?),
                    _ => {}
                }
            }
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 3 {
            return None;
        }
        lines.push(Line {
            value: f[0].parse().ok()?,
            percentile: f[1].parse().ok()?,
            total_count: f[2].parse().ok()?,
        });
    }
    Some(Parsed {
        lines,
        mean: mean?,
        max: max?,
        total_count: total_count?,
    })
}

/// The (percentile in 0..=100, value) pairs of `h` at HdrHistogram's usual steps, values
/// divided by `unit_ratio`: a series for a latency plot.
pub fn percentile_series(h: &Histogram<u64>, unit_ratio: f64) -> Vec<(f64, f64)> {
    h.iter_quantiles(TICKS_PER_HALF_DISTANCE)
        .map(|v| {
            (
                v.quantile_iterated_to() * 100.0,
                v.value_iterated_to() as f64 / unit_ratio,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hist() -> Histogram<u64> {
        let mut h = Histogram::<u64>::new_with_bounds(1, 3_600_000_000_000, 3).unwrap();
        // A long-tailed latency-like distribution, ns.
        for i in 0..20_000u64 {
            let v = 10_000 + (i * 7919) % 5_000 + if i % 1000 == 0 { 900_000 } else { 0 };
            h.record(v).unwrap();
        }
        h
    }

    #[test]
    fn the_distribution_reads_back_monotone_with_the_right_counts() {
        let h = hist();
        let mut buf = Vec::new();
        write_distribution(&h, TICKS_PER_HALF_DISTANCE, NS_PER_US, &mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let p = parse(&text).expect("parses");
        assert!(p.lines.len() > 20, "{text}");
        for w in p.lines.windows(2) {
            assert!(w[1].percentile >= w[0].percentile, "{w:?}");
            assert!(w[1].value >= w[0].value, "{w:?}");
            assert!(w[1].total_count >= w[0].total_count, "{w:?}");
        }
        let last = p.lines.last().unwrap();
        assert_eq!(last.percentile, 1.0);
        assert_eq!(last.total_count, h.len());
        assert_eq!(p.total_count, h.len());
        assert!((p.max - h.max() as f64 / 1e3).abs() < 1e-3);
        assert!((p.max - last.value).abs() < 1e-3);
        assert!((p.mean - h.mean() / 1e3).abs() < 1e-3);
    }

    #[test]
    fn the_layout_is_hdrhistogram_s() {
        let h = hist();
        let mut buf = Vec::new();
        write_distribution(&h, 5, 1000.0, &mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "       Value     Percentile TotalCount 1/(1-Percentile)"
        );
        assert_eq!(lines[1], "");
        // Value %12.3f, percentile %2.12f, count %10d, 1/(1-p) %14.2f.
        let first = lines[2];
        assert_eq!(first.len(), 12 + 1 + 14 + 1 + 10 + 1 + 14, "{first:?}");
        assert!(first.contains(" 0.000000000000 "), "{first:?}");
        assert!(first.ends_with("           1.00"), "{first:?}");
        let n = lines.len();
        assert!(
            lines[n - 4].contains(" 1.000000000000 "),
            "{}",
            lines[n - 4]
        );
        assert!(lines[n - 3].starts_with("#[Mean    = "));
        assert!(lines[n - 2].starts_with("#[Max     = "));
        assert!(lines[n - 2].ends_with("Total count    =        20000]"));
        assert!(lines[n - 1].ends_with("SubBuckets     =         2048]"));
        assert_eq!(sub_bucket_count(3), 2048);
        assert_eq!(sub_bucket_count(2), 256);
    }

    #[test]
    fn an_empty_histogram_still_gives_a_valid_file() {
        let h = Histogram::<u64>::new_with_bounds(1, 1_000_000, 3).unwrap();
        let mut buf = Vec::new();
        write_distribution(&h, 5, 1000.0, &mut buf).unwrap();
        let p = parse(std::str::from_utf8(&buf).unwrap()).unwrap();
        assert!(p.lines.is_empty());
        assert_eq!(p.total_count, 0);
        assert!(percentile_series(&h, 1000.0).is_empty());
    }

    #[test]
    fn the_series_ends_at_100_percent_with_the_max() {
        let h = hist();
        let s = percentile_series(&h, 1000.0);
        let (p, v) = *s.last().unwrap();
        assert_eq!(p, 100.0);
        assert!((v - h.max() as f64 / 1e3).abs() < 1e-9);
    }
}
