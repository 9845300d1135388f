//! Sequence accounting of a topic: what was received, what is missing, what came twice. The
//! one tracker of the project: the observer and the controller judge their inputs with it
//! (a gap is predicted over, a duplicate skipped), the monitor keeps the run's account of
//! every topic with it.
//!
//! Every loop topic has one publisher that sends seq 0, 1, 2, ... in order, and iceoryx2
//! delivers a subscriber's samples in that order; with safe overflow a full buffer drops its
//! *oldest* samples. So a sample whose seq is above the next expected one proves that the
//! seqs in between are lost (a gap), and one below it is a duplicate (or, never in practice,
//! a reordering) and is ignored.
//!
//! A restarted monitor subscribes mid-run: [`SeqTracker::start_at`] makes its account begin
//! at the first tick it can see whole; seqs below it were published while the monitor was
//! down and are neither received nor lost (`missed_before_start`).

use serde::Serialize;

/// At most this many individual seqs (or ticks) are listed in the report; counts are exact.
pub const LIST_LIMIT: usize = 1000;

/// A list that keeps its first [`LIST_LIMIT`] entries, allocated once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FirstN {
    items: Vec<u64>,
}

impl Default for FirstN {
    fn default() -> Self {
        Self::new()
    }
}

impl FirstN {
    /// An empty list with room for [`LIST_LIMIT`] entries (no allocation after this).
    pub fn new() -> Self {
        Self {
            items: Vec::with_capacity(LIST_LIMIT),
        }
    }

    /// Appends `v` unless the list is full.
    #[inline]
    pub fn push(&mut self, v: u64) {
        if self.items.len() < LIST_LIMIT {
            self.items.push(v);
        }
    }

    /// Appends `from..to` until the list is full.
    pub fn push_range(&mut self, from: u64, to: u64) {
        let room = (LIST_LIMIT - self.items.len()) as u64;
        let end = to.min(from.saturating_add(room));
        self.items.extend(from..end);
    }

    /// The listed entries.
    pub fn as_slice(&self) -> &[u64] {
        &self.items
    }
}

/// What [`SeqTracker::accept`] made of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accept {
    /// A new seq, `missed` seqs after the one before (0: the next one): use the sample.
    New {
        /// Seqs skipped just before this one (never received).
        missed: u64,
    },
    /// A seq at or below one already seen: ignore the sample.
    Duplicate,
    /// A seq at or beyond the run's planned ticks: ignore the sample.
    OutOfRange,
    /// A seq below the account's first ([`SeqTracker::start_at`]): published before the
    /// monitor started; ignore the sample.
    BeforeStart,
}

/// Sequence accounting of one topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeqTracker {
    limit: u64,
    first: u64,
    before_start: u64,
    next: u64,
    received: u64,
    duplicates: u64,
    out_of_range: u64,
    gaps: u64,
    missing: u64,
    missing_seqs: FirstN,
    expected: Option<u64>,
}

impl SeqTracker {
    /// A tracker of a stream without an end (a follower's input: every seq is in range).
    pub fn unbounded() -> Self {
        Self::new(u64::MAX)
    }

    /// A tracker for seqs `0..limit` (the run's planned ticks).
    pub fn new(limit: u64) -> Self {
        Self {
            limit,
            first: 0,
            before_start: 0,
            next: 0,
            received: 0,
            duplicates: 0,
            out_of_range: 0,
            gaps: 0,
            missing: 0,
            missing_seqs: FirstN::new(),
            expected: None,
        }
    }

    /// Begins the account at seq `first` instead of 0 (a restarted monitor: the seqs below
    /// were published before it subscribed). Call before the first [`SeqTracker::accept`].
    pub fn start_at(&mut self, first: u64) {
        let first = first.min(self.limit);
        self.first = first;
        self.next = self.next.max(first);
    }

    /// Accounts for a sample with `seq`. A seq above the next expected one records the seqs
    /// in between as missing (one gap).
    #[inline]
    pub fn accept(&mut self, seq: u64) -> Accept {
        if seq >= self.limit {
            self.out_of_range += 1;
            return Accept::OutOfRange;
        }
        if seq < self.first {
            self.before_start += 1;
            return Accept::BeforeStart;
        }
        if seq < self.next {
            self.duplicates += 1;
            return Accept::Duplicate;
        }
        let missed = seq - self.next;
        if missed > 0 {
            self.gaps += 1;
            self.missing += missed;
            self.missing_seqs.push_range(self.next, seq);
        }
        self.next = seq + 1;
        self.received += 1;
        Accept::New { missed }
    }

    /// Distinct samples received so far.
    #[inline]
    pub fn received(&self) -> u64 {
        self.received
    }

    /// One past the highest seq received (0 if none): every seq below it has either been
    /// received or is proven lost.
    #[inline]
    pub fn next(&self) -> u64 {
        self.next
    }

    /// True when every seq below `expected` has been received or proven lost.
    #[inline]
    pub fn has_all(&self, expected: u64) -> bool {
        self.next >= expected
    }

    /// Closes the account: the publisher sent `expected` samples (seqs `0..expected`), so
    /// the seqs from the last one received up to `expected` are missing too (a final gap).
    /// Call once.
    pub fn finish(&mut self, expected: u64) {
        let expected = expected.max(self.next);
        if expected > self.next {
            self.gaps += 1;
            self.missing += expected - self.next;
            self.missing_seqs.push_range(self.next, expected);
            self.next = expected;
        }
        self.expected = Some(expected);
    }

    /// Samples proven lost so far (seqs passed over).
    pub fn lost(&self) -> u64 {
        self.missing
    }

    /// The account of this topic (after [`SeqTracker::finish`], `published` is the expected
    /// count; before it, one past the highest seq seen).
    pub fn stats(&self) -> TopicStats {
        TopicStats {
            published: self.expected.unwrap_or(self.next),
            missed_before_start: self.first,
            ignored_before_start: self.before_start,
            received: self.received,
            lost: self.missing,
            gaps: self.gaps,
            missing_seqs: self.missing_seqs.as_slice().to_vec(),
            duplicates: self.duplicates,
            out_of_range: self.out_of_range,
        }
    }
}

/// The `samples.<topic>` section of the report.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TopicStats {
    /// Samples the publisher sent (for the loop topics: the ticks the plant completed).
    pub published: u64,
    /// Seqs `0..missed_before_start` were published before a restarted monitor started:
    /// neither received nor lost (`published = missed_before_start + received + lost`).
    pub missed_before_start: u64,
    /// Samples of those seqs that still arrived (buffered before the start), ignored.
    pub ignored_before_start: u64,
    /// Distinct samples received.
    pub received: u64,
    /// Samples never received (`published - received`).
    pub lost: u64,
    /// Runs of consecutive missing seqs.
    pub gaps: u64,
    /// The first [`LIST_LIMIT`] missing seqs.
    pub missing_seqs: Vec<u64>,
    /// Samples ignored because their seq was already seen.
    pub duplicates: u64,
    /// Samples ignored because their seq was beyond the planned ticks.
    pub out_of_range: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_duplicates_and_the_tail_are_counted() {
        let mut t = SeqTracker::new(10);
        for s in [0, 1, 1, 4, 5, 3, 12] {
            t.accept(s);
        }
        assert_eq!(t.next(), 6);
        t.finish(8);
        let s = t.stats();
        assert_eq!(s.published, 8);
        assert_eq!(s.received, 4);
        assert_eq!(s.lost, 4);
        assert_eq!(s.gaps, 2);
        assert_eq!(s.missing_seqs, vec![2, 3, 6, 7]);
        assert_eq!(s.duplicates, 2);
        assert_eq!(s.out_of_range, 1);
        assert_eq!(s.published, s.received + s.lost);
    }

    #[test]
    fn an_account_started_late_neither_receives_nor_loses_the_seqs_before() {
        let mut t = SeqTracker::new(100);
        t.start_at(40);
        assert_eq!(t.next(), 40);
        assert!(t.has_all(40));
        assert_eq!(t.accept(39), Accept::BeforeStart);
        assert_eq!(t.accept(40), Accept::New { missed: 0 });
        assert_eq!(t.accept(42), Accept::New { missed: 1 });
        assert_eq!(t.accept(41), Accept::Duplicate);
        t.finish(50);
        let s = t.stats();
        assert_eq!(s.published, 50);
        assert_eq!(s.missed_before_start, 40);
        assert_eq!(s.received, 2);
        assert_eq!(s.lost, 8);
        assert_eq!(s.missing_seqs, vec![41, 43, 44, 45, 46, 47, 48, 49]);
        assert_eq!(s.published, s.missed_before_start + s.received + s.lost);
        // The samples before the start are ignored, not counted as duplicates.
        assert_eq!(s.duplicates, 1);
        assert_eq!(s.ignored_before_start, 1);
    }

    #[test]
    fn a_followers_stream_counts_what_it_missed() {
        let mut t = SeqTracker::unbounded();
        assert_eq!(t.accept(0), Accept::New { missed: 0 });
        assert_eq!(t.accept(1), Accept::New { missed: 0 });
        assert_eq!(t.accept(1), Accept::Duplicate);
        assert_eq!(t.accept(0), Accept::Duplicate);
        assert_eq!(t.accept(4), Accept::New { missed: 2 });
        assert_eq!(t.accept(5), Accept::New { missed: 0 });
        assert_eq!(t.next(), 6);
        // A restarted follower's first input is a gap from 0.
        let mut r = SeqTracker::unbounded();
        assert_eq!(r.accept(7), Accept::New { missed: 7 });
    }

    #[test]
    fn the_list_stops_at_the_limit_but_the_count_does_not() {
        let mut t = SeqTracker::new(u64::MAX);
        t.accept(5000);
        t.finish(5001);
        let s = t.stats();
        assert_eq!(s.lost, 5000);
        assert_eq!(s.missing_seqs.len(), LIST_LIMIT);
        assert_eq!(s.missing_seqs[999], 999);
        let mut l = FirstN::new();
        l.push_range(0, 999);
        l.push_range(2000, 3000);
        l.push(7);
        assert_eq!(l.as_slice().len(), LIST_LIMIT);
        assert_eq!(l.as_slice()[999], 2000);
    }
}
