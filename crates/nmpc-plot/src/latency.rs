//! Percentile-distribution plots of latencies, as HdrHistogram's plotter draws them.

use std::path::Path;

use plotters::prelude::*;

use crate::axis::{format_number, percentile_position, Axis};
use crate::canvas::{render, Area, DrawError};
use crate::panel::{draw_panel, titled, HLine, Line, Panel, PALETTE};
use crate::{LatencySeries, PlotError};

/// Pixel size of a latency plot.
const SIZE: (u32, u32) = (1200, 720);
/// The x axis ends at 99.999999 % at most (8 decades of 1 / (1 - p)); higher percentiles
/// are drawn at its end.
const MAX_DECADES: f64 = 8.0;
/// The y axis spans 1e-3 µs to 1e9 µs at most; values beyond are drawn at its edge.
const Y_DECADES: (f64, f64) = (-3.0, 9.0);

/// Draws a percentile distribution of latencies to `path` (a PNG; its directory is created
/// if missing).
///
/// The x axis is log10(1 / (1 - p)), labelled "0%", "50%", "90%", "99%", "99.9%", ... up
/// to the highest percentile given (99.999999 % at most, higher ones are drawn there); a
/// point at p = 100 is drawn at an extra tick "max". The y axis is the latency in µs on a
/// log scale in whole decades, within 1e-3..1e9 µs (values <= 0 or beyond are drawn at its
/// edge). One
/// line per series; a dashed red line at `budget_us` when it is given (and positive).
/// Percentiles outside 0..=100 and non-finite values are skipped.
///
/// Errors: [`PlotError::NoData`] when no series has a usable point; the others when the
/// file cannot be drawn or written.
pub fn plot_latency(
    series: &[LatencySeries],
    title: &str,
    budget_us: Option<f64>,
    path: &Path,
) -> Result<(), PlotError> {
    let budget = budget_us.filter(|b| b.is_finite() && *b > 0.0);
    let cleaned: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|s| {
            let mut pts: Vec<(f64, f64)> = s
                .percentiles
                .iter()
                .copied()
                .filter(|(p, v)| p.is_finite() && (0.0..=100.0).contains(p) && v.is_finite())
                .collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            pts
        })
        .collect();
    if cleaned.iter().all(Vec::is_empty) {
        return Err(PlotError::NoData {
            path: path.to_path_buf(),
            reason: "no series has a finite percentile in 0..=100 with a finite value".to_string(),
        });
    }

    // x axis: up to the decade of the highest percentile below 100, at least 99 %.
    let top = cleaned
        .iter()
        .flatten()
        .filter(|(p, _)| *p < 100.0)
        .map(|(p, _)| percentile_position(*p).min(MAX_DECADES))
        .fold(0.0f64, f64::max);
    let decades = (top - 1e-9).ceil().max(2.0);
    let has_max = cleaned.iter().flatten().any(|(p, _)| *p >= 100.0);
    let max_at = has_max.then_some(decades + 0.6);
    let x = Axis::percentile(max_at.unwrap_or(decades), max_at);

    // y axis: whole decades around the positive values and the budget.
    let positives = cleaned
        .iter()
        .flatten()
        .map(|(_, v)| *v)
        .chain(budget)
        .filter(|v| *v > 0.0);
    let (vmin, vmax) = positives.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (lo, hi) = if vmin <= vmax {
        let lo = (vmin.log10() - 0.05)
            .floor()
            .clamp(Y_DECADES.0, Y_DECADES.1 - 1.0);
        let hi = (vmax.log10() + 0.05).ceil().clamp(lo + 1.0, Y_DECADES.1);
        (lo, hi)
    } else {
        (0.0, 3.0)
    };
    let y = Axis::log10(lo, hi);

    let lines: Vec<Line> = series
        .iter()
        .zip(&cleaned)
        .enumerate()
        .map(|(i, (s, pts))| Line {
            label: s.name.clone(),
            color: PALETTE[i % PALETTE.len()],
            width: 2,
            segments: if pts.is_empty() {
                Vec::new()
            } else {
                vec![pts
                    .iter()
                    .map(|&(p, v)| {
                        let xp = if p >= 100.0 {
                            max_at.unwrap_or(decades)
                        } else {
                            percentile_position(p).min(decades)
                        };
                        let yv = if v > 0.0 { v.log10() } else { y.lo() };
                        (xp, yv)
                    })
                    .collect()]
            },
        })
        .collect();
    let hlines: Vec<HLine> = budget
        .map(|b| HLine {
            y: b.log10(),
            label: format!("budget {} µs", format_number(b)),
            color: RGBColor(200, 0, 0),
        })
        .into_iter()
        .collect();
    let heading = if title.is_empty() {
        "Latency by percentile"
    } else {
        title
    };
    render(path, SIZE, |root: &Area<'_>| -> Result<(), DrawError> {
        let body = titled(root, heading)?;
        draw_panel(
            &body,
            &Panel {
                caption: "",
                x_label: "percentile",
                y_label: "latency [µs]",
                x,
                y,
                lines: &lines,
                bands: &[],
                hlines: &hlines,
                note: None,
                legend_at: SeriesLabelPosition::UpperLeft,
            },
        )
    })
}
