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

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use nmpc_core::faults::FaultPlan;
use nmpc_core::report::RunMode;
use nmpc_core::Scenario;
use nmpc_msgs::iceoryx2::node::{Node, NodeWaitFailure};
use nmpc_msgs::{create_node, Control, NodeLiveness, RunId, Subscriber, Svc, Truth};
use nmpc_node::outputs::Trajectory;
use nmpc_node::{outputs, NodeArgs, EXIT_IO, EXIT_UNCHECKED, EXIT_USAGE};
use nmpc_plot::PlotRows;
use nmpc_rt::now_ns;
use tracing::{info, warn};

use crate::live::{Live, Snapshot};
use crate::outputs::{write_outputs, Ending, OutputArgs};
use crate::record::{RecordSummary, RunRecord};
use crate::report::{RunEnd, RunInfo};
use crate::session::{drain_all, ControlState, MonitorRows, Session, SessionArgs, Subs};
use crate::soak::{Grid, Soak};
use nmpc_analysis::faults::SupervisorLog;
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
        if Grid::new(scenario.period_ns(), s_ns, scenario.ticks).is_none() {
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

/// Where the outputs go, from the command line.
fn output_args(cli: &Cli) -> OutputArgs<'_> {
    OutputArgs {
        dir: &cli.out,
        no_plots: cli.no_plots,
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

/// The run's mode: the plant's `Start`'s, else `--mode`.
fn run_mode(start: Option<&Control>, cli: &Cli) -> RunMode {
    match start.map(Control::mode) {
        Some(Ok(m)) => m.into(),
        _ => cli.node.mode.into(),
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
    Control::start(0, cli.node.mode, t0, scenario.period_ns(), scenario.ticks)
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

/// What the monitor's phases share: the command line, its node and subscribers, the run
/// record, what the control topic said, and whether a termination was requested.
struct Monitor<'a> {
    cli: &'a Cli,
    scenario: &'a Scenario,
    run: &'a RunId,
    node: Node<Svc>,
    subs: Subs,
    rec: RunRecord,
    ctl: ControlState,
    poll: Duration,
    termination_requested: bool,
}

fn run_monitor(cli: &Cli, scenario: &Scenario, plan: &FaultPlan, run: &RunId) -> Result<u8> {
    let _rt = cli.node.apply_rt("monitor");
    // A stop during the set-up is seen by the first poll, not as a failed set-up.
    let setting_up = nmpc_msgs::DeferTermination::now();
    let node = create_node(run, "monitor").context("creating the monitor's node")?;
    let subs = Subs::create(&node, run)?;
    drop(setting_up);
    let termination_requested = sleep(&node, Duration::ZERO);
    let mut m = Monitor {
        cli,
        scenario,
        run,
        rec: open_record(cli, run, scenario)?,
        node,
        subs,
        ctl: ControlState::default(),
        poll: Duration::from_micros(cli.poll_us),
        termination_requested,
    };
    let mut live_bounds = scenario.bounds;
    if cli.soak_interval_s.is_some() {
        // A soak checks its bounds to its end, not to the scenario's.
        live_bounds.window_end_s = f64::INFINITY;
    }
    let mut live = Live::new(&m.node, run, live_bounds, plan.faults.len(), &cli.out);
    info!(run = run.as_str(), out = %cli.out.display(), "monitor ready, waiting for the start");

    // 1. The start.
    let (start, first_floor) = match m.wait_for_start(&mut live)? {
        Ok(s) => s,
        Err(end) => {
            return without_start(
                cli,
                scenario,
                plan,
                run,
                &m.ctl,
                end,
                m.termination_requested,
            )
        }
    };
    check_start(&start, scenario, cli);
    info!(
        t0_ns = start.t0_ns,
        period_ns = start.period_ns,
        n_ticks = start.n_ticks,
        mode = run_mode(Some(&start), cli).name(),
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
    let sink = row_sink(cli, scenario, &start, soak.is_some())?;
    let mut session = Session::new(scenario, plan, &start, session_args(cli), sink, soak, live);
    session.first_floor = first_floor;
    let (end, ended_at_ns) = m.poll_until_end(&mut session, &start)?;

    m.conclude(session, &start, end, ended_at_ns)
}

/// The run record the command line asks for: none, a soak's flight recorder, or the whole
/// run's.
fn open_record(cli: &Cli, run: &RunId, scenario: &Scenario) -> Result<RunRecord> {
    Ok(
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
        },
    )
}

/// Where the rows go: the CSV (none in a soak), the assessment (a soak's to its own end, not
/// the scenario's: its intervals check so too), the rows for the figures.
fn row_sink(cli: &Cli, scenario: &Scenario, start: &Control, soak: bool) -> Result<MonitorRows> {
    let (csv_path, csv) = if soak {
        (cli.out.join(outputs::TRAJECTORY), None)
    } else {
        let w = Trajectory::create(&cli.out, scenario.joints())?;
        (w.path().to_path_buf(), Some(w))
    };
    let keep_rows = !cli.no_plots && !soak;
    Ok(MonitorRows {
        csv,
        csv_path,
        io_error: None,
        assessor: scenario.assessor(if soak {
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
    })
}

impl Monitor<'_> {
    /// The run's end: the session finished, the record closed, the launcher's log read, and
    /// every output written ([`write_outputs`]); returns the exit code.
    fn conclude(
        self,
        mut session: Session<'_>,
        start: &Control,
        end: RunEnd,
        ended_at_ns: u64,
    ) -> Result<u8> {
        let (cli, scenario, run) = (self.cli, self.scenario, self.run);
        let announced = self.ctl.end.map_or(0, |(_, n)| n);
        let completed = session.completed(announced);
        if launcher_gone() {
            return Ok(cut_short(cli, completed));
        }
        if matches!(self.ctl.end, Some((RunEnd::Stop, n)) if n != completed) {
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
        let supervisor_lines =
            std::fs::read_to_string(cli.out.join(nmpc_core::faults::SUPERVISOR_LOG))
                .unwrap_or_default();
        let record = self.rec.finish(&supervisor_lines, end.name(), now_ns());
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
            termination_requested: self.termination_requested,
            poll_us: cli.poll_us,
            monitor_restarted: cli.node.restarted,
            missed_ticks: session.missed_ticks(completed),
            start_derived: self.ctl.start_derived,
        };
        write_outputs(
            output_args(cli),
            scenario,
            &session,
            &self.ctl,
            Ending {
                info,
                mode: run_mode(Some(start), cli),
                wall_s,
                log,
                record,
            },
        )
    }

    /// Waits for the plant's start: `Ok((start, first tick floor))`, or the end of a run
    /// that never started (a stop or an abort first, a termination, the start timeout). A
    /// restarted monitor whose control history does not come derives the start from a truth.
    fn wait_for_start(&mut self, live: &mut Live) -> Result<Result<(Control, u64), RunEnd>> {
        let cli = self.cli;
        let waiting_since = now_ns();
        loop {
            let (rec, ctl) = (&mut self.rec, &mut self.ctl);
            self.subs.control.drain(|c| {
                rec.control(c, now_ns());
                ctl.on_control(c)
            })?;
            if let Some(start) = self.ctl.start {
                return Ok(Ok((start, 0)));
            }
            if let Some((end, _)) = self.ctl.end {
                return Ok(Err(end));
            }
            if self.termination_requested {
                return Ok(Err(RunEnd::Terminated));
            }
            let waited = now_ns() - waiting_since;
            if cli.node.restarted && waited > RESTARTED_START_WAIT_MS * 1_000_000 {
                // iceoryx2 hands a late subscriber the control history only when the
                // publisher next updates its connections (the plant's next control message:
                // the stop). A running loop says when tick k was due: the start is derived
                // from its truth, and the ticks after k are this monitor's.
                if let Some(t) = self.subs.truth.try_recv()? {
                    self.rec.truth(&t, now_ns());
                    warn!(
                        tick = t.header.seq,
                        "restarted monitor: no start from the control history yet; derived from the truth of tick {}",
                        t.header.seq
                    );
                    let start = start_from_truth(&t, self.scenario, cli);
                    self.ctl.start = Some(start);
                    self.ctl.start_derived = true;
                    return Ok(Ok((start, t.header.seq + 1)));
                }
            }
            if cli.start_timeout_ms > 0 && waited > cli.start_timeout_ms * 1_000_000 {
                warn!(timeout_ms = cli.start_timeout_ms, "no start from the plant");
                return Ok(Err(RunEnd::NoStart));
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
            self.termination_requested = sleep(&self.node, self.poll);
        }
    }

    /// Polls every topic until the run ends: the plant's stop or abort with every expected
    /// sample in (or the drain time passed), a termination and the drain time, a plant that
    /// vanished, a stall. Returns the end and when the end was seen.
    fn poll_until_end(
        &mut self,
        session: &mut Session<'_>,
        start: &Control,
    ) -> Result<(RunEnd, u64)> {
        let cli = self.cli;
        let drain_ns = cli.drain_ms * 1_000_000;
        let stall_ns = if cli.stall_timeout_ms == 0 {
            u64::MAX
        } else {
            (cli.stall_timeout_ms * 1_000_000).max(2 * start.watchdog_ns + 1_000_000_000)
        };
        let mut drain_deadline: Option<u64> =
            self.termination_requested.then(|| now_ns() + drain_ns);
        let mut ended_at_ns = None;
        let mut next_gone_check = 0u64;
        let mut out_of_bounds = 0;
        // A broken bound's flight record is written a little after the break, so that it
        // holds the seconds before it and the first of the loop's way back.
        let mut bounds_dump_at: Option<u64> = None;
        let end = loop {
            drain_all(&self.subs, session, &mut self.ctl, &mut self.rec)?;
            session.analyse_hand_faults(false, 0);
            session.publish_live(if self.ctl.end.is_some() {
                RunPhase::Ending
            } else {
                RunPhase::Running
            });
            if let Some(n) = session.soak.as_ref().map(Soak::out_of_bounds) {
                if n > out_of_bounds {
                    out_of_bounds = n;
                    bounds_dump_at.get_or_insert(now_ns() + self.rec.flight_post_ns());
                }
            }
            if bounds_dump_at.is_some_and(|at| now_ns() >= at) {
                bounds_dump_at = None;
                self.rec.dump("bounds", false, now_ns());
            }
            let now = now_ns();
            if let Some((end, n)) = self.ctl.end {
                ended_at_ns.get_or_insert(now);
                let deadline = *drain_deadline.get_or_insert(now + drain_ns);
                if session.has_all(session.completed(n)) || now >= deadline {
                    break end;
                }
            } else if let Some(deadline) = drain_deadline {
                if now >= deadline {
                    if session.truths_seen() && plant_vanished(&self.subs.truth, self.run) {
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
                    if plant_vanished(&self.subs.truth, self.run) {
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
            if sleep(&self.node, self.poll) {
                if self.termination_requested {
                    // A second signal: stop waiting.
                    drain_all(&self.subs, session, &mut self.ctl, &mut self.rec)?;
                    break self.ctl.end.map_or(RunEnd::Terminated, |(e, _)| e);
                }
                self.termination_requested = true;
                info!("termination requested: draining, then writing the outputs");
                let t = now_ns();
                drain_deadline = Some(drain_deadline.map_or(t + drain_ns, |d| d.min(t + drain_ns)));
            }
        };
        Ok((end, ended_at_ns.unwrap_or_else(now_ns)))
    }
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
    let grid = Grid::new(scenario.period_ns(), interval_ns, n_ticks)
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
    let h_ns = scenario.period_ns();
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
    let mode = run_mode(Some(start), cli);
    if mode != cli.node.mode.into() {
        warn!(
            plant = mode.name(),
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
        output_args(cli),
        scenario,
        &session,
        ctl,
        Ending {
            info,
            mode: run_mode(None, cli),
            wall_s: 0.0,
            log,
            record: None,
        },
    )
}
