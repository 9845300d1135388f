//! `launch`: the project's front door.
//!
//! - `launch scenarios`: the built-in scenarios.
//! - `launch simulate`: the whole algorithm in one process, no IPC (the reference).
//! - `launch run`: the four processes over iceoryx2 (the default when no command is given),
//!   optionally with a fault plan (`--faults NAME|FILE`).
//! - `launch faults`: the shipped fault plans.
//! - `launch replay DIR`: re-executes a recorded run through the tasks, compares bit for bit.
//! - `launch export RUN --mcap|--trace`: the record as MCAP (Foxglove) or a Perfetto timeline.
//! - `launch clean`: removes what dead runs left in shared memory.
//! - `launch inject`: a fault ordered by hand into a live run.
//! - `launch model FILE`: an arm's kinematic tree from its URDF, and its dynamics at states.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod args;
mod bench;
mod calibrate;
mod chaos;
mod clean;
mod engine;
mod export;
mod faults;
mod hygiene;
mod inject;
mod model;
mod output;
mod placement;
mod replay;
mod report_file;
mod run;
mod runs;
mod simulate;
mod soak;
mod stalls;
mod supervise;
mod targets;
mod top;
mod tui;
mod whatif;

/// Exit code for bad arguments or a bad scenario file.
use args::ScenarioArgs;

#[derive(Parser, Debug)]
#[command(
    name = "launch",
    version,
    about = "Robust NMPC for a two-link arm (Merabet & Gu 2009)"
)]
struct Cli {
    /// What to do (default: `run`, the default scenario in realtime mode).
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the built-in scenarios.
    Scenarios,
    /// List the shipped fault plans (for `launch run --faults NAME`).
    Faults,
    /// Run a scenario in one process with no IPC: the reference the other modes are held to.
    Simulate(SimulateArgs),
    /// Run a scenario as four processes over iceoryx2 (plant, observer, controller, monitor).
    Run(run::RunArgs),
    /// Run the loop for hours with per-interval latency logs and growth verdicts.
    Soak(soak::SoakArgs),
    /// The characterization matrix: the loop under each placement and scheduling.
    Bench(bench::BenchArgs),
    /// Re-execute a recorded run (`DIR/record.nmpcrec`) through the loop's tasks and compare
    /// every output with the record bit for bit; `--scenario` asks what a changed scenario
    /// would have done under the recorded timing.
    Replay(replay::ReplayArgs),
    /// Export a run's record after the run: `--mcap` as MCAP for Foxglove (a channel per
    /// topic, JSON schemas with units), `--trace` as a Chrome trace-event timeline (Perfetto,
    /// chrome://tracing) of each tick's stages around the worst burst of misses.
    Export(export::ExportArgs),
    /// A live view of a running run (from any directory; `--once` prints one status): progress,
    /// latency percentiles and history, misses, errors against their bounds, faults, processes.
    Top(top::TopArgs),
    /// Order a fault by hand into a live run (`[RUN] kill|stop|delay|drop|corrupt TARGET`):
    /// through the same paths as a planned one, in the report's `faults` as `"source": "hand"`.
    Inject(inject::InjectArgs),
    /// An arm's kinematic tree from its URDF (joints in order, type, axis, limits, parent,
    /// masses), `--json` as JSON; `--eval STATES.csv --json` its dynamics at each state (M,
    /// RNEA, gravity, Coriolis, forward dynamics).
    Model(model::ModelArgs),
    /// Remove what dead runs left in /dev/shm and /tmp/iceoryx2 (every run, soak and bench
    /// does it at its start too); `--dry-run` only lists.
    Clean(clean::CleanArgs),
}

#[derive(clap::Args, Debug)]
struct SimulateArgs {
    #[command(flatten)]
    common: ScenarioArgs,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
    /// A fault plan (a shipped plan's name, see `launch faults`, or a TOML file) run through
    /// the loop's tasks on a modelled clock; it replaces the scenario's own `[[fault]]` plan.
    #[arg(long, value_name = "NAME|FILE")]
    faults: Option<String>,
}

/// Whether stdout was closed when the process started; set before `main` (see
/// [`nmpc_node::outputs::note_stdout_closed_at_start`]).
static STDOUT_CLOSED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn check_stdout_before_the_runtime() {
    if nmpc_node::outputs::stdout_closed_now() {
        STDOUT_CLOSED.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

#[used]
#[unsafe(link_section = ".init_array")]
static CHECK_STDOUT: extern "C" fn() = check_stdout_before_the_runtime;

fn main() -> ExitCode {
    if STDOUT_CLOSED.load(std::sync::atomic::Ordering::Relaxed) {
        nmpc_node::outputs::note_stdout_closed_at_start();
    }
    nmpc_node::init_logging();
    let cli = Cli::parse();
    let command = cli
        .command
        .unwrap_or_else(|| match Cli::parse_from(["launch", "run"]).command {
            Some(c) => c,
            None => unreachable!("`launch run` parses to the run command"),
        });
    let code = match command {
        Command::Scenarios => {
            let arms = nmpc_urdf::scenarios::builtins();
            let width = nmpc_core::scenario::BUILTIN
                .iter()
                .map(|(n, _)| *n)
                .chain(arms.iter().map(|(n, _)| *n))
                .map(str::len)
                .max()
                .unwrap_or(0);
            for (name, text) in nmpc_core::scenario::BUILTIN {
                let desc = nmpc_core::Scenario::from_toml(text, name)
                    .map(|s| s.file.description)
                    .unwrap_or_else(|e| format!("(invalid: {e})"));
                let mark = if *name == nmpc_core::DEFAULT_SCENARIO {
                    " (default)"
                } else {
                    ""
                };
                nmpc_node::outln!("{name:<width$} {desc}{mark}");
            }
            for (name, desc) in arms {
                nmpc_node::outln!("{name:<width$} {desc}");
            }
            ExitCode::SUCCESS
        }
        Command::Faults => {
            let scenario = nmpc_core::Scenario::load(nmpc_core::DEFAULT_SCENARIO);
            for (name, text) in faults::SHIPPED {
                let desc = scenario
                    .as_ref()
                    .map_err(|e| e.to_string())
                    .and_then(|s| {
                        nmpc_core::faults::FaultPlan::from_toml(
                            text,
                            &format!("faults:{name}"),
                            name,
                            s.h,
                            s.ticks as f64 * s.h,
                        )
                        .map_err(|e| e.to_string())
                    })
                    .map(|p| p.description)
                    .unwrap_or_else(|e| format!("(invalid: {e})"));
                nmpc_node::outln!("{name:<20} {desc}");
            }
            ExitCode::SUCCESS
        }
        Command::Simulate(args) => {
            simulate::run(&args.common, !args.no_plots, args.faults.as_deref())
        }
        Command::Run(args) => run::run(&args, calibrate::choose),
        Command::Soak(args) => soak::run(&args, calibrate::choose),
        Command::Bench(args) => bench::run(&args),
        Command::Replay(args) => replay::run(&args),
        Command::Export(args) => export::run(&args),
        Command::Clean(args) => clean::run(&args),
        Command::Top(args) => top::run(&args),
        Command::Inject(args) => inject::run(&args),
        Command::Model(args) => model::run(&args),
    };
    if nmpc_node::outputs::stdout_failed() {
        // A closed pipe is fine (`launch faults | head`); a full disk or /dev/full is not.
        eprintln!("error: writing to stdout failed (closed, a full disk or device?): the printed summary is incomplete");
        return ExitCode::from(nmpc_node::EXIT_IO);
    }
    code
}
