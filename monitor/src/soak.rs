//! Soak mode (`--soak-interval-s S`): runs of hours in bounded memory, written interval by
//! interval so that a soak killed mid-way leaves readable files up to its last complete
//! interval.
//!
//! Intervals are by sample time: interval `i` covers the ticks `k` with
//! `i S <= k h < (i + 1) S`, i.e. `[ceil(i S / h), ceil((i + 1) S / h))` (integer ns, exact;
//! [`Grid`]). Everything is attributed to the interval of its tick, not of its arrival: a
//! row, a lost tick, truth `k`'s miss and hold reason, and every value the [`Timing`] records
//! into the loop-latency, hop and wake-lateness histograms (through [`TickValues`], so the
//! values are exactly the whole run's, the coordinated-omission rule for misses included).
//!
//! An interval is written when it is complete: every one of its ticks has been assembled
//! (or settled as lost) and every loop topic has passed its last tick, so no value of its
//! ticks can still come (the pending misses of its ticks are then resolved without their
//! command, see [`Timing::resolve_misses_before`]); at the end of the run the partial last
//! interval is written too. Two intervals are open at a time (the current one and the next,
//! for samples of the next interval that arrive before the current one is complete); a
//! sample of a later interval still (a topic stalled for a whole interval) closes the current
//! one early, marked `closed_early`, and what comes afterwards for its ticks is counted in
//! the interval then current. So memory is two [`IntervalRecorder`]s, whatever the length.
//!
//! Per interval, in this order:
//! 1. `latency.hlog` ([`HLOG_FILE`]): one interval of [`SOAK_TAGS`] via
//!    [`IntervalRecorder::write_and_reset`] (start = the interval's start sample time after
//!    BaseTime = the wall-clock time of tick 0; length = the sample time it covers; values
//!    in ns; each line written with one `write(2)` and `fdatasync`ed);
//! 2. `intervals.jsonl` ([`JSONL_FILE`]): one [`IntervalLine`] as a JSON line, written with
//!    one `write(2)` and `fdatasync`ed.
//!
//! Nothing here allocates per tick: the recorders are allocated at the start, routing a tick
//! is two comparisons, and the per-interval figures are fixed arrays.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use anyhow::{Context, Result};
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::scenario::Bounds;
use nmpc_core::Row;
use nmpc_msgs::{HoldReason, Truth};
use nmpc_soak::hlog::{
    HlogWriter, IntervalRecorder, HOP_COMMAND_PLANT, HOP_ESTIMATE_CONTROLLER,
    HOP_MEASUREMENT_OBSERVER, LOOP_LATENCY, SOAK_TAGS, WAKE_LATENESS,
};
use nmpc_soak::verdict::MISS_SHADOW_S;
use serde::Serialize;
use serde_json::{json, Value};
use tracing::warn;

#[cfg(doc)]
use crate::timing::Timing;
use crate::timing::{HIGHEST_NS, SIGFIG};
use nmpc_analysis::hist::{Hist, TickValues};

/// The interval log, in the output directory.
pub const HLOG_FILE: &str = "latency.hlog";
/// The per-interval summaries, one JSON object per line, in the output directory.
pub const JSONL_FILE: &str = "intervals.jsonl";

/// A fault's window is kept this many ticks after its end for [`Soak::exclude`]'s check
/// (truths and rows come a little out of order; 1 s at 10 kHz).
const EXCLUDE_SLACK_TICKS: u64 = 10_000;

/// The most recent missed ticks remembered for [`MISS_SHADOW_S`] (preallocated; when full
/// the oldest is dropped: at 10 kHz a shadow of 5,000 ticks holds at most this many misses
/// of a loop that misses one tick in five).
const MISS_MEMORY: usize = 1024;

/// The interval log tag of a histogram, for the five the soak logs.
pub fn soak_tag(h: Hist) -> Option<&'static str> {
    match h {
        Hist::Loop => Some(LOOP_LATENCY),
        Hist::HopMeasurementObserver => Some(HOP_MEASUREMENT_OBSERVER),
        Hist::HopEstimateController => Some(HOP_ESTIMATE_CONTROLLER),
        Hist::HopCommandPlant => Some(HOP_COMMAND_PLANT),
        Hist::WakeLateness => Some(WAKE_LATENESS),
        Hist::ObserverCompute | Hist::ControllerCompute | Hist::PlantIntegration => None,
    }
}

/// The interval grid of a run: period `h_ns`, interval `interval_ns`, `n_ticks` planned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    /// The period h, ns.
    pub h_ns: u64,
    /// The interval S, ns.
    pub interval_ns: u64,
    /// The planned ticks.
    pub n_ticks: u64,
    /// The arm's joints n (the intervals' per-joint figures are of the first n).
    pub joints: usize,
}

impl Grid {
    /// The same grid for an arm of `n` joints (the paper's two by default).
    pub fn with_joints(mut self, n: usize) -> Self {
        self.joints = n.min(MAX_JOINTS);
        self
    }

    /// The grid; `None` unless `0 < h_ns <= interval_ns` (so every interval has a tick).
    pub fn new(h_ns: u64, interval_ns: u64, n_ticks: u64) -> Option<Self> {
        (h_ns > 0 && interval_ns >= h_ns).then_some(Self {
            h_ns,
            interval_ns,
            n_ticks,
            joints: nmpc_core::JOINTS,
        })
    }

    /// The interval of tick `k`: `floor(k h / S)`.
    #[inline]
    pub fn interval_of(&self, k: u64) -> u64 {
        let i = u128::from(k) * u128::from(self.h_ns) / u128::from(self.interval_ns);
        u64::try_from(i).unwrap_or(u64::MAX)
    }

    /// The first tick of interval `i`: `ceil(i S / h)`.
    #[inline]
    pub fn first_tick(&self, i: u64) -> u64 {
        let k = (u128::from(i) * u128::from(self.interval_ns)).div_ceil(u128::from(self.h_ns));
        u64::try_from(k).unwrap_or(u64::MAX)
    }

    /// The start of interval `i`, ns of sample time.
    pub fn start_ns(&self, i: u64) -> u64 {
        i.saturating_mul(self.interval_ns)
    }

    /// The sample time interval `i` covers when the run ends after `end_tick` ticks, ns:
    /// `min((i + 1) S, end_tick h) - i S`.
    pub fn length_ns(&self, i: u64, end_tick: u64) -> u64 {
        let end = self
            .start_ns(i)
            .saturating_add(self.interval_ns)
            .min(end_tick.saturating_mul(self.h_ns));
        end.saturating_sub(self.start_ns(i))
    }
}

/// Whether the plant held its torque at a tick for the loop's timing (no command in time, a
/// command of another tick, one the controller rejected for a late estimate, or a tick it
/// woke too late to ask for), not for a command it could not apply.
fn held_by_timing(hold: HoldReason) -> bool {
    matches!(
        hold,
        HoldReason::Missing | HoldReason::Stale | HoldReason::Rejected | HoldReason::Skipped
    )
}

/// The NaN-propagating max (a NaN error stays visible, as in the assessment).
#[inline]
fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
    }
}

/// What an open interval has accumulated.
struct Bucket {
    index: u64,
    /// First tick.
    first: u64,
    /// One past the last tick (the next interval's first).
    end: u64,
    recorder: IntervalRecorder,
    rows: u64,
    lost: u64,
    misses: u64,
    holds: [u64; HoldReason::COUNT],
    window_rows: u64,
    fault_window_rows: u64,
    bounds_ok: bool,
    /// Rows in the bounds window that broke a bound, and of them those in a miss's shadow.
    broken_rows: u64,
    broken_after_miss_rows: u64,
    /// The first row that broke a bound, and the first with no miss in its shadow.
    first_broken: Option<u64>,
    first_broken_own: Option<u64>,
    tracking_max: [f64; MAX_JOINTS],
    observer_angle_max: [f64; MAX_JOINTS],
    observer_velocity_max: [f64; MAX_JOINTS],
}

impl Bucket {
    fn new(grid: &Grid, index: u64) -> Result<Self> {
        let recorder = IntervalRecorder::new(&SOAK_TAGS, HIGHEST_NS, SIGFIG)
            .context("creating the interval histograms")?;
        let mut b = Self {
            index: 0,
            first: 0,
            end: 0,
            recorder,
            rows: 0,
            lost: 0,
            misses: 0,
            holds: [0; HoldReason::COUNT],
            window_rows: 0,
            fault_window_rows: 0,
            bounds_ok: true,
            broken_rows: 0,
            broken_after_miss_rows: 0,
            first_broken: None,
            first_broken_own: None,
            tracking_max: [0.0; MAX_JOINTS],
            observer_angle_max: [0.0; MAX_JOINTS],
            observer_velocity_max: [0.0; MAX_JOINTS],
        };
        b.reset(grid, index);
        Ok(b)
    }

    /// Makes it interval `index`, empty (the recorder is emptied by its write).
    fn reset(&mut self, grid: &Grid, index: u64) {
        self.index = index;
        self.first = grid.first_tick(index);
        self.end = grid.first_tick(index.saturating_add(1));
        self.rows = 0;
        self.lost = 0;
        self.misses = 0;
        self.holds = [0; HoldReason::COUNT];
        self.window_rows = 0;
        self.fault_window_rows = 0;
        self.bounds_ok = true;
        self.broken_rows = 0;
        self.broken_after_miss_rows = 0;
        self.first_broken = None;
        self.first_broken_own = None;
        self.tracking_max = [0.0; MAX_JOINTS];
        self.observer_angle_max = [0.0; MAX_JOINTS];
        self.observer_velocity_max = [0.0; MAX_JOINTS];
    }

    /// Adds row `k`: the maxima over every row, the bounds over the rows in the window (the
    /// assessment's rule: a NaN error or one beyond its bound violates it) but those inside
    /// a fault's window (`excluded`: the fault's analysis judges them); a broken row is
    /// counted as a miss's when `after_miss` (a missed tick within [`MISS_SHADOW_S`]).
    /// True when this row broke a bound.
    #[inline]
    fn push_row(
        &mut self,
        k: u64,
        row: &Row<MAX_JOINTS>,
        b: &Bounds,
        excluded: bool,
        after_miss: bool,
    ) -> bool {
        self.rows += 1;
        self.fault_window_rows += u64::from(excluded);
        let in_window = !excluded && row.t >= b.window_start_s && row.t <= b.window_end_s;
        self.window_rows += u64::from(in_window);
        let e = row.tracking_error();
        let eq = row.observer_angle_error();
        let ev = row.observer_velocity_error();
        let mut broken = false;
        for i in 0..MAX_JOINTS {
            let (ae, aq, av) = (e[i].abs(), eq[i].abs(), ev[i].abs());
            self.tracking_max[i] = nan_max(self.tracking_max[i], ae);
            self.observer_angle_max[i] = nan_max(self.observer_angle_max[i], aq);
            self.observer_velocity_max[i] = nan_max(self.observer_velocity_max[i], av);
            if in_window
                && !(ae <= b.tracking_error_rad
                    && aq <= b.observer_angle_error_rad
                    && av <= b.observer_velocity_error_rad_s)
            {
                broken = true;
            }
        }
        if broken {
            self.bounds_ok = false;
            self.broken_rows += 1;
            self.first_broken.get_or_insert(k);
            if after_miss {
                self.broken_after_miss_rows += 1;
            } else {
                self.first_broken_own.get_or_insert(k);
            }
        }
        broken
    }
}

/// `{p50, p99, p99_9, max, count}` of an interval's loop latency, us (`null` when empty).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencySummary {
    /// Median, us.
    pub p50: Option<f64>,
    /// 99th percentile, us.
    pub p99: Option<f64>,
    /// 99.9th percentile, us.
    pub p99_9: Option<f64>,
    /// Max, us.
    pub max: Option<f64>,
    /// Values recorded.
    pub count: u64,
}

/// `{p99, max}` of an interval's wake lateness, us (`null` when empty).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TailSummary {
    /// 99th percentile, us.
    pub p99: Option<f64>,
    /// Max, us.
    pub max: Option<f64>,
}

/// The hold reasons of an interval's truths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Holds {
    /// Command k applied.
    pub applied: u64,
    /// No command k within the budget.
    pub missing: u64,
    /// Command k not finite.
    pub not_finite: u64,
    /// Command k out of range.
    pub out_of_range: u64,
    /// Command k not of tick k.
    pub stale: u64,
    /// Command k marked rejected by the controller.
    pub rejected: u64,
}

/// One line of `intervals.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntervalLine {
    /// 0-based interval number.
    pub index: u64,
    /// Start, s of sample time (`index * S`).
    pub start_s: f64,
    /// Sample time covered, s (S, or less for the last interval of the run).
    pub length_s: f64,
    /// Rows assembled.
    pub ticks: u64,
    /// Ticks settled without a row (truth or estimate lost).
    pub lost: u64,
    /// Deadline misses (truths with the miss flag).
    pub misses: u64,
    /// The truths' hold reasons.
    pub holds: Holds,
    /// The loop latency, us.
    pub loop_latency_us: LatencySummary,
    /// The plant's wake lateness, us.
    pub wake_lateness_us: TailSummary,
    /// Max |q - qr| per joint over the interval's rows, rad (`null`: no row, or NaN).
    pub tracking_max_rad: PerJoint,
    /// Max |q - q^| per joint, rad.
    pub observer_angle_max_rad: PerJoint,
    /// Max |q' - v^| per joint, rad/s.
    pub observer_velocity_max_rad_s: PerJoint,
    /// Rows inside the scenario's bounds window (outside the faults' windows).
    pub window_ticks: u64,
    /// Rows inside a hand fault's window (from 0.5 s before its start to 5 s after its
    /// end): their misses and bounds are the fault's, judged over its window.
    pub fault_window_ticks: u64,
    /// True when every row inside the bounds window kept every bound.
    pub bounds_ok: bool,
    /// Rows inside the bounds window (outside the faults' windows) that broke a bound.
    pub bounds_broken_ticks: u64,
    /// Of them, those at most [`MISS_SHADOW_S`] after a tick the loop missed: the miss's.
    pub bounds_broken_after_miss_ticks: u64,
    /// The first tick that broke a bound (`null`: none).
    pub first_broken_tick: Option<u64>,
    /// The first tick that broke a bound with no missed tick in the shadow before it: the
    /// controller's own (`null`: none).
    pub first_broken_own_tick: Option<u64>,
    /// True when the interval was written before it was complete (a topic stalled for a
    /// whole interval); what came later for its ticks is in the next interval.
    pub closed_early: bool,
    /// `CLOCK_MONOTONIC` ns at which the line was written.
    pub wall_time_ns: u64,
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

/// A figure per joint of an arm of n joints, kept in an array of the capacity (no
/// allocation per interval) and written as a list of n.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerJoint {
    /// n.
    pub n: usize,
    /// The figures; entries past n are not written.
    pub values: [Option<f64>; MAX_JOINTS],
}

impl Serialize for PerJoint {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let mut seq = s.serialize_seq(Some(self.n))?;
        for v in &self.values[..self.n.min(MAX_JOINTS)] {
            seq.serialize_element(v)?;
        }
        seq.end()
    }
}

fn maxima(rows: u64, m: &[f64; MAX_JOINTS], n: usize) -> PerJoint {
    PerJoint {
        n,
        values: std::array::from_fn(|i| (rows > 0 && m[i].is_finite()).then_some(m[i])),
    }
}

impl IntervalLine {
    fn of(b: &Bucket, length_ns: u64, grid: &Grid, closed_early: bool, wall_time_ns: u64) -> Self {
        let lat = b.recorder.histogram(LOOP_LATENCY);
        let q = |q: f64| {
            lat.filter(|h| !h.is_empty())
                .map(|h| us(h.value_at_quantile(q)))
        };
        let wake = b
            .recorder
            .histogram(WAKE_LATENESS)
            .filter(|h| !h.is_empty());
        Self {
            index: b.index,
            start_s: grid.start_ns(b.index) as f64 / 1e9,
            length_s: length_ns as f64 / 1e9,
            ticks: b.rows,
            lost: b.lost,
            misses: b.misses,
            holds: Holds {
                applied: b.holds[HoldReason::Applied as usize],
                missing: b.holds[HoldReason::Missing as usize],
                not_finite: b.holds[HoldReason::NotFinite as usize],
                out_of_range: b.holds[HoldReason::OutOfRange as usize],
                stale: b.holds[HoldReason::Stale as usize],
                rejected: b.holds[HoldReason::Rejected as usize],
            },
            loop_latency_us: LatencySummary {
                p50: q(0.5),
                p99: q(0.99),
                p99_9: q(0.999),
                max: lat.filter(|h| !h.is_empty()).map(|h| us(h.max())),
                count: lat.map_or(0, |h| h.len()),
            },
            wake_lateness_us: TailSummary {
                p99: wake.map(|h| us(h.value_at_quantile(0.99))),
                max: wake.map(|h| us(h.max())),
            },
            tracking_max_rad: maxima(b.rows, &b.tracking_max, grid.joints),
            observer_angle_max_rad: maxima(b.rows, &b.observer_angle_max, grid.joints),
            observer_velocity_max_rad_s: maxima(b.rows, &b.observer_velocity_max, grid.joints),
            window_ticks: b.window_rows,
            fault_window_ticks: b.fault_window_rows,
            bounds_ok: b.bounds_ok,
            bounds_broken_ticks: b.broken_rows,
            bounds_broken_after_miss_ticks: b.broken_after_miss_rows,
            first_broken_tick: b.first_broken,
            first_broken_own_tick: b.first_broken_own,
            closed_early,
            wall_time_ns,
        }
    }
}

/// The soak's interval accounting and its two files.
pub struct Soak {
    grid: Grid,
    bounds: Bounds,
    /// The open intervals: `buckets[cur]` and the next one.
    buckets: [Bucket; 2],
    cur: usize,
    /// One past the last tick whose row was seen: the ticks from here to the assembler's
    /// next tick were settled as lost.
    cursor: u64,
    /// Where the run ends: the planned ticks, then the completed ones at [`Soak::finish`].
    end_tick: u64,
    hlog: HlogWriter,
    jsonl: File,
    jsonl_path: PathBuf,
    line: Vec<u8>,
    written: u64,
    closed_early: u64,
    /// Intervals in which a bound was broken (inside the bounds window), counted at the
    /// interval's first broken row.
    out_of_bounds: u64,
    /// The most recent missed ticks (at most [`MISS_MEMORY`], in arrival order), for the
    /// shadow a miss casts on the bounds.
    misses_recent: std::collections::VecDeque<u64>,
    /// [`MISS_SHADOW_S`] in ticks.
    shadow_ticks: u64,
    error: Option<String>,
    /// The hand faults' windows `[from, to)` not yet passed, in start order: their ticks'
    /// misses and bounds are the faults' (each judged over its window), not the interval's.
    excluded: std::collections::VecDeque<(u64, u64)>,
    /// Every hand fault's window (for the run's accounts at the end).
    windows: Vec<(u64, u64)>,
    /// Ticks lost (no row) inside a fault's window: the fault's, analysed with it.
    lost_in_windows: u64,
    /// A restarted monitor's first tick ([`Soak::start_at`]): the intervals before its
    /// interval were its predecessor's, checked and written by it.
    resumed_at: Option<u64>,
    /// The start ticks of the monitor kills ordered ([`Soak::note_monitor_kill`]).
    monitor_kills: Vec<u64>,
}

impl std::fmt::Debug for Soak {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Soak")
            .field("grid", &self.grid)
            .field("current", &self.buckets[self.cur].index)
            .field("written", &self.written)
            .field("closed_early", &self.closed_early)
            .field("error", &self.error)
            .finish_non_exhaustive()
    }
}

/// `SystemTime` of the `CLOCK_MONOTONIC` instant `mono_ns` (the hlog's BaseTime).
pub fn wall_time_of(mono_ns: u64) -> SystemTime {
    let (sys, mono) = (SystemTime::now(), nmpc_rt::now_ns());
    if mono >= mono_ns {
        sys - Duration::from_nanos(mono - mono_ns)
    } else {
        sys + Duration::from_nanos(mono_ns - mono)
    }
}

impl Soak {
    /// Creates (truncating) `dir/latency.hlog` (header written, BaseTime = StartTime =
    /// `base_time`, the wall-clock time of tick 0) and `dir/intervals.jsonl` (empty), and
    /// the two open intervals. `resume` (a restarted monitor): both files are the ones its
    /// predecessor began, appended to; then [`Soak::start_at`] its first tick.
    pub fn create(
        dir: &Path,
        grid: Grid,
        bounds: Bounds,
        base_time: SystemTime,
        resume: bool,
    ) -> Result<Self> {
        let hlog_path = dir.join(HLOG_FILE);
        let hlog = if resume {
            HlogWriter::append(&hlog_path, &SOAK_TAGS, base_time)
        } else {
            HlogWriter::create(&hlog_path, &SOAK_TAGS, base_time)
        }
        .with_context(|| format!("opening {}", hlog_path.display()))?;
        let jsonl_path = dir.join(JSONL_FILE);
        let jsonl = if resume {
            nmpc_fs::append_file(&jsonl_path)
        } else {
            nmpc_fs::create_file(&jsonl_path)
        }
        .with_context(|| format!("opening {}", jsonl_path.display()))?;
        Ok(Self {
            grid,
            bounds,
            buckets: [Bucket::new(&grid, 0)?, Bucket::new(&grid, 1)?],
            cur: 0,
            cursor: 0,
            end_tick: grid.n_ticks,
            hlog,
            jsonl,
            jsonl_path,
            line: Vec::with_capacity(1024),
            written: 0,
            closed_early: 0,
            out_of_bounds: 0,
            misses_recent: std::collections::VecDeque::with_capacity(MISS_MEMORY),
            shadow_ticks: (MISS_SHADOW_S * 1e9 / grid.h_ns as f64).round() as u64,
            error: None,
            excluded: Default::default(),
            windows: Vec::new(),
            lost_in_windows: 0,
            resumed_at: None,
            monitor_kills: Vec::new(),
        })
    }

    /// A restarted monitor's first tick `k0`: the open intervals become `k0`'s and the next
    /// (the ones before were its predecessor's to write), with no tick lost before `k0`.
    pub fn start_at(&mut self, k0: u64) {
        let i = self.grid.interval_of(k0);
        let grid = self.grid;
        self.buckets[0].reset(&grid, i);
        self.buckets[1].reset(&grid, i.saturating_add(1));
        self.cur = 0;
        self.cursor = k0;
        self.resumed_at = Some(k0);
    }

    /// A kill of the monitor ordered at tick `start`: the checks a killed monitor had made
    /// since its last written interval die with it, the kill's doing.
    pub fn note_monitor_kill(&mut self, start: u64) {
        self.monitor_kills.push(start);
    }

    /// The ticks a monitor restarted after a monitor kill ([`Soak::note_monitor_kill`])
    /// starts behind: from the interval its predecessor was in (checked by it, never
    /// written) to its own first tick. They are the kill's, counted here, not unchecked.
    /// 0 for a first monitor, or one restarted after no monitor kill (a crash: those ticks
    /// are unchecked).
    pub fn lost_with_killed_monitor(&self) -> u64 {
        match self.resumed_at {
            Some(k0) if self.monitor_kills.iter().any(|&t| t < k0) => {
                k0 - self.grid.first_tick(self.grid.interval_of(k0)).min(k0)
            }
            _ => 0,
        }
    }

    /// Of the ticks a restarted monitor missed (`missed`, `[from, to)` ranges) and the
    /// ticks lost (`lost` in all), those nobody checked: not before the interval its
    /// predecessor was in when it died (the predecessor judged and wrote those), not those
    /// its killed predecessor had checked unwritten ([`Soak::lost_with_killed_monitor`]),
    /// and not inside a fault's window (the fault's analysis judges them: a kill's lost
    /// samples).
    pub fn unchecked(&self, lost: u64, missed: &[[u64; 2]]) -> u64 {
        let written_before = self.resumed_at.map_or(0, |k0| {
            self.grid.first_tick(self.grid.interval_of(k0)) + self.lost_with_killed_monitor()
        });
        let missed: u64 = missed
            .iter()
            .map(|&[a, b]| {
                let a = a.max(written_before);
                b.saturating_sub(a) - self.in_windows(a, b).min(b.saturating_sub(a))
            })
            .sum();
        lost.saturating_sub(self.lost_in_windows) + missed
    }

    /// Ticks lost inside the faults' windows so far.
    pub fn lost_in_fault_windows(&self) -> u64 {
        self.lost_in_windows
    }

    /// How many of the ticks `[from, to)` are inside a fault's window.
    fn in_windows(&self, from: u64, to: u64) -> u64 {
        self.windows
            .iter()
            .map(|&(a, b)| to.min(b).saturating_sub(from.max(a)))
            .sum()
    }

    /// A hand fault's window `[from, to)`: its ticks' misses and bounds are left out of the
    /// intervals (counted as `fault_window_ticks`). Windows come in start order.
    pub fn exclude(&mut self, from: u64, to: u64) {
        self.excluded.push_back((from, to));
        self.windows.push((from, to));
    }

    /// Whether tick `k` is inside a fault's window (the windows passed are dropped: ticks
    /// come nearly in order).
    #[inline]
    fn excluded(&mut self, k: u64) -> bool {
        while let Some(&(_, to)) = self.excluded.front() {
            if to + EXCLUDE_SLACK_TICKS > k {
                break;
            }
            self.excluded.pop_front();
        }
        self.excluded.iter().any(|&(from, to)| from <= k && k < to)
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Intervals written so far.
    pub fn intervals_written(&self) -> u64 {
        self.written
    }

    /// The first write error, if any (writing stopped there).
    pub fn error(&self) -> Option<&str> {
        self.error.as_deref()
    }

    /// The index of the bucket of tick `k`, closing the current interval early while `k` is
    /// beyond the next one. A tick of an interval already written goes to the current one.
    #[inline]
    fn slot_of(&mut self, k: u64) -> usize {
        loop {
            if k < self.buckets[self.cur].end {
                return self.cur;
            }
            if k < self.buckets[self.cur ^ 1].end {
                return self.cur ^ 1;
            }
            self.close_current(true);
        }
    }

    /// Adds truth `t` (a new seq): its miss flag (not inside a fault's window) and hold
    /// reason.
    #[inline]
    pub fn on_truth(&mut self, t: &Truth) {
        let excluded = self.excluded(t.header.seq);
        let i = self.slot_of(t.header.seq);
        let b = &mut self.buckets[i];
        b.misses += u64::from(t.is_miss() && !excluded);
        let hold = HoldReason::from_u32(t.hold_reason);
        b.holds[hold as usize] += 1;
        if t.is_miss() || held_by_timing(hold) {
            if self.misses_recent.len() == MISS_MEMORY {
                self.misses_recent.pop_front();
            }
            self.misses_recent.push_back(t.header.seq);
        }
    }

    /// Whether a tick the loop missed is at most [`MISS_SHADOW_S`] before tick `k` (or at
    /// it). Misses older than the shadow of `k` are forgotten (rows come in tick order).
    #[inline]
    fn after_miss(&mut self, k: u64) -> bool {
        let from = k.saturating_sub(self.shadow_ticks);
        while self.misses_recent.front().is_some_and(|&m| m < from) {
            self.misses_recent.pop_front();
        }
        // Truths come nearly in order: a later miss may precede an earlier one here.
        self.misses_recent.iter().any(|&m| from <= m && m <= k)
    }

    /// Adds row `k` (rows come in tick order; the ticks skipped since the last one were
    /// settled as lost); true when it is inside a hand fault's window (the fault's analysis
    /// judges it, not the run's bounds).
    #[inline]
    pub fn on_row(&mut self, k: u64, row: &Row<MAX_JOINTS>) -> bool {
        if k > self.cursor {
            self.add_lost(self.cursor, k);
        }
        self.cursor = self.cursor.max(k + 1);
        let excluded = self.excluded(k);
        let after_miss = self.after_miss(k);
        let i = self.slot_of(k);
        let b = &mut self.buckets[i];
        let first = b.bounds_ok;
        if b.push_row(k, row, &self.bounds, excluded, after_miss) && first {
            self.out_of_bounds += 1;
        }
        excluded
    }

    /// Counts the ticks `from..to` as lost, each in its interval.
    fn add_lost(&mut self, from: u64, to: u64) {
        self.lost_in_windows += self.in_windows(from, to);
        let mut k = from;
        while k < to {
            let i = self.slot_of(k);
            let b = &mut self.buckets[i];
            let stop = to.min(b.end);
            b.lost += stop - k;
            k = stop;
        }
    }

    /// The end tick of the current interval when it is complete: it has ticks, and every
    /// tick below its end is `settled` (the assembler's next tick and every loop topic's next
    /// seq are at or past it). Call [`Timing::resolve_misses_before`] with it, then
    /// [`Soak::close_complete`].
    pub fn complete_end(&self, settled: u64) -> Option<u64> {
        let b = &self.buckets[self.cur];
        let end = b.end.min(self.grid.n_ticks);
        (b.first < end && end <= settled).then_some(end)
    }

    /// Writes the current interval, complete up to `end` ([`Soak::complete_end`]): the
    /// ticks from the last row to `end` were lost.
    pub fn close_complete(&mut self, end: u64) {
        if self.cursor < end {
            self.add_lost(self.cursor, end);
            self.cursor = end;
        }
        self.close_current(false);
    }

    /// Intervals with a bound broken so far, counted at each one's first broken row (a
    /// flight recorder writes out shortly after each new one, so that it holds the break).
    pub fn out_of_bounds(&self) -> u64 {
        self.out_of_bounds
    }

    /// Ends the run after `completed` ticks, of which the assembler settled `settled` (its
    /// next tick): counts the lost tail and writes every interval left with ticks below
    /// `completed` (the last one partial).
    pub fn finish(&mut self, completed: u64, settled: u64) {
        self.end_tick = completed.min(self.grid.n_ticks);
        let settled = settled.min(self.end_tick);
        if self.cursor < settled {
            self.add_lost(self.cursor, settled);
            self.cursor = settled;
        }
        while self.buckets[self.cur].first < self.end_tick {
            self.close_current(false);
        }
    }

    /// Writes the current interval, makes the next one current and opens the one after.
    fn close_current(&mut self, early: bool) {
        let cur = self.cur;
        if self.error.is_none() {
            match self.write(cur, early) {
                Ok(()) => {
                    self.written += 1;
                    self.closed_early += u64::from(early);
                }
                Err(e) => {
                    let msg = format!("{e:#}");
                    warn!("soak: {msg}; no further intervals are written");
                    self.error = Some(msg);
                }
            }
        }
        if self.error.is_some() {
            // The recorder was not emptied by a write: start it afresh (this path only).
            if let Ok(r) = IntervalRecorder::new(&SOAK_TAGS, HIGHEST_NS, SIGFIG) {
                self.buckets[cur].recorder = r;
            }
        }
        let next = self.buckets[cur].index.saturating_add(2);
        let grid = self.grid;
        self.buckets[cur].reset(&grid, next);
        self.cur ^= 1;
    }

    /// Writes bucket `i`: its interval into the hlog (emptying its recorder), then its line.
    fn write(&mut self, i: usize, early: bool) -> Result<()> {
        let b = &mut self.buckets[i];
        let length_ns = self.grid.length_ns(b.index, self.end_tick);
        let start = Duration::from_nanos(self.grid.start_ns(b.index));
        // The line's figures first: the hlog's write empties the recorder.
        let mut line = IntervalLine::of(b, length_ns, &self.grid, early, 0);
        b.recorder
            .write_and_reset(&mut self.hlog, start, Duration::from_nanos(length_ns))
            .context("writing the interval log")?;
        line.wall_time_ns = nmpc_rt::now_ns();
        self.line.clear();
        serde_json::to_writer(&mut self.line, &line).context("serializing an interval")?;
        self.line.push(b'\n');
        let path = &self.jsonl_path;
        self.jsonl
            .write_all(&self.line)
            .and_then(|()| self.jsonl.sync_data())
            .with_context(|| format!("writing {}", path.display()))
    }

    /// The `soak` section of `report.json`.
    pub fn section(&self) -> Value {
        json!({
            "interval_s": self.grid.interval_ns as f64 / 1e9,
            "hlog": HLOG_FILE,
            "intervals_jsonl": JSONL_FILE,
            "tags": SOAK_TAGS,
            "intervals_written": self.written,
            "intervals_closed_early": self.closed_early,
            "bounds_miss_shadow_s": MISS_SHADOW_S,
            "error": self.error,
        })
    }
}

impl TickValues for Soak {
    #[inline]
    fn value(&mut self, h: Hist, k: u64, ns: u64) {
        if let Some(tag) = soak_tag(h) {
            let i = self.slot_of(k);
            // The tag is one of the recorder's: recording cannot fail.
            let _ = self.buckets[i].recorder.record(tag, ns);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::Header;
    use nmpc_soak::hlog::read_hlog;

    const H: u64 = 100_000;

    fn bounds() -> Bounds {
        Bounds {
            window_start_s: 0.45e-3,
            window_end_s: 1.0,
            tracking_error_rad: 1e-3,
            observer_angle_error_rad: 1e-3,
            observer_velocity_error_rad_s: 1e-2,
            divergence_limit: 1e8,
        }
    }

    fn row(k: u64, err: f64) -> Row<MAX_JOINTS> {
        let mut row = Row::zeros(k as f64 * 1e-4);
        row.q[0] = err;
        row
    }

    fn truth(k: u64, miss: bool) -> Truth {
        Truth {
            header: Header::new(k, k * H),
            deadline_miss: u32::from(miss),
            hold_reason: if miss {
                HoldReason::Missing as u32
            } else {
                HoldReason::Applied as u32
            },
            ..Truth::default()
        }
    }

    fn lines(dir: &Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.join(JSONL_FILE))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    #[test]
    fn the_grid_is_exact_in_integer_ns() {
        // S = 1 ms, h = 0.1 ms: 10 ticks an interval.
        let g = Grid::new(H, 1_000_000, 35).unwrap();
        assert_eq!(g.interval_of(0), 0);
        assert_eq!(g.interval_of(9), 0);
        assert_eq!(g.interval_of(10), 1);
        assert_eq!(g.first_tick(3), 30);
        assert_eq!(g.length_ns(3, 35), 500_000);
        assert_eq!(g.length_ns(2, 35), 1_000_000);
        // S = 0.25 ms, h = 0.1 ms: intervals of 3, 2, 3, 2 ticks (t = k h in [i S, (i+1) S)).
        let g = Grid::new(H, 250_000, 100).unwrap();
        let firsts: Vec<u64> = (0..5).map(|i| g.first_tick(i)).collect();
        assert_eq!(firsts, vec![0, 3, 5, 8, 10]);
        for k in 0..100 {
            let i = g.interval_of(k);
            assert!(g.first_tick(i) <= k && k < g.first_tick(i + 1), "{k}");
        }
        assert!(Grid::new(H, H - 1, 10).is_none());
        assert!(Grid::new(0, 1, 10).is_none());
    }

    #[test]
    fn a_faults_window_keeps_its_misses_and_bounds_out_of_the_intervals() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid::new(H, 1_000_000, 20).unwrap();
        let mut s = Soak::create(dir.path(), g, bounds(), SystemTime::now(), false).unwrap();
        s.exclude(6, 14);
        for k in 0..20 {
            // A miss and a broken bound inside the window (7), and outside it (16); rows
            // lost inside it (8, 9) and outside (18).
            let bad = k == 7 || k == 16;
            s.on_truth(&truth(k, bad));
            if ![8, 9, 18].contains(&k) {
                s.on_row(k, &row(k, if bad { 0.01 } else { 1e-4 }));
            }
            if let Some(e) = s.complete_end(k + 1) {
                s.close_complete(e);
            }
        }
        s.finish(20, 20);
        let l = lines(dir.path());
        assert_eq!(l.len(), 2);
        assert_eq!(
            (l[0]["misses"].as_u64(), l[0]["bounds_ok"].as_bool()),
            (Some(0), Some(true))
        );
        assert_eq!(l[0]["fault_window_ticks"], 2);
        assert_eq!(
            (l[0]["ticks"].as_u64(), l[0]["lost"].as_u64()),
            (Some(8), Some(2))
        );
        assert_eq!(
            (l[1]["misses"].as_u64(), l[1]["bounds_ok"].as_bool()),
            (Some(1), Some(false))
        );
        assert_eq!(l[1]["fault_window_ticks"], 4);
        assert_eq!(s.lost_in_fault_windows(), 2);
        assert_eq!(s.unchecked(3, &[]), 1, "the row lost outside the window");
    }

    #[test]
    fn a_restarted_monitor_appends_its_intervals_from_its_first_tick() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid::new(H, 1_000_000, 40).unwrap();
        let base = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
        let mut first = Soak::create(dir.path(), g, bounds(), base, false).unwrap();
        for k in 0..15 {
            first.on_truth(&truth(k, false));
            first.value(Hist::Loop, k, 20_000);
            first.on_row(k, &row(k, 1e-4));
            if let Some(e) = first.complete_end(k + 1) {
                first.close_complete(e);
            }
        }
        assert_eq!(first.intervals_written(), 1);
        drop(first); // killed: interval 1 is never written by it.
        let mut second = Soak::create(dir.path(), g, bounds(), base, true).unwrap();
        second.start_at(17);
        for k in 17..40 {
            second.on_truth(&truth(k, false));
            second.value(Hist::Loop, k, 20_000);
            second.on_row(k, &row(k, 1e-4));
            if let Some(e) = second.complete_end(k + 1) {
                second.close_complete(e);
            }
        }
        second.finish(40, 40);
        let l = lines(dir.path());
        let index: Vec<u64> = l.iter().map(|v| v["index"].as_u64().unwrap()).collect();
        assert_eq!(index, [0, 1, 2, 3]);
        assert_eq!(l[1]["ticks"], 3, "interval 1 from the respawn's first tick");
        assert_eq!(l[1]["lost"], 0);
        let log = nmpc_soak::hlog::read_hlog(&dir.path().join(HLOG_FILE)).unwrap();
        assert_eq!(log.intervals.len(), 4);
        // Ticks 0..17 missed: 0..10 were judged by the first monitor; 10..17 by nobody.
        assert_eq!(second.unchecked(0, &[[0, 17]]), 7);
        assert_eq!(
            second.lost_with_killed_monitor(),
            0,
            "it crashed: no kill ordered"
        );
        // Had the first one been killed by a fault at 12, its checks of 10..17 died with it:
        // the kill's, not unchecked. A kill ordered after the restart explains nothing.
        let mut later = second;
        later.note_monitor_kill(30);
        assert_eq!(later.unchecked(0, &[[0, 17]]), 7);
        later.note_monitor_kill(12);
        assert_eq!(later.lost_with_killed_monitor(), 7);
        assert_eq!(later.unchecked(0, &[[0, 17]]), 0);
    }

    #[test]
    fn intervals_close_when_complete_and_count_rows_lost_ticks_misses_and_values() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid::new(H, 1_000_000, 25).unwrap();
        let base = SystemTime::UNIX_EPOCH + Duration::from_secs(1_700_000_000);
        let mut s = Soak::create(dir.path(), g, bounds(), base, false).unwrap();
        for k in 0..25 {
            s.on_truth(&truth(k, k == 3));
            s.value(Hist::Loop, k, 20_000 + k);
            s.value(Hist::WakeLateness, k, 500);
            s.value(Hist::ObserverCompute, k, 1); // not a soak tag: ignored
            if k != 12 {
                // Row 5 violates the bound in the window; row 4 is before the window.
                let err = if k == 4 || k == 5 { 0.01 } else { 1e-4 };
                s.on_row(k, &row(k, err));
            }
            if let Some(e) = s.complete_end(k + 1) {
                s.close_complete(e);
            }
        }
        // The last interval ends with the planned ticks: complete once tick 24 is in.
        assert_eq!(s.intervals_written(), 3);
        s.finish(25, 25);
        assert_eq!(s.intervals_written(), 3, "nothing left to write");
        let l = lines(dir.path());
        assert_eq!(l.len(), 3);
        assert_eq!(l[0]["ticks"], 10);
        assert_eq!(l[0]["misses"], 1);
        assert_eq!(l[0]["holds"]["missing"], 1);
        assert_eq!(l[0]["holds"]["applied"], 9);
        assert_eq!(l[0]["bounds_ok"], false);
        assert_eq!(l[0]["window_ticks"], 5);
        assert_eq!(l[0]["tracking_max_rad"], json!([0.01, 0.0]));
        assert_eq!(l[1]["ticks"], 9);
        assert_eq!(l[1]["lost"], 1);
        assert_eq!(l[1]["bounds_ok"], true);
        assert_eq!(l[2]["index"], 2);
        assert_eq!(l[2]["ticks"], 5);
        assert_eq!(l[2]["start_s"], 0.002);
        assert_eq!(l[2]["length_s"], 0.0005);
        assert_eq!(l[2]["closed_early"], false);
        for (i, line) in l.iter().enumerate() {
            assert_eq!(line["index"], i);
            assert_eq!(line["wake_lateness_us"]["max"], 0.5);
            assert!(line["wall_time_ns"].as_u64().unwrap() > 0);
        }
        assert_eq!(l[0]["loop_latency_us"]["count"], 10);
        assert_eq!(l[2]["loop_latency_us"]["count"], 5);
        let c = read_hlog(&dir.path().join(HLOG_FILE)).unwrap();
        assert_eq!(c.intervals.len(), 3);
        assert_eq!(c.base_time, Some(Duration::from_secs(1_700_000_000)));
        let counts: Vec<u64> = c
            .intervals
            .iter()
            .map(|i| i.histogram(LOOP_LATENCY).unwrap().len())
            .collect();
        assert_eq!(counts, vec![10, 10, 5]);
        assert_eq!(c.intervals[2].start_offset, Duration::from_millis(2));
        // The format gives seconds with 3 decimals: 0.5 ms reads back as 0.001 s.
        assert_eq!(c.intervals[2].length, Duration::from_millis(1));
        // Interval 1 holds ticks 10..20 only (3 significant digits: 20_010 ~ 20_000).
        let h1 = c.intervals[1].histogram(LOOP_LATENCY).unwrap();
        assert!(h1.equivalent(h1.min(), 20_010) && h1.equivalent(h1.max(), 20_019));
        assert_eq!(s.section()["intervals_written"], 3);
    }

    #[test]
    fn a_value_two_intervals_ahead_closes_the_current_one_early() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid::new(H, 1_000_000, 100).unwrap();
        let mut s = Soak::create(dir.path(), g, bounds(), SystemTime::now(), false).unwrap();
        s.on_row(0, &row(0, 0.0));
        s.value(Hist::Loop, 15, 1_000); // interval 1: both open
        assert_eq!(s.intervals_written(), 0);
        s.value(Hist::Loop, 35, 1_000); // interval 3: 0 and 1 are closed early
        assert_eq!(s.intervals_written(), 2);
        // A late value of interval 0 is counted in the current interval (2).
        s.value(Hist::Loop, 5, 1_000);
        s.finish(40, 1);
        let l = lines(dir.path());
        assert_eq!(l.len(), 4);
        assert_eq!(l[0]["closed_early"], true);
        assert_eq!(l[1]["closed_early"], true);
        assert_eq!(l[2]["closed_early"], false);
        assert_eq!(l[1]["loop_latency_us"]["count"], 1);
        assert_eq!(l[2]["loop_latency_us"]["count"], 1);
        assert_eq!(l[3]["loop_latency_us"]["count"], 1);
        assert_eq!(s.section()["intervals_closed_early"], 2);
        // Empty intervals have null figures.
        assert!(l[2]["tracking_max_rad"][0].is_null());
        assert!(l[1]["wake_lateness_us"]["max"].is_null());
    }

    #[test]
    fn a_break_soon_after_a_missed_tick_is_the_miss_s_and_a_later_one_the_controller_s() {
        let dir = tempfile::tempdir().unwrap();
        // Intervals of 0.1 s (1,000 ticks); the shadow of a miss is 0.5 s (5,000 ticks).
        let g = Grid::new(H, 100_000_000, 12_000).unwrap();
        let mut s = Soak::create(dir.path(), g, bounds(), SystemTime::now(), false).unwrap();
        let mut seen = Vec::new();
        for k in 0..12_000 {
            let mut t = truth(k, k == 1_500);
            if k == 3_000 {
                // A command the controller rejected for a late estimate: the loop's timing.
                t.hold_reason = HoldReason::Rejected as u32;
            }
            if k == 9_000 {
                // One it could not apply: the controller's own, no shadow.
                t.hold_reason = HoldReason::NotFinite as u32;
            }
            s.on_truth(&t);
            // Broken: before any miss (200), 100 ticks after the miss (1,600), 0.5 s after
            // the rejected command (8,000: the shadow's last tick), 0.1 s after a command
            // that was not finite (9,100), and 0.55 s after the rejected one (8,500).
            let bad = [200, 1_600, 8_000, 8_500, 9_100].contains(&k);
            s.on_row(k, &row(k, if bad { 0.01 } else { 1e-4 }));
            if bad {
                // Counted at the break, not when its interval closes.
                seen.push(s.out_of_bounds());
            }
            if let Some(e) = s.complete_end(k + 1) {
                s.close_complete(e);
            }
        }
        s.finish(12_000, 12_000);
        assert_eq!(seen, [1, 2, 3, 3, 4], "one per interval with a break");
        let l = lines(dir.path());
        let of = |i: usize| {
            (
                l[i]["bounds_broken_ticks"].as_u64().unwrap(),
                l[i]["bounds_broken_after_miss_ticks"].as_u64().unwrap(),
                l[i]["first_broken_tick"].as_u64(),
                l[i]["first_broken_own_tick"].as_u64(),
            )
        };
        assert_eq!(of(0), (1, 0, Some(200), Some(200)));
        assert_eq!(of(1), (1, 1, Some(1_600), None));
        assert_eq!(of(8), (2, 1, Some(8_000), Some(8_500)));
        assert_eq!(of(9), (1, 0, Some(9_100), Some(9_100)));
        assert_eq!(of(2), (0, 0, None, None));
        assert!(l[1]["bounds_ok"] == false && l[2]["bounds_ok"] == true);
    }

    #[test]
    fn a_nan_error_in_the_window_breaks_the_bounds_and_reads_as_null() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid::new(H, 1_000_000, 10).unwrap();
        let mut s = Soak::create(dir.path(), g, bounds(), SystemTime::now(), false).unwrap();
        for k in 0..10 {
            s.on_row(k, &row(k, if k == 7 { f64::NAN } else { 0.0 }));
        }
        s.finish(10, 10);
        let l = lines(dir.path());
        assert_eq!(l[0]["bounds_ok"], false);
        assert!(l[0]["tracking_max_rad"][0].is_null());
        assert_eq!(l[0]["tracking_max_rad"][1], 0.0);
    }
}
