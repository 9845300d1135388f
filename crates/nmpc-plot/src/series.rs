//! Generic x/y line plots (per-interval soak percentiles, RSS over time) and stacked time
//! traces with shaded windows (a fault run's latency and errors per tick).

use std::path::Path;

use plotters::prelude::*;

use crate::axis::{Axis, AXIS_CAP};
use crate::canvas::{render, Area, DrawError};
use crate::decimate::decimate;
use crate::panel::{draw_panel, titled, Band, HLine, Line, Panel, PALETTE, TITLE_SIZE};
use crate::{PlotError, Window};

/// Pixel size of a series plot.
const SIZE: (u32, u32) = (1200, 680);

/// Draws `series` (name, (x, y) points) as lines against time: [`plot_xy`] with the x axis
/// labelled `t [s]`.
pub fn plot_series(
    path: &Path,
    title: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    log_y: bool,
) -> Result<(), PlotError> {
    plot_xy(path, title, "t [s]", y_label, series, log_y)
}

/// Draws `series` (name, (x, y) points, in drawing order) as lines to `path` (a PNG; its
/// directory is created if missing), with a log10 y axis when `log_y`.
///
/// Non-finite points, points beyond 1e15 in magnitude and, with `log_y`, points with y <= 0
/// are skipped and break the line.
/// Long series in x order are decimated per pixel column (first, min, max, last).
///
/// Errors: [`PlotError::NoData`] when no series has a usable point; the others when the
/// file cannot be drawn or written.
pub fn plot_xy(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    log_y: bool,
) -> Result<(), PlotError> {
    let Some((xr, yr)) = ranges(series, log_y) else {
        return Err(no_usable_point(path, log_y));
    };
    let x = Axis::linear(xr.0, xr.1);
    let y = y_axis(yr, log_y);
    let lines = lines_of(series, log_y, &x, SIZE.0);
    render(path, SIZE, |root: &Area<'_>| -> Result<(), DrawError> {
        let body = titled(root, title)?;
        draw_panel(
            &body,
            &Panel {
                caption: "",
                x_label,
                y_label,
                x,
                y,
                lines: &lines,
                bands: &[],
                hlines: &[],
                note: None,
                legend_at: SeriesLabelPosition::UpperRight,
            },
        )
    })
}

/// One panel of [`plot_traces`]: named series of (t, y) points.
#[derive(Debug, Clone, PartialEq)]
pub struct TracePanel {
    /// The caption above the panel.
    pub caption: String,
    /// The y axis label.
    pub y_label: String,
    /// (legend label, (t \[s\], y) points), in drawing order.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// A log10 y axis.
    pub log_y: bool,
    /// Dashed horizontal lines (legend label, y), e.g. the bounds; line `i` in the colour of
    /// series `i`. They are inside the y range.
    pub levels: Vec<(String, f64)>,
}

/// Height of one panel of [`plot_traces`].
const TRACE_PANEL_H: u32 = 380;

/// Draws `panels` one above the other against a common time axis (`t [s]`) to `path`,
/// shading the windows in `marks` on every panel (labelled inside at the top), as
/// [`crate::plot_run`] does. Points are filtered and decimated as in [`plot_xy`]; a panel
/// without a usable point is drawn empty with a note.
///
/// Errors: [`PlotError::NoData`] when no panel has a usable point; the others when the
/// file cannot be drawn or written.
pub fn plot_traces(
    path: &Path,
    title: &str,
    panels: &[TracePanel],
    marks: &[Window],
) -> Result<(), PlotError> {
    let per_panel: Vec<_> = panels.iter().map(|p| ranges(&p.series, p.log_y)).collect();
    let levels: Vec<Vec<HLine>> = panels
        .iter()
        .map(|p| {
            p.levels
                .iter()
                .enumerate()
                .filter(|(_, (_, y))| usable(&(0.0, *y), p.log_y))
                .map(|(i, (label, y))| HLine {
                    y: if p.log_y { y.log10() } else { *y },
                    label: label.clone(),
                    color: PALETTE[i % PALETTE.len()],
                })
                .collect()
        })
        .collect();
    let Some(xr) = per_panel
        .iter()
        .flatten()
        .map(|(xr, _)| *xr)
        .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
    else {
        return Err(PlotError::NoData {
            path: path.to_path_buf(),
            reason: "no panel has a finite point".to_string(),
        });
    };
    let pad = (xr.1 - xr.0) * 0.01;
    let x = Axis::linear(xr.0 - pad, xr.1 + pad);
    let bands = Band::windows(marks);
    let drawn: Vec<(Axis, Vec<Line>)> = panels
        .iter()
        .zip(&per_panel)
        .zip(&levels)
        .map(|((p, r), hl)| {
            let yr = hl.iter().fold(r.map(|(_, yr)| yr), |yr, l| {
                Some(yr.map_or((l.y, l.y), |(a, b)| (a.min(l.y), b.max(l.y))))
            });
            let y = match yr {
                Some(yr) => y_axis(yr, p.log_y),
                None if p.log_y => Axis::log10(-1.0, 1.0),
                None => Axis::linear(-1.0, 1.0),
            };
            (y, lines_of(&p.series, p.log_y, &x, SIZE.0))
        })
        .collect();
    let size = (
        SIZE.0,
        TITLE_SIZE + 26 + TRACE_PANEL_H * panels.len() as u32,
    );
    render(path, size, |root: &Area<'_>| -> Result<(), DrawError> {
        let body = titled(root, title)?;
        let areas = body.split_evenly((panels.len(), 1));
        for (((p, (y, lines)), hl), area) in panels.iter().zip(&drawn).zip(&levels).zip(&areas) {
            let empty = lines.iter().all(|l| l.segments.is_empty());
            draw_panel(
                area,
                &Panel {
                    caption: &p.caption,
                    x_label: "t [s]",
                    y_label: &p.y_label,
                    x: x.clone(),
                    y: y.clone(),
                    lines,
                    bands: &bands,
                    hlines: hl,
                    note: empty.then_some("no finite data"),
                    legend_at: SeriesLabelPosition::UpperRight,
                },
            )?;
        }
        Ok(())
    })
}

/// True when `p` can be drawn (finite, within the axis cap, positive on a log axis).
fn usable(&(x, y): &(f64, f64), log_y: bool) -> bool {
    x.is_finite()
        && y.is_finite()
        && x.abs() <= AXIS_CAP
        && y.abs() <= AXIS_CAP
        && (!log_y || y > 0.0)
}

/// The x range and the (log10 when `log_y`) y range of the usable points.
#[allow(clippy::type_complexity)]
fn ranges(series: &[(String, Vec<(f64, f64)>)], log_y: bool) -> Option<((f64, f64), (f64, f64))> {
    let mut xr = (f64::INFINITY, f64::NEG_INFINITY);
    let mut yr = (f64::INFINITY, f64::NEG_INFINITY);
    for p in series
        .iter()
        .flat_map(|(_, pts)| pts.iter())
        .filter(|p| usable(p, log_y))
    {
        xr = (xr.0.min(p.0), xr.1.max(p.0));
        let y = if log_y { p.1.log10() } else { p.1 };
        yr = (yr.0.min(y), yr.1.max(y));
    }
    (xr.0 <= xr.1).then_some((xr, yr))
}

fn no_usable_point(path: &Path, log_y: bool) -> PlotError {
    PlotError::NoData {
        path: path.to_path_buf(),
        reason: if log_y {
            "no series has a finite point with y > 0".to_string()
        } else {
            "no series has a finite point".to_string()
        },
    }
}

/// The y axis over `yr` (log10 values when `log_y`), padded.
fn y_axis(yr: (f64, f64), log_y: bool) -> Axis {
    let pad = (yr.1 - yr.0) * if log_y { 0.03 } else { 0.05 };
    if log_y {
        let pad = if pad > 0.0 { pad } else { 0.1 };
        Axis::log10(yr.0 - pad, yr.1 + pad)
    } else {
        Axis::linear(yr.0 - pad, yr.1 + pad)
    }
}

/// The series as decimated lines over `x`, for a plot `width` pixels wide.
fn lines_of(series: &[(String, Vec<(f64, f64)>)], log_y: bool, x: &Axis, width: u32) -> Vec<Line> {
    // Twice the pixel columns; the panel reduces to exact pixels when drawing.
    let columns = 2 * width as usize;
    series
        .iter()
        .enumerate()
        .map(|(i, (name, pts))| Line {
            label: name.clone(),
            color: PALETTE[i % PALETTE.len()],
            width: 2,
            segments: decimate(
                pts.iter().map(|&p| {
                    if usable(&p, log_y) {
                        (p.0, if log_y { p.1.log10() } else { p.1 })
                    } else {
                        (f64::NAN, f64::NAN)
                    }
                }),
                x.lo(),
                x.hi(),
                columns,
            ),
        })
        .collect()
}
