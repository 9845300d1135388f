//! Loading the scenario a command names and choosing its output directory.

use std::path::{Path, PathBuf};

use anyhow::Result;
use nmpc_core::Scenario;

use crate::ScenarioArgs;

/// Loads and validates the scenario (with any `--duration` override).
pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario, nmpc_core::ScenarioError> {
    let s = Scenario::load(&args.scenario)?;
    match args.duration {
        Some(d) => s.with_duration(d),
        None => Ok(s),
    }
}

/// The output directory, created: `--out`, or `runs/<scenario>/<mode>`.
pub fn out_dir(args: &ScenarioArgs, scenario: &Scenario, mode: &str) -> Result<PathBuf> {
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| Path::new("runs").join(&scenario.file.name).join(mode));
    nmpc_node::outputs::create_dir(&dir)?;
    Ok(dir)
}
