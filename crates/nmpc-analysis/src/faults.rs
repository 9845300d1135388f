//! The monitor's side of fault injection: one [`TickRecord`] per tick (filled from the loop
//! topics and the assembled rows, preallocated), the launcher's supervision log read at the
//! end, and from them (by [`crate::fault_report::analyze`]) the `faults` section of
//! `report.json`, the printed fault table, the fault windows of the figures and
//! `faults.png`.

use std::path::Path;

use crate::fault_report::{
    analyze, analyze_window, FaultAnalysis, FaultEntry, RunSpan, TickRecord,
};
use nmpc_core::faults::{
    read_supervisor_log, Fault, FaultPlan, SupervisorEvent, SupervisorEventKind, SUPERVISOR_LOG,
};
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::topology::Topic;
use nmpc_core::Role;
use nmpc_core::{Row, Scenario};
use nmpc_msgs::{Command, Estimate, HoldReason, Measurement, PlantState, Truth};
use serde::Serialize;
use serde_json::{json, Value};

use crate::hist::{Hist, TickValues};

/// The per-tick records of a run: one per tick of the whole run, or (a soak, hours long) a
/// ring of the last [`SOAK_RING_S`] seconds; none when off.
#[derive(Debug, Default)]
pub struct Recorder {
    on: bool,
    records: Vec<TickRecord>,
    /// Ring mode: `records[k % len]` is tick `k`, for the ticks up to `newest` still in it.
    ring: bool,
    /// Ring mode: the newest tick recorded.
    newest: Option<u64>,
}

/// Soak mode: seconds of per-tick records kept (32 bytes a tick: 6.4 MB at 10 kHz).
pub const SOAK_RING_S: f64 = 20.0;
pub use nmpc_core::faults::{SOAK_POST_S, SOAK_PRE_S};

/// A soak's analysed hand faults, one [`FaultEntry`] a line, appended as each is analysed, so
/// that a restarted monitor keeps what the one before it found (its record ring is lost).
pub const HAND_FAULTS_LOG: &str = "hand_faults.jsonl";

impl Recorder {
    /// Records for ticks `0..n_ticks`, allocated here (nothing is allocated later).
    pub fn new(n_ticks: u64) -> Self {
        Self {
            on: true,
            records: vec![TickRecord::UNKNOWN; usize::try_from(n_ticks).unwrap_or(0)],
            ..Self::default()
        }
    }

    /// A ring of the last `ticks` ticks' records (a soak), allocated here.
    pub fn ring(ticks: u64) -> Self {
        Self {
            on: true,
            records: vec![TickRecord::UNKNOWN; usize::try_from(ticks.max(1)).unwrap_or(1)],
            ring: true,
            newest: None,
        }
    }

    /// No records.
    pub fn off() -> Self {
        Self::default()
    }

    /// True when it keeps a record of every tick of the run (what the end-of-run analysis
    /// needs; a ring does not).
    pub fn is_on(&self) -> bool {
        self.on && !self.ring
    }

    /// True when it keeps the last seconds only.
    pub fn is_ring(&self) -> bool {
        self.on && self.ring
    }

    /// The records (of the whole run; a ring's in ring order).
    pub fn records(&self) -> &[TickRecord] {
        &self.records
    }

    /// A ring's records of ticks `from..to` copied in tick order into `out` (which is
    /// cleared); returns the tick of `out[0]`: `from`, or the oldest tick the ring still
    /// holds if later. `None` when nothing of the range is held.
    pub fn window(&self, from: u64, to: u64, out: &mut Vec<TickRecord>) -> Option<u64> {
        out.clear();
        let newest = self.newest?;
        let len = self.records.len() as u64;
        let oldest = (newest + 1).saturating_sub(len);
        let (a, b) = (from.max(oldest), to.min(newest + 1));
        if a >= b {
            return None;
        }
        out.extend((a..b).map(|k| self.records[(k % len) as usize]));
        Some(a)
    }

    #[inline]
    fn at(&mut self, k: u64) -> Option<&mut TickRecord> {
        if !self.ring {
            return usize::try_from(k)
                .ok()
                .and_then(|i| self.records.get_mut(i));
        }
        let len = self.records.len() as u64;
        match self.newest {
            Some(n) if k <= n => {
                if n - k >= len {
                    return None; // Older than the ring.
                }
            }
            _ => {
                // A new newest tick: the slots it passes held ticks a ring ago.
                let from = self
                    .newest
                    .map_or(0, |n| n + 1)
                    .max(k.saturating_sub(len - 1));
                for t in from..=k {
                    self.records[(t % len) as usize] = TickRecord::UNKNOWN;
                }
                self.newest = Some(k);
            }
        }
        self.records.get_mut((k % len) as usize)
    }

    /// Measurement `k` arrived.
    #[inline]
    pub fn on_measurement(&mut self, m: &Measurement) {
        if let Some(r) = self.at(m.header.seq) {
            r.mark(Topic::Measurement);
        }
    }

    /// Estimate `k` arrived.
    #[inline]
    pub fn on_estimate(&mut self, e: &Estimate) {
        if let Some(r) = self.at(e.header.seq) {
            r.mark(Topic::Estimate);
            r.estimate = e.status();
            r.measurements_missed = u16::try_from(e.missed).unwrap_or(u16::MAX);
        }
    }

    /// Command `k` arrived.
    #[inline]
    pub fn on_command(&mut self, c: &Command) {
        if let Some(r) = self.at(c.header.seq) {
            r.mark(Topic::Command);
            r.command = c.status();
        }
    }

    /// Truth `k` arrived.
    #[inline]
    pub fn on_truth(&mut self, t: &Truth) {
        if let Some(r) = self.at(t.header.seq) {
            r.mark(Topic::Truth);
            r.deadline_miss = t.is_miss();
            r.applied_nonfinite = t.applied_u.as_slice().iter().any(|u| !u.is_finite());
            r.hold = HoldReason::from_u32(t.hold_reason);
            r.plant_state = PlantState::from_u32(t.plant_state);
            r.wake_lateness_us = t.wake_lateness_ns as f32 / 1e3;
        }
    }

    /// Row `k` was assembled.
    #[inline]
    pub fn on_row(&mut self, k: u64, row: &Row<MAX_JOINTS>) {
        if let Some(r) = self.at(k) {
            r.set_row(row);
        }
    }
}

/// What [`SoakFaults::analyse_due`] reads of the soak.
#[derive(Debug, Clone, Copy)]
pub struct SoakRun<'a> {
    /// The record ring.
    pub records: &'a Recorder,
    /// The run's plan (its hand faults).
    pub plan: &'a FaultPlan,
    /// The scenario (period, bounds).
    pub scenario: &'a Scenario,
    /// The run (its `n_ticks` is replaced by each window's end).
    pub span: RunSpan,
    /// The run's directory (the launcher's supervision log).
    pub dir: &'a Path,
}

/// A soak's faults ordered by hand: each is analysed ([`analyze_window`]) over its own window
/// of the [`Recorder::ring`], from [`SOAK_PRE_S`] before its start to [`SOAK_POST_S`] after
/// its end, once the ticks of that window are final; at the end of the soak, what is still
/// pending with the window cut at the last tick.
#[derive(Debug, Default)]
pub struct SoakFaults {
    pending: Vec<Fault>,
    /// A window's ticks before a fault's start and after its end.
    pre_ticks: u64,
    post_ticks: u64,
    /// The analysed faults, in the order they were analysed.
    pub entries: Vec<FaultEntry>,
    /// The faults that could not be analysed, and why.
    pub not_analysed: Vec<(usize, String)>,
    /// The ring's length, s.
    pub ring_s: f64,
    scratch: Vec<TickRecord>,
    /// Where each analysed entry is appended ([`HAND_FAULTS_LOG`]; none: nowhere).
    log: Option<std::path::PathBuf>,
}

impl SoakFaults {
    /// For a ring of `ring_ticks` ticks (the copy of a window is allocated here).
    pub fn new(ring_ticks: u64, h: f64) -> Self {
        let ticks = |s: f64| (s / h).round() as u64;
        // Written once here, so that its pages are the process's from the start: a copy made
        // mid-soak must not show as RSS growth in the soak's verdict.
        let mut scratch = vec![TickRecord::UNKNOWN; usize::try_from(ring_ticks).unwrap_or(0)];
        scratch.clear();
        Self {
            pre_ticks: ticks(SOAK_PRE_S),
            post_ticks: ticks(SOAK_POST_S),
            ring_s: ring_ticks as f64 * h,
            scratch,
            ..Self::default()
        }
    }

    /// Appends each analysed entry to `dir`'s [`HAND_FAULTS_LOG`]: a new one (a monitor of
    /// the run's start), or, `restarted`, the one its predecessor wrote, whose entries are
    /// taken as this monitor's (their faults are not analysed again). A log that cannot be
    /// read or written is said, and the entries stay in memory.
    pub fn with_log(mut self, dir: &Path, restarted: bool) -> Self {
        let path = dir.join(HAND_FAULTS_LOG);
        if restarted {
            match std::fs::read_to_string(&path) {
                Ok(text) => {
                    for (i, line) in text.lines().enumerate() {
                        match serde_json::from_str::<FaultEntry>(line) {
                            Ok(e) => self.entries.push(e),
                            Err(e) => tracing::warn!(
                                "{}: line {}: not a fault entry ({e}): left out",
                                path.display(),
                                i + 1
                            ),
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => tracing::warn!("{}: {e}", path.display()),
            }
        } else if let Err(e) = nmpc_fs::write_file(&path, b"") {
            tracing::warn!("{}: {e}", path.display());
        }
        self.log = Some(path);
        self
    }

    /// A fault ordered by hand, to analyse once its window has passed (not when its entry is
    /// there already: a restarted monitor's history of the orders).
    pub fn order(&mut self, f: Fault) {
        let known = self.pending.iter().any(|p| p.index == f.index)
            || self.entries.iter().any(|e| e.index == f.index);
        if !known {
            self.pending.push(f);
        }
    }

    /// Appends `e` to the log.
    fn log_entry(&self, e: &FaultEntry) {
        let Some(path) = &self.log else { return };
        let line = match serde_json::to_string(e) {
            Ok(l) => l + "\n",
            Err(err) => return tracing::warn!("fault {}: {err}", e.index),
        };
        let written = nmpc_fs::append_file(path).and_then(|mut f| {
            use std::io::Write;
            f.write_all(line.as_bytes())
        });
        if let Err(err) = written {
            tracing::warn!("{}: {err}", path.display());
        }
    }

    /// Faults waiting for their window to pass.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Fault `f`'s window `[from, to)`.
    pub fn window_of(&self, f: &Fault, h: f64) -> (u64, u64) {
        (
            f.start_tick.saturating_sub(self.pre_ticks),
            f.start_tick + f.active_ticks(h) + self.post_ticks,
        )
    }

    /// Analyses every pending fault whose window ends at or before `settled` (the ticks before
    /// it are final), or every one when `ended` (the window cut at `settled`). `plan` is the
    /// run's (the faults starting in a window split it, as in a run's analysis); the
    /// launcher's events are read from `dir`. Returns how many were analysed.
    pub fn analyse_due(&mut self, run: &SoakRun<'_>, settled: u64, ended: bool) -> usize {
        let SoakRun {
            records,
            plan,
            scenario,
            span,
            dir,
        } = *run;
        let h = scenario.h;
        let due: Vec<Fault> = self
            .pending
            .iter()
            .filter(|f| ended || self.window_of(f, h).1 <= settled)
            .copied()
            .collect();
        if due.is_empty() {
            return 0;
        }
        self.pending
            .retain(|p| !due.iter().any(|d| d.index == p.index));
        let log = SupervisorLog::read(dir);
        for f in &due {
            let (from, to) = self.window_of(f, h);
            let to = to.min(settled);
            if span.monitor_start > 0 && to <= span.monitor_start {
                // Its window had passed when this monitor began: the one before it ended
                // before it could write the entry.
                self.not_analysed.push((
                    f.index,
                    format!(
                        "its window (ticks {from}..{to}) had passed when this monitor began (a respawn, at tick {}), and the monitor before it left no entry of it",
                        span.monitor_start
                    ),
                ));
                continue;
            }
            let Some(first) = records.window(from, to, &mut self.scratch) else {
                self.not_analysed.push((
                    f.index,
                    format!(
                        "its ticks {from}..{to} are no longer (or not yet) in the soak's record ring of {} s",
                        self.ring_s
                    ),
                ));
                continue;
            };
            let mut window_plan = plan.clone();
            window_plan
                .faults
                .retain(|o| o.index == f.index || (o.start_tick >= from && o.start_tick < to));
            let window_plan = window_plan.sorted();
            let a = analyze_window(
                &self.scratch,
                first,
                &window_plan,
                &log.events,
                &scenario.bounds,
                &RunSpan {
                    n_ticks: to,
                    ..span
                },
            );
            match a.faults.into_iter().find(|e| e.index == f.index) {
                Some(mut e) if first > from => {
                    e.outcome.note = join_note(
                        &e.outcome.note,
                        &format!("the record ring held its window from tick {first}, not {from}"),
                    );
                    self.log_entry(&e);
                    self.entries.push(e);
                }
                Some(e) => {
                    self.log_entry(&e);
                    self.entries.push(e);
                }
                None => self
                    .not_analysed
                    .push((f.index, "not in its window's plan".to_string())),
            }
        }
        due.len()
    }

    /// True when every hand fault was analysed and recovered.
    pub fn all_recovered(&self) -> bool {
        self.not_analysed.is_empty()
            && self.pending.is_empty()
            && self.entries.iter().all(|e| e.recovered)
    }
}

fn join_note(a: &str, b: &str) -> String {
    if a.is_empty() {
        b.to_string()
    } else {
        format!("{a}; {b}")
    }
}

/// The values the monitor's timing records go to the soak's intervals and the loop
/// latency of each tick to its record.
pub struct Taps<'a, T: TickValues> {
    /// Soak mode's intervals (or nothing).
    pub soak: &'a mut T,
    /// The per-tick records.
    pub records: &'a mut Recorder,
}

impl<T: TickValues> TickValues for Taps<'_, T> {
    #[inline]
    fn value(&mut self, h: Hist, k: u64, ns: u64) {
        self.soak.value(h, k, ns);
        if h == Hist::Loop {
            if let Some(r) = self.records.at(k) {
                r.loop_latency_us = ns as f32 / 1e3;
            }
        }
    }
}

/// The launcher's supervision log (`supervisor.jsonl` in the run's directory) as read at the
/// end of the run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SupervisorLog {
    /// True when the file was there.
    pub present: bool,
    /// Its events.
    pub events: Vec<SupervisorEvent>,
    /// Lines that did not parse (a torn last line).
    pub malformed: usize,
    /// Why it could not be read, if it was there but unreadable.
    pub error: Option<String>,
}

impl SupervisorLog {
    /// Reads `dir/supervisor.jsonl`; a missing file is no log, not an error.
    pub fn read(dir: &Path) -> Self {
        let path = dir.join(SUPERVISOR_LOG);
        match std::fs::read_to_string(&path) {
            Ok(text) => {
                let (events, malformed) = read_supervisor_log(&text);
                Self {
                    present: true,
                    events,
                    malformed,
                    error: None,
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Self::default(),
            Err(e) => Self {
                error: Some(format!("reading {}: {e}", path.display())),
                ..Self::default()
            },
        }
    }

    /// The signal that made the launcher stop the run (`SIGTERM`), if one did.
    pub fn stop_signal(&self) -> Option<&str> {
        self.events.iter().find_map(|e| match &e.event {
            SupervisorEventKind::StopRequested { signal } => Some(signal.as_str()),
            _ => None,
        })
    }

    /// The launcher's record of the plant's unexpected exit, if any.
    pub fn plant_exit(&self) -> Option<&SupervisorEvent> {
        self.events.iter().find(|e| {
            e.process == Role::Plant
                && matches!(
                    e.event,
                    SupervisorEventKind::Exited {
                        expected: false,
                        ..
                    }
                )
        })
    }
}

/// How the plant died (the run ended without its stop).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlantDeath {
    /// The tick the launcher logged, or the ticks completed when only the monitor saw it.
    pub tick: Option<u64>,
    /// The exit status the launcher logged.
    pub status: Option<String>,
    /// Who says so: `supervisor.jsonl` or `monitor` (the truth publisher vanished).
    pub source: &'static str,
}

impl PlantDeath {
    /// The plant's death from the log, else from the monitor's own finding that the truth
    /// publisher vanished after `completed` ticks (`plant_gone`).
    pub fn find(log: &SupervisorLog, plant_gone: bool, completed: u64) -> Option<Self> {
        if let Some(e) = log.plant_exit() {
            let status = match &e.event {
                SupervisorEventKind::Exited { status, .. } => Some(status.clone()),
                _ => None,
            };
            return Some(Self {
                tick: e.tick,
                status,
                source: SUPERVISOR_LOG,
            });
        }
        plant_gone.then_some(Self {
            tick: Some(completed),
            status: None,
            source: "monitor",
        })
    }
}

/// What the monitor reports about the faults of a run.
#[derive(Debug)]
pub struct FaultsReport<'p> {
    /// The run's plan.
    pub plan: &'p FaultPlan,
    /// The analysis of the whole run (`None` in soak mode, which keeps a ring of the last
    /// seconds' records only: see [`FaultsReport::soak`]).
    pub analysis: Option<FaultAnalysis>,
    /// The supervision log.
    pub log: SupervisorLog,
    /// The plant's death, if it died.
    pub plant_death: Option<PlantDeath>,
    /// The period, s.
    pub h: f64,
    /// A soak's hand faults, each analysed over its own window ([`SoakFaults`]).
    pub soak: Option<SoakFaultsReport>,
}

/// What a soak's [`SoakFaults`] found, for the report.
#[derive(Debug, Clone, PartialEq)]
pub struct SoakFaultsReport {
    /// The analysed faults.
    pub entries: Vec<FaultEntry>,
    /// The faults not analysed, and why.
    pub not_analysed: Vec<(usize, String)>,
    /// The record ring's length, s.
    pub ring_s: f64,
}

impl SoakFaultsReport {
    /// The report of `s` (after its last [`SoakFaults::analyse_due`]).
    pub fn of(s: &SoakFaults) -> Self {
        let mut entries = s.entries.clone();
        entries.sort_by_key(|e| e.index);
        Self {
            entries,
            not_analysed: s.not_analysed.clone(),
            ring_s: s.ring_s,
        }
    }

    fn all_recovered(&self) -> bool {
        self.not_analysed.is_empty() && self.entries.iter().all(|e| e.recovered)
    }
}

impl<'p> FaultsReport<'p> {
    /// Analyses `records` of the run `span` of `scenario` against `plan` (`records` off:
    /// no analysis, soak mode). `plant_gone`: the run ended as `plant_gone`.
    pub fn new(
        plan: &'p FaultPlan,
        scenario: &Scenario,
        records: &Recorder,
        log: SupervisorLog,
        span: RunSpan,
        plant_gone: bool,
    ) -> Self {
        let analysis = records.is_on().then(|| {
            analyze(
                records.records(),
                plan,
                &log.events,
                &scenario.bounds,
                &span,
            )
        });
        let plant_death = PlantDeath::find(&log, plant_gone, span.n_ticks);
        Self {
            plan,
            analysis,
            log,
            plant_death,
            h: scenario.h,
            soak: None,
        }
    }

    /// With a soak's hand faults, analysed each over its own window.
    pub fn with_soak(mut self, soak: SoakFaultsReport) -> Self {
        self.soak = Some(soak);
        self
    }

    /// `Some(true)` when the faults passed ([`FaultAnalysis::passed`]), `None` when not
    /// analysed.
    pub fn passed(&self) -> Option<bool> {
        self.analysis.as_ref().map(FaultAnalysis::passed)
    }

    /// The `faults` section of `report.json`.
    pub fn section(&self) -> Value {
        let mut m = serde_json::Map::new();
        m.insert("plan".into(), json!(self.plan.name));
        m.insert("source".into(), json!(self.plan.source));
        m.insert("description".into(), json!(self.plan.description));
        m.insert(
            "supervisor_log".into(),
            json!({
                "present": self.log.present,
                "events": self.log.events.len(),
                "malformed_lines": self.log.malformed,
                "error": self.log.error,
            }),
        );
        m.insert(
            "plant_died".into(),
            serde_json::to_value(&self.plant_death).unwrap_or(Value::Null),
        );
        match &self.analysis {
            Some(a) => {
                m.insert("analyzed".into(), json!(true));
                let v = serde_json::to_value(a).unwrap_or(Value::Null);
                if let Value::Object(fields) = v {
                    m.extend(fields);
                }
                m.insert("passed".into(), json!(a.passed()));
            }
            None => match &self.soak {
                Some(sk) => {
                    m.insert("analyzed".into(), json!(true));
                    m.insert(
                        "scope".into(),
                        json!(format!(
                            "soak: each fault over its own window ({SOAK_PRE_S} s before its start to {SOAK_POST_S} s after its end) of a {} s ring of per-tick records; no run-level checks (the soak's intervals are those)",
                            sk.ring_s
                        )),
                    );
                    m.insert(
                        "faults".into(),
                        serde_json::to_value(&sk.entries).unwrap_or(Value::Null),
                    );
                    m.insert(
                        "not_analyzed".into(),
                        Value::Array(
                            sk.not_analysed
                                .iter()
                                .map(|(i, why)| json!({"index": i, "reason": why}))
                                .collect(),
                        ),
                    );
                    m.insert("all_recovered".into(), json!(sk.all_recovered()));
                    m.insert("passed".into(), json!(sk.all_recovered()));
                }
                None => {
                    m.insert("analyzed".into(), json!(false));
                    m.insert(
                        "reason".into(),
                        json!("soak mode keeps no per-tick record of the whole run: no fault analysis"),
                    );
                }
            },
        }
        Value::Object(m)
    }

    /// The windows of the figures: fault `i` from its injection to its recovery, labelled
    /// `fault i: kind target`; one that did not recover, to the end of its window (its
    /// disturbed span), labelled `... (not recovered)`.
    pub fn windows(&self) -> Vec<nmpc_plot::Window> {
        let Some(a) = &self.analysis else {
            return Vec::new();
        };
        a.faults
            .iter()
            .map(|o| {
                let (end, what) = match o.recovered_tick {
                    Some(r) => (r, ""),
                    None => (o.window_end_tick, " (not recovered)"),
                };
                nmpc_plot::Window::new(
                    o.injected_tick as f64 * self.h,
                    end.max(o.injected_tick + 1) as f64 * self.h,
                    format!("fault {}: {} {}{what}", o.index, o.kind, o.target),
                )
            })
            .collect()
    }

    /// The printed fault table: one line per fault, then the run-level checks.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let n = self.plan.faults.len();
        let log = if self.log.present {
            format!("{} events in {SUPERVISOR_LOG}", self.log.events.len())
        } else {
            format!("no {SUPERVISOR_LOG}")
        };
        let Some(a) = &self.analysis else {
            match &self.soak {
                Some(sk) => {
                    let recovered = sk.entries.iter().filter(|o| o.recovered).count();
                    s.push_str(&format!(
                        "faults   plan {:?} ({}): {n} fault(s), {} analysed over their own windows (soak), {recovered} recovered; {log}\n",
                        self.plan.name,
                        self.plan.source,
                        sk.entries.len()
                    ));
                    fault_rows(&mut s, &sk.entries);
                    for (i, why) in &sk.not_analysed {
                        s.push_str(&format!("{i:>3}  not analysed: {why}\n"));
                    }
                }
                None => s.push_str(&format!(
                    "faults   plan {:?} ({}): {n} fault(s), not analysed in soak mode; {log}\n",
                    self.plan.name, self.plan.source
                )),
            }
            return s;
        };
        let recovered = a.faults.iter().filter(|o| o.recovered).count();
        s.push_str(&format!(
            "faults   plan {:?} ({}): {n} fault(s), {recovered} recovered; {log}\n",
            self.plan.name, self.plan.source
        ));
        fault_rows(&mut s, &a.faults);
        let b = &a.bounds_outside_faults;
        let g = &a.unexplained_gaps;
        s.push_str(&format!(
            "outside the faults: bounds {} ({} ticks checked{}), unexplained gaps {} (measurement {}, estimate {}, command {}, truth {}), non-finite torques applied {}, safe-state ticks in the run {}\n",
            if b.held { "held" } else { "VIOLATED" },
            b.checked_ticks,
            b.first_violating_tick.map_or_else(String::new, |k| format!(
                ", {} over, first at tick {k}: {} within 0.5 s of {} timing stall(s) (safe state no fault explains), {} not",
                b.violating_ticks,
                b.violating_after_timing_stalls,
                b.timing_stalls,
                b.unattributed_violating_ticks
            )),
            g.total,
            g.per_topic.measurement,
            g.per_topic.estimate,
            g.per_topic.command,
            g.per_topic.truth,
            a.nonfinite_applied,
            a.safe_state_ticks
        ));
        let mut failed = Vec::new();
        if recovered < a.faults.len() {
            failed.push(format!(
                "{} of {} not recovered",
                a.faults.len() - recovered,
                a.faults.len()
            ));
        }
        if !b.held {
            failed.push("bounds violated outside the faults".to_string());
        }
        if g.total > 0 {
            failed.push(format!("{} unexplained gap(s)", g.total));
        }
        if a.nonfinite_applied > 0 {
            failed.push(format!(
                "{} non-finite torque(s) applied",
                a.nonfinite_applied
            ));
        }
        if failed.is_empty() {
            s.push_str(
                "faults   passed: every fault recovered and the run was clean outside them\n",
            );
        } else {
            s.push_str(&format!("faults   FAILED: {}\n", failed.join(", ")));
        }
        if let Some(d) = &self.plant_death {
            s.push_str(&format!(
                "the plant died{}{} (from {})\n",
                d.tick.map_or_else(String::new, |k| format!(" at tick {k}")),
                d.status
                    .as_ref()
                    .map_or_else(String::new, |st| format!(": {st}")),
                d.source
            ));
        }
        s
    }
}

/// The fault table's header and one line per fault (and its note).
fn fault_rows(s: &mut String, faults: &[FaultEntry]) {
    s.push_str(&format!(
        "{:>3}  {:<20}{:>9}  {:<12}{:>7}{:>13}{:>11}{:>11}{:>11}{:>8}{:>6}{:>7}  {}\n",
        "#",
        "fault",
        "injected",
        "detected by",
        "+ticks",
        "recovery ms",
        "track max",
        "obs q max",
        "obs v max",
        "misses",
        "safe",
        "lost",
        "recovered"
    ));
    for o in faults {
        s.push_str(&format!(
            "{:>3}  {:<20}{:>9}  {:<12}{:>7}{:>13}{}{}{}{:>8}{:>6}{:>7}  {}\n",
            o.index,
            format!("{} {}", o.kind, o.target),
            o.injected_tick,
            o.detected_by.map_or("-", Role::name),
            o.detection_latency_ticks
                .map_or_else(|| "-".to_string(), |t| t.to_string()),
            o.recovery_s
                .map_or_else(|| "-".to_string(), |r| format!("{:.3}", r * 1e3)),
            fmt_err(o.max_tracking_error_rad),
            fmt_err(o.max_observer_angle_error_rad),
            fmt_err(o.max_observer_velocity_error_rad_s),
            o.deadline_misses,
            o.safe_state_ticks,
            o.samples_lost.total(),
            if o.recovered { "yes" } else { "no" }
        ));
        if !o.note.is_empty() {
            s.push_str(&format!("     note: {}\n", o.note));
        }
    }
}

/// An error maximum in a table cell: `-` when unknown.
fn fmt_err(v: f64) -> String {
    if v.is_nan() {
        format!("{:>11}", "-")
    } else {
        format!("{v:>11.2e}")
    }
}

/// `faults.png`: the loop latency per tick (the period dashed), and the tracking and
/// observer errors per tick on a log axis (their bounds dashed), against time, with the
/// fault windows shaded.
pub fn plot_faults(
    path: &Path,
    title: &str,
    records: &[TickRecord],
    scenario: &Scenario,
    windows: &[nmpc_plot::Window],
) -> Result<(), nmpc_plot::PlotError> {
    let (h, b) = (scenario.h, &scenario.bounds);
    let t = |k: usize| k as f64 * h;
    let series = |get: fn(&TickRecord) -> f32| -> Vec<(f64, f64)> {
        records
            .iter()
            .enumerate()
            .map(|(k, r)| (t(k), f64::from(get(r))))
            .collect()
    };
    let panels = [
        nmpc_plot::TracePanel {
            caption: "loop latency per tick (a missed tick: its latency as recorded)".into(),
            y_label: "latency [us]".into(),
            series: vec![("loop".into(), series(|r| r.loop_latency_us))],
            log_y: false,
            levels: vec![("period".into(), h * 1e6)],
        },
        nmpc_plot::TracePanel {
            caption: "errors per tick, max over the joints".into(),
            y_label: "error [rad, rad/s]".into(),
            series: vec![
                (
                    "tracking |q - qr| [rad]".into(),
                    series(|r| r.tracking_error),
                ),
                (
                    "observer |q^ - q| [rad]".into(),
                    series(|r| r.observer_angle_error),
                ),
                (
                    "observer |v^ - q'| [rad/s]".into(),
                    series(|r| r.observer_velocity_error),
                ),
            ],
            log_y: true,
            levels: vec![
                ("tracking bound".into(), b.tracking_error_rad),
                ("observer angle bound".into(), b.observer_angle_error_rad),
                (
                    "observer velocity bound".into(),
                    b.observer_velocity_error_rad_s,
                ),
            ],
        },
    ];
    nmpc_plot::plot_traces(path, title, &panels, windows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::{Vector, DEFAULT_SCENARIO};
    use nmpc_msgs::{CommandStatus, EstimateStatus, Header, JointVec};

    const N: u64 = 3000;

    fn scenario() -> Scenario {
        let mut s = Scenario::load(DEFAULT_SCENARIO)
            .unwrap()
            .with_duration(N as f64 * 1e-4)
            .unwrap();
        // Bounds over the whole (short) run.
        s.bounds.window_start_s = 0.0;
        s
    }

    fn span(s: &Scenario, n_ticks: u64) -> RunSpan {
        RunSpan {
            h: s.h,
            n_ticks,
            monitor_start: 0,
            t0_ns: Some(0),
        }
    }

    fn plan(s: &Scenario, text: &str) -> FaultPlan {
        FaultPlan::from_toml(text, "plan.toml", "drop", s.h, N as f64 * s.h).unwrap()
    }

    fn row(s: &Scenario, k: u64, err: f64) -> Row<MAX_JOINTS> {
        let t = s.time_of(k);
        let r = s.reference_at(t);
        Row {
            t,
            q: r.q + Vector::<MAX_JOINTS>::repeat(err),
            dq: r.dq,
            qhat: r.q + Vector::<MAX_JOINTS>::repeat(err),
            dqhat: r.dq,
            qr: r.q,
            dqr: r.dq,
            u: Vector::<MAX_JOINTS>::zeros(),
            eta: Vector::<MAX_JOINTS>::zeros(),
        }
    }

    /// A run of `N` ticks through the recorder as the monitor feeds it; the observer drops
    /// its output over `drop` (so there is no command either, the plant holds and then goes
    /// safe after 10 ticks), and the tracking error is `after` for 50 ticks after it.
    fn recorded(s: &Scenario, drop: std::ops::Range<u64>, after: f64) -> Recorder {
        let mut rec = Recorder::new(N);
        feed(&mut rec, s, drop, after, N);
        rec
    }

    /// [`recorded`]'s ticks `0..n` into `rec`.
    fn feed(rec: &mut Recorder, s: &Scenario, drop: std::ops::Range<u64>, after: f64, n: u64) {
        for k in 0..n {
            let h = Header::new(k, k * 100_000);
            rec.on_measurement(&Measurement {
                header: h,
                ..Measurement::default()
            });
            let dropped = drop.contains(&k);
            if !dropped {
                rec.on_estimate(&Estimate {
                    header: h,
                    missed: u32::from(k == drop.end),
                    ..Estimate::default()
                });
                rec.on_command(&Command {
                    header: h,
                    ..Command::default()
                });
            }
            let streak = if dropped { k - drop.start + 1 } else { 0 };
            rec.on_truth(&Truth {
                header: h,
                applied_u: JointVec::from([1.0, 2.0]),
                deadline_miss: u32::from(dropped),
                hold_reason: if dropped {
                    HoldReason::Missing as u32
                } else {
                    HoldReason::Applied as u32
                },
                plant_state: match streak {
                    0 => PlantState::Normal as u32,
                    1..=10 => PlantState::Holding as u32,
                    _ => PlantState::Safe as u32,
                },
                invalid_streak: streak as u32,
                ..Truth::default()
            });
            if !dropped {
                let e = if (drop.end..drop.end + 50).contains(&k) {
                    after
                } else {
                    1e-6
                };
                rec.on_row(k, &row(s, k, e));
            }
        }
    }

    fn soak_run<'a>(
        records: &'a Recorder,
        plan: &'a FaultPlan,
        scenario: &'a Scenario,
        dir: &'a Path,
    ) -> SoakRun<'a> {
        SoakRun {
            records,
            plan,
            scenario,
            span: span(scenario, N),
            dir,
        }
    }

    /// Records equal, NaN (unknown) equal to NaN.
    fn same(a: &[TickRecord], b: &[TickRecord]) -> bool {
        format!("{a:?}") == format!("{b:?}")
    }

    #[test]
    fn a_ring_keeps_the_last_ticks_in_order_and_forgets_the_rest() {
        let s = scenario();
        let whole = recorded(&s, 1000..1020, 5e-4);
        let mut ring = Recorder::ring(800);
        assert!(ring.is_ring() && !ring.is_on());
        feed(&mut ring, &s, 1000..1020, 5e-4, N);
        let mut out = Vec::new();
        assert_eq!(ring.window(0, 100, &mut out), None, "long gone");
        assert_eq!(ring.window(2500, 3100, &mut out), Some(2500));
        assert_eq!(out.len(), 500);
        assert!(same(&out, &whole.records()[2500..3000]));
        // Cut at the oldest tick held.
        assert_eq!(ring.window(2000, 2300, &mut out), Some(2200));
        assert!(same(&out, &whole.records()[2200..2300]));
        // A tick older than the ring is dropped, not written over a newer one.
        ring.on_truth(&Truth {
            header: Header::new(100, 0),
            ..Truth::default()
        });
        ring.window(2900, 3000, &mut out);
        assert!(same(&out, &whole.records()[2900..3000]));
        // A jump forward clears the slots it passes: no tick a ring ago shows as this one's.
        ring.on_measurement(&Measurement {
            header: Header::new(3500, 0),
            ..Measurement::default()
        });
        assert_eq!(ring.window(3000, 3500, &mut out), Some(3000));
        assert!(out
            .iter()
            .all(|r| Topic::LOOP.iter().all(|&t| !r.arrived(t))));
    }

    #[test]
    fn a_soaks_hand_fault_is_analysed_over_its_window_of_the_ring_as_the_whole_run_would() {
        let s = scenario();
        let p = plan(
            &s,
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.1\nticks = 20\n",
        );
        let whole = FaultsReport::new(
            &p,
            &s,
            &recorded(&s, 1000..1020, 5e-4),
            SupervisorLog::default(),
            span(&s, N),
            false,
        );
        let expected = &whole.analysis.as_ref().unwrap().faults[0];
        let dir = tempfile::tempdir().unwrap();
        let mut ring = Recorder::ring(800);
        let mut sf = SoakFaults {
            pre_ticks: 100,
            post_ticks: 300,
            ..SoakFaults::new(800, s.h)
        };
        sf.order(p.faults[0]);
        sf.order(p.faults[0]); // An order's history seen again: one fault.
        feed(&mut ring, &s, 1000..1020, 5e-4, 1300);
        // The window [900, 1320) has not passed yet.
        assert_eq!(
            sf.analyse_due(&soak_run(&ring, &p, &s, dir.path()), 1300, false),
            0
        );
        feed(&mut ring, &s, 1000..1020, 5e-4, 1400);
        assert_eq!(
            sf.analyse_due(&soak_run(&ring, &p, &s, dir.path()), 1400, false),
            1
        );
        assert_eq!(sf.pending(), 0);
        let e = &sf.entries[0];
        for (got, want) in [
            (e.injected_tick, expected.injected_tick),
            (e.ended_tick.unwrap(), expected.ended_tick.unwrap()),
            (e.recovered_tick.unwrap(), expected.recovered_tick.unwrap()),
            (e.safe_state_ticks, expected.safe_state_ticks),
            (e.samples_lost.estimate, expected.samples_lost.estimate),
            (e.deadline_misses, expected.deadline_misses),
        ] {
            assert_eq!(got, want, "{e:#?}");
        }
        assert_eq!(e.detected_by, expected.detected_by);
        assert!(e.recovered && sf.all_recovered());
        assert_eq!(e.window_end_tick, 1320);

        // In the report: analysed, per fault, passed.
        let report = FaultsReport::new(&p, &s, &ring, SupervisorLog::default(), span(&s, N), false)
            .with_soak(SoakFaultsReport::of(&sf));
        let v = report.section();
        assert_eq!(v["analyzed"], true, "{v}");
        assert_eq!(v["passed"], true, "{v}");
        assert_eq!(v["faults"][0]["recovered_tick"], 1070, "{v}");
        assert!(
            v["scope"].as_str().unwrap().starts_with("soak: each fault"),
            "{v}"
        );
        let t = report.table();
        assert!(
            t.contains("1 analysed over their own windows (soak), 1 recovered"),
            "{t}"
        );
        assert!(
            t.lines()
                .any(|l| l.contains("drop observer") && l.contains("yes")),
            "{t}"
        );

        // A fault whose window is no longer in the ring is not analysed, and says why.
        let mut late = SoakFaults {
            pre_ticks: 100,
            post_ticks: 300,
            ..SoakFaults::new(800, s.h)
        };
        late.order(p.faults[0]);
        feed(&mut ring, &s, 1000..1020, 5e-4, N);
        late.analyse_due(&soak_run(&ring, &p, &s, dir.path()), N, true);
        assert!(late.entries.is_empty() && !late.all_recovered());
        assert!(
            late.not_analysed[0].1.contains("no longer"),
            "{:?}",
            late.not_analysed
        );
    }

    #[test]
    fn a_restarted_monitor_keeps_the_entries_its_predecessor_wrote_and_analyses_no_stale_window() {
        let s = scenario();
        let p = plan(
            &s,
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.1\nticks = 20\n[[fault]]\nkind = \"drop\"\ntarget = \"controller\"\nstart_s = 0.2\nticks = 5\n",
        );
        let dir = tempfile::tempdir().unwrap();
        let mut ring = Recorder::ring(800);
        let mut first = SoakFaults {
            pre_ticks: 100,
            post_ticks: 300,
            ..SoakFaults::new(800, s.h)
        }
        .with_log(dir.path(), false);
        first.order(p.faults[0]);
        feed(&mut ring, &s, 1000..1020, 5e-4, 1400);
        assert_eq!(
            first.analyse_due(&soak_run(&ring, &p, &s, dir.path()), 1400, false),
            1
        );
        let log = std::fs::read_to_string(dir.path().join(HAND_FAULTS_LOG)).unwrap();
        assert_eq!(log.lines().count(), 1, "{log}");

        // The respawned monitor (from tick 2500) reads the entry back; the orders' history
        // brings both faults again: the first is not analysed twice, and the second, whose
        // window had passed before this monitor began, is not analysed but said so.
        let mut second = SoakFaults {
            pre_ticks: 100,
            post_ticks: 300,
            ..SoakFaults::new(800, s.h)
        }
        .with_log(dir.path(), true);
        assert_eq!(second.entries, first.entries);
        second.order(p.faults[0]);
        second.order(p.faults[1]);
        assert_eq!(second.pending(), 1);
        let mut run = soak_run(&ring, &p, &s, dir.path());
        run.span.monitor_start = 2500;
        second.analyse_due(&run, 2900, false);
        assert_eq!(second.entries.len(), 1);
        assert_eq!(second.not_analysed.len(), 1);
        assert!(
            second.not_analysed[0]
                .1
                .contains("had passed when this monitor began"),
            "{:?}",
            second.not_analysed
        );
        // A new run's monitor starts a new log.
        let fresh = SoakFaults::new(800, s.h).with_log(dir.path(), false);
        assert!(fresh.entries.is_empty());
        assert_eq!(
            std::fs::read_to_string(dir.path().join(HAND_FAULTS_LOG)).unwrap(),
            ""
        );
    }

    #[test]
    fn the_recorder_reads_the_messages_and_the_rows() {
        let s = scenario();
        let mut rec = Recorder::new(4);
        let h = Header::new(1, 0);
        rec.on_estimate(&Estimate {
            header: h,
            status: EstimateStatus::Predicted as u32,
            missed: 70_000,
            ..Estimate::default()
        });
        rec.on_command(&Command {
            header: h,
            status: CommandStatus::StaleEstimate as u32,
            ..Command::default()
        });
        rec.on_truth(&Truth {
            header: h,
            applied_u: JointVec::from([f64::NAN, 0.0]),
            hold_reason: HoldReason::Rejected as u32,
            plant_state: PlantState::Safe as u32,
            ..Truth::default()
        });
        rec.on_row(1, &row(&s, 1, 2e-3));
        // Beyond the records: ignored, no panic.
        rec.on_truth(&Truth {
            header: Header::new(99, 0),
            ..Truth::default()
        });
        let r = rec.records()[1];
        assert!(r.arrived(Topic::Estimate) && r.arrived(Topic::Command) && r.arrived(Topic::Truth));
        assert!(!r.arrived(Topic::Measurement));
        assert_eq!(r.estimate, EstimateStatus::Predicted);
        assert_eq!(r.measurements_missed, u16::MAX);
        assert_eq!(r.command, CommandStatus::StaleEstimate);
        assert_eq!(r.hold, HoldReason::Rejected);
        assert_eq!(r.plant_state, PlantState::Safe);
        assert!(r.applied_nonfinite);
        assert!((f64::from(r.tracking_error) - 2e-3).abs() < 1e-9);
        let r0 = rec.records()[0];
        assert!(!r0.errors_known() && Topic::LOOP.iter().all(|&t| !r0.arrived(t)));

        // The loop latency comes through the tap.
        let mut none = ();
        Taps {
            soak: &mut none,
            records: &mut rec,
        }
        .value(Hist::Loop, 2, 30_000);
        assert!((rec.records()[2].loop_latency_us - 30.0).abs() < 0.05);
        assert!(!Recorder::off().is_on());
    }

    #[test]
    fn the_faults_section_the_table_and_the_windows_of_a_recovered_drop() {
        let s = scenario();
        let p = plan(
            &s,
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.1\nticks = 20\n",
        );
        let rec = recorded(&s, 1000..1020, 5e-4);
        let f = FaultsReport::new(&p, &s, &rec, SupervisorLog::default(), span(&s, N), false);
        assert_eq!(f.passed(), Some(true));
        let v = f.section();
        for key in [
            "plan",
            "source",
            "supervisor_log",
            "plant_died",
            "analyzed",
            "faults",
            "unexplained_gaps",
            "nonfinite_applied",
            "safe_state_ticks",
            "bounds_outside_faults",
            "all_recovered",
            "passed",
        ] {
            assert!(v.get(key).is_some(), "{key} in {v}");
        }
        assert_eq!(v["plan"], "drop");
        assert_eq!(v["source"], "plan.toml");
        assert_eq!(v["supervisor_log"]["present"], false);
        assert_eq!(v["plant_died"], Value::Null);
        assert_eq!(v["analyzed"], true);
        assert_eq!(v["passed"], true);
        assert_eq!(v["all_recovered"], true);
        assert_eq!(v["nonfinite_applied"], 0);
        assert_eq!(v["safe_state_ticks"], 10);
        assert_eq!(v["unexplained_gaps"]["total"], 0);
        assert_eq!(v["unexplained_gaps"]["per_topic"]["estimate"], 0);
        assert_eq!(v["bounds_outside_faults"]["held"], true);
        let o = &v["faults"][0];
        assert_eq!(o["kind"], "drop");
        assert_eq!(o["target"], "observer");
        assert_eq!(o["injected_tick"], 1000);
        assert_eq!(o["ended_tick"], 1020);
        assert_eq!(o["detected_by"], "plant");
        assert_eq!(o["detection_latency_ticks"], 0);
        // 50 ticks beyond the bounds after the drop: recovered 70 ticks after the injection.
        assert_eq!(o["recovered_tick"], 1070);
        assert_eq!(o["recovered"], true);
        assert_eq!(o["deadline_misses"], 20);
        assert_eq!(o["safe_state_ticks"], 10);
        assert_eq!(o["safe_entered_tick"], 1010);
        assert_eq!(o["safe_left_tick"], 1020);
        assert_eq!(o["observer_predicted_ticks"], 1);
        assert_eq!(o["samples_lost"]["estimate"], 20);
        assert_eq!(o["samples_lost"]["command"], 20);
        assert_eq!(o["window_end_tick"], N);

        let t = f.table();
        assert!(
            t.contains("plan \"drop\" (plan.toml): 1 fault(s), 1 recovered"),
            "{t}"
        );
        let line = t
            .lines()
            .find(|l| l.contains("drop observer"))
            .unwrap_or_else(|| panic!("{t}"));
        for cell in ["1000", "plant", "7.000", "5.00e-4", "20", "10", "40", "yes"] {
            assert!(line.contains(cell), "{cell} in {line}");
        }
        assert!(t.contains("outside the faults: bounds held"), "{t}");
        assert!(t.contains("faults   passed"), "{t}");

        let w = f.windows();
        assert_eq!(w.len(), 1);
        assert!((w[0].start_s - 0.1).abs() < 1e-12 && (w[0].end_s - 0.107).abs() < 1e-12);
        assert_eq!(w[0].label, "fault 0: drop observer");

        // Not recovered by the end: the run fails, and the table says no.
        let rec = recorded(&s, 1000..1020, 5e-4);
        let p = plan(
            &s,
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.1\nticks = 20\n\
             [[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.1025\nticks = 1\nextra_us = 5\n",
        );
        let f = FaultsReport::new(&p, &s, &rec, SupervisorLog::default(), span(&s, N), false);
        assert_eq!(f.passed(), Some(false));
        let t = f.table();
        assert!(
            t.lines()
                .any(|l| l.contains("drop observer") && l.ends_with("no")),
            "{t}"
        );
        assert!(
            t.contains("note: not recovered by the end of its window"),
            "{t}"
        );
        assert!(t.contains("faults   FAILED: 1 of 2 not recovered"), "{t}");
    }

    #[test]
    fn a_dead_plant_and_soak_mode_are_said_so() {
        let s = scenario();
        let p = plan(
            &s,
            "[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nstart_s = 0.1\n",
        );
        let line = |e: SupervisorEventKind| SupervisorEvent {
            t_ns: 0,
            tick: Some(1001),
            process: Role::Plant,
            event: e,
        };
        let log = SupervisorLog {
            present: true,
            events: vec![line(SupervisorEventKind::Exited {
                status: "signal 9 (SIGKILL)".into(),
                expected: false,
            })],
            malformed: 1,
            error: None,
        };
        let rec = recorded(&s, 0..0, 0.0);
        let f = FaultsReport::new(&p, &s, &rec, log, span(&s, 1001), true);
        assert_eq!(f.passed(), Some(false));
        let v = f.section();
        assert_eq!(v["plant_died"]["tick"], 1001);
        assert_eq!(v["plant_died"]["status"], "signal 9 (SIGKILL)");
        assert_eq!(v["plant_died"]["source"], "supervisor.jsonl");
        assert_eq!(v["supervisor_log"]["malformed_lines"], 1);
        let note = v["faults"][0]["note"].as_str().unwrap();
        assert!(
            note.contains("the plant died: the run ended at tick 1001"),
            "{note}"
        );
        assert!(
            f.table().contains(
                "the plant died at tick 1001: signal 9 (SIGKILL) (from supervisor.jsonl)"
            ),
            "{}",
            f.table()
        );
        // Without the log, the monitor's own finding.
        let f = FaultsReport::new(&p, &s, &rec, SupervisorLog::default(), span(&s, 1001), true);
        assert_eq!(f.section()["plant_died"]["source"], "monitor");

        let f = FaultsReport::new(
            &p,
            &s,
            &Recorder::off(),
            SupervisorLog::default(),
            span(&s, N),
            false,
        );
        assert_eq!(f.passed(), None);
        assert_eq!(f.section()["analyzed"], false);
        assert!(f.windows().is_empty());
        assert!(
            f.table().contains("not analysed in soak mode"),
            "{}",
            f.table()
        );
    }

    #[test]
    fn the_supervisor_log_is_read_from_the_run_directory() {
        let dir = tempfile::tempdir().unwrap();
        let log = SupervisorLog::read(dir.path());
        assert!(!log.present && log.events.is_empty() && log.error.is_none());
        let e = SupervisorEvent {
            t_ns: 7,
            tick: Some(3),
            process: Role::Observer,
            event: SupervisorEventKind::Continued { fault: 0 },
        };
        let text = format!("{}\n{{\"t_ns\": 1", serde_json::to_string(&e).unwrap());
        std::fs::write(dir.path().join(SUPERVISOR_LOG), text).unwrap();
        let log = SupervisorLog::read(dir.path());
        assert!(log.present);
        assert_eq!(log.events, vec![e]);
        assert_eq!(log.malformed, 1);
        assert!(log.plant_exit().is_none());
    }
}
