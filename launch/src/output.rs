//! Loading the scenario a command names and writing a run's outputs.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nmpc_core::report::RunReport;
use nmpc_core::{Row, Scenario, JOINTS};

use crate::ScenarioArgs;

/// Loads and validates the scenario (with any `--duration` override).
pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario, nmpc_core::ScenarioError> {
    let s = Scenario::load(&args.scenario)?;
    match args.duration {
        Some(d) => s.with_duration(d),
        None => Ok(s),
    }
}

/// The output directory: `--out`, or `runs/<scenario>/<mode>`.
pub fn out_dir(args: &ScenarioArgs, scenario: &Scenario, mode: &str) -> Result<PathBuf> {
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| Path::new("runs").join(&scenario.file.name).join(mode));
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("creating output directory {}", dir.display()))?;
    Ok(dir)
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

/// Draws the run's plots into `dir`, marking the bounds window.
pub fn write_plots(
    dir: &Path,
    scenario: &Scenario,
    rows: &[Row<JOINTS>],
    mode: &str,
) -> Result<Vec<PathBuf>> {
    let b = &scenario.bounds;
    let marks = [nmpc_plot::Window {
        start_s: b.window_start_s,
        end_s: b.window_end_s,
        label: "bounds window".into(),
    }];
    let title = format!("{} ({mode})", scenario.file.name);
    nmpc_plot::plot_run(rows, &title, dir, &marks)
        .with_context(|| format!("plotting into {}", dir.display()))
}
