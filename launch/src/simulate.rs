//! `launch simulate`: the whole algorithm in one process with no IPC.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use nmpc_core::assess::SteadyMeter;
use nmpc_core::report::RunReport;
use nmpc_core::{simulate, Assessor, Scenario, JOINTS};
use nmpc_node::outputs::{write_report, Trajectory};
use nmpc_node::EXIT_IO;
use nmpc_plot::{plot_scenario_run, PlotRows};

use crate::output::{check_disk, load_scenario, out_dir};
use crate::{ScenarioArgs, EXIT_USAGE};

/// Runs the command; prints the summary and returns 0 (bounds held), 1 (violated or
/// diverged), 2 (bad scenario or output directory, or a run that would not fit), 3 (an
/// output could not be written) or 4 (unchecked: no tick in the bounds window).
pub fn run(args: &ScenarioArgs, plots: bool) -> ExitCode {
    let scenario = match load_scenario(args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let dir = match out_dir(args, &scenario, "simulate") {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    if let Err(e) = check_disk(&scenario, &dir) {
        eprintln!("error: refused before the start: {e}");
        return ExitCode::from(EXIT_USAGE);
    }
    match run_scenario(&dir, &scenario, plots) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_IO as u8)
        }
    }
}

fn run_scenario(dir: &Path, scenario: &Scenario, plots: bool) -> Result<u8> {
    let mut csv = Trajectory::create(dir)?;
    let csv_path = csv.path().to_path_buf();
    let mut assessor = Assessor::<JOINTS>::new(scenario.bounds);
    let mut steady = scenario.steady.map(SteadyMeter::<JOINTS>::new);
    // Bounded: every tick of a short run, every n-th of a long one.
    let mut rows = PlotRows::new(scenario.ticks, plots);
    let mut k = 0u64;
    let mut io_error = None;
    let started = Instant::now();
    let outcome = simulate(scenario, |row| {
        assessor.push(row);
        if let Some(m) = steady.as_mut() {
            m.push(row);
        }
        rows.push(k, row);
        k += 1;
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
    csv.finish()?;
    let assessment = assessor.finish();
    let mut report = RunReport::new(scenario, "simulate", &assessment, wall);
    report.steady = steady.map(|m| m.finish());
    report.extra.insert(
        "ticks_per_second".into(),
        serde_json::json!(outcome.ticks as f64 / wall),
    );
    if plots {
        report
            .extra
            .insert("plot_stride_ticks".into(), serde_json::json!(rows.stride()));
    }
    if plots {
        plot_scenario_run(dir, scenario, rows.rows(), "simulate", &[])?;
    }
    // Last: a report.json is there only when every other output is.
    write_report(dir, &report)?;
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
