//! The monitor process: subscribes to every topic of the run, polls them with a plain sleep
//! (normal scheduling, no wake-ups: it is never in the loop), and writes the run's outputs.
//!
//! 1. Waits for `Control::start` (t0, period, N, mode; `control` keeps a history, so a start
//!    sent before the monitor subscribed still arrives). The loop topics are not read before
//!    it: their samples wait in the 8192-deep buffers.
//! 2. Every `--poll-us`: drains control, measurement, estimate, command, truth (in the loop's
//!    causal order), feeding the sequence accounts, the [`Assembler`] (rows -> CSV,
//!    [`Assessor`], plot rows) and the [`Timing`] histograms.
//! 3. On the plant's stop (or abort), drains until every expected sample has arrived or
//!    `--drain-ms` passed. On SIGINT/SIGTERM (iceoryx2 captures them; [`Node::wait`] reports
//!    `TerminationRequest`), waits the same drain time for the plant's stop, then ends the run
//!    as `terminated`; a second signal ends it at once.
//! 4. Writes `trajectory.csv` (streamed), `report.json`, one `.hgrm` per histogram,
//!    `latency.png` and the run figures, prints the summary and the timing table.
//!
//! A plant that dies sends no stop: once truths have arrived, when nothing arrives for
//! [`PLANT_GONE_QUIET_MS`] and the truth publisher is gone (or the plant's node is dead),
//! the run ends as `plant_gone`.
//!
//! Faults (the run's plan, `--faults FILE` or the scenario's own; a bad plan exits 2 before
//! subscribing): the monitor keeps one [`TickRecord`](nmpc_analysis::fault_report::TickRecord)
//! per tick, reads the launcher's `supervisor.jsonl` at the end, and adds the `faults`
//! section ([`FaultsReport`]), the fault table, the fault windows in the figures and
//! `faults.png`; the exit code is then [`fault_exit_code`]'s.
//!
//! A restarted monitor (`--restarted`) subscribes mid-run. It subscribes to measurement
//! last, so every sample of a tick whose measurement it received reaches it; it reads the
//! loop topics only from the first measurement `k0` it gets, and reports `[0, k0)` as
//! missed while it was down (`run.missed_ticks`), neither lost nor a failure.
//!
//! Soak mode (`--soak-interval-s S`, for runs of hours): bounded memory. No
//! `trajectory.csv`, no rows kept, no run figures; rows still feed the [`Assessor`] and the
//! whole-run histograms are kept as always (`report.json`, `.hgrm`, `latency.png`). Every
//! interval of S s of sample time is written when complete to `latency.hlog` and
//! `intervals.jsonl` ([`crate::soak`]), so a killed soak leaves both readable.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use nmpc_analysis::fault_report::RunSpan;
use nmpc_core::faults::FaultPlan;
use nmpc_core::report::RunReport;
use nmpc_core::Scenario;
use nmpc_msgs::iceoryx2::node::{Node, NodeWaitFailure};
use nmpc_msgs::{create_node, Control, NodeLiveness, RunId, Subscriber, Svc, TimingMode, Truth};
use nmpc_node::outputs::Trajectory;
use nmpc_node::{outputs, NodeArgs, EXIT_IO, EXIT_UNCHECKED, EXIT_USAGE};
use nmpc_plot::PlotRows;
use nmpc_rt::now_ns;
use tracing::{error, info, warn};

use crate::hgrm;
use crate::live::{Live, Snapshot};
use crate::record::{RecordSummary, RunRecord};
use crate::report::{exit_code, fault_exit_code, samples_section, timing_table, RunEnd, RunInfo};
use crate::session::{
    drain_all, ControlState, MonitorRows, Session, SessionArgs, Subs, TOPIC_NAMES,
};
use crate::soak::{Grid, Soak};
use crate::timing::Timing;
use nmpc_analysis::faults::{plot_faults, FaultsReport, SoakFaultsReport, SupervisorLog};
use nmpc_analysis::hist::Hist;
use nmpc_msgs::status::RunPhase;

/// The monitor's command line: the shared [`NodeArgs`] plus its own options.
#[derive(Parser, Debug, Clone)]
#[command(
    name = "monitor",
    version,
    about = "Listens to every topic of a run (never in the loop): trajectory, assessment, latency histograms",
    long_about = "Listens to every topic of a run (never in the loop): trajectory, assessment, latency histograms.\n\n\
Writes into --out: trajectory.csv, report.json, one .hgrm per latency histogram, latency.png \
and the run figures.\n\n\
Soak mode (--soak-interval-s S), for runs of hours in bounded memory: no trajectory.csv, no \
run figures; report.json, the .hgrm files and latency.png as usual, plus, written as soon as \
each interval of S s of sample time is complete (and fdatasync'ed, so a killed soak leaves \
them readable up to the last complete interval): latency.hlog (an HdrHistogram interval log, \
tags loop_latency, hop_measurement_observer, hop_estimate_controller, hop_command_plant, \
wake_lateness, values in ns) and intervals.jsonl (one JSON object per interval: ticks, lost, \
misses, holds, loop latency and wake lateness percentiles in us, tracking and observer error \
maxima, bounds_ok).\n\n\
With a fault plan (--faults FILE, or the scenario's own [[fault]] tables): report.json gets a \
`faults` section (per fault: injection, detection, end, recovery, worst errors, misses, \
safe-state ticks, lost samples; run level: unexplained gaps, bounds outside the faults, \
non-finite torques), a fault table is printed, the figures shade the fault windows and \
faults.png traces the loop latency and the errors per tick; the exit code is 0 only when \
every fault recovered and the run was clean outside them. The launcher's supervisor.jsonl \
in --out is read at the end.\n\n\
--restarted: the monitor replaces one that died; it reports the ticks it missed \
(run.missed_ticks), neither lost nor a failure. A plant that vanishes without a stop ends \
the run as plant_gone."
)]
pub struct Cli {
    /// The arguments every process of the run takes.
    #[command(flatten)]
    pub node: NodeArgs,
    /// Directory for the run's outputs (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Poll interval, us: the sleep between two drains of every subscriber.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub poll_us: u64,
    /// The plant's budget (plant-proc --budget-us), us: a missed tick's loop latency is
    /// recorded as at least this.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub budget_us: u64,
    /// Skip the PNG figures.
    #[arg(long)]
    pub no_plots: bool,
    /// Do not write the run record (`record.nmpcrec`: every message received, for `launch
    /// replay`), nor, in soak mode, the flight recorder's dumps.
    #[arg(long)]
    pub no_record: bool,
    /// Soak mode: the flight recorder keeps the last S seconds of messages (about 16 MB per
    /// second at 10 kHz, in memory) and writes them out as `flight-NN-REASON.nmpcrec` when an
    /// interval breaks the bounds (the first 8 times) and at the end of the run (0: none).
    #[arg(long, value_name = "S", default_value_t = 5.0, value_parser = nmpc_node::parse_flight_recorder_s)]
    pub flight_recorder_s: f64,
    /// How long to wait for the plant's start, ms (0: for ever). Then the run ends as
    /// `no_start`.
    #[arg(long, default_value_t = 60_000)]
    pub start_timeout_ms: u64,
    /// After the start, end the run as `stalled` when no sample arrives for this long, ms
    /// (at least twice the plant's watchdog plus 1 s; 0: never).
    #[arg(long, default_value_t = 10_000)]
    pub stall_timeout_ms: u64,
    /// After the stop (or a termination signal), how long to wait for samples still in
    /// flight, ms.
    #[arg(long, default_value_t = 500)]
    pub drain_ms: u64,
    /// Soak mode: write latency.hlog and intervals.jsonl every S s of sample time (at least
    /// the scenario's period), keep memory bounded (no trajectory.csv, no run figures).
    #[arg(long, value_name = "S", value_parser = parse_interval_s)]
    pub soak_interval_s: Option<f64>,
}

/// `--soak-interval-s`: a finite number of seconds > 0 (at most ~584 years, in ns a u64).
fn parse_interval_s(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if v.is_finite() && v > 0.0 && v * 1e9 < u64::MAX as f64 {
        Ok(v)
    } else {
        Err("must be a number of seconds greater than 0".into())
    }
}

impl Cli {
    /// The soak interval in ns (rounded), in soak mode.
    pub fn soak_interval_ns(&self) -> Option<u64> {
        self.soak_interval_s.map(|s| (s * 1e9).round() as u64)
    }
}

/// The scenario's period, ns.
fn period_ns(scenario: &Scenario) -> u64 {
    (scenario.h * 1e9).round() as u64
}

/// Parses the command line and runs the monitor; returns the process exit code: 0 (bounds
/// held, run complete), 1 (violated, diverged or aborted), 2 (bad arguments or scenario, a
/// soak interval shorter than the period, an output directory that cannot be written, or a
/// fault plan whose per-tick records would not fit), 3 (an output that could not be
/// written, or another runtime failure), 4 (not completely checked: ticks without a row, or
/// no tick in the bounds window).
pub fn main_with_args() -> u8 {
    nmpc_msgs::capture_termination_signals();
    // SAFETY: getppid has no failure mode.
    PARENT.store(
        unsafe { libc::getppid() },
        std::sync::atomic::Ordering::Relaxed,
    );
    let cli = Cli::parse();
    nmpc_node::init_logging();
    let scenario = nmpc_node::scenario_or_exit(&cli.node, "monitor");
    let plan = match cli.node.fault_plan(&scenario) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("monitor: error: {e}");
            return EXIT_USAGE;
        }
    };
    if let Some(s_ns) = cli.soak_interval_ns() {
        if Grid::new(period_ns(&scenario), s_ns, scenario.ticks).is_none() {
            eprintln!(
                "monitor: error: --soak-interval-s {} is shorter than the scenario's period ({} s)",
                cli.soak_interval_s.unwrap_or_default(),
                scenario.h
            );
            return EXIT_USAGE;
        }
    }
    if !plan.faults.is_empty() && cli.soak_interval_s.is_none() {
        if let Err(e) = nmpc_node::limits::fault_run_records(
            scenario.ticks,
            scenario.h,
            nmpc_analysis::fault_report::TickRecord::BYTES,
        ) {
            eprintln!("monitor: error: refused before the start: {e}");
            return EXIT_USAGE;
        }
    }
    let run = match cli.node.run_id() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("monitor: error: {e:#}");
            return EXIT_USAGE;
        }
    };
    if let Err(e) = outputs::create_writable_dir(&cli.out, nmpc_fs::Share::Private) {
        eprintln!("monitor: error: output directory: {e}");
        return if e.is_infrastructure() {
            EXIT_IO
        } else {
            EXIT_USAGE
        };
    }
    // No report of an earlier run may stand beside this run's trajectory.
    for p in [
        cli.out.join(outputs::REPORT),
        outputs::partial_of(&cli.out.join(outputs::REPORT)),
    ] {
        match std::fs::remove_file(&p) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                eprintln!("monitor: error: removing {}: {e}", p.display());
                return EXIT_USAGE;
            }
        }
    }
    let code = match run_monitor(&cli, &scenario, &plan, &run) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("monitor: error: {e:#}");
            EXIT_IO
        }
    };
    if outputs::stdout_failed() {
        eprintln!("monitor: error: writing the summary to stdout failed");
        return EXIT_IO;
    }
    code
}

/// The monitor's parent at its start: the launcher, when it was started by one.
static PARENT: std::sync::atomic::AtomicI32 = std::sync::atomic::AtomicI32::new(0);

/// True when the process that started the monitor is gone (a launcher killed by SIGKILL: the
/// parent-death signal ended the run, and the monitor was adopted by another process). Then
/// nobody knows how the run ended: the monitor keeps its record and writes no report.
fn launcher_gone() -> bool {
    // SAFETY: getppid has no failure mode.
    unsafe { libc::getppid() != PARENT.load(std::sync::atomic::Ordering::Relaxed) }
}

/// The end of a run whose launcher died: the record and the trajectory are left as they
/// are (whole entries and rows, under their own and their temporary names), and no report
/// claims anything.
fn cut_short(cli: &Cli, completed: u64) -> u8 {
    warn!(
        ticks = completed,
        "the launcher is gone: the run was cut short after {completed} ticks; no report is written (nobody knows how the run ended); {} holds what was received (a record without its end: `launch replay` says cut short)",
        cli.out.join(nmpc_msgs::record::RECORD_FILE).display()
    );
    EXIT_UNCHECKED
}

/// What the session takes of the command line.
fn session_args(cli: &Cli) -> SessionArgs<'_> {
    SessionArgs {
        out: &cli.out,
        restarted: cli.node.restarted,
        budget_ns: cli.budget_us * 1000,
    }
}

/// Sleeps one poll interval; `true` when a termination signal was reported.
fn sleep(node: &Node<Svc>, poll: Duration) -> bool {
    match node.wait(poll) {
        Ok(()) => false,
        Err(NodeWaitFailure::TerminationRequest) => true,
        // Some signal cut the sleep short; if it was SIGINT/SIGTERM the next call says so.
        Err(NodeWaitFailure::Interrupt) => false,
    }
}

fn mode_name(start: Option<&Control>, cli: &Cli) -> &'static str {
    match start.map(Control::mode) {
        Some(Ok(TimingMode::Realtime)) => "realtime",
        Some(Ok(TimingMode::Lockstep)) => "lockstep",
        _ => cli.node.mode.name(),
    }
}

/// How long a restarted monitor waits for the control history's start before it derives
/// the start from a truth of the running loop, ms.
pub const RESTARTED_START_WAIT_MS: u64 = 100;

/// The start of a running loop as truth `t` tells it: tick `k` was due at
/// `wake_ns - wake_lateness_ns`, so `t0 = that - k h`; the period, tick count and mode are
/// the scenario's and the command line's.
fn start_from_truth(t: &Truth, scenario: &Scenario, cli: &Cli) -> Control {
    let t0 = t
        .wake_ns
        .saturating_sub(t.wake_lateness_ns)
        .saturating_sub(t.header.sample_time_ns);
    Control::start(0, cli.node.mode, t0, period_ns(scenario), scenario.ticks)
}

/// After the first truth: how long without any sample before the monitor checks whether
/// the plant vanished, ms.
pub const PLANT_GONE_QUIET_MS: u64 = 200;

/// How often the monitor checks, while the run is quiet, whether the plant vanished, ms.
const PLANT_GONE_CHECK_MS: u64 = 100;

/// True when the plant is gone: its truth publisher vanished (it was dropped, or the
/// launcher cleaned up its dead node), or iceoryx2 lists every node named `plant` as dead.
fn plant_vanished(truth: &Subscriber<Truth>, run: &RunId) -> bool {
    if truth.publisher_count() == 0 {
        return true;
    }
    match nmpc_msgs::list_nodes(run) {
        Ok(nodes) => {
            let mut plants = nodes
                .iter()
                .filter(|n| n.name.as_deref() == Some("plant"))
                .peekable();
            plants.peek().is_some() && plants.all(|n| n.liveness == NodeLiveness::Dead)
        }
        Err(_) => false,
    }
}

fn run_monitor(cli: &Cli, scenario: &Scenario, plan: &FaultPlan, run: &RunId) -> Result<u8> {
    let _rt = cli.node.apply_rt("monitor");
    // A stop during the set-up is seen by the first poll, not as a failed set-up.
    let setting_up = nmpc_msgs::DeferTermination::now();
    let node = create_node(run, "monitor").context("creating the monitor's node")?;
    let subs = Subs::create(&node, run)?;
    drop(setting_up);
    let mut termination_requested = sleep(&node, Duration::ZERO);
    let mut rec =
        if cli.no_record || (cli.soak_interval_s.is_some() && cli.flight_recorder_s == 0.0) {
            RunRecord::off()
        } else if cli.soak_interval_s.is_some() {
            RunRecord::flight(&cli.out, run, scenario, cli.flight_recorder_s, now_ns())?
        } else {
            RunRecord::create(
                &cli.out,
                run,
                scenario,
                cli.node.faults.as_deref(),
                cli.node.restarted,
                now_ns(),
            )?
        };
    let poll = Duration::from_micros(cli.poll_us);
    let mut live_bounds = scenario.bounds;
    if cli.soak_interval_s.is_some() {
        // A soak checks its bounds to its end, not to the scenario's.
        live_bounds.window_end_s = f64::INFINITY;
    }
    let mut live = Live::new(&node, run, live_bounds, plan.faults.len(), &cli.out);
    info!(run = run.as_str(), out = %cli.out.display(), "monitor ready, waiting for the start");

    // 1. The start.
    let mut ctl = ControlState::default();
    let waiting_since = now_ns();
    // A restarted monitor that derives its start from truth k sees the ticks after k only.
    let mut first_floor = 0;
    let no_start_end = loop {
        subs.control.drain(|c| {
            rec.control(c, now_ns());
            ctl.on_control(c)
        })?;
        if ctl.start.is_some() {
            break None;
        }
        if let Some((end, _)) = ctl.end {
            break Some(end);
        }
        if termination_requested {
            break Some(RunEnd::Terminated);
        }
        if cli.node.restarted && now_ns() - waiting_since > RESTARTED_START_WAIT_MS * 1_000_000 {
            // iceoryx2 hands a late subscriber the control history only when the publisher
            // next updates its connections (the plant's next control message: the stop). A
            // running loop says when tick k was due: the start is derived from its truth.
            if let Some(t) = subs.truth.try_recv()? {
                rec.truth(&t, now_ns());
                warn!(
                    tick = t.header.seq,
                    "restarted monitor: no start from the control history yet; derived from the truth of tick {}",
                    t.header.seq
                );
                ctl.start = Some(start_from_truth(&t, scenario, cli));
                ctl.start_derived = true;
                first_floor = t.header.seq + 1;
                break None;
            }
        }
        if cli.start_timeout_ms > 0 && now_ns() - waiting_since > cli.start_timeout_ms * 1_000_000 {
            warn!(timeout_ms = cli.start_timeout_ms, "no start from the plant");
            break Some(RunEnd::NoStart);
        }
        live.maybe_publish(
            now_ns(),
            &Snapshot {
                phase: RunPhase::Waiting,
                timing: None,
                misses: 0,
                lost: 0,
            },
        );
        termination_requested = sleep(&node, poll);
    };
    if let Some(end) = no_start_end {
        return without_start(cli, scenario, plan, run, &ctl, end, termination_requested);
    }
    let start = ctl.start.expect("the loop ends with a start");
    check_start(&start, scenario, cli);
    info!(
        t0_ns = start.t0_ns,
        period_ns = start.period_ns,
        n_ticks = start.n_ticks,
        mode = mode_name(Some(&start), cli),
        "run started"
    );

    // 2. The run.
    let soak = match cli.soak_interval_ns() {
        Some(s_ns) => Some(create_soak(
            cli,
            scenario,
            s_ns,
            start.n_ticks,
            start.t0_ns,
        )?),
        None => None,
    };
    let (csv_path, csv) = if soak.is_some() {
        (cli.out.join(outputs::TRAJECTORY), None)
    } else {
        let w = Trajectory::create(&cli.out, scenario.joints())?;
        (w.path().to_path_buf(), Some(w))
    };
    let keep_rows = !cli.no_plots && soak.is_none();
    let sink = MonitorRows {
        csv,
        csv_path,
        io_error: None,
        // A soak checks the bounds to its own end (the scenario's window ends with the
        // scenario's duration, which the soak outlasts), as its intervals do.
        assessor: scenario.assessor(if soak.is_some() {
            nmpc_core::scenario::Bounds {
                window_end_s: f64::INFINITY,
                ..scenario.bounds
            }
        } else {
            scenario.bounds
        }),
        // Preallocated, bounded (the scenario's count bounds a corrupt start's).
        rows: PlotRows::for_joints(
            start.n_ticks.min(scenario.ticks),
            scenario.joints(),
            keep_rows,
        ),
    };
    let mut session = Session::new(scenario, plan, &start, session_args(cli), sink, soak, live);
    session.first_floor = first_floor;
    let drain_ns = cli.drain_ms * 1_000_000;
    let stall_ns = if cli.stall_timeout_ms == 0 {
        u64::MAX
    } else {
        (cli.stall_timeout_ms * 1_000_000).max(2 * start.watchdog_ns + 1_000_000_000)
    };
    let mut drain_deadline: Option<u64> = termination_requested.then(|| now_ns() + drain_ns);
    let mut ended_at_ns = None;
    let mut next_gone_check = 0u64;
    let mut out_of_bounds = 0;
    // A broken bound's flight record is written a little after the break, so that it holds
    // the seconds before it and the first of the loop's way back.
    let mut bounds_dump_at: Option<u64> = None;
    let end = loop {
        drain_all(&subs, &mut session, &mut ctl, &mut rec)?;
        session.analyse_hand_faults(false, 0);
        session.publish_live(if ctl.end.is_some() {
            RunPhase::Ending
        } else {
            RunPhase::Running
        });
        if let Some(n) = session.soak.as_ref().map(Soak::out_of_bounds) {
            if n > out_of_bounds {
                out_of_bounds = n;
                bounds_dump_at.get_or_insert(now_ns() + rec.flight_post_ns());
            }
        }
        if bounds_dump_at.is_some_and(|at| now_ns() >= at) {
            bounds_dump_at = None;
            rec.dump("bounds", false, now_ns());
        }
        let now = now_ns();
        if let Some((end, n)) = ctl.end {
            ended_at_ns.get_or_insert(now);
            let deadline = *drain_deadline.get_or_insert(now + drain_ns);
            if session.has_all(session.completed(n)) || now >= deadline {
                break end;
            }
        } else if let Some(deadline) = drain_deadline {
            if now >= deadline {
                if session.truths_seen() && plant_vanished(&subs.truth, run) {
                    warn!("terminated, and the plant vanished without a stop");
                    break RunEnd::PlantGone;
                }
                warn!("terminated, and no stop from the plant within the drain time");
                break RunEnd::Terminated;
            }
        } else {
            let quiet = now.saturating_sub(session.last_sample_ns);
            if quiet > PLANT_GONE_QUIET_MS * 1_000_000
                && now >= next_gone_check
                && session.truths_seen()
            {
                next_gone_check = now + PLANT_GONE_CHECK_MS * 1_000_000;
                if plant_vanished(&subs.truth, run) {
                    warn!(
                        quiet_ms = quiet / 1_000_000,
                        "the plant vanished without a stop: ending the run"
                    );
                    break RunEnd::PlantGone;
                }
            }
            if quiet > stall_ns {
                warn!(
                    stall_ms = stall_ns / 1_000_000,
                    "no sample for the stall timeout: ending the run"
                );
                break RunEnd::Stalled;
            }
        }
        if sleep(&node, poll) {
            if termination_requested {
                // A second signal: stop waiting.
                drain_all(&subs, &mut session, &mut ctl, &mut rec)?;
                break ctl.end.map_or(RunEnd::Terminated, |(e, _)| e);
            }
            termination_requested = true;
            info!("termination requested: draining, then writing the outputs");
            let t = now_ns();
            drain_deadline = Some(drain_deadline.map_or(t + drain_ns, |d| d.min(t + drain_ns)));
        }
    };
    let ended_at_ns = ended_at_ns.unwrap_or_else(now_ns);
    let announced = ctl.end.map_or(0, |(_, n)| n);
    let completed = session.completed(announced);
    if launcher_gone() {
        return Ok(cut_short(cli, completed));
    }
    if matches!(ctl.end, Some((RunEnd::Stop, n)) if n != completed) {
        warn!(
            stop_n_ticks = announced,
            truths = completed,
            "the plant's stop count disagrees with the truths received"
        );
    }
    session.finish(completed);
    session.analyse_hand_faults(true, completed);
    session.sink.finish()?;
    let log = SupervisorLog::read(&cli.out);
    let supervisor_lines = std::fs::read_to_string(cli.out.join(nmpc_core::faults::SUPERVISOR_LOG))
        .unwrap_or_default();
    let record = rec.finish(&supervisor_lines, end.name(), now_ns());
    if let Some(RecordSummary { error: Some(e), .. }) = &record {
        warn!("the run record is incomplete: {e}");
    }
    // A plant whose death the launcher logged, without its stop, is gone whatever the
    // monitor saw of its ports.
    let end = match end {
        RunEnd::Terminated | RunEnd::Stalled if log.plant_exit().is_some() => RunEnd::PlantGone,
        e => e,
    };
    let wall_s = ended_at_ns.saturating_sub(start.t0_ns) as f64 / 1e9;
    let planned = start.n_ticks;
    let info = RunInfo {
        ticks_never_run: planned.saturating_sub(completed),
        stopped: RunInfo::stopped_text(completed, planned, end, log.stop_signal()),
        stop_requested: RunInfo::stop_was_requested(end, log.stop_signal()),
        id: run.as_str().to_string(),
        t0_ns: Some(start.t0_ns),
        period_ns: Some(start.period_ns),
        n_ticks_planned: Some(start.n_ticks),
        n_ticks_completed: completed,
        end,
        aborted: end.is_abort(),
        termination_requested,
        poll_us: cli.poll_us,
        monitor_restarted: cli.node.restarted,
        missed_ticks: session.missed_ticks(completed),
        start_derived: ctl.start_derived,
    };
    write_outputs(
        cli,
        scenario,
        &session,
        &ctl,
        Ending {
            info,
            mode: mode_name(Some(&start), cli),
            wall_s,
            log,
            record,
        },
    )
}

/// How the run ended, for [`write_outputs`].
struct Ending<'a> {
    info: RunInfo,
    mode: &'a str,
    wall_s: f64,
    /// The launcher's supervision log, read at the end.
    log: SupervisorLog,
    /// What the run record holds (`None`: not recorded).
    record: Option<RecordSummary>,
}

/// Soak mode's files and intervals for `n_ticks` ticks from `t0_ns` (CLOCK_MONOTONIC), by
/// the scenario's period (the sample time of the rows).
fn create_soak(
    cli: &Cli,
    scenario: &Scenario,
    interval_ns: u64,
    n_ticks: u64,
    t0_ns: u64,
) -> Result<Soak> {
    let grid = Grid::new(period_ns(scenario), interval_ns, n_ticks)
        .context("the soak interval is shorter than the period")?
        .with_joints(scenario.joints());
    // A soak checks the bounds from the window's start to its own end: the scenario's window
    // ends with the scenario's own duration, which the soak outlasts.
    let mut bounds = scenario.bounds;
    bounds.window_end_s = f64::INFINITY;
    let soak = Soak::create(
        &cli.out,
        grid,
        bounds,
        crate::soak::wall_time_of(t0_ns),
        cli.node.restarted,
    )?;
    info!(
        interval_s = interval_ns as f64 / 1e9,
        "soak mode: latency.hlog and intervals.jsonl per interval, no trajectory.csv"
    );
    Ok(soak)
}

/// Warns when the plant's start disagrees with the scenario the monitor loaded.
fn check_start(start: &Control, scenario: &Scenario, cli: &Cli) {
    let h_ns = (scenario.h * 1e9).round() as u64;
    if start.period_ns != h_ns {
        warn!(
            plant_ns = start.period_ns,
            scenario_ns = h_ns,
            "the plant's period differs from the scenario's"
        );
    }
    if start.n_ticks != scenario.ticks {
        warn!(
            plant = start.n_ticks,
            scenario = scenario.ticks,
            "the plant's tick count differs from the scenario's"
        );
    }
    let mode = mode_name(Some(start), cli);
    if mode != cli.node.mode.name() {
        warn!(
            plant = mode,
            monitor = cli.node.mode.name(),
            "the plant runs another mode than --mode"
        );
    }
}

/// The outputs of a run that never started: an empty trajectory and a report saying why.
fn without_start(
    cli: &Cli,
    scenario: &Scenario,
    plan: &FaultPlan,
    run: &RunId,
    ctl: &ControlState,
    end: RunEnd,
    termination_requested: bool,
) -> Result<u8> {
    if launcher_gone() {
        return Ok(cut_short(cli, 0));
    }
    // Soak mode: the (empty) interval files still exist; no trajectory.
    let soak = match cli.soak_interval_ns() {
        Some(s_ns) => Some(create_soak(cli, scenario, s_ns, 0, now_ns())?),
        None => None,
    };
    let (csv_path, csv) = if soak.is_some() {
        (cli.out.join(outputs::TRAJECTORY), None)
    } else {
        let w = Trajectory::create(&cli.out, scenario.joints())?;
        (w.path().to_path_buf(), Some(w))
    };
    let sink = MonitorRows {
        csv,
        csv_path,
        io_error: None,
        assessor: scenario.assessor(scenario.bounds),
        rows: PlotRows::new(0, false),
    };
    let placeholder = Control::start(0, cli.node.mode, 0, 0, 0);
    let live = Live::off(scenario.bounds);
    let mut session = Session::new(
        scenario,
        plan,
        &placeholder,
        session_args(cli),
        sink,
        soak,
        live,
    );
    session.finish(0);
    session.sink.finish()?;
    let log = SupervisorLog::read(&cli.out);
    let info = RunInfo {
        ticks_never_run: scenario.ticks,
        stopped: RunInfo::stopped_text(0, scenario.ticks, end, log.stop_signal()),
        stop_requested: RunInfo::stop_was_requested(end, log.stop_signal()),
        id: run.as_str().to_string(),
        t0_ns: None,
        period_ns: None,
        n_ticks_planned: None,
        n_ticks_completed: 0,
        end,
        aborted: true,
        termination_requested,
        poll_us: cli.poll_us,
        monitor_restarted: cli.node.restarted,
        missed_ticks: Vec::new(),
        start_derived: false,
    };
    warn!(end = ?end, "the run never started");
    write_outputs(
        cli,
        scenario,
        &session,
        ctl,
        Ending {
            info,
            mode: mode_name(None, cli),
            wall_s: 0.0,
            log,
            record: None,
        },
    )
}

/// Writes every output and prints the summary; returns the exit code.
fn write_outputs(
    cli: &Cli,
    scenario: &Scenario,
    session: &Session<'_>,
    ctl: &ControlState,
    ending: Ending<'_>,
) -> Result<u8> {
    let Ending {
        info,
        mode,
        wall_s,
        log,
        record,
    } = ending;
    let info = &info;
    let dir = &cli.out;
    if let Some(e) = &log.error {
        warn!("{e}");
    }
    let plan = session.plan.sorted();
    let soak_faults = session.soak_faults.as_ref().map(SoakFaultsReport::of);
    let faults = (!plan.faults.is_empty()).then(|| {
        let report = FaultsReport::new(
            &plan,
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
        match soak_faults {
            Some(sk) => report.with_soak(sk),
            None => report,
        }
    });
    let assessment = session.sink.assessor.finish();
    let topics: Vec<(&str, _)> = TOPIC_NAMES
        .iter()
        .zip(&session.seqs)
        .map(|(name, s)| (*name, s.stats()))
        .collect();
    let asm = session.assembler.stats();
    let samples = samples_section(&topics, ctl.received, asm);
    let mut report = RunReport::new(scenario, mode, &assessment, wall_s);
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
        serde_json::to_value(&record).context("serializing the record section")?,
    );
    report.extra.insert(
        "faults".into(),
        faults
            .as_ref()
            .map_or(serde_json::Value::Null, FaultsReport::section),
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
    for h in Hist::ALL {
        write_hgrm(dir, &session.timing, h)?;
    }
    // A figure that cannot be written (a full disk) is an I/O failure of the run: the report
    // names it and the code is 3.
    let mut figures_errors = Vec::new();
    if !cli.no_plots {
        if let Err(e) = plot_latency(dir, &session.timing, scenario, mode, info) {
            figures_errors.push(e);
        }
        if session.soak.is_some() {
            // Soak mode keeps no rows: no run figures.
        } else if session.sink.rows.rows().is_empty() {
            warn!("no rows: no run figures");
        } else {
            let windows = faults.as_ref().map_or_else(Vec::new, FaultsReport::windows);
            if let Err(e) = nmpc_plot::plot_scenario_run(
                dir,
                scenario,
                session.sink.rows.rows(),
                mode,
                &windows,
            ) {
                figures_errors.push(format!("run figures: {e:#}"));
            }
            if faults.as_ref().is_some_and(|f| f.analysis.is_some()) {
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
                    figures_errors.push(format!("faults.png: {e}"));
                }
            }
        }
    }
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
    nmpc_node::out!("{}", report.summary());
    nmpc_node::out!(
        "{}",
        timing_table(&session.timing, &samples, info.n_ticks_completed)
    );
    if let Some(f) = &faults {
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
    let mut code = match faults.as_ref().and_then(FaultsReport::passed) {
        // A plan whose run was stopped early passed only the part that ran; a recovery the
        // stop cut short is unknown, not failed.
        Some(true) if info.ticks_never_run > 0 => EXIT_UNCHECKED,
        Some(false)
            if info.stopped.is_some()
                && info.stop_requested
                && faults
                    .as_ref()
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
    };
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

fn write_hgrm(dir: &Path, timing: &Timing, h: Hist) -> Result<()> {
    let path = dir.join(format!("{}.hgrm", h.stem()));
    outputs::write_atomically(&path, |w| {
        hgrm::write_distribution(
            timing.hist(h),
            hgrm::TICKS_PER_HALF_DISTANCE,
            hgrm::NS_PER_US,
            w,
        )
    })
}

/// `latency.png`: the loop latency and the hops as percentile distributions, the period as
/// the budget line. A failure is returned (the run's code is then the I/O failure's).
fn plot_latency(
    dir: &Path,
    timing: &Timing,
    scenario: &Scenario,
    mode: &str,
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
