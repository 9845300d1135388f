//! Generic x/y line plots (per-interval soak percentiles, RSS over time).

use std::path::Path;

use plotters::prelude::*;

use crate::axis::{Axis, AXIS_CAP};
use crate::canvas::{render, Area, DrawError};
use crate::decimate::decimate;
use crate::panel::{draw_panel, titled, Line, Panel, PALETTE};
use crate::PlotError;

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
    let usable = |&(x, y): &(f64, f64)| {
        x.is_finite()
            && y.is_finite()
            && x.abs() <= AXIS_CAP
            && y.abs() <= AXIS_CAP
            && (!log_y || y > 0.0)
    };
    let ty = |y: f64| if log_y { y.log10() } else { y };
    let mut xr = (f64::INFINITY, f64::NEG_INFINITY);
    let mut yr = (f64::INFINITY, f64::NEG_INFINITY);
    for p in series
        .iter()
        .flat_map(|(_, pts)| pts.iter())
        .filter(|p| usable(p))
    {
        xr = (xr.0.min(p.0), xr.1.max(p.0));
        let y = ty(p.1);
        yr = (yr.0.min(y), yr.1.max(y));
    }
    if xr.0 > xr.1 {
        return Err(PlotError::NoData {
            path: path.to_path_buf(),
            reason: if log_y {
                "no series has a finite point with y > 0".to_string()
            } else {
                "no series has a finite point".to_string()
            },
        });
    }
    let x = Axis::linear(xr.0, xr.1);
    let pad = (yr.1 - yr.0) * if log_y { 0.03 } else { 0.05 };
    let y = if log_y {
        let pad = if pad > 0.0 { pad } else { 0.1 };
        Axis::log10(yr.0 - pad, yr.1 + pad)
    } else {
        Axis::linear(yr.0 - pad, yr.1 + pad)
    };
    // Twice the pixel columns; the panel reduces to exact pixels when drawing.
    let columns = 2 * SIZE.0 as usize;
    let lines: Vec<Line> = series
        .iter()
        .enumerate()
        .map(|(i, (name, pts))| Line {
            label: name.clone(),
            color: PALETTE[i % PALETTE.len()],
            width: 2,
            segments: decimate(
                pts.iter().map(|&p| {
                    if usable(&p) {
                        (p.0, ty(p.1))
                    } else {
                        (f64::NAN, f64::NAN)
                    }
                }),
                x.lo(),
                x.hi(),
                columns,
            ),
        })
        .collect();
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
