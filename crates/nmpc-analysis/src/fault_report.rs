//! What the faults of a run did: one [`FaultOutcome`] per fault of the plan and the run-level
//! checks, from the monitor's per-tick records ([`TickRecord`]) and the launcher's
//! supervision log ([`SupervisorEvent`]). Pure: no IPC, no clock, no I/O.
//!
//! # Definitions
//!
//! For fault `i` of the plan (sorted by start):
//!
//! - **injected tick**: the tick of the launcher's `injected` event for a kill or a stop (the
//!   planned `start_tick` when the log has none), moved back over the ticks just before it at
//!   which the target was already silent (its output missing or the plant missing its
//!   command), but never before the planned start: the launcher's record can come late; the planned `start_tick` for the faults the
//!   target injects itself (delay, drop, corrupt: exact in ticks). The launcher's events are
//!   placed on the loop's ticks by time: the tick the plant was in when the event happened
//!   (its last wake-up at or before the event's `t_ns`), which is the launcher's logged tick
//!   (the one *due* then) unless the plant ran late.
//! - **window**: `[injected tick, next fault's injected tick)`, the last fault's to the end of
//!   the run (the ticks the plant completed). Every per-fault count is over the window.
//! - **ended tick**: when the fault's own action is over. Stop: the `continued` event's tick
//!   (SIGCONT; the planned end without a record). Delay, drop, corrupt: `start + ticks`.
//!   Kill: the first tick after the injection at which the target's output is back: the first
//!   estimate (observer) or command (controller) marked as a restarted process's
//!   (`Restarted`, `Resumed`), else the first one at or after the launcher's `restarted`
//!   event; for the monitor, the `restarted` event's tick (else the first tick the monitor
//!   saw). `None` if it never came back (a killed plant never does).
//! - **detected**: the first tick at or after the injection (in the window) at which some
//!   process reported something: the observer (estimate `Predicted`, or measurements missed
//!   before it), the controller (command `StaleEstimate` or `InvalidEstimate`), the plant
//!   (a deadline miss, a hold, or its safe state), the launcher (an unexpected `exited`
//!   event of the target), or else the monitor itself (a sample missing from a topic). The
//!   earliest wins; within one tick: the plant when the finding is its own (it notices at the
//!   tick itself, in real time), then observer, controller (a stale estimate is rejected
//!   late by definition), the plant holding on a rejected command, launcher, monitor.
//! - **recovered tick**: the first tick `r` of the window, `r >= ended tick`, from which on
//!   the plant stays out of its safe state and the errors stay within the scenario's bounds
//!   (`tracking_error_rad`, `observer_angle_error_rad`, `observer_velocity_error_rad_s`;
//!   checked where the scenario checks them, in its bounds window; a non-finite error is
//!   never within) for `min(`[`CONFIRM_TICKS`]`, window end - r)` ticks with known errors.
//!   Ticks whose errors are unknown (no row: truth or estimate missing) do not count against
//!   it, but `r` itself is a tick with known errors. Without such a stretch the fault did not
//!   recover and `recovered_tick` is `None`. A relapse after the confirmed stretch is not
//!   this fault's: it shows as a violation of the bounds outside the faults (below). The ticks
//!   of a safe-state episode that the plant's own stall led into (skipped ticks among the
//!   ticks without a valid command before it: the host's doing, counted as a timing stall)
//!   neither break nor confirm a recovery.
//! - A killed plant never recovers: the run ended with it.
//! - **safe state entered / left**: the first tick of the window with the plant in its safe
//!   state, and the first tick after it with the plant out of it.
//!
//! Run level:
//!
//! - **disturbed span** of a fault: `[injected, recovered)`, or the whole window when it did
//!   not recover. Outside every disturbed span the loop must be clean:
//! - **unexplained gaps**: ticks missing from a topic outside every disturbed span and
//!   outside the ticks a restarted monitor missed before it started (`[0, monitor_start)`):
//!   0 in a good run.
//! - **bounds outside faults**: the bounds held on every tick with known errors of the
//!   scenario's bounds window outside every disturbed span. A safe-state episode outside
//!   them is a **timing stall** (no fault explains it: the machine stalled the loop for 1 ms
//!   or more); violations within [`STALL_ATTRIBUTION_TICKS`] after one are counted apart
//!   (`violating_after_timing_stalls`) from the rest (`unattributed_violating_ticks`). Both
//!   fail the run: the bounds did not hold; the split says whose doing it was.
//! - **non-finite applied torques**: truths whose applied torque is not finite (a NaN that
//!   reached the integrator): 0 in a good run.
//! - **safe-state ticks**: over the whole run.

use serde::{Deserialize, Serialize};

use nmpc_core::faults::{
    Fault, FaultAction, FaultKind, FaultOutcome, FaultPlan, SamplesLost, SupervisorEvent,
    SupervisorEventKind,
};
use nmpc_core::row::Row;
use nmpc_core::scenario::Bounds;
pub use nmpc_core::status::{CommandStatus, EstimateStatus, HoldReason, PlantState};
use nmpc_core::topology::Topic;
use nmpc_core::Role;

/// A recovery counts once at least this many ticks with known errors (or the rest of the
/// window, if shorter) confirm it: 0.1 s at 10 kHz.
pub const CONFIRM_TICKS: u64 = 1000;

/// At most this many unexplained-gap ticks are listed; the counts are exact.
pub const GAP_LIST_LIMIT: usize = 100;

/// A loop topic's bit in [`TickRecord`]'s arrival mask.
#[inline]
fn bit(topic: Topic) -> u8 {
    1 << topic as u8
}

/// What the monitor knows of one tick (32 bytes; one per tick of the run, preallocated).
///
/// The statuses mean something only when their topic arrived ([`TickRecord::arrived`]); the
/// errors are NaN when unknown (no row for the tick) and `+inf` when the row had a
/// non-finite value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    arrived: u8,
    /// Truth `k`: command `k` missed its deadline.
    pub deadline_miss: bool,
    /// Truth `k`: its applied torque had a non-finite entry.
    pub applied_nonfinite: bool,
    /// Truth `k`: why the torque was held.
    pub hold: HoldReason,
    /// Truth `k`: the plant's state.
    pub plant_state: PlantState,
    /// Estimate `k`: how it was made.
    pub estimate: EstimateStatus,
    /// Estimate `k`: measurements missing just before it (predicted over; saturated).
    pub measurements_missed: u16,
    /// Command `k`: what the controller made of estimate `k`.
    pub command: CommandStatus,
    /// max_i |q_i - qr_i|, rad.
    pub tracking_error: f32,
    /// max_i |q^_i - q_i|, rad.
    pub observer_angle_error: f32,
    /// max_i |v^_i - q'_i|, rad/s.
    pub observer_velocity_error: f32,
    /// The loop latency recorded for tick `k`, us (NaN when unknown).
    pub loop_latency_us: f32,
    /// Truth `k`: how late the plant woke for tick `k`, us (NaN when unknown).
    pub wake_lateness_us: f32,
}

impl Default for TickRecord {
    fn default() -> Self {
        Self::UNKNOWN
    }
}

/// max_i |x_i|, `+inf` if any entry is not finite.
fn max_abs(v: impl Iterator<Item = f64>) -> f32 {
    v.fold(0.0f32, |m, x| {
        if x.is_finite() {
            m.max(x.abs() as f32)
        } else {
            f32::INFINITY
        }
    })
}

impl TickRecord {
    /// The bytes of one record (what a fault run's memory limit counts).
    pub const BYTES: u64 = std::mem::size_of::<TickRecord>() as u64;

    /// Nothing known.
    pub const UNKNOWN: Self = Self {
        arrived: 0,
        deadline_miss: false,
        applied_nonfinite: false,
        hold: HoldReason::Applied,
        plant_state: PlantState::Normal,
        estimate: EstimateStatus::Corrected,
        measurements_missed: 0,
        command: CommandStatus::Valid,
        tracking_error: f32::NAN,
        observer_angle_error: f32::NAN,
        observer_velocity_error: f32::NAN,
        loop_latency_us: f32::NAN,
        wake_lateness_us: f32::NAN,
    };

    /// True when the monitor got `topic`'s sample of this tick.
    #[inline]
    pub fn arrived(&self, topic: Topic) -> bool {
        self.arrived & bit(topic) != 0
    }

    /// Notes that `topic`'s sample of this tick arrived.
    #[inline]
    pub fn mark(&mut self, topic: Topic) {
        self.arrived |= bit(topic);
    }

    /// Sets the errors from the tick's row.
    #[inline]
    pub fn set_row<const N: usize>(&mut self, row: &Row<N>) {
        self.tracking_error = max_abs((0..N).map(|i| row.q[i] - row.qr[i]));
        self.observer_angle_error = max_abs((0..N).map(|i| row.qhat[i] - row.q[i]));
        self.observer_velocity_error = max_abs((0..N).map(|i| row.dqhat[i] - row.dq[i]));
    }

    /// True when the tick's errors are known (it has a row).
    #[inline]
    pub fn errors_known(&self) -> bool {
        !(self.tracking_error.is_nan()
            || self.observer_angle_error.is_nan()
            || self.observer_velocity_error.is_nan())
    }

    /// True when the errors are known and within `b` (not checking the bounds window).
    fn within(&self, b: &Bounds) -> bool {
        self.errors_known()
            && f64::from(self.tracking_error) <= b.tracking_error_rad
            && f64::from(self.observer_angle_error) <= b.observer_angle_error_rad
            && f64::from(self.observer_velocity_error) <= b.observer_velocity_error_rad_s
    }

    /// True when the plant said it was in its safe state.
    fn safe(&self) -> bool {
        self.arrived(Topic::Truth) && self.plant_state == PlantState::Safe
    }

    /// The process that reported something wrong at this tick. The plant first, when the
    /// finding is its own (a missing, non-finite, out-of-range or stale command: it notices
    /// at tick `k` itself, in real time); then the observer (it rejects measurement `k` when
    /// it gets it), then the controller (a rejected estimate `k`: possibly much later, a stale
    /// estimate is late by definition, so it never outranks the plant's miss of the same tick).
    /// A hold because the controller rejected command `k` is the controller's finding.
    fn reported_by(&self) -> Option<Role> {
        if self.arrived(Topic::Truth)
            && (self.deadline_miss
                || matches!(
                    self.hold,
                    HoldReason::Missing
                        | HoldReason::Skipped
                        | HoldReason::NotFinite
                        | HoldReason::OutOfRange
                        | HoldReason::Stale
                ))
        {
            return Some(Role::Plant);
        }
        if self.arrived(Topic::Estimate)
            && (self.estimate == EstimateStatus::Predicted || self.measurements_missed > 0)
        {
            return Some(Role::Observer);
        }
        if self.arrived(Topic::Command) && self.command.is_rejected() {
            return Some(Role::Controller);
        }
        if self.arrived(Topic::Truth)
            && (self.hold != HoldReason::Applied || self.plant_state != PlantState::Normal)
        {
            return Some(Role::Plant);
        }
        None
    }
}

/// Whether the bounds held outside the faults' disturbed spans.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoundsOutsideFaults {
    /// True when no checked tick exceeded a bound.
    pub held: bool,
    /// Ticks checked: known errors, in the bounds window, outside every disturbed span.
    pub checked_ticks: u64,
    /// Those that exceeded a bound (or had a non-finite error).
    pub violating_ticks: u64,
    /// The first of them.
    pub first_violating_tick: Option<u64>,
    /// Safe-state episodes outside every disturbed span: no fault explains them, so they are
    /// timing stalls of the machine (10 or more deadline misses in a row).
    pub timing_stalls: u64,
    /// Violating ticks within [`STALL_ATTRIBUTION_TICKS`] after such a stall's safe state: the
    /// machine's, not a fault's.
    pub violating_after_timing_stalls: u64,
    /// Violating ticks that no timing stall explains either.
    pub unattributed_violating_ticks: u64,
}

/// A violation of the bounds outside the faults counts as a timing stall's when it comes
/// within this many ticks (0.5 s at 10 kHz) of a safe-state tick no fault explains.
pub const STALL_ATTRIBUTION_TICKS: u64 = 5000;

/// Ticks missing from a topic outside every fault's disturbed span.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnexplainedGaps {
    /// Per topic.
    pub per_topic: SamplesLost,
    /// The sum.
    pub total: u64,
    /// The first [`GAP_LIST_LIMIT`] ticks with a missing sample.
    pub ticks: Vec<u64>,
}

/// One fault's entry in the report: its [`FaultOutcome`] and when the plant was in its
/// safe state (serialized as one object; derefs to the outcome).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultEntry {
    /// What the fault did.
    #[serde(flatten)]
    pub outcome: FaultOutcome,
    /// The first tick of the window at which the plant was in its safe state.
    pub safe_entered_tick: Option<u64>,
    /// The first tick after that at which the plant was out of it again.
    pub safe_left_tick: Option<u64>,
}

impl std::ops::Deref for FaultEntry {
    type Target = FaultOutcome;
    fn deref(&self) -> &FaultOutcome {
        &self.outcome
    }
}

/// Everything [`analyze`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaultAnalysis {
    /// One entry per fault, in plan order.
    pub faults: Vec<FaultEntry>,
    /// Samples missing outside the faults (and outside what a restarted monitor missed).
    pub unexplained_gaps: UnexplainedGaps,
    /// Truths whose applied torque was not finite.
    pub nonfinite_applied: u64,
    /// Ticks the plant spent in its safe state over the run.
    pub safe_state_ticks: u64,
    /// The bounds outside the faults.
    pub bounds_outside_faults: BoundsOutsideFaults,
    /// True when every fault recovered.
    pub all_recovered: bool,
}

impl FaultAnalysis {
    /// True when the run passes: every fault recovered, the bounds held outside them, no
    /// sample is missing unexplained and no non-finite torque was applied.
    pub fn passed(&self) -> bool {
        self.all_recovered
            && self.bounds_outside_faults.held
            && self.unexplained_gaps.total == 0
            && self.nonfinite_applied == 0
    }

    /// True when nothing failed but, perhaps, a fault's recovery: the verdict of a run
    /// stopped early (a SIGTERM during a respawn cuts the recovery short, which is then
    /// unknown, not failed).
    pub fn passed_but_recoveries(&self) -> bool {
        self.bounds_outside_faults.held
            && self.unexplained_gaps.total == 0
            && self.nonfinite_applied == 0
    }
}

/// The loop topic a process publishes its output on (`None`: the monitor and the launcher
/// publish none).
fn output_topic(p: Role) -> Option<Topic> {
    match p {
        Role::Plant => Some(Topic::Truth),
        Role::Observer => Some(Topic::Estimate),
        Role::Controller => Some(Topic::Command),
        Role::Monitor | Role::Launcher => None,
    }
}

/// The run as [`analyze`] sees it.
struct Run<'a> {
    records: &'a [TickRecord],
    /// The tick of `records[0]` ([`analyze_window`]; 0 for a whole run).
    first: u64,
    events: &'a [SupervisorEvent],
    bounds: &'a Bounds,
    h: f64,
    n: u64,
    monitor_start: u64,
    t0_ns: Option<u64>,
    /// Per tick: in a safe-state episode that skipped ticks led into (see [`stall_safe`]).
    stall_safe: Vec<bool>,
}

/// Per record: whether it is a tick of a safe-state episode that the plant's own stall led
/// into: the ticks without a valid command just before the episode (and its first) include a
/// skipped one (the plant woke a period or more late, the host's doing, not a fault's).
fn stall_safe(records: &[TickRecord]) -> Vec<bool> {
    let mut out = vec![false; records.len()];
    let mut streak_skipped = false;
    let mut episode_is_stall = false;
    let mut was_safe = false;
    for (k, r) in records.iter().enumerate() {
        let arrived = r.arrived(Topic::Truth);
        if arrived && r.hold == HoldReason::Applied {
            streak_skipped = false;
        } else if arrived && r.hold == HoldReason::Skipped {
            streak_skipped = true;
        }
        let safe = r.safe();
        if safe && !was_safe {
            episode_is_stall = streak_skipped;
        }
        out[k] = safe && episode_is_stall;
        was_safe = safe;
    }
    out
}

/// An event more than this many ticks before its due tick is placed on the due tick (a
/// bound on the search, far beyond any lateness that is not a stall).
const EVENT_SEARCH_TICKS: u64 = 100_000;

impl Run<'_> {
    #[inline]
    fn rec(&self, k: u64) -> &TickRecord {
        k.checked_sub(self.first)
            .and_then(|i| usize::try_from(i).ok())
            .and_then(|i| self.records.get(i))
            .unwrap_or(&TickRecord::UNKNOWN)
    }

    /// Whether tick `k` is in a safe-state episode the plant's own stall led into.
    fn stall_safe_at(&self, k: u64) -> bool {
        k.checked_sub(self.first)
            .and_then(|i| usize::try_from(i).ok())
            .and_then(|i| self.stall_safe.get(i))
            .copied()
            .unwrap_or(false)
    }

    /// True when the scenario bounds the errors at tick `k`.
    fn in_bounds_window(&self, k: u64) -> bool {
        let t = k as f64 * self.h;
        t >= self.bounds.window_start_s && t <= self.bounds.window_end_s
    }

    /// True when tick `k` has known errors and they are within the bounds (or the scenario
    /// does not bound them at `k`).
    fn errors_ok(&self, k: u64) -> bool {
        let r = self.rec(k);
        !self.in_bounds_window(k) || r.within(self.bounds)
    }

    /// The loop's tick at which event `e` happened: the tick the plant was in at `e.t_ns`
    /// (its last wake-up at or before it, `t0 + k h + lateness_k`). The launcher's `tick` is
    /// the one *due* then; a plant running late is still in an earlier one. Without `t0`,
    /// or for an event past the run's last tick, the launcher's tick.
    fn tick_of(&self, e: &SupervisorEvent) -> Option<u64> {
        let (Some(t0), Some(due)) = (self.t0_ns, e.tick) else {
            return e.tick;
        };
        let h_ns = nmpc_core::scenario::period_ns(self.h);
        if h_ns == 0 || e.t_ns < t0 {
            return e.tick;
        }
        let d = e.t_ns - t0;
        let due_here = d / h_ns;
        if due_here >= self.n {
            return Some(due);
        }
        let lowest = due_here.saturating_sub(EVENT_SEARCH_TICKS);
        let mut k = due_here;
        while k > lowest {
            let lat = self.rec(k).wake_lateness_us;
            let lat_ns = if lat.is_finite() && lat > 0.0 {
                (f64::from(lat) * 1e3) as u64
            } else {
                0
            };
            if k * h_ns + lat_ns <= d {
                break;
            }
            k -= 1;
        }
        Some(k)
    }

    /// The events of process `p` at ticks in `[a, b)` ([`Run::tick_of`]).
    fn events_of(
        &self,
        p: Role,
        a: u64,
        b: u64,
    ) -> impl Iterator<Item = (u64, &SupervisorEventKind)> + '_ {
        self.events
            .iter()
            .filter_map(move |e| match self.tick_of(e) {
                Some(t) if e.process == p && t >= a && t < b => Some((t, &e.event)),
                _ => None,
            })
    }

    /// Where a signal fault took effect: the launcher's record of it can come late (it takes
    /// its timestamp after the signal, and it may be preempted in between), so walk back from
    /// the recorded tick over the ticks at which the target was already silent (its output
    /// missing, or the plant missing its command), never before the planned start (the
    /// launcher never signals early).
    fn effect_start(&self, f: &Fault, recorded: u64) -> u64 {
        let silent = |k: u64| {
            let r = self.rec(k);
            let plant_missed = r.arrived(Topic::Truth) && r.deadline_miss;
            match f.target {
                Role::Observer => !r.arrived(Topic::Estimate) || plant_missed,
                Role::Controller => !r.arrived(Topic::Command) || plant_missed,
                Role::Plant => !r.arrived(Topic::Truth),
                Role::Monitor | Role::Launcher => false,
            }
        };
        let mut t = recorded.min(self.n);
        while t > f.start_tick && silent(t - 1) {
            t -= 1;
        }
        t
    }

    fn injected_event(&self, f: &Fault) -> Option<u64> {
        self.events.iter().find_map(|e| match e.event {
            SupervisorEventKind::Injected { fault, .. } if fault == f.index => self.tick_of(e),
            _ => None,
        })
    }

    fn continued_event(&self, f: &Fault) -> Option<u64> {
        self.events.iter().find_map(|e| match e.event {
            SupervisorEventKind::Continued { fault } if fault == f.index => self.tick_of(e),
            _ => None,
        })
    }
}

/// The run [`analyze`] looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSpan {
    /// The period, s.
    pub h: f64,
    /// Ticks the plant completed.
    pub n_ticks: u64,
    /// The first tick a restarted monitor saw (0 otherwise): ticks before it are neither
    /// lost nor analysed.
    pub monitor_start: u64,
    /// `CLOCK_MONOTONIC` ns at which tick 0 was due (the start's), to place the launcher's
    /// events on the loop's ticks; `None`: the launcher's ticks as logged.
    pub t0_ns: Option<u64>,
}

/// Analyses the faults of `plan` over the run `span`.
///
/// `records[k]` is what the monitor knows of tick `k` (ticks beyond the slice are unknown);
/// `events` the launcher's supervision log (empty when there is none), its events placed on
/// the tick the plant was in when they happened. See the module documentation for the
/// definitions.
pub fn analyze(
    records: &[TickRecord],
    plan: &FaultPlan,
    events: &[SupervisorEvent],
    bounds: &Bounds,
    span: &RunSpan,
) -> FaultAnalysis {
    analyze_window(records, 0, plan, events, bounds, span)
}

/// [`analyze`] over the records of ticks `first..first + records.len()` only: `records[i]`
/// is tick `first + i`, and the ticks before `first` are treated like those a restarted
/// monitor missed (neither lost nor analysed). A soak, which cannot keep a record of every
/// tick of hours, keeps the last seconds in a ring and analyses a fault ordered by hand over
/// its own window once the window has passed; for a fault inside the window this gives what
/// [`analyze`] gives over the whole run's records (the run-level counts, which cover only the
/// window, aside).
pub fn analyze_window(
    records: &[TickRecord],
    first: u64,
    plan: &FaultPlan,
    events: &[SupervisorEvent],
    bounds: &Bounds,
    span: &RunSpan,
) -> FaultAnalysis {
    let run = Run {
        records,
        first,
        events,
        bounds,
        h: span.h,
        n: span.n_ticks,
        monitor_start: span.monitor_start.max(first).min(span.n_ticks),
        t0_ns: span.t0_ns,
        stall_safe: stall_safe(records),
    };
    let (faults, spans) = fault_entries(&run, plan);
    let out = outside_faults(&run, bounds, &spans);
    FaultAnalysis {
        all_recovered: faults.iter().all(|o| o.recovered),
        faults,
        unexplained_gaps: out.gaps,
        nonfinite_applied: out.nonfinite,
        safe_state_ticks: out.safe,
        bounds_outside_faults: out.bounds,
    }
}

/// Each fault's entry over its window (from its injection to the next one's), and the span
/// of ticks each one answers for (to its recovery, else its window's end).
fn fault_entries(run: &Run<'_>, plan: &FaultPlan) -> (Vec<FaultEntry>, Vec<(u64, u64)>) {
    let injected: Vec<(u64, bool)> = plan
        .faults
        .iter()
        .map(|f| {
            if f.in_process() {
                (f.start_tick, true)
            } else {
                match run.injected_event(f) {
                    Some(t) => (run.effect_start(f, t), true),
                    None => (f.start_tick, false),
                }
            }
        })
        .collect();
    let mut faults = Vec::with_capacity(plan.faults.len());
    let mut spans = Vec::with_capacity(plan.faults.len());
    for (i, f) in plan.faults.iter().enumerate() {
        let (inj, recorded) = injected[i];
        let next = injected.get(i + 1).map_or(run.n, |&(t, _)| t);
        let a = inj.min(run.n);
        let w = Window {
            inj,
            recorded,
            a,
            b: next.clamp(a, run.n),
            events_end: injected.get(i + 1).map_or(u64::MAX, |&(t, _)| t),
        };
        let b = w.b;
        let o = outcome(run, f, &w);
        spans.push((a, o.recovered_tick.unwrap_or(b)));
        let safe_entered_tick = (a..b).find(|&k| run.rec(k).safe());
        let safe_left_tick = safe_entered_tick.and_then(|e| {
            (e + 1..b).find(|&k| {
                let r = run.rec(k);
                r.arrived(Topic::Truth) && r.plant_state != PlantState::Safe
            })
        });
        faults.push(FaultEntry {
            outcome: o,
            safe_entered_tick,
            safe_left_tick,
        });
    }
    (faults, spans)
}

/// What the ticks outside every fault's span show.
struct Outside {
    gaps: UnexplainedGaps,
    bounds: BoundsOutsideFaults,
    nonfinite: u64,
    safe: u64,
}

/// The gaps, bounds, non-finite torques and safe-state ticks outside the faults' `spans`.
fn outside_faults(run: &Run<'_>, bounds: &Bounds, spans: &[(u64, u64)]) -> Outside {
    let in_span = |k: u64| spans.iter().any(|&(a, e)| k >= a && k < e);

    let mut gaps = UnexplainedGaps {
        per_topic: SamplesLost::default(),
        total: 0,
        ticks: Vec::new(),
    };
    let mut bounds_out = BoundsOutsideFaults {
        held: true,
        checked_ticks: 0,
        violating_ticks: 0,
        first_violating_tick: None,
        timing_stalls: 0,
        violating_after_timing_stalls: 0,
        unattributed_violating_ticks: 0,
    };
    let (mut nonfinite, mut safe) = (0, 0);
    let mut last_stall_safe: Option<u64> = None;
    let mut was_safe = false;
    for k in run.first.min(run.n)..run.n {
        let r = run.rec(k);
        nonfinite += u64::from(r.arrived(Topic::Truth) && r.applied_nonfinite);
        safe += u64::from(r.safe());
        if k < run.monitor_start || in_span(k) {
            was_safe = false;
            continue;
        }
        if r.safe() {
            if !was_safe {
                bounds_out.timing_stalls += 1;
            }
            last_stall_safe = Some(k);
        }
        was_safe = r.safe();
        let mut missing = false;
        for t in Topic::LOOP {
            if !r.arrived(t) {
                missing = true;
                *lost_of(&mut gaps.per_topic, t) += 1;
                gaps.total += 1;
            }
        }
        if missing && gaps.ticks.len() < GAP_LIST_LIMIT {
            gaps.ticks.push(k);
        }
        if r.errors_known() && run.in_bounds_window(k) {
            bounds_out.checked_ticks += 1;
            if !r.within(bounds) {
                bounds_out.violating_ticks += 1;
                bounds_out.first_violating_tick.get_or_insert(k);
                bounds_out.held = false;
                if last_stall_safe.is_some_and(|s| k - s <= STALL_ATTRIBUTION_TICKS) {
                    bounds_out.violating_after_timing_stalls += 1;
                } else {
                    bounds_out.unattributed_violating_ticks += 1;
                }
            }
        }
    }
    Outside {
        gaps,
        bounds: bounds_out,
        nonfinite,
        safe,
    }
}

/// The count of loop topic `t` (one of [`Topic::LOOP`]; `control` has no per-tick samples and
/// is never counted).
fn lost_of(s: &mut SamplesLost, t: Topic) -> &mut u64 {
    match t {
        Topic::Measurement => &mut s.measurement,
        Topic::Estimate => &mut s.estimate,
        Topic::Command => &mut s.command,
        Topic::Truth | Topic::Control | Topic::Faults => &mut s.truth,
    }
}

/// `max` that keeps an infinity and skips a NaN (unknown).
fn worst(m: f64, x: f32) -> f64 {
    if x.is_nan() {
        m
    } else if m.is_nan() {
        f64::from(x)
    } else {
        m.max(f64::from(x))
    }
}

/// The ticks of one fault.
struct Window {
    /// The injection's tick.
    inj: u64,
    /// True when `inj` is exact (the launcher's record or an in-process fault's tick).
    recorded: bool,
    /// `[a, b)`: the window, within the run's ticks.
    a: u64,
    b: u64,
    /// The launcher's events of the target count up to this tick (the next fault's
    /// injection; for the last fault, for ever: a death may be logged after the last tick).
    events_end: u64,
}

/// The outcome of fault `f` over its window `w`.
fn outcome(run: &Run<'_>, f: &Fault, w: &Window) -> FaultOutcome {
    let &Window {
        inj,
        recorded,
        a,
        b,
        events_end,
    } = w;
    let mut notes: Vec<String> = Vec::new();
    if !recorded {
        notes.push(format!(
            "no launcher record of the injection: the planned tick {} is used",
            f.start_tick
        ));
    }
    // The launcher logged the signal: it was sent, even at the very tick the run ended (a
    // killed plant ends it there).
    let logged = recorded && !f.in_process();
    if inj >= run.n && !logged {
        notes.push(format!(
            "never injected: the run ended at tick {} before it",
            run.n
        ));
    } else if inj >= run.n && f.target != Role::Plant {
        notes.push(format!(
            "injected at tick {inj}, when the run had ended (tick {})",
            run.n
        ));
    }

    // Ended.
    let ended = match f.action {
        FaultAction::Delay { ticks, .. }
        | FaultAction::Drop { ticks }
        | FaultAction::Corrupt { ticks, .. } => Some(f.start_tick.saturating_add(ticks)),
        FaultAction::Stop { .. } => match run.continued_event(f) {
            Some(t) => Some(t),
            None => {
                let planned = inj.saturating_add(f.active_ticks(run.h));
                notes.push(format!(
                    "no launcher record of the SIGCONT: the planned end, tick {planned}, is used"
                ));
                Some(planned)
            }
        },
        FaultAction::Kill => back_after_kill(run, f, w),
    };
    if f.kind == FaultKind::Kill && f.target != Role::Plant && ended.is_none() {
        let why = run
            .events_of(f.target, a, events_end)
            .find_map(|(_, e)| match e {
                SupervisorEventKind::NotRestarted { reason } => Some(reason.clone()),
                _ => None,
            });
        notes.push(match why {
            Some(r) => format!("the {} was not restarted: {r}", f.target.name()),
            None => format!("the {} never came back", f.target.name()),
        });
    }

    let detected = detection(run, f, w);

    let c = WindowCounts::over(run, a, b);
    let restarts = run
        .events_of(f.target, a, events_end)
        .filter(|(_, e)| matches!(e, SupervisorEventKind::Restarted { .. }))
        .count() as u32;

    // Recovered.
    let recovered_tick = if f.kind == FaultKind::Kill && f.target == Role::Plant {
        notes.push(format!("the plant died: the run ended at tick {}", run.n));
        None
    } else {
        ended.and_then(|e| recovery(run, e.max(a), b, &mut notes))
    };

    let latency = detected.map(|(k, _)| k.saturating_sub(inj));
    let recovery_ticks = recovered_tick.map(|r| r.saturating_sub(inj));
    FaultOutcome {
        index: f.index,
        source: f.source,
        kind: f.kind,
        target: f.target,
        start_s: f.start_s,
        injected_tick: inj,
        ended_tick: ended,
        detected_tick: detected.map(|(k, _)| k),
        detected_by: detected.map(|(_, who)| who),
        detection_latency_ticks: latency,
        recovered_tick,
        recovery_ticks,
        recovery_s: recovery_ticks.map(|t| t as f64 * run.h),
        recovered: recovered_tick.is_some(),
        max_tracking_error_rad: c.tracking,
        max_observer_angle_error_rad: c.observer_angle,
        max_observer_velocity_error_rad_s: c.observer_velocity,
        deadline_misses: c.misses,
        max_plant_lateness_us: c
            .lateness_us
            .is_finite()
            .then_some(f64::from(c.lateness_us)),
        invalid_commands: c.invalid,
        safe_state_ticks: c.safe,
        observer_predicted_ticks: c.predicted,
        controller_rejected_ticks: c.rejected,
        samples_lost: c.lost,
        restarts,
        window_end_tick: b,
        note: notes.join("; "),
    }
}

/// Who first saw fault `f` in its window `w`, and at which tick: the first report of a loop
/// process, or the monitor's own finding of a missing sample, or the launcher seeing the
/// target die (ties go to the loop's processes; the monitor's only when earlier).
fn detection(run: &Run<'_>, f: &Fault, w: &Window) -> Option<(u64, Role)> {
    let (a, b, events_end) = (w.a, w.b, w.events_end);
    let mut detected: Option<(u64, Role)> = None;
    for k in a..b {
        let r = run.rec(k);
        if let Some(who) = r.reported_by() {
            detected = Some((k, who));
            break;
        }
        if k >= run.monitor_start && Topic::LOOP.iter().any(|&t| !r.arrived(t)) {
            detected = Some((k, Role::Monitor));
            break;
        }
    }
    let launcher = run
        .events_of(f.target, a, events_end)
        .find_map(|(t, e)| match e {
            SupervisorEventKind::Exited {
                expected: false, ..
            } => Some(t),
            _ => None,
        });
    if let Some(t) = launcher {
        // Ties go to the loop's processes; the monitor's own finding only when earlier.
        match detected {
            Some((k, who)) if k < t || (k == t && who != Role::Monitor) => {}
            _ => detected = Some((t, Role::Launcher)),
        }
    }
    detected
}

/// What a fault's window counted.
struct WindowCounts {
    tracking: f64,
    observer_angle: f64,
    observer_velocity: f64,
    misses: u64,
    invalid: u64,
    safe: u64,
    predicted: u64,
    rejected: u64,
    lost: SamplesLost,
    /// The plant's largest wake lateness, us (NaN: none known).
    lateness_us: f32,
}

impl WindowCounts {
    /// The counts over ticks `[a, b)`.
    fn over(run: &Run<'_>, a: u64, b: u64) -> Self {
        let (mut tr, mut oq, mut ov) = (f64::NAN, f64::NAN, f64::NAN);
        let (mut misses, mut invalid, mut safe, mut predicted, mut rejected) = (0, 0, 0, 0, 0);
        let mut lost = SamplesLost::default();
        let mut late = f32::NAN;
        for k in a..b {
            let r = run.rec(k);
            tr = worst(tr, r.tracking_error);
            oq = worst(oq, r.observer_angle_error);
            ov = worst(ov, r.observer_velocity_error);
            if r.arrived(Topic::Truth) {
                // `max` ignores an unknown (NaN) lateness.
                late = late.max(r.wake_lateness_us);
                misses += u64::from(r.deadline_miss);
                invalid += u64::from(r.hold.is_invalid_command());
                safe += u64::from(r.plant_state == PlantState::Safe);
            }
            if r.arrived(Topic::Estimate) {
                predicted += u64::from(r.estimate == EstimateStatus::Predicted)
                    + u64::from(r.measurements_missed);
            }
            if r.arrived(Topic::Command) {
                rejected += u64::from(r.command.is_rejected());
            }
            if k >= run.monitor_start {
                for t in Topic::LOOP {
                    if !r.arrived(t) {
                        *lost_of(&mut lost, t) += 1;
                    }
                }
            }
        }
        Self {
            tracking: tr,
            observer_angle: oq,
            observer_velocity: ov,
            misses,
            invalid,
            safe,
            predicted,
            rejected,
            lost,
            lateness_us: late,
        }
    }
}

/// The first tick at or after a kill at which the target's output is back.
fn back_after_kill(run: &Run<'_>, f: &Fault, w: &Window) -> Option<u64> {
    let (a, b) = (w.a, w.b);
    let restarted_event = run
        .events_of(f.target, a, w.events_end)
        .find_map(|(t, e)| matches!(e, SupervisorEventKind::Restarted { .. }).then_some(t));
    let Some(topic) = output_topic(f.target) else {
        // The monitor: back when the launcher respawned it, or when this monitor started.
        return restarted_event.or((run.monitor_start > a).then_some(run.monitor_start));
    };
    if f.target == Role::Plant {
        return None;
    }
    let marked = (a + 1..b).find(|&k| {
        let r = run.rec(k);
        r.arrived(topic)
            && match f.target {
                Role::Observer => r.estimate == EstimateStatus::Restarted,
                _ => r.command == CommandStatus::Resumed,
            }
    });
    marked.or_else(|| restarted_event.and_then(|t| (t..b).find(|&k| run.rec(k).arrived(topic))))
}

/// The recovered tick in `[from, b)` (see the module documentation), noting why there is
/// none.
fn recovery(run: &Run<'_>, from: u64, b: u64, notes: &mut Vec<String>) -> Option<u64> {
    if from >= b {
        notes.push("no tick left in the window after the fault ended".to_string());
        return None;
    }
    // The first clean, confirmed stretch: from its first tick with known errors `r`, no tick
    // in the safe state or out of bounds until `min(CONFIRM_TICKS, b - r)` ticks with known
    // errors have followed. (A relapse later on is not this fault's recovery time: it shows
    // as a violation outside the faults.)
    let mut candidate: Option<u64> = None;
    let mut known = 0u64;
    let mut last_bad = None;
    for k in from..b {
        let rec = run.rec(k);
        // A safe state the plant's own stall led into is the host's, not this fault's: its
        // ticks neither break nor confirm the recovery (the run counts them as timing stalls).
        let stall = run.stall_safe_at(k);
        if stall {
            continue;
        }
        if rec.safe() || (rec.errors_known() && !run.errors_ok(k)) {
            candidate = None;
            known = 0;
            last_bad = Some(k);
            continue;
        }
        if !rec.errors_known() {
            continue;
        }
        let r = *candidate.get_or_insert(k);
        known += 1;
        if known >= CONFIRM_TICKS.min(b - r) {
            return Some(r);
        }
    }
    notes.push(match (candidate, last_bad) {
        (Some(r), _) => format!(
            "recovery from tick {r} not confirmed: {known} ticks with known errors follow, {} needed",
            CONFIRM_TICKS.min(b - r)
        ),
        (None, Some(k)) if k + 1 == b => "not recovered by the end of its window".to_string(),
        (None, Some(k)) => format!("no tick with known errors from tick {} to the window's end", k + 1),
        (None, None) => "no tick with known errors in the window after the fault ended".to_string(),
    });
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::faults::FaultPlan;

    const H: f64 = 1e-4;
    const N: u64 = 20_000;

    fn bounds() -> Bounds {
        Bounds {
            window_start_s: 0.1,
            window_end_s: N as f64 * H,
            tracking_error_rad: 1e-4,
            observer_angle_error_rad: 1e-5,
            observer_velocity_error_rad_s: 1e-2,
            divergence_limit: 1e8,
        }
    }

    fn plan(text: &str) -> FaultPlan {
        FaultPlan::from_toml(text, "plan.toml", "plan", H, N as f64 * H).unwrap()
    }

    /// A clean tick: every topic, small errors.
    fn good() -> TickRecord {
        let mut r = TickRecord::UNKNOWN;
        for t in Topic::LOOP {
            r.mark(t);
        }
        r.tracking_error = 1e-6;
        r.observer_angle_error = 1e-7;
        r.observer_velocity_error = 1e-4;
        r.loop_latency_us = 20.0;
        r
    }

    fn clean_run() -> Vec<TickRecord> {
        vec![good(); N as usize]
    }

    fn ev(tick: u64, process: Role, event: SupervisorEventKind) -> SupervisorEvent {
        SupervisorEvent {
            t_ns: tick * 100_000,
            tick: Some(tick),
            process,
            event,
        }
    }

    /// Ticks `[from, to)` lose `topic` (no sample, no row).
    fn lose(rs: &mut [TickRecord], from: u64, to: u64, topic: Topic) {
        for r in &mut rs[from as usize..to as usize] {
            *r = TickRecord {
                arrived: r.arrived & !bit(topic),
                tracking_error: f32::NAN,
                observer_angle_error: f32::NAN,
                observer_velocity_error: f32::NAN,
                ..*r
            };
        }
    }

    /// Ticks `[from, to)` have errors `e` times the bounds.
    fn off(rs: &mut [TickRecord], from: u64, to: u64, e: f32) {
        for r in &mut rs[from as usize..to as usize] {
            r.tracking_error = 1e-4 * e;
            r.observer_angle_error = 1e-5 * e;
        }
    }

    fn plant_holds(rs: &mut [TickRecord], from: u64, to: u64, reason: HoldReason, safe_after: u64) {
        for k in from..to {
            let r = &mut rs[k as usize];
            r.hold = reason;
            r.deadline_miss = reason == HoldReason::Missing;
            r.plant_state = if k - from >= safe_after {
                PlantState::Safe
            } else {
                PlantState::Holding
            };
        }
    }

    fn span(n_ticks: u64, monitor_start: u64) -> RunSpan {
        RunSpan {
            h: H,
            n_ticks,
            monitor_start,
            t0_ns: None,
        }
    }

    fn run(rs: &[TickRecord], p: &FaultPlan, events: &[SupervisorEvent]) -> FaultAnalysis {
        analyze(rs, p, events, &bounds(), &span(N, 0))
    }

    #[test]
    fn a_clean_run_without_faults_passes() {
        let a = run(&clean_run(), &FaultPlan::empty(), &[]);
        assert!(a.passed(), "{a:#?}");
        assert!(a.faults.is_empty());
        assert_eq!(a.bounds_outside_faults.checked_ticks, N - 1000);
        // A lost estimate outside every fault is unexplained, and so is an error beyond
        // the bounds.
        let mut rs = clean_run();
        lose(&mut rs, 500, 502, Topic::Estimate);
        off(&mut rs, 3000, 3001, 2.0);
        rs[4000].applied_nonfinite = true;
        let a = run(&rs, &FaultPlan::empty(), &[]);
        assert_eq!(a.unexplained_gaps.per_topic.estimate, 2);
        assert_eq!(a.unexplained_gaps.total, 2);
        assert_eq!(a.unexplained_gaps.ticks, vec![500, 501]);
        assert!(!a.bounds_outside_faults.held);
        assert_eq!(a.bounds_outside_faults.first_violating_tick, Some(3000));
        assert_eq!(a.nonfinite_applied, 1);
        assert!(!a.passed());
    }

    #[test]
    fn an_observer_drop_is_detected_by_the_plant_and_recovers() {
        let p =
            plan("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.5\nticks = 20\n");
        let mut rs = clean_run();
        // No estimates, hence no commands: the plant holds, then enters its safe state.
        lose(&mut rs, 5000, 5020, Topic::Estimate);
        lose(&mut rs, 5000, 5020, Topic::Command);
        plant_holds(&mut rs, 5000, 5020, HoldReason::Missing, 10);
        off(&mut rs, 5020, 5300, 3.0);
        let a = run(&rs, &p, &[]);
        let o = &a.faults[0];
        assert_eq!((o.kind, o.target), (FaultKind::Drop, Role::Observer));
        assert_eq!(o.injected_tick, 5000);
        assert_eq!(o.ended_tick, Some(5020));
        assert_eq!(o.detected_tick, Some(5000));
        assert_eq!(o.detected_by, Some(Role::Plant));
        assert_eq!(o.detection_latency_ticks, Some(0));
        assert_eq!(o.recovered_tick, Some(5300));
        assert_eq!(o.recovery_ticks, Some(300));
        assert!((o.recovery_s.unwrap() - 0.03).abs() < 1e-12);
        assert!(o.recovered);
        assert_eq!(o.deadline_misses, 20);
        assert_eq!(o.safe_state_ticks, 10);
        assert_eq!(
            (o.safe_entered_tick, o.safe_left_tick),
            (Some(5010), Some(5020))
        );
        assert_eq!(o.invalid_commands, 0);
        assert_eq!(o.samples_lost.estimate, 20);
        assert_eq!(o.samples_lost.command, 20);
        assert_eq!(o.samples_lost.total(), 40);
        assert_eq!(o.window_end_tick, N);
        assert!((o.max_tracking_error_rad - 3e-4).abs() < 1e-9);
        assert_eq!(a.safe_state_ticks, 10);
        // The losses and the errors lie inside the fault: the run passes.
        assert_eq!(a.unexplained_gaps.total, 0);
        assert!(a.bounds_outside_faults.held);
        assert!(a.passed(), "{a:#?}");
    }

    #[test]
    fn a_corrupt_measurement_is_detected_by_the_observer() {
        let p =
            plan("[[fault]]\nkind = \"corrupt\"\ntarget = \"plant\"\nstart_s = 0.5\nticks = 5\n");
        let mut rs = clean_run();
        for r in &mut rs[5000..5005] {
            r.estimate = EstimateStatus::Predicted;
        }
        off(&mut rs, 5003, 5010, 1.5);
        let a = run(&rs, &p, &[]);
        let o = &a.faults[0];
        assert_eq!(o.detected_by, Some(Role::Observer));
        assert_eq!(o.detected_tick, Some(5000));
        assert_eq!(o.observer_predicted_ticks, 5);
        assert_eq!(o.ended_tick, Some(5005));
        assert_eq!(o.recovered_tick, Some(5010));
        assert!(a.passed());
    }

    #[test]
    fn a_corrupt_estimate_is_rejected_by_the_controller_and_the_plant_holds() {
        let p = plan(
            "[[fault]]\nkind = \"corrupt\"\ntarget = \"observer\"\nstart_s = 0.5\nticks = 3\n",
        );
        let mut rs = clean_run();
        for r in &mut rs[5000..5003] {
            r.command = CommandStatus::InvalidEstimate;
            // The monitor's row has the NaN estimate: an infinite observer error.
            r.observer_angle_error = f32::INFINITY;
        }
        plant_holds(&mut rs, 5000, 5003, HoldReason::Rejected, 10);
        let a = run(&rs, &p, &[]);
        let o = &a.faults[0];
        assert_eq!(o.detected_by, Some(Role::Controller));
        assert_eq!(o.controller_rejected_ticks, 3);
        assert_eq!(o.invalid_commands, 3);
        assert_eq!(o.deadline_misses, 0);
        assert_eq!(o.max_observer_angle_error_rad, f64::INFINITY);
        assert_eq!(o.recovered_tick, Some(5003));
        assert!(a.passed());
    }

    #[test]
    fn a_delay_nobody_reports_is_undetected_and_recovers_at_its_end() {
        let p = plan("[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.5\nticks = 100\nextra_us = 20\n");
        let a = run(&clean_run(), &p, &[]);
        let o = &a.faults[0];
        assert_eq!(o.detected_tick, None);
        assert_eq!(o.detected_by, None);
        assert_eq!((o.safe_entered_tick, o.safe_left_tick), (None, None));
        assert_eq!(o.recovered_tick, Some(5100));
        assert!(a.passed());
    }

    #[test]
    fn a_stop_uses_the_launcher_s_ticks_and_recovery_must_hold_to_the_window_s_end() {
        let p = plan(
            "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 0.5\nduration_s = 0.01\n\
             [[fault]]\nkind = \"drop\"\ntarget = \"controller\"\nstart_s = 1.5\nticks = 10\n",
        );
        let mut rs = clean_run();
        lose(&mut rs, 5002, 5105, Topic::Estimate);
        lose(&mut rs, 5002, 5106, Topic::Command);
        plant_holds(&mut rs, 5002, 5106, HoldReason::Missing, 10);
        // Errors settle, then a relapse at 6000 before the next fault: the recovery counts
        // from after it.
        off(&mut rs, 5106, 5500, 10.0);
        off(&mut rs, 6000, 6001, 2.0);
        lose(&mut rs, 15000, 15010, Topic::Command);
        plant_holds(&mut rs, 15000, 15010, HoldReason::Missing, 10);
        let events = [
            ev(
                5001,
                Role::Observer,
                SupervisorEventKind::Injected {
                    fault: 0,
                    signal: "SIGSTOP".into(),
                },
            ),
            ev(
                5101,
                Role::Observer,
                SupervisorEventKind::Continued { fault: 0 },
            ),
        ];
        let a = run(&rs, &p, &events);
        let o = &a.faults[0];
        assert_eq!(o.injected_tick, 5001);
        assert_eq!(o.ended_tick, Some(5101));
        assert_eq!(o.window_end_tick, 15000);
        // The monitor sees estimate 5002 missing in the same tick as the plant's miss: the
        // plant, a process, wins the tie.
        assert_eq!(o.detected_tick, Some(5002));
        assert_eq!(o.detected_by, Some(Role::Plant));
        assert_eq!(o.detection_latency_ticks, Some(1));
        assert_eq!(o.recovered_tick, Some(6001));
        assert_eq!(o.safe_state_ticks, 104 - 10);
        assert!(o.note.is_empty(), "{}", o.note);
        let o2 = &a.faults[1];
        assert_eq!(o2.injected_tick, 15000);
        assert_eq!(o2.recovered_tick, Some(15010));
        assert!(a.passed(), "{a:#?}");

        // A plant running 2.5 ms late is 25 ticks behind the launcher's clock: the SIGCONT
        // due at tick 5101 came while the plant was in tick 5076.
        let mut late = rs.clone();
        for r in &mut late[4900..5600] {
            r.wake_lateness_us = 2500.0;
        }
        let t0 = 1_000_000_000;
        let mut at_time = events.clone();
        at_time[1].t_ns = t0 + 5101 * 100_000 + 50_000;
        at_time[0].t_ns = t0 + 5001 * 100_000 + 10_000;
        let a = analyze(
            &late,
            &p,
            &at_time,
            &bounds(),
            &RunSpan {
                t0_ns: Some(t0),
                ..span(N, 0)
            },
        );
        assert_eq!(
            (a.faults[0].injected_tick, a.faults[0].ended_tick),
            (4976, Some(5076))
        );
        // The plant's lateness inside each fault's window: 2.5 ms in the first, none known
        // in the second.
        assert_eq!(a.faults[0].max_plant_lateness_us, Some(2500.0));
        assert_eq!(a.faults[1].max_plant_lateness_us, None);
        // Without t0, the launcher's ticks as logged.
        let a = analyze(&late, &p, &at_time, &bounds(), &span(N, 0));
        assert_eq!(a.faults[0].ended_tick, Some(5101));

        // Without the log, the planned ticks stand in, and the notes say so.
        let a = run(&rs, &p, &[]);
        let o = &a.faults[0];
        assert_eq!((o.injected_tick, o.ended_tick), (5000, Some(5100)));
        assert!(o.note.contains("no launcher record"), "{}", o.note);
    }

    #[test]
    fn a_late_launcher_record_is_moved_back_to_where_the_target_fell_silent() {
        let p = plan(
            "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 0.5\n\
             [restart.controller]\npolicy = \"on-crash\"\n",
        );
        let mut rs = clean_run();
        // Killed at 5001, but the launcher's record says 5021.
        lose(&mut rs, 5001, 5300, Topic::Command);
        plant_holds(&mut rs, 5001, 5300, HoldReason::Missing, 10);
        let ev = |tick: u64, event| SupervisorEvent {
            t_ns: 0,
            tick: Some(tick),
            process: Role::Controller,
            event,
        };
        let events = [ev(
            5021,
            SupervisorEventKind::Injected {
                fault: 0,
                signal: "SIGKILL".into(),
            },
        )];
        let a = run(&rs, &p, &events);
        assert_eq!(a.faults[0].injected_tick, 5001);
        assert_eq!(a.unexplained_gaps.total, 0);
        // Never before the planned start, even when the target was silent before it.
        let mut rs = clean_run();
        lose(&mut rs, 4990, 5300, Topic::Command);
        let a = run(&rs, &p, &events);
        assert_eq!(a.faults[0].injected_tick, 5000);
    }

    #[test]
    fn the_plants_own_miss_outranks_a_stale_rejection_of_the_same_tick() {
        let p = plan(
            "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 0.5\nduration_s = 0.01\n",
        );
        let mut rs = clean_run();
        plant_holds(&mut rs, 5000, 5100, HoldReason::Missing, 10);
        for r in &mut rs[5000..5100] {
            r.command = CommandStatus::StaleEstimate;
        }
        let a = run(&rs, &p, &[]);
        assert_eq!(a.faults[0].detected_by, Some(Role::Plant));
        assert_eq!(a.faults[0].detection_latency_ticks, Some(0));
    }

    #[test]
    fn a_timing_stall_outside_the_faults_is_counted_apart() {
        let p =
            plan("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 10\n");
        let mut rs = clean_run();
        lose(&mut rs, 10_000, 10_010, Topic::Estimate);
        // A stall at 1.2 s: 30 misses, the safe state, errors out of bounds for a while.
        plant_holds(&mut rs, 12_000, 12_030, HoldReason::Missing, 10);
        off(&mut rs, 12_010, 12_100, 5.0);
        // And an unrelated violation much later.
        off(&mut rs, 19_000, 19_001, 2.0);
        let a = run(&rs, &p, &[]);
        let b = &a.bounds_outside_faults;
        assert!(a.faults[0].recovered);
        assert_eq!(b.timing_stalls, 1);
        assert_eq!(b.violating_after_timing_stalls, 90);
        assert_eq!(b.unattributed_violating_ticks, 1);
        assert!(!b.held && !a.passed());
    }

    #[test]
    fn a_relapse_after_a_confirmed_recovery_keeps_the_recovery_and_fails_the_run() {
        let p =
            plan("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 10\n");
        let mut rs = clean_run();
        lose(&mut rs, 10_000, 10_010, Topic::Estimate);
        off(&mut rs, 10_010, 10_050, 3.0);
        // Long after the fault (0.5 s), the bounds are violated once.
        off(&mut rs, 15_000, 15_001, 2.0);
        let a = run(&rs, &p, &[]);
        let o = &a.faults[0];
        assert!(o.recovered, "{}", o.note);
        assert_eq!(o.recovered_tick, Some(10_050));
        assert!(!a.bounds_outside_faults.held);
        assert_eq!(a.bounds_outside_faults.first_violating_tick, Some(15_000));
        assert!(!a.passed());
    }

    #[test]
    fn a_short_confirmation_or_a_relapse_at_the_end_is_not_a_recovery() {
        let p =
            plan("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 1.9\nticks = 10\n");
        // The fault ends 90 ticks before the run does: all 90 must be known.
        let mut rs = clean_run();
        lose(&mut rs, 19_000, 19_010, Topic::Estimate);
        lose(&mut rs, 19_950, 19_951, Topic::Estimate);
        let a = run(&rs, &p, &[]);
        assert!(!a.faults[0].recovered);
        assert!(
            a.faults[0].note.contains("not confirmed"),
            "{}",
            a.faults[0].note
        );
        // Its disturbed span runs to the end of the run: the lost tick is not unexplained.
        assert_eq!(a.unexplained_gaps.total, 0);
        assert!(!a.passed());

        let mut rs = clean_run();
        off(&mut rs, 19_999, 20_000, 2.0);
        let a = run(&rs, &p, &[]);
        assert!(!a.faults[0].recovered);
        assert!(
            a.faults[0].note.contains("not recovered"),
            "{}",
            a.faults[0].note
        );

        // A plant in its safe state to the end never recovers either.
        let mut rs = clean_run();
        plant_holds(&mut rs, 19_000, 20_000, HoldReason::Missing, 10);
        assert!(!run(&rs, &p, &[]).faults[0].recovered);
    }

    /// A controller killed at tick 5000 and respawned, back with its first resumed command at
    /// 5400, off by 4 (beyond the bounds) to 5600.
    fn killed_controller() -> (FaultPlan, Vec<TickRecord>, [SupervisorEvent; 3]) {
        let p = plan(
            "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 0.5\n\
             [restart.controller]\npolicy = \"on-crash\"\n",
        );
        let mut rs = clean_run();
        lose(&mut rs, 5001, 5400, Topic::Command);
        plant_holds(&mut rs, 5001, 5400, HoldReason::Missing, 10);
        rs[5400].command = CommandStatus::Resumed;
        off(&mut rs, 5400, 5600, 4.0);
        let events = [
            ev(
                5000,
                Role::Controller,
                SupervisorEventKind::Injected {
                    fault: 0,
                    signal: "SIGKILL".into(),
                },
            ),
            ev(
                5003,
                Role::Controller,
                SupervisorEventKind::Exited {
                    status: "signal 9 (SIGKILL)".into(),
                    expected: false,
                },
            ),
            ev(
                5150,
                Role::Controller,
                SupervisorEventKind::Restarted { attempt: 1, pid: 7 },
            ),
        ];
        (p, rs, events)
    }

    #[test]
    fn a_killed_controller_is_back_with_its_first_resumed_command() {
        let (p, mut rs, events) = killed_controller();
        let a = run(&rs, &p, &events);
        let o = &a.faults[0];
        assert_eq!(o.ended_tick, Some(5400));
        assert_eq!(o.detected_by, Some(Role::Plant));
        assert_eq!(o.detected_tick, Some(5001));
        assert_eq!(o.restarts, 1);
        assert_eq!(o.recovered_tick, Some(5600));
        assert_eq!(o.samples_lost.command, 399);
        assert!(a.passed(), "{a:#?}");

        // Not marked as resumed (an older controller): the first command after the
        // launcher's respawn counts.
        rs[5400].command = CommandStatus::Valid;
        assert_eq!(run(&rs, &p, &events).faults[0].ended_tick, Some(5400));

        // Never restarted: it never ends, never recovers, and the note says why.
        let mut rs = clean_run();
        lose(&mut rs, 5001, N, Topic::Command);
        plant_holds(&mut rs, 5001, N, HoldReason::Missing, 10);
        let events = [
            events[0].clone(),
            events[1].clone(),
            ev(
                5003,
                Role::Controller,
                SupervisorEventKind::NotRestarted {
                    reason: "policy never".into(),
                },
            ),
        ];
        let a = run(&rs, &p, &events);
        let o = &a.faults[0];
        assert_eq!(o.ended_tick, None);
        assert!(!o.recovered);
        assert!(o.note.contains("not restarted: policy never"), "{}", o.note);
        assert!(!a.passed());
    }

    #[test]
    fn a_window_of_the_records_gives_the_fault_the_whole_run_gives_it() {
        // A soak keeps only a ring of the last seconds: the kill above, analysed over the
        // records from tick 4000 on (and a run that ends at 8000), is the same entry.
        let (p, rs, events) = killed_controller();
        let end = 8000;
        let whole = analyze(&rs[..end], &p, &events, &bounds(), &span(end as u64, 0));
        let window = analyze_window(
            &rs[4000..end],
            4000,
            &p,
            &events,
            &bounds(),
            &span(end as u64, 0),
        );
        assert_eq!(window.faults, whole.faults);
        assert_eq!(window.faults[0].recovered_tick, Some(5600));
        // Ticks before the window are neither lost nor checked.
        assert_eq!(window.unexplained_gaps.total, 0);
        assert!(
            window.bounds_outside_faults.checked_ticks < whole.bounds_outside_faults.checked_ticks
        );
    }

    #[test]
    fn the_launcher_detects_a_death_nobody_in_the_loop_noticed_yet() {
        let p = plan("[[fault]]\nkind = \"kill\"\ntarget = \"observer\"\nstart_s = 0.5\n");
        let mut rs = clean_run();
        // The monitor loses the observer's output from 5004 on; the launcher saw it die
        // at 5002.
        lose(&mut rs, 5004, N, Topic::Estimate);
        let events = [ev(
            5002,
            Role::Observer,
            SupervisorEventKind::Exited {
                status: "signal 9 (SIGKILL)".into(),
                expected: false,
            },
        )];
        let o = &run(&rs, &p, &events).faults[0];
        assert_eq!(o.detected_by, Some(Role::Launcher));
        assert_eq!(o.detected_tick, Some(5002));
        assert_eq!(o.detection_latency_ticks, Some(2));
        assert!(o.note.contains("never came back"), "{}", o.note);
    }

    #[test]
    fn a_killed_plant_never_recovers() {
        let p = plan("[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nstart_s = 0.5\n");
        let rs = clean_run();
        let events = [
            ev(
                5000,
                Role::Plant,
                SupervisorEventKind::Injected {
                    fault: 0,
                    signal: "SIGKILL".into(),
                },
            ),
            ev(
                5001,
                Role::Plant,
                SupervisorEventKind::Exited {
                    status: "signal 9 (SIGKILL)".into(),
                    expected: false,
                },
            ),
        ];
        // The run ended with the plant, after 5001 ticks.
        let a = analyze(&rs, &p, &events, &bounds(), &span(5001, 0));
        let o = &a.faults[0];
        assert!(!o.recovered);
        assert!(!o.note.contains("never injected"), "{}", o.note);
        // Killed at the tick it would have completed next: an empty window, still the
        // launcher's record.
        let a = analyze(&rs, &p, &events, &bounds(), &span(5000, 0));
        let o = &a.faults[0];
        assert_eq!((o.injected_tick, o.window_end_tick), (5000, 5000));
        assert_eq!(o.detected_by, Some(Role::Launcher));
        assert_eq!(o.note, "the plant died: the run ended at tick 5000");
        let a = analyze(&rs, &p, &events, &bounds(), &span(5001, 0));
        let o = &a.faults[0];
        assert_eq!(o.ended_tick, None);
        assert_eq!(o.detected_by, Some(Role::Launcher));
        assert!(
            o.note
                .contains("the plant died: the run ended at tick 5001"),
            "{}",
            o.note
        );
        assert_eq!(o.window_end_tick, 5001);
        assert!(!a.passed());
    }

    #[test]
    fn a_restarted_monitor_s_missed_ticks_are_neither_lost_nor_unexplained() {
        let p = plan("[[fault]]\nkind = \"kill\"\ntarget = \"monitor\"\nstart_s = 0.5\n");
        let mut rs = clean_run();
        for r in &mut rs[..5600] {
            *r = TickRecord::UNKNOWN;
        }
        let events = [
            ev(
                5000,
                Role::Monitor,
                SupervisorEventKind::Injected {
                    fault: 0,
                    signal: "SIGKILL".into(),
                },
            ),
            ev(
                5001,
                Role::Monitor,
                SupervisorEventKind::Exited {
                    status: "signal 9 (SIGKILL)".into(),
                    expected: false,
                },
            ),
            ev(
                5100,
                Role::Monitor,
                SupervisorEventKind::Restarted { attempt: 1, pid: 9 },
            ),
        ];
        let a = analyze(&rs, &p, &events, &bounds(), &span(N, 5600));
        let o = &a.faults[0];
        assert_eq!(o.ended_tick, Some(5100));
        assert_eq!(o.detected_by, Some(Role::Launcher));
        assert_eq!(o.samples_lost.total(), 0);
        // The first tick with known errors.
        assert_eq!(o.recovered_tick, Some(5600));
        assert_eq!(a.unexplained_gaps.total, 0);
        assert_eq!(a.bounds_outside_faults.checked_ticks, N - 5600);
        assert!(a.passed(), "{a:#?}");

        // Without a Restarted event, the monitor's own start is when it was back.
        let a = analyze(&rs, &p, &events[..2], &bounds(), &span(N, 5600));
        assert_eq!(a.faults[0].ended_tick, Some(5600));
        // And without any fault, the missed ticks are not gaps either.
        let a = analyze(&rs, &FaultPlan::empty(), &[], &bounds(), &span(N, 5600));
        assert!(a.passed(), "{a:#?}");
    }

    #[test]
    fn a_fault_after_the_run_s_end_was_never_injected() {
        let p =
            plan("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 1.5\nticks = 10\n");
        let a = analyze(&clean_run(), &p, &[], &bounds(), &span(10_000, 0));
        let o = &a.faults[0];
        assert!(!o.recovered);
        assert!(o.note.contains("never injected"), "{}", o.note);
        assert_eq!(o.window_end_tick, 10_000);
    }

    #[test]
    fn the_record_s_errors_come_from_the_row() {
        use nmpc_core::Vector;
        let row = Row::<2> {
            t: 0.0,
            q: Vector::<2>::new(1.0, 2.0),
            dq: Vector::<2>::new(0.5, 0.0),
            qhat: Vector::<2>::new(1.0, 2.5),
            dqhat: Vector::<2>::new(0.0, f64::NAN),
            qr: Vector::<2>::new(0.75, 2.0),
            dqr: Vector::<2>::zeros(),
            u: Vector::<2>::zeros(),
            eta: Vector::<2>::zeros(),
        };
        let mut r = TickRecord::UNKNOWN;
        assert!(!r.errors_known());
        r.set_row(&row);
        assert!(r.errors_known());
        assert_eq!(r.tracking_error, 0.25);
        assert_eq!(r.observer_angle_error, 0.5);
        assert_eq!(r.observer_velocity_error, f32::INFINITY);
        assert!(!r.within(&bounds()));
        assert!(std::mem::size_of::<TickRecord>() <= 32);
    }
}
