//! Writing a run's outputs (the same files whichever mode produced them).

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nmpc_core::report::RunReport;
use nmpc_core::{CsvWriter, Row, Scenario, JOINTS};

/// Creates the output directory.
pub fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("creating output directory {}", dir.display()))
}

/// Opens `trajectory.csv` in `dir` for writing, header written.
pub fn trajectory_writer(dir: &Path) -> Result<(PathBuf, CsvWriter<BufWriter<File>>)> {
    let path = dir.join("trajectory.csv");
    let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let w = CsvWriter::new(BufWriter::with_capacity(1 << 20, file), JOINTS)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok((path, w))
}

/// Writes `report.json` into `dir`.
pub fn write_report(dir: &Path, report: &RunReport) -> Result<PathBuf> {
    let path = dir.join("report.json");
    let f = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    report
        .write_json(BufWriter::new(f))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Draws the run's figures (angles, torques, observer errors, eta^) into `dir`, marking the
/// bounds window and any extra windows (fault windows, ...).
pub fn write_plots(
    dir: &Path,
    scenario: &Scenario,
    rows: &[Row<JOINTS>],
    mode: &str,
    extra_marks: &[nmpc_plot::Window],
) -> Result<Vec<PathBuf>> {
    let b = &scenario.bounds;
    let mut marks = vec![nmpc_plot::Window {
        start_s: b.window_start_s,
        end_s: b.window_end_s,
        label: "bounds window".into(),
    }];
    marks.extend_from_slice(extra_marks);
    let title = format!("{} ({mode})", scenario.file.name);
    nmpc_plot::plot_run(rows, &title, dir, &marks)
        .with_context(|| format!("plotting into {}", dir.display()))
}

/// `print!` to stdout that ignores a closed pipe (and any other failure to write there): a
/// command piped into `head` ends quietly, after finishing its work and cleaning up, instead
/// of panicking in `print!`.
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stdout().lock(), $($arg)*);
    }};
}

/// `println!` to stdout that ignores a closed pipe (see [`out!`](crate::out)).
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($arg)*);
    }};
}
