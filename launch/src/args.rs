//! The arguments the commands that run a scenario share.

use std::path::PathBuf;

/// Arguments shared by the commands that run a scenario.
#[derive(clap::Args, Debug, Clone)]
pub struct ScenarioArgs {
    /// A built-in scenario name or a scenario TOML file (the paper's two-link arm, or an
    /// arm scenario file: one with an `[arm]` table, see `models/*.toml`).
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    pub scenario: String,
    /// The arm's URDF, instead of the one the arm scenario file names.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// Override the scenario's duration, s.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Output directory (default: `runs/<scenario>/<mode>/<run id>/`, with
    /// `runs/<scenario>/<mode>/latest` pointing at it). It must be this user's and writable
    /// by nobody else, reached through directories only this user or root can change; one
    /// run at a time writes into it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Let the members of GROUP read the run's outputs (directories 02750, files 0640);
    /// without it they are this user's alone (0700, 0600).
    #[arg(long, value_name = "GROUP")]
    pub share_with: Option<String>,
}
