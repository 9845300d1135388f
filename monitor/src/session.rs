//! What the monitor keeps while a run goes: its subscribers ([`Subs`]), where the rows go
//! ([`MonitorRows`]), and the [`Session`] that takes every sample once the run has started:
//! one handler for the four loop topics ([`Session::on_sample`]), each topic adding its own
//! ([`LoopSample`]); [`drain_all`] feeds it once per poll.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nmpc_analysis::assemble::Assembler;
use nmpc_analysis::fault_report::RunSpan;
use nmpc_analysis::faults::{Recorder, SoakFaults, SoakRun, Taps, SOAK_RING_S};
use nmpc_analysis::hist::TickValues;
use nmpc_core::faults::{FaultKind, FaultPlan};
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::seqs::{Accept, SeqTracker};
use nmpc_core::Role;
use nmpc_core::{Assessor, Row, Scenario};
use nmpc_msgs::iceoryx2::node::Node;
use nmpc_msgs::status::RunPhase;
use nmpc_msgs::{
    Command, Control, ControlCommand, Estimate, FaultOrder, Measurement, Message, RunId,
    Subscriber, Svc, Truth,
};
use nmpc_node::outputs::Trajectory;
use nmpc_plot::PlotRows;
use nmpc_rt::now_ns;
use tracing::{info, warn};

use crate::live::{Live, Snapshot};
use crate::record::RunRecord;
use crate::report::RunEnd;
use crate::soak::Soak;
use crate::timing::Timing;

/// What a [`Session`] takes from the monitor's command line.
pub(crate) struct SessionArgs<'a> {
    /// The run's directory.
    pub(crate) out: &'a Path,
    /// A monitor that replaces one that died.
    pub(crate) restarted: bool,
    /// The plant's budget for a command, ns.
    pub(crate) budget_ns: u64,
}

/// The five subscribers.
pub(crate) struct Subs {
    pub(crate) measurement: Subscriber<Measurement>,
    pub(crate) estimate: Subscriber<Estimate>,
    pub(crate) command: Subscriber<Command>,
    pub(crate) truth: Subscriber<Truth>,
    pub(crate) control: Subscriber<Control>,
    /// The faults ordered by hand (`launch inject`): appended to the plan.
    pub(crate) orders: Subscriber<FaultOrder>,
}

impl Subs {
    /// Subscribes against the loop's causal order (`nmpc_core::topology::ports_of`), measurement last: every sample of a
    /// tick published after its measurement reached the monitor is delivered (what a
    /// restarted monitor relies on).
    pub(crate) fn create(node: &Node<Svc>, run: &RunId) -> Result<Self> {
        let t = run.topics();
        let me = Role::Monitor;
        let orders = Subscriber::create_for(node, &t, me).context("subscribing to faults")?;
        let control = Subscriber::create_for(node, &t, me).context("subscribing to control")?;
        let truth = Subscriber::create_for(node, &t, me).context("subscribing to truth")?;
        let command = Subscriber::create_for(node, &t, me).context("subscribing to command")?;
        let estimate = Subscriber::create_for(node, &t, me).context("subscribing to estimate")?;
        let measurement =
            Subscriber::create_for(node, &t, me).context("subscribing to measurement")?;
        Ok(Self {
            measurement,
            estimate,
            command,
            truth,
            control,
            orders,
        })
    }
}

/// Where rows go: the CSV (streamed through a 1 MiB buffer; none in soak mode), the
/// assessment, and the rows kept for the figures (bounded, [`PlotRows`]; none in soak mode
/// or with `--no-plots`).
pub(crate) struct MonitorRows {
    pub(crate) csv: Option<Trajectory>,
    pub(crate) csv_path: PathBuf,
    pub(crate) io_error: Option<std::io::Error>,
    pub(crate) assessor: Assessor<MAX_JOINTS>,
    pub(crate) rows: PlotRows,
}

impl MonitorRows {
    #[inline]
    pub(crate) fn push(&mut self, k: u64, row: &Row<MAX_JOINTS>, soak: &mut Option<Soak>) {
        // A soak's row inside a hand fault's window is the fault's to judge.
        let in_fault_window = soak.as_mut().is_some_and(|s| s.on_row(k, row));
        if !in_fault_window {
            self.assessor.push(row);
        }
        self.rows.push(k, row);
        if let Some(csv) = &mut self.csv {
            if let Err(e) = csv.write_row(row) {
                self.io_error = Some(e);
                self.csv = None;
            }
        }
    }

    pub(crate) fn finish(&mut self) -> Result<()> {
        if let Some(e) = self.io_error.take() {
            return Err(e).with_context(|| format!("writing {}", self.csv_path.display()));
        }
        if let Some(csv) = self.csv.take() {
            csv.finish()?;
        }
        Ok(())
    }
}

/// Topic indices of [`Session::seqs`].
pub(crate) const MEAS: usize = 0;
pub(crate) const EST: usize = 1;
pub(crate) const CMD: usize = 2;
pub(crate) const TRUTH: usize = 3;
/// Names of the loop topics, in [`Session::seqs`] order.
pub(crate) const TOPIC_NAMES: [&str; 4] = ["measurement", "estimate", "command", "truth"];

/// Everything the monitor accumulates once the run has started.
pub(crate) struct Session<'s> {
    pub(crate) seqs: [SeqTracker; 4],
    pub(crate) assembler: Assembler<'s>,
    pub(crate) timing: Timing,
    pub(crate) sink: MonitorRows,
    /// Soak mode's intervals.
    pub(crate) soak: Option<Soak>,
    /// `now_ns()` after the last poll that found a loop sample.
    pub(crate) last_sample_ns: u64,
    /// The run's fault plan, and the faults ordered by hand appended to it.
    pub(crate) plan: FaultPlan,
    /// The period, s.
    pub(crate) h: f64,
    /// One record per tick (not in soak mode; not when a run's records would not fit and
    /// its plan is empty), so that a fault ordered by hand can be analysed too.
    pub(crate) records: Recorder,
    /// The first tick this monitor sees: 0, or a restarted monitor's first measurement
    /// (`None` until it came; the other loop topics are not read before).
    pub(crate) first_tick: Option<u64>,
    /// A restarted monitor's first tick is at least this (the tick after the truth its
    /// start was derived from).
    pub(crate) first_floor: u64,
    /// Samples of the warm-up rounds before tick 0 (not ticks of the run: ignored).
    pub(crate) warmup_samples: u64,
    /// The live status for viewers.
    pub(crate) live: Live,
    /// A soak's faults ordered by hand, analysed each over its window of the record ring.
    pub(crate) soak_faults: Option<SoakFaults>,
    /// The scenario (its bounds and period, for the soak's fault analysis).
    pub(crate) scenario: &'s Scenario,
    /// `CLOCK_MONOTONIC` ns at which tick 0 was due.
    pub(crate) t0_ns: u64,
    /// The run's directory (the launcher's supervision log).
    pub(crate) out: std::path::PathBuf,
}

impl<'s> Session<'s> {
    pub(crate) fn new(
        scenario: &'s Scenario,
        plan: &'s FaultPlan,
        start: &Control,
        args: SessionArgs<'_>,
        sink: MonitorRows,
        soak: Option<Soak>,
        mut live: Live,
    ) -> Self {
        let n = start.n_ticks;
        let fits = nmpc_node::limits::fault_run_records(
            scenario.ticks,
            scenario.h,
            nmpc_analysis::fault_report::TickRecord::BYTES,
        )
        .is_ok();
        let ring_ticks = (SOAK_RING_S / scenario.h).round() as u64;
        let soak_faults = soak
            .is_some()
            .then(|| SoakFaults::new(ring_ticks, scenario.h).with_log(args.out, args.restarted));
        let records = if soak.is_some() {
            // Hours of ticks: the last seconds, for the faults ordered by hand.
            Recorder::ring(ring_ticks)
        } else if !fits {
            warn!("the run's per-tick records would not fit: a fault ordered by hand is logged, not analysed");
            Recorder::off()
        } else {
            // Preallocated for the whole run (the scenario's count bounds a corrupt start's).
            Recorder::new(n.min(scenario.ticks))
        };
        live.on_start(start.t0_ns, start.period_ns, n, start.mode);
        Self {
            seqs: std::array::from_fn(|_| SeqTracker::new(n)),
            assembler: Assembler::new(scenario, n),
            timing: Timing::new(args.budget_ns, start.period_ns),
            sink,
            soak,
            last_sample_ns: now_ns(),
            plan: plan.clone(),
            h: scenario.h,
            records,
            first_tick: (!args.restarted).then_some(0),
            first_floor: 0,
            warmup_samples: 0,
            live,
            soak_faults,
            scenario,
            t0_ns: start.t0_ns,
            out: args.out.to_path_buf(),
        }
    }

    /// A soak: analyses the hand faults whose window has passed (every pending one when
    /// `ended`, the window cut at `completed`). Outside the tick path: once per poll, and
    /// nothing is done while none is pending.
    pub(crate) fn analyse_hand_faults(&mut self, ended: bool, completed: u64) {
        let Some(sf) = &mut self.soak_faults else {
            return;
        };
        if sf.pending() == 0 {
            return;
        }
        let settled = if ended {
            completed
        } else {
            self.assembler.next_tick()
        };
        let before = sf.entries.len();
        let span = RunSpan {
            h: self.scenario.h,
            n_ticks: settled,
            monitor_start: self.first_tick.unwrap_or(settled),
            t0_ns: Some(self.t0_ns),
        };
        let run = SoakRun {
            records: &self.records,
            plan: &self.plan,
            scenario: self.scenario,
            span,
            dir: &self.out,
        };
        sf.analyse_due(&run, settled, ended);
        for e in &sf.entries[before..] {
            info!(
                "monitor: hand fault {} ({} {}) analysed: {}",
                e.index,
                e.kind,
                e.target,
                match e.recovery_s {
                    Some(r) if e.recovered => format!("recovered {:.1} ms after it ended", r * 1e3),
                    _ => "not recovered".to_string(),
                }
            );
        }
    }

    /// Publishes the live status if one is due.
    pub(crate) fn publish_live(&mut self, phase: RunPhase) {
        let lost = self.seqs.iter().map(SeqTracker::lost).sum();
        let snap = Snapshot {
            phase,
            timing: Some(&self.timing),
            misses: self.timing.misses(),
            lost,
        };
        self.live.maybe_publish(now_ns(), &snap);
    }

    /// A fault ordered by hand: appended to the plan (kill and stop too), so that the
    /// end-of-run analysis covers it.
    pub(crate) fn on_order(&mut self, o: &FaultOrder) {
        match o.fault(self.h) {
            Ok(f) => match self.plan.push_hand(f, self.h) {
                Ok(f) => {
                    info!(
                        "monitor: fault {} ordered by hand: {} the {} at tick {}",
                        f.index,
                        f.kind.name(),
                        f.target.name(),
                        f.start_tick
                    );
                    if let Some(sf) = &mut self.soak_faults {
                        sf.order(f);
                        if let Some(soak) = &mut self.soak {
                            let (from, to) = sf.window_of(&f, self.h);
                            soak.exclude(from, to);
                            if f.kind == FaultKind::Kill && f.target == Role::Monitor {
                                soak.note_monitor_kill(f.start_tick);
                            }
                        }
                    }
                }
                Err(e) => warn!("monitor: a hand fault's order is not taken: {e}"),
            },
            Err(e) => warn!("monitor: {e}"),
        }
    }

    /// A restarted monitor's first tick `k0`: the accounts begin there.
    pub(crate) fn begin_at(&mut self, k0: u64) {
        for s in &mut self.seqs {
            s.start_at(k0);
        }
        self.assembler.start_at(k0);
        if let Some(soak) = &mut self.soak {
            soak.start_at(k0);
        }
        self.first_tick = Some(k0);
        info!(
            first_tick = k0,
            "restarted monitor: the ticks before were missed"
        );
    }

    /// The ticks a restarted monitor missed, as `[from, to)` ranges, for a run of
    /// `completed` ticks.
    pub(crate) fn missed_ticks(&self, completed: u64) -> Vec<[u64; 2]> {
        let k0 = self.first_tick.unwrap_or(completed);
        if k0 > 0 {
            vec![[0, k0]]
        } else {
            Vec::new()
        }
    }

    /// True once a truth arrived.
    pub(crate) fn truths_seen(&self) -> bool {
        self.seqs[TRUTH].received() > 0
    }

    #[inline]
    fn accept(&mut self, topic: usize, seq: u64) -> bool {
        matches!(self.seqs[topic].accept(seq), Accept::New { .. })
    }

    /// A sample of a loop topic: a warm-up round's is set aside; a run tick's, taken once
    /// (its seq accepted), feeds the histograms, the per-tick records, and what its topic
    /// feeds of its own ([`LoopSample::then`]). A restarted monitor's first tick is that of
    /// its first measurement.
    fn on_sample<M: LoopSample>(&mut self, m: &M) {
        let seq = m.header().seq;
        if !m.header().is_run_tick() {
            // A warm-up round's message (or an unknown kind): not a tick of the run.
            self.warmup_samples += 1;
            return;
        }
        if M::INDEX == MEAS && self.first_tick.is_none() {
            self.begin_at(seq.max(self.first_floor));
        }
        if !self.accept(M::INDEX, seq) {
            return;
        }
        let Self {
            assembler,
            timing,
            sink,
            soak,
            records,
            live,
            ..
        } = self;
        m.time(
            timing,
            &mut Taps {
                soak: &mut (&mut *soak, &mut *live),
                records,
            },
        );
        m.then(
            assembler,
            &mut Outlets {
                sink,
                soak,
                records,
                live,
            },
        );
    }

    /// Soak mode: writes every interval that became complete (all its ticks settled by the
    /// assembler, every loop topic past its end).
    pub(crate) fn write_complete_intervals(&mut self) {
        let Some(soak) = &mut self.soak else {
            return;
        };
        let settled = self
            .seqs
            .iter()
            .map(SeqTracker::next)
            .fold(self.assembler.next_tick(), u64::min);
        while let Some(end) = soak.complete_end(settled) {
            // Command seqs are past `end`: no command can resolve these misses any more.
            self.timing.resolve_misses_before(end, soak);
            soak.close_complete(end);
        }
    }

    /// True when every loop topic has delivered (or proven lost) seqs `0..expected`.
    pub(crate) fn has_all(&self, expected: u64) -> bool {
        self.seqs.iter().all(|s| s.has_all(expected))
    }

    /// Ticks completed: the plant's count, or more if truths beyond it were seen.
    pub(crate) fn completed(&self, announced: u64) -> u64 {
        announced.max(self.seqs[TRUTH].next())
    }

    pub(crate) fn finish(&mut self, completed: u64) {
        let Self {
            assembler,
            sink,
            soak,
            records,
            timing,
            live,
            ..
        } = self;
        let mut out = Outlets {
            sink,
            soak,
            records,
            live,
        };
        assembler.finish(completed, &mut |k, row| out.row(k, row));
        timing.finish_with(&mut Taps {
            soak: &mut (&mut *soak, &mut *live),
            records,
        });
        for s in &mut self.seqs {
            s.finish(completed);
        }
        if let Some(soak) = &mut self.soak {
            soak.finish(completed, self.assembler.next_tick());
        }
    }
}

/// Where the rows the assembler settles go (the CSV and the assessment, the soak, the
/// per-tick records, the live view), and what a loop sample feeds of its own.
struct Outlets<'a> {
    sink: &'a mut MonitorRows,
    soak: &'a mut Option<Soak>,
    records: &'a mut Recorder,
    live: &'a mut Live,
}

impl Outlets<'_> {
    /// Row `k`, settled.
    fn row(&mut self, k: u64, row: &Row<MAX_JOINTS>) {
        self.sink.push(k, row, self.soak);
        self.records.on_row(k, row);
        self.live.on_row(row);
    }
}

/// A loop topic's message as the monitor takes it ([`Session::on_sample`]).
trait LoopSample: Message {
    /// Its index in [`Session::seqs`].
    const INDEX: usize;
    /// Feeds the histograms (and, through `tap`, the soak's intervals, the live view and
    /// each tick's loop latency).
    fn time<T: TickValues>(&self, timing: &mut Timing, tap: &mut Taps<'_, T>);
    /// Its topic's own: its per-tick record, and for estimates and truths the rows.
    fn then(&self, assembler: &mut Assembler<'_>, out: &mut Outlets<'_>);
}

impl LoopSample for Measurement {
    const INDEX: usize = MEAS;
    fn time<T: TickValues>(&self, timing: &mut Timing, tap: &mut Taps<'_, T>) {
        timing.on_measurement_with(self, tap);
    }
    fn then(&self, _assembler: &mut Assembler<'_>, out: &mut Outlets<'_>) {
        out.records.on_measurement(self);
    }
}

impl LoopSample for Estimate {
    const INDEX: usize = EST;
    fn time<T: TickValues>(&self, timing: &mut Timing, tap: &mut Taps<'_, T>) {
        timing.on_estimate_with(self, tap);
    }
    fn then(&self, assembler: &mut Assembler<'_>, out: &mut Outlets<'_>) {
        out.records.on_estimate(self);
        assembler.push_estimate(self, &mut |k, row| out.row(k, row));
    }
}

impl LoopSample for Command {
    const INDEX: usize = CMD;
    fn time<T: TickValues>(&self, timing: &mut Timing, tap: &mut Taps<'_, T>) {
        timing.on_command_with(self, tap);
    }
    fn then(&self, _assembler: &mut Assembler<'_>, out: &mut Outlets<'_>) {
        out.records.on_command(self);
    }
}

impl LoopSample for Truth {
    const INDEX: usize = TRUTH;
    fn time<T: TickValues>(&self, timing: &mut Timing, tap: &mut Taps<'_, T>) {
        timing.on_truth_with(self, tap);
    }
    fn then(&self, assembler: &mut Assembler<'_>, out: &mut Outlets<'_>) {
        out.records.on_truth(self);
        out.live.on_truth(self);
        if let Some(s) = out.soak.as_mut() {
            s.on_truth(self);
        }
        assembler.push_truth(self, &mut |k, row| out.row(k, row));
    }
}

/// Drains every subscriber once: control first, then the loop topics in causal order, each
/// message recorded with the time it was taken.
pub(crate) fn drain_all(
    subs: &Subs,
    session: &mut Session<'_>,
    ctl: &mut ControlState,
    rec: &mut RunRecord,
) -> Result<()> {
    subs.control.drain(|c| {
        rec.control(c, now_ns());
        ctl.on_control(c)
    })?;
    subs.orders.drain(|o| session.on_order(o))?;
    let mut n = subs.measurement.drain(|m| {
        rec.measurement(m, now_ns());
        session.on_sample(m)
    })?;
    // A restarted monitor reads the other topics once it knows its first tick.
    if session.first_tick.is_some() {
        n += subs.estimate.drain(|e| {
            rec.estimate(e, now_ns());
            session.on_sample(e)
        })? + subs.command.drain(|c| {
            rec.command(c, now_ns());
            session.on_sample(c)
        })? + subs.truth.drain(|t| {
            rec.truth(t, now_ns());
            session.on_sample(t)
        })?;
    }
    if n > 0 {
        session.last_sample_ns = now_ns();
        session.write_complete_intervals();
    }
    Ok(())
}

/// What the control topic said.
#[derive(Debug, Default)]
pub(crate) struct ControlState {
    pub(crate) received: u64,
    pub(crate) start: Option<Control>,
    /// True when `start` was derived from a truth (a restarted monitor whose control
    /// history did not come), not received.
    pub(crate) start_derived: bool,
    /// Stop or abort, with its tick count.
    pub(crate) end: Option<(RunEnd, u64)>,
}

impl ControlState {
    pub(crate) fn on_control(&mut self, c: &Control) {
        self.received += 1;
        match c.command() {
            Ok(ControlCommand::Start) => {
                if self.start.is_none() {
                    self.start = Some(*c);
                } else if !self.start_derived {
                    warn!(seq = c.header.seq, "a second start is ignored");
                }
            }
            Ok(ControlCommand::Stop) if self.end.is_none() => {
                self.end = Some((RunEnd::Stop, c.n_ticks));
            }
            Ok(ControlCommand::Abort) if self.end.is_none() => {
                self.end = Some((RunEnd::Abort, c.n_ticks));
            }
            Ok(_) => {}
            Err(raw) => warn!(command = raw, "unknown control command ignored"),
        }
    }
}
