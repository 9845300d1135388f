//! The figures of one run: angles, torques, observer errors, disturbance estimates.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use nmpc_core::{Row, Scenario};
use plotters::prelude::*;

use crate::axis::{Axis, AXIS_CAP};
use crate::canvas::{ensure_dir, render, Area, DrawError};
use crate::decimate::decimate;
use crate::panel::{draw_panel, titled, Band, HLine, Line, Panel, PALETTE, TITLE_SIZE};
use crate::rows::{AsRunRows, RowRef, RunRows};
use crate::{PlotError, Window, DIVERGENCE_LIMIT, ZOOM_AFTER_S};

/// Pixel size of one panel.
const PANEL_W: u32 = 720;
const PANEL_H: u32 = 330;
/// Height of one panel of an arm of more joints than [`COLUMN_JOINTS`], whose joints are
/// the rows of the grid: 12 joints and the title in 3650 px.
const GRID_PANEL_H: u32 = 300;
/// The most joints drawn one column each (the paper's layout); more are one row each.
const COLUMN_JOINTS: usize = 2;
/// Height of the figure title strip.
const TITLE_H: u32 = TITLE_SIZE + 26;
/// A panel row gets a zoomed twin when its full range is this many times the range after
/// the first [`ZOOM_AFTER_S`].
const AUTO_ZOOM_RATIO: f64 = 10.0;
/// The colour of the dashed torque limits.
const LIMIT_COLOR: RGBColor = PALETTE[3];

/// Reads one joint's value of a signal from a row.
type Getter = fn(&RowRef<'_>, usize) -> f64;

/// One line of a panel, per joint.
struct Trace {
    /// The legend label for joint `i` (1-based).
    label: fn(usize) -> String,
    get: Getter,
    color: RGBColor,
    width: u32,
}

/// When a panel row is repeated over t >= t0 + ZOOM_AFTER_S.
#[derive(Clone, Copy, PartialEq)]
enum Zoom {
    /// Never (the angles: their scale is set by the reference).
    Never,
    /// When the first milliseconds dominate the range.
    Auto,
    /// Always (the torques: u_0 is about -6.3e6 N m and u_1, the peak, about 2.7e7 N m).
    Always,
}

/// A row of panels, one per joint (for an arm of many joints: a column of them).
struct PanelRow {
    /// What joint `i` (1-based) shows, after "Joint i: ".
    caption: fn(usize) -> String,
    y_label: &'static str,
    traces: Vec<Trace>,
    zoom: Zoom,
    /// Whether the full-run panels name the largest value of their first trace.
    show_peak: bool,
    /// Whether the panels draw the torque limits (of the joints that have one).
    limits: bool,
}

/// What every figure of a run shares: time span, divergence, windows, the arm's joints.
struct RunInfo<'a> {
    rows: &'a RunRows,
    t_lo: f64,
    t_hi: f64,
    /// Rows `..range_end` set the axis ranges (the rows before divergence).
    range_end: usize,
    diverged_at: Option<f64>,
    bands: Vec<Band>,
    /// Per joint |u_i| <= this, N m; non-finite or missing: no limit.
    torque_limit: &'a [f64],
    /// Per joint its name, put in the captions; missing: none.
    joint_names: &'a [String],
}

impl RunInfo<'_> {
    /// The rows that set the axis ranges.
    fn ranging(&self) -> impl Iterator<Item = RowRef<'_>> + '_ {
        self.rows.iter().take(self.range_end)
    }

    /// Joint `j`'s (0-based) torque limit, when it has one.
    fn limit(&self, j: usize) -> Option<f64> {
        self.torque_limit
            .get(j)
            .copied()
            .filter(|l| l.is_finite() && *l > 0.0 && *l <= AXIS_CAP)
    }
}

/// What a run's figures show besides its rows.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunFigures<'a> {
    /// The figures' title, before ": what they show" (empty: none).
    pub title: &'a str,
    /// The windows shaded on every panel (the bounds window, fault windows).
    pub marks: &'a [Window],
    /// Per joint the actuator's torque limit |u_i| <= limit, N m, drawn dashed at +-limit
    /// on `torques.png`; non-finite or missing: none (the paper's unlimited actuators).
    pub torque_limit: &'a [f64],
    /// Per joint its name (an arm's URDF joints), put in the captions; missing: none.
    pub joint_names: &'a [String],
}

/// Writes `angles.png`, `torques.png`, `observer_errors.png` and `eta.png` for `rows` into
/// `out_dir` (created if missing) and returns their paths, in that order: [`plot_run_rows`]
/// with a title and shaded windows only.
pub fn plot_run<const N: usize>(
    rows: &[Row<N>],
    title: &str,
    out_dir: &Path,
    marks: &[Window],
) -> Result<Vec<PathBuf>, PlotError> {
    let figures = RunFigures {
        title,
        marks,
        ..RunFigures::default()
    };
    plot_run_rows(&rows.run_rows(), out_dir, &figures)
}

/// Writes `angles.png`, `torques.png`, `observer_errors.png` and `eta.png` for `rows` into
/// `out_dir` (created if missing) and returns their paths, in that order.
///
/// The figures of an arm of up to two joints have one column of panels per joint, in the
/// manner of figures 2-7 of Merabet & Gu (2009); those of more joints one row of panels per
/// joint, the panels of a joint side by side (12 joints: 3650 px high, at most 2880 wide):
/// - `angles.png`: q_i with the reference qr_i, and beside it the tracking error
///   e_i = q_i - qr_i;
/// - `torques.png`: the applied torque u_i over the whole run (its caption names the peak),
///   and beside it over t >= t0 + 10 ms (the paper's first torques after start are about
///   -6.3e6 and 2.7e7 N m, the peak, the rest hundreds); a joint with a torque limit
///   (`figures.torque_limit`) has it drawn dashed at +-limit, within the whole run's axis and
///   within the later one's when its torques come near it;
/// - `observer_errors.png`: q_i - qhat_i and dq_i - dqhat_i;
/// - `eta.png`: the disturbance estimate eta_i.
///
/// A panel whose range is dominated by the first 10 ms (more than 10 times the range after
/// them) is followed by the same panel over t >= t0 + 10 ms. Every panel shades the windows
/// in `figures.marks` (in the rows' time base, labelled inside at the top).
///
/// Long runs are decimated per pixel column (first, min, max, last), so single-sample spikes
/// stay visible. Non-finite points are skipped (they break the line). When the run diverges
/// (a row with a non-finite value or one beyond [`DIVERGENCE_LIMIT`] in magnitude, as in
/// `Row::diverged`), the axis ranges come from the rows before it, the rest of the run is
/// shaded grey and labelled "diverged", and values beyond the axes are drawn at its edge.
///
/// Errors: [`PlotError::NoData`] for no rows, no joints, or no finite time stamp; the
/// others when a file cannot be drawn or written (naming it).
pub fn plot_run_rows(
    rows: &RunRows,
    out_dir: &Path,
    figures: &RunFigures<'_>,
) -> Result<Vec<PathBuf>, PlotError> {
    ensure_dir(out_dir)?;
    let paths: Vec<PathBuf> = [
        "angles.png",
        "torques.png",
        "observer_errors.png",
        "eta.png",
    ]
    .iter()
    .map(|name| out_dir.join(name))
    .collect();
    let info = run_info(rows, figures, &paths[0])?;
    let title = figures.title;
    let panel_rows: [(&str, Vec<PanelRow>); 4] = [
        ("joint angles and tracking errors", angle_rows()),
        ("applied torques", torque_rows()),
        ("observer estimation errors", observer_rows()),
        ("disturbance estimates", eta_rows()),
    ];
    let heading = |what: &str| {
        let mut h = if title.is_empty() {
            let mut c = what.chars();
            c.next()
                .map(|f| f.to_uppercase().chain(c).collect())
                .unwrap_or_default()
        } else {
            format!("{title}: {what}")
        };
        if let Some(t) = info.diverged_at {
            h.push_str(&format!(" (diverged at t = {t:.4} s)"));
        }
        h
    };
    let jobs: Vec<(String, &[PanelRow], &Path)> = panel_rows
        .iter()
        .zip(&paths)
        .map(|((what, pr), path)| (heading(what), pr.as_slice(), path.as_path()))
        .collect();
    draw_in_parallel(&info, &jobs)?;
    Ok(paths)
}

/// The time span, divergence and bands of `rows`; [`PlotError::NoData`] naming `first` when
/// there is nothing to draw.
fn run_info<'a>(
    rows: &'a RunRows,
    figures: &RunFigures<'a>,
    first: &Path,
) -> Result<RunInfo<'a>, PlotError> {
    let no_data = |reason: &str| PlotError::NoData {
        path: first.to_path_buf(),
        reason: reason.to_string(),
    };
    if rows.is_empty() {
        return Err(no_data("the run has no rows"));
    }
    if rows.joints() == 0 {
        return Err(no_data("the rows have no joints"));
    }
    let (t_lo, t_hi) = rows
        .iter()
        .map(|r| r.t())
        .filter(|t| t.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| {
            (a.min(t), b.max(t))
        });
    if t_lo > t_hi {
        return Err(no_data("no row has a finite time stamp"));
    }
    let (t_lo, t_hi) = if t_hi > t_lo {
        (t_lo, t_hi)
    } else {
        (t_lo - 5e-4, t_hi + 5e-4)
    };

    let diverged = rows.iter().position(|r| r.diverged(DIVERGENCE_LIMIT));
    let range_end = match diverged {
        Some(k) if k > 0 => k,
        _ => rows.len(),
    };
    let diverged_at = diverged
        .map(|k| rows.row(k).t())
        .filter(|t| t.is_finite())
        .or(diverged.map(|_| t_hi));

    let mut bands = Band::windows(figures.marks);
    if let Some(t) = diverged_at {
        bands.push(Band {
            x0: t,
            // To the right edge of the plot, past the last row.
            x1: f64::INFINITY,
            label: format!("diverged (t ≥ {} s)", crate::axis::format_number(t)),
            color: None,
        });
    }
    Ok(RunInfo {
        rows,
        t_lo,
        t_hi,
        range_end,
        diverged_at,
        bands,
        torque_limit: figures.torque_limit,
        joint_names: figures.joint_names,
    })
}

/// Draws the figures `jobs` (heading, panel rows, file) in parallel (a thread that cannot
/// be started draws in this one) and reports the first failure in file order.
fn draw_in_parallel(
    info: &RunInfo<'_>,
    jobs: &[(String, &[PanelRow], &Path)],
) -> Result<(), PlotError> {
    let jobs: Vec<_> = jobs
        .iter()
        .map(|(heading, panel_rows, path)| {
            let job = move || draw_figure(path, heading, info, panel_rows);
            (Mutex::new(Some(job)), *path)
        })
        .collect();
    let take = |job: &Mutex<Option<_>>| job.lock().ok().and_then(|mut j| j.take());
    let results: Vec<Result<(), PlotError>> = std::thread::scope(|s| {
        let handles: Vec<_> = jobs
            .iter()
            .map(|(job, _)| {
                std::thread::Builder::new()
                    .name("nmpc-plot".to_string())
                    .spawn_scoped(s, || take(job).map(|f| f()))
                    .ok()
            })
            .collect();
        handles
            .into_iter()
            .zip(&jobs)
            .map(|(handle, (job, path))| {
                let outcome = match handle {
                    Some(h) => h.join().ok().flatten(),
                    None => take(job).map(|f| f()),
                };
                outcome.unwrap_or_else(|| {
                    Err(PlotError::Draw {
                        path: path.to_path_buf(),
                        message: "the drawing thread panicked".to_string(),
                    })
                })
            })
            .collect()
    });
    results.into_iter().collect()
}

/// [`plot_run_rows`] for a run of `scenario` in `mode` (`simulate`, `realtime`, ...): titled
/// `NAME (MODE)`, with the scenario's bounds window shaded and then `extra_marks` (the fault
/// windows, say); for an arm of n joints (a URDF tree) with its joints' names and its
/// actuators' torque limits. The paper's arm has neither (its figures are as they were).
pub fn plot_scenario_run<R: AsRunRows + ?Sized>(
    out_dir: &Path,
    scenario: &Scenario,
    rows: &R,
    mode: &str,
    extra_marks: &[Window],
) -> Result<Vec<PathBuf>, PlotError> {
    let b = &scenario.bounds;
    let mut marks = vec![Window::new(
        b.window_start_s,
        b.window_end_s,
        "bounds window",
    )];
    marks.extend_from_slice(extra_marks);
    let title = format!("{} ({mode})", scenario.file.name);
    let actuator = scenario.actuator();
    let (torque_limit, joint_names): (&[f64], &[String]) = match &scenario.tree {
        None => (&[], &[]),
        Some(tree) => (
            &actuator.torque_limit.as_slice()[..actuator.n],
            &tree.joints,
        ),
    };
    let figures = RunFigures {
        title: &title,
        marks: &marks,
        torque_limit,
        joint_names,
    };
    plot_run_rows(&rows.run_rows(), out_dir, &figures)
}

fn angle_rows() -> Vec<PanelRow> {
    vec![
        PanelRow {
            caption: |i| format!("angle q{i} and reference qr{i}"),
            y_label: "angle [rad]",
            traces: vec![
                Trace {
                    label: |i| format!("q{i} (true)"),
                    get: |r, i| r.q(i),
                    color: PALETTE[0],
                    width: 2,
                },
                Trace {
                    label: |i| format!("qr{i} (reference)"),
                    get: |r, i| r.qr(i),
                    color: PALETTE[1],
                    width: 1,
                },
            ],
            zoom: Zoom::Never,
            show_peak: false,
            limits: false,
        },
        PanelRow {
            caption: |i| format!("tracking error e{i} = q{i} - qr{i}"),
            y_label: "error [rad]",
            traces: vec![Trace {
                label: |i| format!("e{i}"),
                get: |r, i| r.q(i) - r.qr(i),
                color: PALETTE[2],
                width: 1,
            }],
            zoom: Zoom::Auto,
            show_peak: false,
            limits: false,
        },
    ]
}

fn torque_rows() -> Vec<PanelRow> {
    vec![PanelRow {
        caption: |i| format!("applied torque u{i}"),
        y_label: "torque [N m]",
        traces: vec![Trace {
            label: |i| format!("u{i}"),
            get: |r, i| r.u(i),
            color: PALETTE[0],
            width: 1,
        }],
        zoom: Zoom::Always,
        show_peak: true,
        limits: true,
    }]
}

fn observer_rows() -> Vec<PanelRow> {
    vec![
        PanelRow {
            caption: |i| format!("observer angle error q{i} - qhat{i}"),
            y_label: "error [rad]",
            traces: vec![Trace {
                label: |i| format!("q{i} - qhat{i}"),
                get: |r, i| r.q(i) - r.qhat(i),
                color: PALETTE[4],
                width: 1,
            }],
            zoom: Zoom::Auto,
            show_peak: false,
            limits: false,
        },
        PanelRow {
            caption: |i| format!("observer velocity error dq{i} - dqhat{i}"),
            y_label: "error [rad/s]",
            traces: vec![Trace {
                label: |i| format!("dq{i} - dqhat{i}"),
                get: |r, i| r.dq(i) - r.dqhat(i),
                color: PALETTE[3],
                width: 1,
            }],
            zoom: Zoom::Auto,
            show_peak: false,
            limits: false,
        },
    ]
}

fn eta_rows() -> Vec<PanelRow> {
    vec![PanelRow {
        caption: |i| format!("disturbance estimate eta{i}"),
        y_label: "eta [N m]",
        traces: vec![Trace {
            label: |i| format!("eta{i}"),
            get: |r, i| r.eta(i),
            color: PALETTE[5],
            width: 1,
        }],
        zoom: Zoom::Auto,
        show_peak: false,
        limits: false,
    }]
}

/// Min and max of the finite values (within the axis cap) of `traces` for joint `joint`,
/// over the rows that set ranges with t in `t0..=t1`.
fn value_range(
    info: &RunInfo<'_>,
    traces: &[Trace],
    joint: usize,
    t0: f64,
    t1: f64,
) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for r in info.ranging() {
        if !(r.t() >= t0 && r.t() <= t1) {
            continue;
        }
        for tr in traces {
            let v = (tr.get)(&r, joint);
            if v.is_finite() && v.abs() <= AXIS_CAP {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// The time and value of the largest finite |value| of `get` for joint `joint`, over the
/// rows that set ranges.
fn peak(info: &RunInfo<'_>, get: Getter, joint: usize) -> Option<(f64, f64)> {
    info.ranging()
        .filter(|r| r.t().is_finite())
        .map(|r| (r.t(), get(&r, joint)))
        .filter(|(_, v)| v.is_finite())
        .fold(None, |best: Option<(f64, f64)>, (t, v)| match best {
            Some((_, b)) if b.abs() >= v.abs() => best,
            _ => Some((t, v)),
        })
}

/// The y axis for a value range: 5 % padding, a default when there is no data.
fn y_axis(range: Option<(f64, f64)>) -> Axis {
    match range {
        Some((lo, hi)) => {
            let pad = (hi - lo) * 0.05;
            Axis::linear(lo - pad, hi + pad)
        }
        None => Axis::linear(-1.0, 1.0),
    }
}

/// The dashed lines at +-`limit` that are within `y` (one legend entry for both).
fn limit_lines(limit: f64, y: &Axis) -> Vec<HLine> {
    let mut lines: Vec<HLine> = [limit, -limit]
        .into_iter()
        .filter(|v| *v >= y.lo() && *v <= y.hi())
        .map(|v| HLine {
            y: v,
            label: String::new(),
            color: LIMIT_COLOR,
        })
        .collect();
    if let Some(first) = lines.first_mut() {
        first.label = format!("limit ±{} N m", crate::axis::format_number(limit));
    }
    lines
}

/// The panels of a figure in drawing order: each panel row, followed by its zoomed twin
/// (`true`) when it has one.
fn layout<'p>(info: &RunInfo<'_>, panel_rows: &'p [PanelRow]) -> Vec<(&'p PanelRow, bool)> {
    let zoom_from = info.t_lo + ZOOM_AFTER_S;
    let can_zoom = zoom_from < info.t_hi
        && info
            .ranging()
            .filter(|r| r.t() >= zoom_from && r.t() <= info.t_hi)
            .take(2)
            .count()
            >= 2;
    let mut layout = Vec::new();
    for pr in panel_rows {
        layout.push((pr, false));
        let zoom = can_zoom
            && match pr.zoom {
                Zoom::Never => false,
                Zoom::Always => true,
                Zoom::Auto => (0..info.rows.joints()).any(|j| {
                    let span = |r: Option<(f64, f64)>| r.map_or(0.0, |(a, b)| b - a);
                    let full = span(value_range(info, &pr.traces, j, info.t_lo, info.t_hi));
                    let late = span(value_range(info, &pr.traces, j, zoom_from, info.t_hi));
                    full > AUTO_ZOOM_RATIO * late
                }),
            };
        if zoom {
            layout.push((pr, true));
        }
    }
    layout
}

/// Draws one figure: each panel row (and its zoomed twin, when wanted) for every joint; a
/// row of panels per panel row for up to [`COLUMN_JOINTS`] joints, else a row per joint.
fn draw_figure(
    path: &Path,
    heading: &str,
    info: &RunInfo<'_>,
    panel_rows: &[PanelRow],
) -> Result<(), PlotError> {
    let layout = layout(info, panel_rows);
    let n = info.rows.joints();
    let by_column = n <= COLUMN_JOINTS;
    let (grid, panel_h) = if by_column {
        ((layout.len(), n), PANEL_H)
    } else {
        ((n, layout.len()), GRID_PANEL_H)
    };
    let width = PANEL_W * grid.1 as u32;
    let height = TITLE_H + panel_h * grid.0 as u32;
    render(
        path,
        (width, height),
        |root: &Area<'_>| -> Result<(), DrawError> {
            let body = titled(root, heading)?;
            let areas = body.split_evenly(grid);
            for (k, (pr, zoomed)) in layout.iter().enumerate() {
                for j in 0..n {
                    let area = if by_column {
                        &areas[k * n + j]
                    } else {
                        &areas[j * layout.len() + k]
                    };
                    draw_cell(area, info, pr, *zoomed, j)?;
                }
            }
            Ok(())
        },
    )
}

/// Draws joint `j`'s (0-based) panel of `pr` (over t >= t0 + ZOOM_AFTER_S when `zoomed`).
fn draw_cell(
    area: &Area<'_>,
    info: &RunInfo<'_>,
    pr: &PanelRow,
    zoomed: bool,
    j: usize,
) -> Result<(), DrawError> {
    let zoom_from = info.t_lo + ZOOM_AFTER_S;
    // A little room on the sides, so a spike at the first or last row is not drawn on the
    // axis.
    let pad = (info.t_hi - info.t_lo) * 0.01;
    let (t0, t1) = if zoomed {
        (zoom_from, info.t_hi + pad)
    } else {
        (info.t_lo - pad, info.t_hi + pad)
    };
    let joint = j + 1;
    let x = Axis::linear(t0, t1);
    let limit = if pr.limits { info.limit(j) } else { None };
    let mut range = value_range(info, &pr.traces, j, t0, t1);
    // The whole run's axis holds the limits, so that it shows how near the torque came.
    if let (Some(l), false) = (limit, zoomed) {
        range = Some(range.map_or((-l, l), |(a, b)| (a.min(-l), b.max(l))));
    }
    let y = y_axis(range);
    let hlines = limit.map_or_else(Vec::new, |l| limit_lines(l, &y));
    // Twice the pixel columns; the panel reduces to exact pixels when drawing.
    let columns = 2 * PANEL_W as usize;
    let lines: Vec<Line> = pr
        .traces
        .iter()
        .map(|tr| Line {
            label: (tr.label)(joint),
            color: tr.color,
            width: tr.width,
            segments: decimate(
                info.rows.iter().map(|r| (r.t(), (tr.get)(&r, j))),
                t0,
                t1,
                columns,
            ),
        })
        .collect();
    let mut caption = match info.joint_names.get(j) {
        Some(name) => format!("Joint {joint} ({name}): {}", (pr.caption)(joint)),
        None => format!("Joint {joint}: {}", (pr.caption)(joint)),
    };
    if pr.show_peak && !zoomed {
        if let Some((t, v)) = peak(info, pr.traces[0].get, j) {
            caption.push_str(&format!(
                ", peak {} at t = {} s",
                crate::axis::format_number(v),
                crate::axis::format_number(t)
            ));
        }
    }
    if zoomed {
        caption.push_str(&format!(
            " (t ≥ {} s)",
            crate::axis::format_number(zoom_from)
        ));
    }
    let no_data = lines.iter().all(|l| l.segments.is_empty());
    draw_panel(
        area,
        &Panel {
            caption: &caption,
            x_label: "t [s]",
            y_label: pr.y_label,
            x,
            y,
            lines: &lines,
            bands: &info.bands,
            hlines: &hlines,
            note: no_data.then_some("no finite data"),
            legend_at: SeriesLabelPosition::UpperRight,
        },
    )
}
