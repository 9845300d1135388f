//! `launch run`: one run of the loop through the launch engine ([`crate::engine`]), with the
//! floor measured after it, the timing targets judged and the summary printed.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use nmpc_msgs::{RunId, TimingMode};
use tracing::{error, info, warn};

use crate::args::ScenarioArgs;
use crate::engine::{
    code_of, install_signal_handlers, launch_loop, stop_signal, stopped_before_start, LaunchSpec,
};
use crate::faults::RunFaults;
use crate::output::{check_disk, load_scenario, out_dir};
use crate::placement::RtPlan;
use nmpc_node::EXIT_USAGE;

/// `launch run` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    #[command(flatten)]
    pub common: ScenarioArgs,
    /// Timing mode.
    #[arg(long, value_parser = nmpc_node::ModeParser, default_value = "realtime")]
    pub mode: TimingMode,
    /// Real-time placement file (TOML; see `launch/rt-default.toml`). Default: what
    /// `launch bench` (or the calibration of the first realtime run) measured best on this
    /// host, else the built-in default (`launch/rt-default.toml`).
    #[arg(long)]
    pub rt_config: Option<PathBuf>,
    /// Run this design of `launch bench`'s matrix (e.g. `clock-one-cpu-handoff`; `launch
    /// bench --help` and docs/realtime.md list them) instead of this host's measured placement.
    #[arg(long, conflicts_with_all = ["rt_config", "no_rt"])]
    pub design: Option<String>,
    /// On a host with no measured placement, do not calibrate one (a few seconds of two
    /// candidate designs before the first realtime run, saved for the next runs): run the
    /// built-in default. The environment variable NMPC_NO_CALIBRATION=1 does the same.
    #[arg(long)]
    pub no_calibrate: bool,
    /// No real-time setup at all: normal scheduling, no pinning, no mlock, no dma latency.
    #[arg(long)]
    pub no_rt: bool,
    /// Skip the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Do not record the run (`record.nmpcrec`, every message with its receive time, about
    /// 16 MB per second at 10 kHz; what `launch replay` reads).
    #[arg(long)]
    pub no_record: bool,
    /// Run id (names the iceoryx2 prefix); default: a unique one.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Show the live view (`launch top`) in the foreground while the run goes; the run's
    /// log goes to `<out>/launch.log`. `q` leaves the view, Ctrl-C stops the run.
    #[arg(long)]
    pub tui: bool,
    /// A fault plan: a shipped plan's name (`launch faults` lists them) or a TOML file. It
    /// replaces the scenario's own `[[fault]]` plan; every process gets it as
    /// `--faults <out>/faults.toml`. Lockstep runs take delay and corrupt faults only.
    #[arg(long, value_name = "NAME|FILE")]
    pub faults: Option<String>,
    /// Record the kernel's scheduling and interrupt events of the loop's CPUs during the run
    /// (a tracefs instance of the run's own; root) and write `stalls.json`: each burst of
    /// missed ticks with what held the loop's CPUs (its cause and culprits). Realtime runs
    /// with a record only. See docs/stalls.md.
    #[arg(long, conflicts_with = "no_record")]
    pub trace_stalls: bool,
    /// After a realtime run, cyclictest on the plant's CPU for this long, s: the timer floor
    /// the run's timing targets are judged against, in the same sitting (printed, and
    /// `targets` in report.json; docs/stalls.md). 0 skips it. Default 5, or the environment
    /// variable NMPC_FLOOR_S. Needs cyclictest (rt-tests).
    #[arg(long, value_name = "S", value_parser = parse_floor_s)]
    pub floor_s: Option<f64>,
}

/// The environment variable that sets `--floor-s`'s default.
pub const FLOOR_S_ENV: &str = "NMPC_FLOOR_S";

/// `--floor-s`, else [`FLOOR_S_ENV`], else 5 s; a bad value of the variable is an error.
fn floor_seconds(args: &RunArgs) -> Result<f64> {
    if let Some(s) = args.floor_s {
        return Ok(s);
    }
    match std::env::var(FLOOR_S_ENV) {
        Ok(v) => parse_floor_s(&v).map_err(|e| anyhow::anyhow!("{FLOOR_S_ENV}={e}")),
        Err(_) => Ok(5.0),
    }
}

/// `--floor-s`: a number of seconds from 0 to 600.
fn parse_floor_s(v: &str) -> Result<f64, String> {
    match v.trim().parse::<f64>() {
        Ok(s) if (0.0..=600.0).contains(&s) => Ok(s),
        _ => Err(format!("{v:?}: seconds from 0 to 600 (0 skips the floor)")),
    }
}

/// Runs the command: 0 when the bounds held, 1 when not (or the run failed), 2 on bad input
/// (or a run refused before it started), 3 on an I/O or infrastructure failure, 4 when the
/// run was not completely checked (status `unchecked` or `incomplete`).
pub fn run(args: &RunArgs, choose: crate::placement::Chooser) -> ExitCode {
    install_signal_handlers();
    let usage = |e: &dyn std::fmt::Display| {
        eprintln!("error: {e}");
        ExitCode::from(EXIT_USAGE)
    };
    let scenario = match load_scenario(&args.common) {
        Ok(s) => s,
        Err(e) => return usage(&e),
    };
    // Checked before anything runs; read again after the run.
    if let Err(e) = floor_seconds(args) {
        return usage(&e);
    }
    let calibrate = !args.no_calibrate && args.mode == TimingMode::Realtime;
    let (plan, source) = match choose(
        args.no_rt,
        args.rt_config.as_deref(),
        args.design.as_deref(),
        calibrate,
    ) {
        Ok(p) => p,
        Err(e) => return usage(&format!("{e:#}")),
    };
    if let Some(sig) = stop_signal() {
        return stopped_before_start(sig);
    }
    let faults = match crate::faults::resolve(args.faults.as_deref(), &scenario, args.mode) {
        Ok(f) => f,
        Err(e) => return usage(&e),
    };
    let run = match &args.run_id {
        Some(id) => match RunId::new(id) {
            Ok(r) => r,
            Err(e) => return usage(&format!("--run-id {id:?}: {e}")),
        },
        None => match RunId::unique("r") {
            Ok(r) => r,
            Err(e) => {
                eprintln!("error: making a run id: {e}");
                return ExitCode::from(nmpc_node::EXIT_IO);
            }
        },
    };
    if !faults.plan.faults.is_empty() {
        if let Err(e) = nmpc_node::limits::fault_run_records(
            scenario.ticks,
            scenario.h,
            nmpc_analysis::fault_report::TickRecord::BYTES,
        ) {
            return usage(&format!("refused before the start: {e}"));
        }
    }
    let claimed = match out_dir(&args.common, &scenario, args.mode.name(), run.as_str()) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    if let Err(e) = check_disk(&scenario, claimed.path()) {
        return usage(&format!("refused before the start: {e}"));
    }
    let dir = claimed.path().to_path_buf();
    if args.trace_stalls && args.mode != TimingMode::Realtime {
        return usage(&"--trace-stalls: stalls are traced in realtime mode only");
    }
    match supervise(args, &scenario, &plan, &source, faults, run, dir) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(code_of(&e))
        }
    }
}

fn supervise(
    args: &RunArgs,
    scenario: &nmpc_core::Scenario,
    plan: &RtPlan,
    source: &crate::placement::Source,
    faults: RunFaults,
    run: RunId,
    dir: PathBuf,
) -> Result<u8> {
    info!("placement: {source}");
    crate::placement::write_used(&dir, plan, source)?;
    let faults_file = crate::faults::write_plan(&dir, faults.text.as_deref())
        .with_context(|| format!("writing {}", dir.join(crate::faults::PLAN_FILE).display()))?;
    let spec = LaunchSpec {
        scenario: args.common.scenario.clone(),
        urdf: args.common.urdf.clone(),
        duration: args.common.duration,
        mode: args.mode,
        plan: plan.clone(),
        dir,
        run,
        no_plots: args.no_plots,
        monitor_extra: if args.no_record {
            vec!["--no-record".into()]
        } else {
            Vec::new()
        },
        plant_extra: Vec::new(),
        faults: faults.plan,
        faults_file,
        kind: "run",
        quiet_stdout: false,
        chaos: Vec::new(),
    };
    if !spec.faults.faults.is_empty() {
        let f = &spec.faults;
        let desc = if f.description.is_empty() {
            String::new()
        } else {
            format!(": {}", f.description)
        };
        info!(
            "fault plan {} ({}, {} fault(s)){desc}",
            f.name,
            f.source,
            f.faults.len()
        );
    }
    let mut tui = match args.tui {
        true => Some(crate::tui::Tui::prepare(&spec.dir)?),
        false => None,
    };
    let mut tracing = match args.trace_stalls {
        true => Some(
            crate::stalls::TraceSession::start(
                &spec.run,
                &plan.loop_cpus(),
                scenario.ticks as f64 * scenario.h,
            )
            .context("setting up --trace-stalls")?,
        ),
        false => None,
    };
    info!(scenario = %scenario.file.name, ticks = scenario.ticks, "starting the loop");
    let steal0 = nmpc_soak::procstat::steal_s().unwrap_or(0.0);
    let outcome = launch_loop(&spec, &mut |_| {
        if let Some(t) = tui.as_mut() {
            t.start_once(&spec.run);
        }
    });
    if let Some(t) = tracing.as_mut() {
        t.stop();
    }
    if let Some(t) = tui {
        t.finish();
    }
    let outcome = outcome?;
    let steal_s = (nmpc_soak::procstat::steal_s().unwrap_or(steal0) - steal0).max(0.0);
    print_summary(&spec.dir, source);
    let floor_s = floor_seconds(args).unwrap_or(0.0);
    if spec.mode == TimingMode::Realtime && floor_s > 0.0 {
        let steal = crate::targets::steal_per_million(steal_s, outcome.wall.as_secs_f64());
        if let Err(e) = crate::targets::judge_run(&spec.dir, floor_s, steal) {
            warn!("the timing targets: {e:#}");
        }
    }
    if let Some(mut t) = tracing.take() {
        let stalls = t.read().and_then(|read| {
            drop(t);
            crate::stalls::write_report(&spec.dir, &spec.run, &read, plan.budget_us * 1000)
        });
        match stalls {
            Ok(r) => nmpc_node::outln!("{}", crate::stalls::summary_line(&r)),
            Err(e) => {
                error!("the stall report: {e:#}");
                return Ok(outcome.code.max(nmpc_node::EXIT_IO));
            }
        }
    }
    Ok(outcome.code)
}

/// The run's last lines: its misses per million and the placement it used (from the
/// monitor's report, when there is one).
fn print_summary(dir: &Path, source: &crate::placement::Source) {
    let report = std::fs::read_to_string(dir.join("report.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    if let Some(r) = report {
        let ticks = r["ticks_recorded"].as_u64().unwrap_or(0);
        let misses = r["timing"]["deadline_misses"].as_u64().unwrap_or(0);
        let per_million = if ticks > 0 {
            misses as f64 * 1e6 / ticks as f64
        } else {
            f64::NAN
        };
        nmpc_node::outln!(
            "misses   {misses} of {ticks} ticks = {per_million:.0} per million (status {})",
            r["status"].as_str().unwrap_or("?")
        );
    }
    nmpc_node::outln!("placement {source}");
}
