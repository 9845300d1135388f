//! PNG figures for the robust NMPC arm: the run figures of Merabet & Gu (2009) (angles and
//! tracking errors, torques, observer errors, disturbance estimates; for the paper's two
//! joints as in the paper, for an arm of up to 12 one row of panels per joint), latency percentile
//! distributions in the manner of HdrHistogram's plotter, generic x/y line plots, and
//! stacked time traces with shaded windows; and the rows a run keeps for its figures
//! ([`PlotRows`], bounded whatever the duration and the joint count).
//!
//! Everything is drawn with plotters into memory and written as an RGB PNG; text uses
//! DejaVu Sans embedded in the crate (`assets/`, Bitstream Vera license) through plotters'
//! `ab_glyph` backend, so nothing depends on system fonts, fontconfig or freetype.
//! No function panics on bad data: non-finite values are skipped, huge ones are drawn at the
//! edge of the axes, and empty inputs give [`PlotError::NoData`].

#![warn(missing_docs)]

mod axis;
mod canvas;
mod decimate;
mod latency;
mod panel;
mod rows;
mod run;
mod series;

use std::path::PathBuf;

pub use latency::plot_latency;
pub use rows::{AsRunRows, PlotRows, RunRows, PLOT_ROWS_MAX};
pub use run::{plot_run, plot_run_rows, plot_scenario_run, RunFigures};
pub use series::{plot_series, plot_traces, plot_xy, TracePanel};

/// A run diverges at the first row with a non-finite value or one beyond this magnitude
/// (docs/design.md section 5); [`plot_run`] takes its axis ranges from the rows before.
pub const DIVERGENCE_LIMIT: f64 = 1e8;

/// [`plot_run`] repeats a panel over t >= t0 + this (s) when the first moments dominate it
/// (always for the torques, whose first two values are about -6.3e6 and 2.7e7 N m, the peak).
pub const ZOOM_AFTER_S: f64 = 0.01;

/// A time window shaded on every time plot of [`plot_run`] (a fault window, the bounds
/// window), labelled inside at its top.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Start time, s, in the time base of the rows.
    pub start_s: f64,
    /// End time, s.
    pub end_s: f64,
    /// The label drawn in the window.
    pub label: String,
}

impl Window {
    /// A window from `start_s` to `end_s` labelled `label`.
    pub fn new(start_s: f64, end_s: f64, label: impl Into<String>) -> Self {
        Self {
            start_s,
            end_s,
            label: label.into(),
        }
    }
}

/// One line of a latency plot: a named percentile distribution.
#[derive(Debug, Clone, PartialEq)]
pub struct LatencySeries {
    /// The legend label (e.g. "loop", "controller compute").
    pub name: String,
    /// (percentile in 0..=100, latency in µs) pairs, any order.
    pub percentiles: Vec<(f64, f64)>,
}

/// Why a figure could not be made; every variant names the file (or directory) concerned.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The output directory could not be created.
    #[error("cannot create directory {}: {source}", path.display())]
    CreateDir {
        /// The directory.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The PNG could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The PNG could not be encoded.
    #[error("cannot encode {}: {source}", path.display())]
    Encode {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: png::EncodingError,
    },
    /// Plotters failed to draw the figure.
    #[error("cannot draw {}: {message}", path.display())]
    Draw {
        /// The file.
        path: PathBuf,
        /// Plotters' error, as text.
        message: String,
    },
    /// The embedded font could not be registered with plotters.
    #[error("cannot draw {}: the embedded font could not be registered", path.display())]
    Font {
        /// The file.
        path: PathBuf,
    },
    /// The input has nothing that can be drawn.
    #[error("nothing to plot in {}: {reason}", path.display())]
    NoData {
        /// The file that was not written.
        path: PathBuf,
        /// What was missing.
        reason: String,
    },
}

impl PlotError {
    /// The file or directory the error is about.
    pub fn path(&self) -> &std::path::Path {
        match self {
            Self::CreateDir { path, .. }
            | Self::Io { path, .. }
            | Self::Encode { path, .. }
            | Self::Draw { path, .. }
            | Self::Font { path }
            | Self::NoData { path, .. } => path,
        }
    }
}
