//! `launch replay`: re-executes a recorded run ([`nmpc_msgs::record`]) through the same tasks,
//! each on its own recorded inputs, and compares every output with the record bit for bit.
//!
//! - The **observer** ([`ObserverTask`]) gets the recorded measurements in order, each with
//!   the time the observer received it (its estimate says so); the measurements it never saw
//!   (an estimate's `missed`) are left out. A `Restarted` estimate starts a new, restarted
//!   task, seeded with the measurement before it, as the respawned process was.
//! - The **controller** ([`ControllerTask`]) gets the recorded estimates, each with the time
//!   it received it (its command says so), and the plant's recorded `Start`; a `Resumed`
//!   command starts a new, restarted task, resumed from the newest measurement it could have
//!   read (the record's measurement published last before the controller took its first
//!   estimate; the next ones are tried when that one does not give the recorded command).
//!   The tasks know the run's mode from its recorded `Start`, as the process knows it from
//!   `--mode`.
//! - The **plant** ([`PlantTask`]) runs every tick the record's truths name: the command it
//!   applied or judged (the recorded command `k`) or, when its truth says so, none (missing or
//!   skipped), with the recorded timing.
//!
//! Compared bit for bit: every value and status of every message (each `f64` by its bits);
//! not compared: the clock readings a replay cannot reproduce (`publish_time_ns`, the compute
//! and integration times). Each task's own faults (delay, drop, corrupt) are applied as the
//! plan says; a delay spends a model clock. The three tasks are replayed in three streaming
//! passes, so a record of any length replays in little memory.
//!
//! A stretch the record lacks (its monitor stopped or too slow: its buffers overflowed; or
//! killed) is no difference of the run's: fed past it, a task would differ from the run only
//! because the replay starved it. So each pass stops its task at the first input the record
//! lacks that neither a planned fault nor the task's own `missed` explains, and says so
//! ([`ReplayReport::incomplete`]); an output the record lacks whose inputs it holds is
//! replayed but not compared ([`ReplayReport::unverified`]).

use std::collections::VecDeque;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use nmpc_core::faults::{read_supervisor_log, FaultPlan, SupervisorEventKind, TickFaults};
use nmpc_core::Role;
use nmpc_core::Scenario;
use nmpc_msgs::record::{
    Entry, RecordError, RecordReader, SegmentHeader, FLAG_FLIGHT, RECORD_FILE,
};
use nmpc_msgs::{
    Command, CommandStatus, Control, ControlCommand, Estimate, EstimateStatus, HoldReason,
    JointVec, Measurement, Message, TimingMode, Truth, MAX_JOINTS,
};

use crate::tasks::plant::CommandIn;
use crate::tasks::{ControllerTask, ModelClock, ObserverTask, PlantTask, Step};
use crate::wire::{self, TickTiming};
use crate::Injected;

/// Why a record could not be replayed at all.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The record could not be read (missing, corrupted, another ABI version).
    #[error("{path}: {source}")]
    Record {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        source: RecordError,
    },
    /// The file could not be opened.
    #[error("{path}: {source}")]
    Open {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The record's scenario or fault plan does not load.
    #[error("{path}: the recorded {what} does not load: {source}")]
    Scenario {
        /// The file.
        path: PathBuf,
        /// The scenario or the fault plan.
        what: &'static str,
        /// Why.
        source: Box<nmpc_urdf::loop_scenario::LoadError>,
    },
    /// A record without any segment.
    #[error("{0}: the record holds no segment")]
    Empty(PathBuf),
}

/// The loop topics, in report order.
pub const TOPICS: [&str; 4] = ["measurement", "estimate", "command", "truth"];
const MEAS: usize = 0;
const EST: usize = 1;
const CMD: usize = 2;
const TRUTH: usize = 3;

/// The first output that differs from the record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Difference {
    /// The tick.
    pub tick: u64,
    /// The topic of the output.
    pub topic: &'static str,
    /// The field (e.g. `qhat[1]`, `status`).
    pub field: String,
    /// The recorded value.
    pub recorded: String,
    /// The replayed value.
    pub replayed: String,
}

/// What a replay found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReplayReport {
    /// Plant ticks replayed.
    pub ticks: u64,
    /// Respawns of the observer and the controller the record holds (its launcher's
    /// `restarted` events).
    pub restarts: u32,
    /// Restarted tasks the replay started (`Restarted` estimates, `Resumed` commands).
    pub incarnations: u32,
    /// Outputs compared with the record, per topic ([`TOPICS`] order).
    pub compared: [u64; 4],
    /// Outputs the replay made that the record does not hold (the monitor lost them, or
    /// never saw them): not compared.
    pub unverified: [u64; 4],
    /// The monitor instances that wrote the record (segments) and how many were cut short
    /// (a killed monitor).
    pub segments: u32,
    /// See [`ReplayReport::segments`].
    pub cut_short: u32,
    /// The first difference, by tick, over the three tasks.
    pub difference: Option<Difference>,
    /// Why a task's replay stopped before the end of the record (what the record lacks).
    pub incomplete: Vec<String>,
}

impl ReplayReport {
    /// True when every output compared was identical and every task was replayed to the end.
    pub fn identical(&self) -> bool {
        self.difference.is_none() && self.incomplete.is_empty()
    }

    /// Compares a replayed step of tick `k` with the output the record holds for it
    /// (`diff`: its first differing field); a step that published nothing differs.
    fn judge<T: Copy>(
        &mut self,
        k: u64,
        topic: usize,
        step: &Step<T>,
        diff: impl FnOnce(&T) -> Option<Difference>,
    ) {
        self.compared[topic] += 1;
        let d = match output(step) {
            Some(out) => diff(&out),
            None => Some(Difference {
                tick: k,
                topic: TOPICS[topic],
                field: format!("(the {})", TOPICS[topic]),
                recorded: "published".into(),
                replayed: step_name(step).into(),
            }),
        };
        if let Some(d) = d {
            self.differ(d);
        }
    }

    fn differ(&mut self, d: Difference) {
        if self.difference.as_ref().is_none_or(|old| d.tick < old.tick) {
            self.difference = Some(d);
        }
    }
}

/// A record, ready to replay: its first segment's header, the scenario and the fault plan.
#[derive(Debug, Clone)]
pub struct Recorded {
    /// The record file.
    pub path: PathBuf,
    /// The first segment's header.
    pub header: SegmentHeader,
    /// The recorded scenario.
    pub scenario: Scenario,
    /// The recorded fault plan.
    pub plan: FaultPlan,
}

/// The record of a run directory (`DIR/record.nmpcrec`) or a record file.
pub fn record_path(dir_or_file: &Path) -> PathBuf {
    if dir_or_file.is_dir() {
        dir_or_file.join(RECORD_FILE)
    } else {
        dir_or_file.to_path_buf()
    }
}

/// A reader of the record at `path`, which must be a regular file (a FIFO or a device is
/// refused unread: one would block the reader, the other need not end). Every pass over a
/// record (the replay's, `launch export`'s) opens it here.
pub fn reader(path: &Path) -> Result<RecordReader<BufReader<File>>, ReplayError> {
    let f = nmpc_fs::open_regular(path).map_err(|e| ReplayError::Open {
        path: path.to_path_buf(),
        source: match e {
            nmpc_fs::InputError::Io { source, .. } => source,
            nmpc_fs::InputError::NotRegular { kind, .. } => std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("not a regular file (a {kind}): refused"),
            ),
            other => std::io::Error::other(other.to_string()),
        },
    })?;
    Ok(RecordReader::new(BufReader::with_capacity(1 << 20, f)))
}

/// Opens a record: reads its first segment's header and loads its scenario and plan, with
/// the faults ordered by hand that its supervision entries name (a pass over the record).
pub fn open(dir_or_file: &Path) -> Result<Recorded, ReplayError> {
    let mut rec = open_header(dir_or_file)?;
    add_hand_faults(&rec.path, &mut rec.plan, rec.scenario.h)?;
    Ok(rec)
}

/// Like [`open`] without the pass for the faults ordered by hand: the plan is the recorded
/// one alone (for readers that need the scenario, not the plan: `launch export`).
pub fn open_header(dir_or_file: &Path) -> Result<Recorded, ReplayError> {
    let path = record_path(dir_or_file);
    let mut r = reader(&path)?;
    let header = match r.next_entry() {
        Ok(Some(Entry::Segment(h))) => h,
        Ok(_) => return Err(ReplayError::Empty(path)),
        Err(source) => return Err(ReplayError::Record { path, source }),
    };
    let source_name = format!("{} (recorded {})", path.display(), header.scenario_source);
    let scenario = nmpc_urdf::loop_scenario::from_record(
        &header.scenario_toml,
        &source_name,
        header.duration_s,
    )
    .map_err(|source| ReplayError::Scenario {
        path: path.clone(),
        what: "scenario",
        source: Box::new(source),
    })?;
    let plan = if header.faults_toml.is_empty() {
        scenario.own_fault_plan()
    } else {
        FaultPlan::from_toml(
            &header.faults_toml,
            &source_name,
            "recorded plan",
            scenario.h,
            scenario.duration_s(),
        )
    }
    .map_err(|source| ReplayError::Scenario {
        path: path.clone(),
        what: "fault plan",
        source: Box::new(source.into()),
    })?;
    Ok(Recorded {
        path,
        header,
        scenario,
        plan,
    })
}

/// Appends the faults ordered by hand (`launch inject`) to the recorded plan: the launcher's
/// `Ordered` events in the record's supervision entries say which, with their start ticks
/// (one pass over the record, before the replay's).
fn add_hand_faults(path: &Path, plan: &mut FaultPlan, h: f64) -> Result<(), ReplayError> {
    let mut r = reader(path)?;
    loop {
        match r.next_entry() {
            Ok(Some(Entry::Supervisor(line))) => {
                for e in read_supervisor_log(&line).0 {
                    let SupervisorEventKind::Ordered {
                        fault,
                        start_tick,
                        config,
                        ..
                    } = e.event
                    else {
                        continue;
                    };
                    let label = format!("fault[{fault}]");
                    let Ok(mut f) =
                        FaultPlan::validate_fault(&config, &label, "record", h, f64::MAX)
                    else {
                        continue;
                    };
                    f.index = fault;
                    f.start_tick = start_tick;
                    f.source = nmpc_core::faults::FaultSource::Hand;
                    let _ = plan.push_hand(f, h);
                }
            }
            Ok(Some(_)) => {}
            Ok(None) => return Ok(()),
            // A torn end (a killed monitor): the replay's own passes say what is missing.
            Err(_) => return Ok(()),
        }
    }
}

/// Replays `rec` through the tasks of `scenario` (the recorded one, or a changed one: then the
/// first difference says where the change shows).
pub fn replay(rec: &Recorded, scenario: &Scenario) -> Result<ReplayReport, ReplayError> {
    let mut report = ReplayReport::default();
    if rec.header.flags & FLAG_FLIGHT != 0 {
        report.segments = 1;
        report.incomplete.push(
            "a flight recorder's dump (a soak's last seconds): it begins mid-run, and the tasks' state before it is not in it; nothing replayed".into(),
        );
        return Ok(report);
    }
    let err = |source| ReplayError::Record {
        path: rec.path.clone(),
        source,
    };
    observer_pass(rec, scenario, &mut report).map_err(err)?;
    controller_pass(rec, scenario, &mut report).map_err(err)?;
    plant_pass(rec, scenario, &mut report).map_err(err)?;
    Ok(report)
}

fn entries(rec: &Recorded) -> Result<RecordReader<BufReader<File>>, RecordError> {
    reader(&rec.path).map_err(|e| match e {
        ReplayError::Open { source, .. } => RecordError::Io(source),
        _ => RecordError::Io(std::io::Error::other("unreadable record")),
    })
}

/// A step's output, if it published one.
fn output<T: Copy>(s: &Step<T>) -> Option<T> {
    match s {
        Step::Publish { output, .. } | Step::Record(output) | Step::WarmUp(output) => Some(*output),
        _ => None,
    }
}

fn step_name<T>(s: &Step<T>) -> &'static str {
    match s {
        Step::Publish { .. } => "published",
        Step::WarmUp(_) => "a warm-up answer",
        Step::Invalid => "rejected as invalid",
        Step::Withheld => "withheld",
        Step::Stale => "skipped as stale",
        Step::Record(_) => "published for the record",
    }
}

/// Most entries a pass holds ahead of the tick it replays: the monitor drains one topic after
/// the other, so a topic's entries can come up to a drain's worth (its 8192-sample buffers)
/// after another's of the same tick; never more than this is kept.
const LOOKAHEAD_ENTRIES: usize = 4 * 12_000;

/// The record read ahead, per topic in seq order (each topic's entries come in seq order;
/// across topics the monitor's drains reorder them). Duplicates (a seq at or below the
/// topic's last) and warm-up rounds are left out.
struct Lookahead {
    entries: RecordReader<BufReader<File>>,
    eof: bool,
    meas: VecDeque<Measurement>,
    est: VecDeque<Estimate>,
    cmd: VecDeque<Command>,
    truth: VecDeque<Truth>,
    /// The highest seq read per topic ([`TOPICS`] order).
    last: [Option<u64>; 4],
    start: Option<Control>,
    restarts: u32,
    segments: u32,
    cut_short: u32,
}

impl Lookahead {
    fn new(rec: &Recorded) -> Result<Self, RecordError> {
        Ok(Self {
            entries: entries(rec)?,
            eof: false,
            meas: VecDeque::new(),
            est: VecDeque::new(),
            cmd: VecDeque::new(),
            truth: VecDeque::new(),
            last: [None; 4],
            start: None,
            restarts: 0,
            segments: 0,
            cut_short: 0,
        })
    }

    fn held(&self) -> usize {
        self.meas.len() + self.est.len() + self.cmd.len() + self.truth.len()
    }

    fn fresh(&mut self, topic: usize, seq: u64) -> bool {
        let new = self.last[topic].is_none_or(|l| seq > l);
        if new {
            self.last[topic] = Some(seq);
        }
        new
    }

    /// Reads one entry; false at the end.
    fn read_one(&mut self) -> Result<bool, RecordError> {
        let Some(e) = self.entries.next_entry()? else {
            self.eof = true;
            return Ok(false);
        };
        match e {
            Entry::Measurement(m, _)
                if m.header.is_run_tick() && self.fresh(MEAS, m.header.seq) =>
            {
                self.meas.push_back(m);
            }
            Entry::Estimate(x, _) if x.header.is_run_tick() && self.fresh(EST, x.header.seq) => {
                self.est.push_back(x);
            }
            Entry::Command(c, _) if c.header.is_run_tick() && self.fresh(CMD, c.header.seq) => {
                self.cmd.push_back(c);
            }
            Entry::Truth(t, _) if t.header.is_run_tick() && self.fresh(TRUTH, t.header.seq) => {
                self.truth.push_back(t);
            }
            Entry::Control(c, _) if c.command == ControlCommand::Start as u32 => {
                self.start.get_or_insert(c);
            }
            Entry::Supervisor(line) => {
                let (events, _) = read_supervisor_log(&line);
                self.restarts += events
                    .iter()
                    .filter(|e| {
                        matches!(e.event, SupervisorEventKind::Restarted { .. })
                            && matches!(e.process, Role::Observer | Role::Controller)
                    })
                    .count() as u32;
            }
            Entry::Segment(_) => self.segments += 1,
            Entry::CutShort { .. } => self.cut_short += 1,
            _ => {}
        }
        Ok(true)
    }

    /// Reads until `done(self)`, the end, or [`LOOKAHEAD_ENTRIES`] held.
    fn fill(&mut self, done: impl Fn(&Self) -> bool) -> Result<(), RecordError> {
        while !done(self) && !self.eof && self.held() < LOOKAHEAD_ENTRIES {
            self.read_one()?;
        }
        Ok(())
    }

    /// True once topic `topic` has been read up to seq `k` (or past it).
    fn reached(&self, topic: usize, k: u64) -> bool {
        self.last[topic].is_some_and(|l| l >= k)
    }
}

fn observer_pass(
    rec: &Recorded,
    s: &Scenario,
    report: &mut ReplayReport,
) -> Result<(), RecordError> {
    let faults = rec.plan.tick_faults(Role::Observer);
    let mut task = ObserverTask::new(s, faults.clone(), false);
    let mut la = Lookahead::new(rec)?;
    // The plant publishes every tick's measurement but a withheld one (a drop fault).
    let mut chain = InputChain::new(vec![rec.plan.tick_faults(Role::Plant)]);
    'estimates: loop {
        la.fill(|q| !q.est.is_empty())?;
        let Some(e) = la.est.pop_front() else { break };
        let k = e.header.seq;
        la.fill(|q| q.reached(MEAS, k))?;
        let pending = &mut la.meas;
        let mut clock = ModelClock {
            now_ns: e.measurement_received_ns,
        };
        // The measurements from here up to `k` the observer never received.
        let first_unseen = k.saturating_sub(u64::from(e.missed));
        if e.status() == EstimateStatus::Restarted {
            // A respawned observer: it seeded from the measurement before this one.
            task = ObserverTask::new(s, faults.clone(), true);
            report.incarnations += 1;
            drop_below(pending, k.saturating_sub(1));
            chain.restart_at(k);
            let seed = pending.front().filter(|m| m.header.seq < k).copied();
            if seed.is_none() && e.missed == 0 && k > 0 {
                // It took measurement k - 1 (it missed none), its seed, which the record lacks.
                report
                    .incomplete
                    .push(lacked("observer", "measurement", k - 1));
                break;
            }
            if let Some(seed) = seed {
                pending.pop_front();
                let step = task.step(&seed, e.measurement_received_ns, &mut clock);
                if output(&step).is_some() {
                    report.unverified[EST] += 1;
                }
            }
        } else {
            while let Some(m) = pending.front().filter(|m| m.header.seq < k).copied() {
                pending.pop_front();
                if m.header.seq < first_unseen {
                    if let Some(j) = chain.feed(m.header.seq, m.header.seq) {
                        report.incomplete.push(lacked("observer", "measurement", j));
                        break 'estimates;
                    }
                    let received = m.header.publish_time_ns;
                    let step = task.step(&m, received, &mut clock);
                    if output(&step).is_some() {
                        report.unverified[EST] += 1;
                    }
                }
            }
        }
        if let Some(j) = chain.feed(k, first_unseen) {
            report.incomplete.push(lacked("observer", "measurement", j));
            break;
        }
        match pending.front().copied() {
            Some(m) if m.header.seq == k => {
                pending.pop_front();
                let step = task.step(&m, e.measurement_received_ns, &mut clock);
                report.judge(k, EST, &step, |out| diff_estimate(&e, out));
            }
            _ => {
                report.incomplete.push(format!(
                    "observer: measurement {k}, which estimate {k} answers, is not in the record (the monitor lost it): replayed up to tick {k}"
                ));
                break;
            }
        }
        drop_below(&mut la.meas, k);
        la.truth.clear();
        la.cmd.clear();
    }
    while la.read_one()? {
        la.truth.clear();
        la.cmd.clear();
        la.meas.clear();
        la.est.clear();
    }
    report.restarts = la.restarts;
    report.segments = la.segments;
    report.cut_short = la.cut_short;
    if la.cut_short > 0 {
        report.incomplete.push(format!(
            "{} of the record's {} segment(s) end without their end mark: a monitor was killed, and what it had not written is not in the record",
            la.cut_short, la.segments
        ));
    }
    Ok(())
}

/// What a pass knows of the inputs it fed its task: the seq after the last one, so that a
/// stretch the record lacks (a monitor stopped or too slow: its buffers overflowed) is found
/// before the task is fed past it. A gap is the record's only when nothing of the run
/// explains it: `faulted` ticks (an input withheld or rejected by a planned fault) and the
/// inputs the task itself never received (the `missed` of the input after the gap) are no
/// gap of the record's.
struct InputChain {
    /// The seq the task takes next when nothing is lost (none before the first input).
    next: Option<u64>,
    /// The in-process faults of the processes whose faults can leave an input unpublished
    /// (any fault of theirs at a tick excuses its input: a gap there is never called the
    /// record's, so a replay stops early rather than wrongly).
    faulted: Vec<TickFaults>,
}

impl InputChain {
    fn new(faulted: Vec<TickFaults>) -> Self {
        Self {
            next: None,
            faulted,
        }
    }

    /// The input `seq` is fed next; the inputs from `unseen_from` up to it the task never
    /// received. The first seq the record lacks, when there is one before `unseen_from`
    /// that no fault explains.
    fn feed(&mut self, seq: u64, unseen_from: u64) -> Option<u64> {
        let from = self.next.unwrap_or(seq);
        let lacked =
            (from..unseen_from.min(seq)).find(|j| self.faulted.iter().all(|f| f.at(*j).is_none()));
        if lacked.is_none() {
            self.next = Some(seq + 1);
        }
        lacked
    }

    /// The task starts afresh at `seq` (a respawned process): nothing before it is owed.
    fn restart_at(&mut self, seq: u64) {
        self.next = Some(seq);
    }
}

/// [`InputChain::feed`] of estimate `e`: a restarted observer's first estimate owes nothing
/// before it; the measurements the observer never received have no estimate.
fn feed_estimate(chain: &mut InputChain, e: &Estimate) -> Option<u64> {
    let k = e.header.seq;
    if e.status() == EstimateStatus::Restarted {
        chain.restart_at(k);
    }
    chain.feed(k, k.saturating_sub(u64::from(e.missed)))
}

/// Why `task`'s replay stopped at its input `what` `j`, which the record lacks.
fn lacked(task: &str, what: &str, j: u64) -> String {
    format!(
        "{task}: {what} {j}, an input it took, is not in the record (the monitor lost it: a stretch of the record is missing): replayed up to tick {j}"
    )
}

/// Drops the messages of `q` (in seq order) whose seq is below `k`.
fn drop_below<M: Message>(q: &mut VecDeque<M>, k: u64) {
    while q.front().is_some_and(|m| m.header().seq < k) {
        q.pop_front();
    }
}

/// The resume candidates for a restarted controller's first estimate, taken at
/// `received_ns`: the newest measurement published by then, then the newer ones, then older.
fn resume_candidates(recent: &VecDeque<Measurement>, received_ns: u64) -> Vec<Measurement> {
    let split = recent
        .iter()
        .rposition(|m| m.header.publish_time_ns <= received_ns);
    let mut out = Vec::new();
    match split {
        Some(i) => {
            out.extend(recent.iter().skip(i).take(5).copied());
            out.extend(recent.iter().take(i).rev().take(8).copied());
        }
        None => out.extend(recent.iter().take(5).copied()),
    }
    out
}

fn controller_pass(
    rec: &Recorded,
    s: &Scenario,
    report: &mut ReplayReport,
) -> Result<(), RecordError> {
    let faults = rec.plan.tick_faults(Role::Controller);
    let mut la = Lookahead::new(rec)?;
    // The run's mode, from its recorded `Start` (a controller process knows it from `--mode`).
    la.fill(|q| q.start.is_some() || q.held() > 0)?;
    let mode = la
        .start
        .and_then(|c| c.mode().ok())
        .unwrap_or(TimingMode::Realtime);
    let mut task = ControllerTask::new(s, faults.clone(), false).with_mode(mode);
    // The newest measurements (a restarted controller's resume reads one of them).
    let mut recent: VecDeque<Measurement> = VecDeque::with_capacity(64);
    // The observer publishes an estimate of every measurement it received (`missed` says
    // which it did not) but one withheld or rejected by a fault of its own or the plant's.
    let mut chain = InputChain::new(vec![
        rec.plan.tick_faults(Role::Observer),
        rec.plan.tick_faults(Role::Plant),
    ]);
    'commands: loop {
        la.fill(|q| !q.cmd.is_empty())?;
        let Some(c) = la.cmd.pop_front() else { break };
        let k = c.header.seq;
        la.fill(|q| q.reached(EST, k) && q.reached(MEAS, k + 4))?;
        while let Some(m) = la.meas.front().filter(|m| m.header.seq <= k + 4).copied() {
            la.meas.pop_front();
            if recent.len() == 64 {
                recent.pop_front();
            }
            recent.push_back(m);
        }
        la.truth.clear();
        if c.status() == CommandStatus::Resumed {
            task = ControllerTask::new(s, faults.clone(), true).with_mode(mode);
            report.incarnations += 1;
            drop_below(&mut la.est, k);
            chain.restart_at(k);
        } else {
            while let Some(e) = la.est.front().filter(|e| e.header.seq < k).copied() {
                la.est.pop_front();
                if let Some(j) = feed_estimate(&mut chain, &e) {
                    report.incomplete.push(lacked("controller", "estimate", j));
                    break 'commands;
                }
                let received = e.header.publish_time_ns;
                let mut clock = ModelClock { now_ns: received };
                let step = task.step(&e, received, la.start.as_ref(), None, &mut clock);
                if output(&step).is_some() {
                    report.unverified[CMD] += 1;
                }
            }
        }
        let Some(e) = la.est.front().copied().filter(|e| e.header.seq == k) else {
            report.incomplete.push(format!(
                "controller: estimate {k}, which command {k} answers, is not in the record (the monitor lost it): replayed up to tick {k}"
            ));
            break;
        };
        la.est.pop_front();
        if let Some(j) = feed_estimate(&mut chain, &e) {
            report.incomplete.push(lacked("controller", "estimate", j));
            break;
        }
        let received = c.estimate_received_ns;
        let start = la.start;
        let run = |t: &mut ControllerTask<'_>, latest: Option<&Measurement>| {
            let mut clock = ModelClock { now_ns: received };
            t.step(&e, received, start.as_ref(), latest, &mut clock)
        };
        let step = if task.wants_applied() {
            let candidates = resume_candidates(&recent, received);
            let chosen = candidates.iter().find(|m| {
                let mut trial = task.clone();
                output(&run(&mut trial, Some(m)))
                    .is_some_and(|out| diff_command(&c, &out).is_none())
            });
            run(&mut task, chosen.or(candidates.first()))
        } else {
            run(&mut task, None)
        };
        report.judge(k, CMD, &step, |out| diff_command(&c, out));
    }
    Ok(())
}

fn plant_pass(rec: &Recorded, s: &Scenario, report: &mut ReplayReport) -> Result<(), RecordError> {
    let faults: TickFaults = rec.plan.tick_faults(Role::Plant);
    let mut plant = PlantTask::new(s, faults);
    let mut la = Lookahead::new(rec)?;
    let mut next_k = 0u64;
    loop {
        la.fill(|q| !q.truth.is_empty())?;
        let Some(t) = la.truth.pop_front() else { break };
        let k = t.header.seq;
        if k > next_k {
            report.incomplete.push(format!(
                "plant: truths {next_k}..{k} are not in the record (the monitor lost them): replayed up to tick {next_k}"
            ));
            break;
        }
        la.fill(|q| q.reached(MEAS, k) && q.reached(CMD, k))?;
        la.est.clear();
        drop_below(&mut la.meas, k);
        drop_below(&mut la.cmd, k);
        let recorded_m = la.meas.front().copied().filter(|m| m.header.seq == k);
        let recorded_c = la.cmd.front().copied().filter(|c| c.header.seq == k);
        let sample = t.header.sample_time_ns;
        let mut clock = ModelClock { now_ns: t.wake_ns };
        let (m, injected) = plant.measure(k, sample, t.header.is_skipped(), &mut clock);
        match (injected, recorded_m) {
            (Injected::Publish, Some(r)) => {
                report.compared[MEAS] += 1;
                if let Some(d) = diff_measurement(&r, &m) {
                    report.differ(d);
                }
            }
            (Injected::Publish, None) => report.unverified[MEAS] += 1,
            (Injected::Withhold, Some(_)) => report.differ(Difference {
                tick: k,
                topic: TOPICS[MEAS],
                field: "(the measurement)".into(),
                recorded: "published".into(),
                replayed: "withheld".into(),
            }),
            (Injected::Withhold, None) => {}
        }
        let command = match HoldReason::from_u32(t.hold_reason) {
            HoldReason::Skipped => CommandIn::Skipped,
            HoldReason::Missing => CommandIn::Missing,
            _ => match &recorded_c {
                Some(c) => CommandIn::Got {
                    command: c,
                    published_after_ns: t.measurement_published_ns,
                },
                None => {
                    report.incomplete.push(format!(
                        "plant: command {k}, which the plant judged, is not in the record (the monitor lost it): replayed up to tick {k}"
                    ));
                    break;
                }
            },
        };
        let timing = TickTiming {
            wake_ns: t.wake_ns,
            wake_lateness_ns: t.wake_lateness_ns,
            measurement_published_ns: t.measurement_published_ns,
            command_received_ns: t.command_received_ns,
            integration_ns: 0,
        };
        let tick = plant.finish(k, sample, command, timing, &mut clock);
        let replayed = wire::truth(k, sample, &tick, plant.joints());
        report.compared[TRUTH] += 1;
        if let Some(d) = diff_truth(&t, &replayed) {
            report.differ(d);
        }
        next_k = k + 1;
        report.ticks = next_k;
    }
    Ok(())
}

/// Field-by-field comparison: the first field that differs.
struct Diff {
    tick: u64,
    topic: &'static str,
    found: Option<Difference>,
}

impl Diff {
    fn new(tick: u64, topic: &'static str) -> Self {
        Self {
            tick,
            topic,
            found: None,
        }
    }

    fn note(&mut self, field: String, recorded: String, replayed: String) {
        if self.found.is_none() {
            self.found = Some(Difference {
                tick: self.tick,
                topic: self.topic,
                field,
                recorded,
                replayed,
            });
        }
    }

    fn int(&mut self, field: &str, a: u64, b: u64) -> &mut Self {
        if a != b {
            self.note(field.into(), a.to_string(), b.to_string());
        }
        self
    }

    fn joints(&mut self, field: &str, a: &JointVec, b: &JointVec) -> &mut Self {
        let ((na, va), (nb, vb)) = (a.raw(), b.raw());
        if na != nb {
            self.note(format!("{field}.count"), na.to_string(), nb.to_string());
        }
        for i in 0..MAX_JOINTS {
            let (x, y) = (va[i], vb[i]);
            if x.to_bits() != y.to_bits() {
                self.note(format!("{field}[{i}]"), format!("{x:e}"), format!("{y:e}"));
            }
        }
        self
    }

    fn header(&mut self, a: &nmpc_msgs::Header, b: &nmpc_msgs::Header) -> &mut Self {
        self.int("seq", a.seq, b.seq)
            .int("sample_time_ns", a.sample_time_ns, b.sample_time_ns)
            .int("kind", a.kind.into(), b.kind.into())
            .int("abi_version", a.abi_version.into(), b.abi_version.into())
    }

    fn done(&mut self) -> Option<Difference> {
        self.found.take()
    }
}

/// The first field of a replayed measurement that differs from the recorded one.
pub fn diff_measurement(r: &Measurement, p: &Measurement) -> Option<Difference> {
    Diff::new(r.header.seq, TOPICS[MEAS])
        .header(&r.header, &p.header)
        .joints("y", &r.y, &p.y)
        .joints("applied_u", &r.applied_u, &p.applied_u)
        .joints("applied_eta", &r.applied_eta, &p.applied_eta)
        .int("applied_seq", r.applied_seq, p.applied_seq)
        .int("torque_held", r.torque_held.into(), p.torque_held.into())
        .int("plant_state", r.plant_state.into(), p.plant_state.into())
        .done()
}

/// The first field of a replayed estimate that differs from the recorded one.
pub fn diff_estimate(r: &Estimate, p: &Estimate) -> Option<Difference> {
    Diff::new(r.header.seq, TOPICS[EST])
        .header(&r.header, &p.header)
        .int("status", r.status.into(), p.status.into())
        .joints("qhat", &r.qhat, &p.qhat)
        .joints("vhat", &r.vhat, &p.vhat)
        .int("missed", r.missed.into(), p.missed.into())
        .int("applied_seq", r.applied_seq, p.applied_seq)
        .int(
            "measurement_received_ns",
            r.measurement_received_ns,
            p.measurement_received_ns,
        )
        .int(
            "measurement_published_ns",
            r.measurement_published_ns,
            p.measurement_published_ns,
        )
        .done()
}

/// The first field of a replayed command that differs from the recorded one.
pub fn diff_command(r: &Command, p: &Command) -> Option<Difference> {
    Diff::new(r.header.seq, TOPICS[CMD])
        .header(&r.header, &p.header)
        .int("status", r.status.into(), p.status.into())
        .joints("u", &r.u, &p.u)
        .joints("eta", &r.eta, &p.eta)
        .int("clipped_mask", r.clipped_mask.into(), p.clipped_mask.into())
        .int(
            "estimate_received_ns",
            r.estimate_received_ns,
            p.estimate_received_ns,
        )
        .done()
}

/// The first field of a replayed truth that differs from the recorded one.
pub fn diff_truth(r: &Truth, p: &Truth) -> Option<Difference> {
    Diff::new(r.header.seq, TOPICS[TRUTH])
        .header(&r.header, &p.header)
        .joints("q", &r.q, &p.q)
        .joints("qdot", &r.qdot, &p.qdot)
        .joints("applied_u", &r.applied_u, &p.applied_u)
        .joints("disturbance", &r.disturbance, &p.disturbance)
        .joints("applied_eta", &r.applied_eta, &p.applied_eta)
        .int("applied_seq", r.applied_seq, p.applied_seq)
        .int(
            "deadline_miss",
            r.deadline_miss.into(),
            p.deadline_miss.into(),
        )
        .int("hold_reason", r.hold_reason.into(), p.hold_reason.into())
        .int("plant_state", r.plant_state.into(), p.plant_state.into())
        .int(
            "invalid_streak",
            r.invalid_streak.into(),
            p.invalid_streak.into(),
        )
        .int("wake_ns", r.wake_ns, p.wake_ns)
        .int("wake_lateness_ns", r.wake_lateness_ns, p.wake_lateness_ns)
        .int(
            "measurement_published_ns",
            r.measurement_published_ns,
            p.measurement_published_ns,
        )
        .int(
            "command_received_ns",
            r.command_received_ns,
            p.command_received_ns,
        )
        .done()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::chain::{run_chain, ChainModel, ChainSink};
    use nmpc_core::faults::SupervisorEvent;
    use nmpc_msgs::record::RecordWriter;
    use nmpc_msgs::{TimingMode, ABI_VERSION};

    /// The chain's messages as a monitor would record them (each at its publish time), but
    /// those of the `holes` (per topic, [`TOPICS`] order: the seqs a monitor lost).
    struct ToRecord {
        w: Option<RecordWriter<Vec<u8>>>,
        holes: [std::ops::Range<u64>; 4],
    }

    impl ToRecord {
        /// The writer, when the monitor keeps `seq` of `topic`.
        fn w(&mut self, topic: usize, seq: u64) -> Option<&mut RecordWriter<Vec<u8>>> {
            let kept = !self.holes[topic].contains(&seq);
            kept.then(|| self.w.as_mut().expect("open"))
        }
    }

    impl ChainSink for ToRecord {
        fn measurement(&mut self, m: &Measurement) {
            if let Some(w) = self.w(MEAS, m.header.seq) {
                w.measurement(m, m.header.publish_time_ns).unwrap();
            }
        }
        fn estimate(&mut self, e: &Estimate) {
            if let Some(w) = self.w(EST, e.header.seq) {
                w.estimate(e, e.header.publish_time_ns).unwrap();
            }
        }
        fn command(&mut self, c: &Command) {
            if let Some(w) = self.w(CMD, c.header.seq) {
                w.command(c, c.header.publish_time_ns).unwrap();
            }
        }
        fn truth(&mut self, t: &Truth) -> bool {
            if let Some(w) = self.w(TRUTH, t.header.seq) {
                w.truth(t, t.wake_ns).unwrap();
            }
            true
        }
        fn event(&mut self, e: SupervisorEvent) {
            let line = serde_json::to_string(&e).unwrap();
            let w = self.w.as_mut().expect("open");
            w.supervisor(&line, e.t_ns).unwrap();
        }
    }

    /// The default scenario for 0.2 s with the plan `faults` (TOML), run by the chain and
    /// recorded into a file in `dir`.
    fn recorded(dir: &Path, faults: &str) -> Recorded {
        recorded_with_holes(dir, faults, NO_HOLES)
    }

    const NO_HOLES: [std::ops::Range<u64>; 4] = [0..0, 0..0, 0..0, 0..0];

    /// [`recorded`], by a monitor that lost the seqs `holes` of each topic ([`TOPICS`]
    /// order), as one whose buffers overflowed while it was stopped.
    fn recorded_with_holes(dir: &Path, faults: &str, holes: [std::ops::Range<u64>; 4]) -> Recorded {
        let s = Scenario::load("paper-disturbance-integral")
            .unwrap()
            .with_duration(0.2)
            .unwrap();
        let header = SegmentHeader {
            abi_version: ABI_VERSION,
            flags: 0,
            created_ns: 0,
            duration_s: s.duration_s(),
            run_id: "t".into(),
            scenario_source: s.source.clone(),
            scenario_toml: s.to_toml().unwrap(),
            faults_toml: faults.into(),
        };
        let plan = FaultPlan::from_toml(faults, "t.toml", "t", s.h, s.duration_s()).unwrap();
        let model = ChainModel::for_scenario(&s);
        let mut w = RecordWriter::begin(Vec::new(), &header).unwrap();
        let start = Control::start(0, TimingMode::Realtime, 0, model.period_ns, s.ticks);
        w.control(&start, 0).unwrap();
        let mut sink = ToRecord { w: Some(w), holes };
        run_chain(&s, &plan, &model, &mut sink);
        let (bytes, _, _) = sink.w.take().unwrap().end(0).unwrap();
        let path = dir.join(RECORD_FILE);
        std::fs::write(&path, bytes).unwrap();
        open(dir).unwrap()
    }

    fn replayed(faults: &str) -> ReplayReport {
        let dir = tempfile::tempdir().unwrap();
        let rec = recorded(dir.path(), faults);
        replay(&rec, &rec.scenario).unwrap()
    }

    #[test]
    fn a_run_without_faults_replays_identical_tick_by_tick() {
        let r = replayed("");
        assert!(r.identical(), "{r:#?}");
        assert_eq!(r.ticks, 2000);
        assert_eq!(r.compared, [2000; 4]);
    }

    #[test]
    fn every_kind_of_fault_replays_identical_restarts_included() {
        for (name, plan, restarts) in [
            ("controller kill", "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 0.05\n[restart.controller]\npolicy = \"on-crash\"\nbackoff_ms = 10\n", 1),
            ("observer kill", "[[fault]]\nkind = \"kill\"\ntarget = \"observer\"\nstart_s = 0.05\n[restart.observer]\npolicy = \"on-crash\"\nbackoff_ms = 10\n", 1),
            ("observer stop", "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 0.05\nduration_s = 0.02\n", 0),
            ("plant stop", "[[fault]]\nkind = \"stop\"\ntarget = \"plant\"\nstart_s = 0.05\nduration_s = 0.02\n", 0),
            ("controller delay", "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.05\nticks = 50\nextra_us = 150\n", 0),
            ("observer drop", "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.05\nticks = 20\n", 0),
            ("controller corrupt", "[[fault]]\nkind = \"corrupt\"\ntarget = \"controller\"\nstart_s = 0.05\nticks = 5\nvalue = \"nan\"\n", 0),
            ("plant corrupt", "[[fault]]\nkind = \"corrupt\"\ntarget = \"plant\"\nstart_s = 0.05\nticks = 5\nvalue = \"inf\"\n", 0),
        ] {
            let r = replayed(plan);
            assert!(r.identical(), "{name}: {r:#?}");
            assert_eq!(r.ticks, 2000, "{name}");
            assert_eq!((r.restarts, r.incarnations), (restarts, restarts), "{name}: {r:#?}");
        }
    }

    #[test]
    fn a_changed_gain_shows_at_the_first_tick_it_changes() {
        let dir = tempfile::tempdir().unwrap();
        let rec = recorded(dir.path(), "");
        let mut changed = rec.scenario.clone();
        changed.controller.gains.k1 *= 1.5;
        let r = replay(&rec, &changed).unwrap();
        let d = r.difference.expect("a difference");
        assert_eq!((d.tick, d.topic), (0, "command"), "{d:?}");
        assert!(d.field.starts_with('u'), "{d:?}");
    }

    /// The tasks whose replay stopped (the first word of each `incomplete` line).
    fn stopped(r: &ReplayReport) -> Vec<&str> {
        r.incomplete
            .iter()
            .map(|s| s.split(':').next().unwrap_or_default())
            .collect()
    }

    #[test]
    fn a_hole_in_every_topic_stops_each_task_at_its_first_missing_input() {
        let dir = tempfile::tempdir().unwrap();
        let rec = recorded_with_holes(dir.path(), "", [800..1100, 800..1100, 800..1100, 800..1100]);
        let r = replay(&rec, &rec.scenario).unwrap();
        assert!(r.difference.is_none(), "a false difference: {r:#?}");
        assert!(!r.identical());
        assert_eq!(stopped(&r), ["observer", "controller", "plant"], "{r:#?}");
        assert!(r.incomplete[0].contains("measurement 800,"), "{r:#?}");
        assert!(r.incomplete[1].contains("estimate 800,"), "{r:#?}");
        assert!(r.incomplete[2].contains("800..1100"), "{r:#?}");
        assert!(r.incomplete.iter().all(|s| s.contains("not in the record")));
        assert_eq!(r.ticks, 800, "{r:#?}");
        assert_eq!(r.compared, [800; 4], "{r:#?}");
    }

    #[test]
    fn a_hole_in_one_topic_stops_only_the_task_that_takes_it() {
        for (topic, stops, lacks) in [
            (MEAS, "observer", "measurement 800,"),
            (EST, "controller", "estimate 800,"),
            (CMD, "plant", "command 800,"),
            (TRUTH, "plant", "truths 800..1100"),
        ] {
            let mut holes = NO_HOLES;
            holes[topic] = 800..1100;
            let dir = tempfile::tempdir().unwrap();
            let rec = recorded_with_holes(dir.path(), "", holes);
            let r = replay(&rec, &rec.scenario).unwrap();
            let name = TOPICS[topic];
            assert!(r.difference.is_none(), "{name}: a false difference: {r:#?}");
            assert_eq!(stopped(&r), [stops], "{name}: {r:#?}");
            assert!(r.incomplete[0].contains(lacks), "{name}: {r:#?}");
            // The outputs the record lacks but the replay made past them are not compared.
            if topic != TRUTH {
                assert_eq!(r.unverified[topic], 300, "{name}: {r:#?}");
            }
        }
    }

    #[test]
    fn planned_gaps_are_no_hole_but_a_hole_after_them_is() {
        // Estimates withheld by the observer's drop fault (ticks 300..320), measurements by
        // the plant's (500..510): gaps of the run, replayed; the monitor's hole at 800 is not.
        let plan = "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.03\nticks = 20\n[[fault]]\nkind = \"drop\"\ntarget = \"plant\"\nstart_s = 0.05\nticks = 10\n";
        let dir = tempfile::tempdir().unwrap();
        let rec = recorded_with_holes(dir.path(), plan, [800..1100, 800..1100, 0..0, 0..0]);
        let r = replay(&rec, &rec.scenario).unwrap();
        assert!(r.difference.is_none(), "a false difference: {r:#?}");
        assert_eq!(stopped(&r), ["observer", "controller"], "{r:#?}");
        assert!(r.incomplete[0].contains("measurement 800,"), "{r:#?}");
        assert!(r.incomplete[1].contains("estimate 800,"), "{r:#?}");
        assert_eq!(r.ticks, 2000, "{r:#?}");
    }

    #[test]
    fn a_record_cut_by_a_killed_monitor_replays_up_to_its_hole() {
        let dir = tempfile::tempdir().unwrap();
        let rec = recorded(dir.path(), "");
        let bytes = std::fs::read(&rec.path).unwrap();
        std::fs::write(&rec.path, &bytes[..bytes.len() / 2]).unwrap();
        let r = replay(&rec, &rec.scenario).unwrap();
        assert!(!r.identical());
        assert_eq!(r.cut_short, 1, "{r:#?}");
        assert!(r.ticks > 500 && r.ticks < 1500, "{r:#?}");
        assert!(r.difference.is_none(), "{r:#?}");
    }
}
