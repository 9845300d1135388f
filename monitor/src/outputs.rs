//! The monitor's outputs at a run's end: `report.json` (last, so that it is there only when
//! every other output is), one `.hgrm` per histogram, `latency.png`, the run figures and
//! `faults.png`, the printed summary and tables, and the exit code.

use std::path::Path;

use anyhow::{Context, Result};
use nmpc_analysis::fault_report::RunSpan;
use nmpc_analysis::faults::{plot_faults, FaultsReport, SoakFaultsReport, SupervisorLog};
use nmpc_analysis::hist::Hist;
use nmpc_core::faults::FaultPlan;
use nmpc_core::report::{RunMode, RunReport};
use nmpc_core::Scenario;
use nmpc_node::{outputs, EXIT_IO, EXIT_UNCHECKED};
use serde_json::Value;
use tracing::{error, warn};

use crate::hgrm;
use crate::record::RecordSummary;
use crate::report::{exit_code, fault_exit_code, samples_section, timing_table, RunEnd, RunInfo};
use crate::session::{ControlState, Session, TOPIC_NAMES};
use crate::timing::Timing;

/// Where the outputs go, and whether figures are drawn.
pub(crate) struct OutputArgs<'a> {
    /// The run's directory.
    pub(crate) dir: &'a Path,
    /// `--no-plots`.
    pub(crate) no_plots: bool,
}

/// How the run ended, for [`write_outputs`].
pub(crate) struct Ending {
    pub(crate) info: RunInfo,
    pub(crate) mode: RunMode,
    pub(crate) wall_s: f64,
    /// The launcher's supervision log, read at the end.
    pub(crate) log: SupervisorLog,
    /// What the run record holds (`None`: not recorded).
    pub(crate) record: Option<RecordSummary>,
}

/// Writes every output and prints the summary; returns the exit code.
pub(crate) fn write_outputs(
    args: OutputArgs<'_>,
    scenario: &Scenario,
    session: &Session<'_>,
    ctl: &ControlState,
    ending: Ending,
) -> Result<u8> {
    let Ending {
        info,
        mode,
        wall_s,
        log,
        record,
    } = ending;
    let info = &info;
    let dir = args.dir;
    if let Some(e) = &log.error {
        warn!("{e}");
    }
    let plan = session.plan.sorted();
    let faults = faults_report(&plan, scenario, session, info, log);
    let assessment = session.sink.assessor.finish();
    let topics: Vec<(&str, _)> = TOPIC_NAMES
        .iter()
        .zip(&session.seqs)
        .map(|(name, s)| (*name, s.stats()))
        .collect();
    let samples = samples_section(&topics, ctl.received, session.assembler.stats());
    let mut report = RunReport::new(scenario, mode, &assessment, wall_s);
    fill_report(
        &mut report,
        session,
        info,
        &samples,
        &record,
        faults.as_ref(),
    )?;
    for h in Hist::ALL {
        write_hgrm(dir, &session.timing, h)?;
    }
    // A figure that cannot be written (a full disk) is an I/O failure of the run: the report
    // names it and the code is 3.
    let figures_errors = if args.no_plots {
        Vec::new()
    } else {
        write_figures(dir, scenario, session, mode, info, faults.as_ref())
    };
    for e in &figures_errors {
        error!("{e}");
    }
    if !figures_errors.is_empty() {
        report
            .extra
            .insert("figures_errors".into(), serde_json::json!(figures_errors));
    }
    // Last: a report.json is there only when every other output is.
    outputs::write_report(dir, &report)?;
    print_summary(&report, session, info, &samples, faults.as_ref());
    let mut code = run_exit_code(&report, info, faults.as_ref());
    if let Some(soak) = &session.soak {
        nmpc_node::outln!(
            "soak     {} intervals of {} s in {} and {}{}",
            soak.intervals_written(),
            soak.grid().interval_ns as f64 / 1e9,
            crate::soak::HLOG_FILE,
            crate::soak::JSONL_FILE,
            soak.error()
                .map_or(String::new(), |e| format!(" (write error: {e})"))
        );
        if soak.error().is_some() {
            code = EXIT_IO;
        }
    }
    nmpc_node::outln!("output   {}", dir.display());
    if !figures_errors.is_empty() {
        code = EXIT_IO;
    }
    Ok(code)
}

/// The fault report of a run with faults (`plan`: the run's and those ordered by hand; a
/// soak's hand faults judged each over its window): `None` without any.
fn faults_report<'p>(
    plan: &'p FaultPlan,
    scenario: &'p Scenario,
    session: &Session<'_>,
    info: &RunInfo,
    log: SupervisorLog,
) -> Option<FaultsReport<'p>> {
    if plan.faults.is_empty() {
        return None;
    }
    let report = FaultsReport::new(
        plan,
        scenario,
        &session.records,
        log,
        RunSpan {
            h: scenario.h,
            n_ticks: info.n_ticks_completed,
            monitor_start: session.first_tick.unwrap_or(info.n_ticks_completed),
            t0_ns: info.t0_ns,
        },
        info.end == RunEnd::PlantGone,
    );
    Some(
        match session.soak_faults.as_ref().map(SoakFaultsReport::of) {
            Some(sk) => report.with_soak(sk),
            None => report,
        },
    )
}

/// The sections the monitor adds to the report (`timing`, `samples`, `run`, `soak`,
/// `record`, `faults`, ...), and the ticks nobody checked.
fn fill_report(
    report: &mut RunReport,
    session: &Session<'_>,
    info: &RunInfo,
    samples: &Value,
    record: &Option<RecordSummary>,
    faults: Option<&FaultsReport>,
) -> Result<()> {
    let asm = session.assembler.stats();
    report
        .extra
        .insert("timing".into(), session.timing.section());
    report.extra.insert("samples".into(), samples.clone());
    report.extra.insert(
        "run".into(),
        serde_json::to_value(info).context("serializing the run section")?,
    );
    if let Some(soak) = &session.soak {
        report.extra.insert("soak".into(), soak.section());
    }
    report.extra.insert(
        "record".into(),
        serde_json::to_value(record).context("serializing the record section")?,
    );
    report.extra.insert(
        "faults".into(),
        faults.map_or(Value::Null, FaultsReport::section),
    );
    // Ticks nobody checked (lost, or before a restarted monitor's first) make an ok run
    // incomplete.
    let missed: u64 = info.missed_ticks.iter().map(|[a, b]| b - a).sum();
    match &session.soak {
        // A soak's hand faults are judged each over its window, their lost samples with
        // them; a respawned monitor's predecessor judged the intervals before its own.
        Some(soak) => {
            report.mark_unchecked_ticks(
                soak.unchecked(asm.lost_ticks, &info.missed_ticks) + info.ticks_never_run,
            );
            report.extra.insert(
                "ticks_lost_in_fault_windows".into(),
                serde_json::json!(soak.lost_in_fault_windows()),
            );
            report.extra.insert(
                "ticks_lost_with_killed_monitor".into(),
                serde_json::json!(soak.lost_with_killed_monitor()),
            );
        }
        None => report.mark_unchecked_ticks(asm.lost_ticks + missed + info.ticks_never_run),
    }
    if let Some(s) = &info.stopped {
        report.extra.insert("stopped".into(), serde_json::json!(s));
    }
    if session.sink.rows.stride() != u64::MAX {
        report.extra.insert(
            "plot_stride_ticks".into(),
            serde_json::json!(session.sink.rows.stride()),
        );
    }
    Ok(())
}

/// `latency.png`, the run figures and `faults.png` (a soak keeps no rows: latency only);
/// the errors of those that could not be written.
fn write_figures(
    dir: &Path,
    scenario: &Scenario,
    session: &Session<'_>,
    mode: RunMode,
    info: &RunInfo,
    faults: Option<&FaultsReport>,
) -> Vec<String> {
    let mut errors = Vec::new();
    if let Err(e) = plot_latency(dir, &session.timing, scenario, mode, info) {
        errors.push(e);
    }
    if session.soak.is_some() {
        // Soak mode keeps no rows: no run figures.
        return errors;
    }
    if session.sink.rows.rows().is_empty() {
        warn!("no rows: no run figures");
        return errors;
    }
    let windows = faults.map_or_else(Vec::new, FaultsReport::windows);
    if let Err(e) = nmpc_plot::plot_scenario_run(
        dir,
        scenario,
        session.sink.rows.rows(),
        mode.name(),
        &windows,
    ) {
        errors.push(format!("run figures: {e:#}"));
    }
    if faults.is_some_and(|f| f.analysis.is_some()) {
        let title = format!(
            "{} ({mode}): faults of plan {:?}",
            scenario.file.name, session.plan.name
        );
        if let Err(e) = plot_faults(
            &dir.join("faults.png"),
            &title,
            session.records.records(),
            scenario,
            &windows,
        ) {
            errors.push(format!("faults.png: {e}"));
        }
    }
    errors
}

/// The summary, the timing table, the fault table and the run's lines on stdout.
fn print_summary(
    report: &RunReport,
    session: &Session<'_>,
    info: &RunInfo,
    samples: &Value,
    faults: Option<&FaultsReport>,
) {
    nmpc_node::out!("{}", report.summary());
    nmpc_node::out!(
        "{}",
        timing_table(&session.timing, samples, info.n_ticks_completed)
    );
    if let Some(f) = faults {
        nmpc_node::out!("{}", f.table());
    }
    nmpc_node::outln!(
        "run      {} (end: {}{}), {} of {} ticks completed",
        info.id,
        info.end.name(),
        if info.termination_requested {
            ", termination requested"
        } else {
            ""
        },
        info.n_ticks_completed,
        info.n_ticks_planned.unwrap_or(0)
    );
    if let Some(s) = &info.stopped {
        nmpc_node::outln!(
            "stopped  {s}: {} planned ticks never ran",
            info.ticks_never_run
        );
    }
}

/// The run's exit code from its report, its end and its faults (before a soak's write
/// error or a figure's, which make it the I/O failure's).
fn run_exit_code(report: &RunReport, info: &RunInfo, faults: Option<&FaultsReport>) -> u8 {
    match faults.and_then(FaultsReport::passed) {
        // A plan whose run was stopped early passed only the part that ran; a recovery the
        // stop cut short is unknown, not failed.
        Some(true) if info.ticks_never_run > 0 => EXIT_UNCHECKED,
        Some(false)
            if info.stopped.is_some()
                && info.stop_requested
                && faults
                    .and_then(|f| f.analysis.as_ref())
                    .is_some_and(|a| a.passed_but_recoveries()) =>
        {
            EXIT_UNCHECKED
        }
        Some(passed) => fault_exit_code(passed, info.end),
        // Stopped by a signal to the launcher: what ran is judged, what never ran is
        // unchecked (4), even before the first tick (the plant's end is then no abort).
        None if info.stopped.is_some() && info.stop_requested => report
            .status
            .with_unchecked_ticks(info.ticks_never_run.max(1))
            .exit_code(),
        None => exit_code(report.status, info.end),
    }
}

fn write_hgrm(dir: &Path, timing: &Timing, h: Hist) -> Result<()> {
    let path = dir.join(format!("{}.hgrm", h.stem()));
    outputs::write_atomically(&path, |w| {
        hgrm::write_distribution(
            timing.hist(h),
            hgrm::TICKS_PER_HALF_DISTANCE,
            hgrm::NS_PER_US,
            w,
        )
    })?;
    Ok(())
}

/// `latency.png`: the loop latency and the hops as percentile distributions, the period as
/// the budget line. A failure is returned (the run's code is then the I/O failure's).
fn plot_latency(
    dir: &Path,
    timing: &Timing,
    scenario: &Scenario,
    mode: RunMode,
    info: &RunInfo,
) -> Result<(), String> {
    let series: Vec<nmpc_plot::LatencySeries> = Hist::LATENCIES
        .iter()
        .map(|&h| nmpc_plot::LatencySeries {
            name: h.label().to_string(),
            percentiles: hgrm::percentile_series(timing.hist(h), hgrm::NS_PER_US),
        })
        .collect();
    if series.iter().all(|s| s.percentiles.is_empty()) {
        warn!("no latencies recorded: no latency.png");
        return Ok(());
    }
    let period_us = info
        .period_ns
        .map_or(scenario.h * 1e6, |ns| ns as f64 / 1e3);
    let title = format!(
        "{} ({mode}): latency by percentile, {} ticks",
        scenario.file.name, info.n_ticks_completed
    );
    nmpc_plot::plot_latency(&series, &title, Some(period_us), &dir.join("latency.png"))
        .map_err(|e| format!("latency.png: {e}"))
}
