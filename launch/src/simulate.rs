//! `launch simulate`: the whole algorithm in one process with no IPC.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use nmpc_core::assess::SteadyMeter;
use nmpc_core::report::RunReport;
use nmpc_core::{simulate, Assessor, Row, Scenario, JOINTS};
use nmpc_node::outputs::{trajectory_writer, write_plots, write_report};

use crate::output::{load_scenario, out_dir};
use crate::{ScenarioArgs, EXIT_USAGE};

/// Runs the command; prints the summary and returns 0 (bounds held), 1 (violated or
/// diverged) or 2 (bad scenario).
pub fn run(args: &ScenarioArgs, plots: bool) -> ExitCode {
    let scenario = match load_scenario(args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    match run_scenario(args, &scenario, plots) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_USAGE)
        }
    }
}

fn run_scenario(args: &ScenarioArgs, scenario: &Scenario, plots: bool) -> Result<u8> {
    let dir = out_dir(args, scenario, "simulate")?;
    let (csv_path, mut csv) = trajectory_writer(&dir)?;
    let mut assessor = Assessor::<JOINTS>::new(scenario.bounds);
    let mut steady = scenario.steady.map(SteadyMeter::<JOINTS>::new);
    let mut rows: Vec<Row<JOINTS>> = Vec::with_capacity(scenario.ticks as usize);
    let mut io_error = None;
    let started = Instant::now();
    let outcome = simulate(scenario, |row| {
        assessor.push(row);
        if let Some(m) = steady.as_mut() {
            m.push(row);
        }
        rows.push(*row);
        if io_error.is_none() {
            if let Err(e) = csv.write_row(row) {
                io_error = Some(e);
            }
        }
    });
    let wall = started.elapsed().as_secs_f64();
    if let Some(e) = io_error {
        return Err(e).with_context(|| format!("writing {}", csv_path.display()));
    }
    csv.finish()
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let assessment = assessor.finish();
    let mut report = RunReport::new(scenario, "simulate", &assessment, wall);
    report.steady = steady.map(|m| m.finish());
    report.extra.insert(
        "ticks_per_second".into(),
        serde_json::json!(outcome.ticks as f64 / wall),
    );
    write_report(&dir, &report)?;
    if plots {
        write_plots(&dir, scenario, &rows, "simulate", &[])?;
    }
    nmpc_node::out!("{}", report.summary());
    nmpc_node::outln!("output   {}", dir.display());
    if let Some(k) = outcome.diverged_at {
        nmpc_node::outln!(
            "the run diverged at tick {k} (t = {:.4} s): a value became non-finite or exceeded {:e}; its command was not integrated",
            scenario.time_of(k),
            scenario.bounds.divergence_limit
        );
    }
    Ok(report.status.exit_code() as u8)
}
