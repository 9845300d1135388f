//! The loop's own fixed work as its tasks time it (the record's `compute_ns` of the observer
//! and the controller, the plant's `integration_ns`): the evidence that tells a slow or
//! absent vCPU from a loop that held itself up.
//!
//! Each of these is the same arithmetic every tick: no system call, no wait, no allocation
//! and no page fault after the warm-up. When one of them takes many times its run's median
//! while its task held the CPU (the trace shows no switch away from it, and the interrupts
//! inside it are not worth the difference), nothing of this machine slowed it down: the vCPU
//! ran slowly or was taken away by the hypervisor under it. The guest sees no event of that
//! (a stretch shorter than the trace's heartbeat leaves no gap), and `/proc/stat`'s steal
//! need not count it: on the AMD EPYC host of this machine kind a SCHED_FIFO thread spinning
//! on the loop's CPU lost 2.5-3 % of its time in 1,400 holes of 3-190 us (median 50 us)
//! in 2.4 s, 56 % of them with no guest event at all, while the steal counter did not move.

use std::collections::HashMap;

/// What a kind of fixed work is: whose, and which (for the cause's sentence).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkKind {
    /// The task's `comm` (`plant-proc`).
    pub task: String,
    /// What it does (`integration`, `compute`).
    pub what: String,
}

/// One stretch of fixed work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Work {
    /// Its kind: an index into [`Works::kinds`].
    pub kind: usize,
    /// The tick it was for.
    pub tick: u64,
    /// Its end, CLOCK_MONOTONIC ns (the output's publication, which follows it at once).
    pub end_ns: u64,
    /// How long it took, as its task timed it, ns.
    pub took_ns: u64,
}

impl Work {
    /// Its start, CLOCK_MONOTONIC ns.
    pub fn from_ns(&self) -> u64 {
        self.end_ns.saturating_sub(self.took_ns)
    }
}

/// The run's fixed work: every stretch of every kind (a kind's median is of all of its).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Works {
    /// The kinds.
    pub kinds: Vec<WorkKind>,
    /// The stretches, in any order.
    pub works: Vec<Work>,
}

impl Works {
    /// The index of the kind `(task, what)`, added on first sight.
    pub fn kind(&mut self, task: &str, what: &str) -> usize {
        if let Some(i) = self
            .kinds
            .iter()
            .position(|k| k.task == task && k.what == what)
        {
            return i;
        }
        self.kinds.push(WorkKind {
            task: task.to_string(),
            what: what.to_string(),
        });
        self.kinds.len() - 1
    }
}

/// A stretch that took many times its kind's median.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SlowWork {
    pub work: Work,
    /// Its kind's median over the run, ns.
    pub median_ns: u64,
}

/// Each kind's median, ns (0 for a kind with no stretch).
fn medians(w: &Works) -> Vec<u64> {
    let mut by_kind: HashMap<usize, Vec<u64>> = HashMap::new();
    for x in &w.works {
        by_kind.entry(x.kind).or_default().push(x.took_ns);
    }
    (0..w.kinds.len())
        .map(|k| match by_kind.get_mut(&k) {
            Some(v) if !v.is_empty() => {
                let mid = v.len() / 2;
                *v.select_nth_unstable(mid).1
            }
            _ => 0,
        })
        .collect()
}

/// The stretches that took at least `factor` times their kind's median and at least
/// `min_excess_ns` more than it (so that they cost the loop a part of its budget), by start.
pub(crate) fn slow_works(w: &Works, factor: f64, min_excess_ns: u64) -> Vec<SlowWork> {
    let med = medians(w);
    let mut out: Vec<SlowWork> = w
        .works
        .iter()
        .filter_map(|x| {
            let m = *med.get(x.kind)?;
            let slow = x.took_ns as f64 >= factor * m.max(1) as f64
                && x.took_ns.saturating_sub(m) >= min_excess_ns;
            slow.then_some(SlowWork {
                work: *x,
                median_ns: m,
            })
        })
        .collect();
    out.sort_by_key(|s| (s.work.from_ns(), s.work.end_ns));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_stretches_far_over_their_own_kind_s_median_are_slow() {
        let mut w = Works::default();
        let (plant, obs) = (
            w.kind("plant-proc", "integration"),
            w.kind("observer-proc", "compute"),
        );
        assert_eq!(w.kind("plant-proc", "integration"), plant);
        let mut push = |kind, tick, took_ns| {
            w.works.push(Work {
                kind,
                tick,
                end_ns: 1_000_000 + tick * 100_000,
                took_ns,
            })
        };
        for k in 0..9 {
            push(plant, k, 1_500);
            push(obs, k, 30_000);
        }
        push(plant, 9, 78_000); // 52 times its median: slow
        push(plant, 10, 12_000); // 8 times: not
        push(obs, 9, 100_000); // 3.3 times the observer's median of 30 us: not
        let slow = slow_works(&w, 10.0, 20_000);
        assert_eq!(slow.len(), 1, "{slow:?}");
        assert_eq!((slow[0].work.tick, slow[0].median_ns), (9, 1_500));
        assert_eq!(slow[0].work.from_ns(), 1_900_000 - 78_000);
        // A large factor with a tiny median still needs the excess.
        w.works.push(Work {
            kind: plant,
            tick: 11,
            end_ns: 3_000_000,
            took_ns: 19_000,
        });
        assert_eq!(slow_works(&w, 10.0, 20_000).len(), 1);
    }
}
