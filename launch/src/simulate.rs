//! `launch simulate`: the whole algorithm in one process with no IPC. Without a fault plan
//! it is `nmpc_core::simulate`, the reference; with one (`--faults`, or the scenario's own
//! `[[fault]]` tables) the loop's tasks run in one process on a modelled clock
//! ([`nmpc_node::tasks::chain`]), their messages assembled and analysed by the monitor's own
//! code, so that the report has the `faults` section `launch run` writes.

use nmpc_msgs::TimingMode;
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use nmpc_analysis::assemble::Assembler;
use nmpc_analysis::fault_report::RunSpan;
use nmpc_analysis::faults::{FaultsReport, Recorder, SupervisorLog};
use nmpc_core::assess::SteadyMeter;
use nmpc_core::faults::{FaultPlan, SupervisorEvent, SupervisorEventKind};
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::report::RunReport;
use nmpc_core::Role;
use nmpc_core::{simulate, Assessor, Row, Scenario, JOINTS};
use nmpc_msgs::{Command, Estimate, Measurement, Truth};
use nmpc_node::outputs::{write_report, Trajectory};
use nmpc_node::tasks::chain::{run_chain, ChainModel, ChainSink};
use nmpc_node::EXIT_IO;
use nmpc_plot::{plot_scenario_run, PlotRows};

use crate::args::ScenarioArgs;
use crate::output::{check_disk, load_scenario, out_dir};
use nmpc_node::EXIT_USAGE;

/// Runs the command; prints the summary and returns 0 (bounds held), 1 (violated or
/// diverged), 2 (bad scenario or output directory, or a run that would not fit), 3 (an
/// output could not be written) or 4 (unchecked: no tick in the bounds window).
pub fn run(args: &ScenarioArgs, plots: bool, faults: Option<&str>) -> ExitCode {
    let scenario = match load_scenario(args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let id = match nmpc_msgs::RunId::unique("s") {
        Ok(id) => id,
        Err(e) => {
            eprintln!("error: making a run id: {e}");
            return ExitCode::from(EXIT_IO);
        }
    };
    let claimed = match out_dir(args, &scenario, "simulate", id.as_str()) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    let dir = claimed.path();
    if let Err(e) = check_disk(&scenario, dir) {
        eprintln!("error: refused before the start: {e}");
        return ExitCode::from(EXIT_USAGE);
    }
    let plan = match crate::faults::resolve(faults, &scenario, TimingMode::Realtime) {
        Ok(f) => f.plan,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    // An arm of n joints (a tree) runs through the loop's tasks, as its processes do.
    let result = if plan.faults.is_empty() && scenario.tree.is_none() {
        run_scenario(dir, &scenario, plots)
    } else {
        run_with_faults(dir, &scenario, &plan, plots)
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_IO)
        }
    }
}

fn run_scenario(dir: &Path, scenario: &Scenario, plots: bool) -> Result<u8> {
    let mut csv = Trajectory::create(dir, JOINTS)?;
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
    let mut report = RunReport::new(
        scenario,
        nmpc_core::report::RunMode::Simulate,
        &assessment,
        wall,
    );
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
    Ok(report.status.exit_code())
}

/// What a monitor does with the chain's messages: records, rows (assembled as the monitor
/// assembles them), the trajectory, the assessment; a killed monitor sees nothing until its
/// respawn, which starts over at that tick as a restarted monitor does.
struct Sink<'s> {
    scenario: &'s Scenario,
    asm: Assembler<'s>,
    records: Recorder,
    out: RowSink<'s>,
    events: Vec<SupervisorEvent>,
    monitor_down: bool,
    monitor_start: u64,
    dir: &'s Path,
}

/// Where the rows go.
struct RowSink<'s> {
    scenario: &'s Scenario,
    csv: Trajectory,
    assessor: Assessor<MAX_JOINTS>,
    steady: Option<SteadyMeter<MAX_JOINTS>>,
    rows: PlotRows,
    io_error: Option<std::io::Error>,
    diverged_at: Option<u64>,
    /// Rows to hand to the records (the recorder is borrowed apart).
    pending: Vec<(u64, Row<MAX_JOINTS>)>,
}

impl RowSink<'_> {
    fn row(&mut self, k: u64, row: &Row<MAX_JOINTS>) {
        self.assessor.push(row);
        if let Some(m) = self.steady.as_mut() {
            m.push(row);
        }
        self.rows.push(k, row);
        self.pending.push((k, *row));
        if self.io_error.is_none() {
            if let Err(e) = self.csv.write_row(row) {
                self.io_error = Some(e);
            }
        }
        if self.diverged_at.is_none() && row.diverged(self.scenario.bounds.divergence_limit) {
            self.diverged_at = Some(k);
        }
    }
}

impl<'s> Sink<'s> {
    fn flush_rows(&mut self) {
        for (k, row) in self.out.pending.drain(..) {
            self.records.on_row(k, &row);
        }
    }

    /// A respawned monitor: everything from tick `k0` on, as `monitor --restarted` does.
    fn restart_monitor(&mut self, k0: u64) -> Result<()> {
        self.asm = Assembler::new(self.scenario, self.scenario.ticks);
        self.asm.start_at(k0);
        self.records = Recorder::new(self.scenario.ticks);
        self.out.csv = Trajectory::create(self.dir, self.scenario.joints())?;
        self.out.assessor = self.scenario.assessor(self.scenario.bounds);
        self.out.steady = steady_meter(self.scenario);
        self.out.rows = PlotRows::for_joints(
            self.scenario.ticks,
            self.scenario.joints(),
            self.out.rows.stride() != u64::MAX,
        );
        self.monitor_start = k0;
        Ok(())
    }
}

impl ChainSink for Sink<'_> {
    fn recording(&mut self, _k: u64) -> bool {
        !self.monitor_down
    }

    fn measurement(&mut self, m: &Measurement) {
        self.records.on_measurement(m);
    }

    fn estimate(&mut self, e: &Estimate) {
        self.records.on_estimate(e);
        let out = &mut self.out;
        self.asm.push_estimate(e, &mut |k, r| out.row(k, r));
        self.flush_rows();
    }

    fn command(&mut self, c: &Command) {
        self.records.on_command(c);
    }

    fn truth(&mut self, t: &Truth) -> bool {
        self.records.on_truth(t);
        let out = &mut self.out;
        self.asm.push_truth(t, &mut |k, r| out.row(k, r));
        self.flush_rows();
        self.out.diverged_at.is_none()
    }

    fn event(&mut self, e: SupervisorEvent) {
        if e.process == Role::Monitor {
            match e.event {
                SupervisorEventKind::Exited { .. } => self.monitor_down = true,
                SupervisorEventKind::Restarted { .. } => {
                    self.monitor_down = false;
                    if let Err(err) = self.restart_monitor(e.tick.unwrap_or(0)) {
                        self.out
                            .io_error
                            .get_or_insert(std::io::Error::other(format!("{err:#}")));
                    }
                }
                _ => {}
            }
        }
        self.events.push(e);
    }
}

/// The steady-state meter of a scenario that asks for one.
fn steady_meter(s: &Scenario) -> Option<SteadyMeter<MAX_JOINTS>> {
    s.steady
        .map(|st| SteadyMeter::<MAX_JOINTS>::new(st).with_joints(s.joints()))
}

/// `simulate` with a fault plan, or of an arm of n joints: the tasks in one process
/// ([`run_chain`]).
fn run_with_faults(dir: &Path, scenario: &Scenario, plan: &FaultPlan, plots: bool) -> Result<u8> {
    let csv = Trajectory::create(dir, scenario.joints())?;
    let csv_path = csv.path().to_path_buf();
    let mut sink = Sink {
        scenario,
        asm: Assembler::new(scenario, scenario.ticks),
        records: Recorder::new(scenario.ticks),
        out: RowSink {
            scenario,
            csv,
            assessor: scenario.assessor(scenario.bounds),
            steady: steady_meter(scenario),
            rows: PlotRows::for_joints(scenario.ticks, scenario.joints(), plots),
            io_error: None,
            diverged_at: None,
            pending: Vec::with_capacity(4),
        },
        events: Vec::new(),
        monitor_down: false,
        monitor_start: 0,
        dir,
    };
    let model = ChainModel::for_scenario(scenario);
    let started = Instant::now();
    let end = run_chain(scenario, plan, &model, &mut sink);
    {
        let out = &mut sink.out;
        sink.asm.finish(end.ticks, &mut |k, r| out.row(k, r));
    }
    sink.flush_rows();
    let wall = started.elapsed().as_secs_f64();
    let Sink {
        asm,
        records,
        out,
        events,
        monitor_start,
        ..
    } = sink;
    let RowSink {
        csv,
        assessor,
        steady,
        rows,
        io_error,
        diverged_at,
        ..
    } = out;
    if let Some(e) = io_error {
        return Err(e).with_context(|| format!("writing {}", csv_path.display()));
    }
    csv.finish()?;
    let log = SupervisorLog {
        present: true,
        events,
        malformed: 0,
        error: None,
    };
    let faults = FaultsReport::new(
        plan,
        scenario,
        &records,
        log,
        RunSpan {
            h: scenario.h,
            n_ticks: end.ticks,
            monitor_start,
            t0_ns: Some(0),
        },
        end.plant_gone,
    );
    let assessment = assessor.finish();
    let mut report = RunReport::new(
        scenario,
        nmpc_core::report::RunMode::Simulate,
        &assessment,
        wall,
    );
    report.steady = steady.map(|m| m.finish());
    report.extra.insert(
        "ticks_per_second".into(),
        serde_json::json!(end.ticks as f64 / wall),
    );
    report.extra.insert(
        "timing_model".into(),
        serde_json::json!({
            "observer_us": model.observer_ns as f64 / 1e3,
            "controller_us": model.controller_ns as f64 / 1e3,
            "budget_us": model.budget_ns as f64 / 1e3,
            "respawn_ms": model.respawn_ns as f64 / 1e6,
            "late_commands": end.late_commands,
        }),
    );
    report.extra.insert("faults".into(), faults.section());
    report.mark_unchecked_ticks(asm.stats().lost_ticks + monitor_start);
    if plots {
        report
            .extra
            .insert("plot_stride_ticks".into(), serde_json::json!(rows.stride()));
        let windows = faults.windows();
        plot_scenario_run(dir, scenario, rows.rows(), "simulate", &windows)?;
    }
    // Last: a report.json is there only when every other output is.
    write_report(dir, &report)?;
    nmpc_node::out!("{}", report.summary());
    nmpc_node::out!("{}", faults.table());
    nmpc_node::outln!("output   {}", dir.display());
    if let Some(k) = diverged_at {
        nmpc_node::outln!(
            "the run diverged at tick {k} (t = {:.4} s): a value became non-finite or exceeded {:e}; the run stopped there",
            scenario.time_of(k),
            scenario.bounds.divergence_limit
        );
    }
    if plan.faults.is_empty() {
        // No fault to judge (an arm of n joints without a plan): the bounds' verdict.
        return Ok(report.status.exit_code());
    }
    let passed = faults.passed().unwrap_or(false);
    Ok(if passed && !end.plant_gone { 0 } else { 1 })
}
