//! The live status ([`nmpc_msgs::status::Status`]): what the monitor publishes on
//! `<run>/status` every [`PUBLISH_EVERY_NS`] for `launch top` and other viewers.
//!
//! [`Live`] is fed like the soak's intervals: every value the [`Timing`](crate::timing::Timing)
//! records (a [`TickValues`] tap), every truth and every assembled row. The "last second"
//! figures are a ring of ten 100 ms slices by arrival time (a viewer's second, not a tick
//! interval); the whole-run latencies are the [`Timing`](crate::timing::Timing)'s own
//! histograms. Once a second it reads the run's processes (iceoryx2's node list for the pids
//! and liveness, `/proc/PID/stat` and `statm` for state, CPU and memory), and every publish
//! it reads what the launcher appended to `supervisor.jsonl` (faults, exits, restarts).
//!
//! Memory is fixed after the start (the slices' histograms, one status); nothing here is on
//! the loop's path: the monitor is not in the loop, and a publish is one `send_copy` of a
//! 1.1 kB message.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use nmpc_core::faults::{SupervisorEvent, SupervisorEventKind, SUPERVISOR_LOG};
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::scenario::Bounds;
use nmpc_core::Role;
use nmpc_core::Row;
use nmpc_msgs::iceoryx2::node::Node;
use nmpc_msgs::status::{
    EventKind, EventRow, Percentiles, ProcState, ProcessRow, RunPhase, Status, StatusPublisher,
    NONE, STATUS_PROCESSES,
};
use nmpc_msgs::{HoldReason, NodeLiveness, PlantState, RunId, Svc, TickKind, Truth};
use tracing::warn;

use crate::timing::Timing;
use nmpc_analysis::hist::{Hist, TickValues};

/// How often the status is published, ns (10 Hz).
pub const PUBLISH_EVERY_NS: u64 = 100_000_000;

/// Slices of the last second.
const SLICES: usize = 10;

/// The length of a slice, ns.
const SLICE_NS: u64 = 1_000_000_000 / SLICES as u64;

/// How often the process table is read, ns.
const PROCESSES_EVERY_NS: u64 = 1_000_000_000;

/// The latencies of the view, in [`Status`] order: loop, the three hops, wake lateness.
const VIEWED: [Hist; 5] = [
    Hist::Loop,
    Hist::HopMeasurementObserver,
    Hist::HopEstimateController,
    Hist::HopCommandPlant,
    Hist::WakeLateness,
];

fn viewed_index(h: Hist) -> Option<usize> {
    VIEWED.iter().position(|v| *v == h)
}

/// Largest value of the last-second histograms, ns (larger ones are counted as this).
const SLICE_HIGHEST_NS: u64 = 60_000_000_000;

fn slice_hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, SLICE_HIGHEST_NS, 2).expect("valid bounds")
}

/// Percentiles of `h` (zeros when it is empty).
pub fn percentiles(h: &Histogram<u64>) -> Percentiles {
    if h.is_empty() {
        return Percentiles::default();
    }
    Percentiles {
        count: h.len(),
        p50_ns: h.value_at_quantile(0.5),
        p99_ns: h.value_at_quantile(0.99),
        p99_9_ns: h.value_at_quantile(0.999),
        max_ns: h.max(),
    }
}

/// One 100 ms slice of arrivals.
struct Slice {
    hists: [Histogram<u64>; 5],
    misses: u64,
    ticks: u64,
    errors: [f64; 3],
}

impl Slice {
    fn new() -> Self {
        Self {
            hists: std::array::from_fn(|_| slice_hist()),
            misses: 0,
            ticks: 0,
            errors: [0.0; 3],
        }
    }

    fn clear(&mut self) {
        for h in &mut self.hists {
            h.reset();
        }
        self.misses = 0;
        self.ticks = 0;
        self.errors = [0.0; 3];
    }
}

/// A NaN-keeping max (a NaN error stays visible).
fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
    }
}

/// The three errors of a row: max over the joints of `|q - q_r|`, `|q^ - q|`, `|v^ - q'|`.
pub fn row_errors(r: &Row<MAX_JOINTS>) -> [f64; 3] {
    let mut e = [0.0f64; 3];
    for i in 0..MAX_JOINTS {
        e[0] = nan_max(e[0], (r.q[i] - r.qr[i]).abs());
        e[1] = nan_max(e[1], (r.qhat[i] - r.q[i]).abs());
        e[2] = nan_max(e[2], (r.dqhat[i] - r.dq[i]).abs());
    }
    e
}

/// What the figures of one status are built from, beside [`Live`]'s own.
pub struct Snapshot<'a> {
    /// Where the run is.
    pub phase: RunPhase,
    /// The whole run's histograms (none before the start).
    pub timing: Option<&'a Timing>,
    /// Deadlines missed so far.
    pub misses: u64,
    /// Loop samples lost so far.
    pub lost: u64,
}

/// The process table's source: pids from iceoryx2's node list, the rest from `/proc`.
struct Processes {
    run: RunId,
    rows: [ProcessRow; STATUS_PROCESSES],
    /// utime + stime at the last read, clock ticks, per process.
    cpu_ticks: [Option<(u32, u64)>; STATUS_PROCESSES],
    last_read_ns: u64,
    clk_tck: f64,
    page: u64,
}

impl Processes {
    fn new(run: &RunId) -> Self {
        // SAFETY: sysconf has no preconditions.
        let (clk, page) = unsafe {
            (
                libc::sysconf(libc::_SC_CLK_TCK),
                libc::sysconf(libc::_SC_PAGESIZE),
            )
        };
        Self {
            run: run.clone(),
            rows: [ProcessRow::default(); STATUS_PROCESSES],
            cpu_ticks: [None; STATUS_PROCESSES],
            last_read_ns: 0,
            clk_tck: if clk > 0 { clk as f64 } else { 100.0 },
            page: if page > 0 { page as u64 } else { 4096 },
        }
    }

    /// Reads the table if a second has passed.
    fn refresh(&mut self, now_ns: u64) {
        if now_ns.saturating_sub(self.last_read_ns) < PROCESSES_EVERY_NS {
            return;
        }
        let dt_s = (now_ns - self.last_read_ns) as f64 / 1e9;
        let first = self.last_read_ns == 0;
        self.last_read_ns = now_ns;
        let Ok(nodes) = nmpc_msgs::list_nodes(&self.run) else {
            return;
        };
        for p in Role::PROCESSES {
            let i = p.index();
            let alive = nodes
                .iter()
                .find(|n| n.name.as_deref() == Some(p.name()) && n.liveness == NodeLiveness::Alive);
            let row = &mut self.rows[i];
            let Some(pid) = alive
                .and_then(|n| n.pid)
                .and_then(|p| u32::try_from(p).ok())
            else {
                row.state = ProcState::Gone as u32;
                row.cpu_permille = 0;
                continue;
            };
            row.pid = pid;
            match read_stat(pid) {
                Some((state, ticks)) => {
                    row.state = if state == 'T' || state == 't' {
                        ProcState::Stopped
                    } else {
                        ProcState::Running
                    } as u32;
                    row.cpu_permille = match self.cpu_ticks[i] {
                        Some((before_pid, before)) if before_pid == pid && !first && dt_s > 0.0 => {
                            let s = ticks.saturating_sub(before) as f64 / self.clk_tck;
                            (s / dt_s * 1000.0).round() as u32
                        }
                        _ => 0,
                    };
                    self.cpu_ticks[i] = Some((pid, ticks));
                }
                None => row.state = ProcState::Gone as u32,
            }
            row.rss_bytes = read_rss_pages(pid).map_or(0, |pages| pages * self.page);
        }
    }
}

/// `(state, utime + stime)` of `/proc/PID/stat`.
fn read_stat(pid: u32) -> Option<(char, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name is in parentheses and may hold spaces: split after the last ')'.
    let rest = &text[text.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let state = fields.first()?.chars().next()?;
    // Fields 14 and 15 of stat are the 12th and 13th after the command.
    let utime: u64 = fields.get(11)?.parse().ok()?;
    let stime: u64 = fields.get(12)?.parse().ok()?;
    Some((state, utime + stime))
}

/// Resident pages of `/proc/PID/statm`.
fn read_rss_pages(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    text.split_whitespace().nth(1)?.parse().ok()
}

/// Follows the launcher's `supervisor.jsonl` as it grows (complete lines only).
struct LogTail {
    path: PathBuf,
    offset: u64,
    partial: Vec<u8>,
}

impl LogTail {
    fn new(dir: &Path) -> Self {
        Self {
            path: dir.join(SUPERVISOR_LOG),
            offset: 0,
            partial: Vec::new(),
        }
    }

    /// The events appended since the last call.
    fn read_new(&mut self) -> Vec<SupervisorEvent> {
        let mut out = Vec::new();
        let Ok(mut f) = File::open(&self.path) else {
            return out;
        };
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return out;
        }
        let mut buf = Vec::new();
        let Ok(n) = f.read_to_end(&mut buf) else {
            return out;
        };
        self.offset += n as u64;
        self.partial.extend_from_slice(&buf);
        while let Some(end) = self.partial.iter().position(|b| *b == b'\n') {
            let line: Vec<u8> = self.partial.drain(..=end).collect();
            if let Ok(e) = serde_json::from_slice::<SupervisorEvent>(&line) {
                out.push(e);
            }
        }
        out
    }
}

/// The status row of a supervision event.
pub fn event_row(e: &SupervisorEvent) -> EventRow {
    let (kind, fault) = match &e.event {
        SupervisorEventKind::Injected { fault, .. } => (EventKind::Injected, *fault as u64),
        SupervisorEventKind::Continued { fault } => (EventKind::Continued, *fault as u64),
        SupervisorEventKind::Exited { .. } => (EventKind::Exited, NONE),
        SupervisorEventKind::Restarted { .. } => (EventKind::Restarted, NONE),
        SupervisorEventKind::NotRestarted { .. } => (EventKind::NotRestarted, NONE),
        SupervisorEventKind::Cleaned { .. } => (EventKind::Cleaned, NONE),
        SupervisorEventKind::Ordered {
            fault, start_tick, ..
        } => {
            return EventRow {
                tick: *start_tick,
                fault: *fault as u64,
                kind: EventKind::Ordered as u32,
                process: e.process.index() as u32,
            }
        }
        #[allow(unreachable_patterns)]
        _ => (EventKind::Other, NONE),
    };
    EventRow {
        tick: e.tick.unwrap_or(NONE),
        fault,
        kind: kind as u32,
        process: e.process.index() as u32,
    }
}

/// The monitor's live status: accumulates and publishes.
pub struct Live {
    publisher: Option<StatusPublisher>,
    status: Status,
    slices: Vec<Slice>,
    /// Index (ns / 100 ms) of the slice now being filled.
    slice_no: u64,
    scratch: Histogram<u64>,
    next_publish_ns: u64,
    bounds: Bounds,
    processes: Processes,
    log: LogTail,
    send_failed: bool,
}

impl Live {
    /// The monitor's status publisher for `run` (none, with a warning, when the service
    /// cannot be made: the run goes on unwatched). `dir` holds the launcher's log.
    pub fn new(
        node: &Node<Svc>,
        run: &RunId,
        bounds: Bounds,
        faults_planned: usize,
        dir: &Path,
    ) -> Self {
        let publisher = match StatusPublisher::create(node, run) {
            Ok(p) => Some(p),
            Err(e) => {
                warn!("no live status for viewers (launch top): {e}");
                None
            }
        };
        Self::with(publisher, run, bounds, faults_planned, dir)
    }

    /// A live status that publishes nothing (a monitor that never saw a start).
    pub fn off(bounds: Bounds) -> Self {
        let run = RunId::new("off").expect("valid id");
        let mut live = Self::with(None, &run, bounds, 0, Path::new("/nonexistent"));
        live.next_publish_ns = u64::MAX;
        live
    }

    fn with(
        publisher: Option<StatusPublisher>,
        run: &RunId,
        bounds: Bounds,
        faults_planned: usize,
        dir: &Path,
    ) -> Self {
        let status = Status {
            bounds: [
                bounds.tracking_error_rad,
                bounds.observer_angle_error_rad,
                bounds.observer_velocity_error_rad_s,
            ],
            bounds_ok: 1,
            faults_planned: faults_planned as u64,
            ..Status::default()
        };
        Self {
            publisher,
            status,
            slices: (0..SLICES).map(|_| Slice::new()).collect(),
            slice_no: 0,
            scratch: slice_hist(),
            next_publish_ns: 0,
            bounds,
            processes: Processes::new(run),
            log: LogTail::new(dir),
            send_failed: false,
        }
    }

    /// The status as it stands (the fields of the last publish and the counters since).
    pub fn status(&self) -> &Status {
        &self.status
    }

    /// The run's start: t0, period, ticks, mode.
    pub fn on_start(&mut self, t0_ns: u64, period_ns: u64, ticks: u64, mode: u32) {
        self.status.t0_ns = t0_ns;
        self.status.period_ns = period_ns;
        self.status.ticks_planned = ticks;
        self.status.mode = mode;
    }

    fn slice(&mut self) -> &mut Slice {
        &mut self.slices[(self.slice_no % SLICES as u64) as usize]
    }

    /// Truth `k` arrived (once per tick).
    pub fn on_truth(&mut self, t: &Truth) {
        let s = &mut self.status;
        s.ticks_done = s.ticks_done.max(t.header.seq + 1);
        s.header.sample_time_ns = s.header.sample_time_ns.max(t.header.sample_time_ns);
        let hold = HoldReason::from_u32(t.hold_reason);
        if hold != HoldReason::Applied {
            s.holds += 1;
        }
        if t.header.kind == TickKind::Skipped as u32 || hold == HoldReason::Skipped {
            s.skipped += 1;
        }
        let state = PlantState::from_u32(t.plant_state);
        if state == PlantState::Safe {
            s.safe_ticks += 1;
        }
        s.plant_state = state as u32;
        let miss = t.is_miss();
        let slice = self.slice();
        slice.ticks += 1;
        if miss {
            slice.misses += 1;
        }
    }

    /// Row `k` was assembled.
    pub fn on_row(&mut self, row: &Row<MAX_JOINTS>) {
        let e = row_errors(row);
        let in_window = row.t >= self.bounds.window_start_s && row.t <= self.bounds.window_end_s;
        let s = &mut self.status;
        if in_window {
            for (run, x) in s.errors_run.iter_mut().zip(e) {
                *run = nan_max(*run, x);
            }
            if !(e[0] <= s.bounds[0] && e[1] <= s.bounds[1] && e[2] <= s.bounds[2]) {
                s.bounds_ok = 0;
            }
        }
        let slice = self.slice();
        for (last, x) in slice.errors.iter_mut().zip(e) {
            *last = nan_max(*last, x);
        }
    }

    /// Moves the slice ring on to `now_ns`, clearing the slices it enters.
    fn advance(&mut self, now_ns: u64) {
        let no = (now_ns / SLICE_NS).max(self.slice_no);
        let steps = (no - self.slice_no).min(SLICES as u64);
        for j in 1..=steps {
            let i = ((self.slice_no + j) % SLICES as u64) as usize;
            self.slices[i].clear();
        }
        self.slice_no = no;
    }

    /// Publishes a status if one is due at `now_ns`.
    pub fn maybe_publish(&mut self, now_ns: u64, snap: &Snapshot<'_>) {
        if now_ns < self.next_publish_ns {
            return;
        }
        self.next_publish_ns = now_ns + PUBLISH_EVERY_NS;
        self.advance(now_ns);
        self.fill(now_ns, snap);
        let Some(p) = &mut self.publisher else {
            return;
        };
        if let Err(e) = p.publish(self.status) {
            if !self.send_failed {
                warn!("publishing the live status failed (further failures not logged): {e}");
                self.send_failed = true;
            }
        }
    }

    /// Fills the status's figures (the counters are kept as they come).
    pub fn fill(&mut self, now_ns: u64, snap: &Snapshot<'_>) {
        for e in self.log.read_new() {
            if let SupervisorEventKind::Restarted { .. } = e.event {
                self.processes.rows[e.process.index()].restarts += 1;
            }
            self.status.push_event(event_row(&e));
        }
        self.processes.refresh(now_ns);
        let s = &mut self.status;
        s.phase = snap.phase as u32;
        s.misses = snap.misses;
        s.lost = snap.lost;
        s.processes = self.processes.rows;
        if let Some(t) = snap.timing {
            s.loop_run = percentiles(t.hist(Hist::Loop));
            for (i, h) in VIEWED[1..4].iter().enumerate() {
                s.hops_run[i] = percentiles(t.hist(*h));
            }
            s.wake_run = percentiles(t.hist(Hist::WakeLateness));
        }
        let mut last = [Percentiles::default(); 5];
        for (i, out) in last.iter_mut().enumerate() {
            self.scratch.reset();
            for sl in &self.slices {
                // Same bounds: adding cannot fail.
                let _ = self.scratch.add(&sl.hists[i]);
            }
            *out = percentiles(&self.scratch);
        }
        s.loop_last = last[0];
        s.hops_last = [last[1], last[2], last[3]];
        s.wake_last = last[4];
        s.misses_last = self.slices.iter().map(|x| x.misses).sum();
        s.ticks_last = self.slices.iter().map(|x| x.ticks).sum();
        s.errors_last = self.slices.iter().fold([0.0; 3], |a, x| {
            [
                nan_max(a[0], x.errors[0]),
                nan_max(a[1], x.errors[1]),
                nan_max(a[2], x.errors[2]),
            ]
        });
    }
}

impl TickValues for Live {
    #[inline]
    fn value(&mut self, h: Hist, _k: u64, ns: u64) {
        if let Some(i) = viewed_index(h) {
            self.slice().hists[i].saturating_record(ns.max(1));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::Header;

    fn bounds() -> Bounds {
        Bounds {
            window_start_s: 0.5,
            window_end_s: 10.0,
            tracking_error_rad: 1e-3,
            observer_angle_error_rad: 1e-3,
            observer_velocity_error_rad_s: 1e-2,
            divergence_limit: 1e8,
        }
    }

    fn truth(k: u64, miss: bool) -> Truth {
        let mut t = Truth {
            header: Header::new(k, k * 100_000),
            ..Truth::default()
        };
        t.deadline_miss = u32::from(miss);
        if miss {
            t.hold_reason = HoldReason::Missing as u32;
            t.plant_state = PlantState::Holding as u32;
        }
        t
    }

    #[test]
    fn the_last_second_forgets_and_the_run_keeps() {
        let mut live = Live::off(bounds());
        let mut timing = Timing::new(100_000, 100_000);
        let mut t = truth(0, false);
        t.wake_lateness_ns = 7_000;
        timing.on_truth(&t);
        let snap = |phase| Snapshot {
            phase,
            timing: Some(&timing),
            misses: 3,
            lost: 0,
        };
        let t0 = 10 * PUBLISH_EVERY_NS;
        live.advance(t0);
        for k in 0..100 {
            live.value(Hist::Loop, k, 15_000 + k * 10);
            live.on_truth(&truth(k, k % 50 == 0));
        }
        live.fill(t0, &snap(RunPhase::Running));
        let s = *live.status();
        assert_eq!(s.ticks_done, 100);
        assert_eq!(s.ticks_last, 100);
        assert_eq!(s.misses_last, 2);
        assert_eq!(s.holds, 2);
        assert_eq!(s.loop_last.count, 100);
        assert!(
            (15_000..15_700).contains(&s.loop_last.p50_ns),
            "{}",
            s.loop_last.p50_ns
        );
        assert_eq!(s.wake_run.count, 1);
        assert_eq!(s.wake_run.max_ns / 100, 70);
        assert_eq!(s.misses, 3);
        assert_eq!(RunPhase::from_u32(s.phase), RunPhase::Running);
        // Half a second later the slice is still in the window; 1.1 s later it is gone.
        live.advance(t0 + 5 * PUBLISH_EVERY_NS);
        live.fill(t0, &snap(RunPhase::Running));
        assert_eq!(live.status().ticks_last, 100);
        live.advance(t0 + 11 * PUBLISH_EVERY_NS);
        live.fill(t0, &snap(RunPhase::Running));
        assert_eq!(live.status().ticks_last, 0);
        assert_eq!(live.status().loop_last.count, 0);
        assert_eq!(live.status().ticks_done, 100);
    }

    #[test]
    fn errors_count_against_the_bounds_only_in_the_window() {
        let mut live = Live::off(bounds());
        let mut r = Row::<MAX_JOINTS>::zeros(0.1);
        r.q[0] = 0.5; // far out, but before the window
        live.on_row(&r);
        assert_eq!(live.status().bounds_ok, 1);
        assert_eq!(live.status().errors_run[0], 0.0);
        r.t = 0.6;
        r.q[0] = 2e-3;
        live.on_row(&r);
        let s = live.status();
        assert_eq!(s.bounds_ok, 0);
        assert_eq!(s.errors_run[0], 2e-3);
        assert_eq!(row_errors(&r)[0], 2e-3);
    }

    #[test]
    fn a_growing_log_is_read_line_by_line() {
        let d = tempfile::tempdir().unwrap();
        let mut tail = LogTail::new(d.path());
        assert!(tail.read_new().is_empty());
        let ev = |tick| SupervisorEvent {
            t_ns: 1,
            tick: Some(tick),
            process: Role::Controller,
            event: SupervisorEventKind::Restarted { attempt: 1, pid: 9 },
        };
        let line = |e: &SupervisorEvent| serde_json::to_string(e).unwrap() + "\n";
        let a = line(&ev(5));
        let b = line(&ev(7));
        std::fs::write(d.path().join(SUPERVISOR_LOG), format!("{a}{}", &b[..10])).unwrap();
        let got = tail.read_new();
        assert_eq!(got, vec![ev(5)]);
        std::fs::write(d.path().join(SUPERVISOR_LOG), format!("{a}{b}")).unwrap();
        assert_eq!(tail.read_new(), vec![ev(7)]);
        let row = event_row(&ev(7));
        assert_eq!(EventKind::from_u32(row.kind), EventKind::Restarted);
        assert_eq!(row.process, Role::Controller.index() as u32);
    }

    #[test]
    fn proc_stat_is_parsed_for_this_process() {
        let (state, ticks) = read_stat(std::process::id()).expect("own stat");
        assert!(state == 'R' || state == 'S', "{state}");
        let _ = ticks;
        assert!(read_rss_pages(std::process::id()).unwrap() > 0);
    }
}
