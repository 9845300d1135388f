//! Row assembly: joins truth k and estimate k into the row of tick k (docs/design.md section 5),
//! in tick order, whatever order the two topics deliver in. Pure: no IPC, no clock, no I/O.
//!
//! Row k = { t: `scenario.time_of(k)`, q, dq: truth k's `q`, `qdot` (the state at t_k);
//! qhat, dqhat: estimate k's `qhat`, `vhat`; qr, dqr: `scenario.reference.at(t_k)`;
//! u: truth k's `applied_u`; eta: truth k's `applied_eta` }. These are the very values
//! `nmpc_core::simulate` records, so with nothing lost the rows (and their CSV) are identical.
//!
//! A row is emitted once both halves of tick k are in and every earlier tick is settled.
//! A tick whose truth or estimate is lost is settled as *lost* (listed, no row) as soon as
//! the loss is proven: by a later seq on that topic (a publisher sends in order, a subscriber
//! loses only its oldest samples), or by the end of the run ([`Assembler::finish`]).
//!
//! Pending halves live in a ring of [`RING_TICKS`] slots, allocated once. If one topic runs
//! more than that many ticks ahead of the oldest unsettled tick (a peer stalled for seconds
//! while the others went on), the oldest tick is settled early with what it has, so memory
//! stays bounded; a half that arrives after its tick was settled is counted as `late`.
//!
//! A restarted monitor starts late: [`Assembler::start_at`] makes tick `k0` the first one;
//! halves of earlier ticks are ignored (`before_start`), and those ticks are not lost.

use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::{Row, Scenario, Vector};
use nmpc_msgs::{Estimate, JointVec, Truth, NO_SEQ};

use nmpc_core::seqs::FirstN;

/// Slots of the ring of pending ticks: 32768 ticks = 3.3 s at 10 kHz, four times the
/// monitor's subscriber buffers.
pub const RING_TICKS: usize = 1 << 15;

/// The estimate's half of a row.
#[derive(Debug, Clone, Copy, PartialEq)]
struct EstHalf {
    qhat: Vector<MAX_JOINTS>,
    vhat: Vector<MAX_JOINTS>,
}

/// The truth's half of a row.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TruthHalf {
    q: Vector<MAX_JOINTS>,
    dq: Vector<MAX_JOINTS>,
    u: Vector<MAX_JOINTS>,
    eta: Vector<MAX_JOINTS>,
}

/// Which half of a row a sample carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Half {
    Estimate,
    Truth,
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    /// The tick held, or [`NO_SEQ`] when free.
    k: u64,
    est: Option<EstHalf>,
    truth: Option<TruthHalf>,
}

const FREE: Slot = Slot {
    k: NO_SEQ,
    est: None,
    truth: None,
};

/// Counts of the assembly.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct AssemblyStats {
    /// Rows emitted.
    pub rows: u64,
    /// Ticks settled without a row (truth or estimate lost).
    pub lost_ticks: u64,
    /// The first [`nmpc_core::seqs::LIST_LIMIT`] of them.
    pub lost_tick_list: FirstN,
    /// Samples ignored because their seq was at or below one already seen on that topic.
    pub duplicates: u64,
    /// Samples ignored because their seq was at or beyond the planned ticks.
    pub out_of_range: u64,
    /// Samples that arrived after their tick was settled (ring overflow).
    pub late: u64,
    /// Samples ignored because their tick was before the first ([`Assembler::start_at`]).
    pub before_start: u64,
    /// Samples whose joint count was not the arm's (their missing entries read as NaN, which
    /// the assessment reports as a divergence).
    pub malformed: u64,
}

/// Joins truth and estimate samples into rows in tick order.
pub struct Assembler<'s> {
    scenario: &'s Scenario,
    /// The arm's joint count n.
    n: usize,
    n_ticks: u64,
    slots: Vec<Slot>,
    mask: u64,
    /// The first tick of the run as seen here (0, or a restarted monitor's first).
    first: u64,
    /// The oldest unsettled tick: every tick below it has a row or is lost.
    next: u64,
    /// One past the highest estimate seq seen.
    est_next: u64,
    /// One past the highest truth seq seen.
    truth_next: u64,
    stats: AssemblyStats,
}

impl std::fmt::Debug for Assembler<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Assembler")
            .field("n_ticks", &self.n_ticks)
            .field("next", &self.next)
            .field("est_next", &self.est_next)
            .field("truth_next", &self.truth_next)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

/// A joint vector of an arm of `n` joints as a vector of the capacity; of the first n,
/// entries it lacks read as NaN, and those past n are 0. Returns whether the joint count
/// was right.
#[inline]
fn vector_of(v: &JointVec, n: usize) -> (Vector<MAX_JOINTS>, bool) {
    let s = v.as_slice();
    (
        Vector::<MAX_JOINTS>::from_fn(|i, _| {
            if i < n {
                s.get(i).copied().unwrap_or(f64::NAN)
            } else {
                0.0
            }
        }),
        s.len() == n,
    )
}

impl<'s> Assembler<'s> {
    /// An assembler for ticks `0..n_ticks` of `scenario` (the ring is allocated here, sized
    /// to the run when shorter than [`RING_TICKS`]).
    pub fn new(scenario: &'s Scenario, n_ticks: u64) -> Self {
        Self::with_ring(scenario, n_ticks, RING_TICKS)
    }

    /// Like [`Assembler::new`] with a ring of at least `ring` slots (rounded up to a power of
    /// two; for tests of the overflow rule).
    pub fn with_ring(scenario: &'s Scenario, n_ticks: u64, ring: usize) -> Self {
        let cap = ring
            .min(usize::try_from(n_ticks).unwrap_or(usize::MAX))
            .max(1)
            .next_power_of_two();
        Self {
            scenario,
            n: scenario.joints(),
            n_ticks,
            slots: vec![FREE; cap],
            mask: cap as u64 - 1,
            first: 0,
            next: 0,
            est_next: 0,
            truth_next: 0,
            stats: AssemblyStats::default(),
        }
    }

    /// Makes `k0` the first tick (a restarted monitor: earlier ticks ran before it started
    /// and are neither rows nor lost). Call before the first sample.
    pub fn start_at(&mut self, k0: u64) {
        let k0 = k0.min(self.n_ticks);
        self.first = k0;
        self.next = self.next.max(k0);
        self.est_next = self.est_next.max(k0);
        self.truth_next = self.truth_next.max(k0);
    }

    /// The counts so far.
    pub fn stats(&self) -> &AssemblyStats {
        &self.stats
    }

    /// The oldest unsettled tick (rows `0..next_tick()` are settled).
    pub fn next_tick(&self) -> u64 {
        self.next
    }

    /// Adds estimate `e` (tick `e.header.seq`); emits every row that became complete.
    pub fn push_estimate<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, e: &Estimate, out: &mut F) {
        let k = e.header.seq;
        if !self.admit(k, Half::Estimate, out) {
            return;
        }
        let (qhat, ok1) = vector_of(&e.qhat, self.n);
        let (vhat, ok2) = vector_of(&e.vhat, self.n);
        self.stats.malformed += u64::from(!(ok1 && ok2));
        self.slot_for(k, out).est = Some(EstHalf { qhat, vhat });
        self.advance(out);
    }

    /// Adds truth `t` (tick `t.header.seq`); emits every row that became complete.
    pub fn push_truth<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, t: &Truth, out: &mut F) {
        let k = t.header.seq;
        if !self.admit(k, Half::Truth, out) {
            return;
        }
        let (q, a) = vector_of(&t.q, self.n);
        let (dq, b) = vector_of(&t.qdot, self.n);
        let (u, c) = vector_of(&t.applied_u, self.n);
        let (eta, d) = vector_of(&t.applied_eta, self.n);
        self.stats.malformed += u64::from(!(a && b && c && d));
        self.slot_for(k, out).truth = Some(TruthHalf { q, dq, u, eta });
        self.advance(out);
    }

    /// Ends the run after `completed` ticks: settles every tick below it (a row if both
    /// halves are in, else lost). Ticks at or beyond `completed` never ran and are not lost.
    pub fn finish<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, completed: u64, out: &mut F) {
        let end = completed.min(self.n_ticks);
        while self.next < end {
            self.settle_next(out);
        }
    }

    /// Filters out-of-range, duplicate and late samples and moves the topic's next seq past
    /// `k`. True when the sample is to be stored.
    #[inline]
    fn admit<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, k: u64, half: Half, out: &mut F) -> bool {
        if k >= self.n_ticks {
            self.stats.out_of_range += 1;
            return false;
        }
        if k < self.first {
            self.stats.before_start += 1;
            return false;
        }
        let seen = match half {
            Half::Estimate => &mut self.est_next,
            Half::Truth => &mut self.truth_next,
        };
        if k < *seen {
            self.stats.duplicates += 1;
            return false;
        }
        *seen = k + 1;
        if k < self.next {
            // Its tick was settled early (ring overflow); the seq still proves losses.
            self.stats.late += 1;
            self.advance(out);
            return false;
        }
        true
    }

    /// The slot of tick `k >= next`, settling the oldest ticks first if `k` is beyond the ring.
    #[inline]
    fn slot_for<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, k: u64, out: &mut F) -> &mut Slot {
        while k > self.next + self.mask {
            self.settle_next(out);
        }
        let slot = &mut self.slots[(k & self.mask) as usize];
        if slot.k != k {
            *slot = Slot { k, ..FREE };
        }
        slot
    }

    /// Settles every tick from `next` on that is complete or proven lost.
    #[inline]
    fn advance<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, out: &mut F) {
        while self.next < self.n_ticks {
            let k = self.next;
            let slot = &self.slots[(k & self.mask) as usize];
            let (has_est, has_truth) = if slot.k == k {
                (slot.est.is_some(), slot.truth.is_some())
            } else {
                (false, false)
            };
            let est_lost = !has_est && self.est_next > k;
            let truth_lost = !has_truth && self.truth_next > k;
            if (has_est && has_truth) || est_lost || truth_lost {
                self.settle_next(out);
            } else {
                break;
            }
        }
    }

    /// Settles tick `next` with what it has: its row if complete, else lost.
    fn settle_next<F: FnMut(u64, &Row<MAX_JOINTS>)>(&mut self, out: &mut F) {
        let k = self.next;
        let idx = (k & self.mask) as usize;
        let slot = self.slots[idx];
        self.slots[idx] = FREE;
        self.next += 1;
        match (slot.k == k, slot.est, slot.truth) {
            (true, Some(est), Some(truth)) => {
                let row = self.row(k, &est, &truth);
                self.stats.rows += 1;
                out(k, &row);
            }
            _ => {
                self.stats.lost_ticks += 1;
                self.stats.lost_tick_list.push(k);
            }
        }
    }

    fn row(&self, k: u64, est: &EstHalf, truth: &TruthHalf) -> Row<MAX_JOINTS> {
        let t = self.scenario.time_of(k);
        let r = self.scenario.reference_at(t);
        Row {
            t,
            q: truth.q,
            dq: truth.dq,
            qhat: est.qhat,
            dqhat: est.vhat,
            qr: r.q,
            dqr: r.dq,
            u: truth.u,
            eta: truth.eta,
        }
    }
}

#[cfg(test)]
mod tests {
    /// A two-link vector of the capacity.
    fn v2(a: f64, b: f64) -> nmpc_core::njoint::JointVector {
        nmpc_core::njoint::pad(&nmpc_core::Vector::<2>::new(a, b))
    }
    use super::*;
    use nmpc_msgs::Header;

    fn scenario() -> Scenario {
        Scenario::load(nmpc_core::DEFAULT_SCENARIO)
            .unwrap()
            .with_duration(0.01)
            .unwrap()
    }

    fn est(k: u64) -> Estimate {
        Estimate {
            header: Header::new(k, 0),
            qhat: JointVec::from([k as f64, 0.5]),
            vhat: JointVec::from([-(k as f64), 0.25]),
            ..Estimate::default()
        }
    }

    fn truth(k: u64) -> Truth {
        Truth {
            header: Header::new(k, 0),
            q: JointVec::from([k as f64 + 0.1, 1.0]),
            qdot: JointVec::from([2.0, k as f64]),
            applied_u: JointVec::from([10.0 * k as f64, -1.0]),
            applied_eta: JointVec::from([0.0, 3.0]),
            ..Truth::default()
        }
    }

    /// An assembler and the rows it emitted.
    struct Harness<'s> {
        a: Assembler<'s>,
        rows: Vec<(u64, Row<MAX_JOINTS>)>,
    }

    impl<'s> Harness<'s> {
        fn new(s: &'s Scenario, n: u64) -> Self {
            Self::with_ring(s, n, RING_TICKS)
        }
        fn with_ring(s: &'s Scenario, n: u64, ring: usize) -> Self {
            Self {
                a: Assembler::with_ring(s, n, ring),
                rows: Vec::new(),
            }
        }
        fn e(&mut self, e: &Estimate) {
            let rows = &mut self.rows;
            self.a.push_estimate(e, &mut |k, r| rows.push((k, *r)));
        }
        fn t(&mut self, t: &Truth) {
            let rows = &mut self.rows;
            self.a.push_truth(t, &mut |k, r| rows.push((k, *r)));
        }
        fn finish(&mut self, n: u64) {
            let rows = &mut self.rows;
            self.a.finish(n, &mut |k, r| rows.push((k, *r)));
        }
        fn ticks(&self) -> Vec<u64> {
            self.rows.iter().map(|r| r.0).collect()
        }
        fn lost(&self) -> &[u64] {
            self.a.stats().lost_tick_list.as_slice()
        }
    }

    #[test]
    fn a_row_holds_the_tick_time_the_truth_the_estimate_and_the_reference() {
        let s = scenario();
        let mut h = Harness::new(&s, 10);
        for k in 0..4 {
            h.e(&est(k));
            h.t(&truth(k));
        }
        assert_eq!(h.ticks(), vec![0, 1, 2, 3]);
        let row3 = h.rows[3].1;
        let t3 = s.time_of(3);
        let r3 = s.reference_at(t3);
        assert_eq!(row3.t, t3);
        assert_eq!(row3.q, v2(3.1, 1.0));
        assert_eq!(row3.dq, v2(2.0, 3.0));
        assert_eq!(row3.qhat, v2(3.0, 0.5));
        assert_eq!(row3.dqhat, v2(-3.0, 0.25));
        assert_eq!((row3.qr, row3.dqr), (r3.q, r3.dq));
        assert_eq!(row3.u, v2(30.0, -1.0));
        assert_eq!(row3.eta, v2(0.0, 3.0));
    }

    #[test]
    fn out_of_order_arrival_across_topics_still_gives_rows_in_tick_order() {
        let s = scenario();
        let mut h = Harness::new(&s, 6);
        // Truths run ahead of estimates, then estimates overtake truths.
        for k in 0..4 {
            h.t(&truth(k));
        }
        assert!(h.rows.is_empty());
        h.e(&est(0));
        assert_eq!(h.ticks(), vec![0]);
        for k in 1..6 {
            h.e(&est(k));
        }
        assert_eq!(h.ticks(), vec![0, 1, 2, 3]);
        h.t(&truth(4));
        h.t(&truth(5));
        assert_eq!(h.ticks(), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(h.a.stats().rows, 6);
        assert_eq!(h.a.stats().lost_ticks, 0);
    }

    #[test]
    fn a_lost_estimate_loses_its_tick_once_a_later_estimate_proves_it() {
        let s = scenario();
        let mut h = Harness::new(&s, 6);
        for k in 0..6 {
            h.t(&truth(k));
        }
        h.e(&est(0));
        h.e(&est(1));
        // Estimate 2 is lost: tick 2 waits until estimate 3 proves it.
        assert_eq!(h.a.next_tick(), 2);
        h.e(&est(3));
        assert_eq!(h.a.next_tick(), 4);
        h.e(&est(4));
        h.e(&est(5));
        assert_eq!(h.ticks(), vec![0, 1, 3, 4, 5]);
        assert_eq!(h.a.stats().lost_ticks, 1);
        assert_eq!(h.lost(), &[2]);
    }

    #[test]
    fn a_lost_truth_is_proven_by_a_later_truth() {
        let s = scenario();
        let mut h = Harness::new(&s, 4);
        for k in 0..4 {
            h.e(&est(k));
        }
        h.t(&truth(0));
        h.t(&truth(2));
        assert_eq!(h.ticks(), vec![0, 2]);
        assert_eq!(h.lost(), &[1]);
    }

    #[test]
    fn a_duplicate_seq_is_ignored() {
        let s = scenario();
        let mut h = Harness::new(&s, 4);
        h.t(&truth(0));
        h.e(&est(0));
        let mut dup = est(0);
        dup.qhat = JointVec::from([99.0, 99.0]);
        h.e(&dup);
        // A duplicate of a pending half must not overwrite it either.
        h.t(&truth(1));
        let mut dup1 = truth(1);
        dup1.q = JointVec::from([99.0, 99.0]);
        h.t(&dup1);
        h.e(&est(1));
        assert_eq!(h.ticks(), vec![0, 1]);
        assert_eq!(h.rows[0].1.qhat, v2(0.0, 0.5));
        assert_eq!(h.rows[1].1.q, v2(1.1, 1.0));
        assert_eq!(h.a.stats().duplicates, 2);
        assert_eq!(h.a.stats().lost_ticks, 0);
        // Beyond the planned ticks: ignored as well.
        h.t(&truth(4));
        assert_eq!(h.a.stats().out_of_range, 1);
    }

    #[test]
    fn the_end_of_run_flush_settles_the_tail() {
        let s = scenario();
        let mut h = Harness::new(&s, 10);
        for k in 0..5 {
            h.t(&truth(k));
        }
        for k in 0..3 {
            h.e(&est(k));
        }
        // Truths 0..5 and estimates 0..3 are in; estimates 3 and 4 never come. The plant
        // completed 6 ticks: tick 5 has no half at all.
        assert_eq!(h.a.next_tick(), 3);
        h.finish(6);
        assert_eq!(h.ticks(), vec![0, 1, 2]);
        assert_eq!(h.a.stats().lost_ticks, 3);
        assert_eq!(h.lost(), &[3, 4, 5]);
        assert_eq!(h.a.next_tick(), 6);
        // Ticks 6..10 never ran: not lost.
        h.finish(6);
        assert_eq!(h.a.stats().lost_ticks, 3);
    }

    #[test]
    fn a_topic_far_ahead_settles_the_oldest_ticks_and_late_halves_are_counted() {
        let s = scenario();
        let mut h = Harness::with_ring(&s, 100, 4);
        h.e(&est(0));
        h.t(&truth(0));
        // Truth stalls after 0; estimates run 6 ticks ahead of tick 1 in a ring of 4.
        for k in 1..8 {
            h.e(&est(k));
        }
        assert_eq!(h.ticks(), vec![0]);
        assert_eq!(h.a.next_tick(), 4);
        assert_eq!(h.lost(), &[1, 2, 3]);
        h.t(&truth(2));
        assert_eq!(h.a.stats().late, 1);
        h.t(&truth(4));
        assert_eq!(h.ticks(), vec![0, 4]);
        // Truth 3 never came and truth 4 proves it: nothing changes (tick 3 was settled).
        assert_eq!(h.a.stats().lost_ticks, 3);
    }

    #[test]
    fn an_assembler_started_late_ignores_the_ticks_before_and_loses_none_of_them() {
        let s = scenario();
        let mut h = Harness::new(&s, 10);
        h.a.start_at(4);
        assert_eq!(h.a.next_tick(), 4);
        // Halves of ticks before the start, still buffered, are ignored.
        h.e(&est(3));
        h.t(&truth(3));
        for k in 4..7 {
            h.t(&truth(k));
            h.e(&est(k));
        }
        h.finish(8);
        assert_eq!(h.ticks(), vec![4, 5, 6]);
        assert_eq!(h.lost(), &[7]);
        assert_eq!(h.a.stats().before_start, 2);
        assert_eq!(h.a.stats().lost_ticks, 1);
        assert_eq!(h.a.stats().late, 0);
    }

    #[test]
    fn a_wrong_joint_count_reads_as_nan() {
        let s = scenario();
        let mut h = Harness::new(&s, 1);
        let mut t = truth(0);
        t.q = JointVec::from([1.0]);
        h.t(&t);
        h.e(&est(0));
        assert!(h.rows[0].1.q[1].is_nan());
        assert_eq!(h.a.stats().malformed, 1);
    }
}
