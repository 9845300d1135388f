//! Loading the scenario a command names and choosing its output directory.

use std::path::{Path, PathBuf};

use anyhow::Result;
use nmpc_core::Scenario;
use tracing::warn;

use crate::ScenarioArgs;

/// Loads and validates the scenario (with any `--duration` override), warning about what
/// the run will do other than asked ([`Scenario::notes`]: a duration rounded to whole
/// periods, a disturbance or a bounds window past the run's end).
pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario, nmpc_core::ScenarioError> {
    let s = Scenario::load(&args.scenario)?;
    let s = match args.duration {
        Some(d) => s.with_duration(d)?,
        None => s,
    };
    for n in &s.notes {
        warn!("{}: {n}", s.source);
    }
    Ok(s)
}

/// The output directory, created and checked writable, with an earlier run's outputs
/// removed: `--out`, or `runs/<scenario>/<mode>`. An error here is bad input (exit 2).
pub fn out_dir(args: &ScenarioArgs, scenario: &Scenario, mode: &str) -> Result<PathBuf> {
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| Path::new("runs").join(&scenario.file.name).join(mode));
    nmpc_node::outputs::create_writable_dir(&dir)?;
    nmpc_node::outputs::clear_previous(&dir)?;
    Ok(dir)
}

/// Refuses a run whose trajectory would not fit on the output filesystem.
pub fn check_disk(scenario: &Scenario, dir: &Path) -> Result<(), nmpc_node::limits::LimitError> {
    nmpc_node::limits::trajectory_disk(
        scenario.ticks,
        scenario.h,
        dir,
        nmpc_node::limits::free_bytes(dir),
    )
}
