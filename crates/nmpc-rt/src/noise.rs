//! The time a spinning thread loses on a CPU: the floor of the host under the loop that
//! cyclictest does not show.
//!
//! A thread that does nothing but read `CLOCK_MONOTONIC` sees every stretch the CPU was taken
//! from it as a gap between two reads (the osnoise tracer's method; that tracer is not
//! available on this machine kind). On a KVM guest most such gaps carry no guest event at
//! all: the hypervisor ran something else on the physical CPU, and `/proc/stat`'s steal does
//! not count it (docs/stalls.md). cyclictest's thread runs about a microsecond per wake-up,
//! so it meets few of them; a loop that keeps its CPU busy for half of each period meets them
//! in proportion to its busy time. So the lost fraction, per million, is the floor a loop's
//! misses are judged against beside cyclictest's late wake-ups.
//!
//! The probe spins at SCHED_FIFO priority 1 (above every normal task, below the loop's) in
//! chunks of [`CHUNK`], resting as long between them, so that the kernel's real-time
//! throttle (0.95 s of every second) never cuts in.

use std::time::Duration;

use serde::Serialize;

use crate::clock::now_ns;
use crate::setup::{pin_to_core, set_fifo, RtError};

/// A gap between two clock reads longer than this is time lost: two reads take 20-50 ns,
/// a guest's own timer interrupt about 2 us; 3 us keeps every hole of the hypervisor and
/// the kernel's interrupts and none of the reads.
pub const HOLE_THRESHOLD_NS: u64 = 3_000;

/// One spin between rests.
pub const CHUNK: Duration = Duration::from_millis(200);

/// What a spinning thread lost.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SpinLoss {
    /// The CPU it spun on.
    pub cpu: usize,
    /// Whether it spun at SCHED_FIFO (else at normal priority: other tasks' time counts too).
    pub fifo: bool,
    /// Time spun, ns.
    pub spun_ns: u64,
    /// Time lost in gaps longer than [`SpinLoss::threshold_ns`], ns.
    pub lost_ns: u64,
    /// Such gaps.
    pub holes: u64,
    /// The longest gap, ns.
    pub longest_ns: u64,
    /// The gap that counts as a hole, ns.
    pub threshold_ns: u64,
}

impl SpinLoss {
    /// The time lost, per million of the time spun.
    pub fn lost_per_million(&self) -> f64 {
        self.lost_ns as f64 * 1e6 / self.spun_ns.max(1) as f64
    }

    /// Two probes as one: their times and holes summed, the longest hole of either; at FIFO
    /// only if both were. (`cpu` and `threshold_ns` are `self`'s.)
    pub fn merge(self, other: SpinLoss) -> SpinLoss {
        SpinLoss {
            fifo: self.fifo && other.fifo,
            spun_ns: self.spun_ns + other.spun_ns,
            lost_ns: self.lost_ns + other.lost_ns,
            holes: self.holes + other.holes,
            longest_ns: self.longest_ns.max(other.longest_ns),
            ..self
        }
    }

    /// Adds the gap `gap_ns` between two reads.
    #[inline]
    fn push(&mut self, gap_ns: u64) {
        if gap_ns > self.threshold_ns {
            self.lost_ns += gap_ns;
            self.holes += 1;
            self.longest_ns = self.longest_ns.max(gap_ns);
        }
    }

    /// Spins for `ns` from now (at least: the time spun grows by `ns` or more, so that the
    /// caller's total is reached), adding the gaps.
    fn spin_for(&mut self, ns: u64) {
        let start = now_ns();
        let until_ns = start.saturating_add(ns);
        let mut t = start;
        while t < until_ns {
            let n = now_ns();
            self.push(n.saturating_sub(t));
            t = n;
        }
        self.spun_ns += t.saturating_sub(start);
    }
}

/// Spins for `spin` in all on `cpu` (a thread of its own, pinned there; at SCHED_FIFO 1 when
/// `fifo` and allowed) and returns what it lost. The CPU should be otherwise idle (after a
/// run); without `fifo` the time other tasks took counts too.
pub fn spin_loss(cpu: usize, spin: Duration, fifo: bool) -> Result<SpinLoss, RtError> {
    let handle = std::thread::Builder::new()
        .name("spin-probe".into())
        .spawn(move || -> Result<SpinLoss, RtError> {
            pin_to_core(cpu)?;
            let mut loss = SpinLoss {
                cpu,
                fifo: fifo && set_fifo(1).is_ok(),
                threshold_ns: HOLE_THRESHOLD_NS,
                ..SpinLoss::default()
            };
            let want = u64::try_from(spin.as_nanos()).unwrap_or(u64::MAX);
            let chunk = u64::try_from(CHUNK.as_nanos()).unwrap_or(u64::MAX);
            while loss.spun_ns < want {
                let left = want - loss.spun_ns;
                loss.spin_for(left.min(chunk));
                if loss.spun_ns < want {
                    std::thread::sleep(CHUNK);
                }
            }
            Ok(loss)
        })
        .map_err(|e| RtError::Os {
            op: "starting the spin probe".into(),
            source: e,
        })?;
    handle.join().unwrap_or_else(|_| {
        Err(RtError::Os {
            op: "the spin probe".into(),
            source: std::io::Error::other("the probe's thread panicked"),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_over_the_threshold_are_lost_time_and_reads_are_not() {
        let mut l = SpinLoss {
            threshold_ns: HOLE_THRESHOLD_NS,
            spun_ns: 1_000_000,
            ..SpinLoss::default()
        };
        for gap in [30, 45, 3_000, 3_001, 50_000, 20] {
            l.push(gap);
        }
        assert_eq!((l.holes, l.lost_ns, l.longest_ns), (2, 53_001, 50_000));
        assert!((l.lost_per_million() - 53_001.0).abs() < 1e-9);
    }

    #[test]
    fn two_probes_merge_into_their_sums_and_the_longer_hole() {
        let a = SpinLoss {
            cpu: 1,
            fifo: true,
            spun_ns: 100,
            lost_ns: 10,
            holes: 2,
            longest_ns: 7,
            threshold_ns: 3,
        };
        let b = SpinLoss {
            cpu: 0,
            fifo: false,
            spun_ns: 50,
            lost_ns: 5,
            holes: 1,
            longest_ns: 9,
            threshold_ns: 4,
        };
        let m = a.merge(b);
        assert_eq!(
            (
                m.cpu,
                m.fifo,
                m.spun_ns,
                m.lost_ns,
                m.holes,
                m.longest_ns,
                m.threshold_ns
            ),
            (1, false, 150, 15, 3, 9, 3)
        );
        assert!(a.merge(a).fifo);
    }

    /// At normal priority (a FIFO spinner would hold CPU 0 from the tests beside it).
    #[test]
    fn the_probe_spins_as_long_as_asked_and_loses_less_than_it_spun() {
        let t0 = std::time::Instant::now();
        let l = spin_loss(0, CHUNK + Duration::from_millis(50), false).unwrap();
        // Each chunk spins at least what it is asked: the total is reached, not approached
        // by ever smaller spins 200 ms of rest apart.
        assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
        assert!(l.spun_ns >= 250_000_000, "{l:?}");
        // A chunk, a rest, a part chunk: never a whole chunk more.
        assert!(l.spun_ns < 450_000_000, "{l:?}");
        assert!(l.lost_ns <= l.spun_ns && l.longest_ns <= l.lost_ns, "{l:?}");
        assert_eq!((l.cpu, l.fifo), (0, false));
        assert!(spin_loss(100_000, Duration::from_millis(1), false).is_err());
    }
}
