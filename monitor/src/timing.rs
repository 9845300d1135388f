//! The loop's latencies in HdrHistograms (ns, 3 significant digits), joined across topics by
//! tick, with coordinated omission handled: a deadline miss is recorded, not dropped.
//!
//! | histogram | value |
//! |---|---|
//! | loop | `truth.command_received_ns - truth.measurement_published_ns` |
//! | measurement -> observer | `estimate.measurement_received_ns - measurement.publish_time_ns` |
//! | estimate -> controller | `command.estimate_received_ns - estimate.publish_time_ns` |
//! | command -> plant | `truth.command_received_ns - command.publish_time_ns` |
//! | observer compute | `estimate.compute_ns` |
//! | controller compute | `command.compute_ns` |
//! | plant integration | `truth.integration_ns` |
//! | wake lateness | `truth.wake_lateness_ns` |
//!
//! A tick whose command missed the plant's budget (`truth.deadline_miss = 1`) has no
//! `command_received_ns`. Dropping it would hide exactly the slow ticks (coordinated
//! omission), so its loop latency is recorded as [`miss_latency_ns`]: from the measurement's
//! publication to the command's publication if the monitor saw command k (it may come after
//! truth k, so the tick waits for it), else to the end of the plant's wait (publication +
//! budget), and never less than the
//! budget that expired. A skipped tick (the plant woke a period or more late and ran it
//! without the controller) is recorded as its wake lateness plus the budget: the earliest its
//! command could have been due. Misses are also counted and listed.
//!
//! Pairs are joined in a ring of [`RING_TICKS`] slots allocated once; a sample whose tick's
//! slot was already taken by a newer tick (seconds late) still feeds its own histograms but
//! joins nothing.
//!
//! The `*_with` methods also pass every value recorded, with the tick it belongs to, to a
//! [`TickValues`] tap (soak mode's per-interval histograms, [`crate::soak`]); the plain
//! methods pass them to `()`, which ignores them.

use hdrhistogram::Histogram;
use nmpc_msgs::{Command, Estimate, HoldReason, Measurement, Truth, NO_SEQ};
use serde_json::{json, Value};

use nmpc_analysis::hist::{Hist, TickValues};
use nmpc_core::seqs::FirstN;

/// Slots of the join ring (3.3 s of ticks at 10 kHz).
pub const RING_TICKS: usize = 1 << 15;

/// Significant value digits of every histogram.
pub const SIGFIG: u8 = 3;

/// Highest value a histogram tracks: one hour in ns (larger values are recorded as this).
/// Fixed bounds: the counts are allocated once, recording never allocates.
pub const HIGHEST_NS: u64 = 3_600_000_000_000;

/// The loop latency recorded for a deadline miss (coordinated omission): from
/// `measurement_published_ns` to the command's publication if it was seen, else to
/// the end of the plant's wait, `measurement_published_ns + budget_ns`; never less than
/// `budget_ns`, the budget that expired.
#[inline]
pub fn miss_latency_ns(
    measurement_published_ns: u64,
    command_published_ns: Option<u64>,
    wake_ns: u64,
    budget_ns: u64,
) -> u64 {
    // The plant's wait ends `budget` after it published measurement k.
    let _ = wake_ns;
    let end =
        command_published_ns.unwrap_or_else(|| measurement_published_ns.saturating_add(budget_ns));
    end.saturating_sub(measurement_published_ns).max(budget_ns)
}

const MEAS: u8 = 1;
const EST: u8 = 2;
const CMD: u8 = 4;
const TRUTH_RECV: u8 = 8;
const MISS: u8 = 16;

/// What is known of one tick, for the joins.
#[derive(Debug, Clone, Copy)]
struct Slot {
    k: u64,
    flags: u8,
    meas_pub: u64,
    est_pub: u64,
    est_meas_recv: u64,
    cmd_pub: u64,
    cmd_est_recv: u64,
    truth_cmd_recv: u64,
    miss_meas_pub: u64,
    miss_wake: u64,
}

const FREE: Slot = Slot {
    k: NO_SEQ,
    flags: 0,
    meas_pub: 0,
    est_pub: 0,
    est_meas_recv: 0,
    cmd_pub: 0,
    cmd_est_recv: 0,
    truth_cmd_recv: 0,
    miss_meas_pub: 0,
    miss_wake: 0,
};

/// The timing figures of a run.
pub struct Timing {
    hists: Vec<Histogram<u64>>,
    ring: Vec<Slot>,
    mask: u64,
    budget_ns: u64,
    period_ns: u64,
    misses: u64,
    miss_ticks: FirstN,
    overruns: u64,
    overrun_ticks: FirstN,
    holds: [u64; HoldReason::COUNT],
    /// Skipped ticks (a subset of the misses), their stretches and the longest stretch.
    skipped: u64,
    skip_bursts: u64,
    longest_skip_burst: u64,
    skip_run: u64,
    last_skipped: Option<u64>,
    negative: u64,
    unstamped: u64,
    miss_by_command: u64,
    miss_by_budget: u64,
}

impl std::fmt::Debug for Timing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Timing")
            .field("budget_ns", &self.budget_ns)
            .field("period_ns", &self.period_ns)
            .field("misses", &self.misses)
            .field("overruns", &self.overruns)
            .finish_non_exhaustive()
    }
}

impl Timing {
    /// Empty histograms for a plant with `budget_ns` and period `period_ns`.
    pub fn new(budget_ns: u64, period_ns: u64) -> Self {
        Self::with_ring(budget_ns, period_ns, RING_TICKS)
    }

    /// Like [`Timing::new`] with a join ring of `ring` slots (rounded up to a power of two).
    pub fn with_ring(budget_ns: u64, period_ns: u64, ring: usize) -> Self {
        let cap = ring.max(1).next_power_of_two();
        let hists = Hist::ALL
            .iter()
            .map(|_| {
                Histogram::new_with_bounds(1, HIGHEST_NS, SIGFIG)
                    .expect("constant histogram bounds are valid")
            })
            .collect();
        Self {
            hists,
            ring: vec![FREE; cap],
            mask: cap as u64 - 1,
            budget_ns,
            period_ns,
            misses: 0,
            miss_ticks: FirstN::new(),
            overruns: 0,
            overrun_ticks: FirstN::new(),
            holds: [0; HoldReason::COUNT],
            skipped: 0,
            skip_bursts: 0,
            longest_skip_burst: 0,
            skip_run: 0,
            last_skipped: None,
            negative: 0,
            unstamped: 0,
            miss_by_command: 0,
            miss_by_budget: 0,
        }
    }

    /// The histogram `h` (values in ns).
    pub fn hist(&self, h: Hist) -> &Histogram<u64> {
        &self.hists[h.index()]
    }

    /// Deadline misses so far.
    pub fn misses(&self) -> u64 {
        self.misses
    }

    /// The plant's budget, ns.
    pub fn budget_ns(&self) -> u64 {
        self.budget_ns
    }

    #[inline]
    fn record<T: TickValues + ?Sized>(&mut self, h: Hist, k: u64, ns: u64, tap: &mut T) {
        self.hists[h.index()].saturating_record(ns);
        tap.value(h, k, ns);
    }

    /// Records `to - from` for tick `k`; a negative interval (clocks are CLOCK_MONOTONIC of
    /// one machine, so only a bad stamp) is recorded as 0 and counted.
    #[inline]
    fn interval<T: TickValues + ?Sized>(
        &mut self,
        h: Hist,
        k: u64,
        from: u64,
        to: u64,
        tap: &mut T,
    ) {
        match to.checked_sub(from) {
            Some(d) => self.record(h, k, d, tap),
            None => {
                self.negative += 1;
                self.record(h, k, 0, tap);
            }
        }
    }

    /// The slot of tick `k`, taking it over from an older tick (whose pending miss is then
    /// resolved without a command); `None` when a newer tick holds it.
    #[inline]
    fn slot<T: TickValues + ?Sized>(&mut self, k: u64, tap: &mut T) -> Option<usize> {
        let i = (k & self.mask) as usize;
        let old = self.ring[i];
        if old.k == k {
            return Some(i);
        }
        if old.k != NO_SEQ && old.k > k {
            return None;
        }
        if old.flags & MISS != 0 {
            self.resolve_miss(old.k, old.miss_meas_pub, None, old.miss_wake, tap);
        }
        self.ring[i] = Slot { k, ..FREE };
        Some(i)
    }

    #[inline]
    fn resolve_miss<T: TickValues + ?Sized>(
        &mut self,
        k: u64,
        meas_pub: u64,
        cmd_pub: Option<u64>,
        wake_ns: u64,
        tap: &mut T,
    ) {
        if cmd_pub.is_some() {
            self.miss_by_command += 1;
        } else {
            self.miss_by_budget += 1;
        }
        let v = miss_latency_ns(meas_pub, cmd_pub, wake_ns, self.budget_ns);
        self.record(Hist::Loop, k, v, tap);
    }

    /// Adds measurement `m`.
    pub fn on_measurement(&mut self, m: &Measurement) {
        self.on_measurement_with(m, &mut ());
    }

    /// [`Timing::on_measurement`], telling `tap` every value recorded.
    pub fn on_measurement_with<T: TickValues + ?Sized>(&mut self, m: &Measurement, tap: &mut T) {
        let k = m.header.seq;
        let Some(i) = self.slot(k, tap) else {
            return;
        };
        let s = &mut self.ring[i];
        s.meas_pub = m.header.publish_time_ns;
        s.flags |= MEAS;
        let s = *s;
        if s.flags & EST != 0 {
            self.interval(
                Hist::HopMeasurementObserver,
                k,
                s.meas_pub,
                s.est_meas_recv,
                tap,
            );
        }
    }

    /// Adds estimate `e`.
    pub fn on_estimate(&mut self, e: &Estimate) {
        self.on_estimate_with(e, &mut ());
    }

    /// [`Timing::on_estimate`], telling `tap` every value recorded.
    pub fn on_estimate_with<T: TickValues + ?Sized>(&mut self, e: &Estimate, tap: &mut T) {
        let k = e.header.seq;
        self.record(Hist::ObserverCompute, k, e.compute_ns, tap);
        let Some(i) = self.slot(k, tap) else {
            return;
        };
        let s = &mut self.ring[i];
        s.est_pub = e.header.publish_time_ns;
        s.est_meas_recv = e.measurement_received_ns;
        s.flags |= EST;
        let s = *s;
        if s.flags & MEAS != 0 {
            self.interval(
                Hist::HopMeasurementObserver,
                k,
                s.meas_pub,
                s.est_meas_recv,
                tap,
            );
        }
        if s.flags & CMD != 0 {
            self.interval(
                Hist::HopEstimateController,
                k,
                s.est_pub,
                s.cmd_est_recv,
                tap,
            );
        }
    }

    /// Adds command `c` (resolving the pending miss of its tick, if any).
    pub fn on_command(&mut self, c: &Command) {
        self.on_command_with(c, &mut ());
    }

    /// [`Timing::on_command`], telling `tap` every value recorded.
    pub fn on_command_with<T: TickValues + ?Sized>(&mut self, c: &Command, tap: &mut T) {
        let k = c.header.seq;
        if c.status().is_valid() {
            // A rejection or a skipped tick's record computed nothing.
            self.record(Hist::ControllerCompute, k, c.compute_ns, tap);
        }
        let Some(i) = self.slot(k, tap) else {
            return;
        };
        let s = &mut self.ring[i];
        s.cmd_pub = c.header.publish_time_ns;
        s.cmd_est_recv = c.estimate_received_ns;
        s.flags |= CMD;
        let miss = s.flags & MISS != 0;
        s.flags &= !MISS;
        let s = *s;
        if s.flags & EST != 0 {
            self.interval(
                Hist::HopEstimateController,
                k,
                s.est_pub,
                s.cmd_est_recv,
                tap,
            );
        }
        if s.flags & TRUTH_RECV != 0 {
            self.interval(Hist::HopCommandPlant, k, s.cmd_pub, s.truth_cmd_recv, tap);
        }
        if miss {
            self.resolve_miss(k, s.miss_meas_pub, Some(s.cmd_pub), s.miss_wake, tap);
        }
    }

    /// Adds truth `t`: the plant's own timing, the loop latency (or the miss), the hold.
    pub fn on_truth(&mut self, t: &Truth) {
        self.on_truth_with(t, &mut ());
    }

    /// [`Timing::on_truth`], telling `tap` every value recorded.
    pub fn on_truth_with<T: TickValues + ?Sized>(&mut self, t: &Truth, tap: &mut T) {
        let k = t.header.seq;
        self.record(Hist::PlantIntegration, k, t.integration_ns, tap);
        self.record(Hist::WakeLateness, k, t.wake_lateness_ns, tap);
        if self.period_ns > 0 && t.wake_lateness_ns > self.period_ns {
            self.overruns += 1;
            self.overrun_ticks.push(k);
        }
        let reason = HoldReason::from_u32(t.hold_reason) as usize;
        if let Some(n) = self.holds.get_mut(reason) {
            *n += 1;
        }
        let slot = self.slot(k, tap);
        if t.hold_reason == HoldReason::Skipped as u32 {
            self.misses += 1;
            self.miss_ticks.push(k);
            self.skipped += 1;
            if self.last_skipped.is_some_and(|j| j + 1 == k) {
                self.skip_run += 1;
            } else {
                self.skip_bursts += 1;
                self.skip_run = 1;
            }
            self.last_skipped = Some(k);
            self.longest_skip_burst = self.longest_skip_burst.max(self.skip_run);
            let v = t.wake_lateness_ns.saturating_add(self.budget_ns);
            self.record(Hist::Loop, k, v, tap);
            return;
        }
        if t.is_miss() {
            self.misses += 1;
            self.miss_ticks.push(k);
            match slot {
                Some(i) if self.ring[i].flags & CMD != 0 => {
                    let cmd_pub = self.ring[i].cmd_pub;
                    self.resolve_miss(k, t.measurement_published_ns, Some(cmd_pub), t.wake_ns, tap);
                }
                Some(i) => {
                    let s = &mut self.ring[i];
                    s.flags |= MISS;
                    s.miss_meas_pub = t.measurement_published_ns;
                    s.miss_wake = t.wake_ns;
                }
                None => self.resolve_miss(k, t.measurement_published_ns, None, t.wake_ns, tap),
            }
            return;
        }
        if t.command_received_ns == 0 {
            self.unstamped += 1;
            return;
        }
        self.interval(
            Hist::Loop,
            k,
            t.measurement_published_ns,
            t.command_received_ns,
            tap,
        );
        if let Some(i) = slot {
            let s = &mut self.ring[i];
            s.truth_cmd_recv = t.command_received_ns;
            s.flags |= TRUTH_RECV;
            let s = *s;
            if s.flags & CMD != 0 {
                self.interval(Hist::HopCommandPlant, k, s.cmd_pub, s.truth_cmd_recv, tap);
            }
        }
    }

    /// Ends the run: every miss still waiting for its command is recorded without it.
    pub fn finish(&mut self) {
        self.finish_with(&mut ());
    }

    /// [`Timing::finish`], telling `tap` every value recorded.
    pub fn finish_with<T: TickValues + ?Sized>(&mut self, tap: &mut T) {
        self.resolve_misses_before(u64::MAX, tap);
    }

    /// Records, without their command, the pending misses of the ticks below `end`. Call it
    /// only once the command topic has passed `end` (every command below it arrived or is
    /// proven lost), so that no command can resolve them any more: the values are then those
    /// the slot's reuse or [`Timing::finish`] would record. Scans the ring (O(ring)).
    pub fn resolve_misses_before<T: TickValues + ?Sized>(&mut self, end: u64, tap: &mut T) {
        for i in 0..self.ring.len() {
            let s = self.ring[i];
            if s.flags & MISS != 0 && s.k < end {
                self.ring[i].flags &= !MISS;
                self.resolve_miss(s.k, s.miss_meas_pub, None, s.miss_wake, tap);
            }
        }
    }

    /// The `timing` section of `report.json`.
    pub fn section(&self) -> Value {
        let mut m = serde_json::Map::new();
        m.insert("budget_us".into(), json!(self.budget_ns as f64 / 1e3));
        m.insert("period_us".into(), json!(self.period_ns as f64 / 1e3));
        m.insert("deadline_misses".into(), json!(self.misses));
        m.insert(
            "deadline_miss_ticks".into(),
            json!(self.miss_ticks.as_slice()),
        );
        m.insert(
            "deadline_miss_latency_from".into(),
            json!({ "command_published": self.miss_by_command, "wake_plus_budget": self.miss_by_budget }),
        );
        m.insert("overruns".into(), json!(self.overruns));
        m.insert(
            "skipped".into(),
            json!({
                "ticks": self.skipped,
                "stretches": self.skip_bursts,
                "longest_stretch_ticks": self.longest_skip_burst,
            }),
        );
        m.insert("overrun_ticks".into(), json!(self.overrun_ticks.as_slice()));
        m.insert(
            "hold_reasons".into(),
            json!({
                "applied": self.holds[HoldReason::Applied as usize],
                "missing": self.holds[HoldReason::Missing as usize],
                "not_finite": self.holds[HoldReason::NotFinite as usize],
                "out_of_range": self.holds[HoldReason::OutOfRange as usize],
                "stale": self.holds[HoldReason::Stale as usize],
                "rejected": self.holds[HoldReason::Rejected as usize],
                "skipped": self.holds[HoldReason::Skipped as usize],
            }),
        );
        m.insert("negative_intervals".into(), json!(self.negative));
        m.insert("unstamped_commands".into(), json!(self.unstamped));
        for h in Hist::ALL {
            m.insert(h.key().into(), summary_json(self.hist(h)));
        }
        Value::Object(m)
    }
}

/// The percentiles the report gives: (key, quantile).
pub const PERCENTILES: [(&str, f64); 5] = [
    ("p50", 0.5),
    ("p90", 0.9),
    ("p99", 0.99),
    ("p99_9", 0.999),
    ("p99_99", 0.9999),
];

/// `{p50, p90, p99, p99_9, p99_99, max, count, mean}` of a histogram of ns, in us (`null`
/// values when it is empty).
pub fn summary_json(h: &Histogram<u64>) -> Value {
    let us = |ns: u64| ns as f64 / 1e3;
    let mut m = serde_json::Map::new();
    let empty = h.is_empty();
    for (key, q) in PERCENTILES {
        let v = (!empty).then(|| us(h.value_at_quantile(q)));
        m.insert(key.into(), json!(v));
    }
    m.insert("max".into(), json!((!empty).then(|| us(h.max()))));
    m.insert("count".into(), json!(h.len()));
    m.insert("mean".into(), json!((!empty).then(|| h.mean() / 1e3)));
    Value::Object(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::Header;

    const BUDGET: u64 = 80_000;
    const H: u64 = 100_000;

    fn hdr(k: u64, publish: u64) -> Header {
        Header {
            publish_time_ns: publish,
            ..Header::new(k, k * H)
        }
    }

    /// Tick k of a clean run starting at `base` ns: measurement at +1 us, the observer gets
    /// it at +3, publishes at +10, the controller gets it at +12, publishes at +30, the plant
    /// gets the command at +33.
    fn tick(t: &mut Timing, k: u64, base: u64) {
        let m = Measurement {
            header: hdr(k, base + 1_000),
            ..Measurement::default()
        };
        let e = Estimate {
            header: hdr(k, base + 10_000),
            measurement_received_ns: base + 3_000,
            compute_ns: 5_000,
            ..Estimate::default()
        };
        let c = Command {
            header: hdr(k, base + 30_000),
            estimate_received_ns: base + 12_000,
            compute_ns: 15_000,
            ..Command::default()
        };
        let tr = Truth {
            header: hdr(k, base + 50_000),
            wake_ns: base,
            wake_lateness_ns: 500,
            measurement_published_ns: base + 1_000,
            command_received_ns: base + 33_000,
            integration_ns: 2_000,
            ..Truth::default()
        };
        // Out of causal order on purpose: the joins must not care.
        t.on_truth(&tr);
        t.on_command(&c);
        t.on_measurement(&m);
        t.on_estimate(&e);
    }

    fn only_value(t: &Timing, h: Hist) -> u64 {
        let hist = t.hist(h);
        assert_eq!(hist.len(), 1, "{h:?}");
        hist.max()
    }

    #[test]
    fn every_histogram_gets_its_interval_whatever_the_arrival_order() {
        let mut t = Timing::new(BUDGET, H);
        tick(&mut t, 0, 1_000_000);
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::Loop), 32_000));
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::HopMeasurementObserver), 2_000));
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::HopEstimateController), 2_000));
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::HopCommandPlant), 3_000));
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::ObserverCompute), 5_000));
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::ControllerCompute), 15_000));
        assert!(t
            .hist(Hist::Loop)
            .equivalent(only_value(&t, Hist::PlantIntegration), 2_000));
        assert_eq!(only_value(&t, Hist::WakeLateness), 500);
        assert_eq!(t.misses(), 0);
    }

    #[test]
    fn the_coordinated_omission_rule() {
        // Command seen: its publication ends the interval.
        assert_eq!(miss_latency_ns(1_000, Some(200_000), 0, BUDGET), 199_000);
        // Not seen: the plant's wait ended a budget after the measurement's publication,
        // whenever the plant woke.
        assert_eq!(miss_latency_ns(1_000, None, 10_000, BUDGET), BUDGET);
        assert_eq!(miss_latency_ns(1_000, None, 500, BUDGET), BUDGET);
        // Never less than the budget that expired (a command published early but late at
        // the plant, or a measurement stamped after the wake).
        assert_eq!(miss_latency_ns(1_000, Some(20_000), 0, BUDGET), BUDGET);
        assert_eq!(miss_latency_ns(100_000, None, 0, BUDGET), BUDGET);
    }

    fn miss(k: u64, base: u64) -> Truth {
        Truth {
            header: hdr(k, base + 90_000),
            wake_ns: base,
            measurement_published_ns: base + 1_000,
            command_received_ns: 0,
            deadline_miss: 1,
            hold_reason: HoldReason::Missing as u32,
            ..Truth::default()
        }
    }

    fn command(k: u64, publish: u64) -> Command {
        Command {
            header: hdr(k, publish),
            ..Command::default()
        }
    }

    #[test]
    fn a_miss_is_recorded_with_its_late_command_or_the_budget_but_never_dropped() {
        let mut t = Timing::new(BUDGET, H);
        // Tick 0: the command comes after the truth (the usual order of a miss).
        t.on_truth(&miss(0, 0));
        assert_eq!(t.hist(Hist::Loop).len(), 0, "waits for command 0");
        t.on_command(&command(0, 250_000));
        assert_eq!(t.hist(Hist::Loop).len(), 1);
        assert!(t
            .hist(Hist::Loop)
            .equivalent(t.hist(Hist::Loop).max(), 249_000));
        // Tick 1: the command was seen first.
        t.on_command(&command(1, 1_000_000 + 150_000));
        t.on_truth(&miss(1, 1_000_000));
        assert_eq!(t.hist(Hist::Loop).len(), 2);
        // Tick 2: the command never comes: at the end, wake + budget.
        t.on_truth(&miss(2, 2_000_000));
        assert_eq!(t.hist(Hist::Loop).len(), 2);
        t.finish();
        assert_eq!(t.hist(Hist::Loop).len(), 3);
        assert!(t.hist(Hist::Loop).min() >= t.hist(Hist::Loop).lowest_equivalent(BUDGET - 1_000));
        assert_eq!(t.misses(), 3);
        let s = t.section();
        assert_eq!(s["deadline_miss_ticks"], json!([0, 1, 2]));
        assert_eq!(s["hold_reasons"]["missing"], 3);
        assert_eq!(
            s["deadline_miss_latency_from"],
            json!({"command_published": 2, "wake_plus_budget": 1})
        );
        // No hop command -> plant for a discarded command.
        assert_eq!(t.hist(Hist::HopCommandPlant).len(), 0);
        // A second finish records nothing twice.
        t.finish();
        assert_eq!(t.hist(Hist::Loop).len(), 3);
    }

    #[test]
    fn every_hold_reason_of_abi_v2_is_counted() {
        let mut t = Timing::new(BUDGET, H);
        for (k, reason) in [
            HoldReason::Stale,
            HoldReason::Rejected,
            HoldReason::Rejected,
            HoldReason::NotFinite,
        ]
        .into_iter()
        .enumerate()
        {
            t.on_truth(&Truth {
                header: hdr(k as u64, 0),
                measurement_published_ns: 1_000,
                command_received_ns: 21_000,
                hold_reason: reason as u32,
                ..Truth::default()
            });
        }
        // An unknown reason reads as missing.
        t.on_truth(&Truth {
            header: hdr(4, 0),
            hold_reason: 99,
            ..Truth::default()
        });
        let s = t.section();
        assert_eq!(s["hold_reasons"]["stale"], 1);
        assert_eq!(s["hold_reasons"]["rejected"], 2);
        assert_eq!(s["hold_reasons"]["not_finite"], 1);
        assert_eq!(s["hold_reasons"]["missing"], 1);
    }

    #[test]
    fn a_pending_miss_is_resolved_when_its_slot_is_reused() {
        let mut t = Timing::with_ring(BUDGET, H, 2);
        t.on_truth(&miss(0, 0));
        assert_eq!(t.hist(Hist::Loop).len(), 0);
        tick(&mut t, 2, 200_000); // takes slot 0
        assert_eq!(t.hist(Hist::Loop).len(), 2);
        // Command 0 now is too late to join: it only feeds the compute histogram.
        t.on_command(&command(0, 300_000));
        assert_eq!(t.hist(Hist::Loop).len(), 2);
        assert_eq!(t.hist(Hist::ControllerCompute).len(), 2);
    }

    #[test]
    fn overruns_and_negative_intervals_are_counted() {
        let mut t = Timing::new(BUDGET, H);
        let tr = Truth {
            header: hdr(0, 0),
            wake_lateness_ns: H + 1,
            measurement_published_ns: 5_000,
            command_received_ns: 4_000,
            ..Truth::default()
        };
        t.on_truth(&tr);
        let s = t.section();
        assert_eq!(s["overruns"], 1);
        assert_eq!(s["overrun_ticks"], json!([0]));
        assert_eq!(s["negative_intervals"], 1);
        assert_eq!(t.hist(Hist::Loop).max(), 0);
    }

    #[test]
    fn the_summary_is_in_microseconds_and_null_when_empty() {
        let mut h = Histogram::<u64>::new_with_bounds(1, HIGHEST_NS, SIGFIG).unwrap();
        let e = summary_json(&h);
        assert_eq!(e["count"], 0);
        assert!(e["p50"].is_null() && e["max"].is_null() && e["mean"].is_null());
        for v in 1..=1000u64 {
            h.record(v * 1_000).unwrap();
        }
        let s = summary_json(&h);
        assert_eq!(s["count"], 1000);
        let p50 = s["p50"].as_f64().unwrap();
        assert!((p50 - 500.0).abs() < 1.0, "{p50}");
        assert!((s["max"].as_f64().unwrap() - 1000.0).abs() < 1.0);
        assert!((s["mean"].as_f64().unwrap() - 500.5).abs() < 1.0);
        let keys: Vec<_> = s.as_object().unwrap().keys().cloned().collect();
        for k in [
            "p50", "p90", "p99", "p99_9", "p99_99", "max", "count", "mean",
        ] {
            assert!(keys.contains(&k.to_string()), "{k}");
        }
    }
}
