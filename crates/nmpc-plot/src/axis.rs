//! A one-dimensional plotters coordinate with ticks of our choosing.
//!
//! Plotters' own `f64` range picks its ticks well for linear axes but its log scale gives no
//! tick at all on a range shorter than a decade, and neither clips: a point outside the range
//! is drawn outside the plotting area, over the labels. [`Axis`] is linear in its own space
//! (the value itself, or its base-10 logarithm), clamps every value into its range (so a huge
//! value is drawn pinned at the edge of the plot), and carries its ticks and label format.

use std::ops::Range;

use plotters::coord::ranged1d::{KeyPointHint, NoDefaultFormatting, Ranged, ValueFormatter};

/// How axis values relate to the numbers they stand for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Scale {
    /// The axis value is the number itself.
    Linear,
    /// The axis value is log10 of the number.
    Log10,
    /// The axis value is log10(1 / (1 - p / 100)) of a percentile p in 0..100.
    Percentile,
}

/// A clamping linear coordinate over `lo..hi` with explicit major and minor ticks.
#[derive(Debug, Clone)]
pub(crate) struct Axis {
    lo: f64,
    hi: f64,
    scale: Scale,
    major: Vec<f64>,
    minor: Vec<f64>,
    /// Linear step between major ticks (for the label precision), 0 when not linear.
    step: f64,
    /// An axis position labelled "max" (the 100th percentile of a latency plot).
    max_at: Option<f64>,
}

/// Largest magnitude any axis bound may take, so that spans and steps stay finite.
pub(crate) const AXIS_CAP: f64 = 1e15;

impl Axis {
    /// A linear axis over `lo..hi` (sanitised: finite, ordered, nonzero span).
    pub(crate) fn linear(lo: f64, hi: f64) -> Self {
        let (lo, hi) = sane_bounds(lo, hi);
        let step = nice_step(hi - lo, 6.0);
        let major = multiples(lo, hi, step);
        let minor_step = step / minor_divisions(step);
        let minor = multiples(lo, hi, minor_step);
        Self {
            lo,
            hi,
            scale: Scale::Linear,
            major,
            minor,
            step,
            max_at: None,
        }
    }

    /// A log axis; `lo` and `hi` are log10 of the bounds.
    pub(crate) fn log10(lo: f64, hi: f64) -> Self {
        let (lo, hi) = sane_bounds(lo.clamp(-300.0, 300.0), hi.clamp(-300.0, 300.0));
        let (major, minor) = log_ticks(lo, hi);
        Self {
            lo,
            hi,
            scale: Scale::Log10,
            major,
            minor,
            step: 0.0,
            max_at: None,
        }
    }

    /// The percentile axis of a latency plot, from p = 0 (position 0) to position `hi`;
    /// `max_at` is the position labelled "max", if any.
    pub(crate) fn percentile(hi: f64, max_at: Option<f64>) -> Self {
        let hi = if hi.is_finite() && hi > 0.0 {
            hi.min(12.0)
        } else {
            1.0
        };
        let mut major: Vec<f64> = [0.0, 50.0, 90.0]
            .into_iter()
            .map(percentile_position)
            .chain((2..=12).map(f64::from))
            .filter(|&v| v <= hi + 1e-9)
            .collect();
        if let Some(m) = max_at {
            major.retain(|&v| v < m - 0.2);
            major.push(m);
        }
        Self {
            lo: 0.0,
            hi,
            scale: Scale::Percentile,
            major,
            minor: Vec::new(),
            step: 0.0,
            max_at,
        }
    }

    /// The lower bound, in axis space.
    pub(crate) fn lo(&self) -> f64 {
        self.lo
    }

    /// The upper bound, in axis space.
    pub(crate) fn hi(&self) -> f64 {
        self.hi
    }

    /// The label of an axis value.
    pub(crate) fn label(&self, v: f64) -> String {
        match self.scale {
            Scale::Linear => {
                let sci = self.lo.abs().max(self.hi.abs()) >= 1e5 || self.step < 1e-3;
                format_linear(v, self.step, sci)
            }
            Scale::Log10 => {
                // A wide log axis labels every tick as a power, not "10000" next to "1e8".
                if (self.hi > 5.0 || self.lo < -3.0) && v.abs() >= 4.0 - 1e-9 {
                    trim_exp(format!("{:.2e}", 10f64.powf(v)))
                } else {
                    format_number(10f64.powf(v))
                }
            }
            Scale::Percentile => {
                if self.max_at.is_some_and(|m| (v - m).abs() < 1e-9) {
                    return "max".to_string();
                }
                let p = 100.0 * (1.0 - 10f64.powf(-v));
                let decimals = (v.round() as i64 - 2).clamp(0, 10) as usize;
                format!("{p:.decimals$}%")
            }
        }
    }
}

/// The position of percentile `p` (0..100) on a percentile axis: log10(1 / (1 - p/100)).
pub(crate) fn percentile_position(p: f64) -> f64 {
    -(1.0 - p / 100.0).log10()
}

impl Ranged for Axis {
    type FormatOption = NoDefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let span = self.hi - self.lo;
        let f = ((*value - self.lo) / span).clamp(0.0, 1.0);
        let f = if f.is_finite() { f } else { 0.0 };
        let px = f64::from(limit.0) + f * (f64::from(limit.1) - f64::from(limit.0));
        px.round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        let max = hint.max_num_points();
        if max == 0 {
            return Vec::new();
        }
        let mut points = self.major.clone();
        if hint.weight().allow_light_points() && self.minor.len() + points.len() <= max.max(64) {
            points.extend(self.minor.iter().copied());
        }
        points
    }

    fn range(&self) -> Range<f64> {
        self.lo..self.hi
    }
}

impl ValueFormatter<f64> for Axis {
    fn format_ext(&self, value: &f64) -> String {
        self.label(*value)
    }
}

/// Finite, ordered bounds within +-AXIS_CAP with a span that is nonzero in floating point.
pub(crate) fn sane_bounds(lo: f64, hi: f64) -> (f64, f64) {
    let (mut lo, mut hi) = match (lo.is_finite(), hi.is_finite()) {
        (true, true) => (lo.min(hi), lo.max(hi)),
        (true, false) => (lo, lo),
        (false, true) => (hi, hi),
        (false, false) => (-1.0, 1.0),
    };
    lo = lo.clamp(-AXIS_CAP, AXIS_CAP);
    hi = hi.clamp(-AXIS_CAP, AXIS_CAP);
    let scale = lo.abs().max(hi.abs());
    if hi - lo <= scale * 1e-12 {
        let pad = if scale > 0.0 { scale * 0.1 } else { 1.0 };
        lo -= pad;
        hi += pad;
    }
    (lo, hi)
}

/// The smallest 1-2-5 step giving at most about 1.4 `target` intervals over `span`.
fn nice_step(span: f64, target: f64) -> f64 {
    let raw = span / target;
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|step| span / step <= target * 1.4)
        .unwrap_or(10.0 * mag)
}

/// Minor intervals per major one for a 1-2-5 step.
fn minor_divisions(step: f64) -> f64 {
    let mantissa = step / 10f64.powf(step.log10().floor());
    if (mantissa - 2.0).abs() < 0.5 {
        4.0
    } else {
        5.0
    }
}

/// The multiples of `step` within `lo..=hi` (at most a few hundred).
fn multiples(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    if !(step.is_finite() && step > 0.0) {
        return Vec::new();
    }
    let first = (lo / step - 1e-9).ceil();
    let last = (hi / step + 1e-9).floor();
    if first.is_nan() || last.is_nan() || last < first || last - first > 500.0 {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut k = first;
    while k <= last {
        // k * step, not a running sum, so the ticks do not drift; -0 printed as 0.
        let v = k * step;
        out.push(if v == 0.0 { 0.0 } else { v });
        k += 1.0;
    }
    out
}

/// Major and minor ticks of a log axis over log10 bounds `lo..hi`.
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let span = hi - lo;
    let d0 = lo.floor() as i64;
    let d1 = hi.ceil() as i64;
    let in_range = |v: f64| v >= lo - 1e-9 && v <= hi + 1e-9;
    let with = |mantissas: &[f64]| -> Vec<f64> {
        (d0..=d1)
            .flat_map(|d| mantissas.iter().map(move |m| m.log10() + d as f64))
            .filter(|&v| in_range(v))
            .collect()
    };
    if span > 10.0 {
        // Every k-th decade, at most about 10 labels, no minor ticks.
        let k = (span / 8.0).ceil() as i64;
        let major = (d0..=d1)
            .filter(|d| d.rem_euclid(k) == 0)
            .map(|d| d as f64)
            .filter(|&v| in_range(v))
            .collect();
        return (major, Vec::new());
    }
    let minor_all = with(&[2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
    for (mantissas, least) in [
        (&[1.0][..], 4),
        (&[1.0, 2.0, 5.0][..], 3),
        (&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0][..], 3),
    ] {
        let major = with(mantissas);
        if major.len() >= least {
            let minor = if mantissas.len() == 1 {
                minor_all
            } else {
                Vec::new()
            };
            return (major, minor);
        }
    }
    // Less than a factor of about 3: linear ticks in value space.
    let (a, b) = (10f64.powf(lo), 10f64.powf(hi));
    let step = nice_step(b - a, 6.0);
    let major = multiples(a, b, step)
        .into_iter()
        .filter(|&v| v > 0.0)
        .map(f64::log10)
        .filter(|&v| in_range(v))
        .collect();
    (major, Vec::new())
}

/// A linear tick label: as many decimals as the step needs; scientific when `sci` (set per
/// axis, so that "-50000" never stands next to "-1e5").
fn format_linear(v: f64, step: f64, sci: bool) -> String {
    if v == 0.0 {
        return "0".to_string();
    }
    let mag = v.abs();
    if !(step.is_finite() && step > 0.0) {
        return format_number(v);
    }
    let step_exp = step.log10().floor();
    if sci {
        let digits = (mag.log10().floor() - step_exp).clamp(0.0, 8.0) as usize;
        return trim_exp(format!("{v:.digits$e}"));
    }
    let decimals = (-step_exp).clamp(0.0, 12.0) as usize;
    format!("{v:.decimals$}")
}

/// A compact label for a number: three significant digits at most.
pub(crate) fn format_number(v: f64) -> String {
    if v == 0.0 {
        return "0".to_string();
    }
    if !v.is_finite() {
        return format!("{v}");
    }
    let mag = v.abs();
    if (1e-3..1e5).contains(&mag) {
        let rounded: f64 = format!("{v:.2e}").parse().unwrap_or(v);
        let decimals = (2.0 - rounded.abs().log10().floor()).clamp(0.0, 6.0) as usize;
        let s = format!("{rounded:.decimals$}");
        trim_decimal(s)
    } else {
        trim_exp(format!("{v:.2e}"))
    }
}

/// "1.50" -> "1.5", "2.00" -> "2".
fn trim_decimal(s: String) -> String {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// "1.50e7" -> "1.5e7", "2.00e-5" -> "2e-5".
fn trim_exp(s: String) -> String {
    match s.split_once('e') {
        Some((m, e)) => format!("{}e{e}", trim_decimal(m.to_string())),
        None => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_ticks_are_round() {
        let a = Axis::linear(0.0, 60.0);
        assert_eq!(a.major, vec![0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0]);
        assert_eq!(a.label(20.0), "20");
        let b = Axis::linear(-0.12, 0.0);
        assert!(b
            .major
            .iter()
            .all(|v| (v * 50.0).round() == v * 50.0 || v.abs() < 1e-12));
        assert_eq!(b.label(-0.1), "-0.10");
    }

    #[test]
    fn large_and_small_labels_are_scientific() {
        let a = Axis::linear(0.0, 2.7e7);
        assert_eq!(a.label(1.5e7), "1.5e7");
        assert_eq!(a.label(1e7), "1e7");
        let b = Axis::linear(-3e-5, 3e-5);
        assert_eq!(b.label(2e-5), "2e-5");
    }

    #[test]
    fn degenerate_bounds_get_a_span() {
        for (lo, hi) in [
            (1.0, 1.0),
            (0.0, 0.0),
            (f64::NAN, f64::NAN),
            (f64::INFINITY, 3.0),
            (-1e300, 1e300),
        ] {
            let (a, b) = sane_bounds(lo, hi);
            assert!(
                a.is_finite() && b.is_finite() && b > a,
                "{lo} {hi} -> {a} {b}"
            );
        }
    }

    #[test]
    fn log_ticks_exist_on_short_ranges() {
        for (lo, hi) in [
            (1.0, 2.0),
            (1.3, 1.9),
            (2.0, 2.05),
            (0.0, 6.0),
            (-5.0, 30.0),
        ] {
            let a = Axis::log10(lo, hi);
            assert!(a.major.len() >= 2, "{lo}..{hi}: {:?}", a.major);
        }
        assert_eq!(Axis::log10(1.0, 3.0).label(2.0), "100");
        assert_eq!(Axis::log10(-6.0, -3.0).label(-5.0), "1e-5");
    }

    #[test]
    fn percentile_labels_match_hdrhistogram() {
        let a = Axis::percentile(5.0, None);
        let labels: Vec<String> = a.major.iter().map(|&v| a.label(v)).collect();
        assert_eq!(
            labels,
            ["0%", "50%", "90%", "99%", "99.9%", "99.99%", "99.999%"]
        );
        let b = Axis::percentile(3.5, Some(3.5));
        assert_eq!(b.label(3.5), "max");
    }

    #[test]
    fn map_clamps() {
        let a = Axis::linear(0.0, 1.0);
        assert_eq!(a.map(&1e30, (0, 100)), 100);
        assert_eq!(a.map(&-1e30, (0, 100)), 0);
        assert_eq!(a.map(&f64::NAN, (0, 100)), 0);
        assert_eq!(a.map(&0.5, (100, 0)), 50);
    }
}
