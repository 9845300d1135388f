//! Soak mode's per-tick path makes no allocation: the monitor's handling of one tick
//! (measurement, estimate, command, truth into the [`Timing`] with the soak's tap, the
//! truth's miss and hold, the assembled row into the assessment and the soak's interval)
//! is run for thousands of ticks under a counting global allocator. Only closing an
//! interval (once per S seconds) allocates.
//!
//! Its own test binary: the counting allocator is process-wide.

use std::time::SystemTime;

use monitor::soak::{Grid, Soak};
use monitor::timing::Timing;
use nmpc_analysis::assemble::Assembler;
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::{Assessor, Scenario};
use nmpc_msgs::{Command, Estimate, Header, HoldReason, JointVec, Measurement, Truth};

#[global_allocator]
static GLOBAL: nmpc_rt::CountingAlloc = nmpc_rt::CountingAlloc;

const H: u64 = 100_000;

/// The monitor's per-tick work in soak mode, as `Session` does it.
struct Tick<'s> {
    timing: Timing,
    assembler: Assembler<'s>,
    assessor: Assessor<MAX_JOINTS>,
    soak: Option<Soak>,
}

impl Tick<'_> {
    fn tick(&mut self, k: u64) {
        let base = 1_000_000_000 + k * H;
        let hdr = |publish: u64| Header {
            publish_time_ns: publish,
            ..Header::new(k, k * H)
        };
        let miss = k % 97 == 13;
        let m = Measurement {
            header: hdr(base + 1_000),
            ..Measurement::default()
        };
        let e = Estimate {
            header: hdr(base + 10_000),
            qhat: JointVec::from([0.1, 0.2]),
            vhat: JointVec::from([0.0, 0.0]),
            measurement_received_ns: base + 3_000,
            compute_ns: 5_000,
            ..Estimate::default()
        };
        let c = Command {
            header: hdr(base + 30_000 + if miss { 100_000 } else { 0 }),
            estimate_received_ns: base + 12_000,
            compute_ns: 15_000,
            ..Command::default()
        };
        let t = Truth {
            header: hdr(base + 50_000),
            q: JointVec::from([0.1, 0.2]),
            qdot: JointVec::from([0.0, 0.0]),
            applied_u: JointVec::from([1.0, 1.0]),
            applied_eta: JointVec::from([0.0, 0.0]),
            wake_ns: base,
            wake_lateness_ns: 500 + k % 1000,
            measurement_published_ns: base + 1_000,
            command_received_ns: if miss { 0 } else { base + 33_000 },
            integration_ns: 2_000,
            deadline_miss: u32::from(miss),
            hold_reason: if miss {
                HoldReason::Missing as u32
            } else {
                HoldReason::Applied as u32
            },
            ..Truth::default()
        };
        let Self {
            timing,
            assembler,
            assessor,
            soak,
        } = self;
        timing.on_measurement_with(&m, soak);
        timing.on_estimate_with(&e, soak);
        let mut out = |k: u64, row: &nmpc_core::Row<MAX_JOINTS>| {
            if let Some(s) = soak.as_mut() {
                s.on_row(k, row);
            }
            assessor.push(row);
        };
        assembler.push_estimate(&e, &mut out);
        if miss {
            // The usual order of a miss: the truth, then the late command.
            timing.on_truth_with(&t, soak);
            if let Some(s) = soak.as_mut() {
                s.on_truth(&t);
            }
            timing.on_command_with(&c, soak);
        } else {
            timing.on_command_with(&c, soak);
            timing.on_truth_with(&t, soak);
            if let Some(s) = soak.as_mut() {
                s.on_truth(&t);
            }
        }
        let mut out = |k: u64, row: &nmpc_core::Row<MAX_JOINTS>| {
            if let Some(s) = soak.as_mut() {
                s.on_row(k, row);
            }
            assessor.push(row);
        };
        assembler.push_truth(&t, &mut out);
    }

    /// What `Session::write_complete_intervals` does after a poll.
    fn write_complete(&mut self) {
        let settled = self.assembler.next_tick();
        let Some(soak) = &mut self.soak else { return };
        while let Some(end) = soak.complete_end(settled) {
            self.timing.resolve_misses_before(end, soak);
            soak.close_complete(end);
        }
    }
}

#[test]
fn the_per_tick_soak_path_does_not_allocate() {
    let scenario = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .with_duration(10.0)
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let n = scenario.ticks;
    // 1 s intervals: 10 000 ticks each.
    let grid = Grid::new(H, 1_000_000_000, n).unwrap();
    let soak = Soak::create(dir.path(), grid, scenario.bounds, SystemTime::now(), false).unwrap();
    let mut t = Tick {
        timing: Timing::new(80_000, H),
        assembler: Assembler::new(&scenario, n),
        assessor: Assessor::new(scenario.bounds),
        soak: Some(soak),
    };
    // Warm-up (lazily initialized statics, if any).
    for k in 0..100 {
        t.tick(k);
    }
    let before = nmpc_rt::allocations();
    for k in 100..9_900 {
        t.tick(k);
        if k % 10 == 0 {
            t.write_complete();
        }
    }
    let in_ticks = nmpc_rt::allocations() - before;
    assert_eq!(in_ticks, 0, "allocations in 9 800 ticks of one interval");
    assert_eq!(t.soak.as_ref().unwrap().intervals_written(), 0);

    // Crossing into the next interval writes interval 0 (that allocates, once per interval),
    // and the ticks after it again do not.
    let before = nmpc_rt::allocations();
    for k in 9_900..10_100 {
        t.tick(k);
        t.write_complete();
    }
    assert_eq!(t.soak.as_ref().unwrap().intervals_written(), 1);
    assert!(
        nmpc_rt::allocations() > before,
        "the counter counts (writing an interval allocates)"
    );
    let before = nmpc_rt::allocations();
    for k in 10_100..19_900 {
        t.tick(k);
        if k % 10 == 0 {
            t.write_complete();
        }
    }
    assert_eq!(nmpc_rt::allocations() - before, 0);
    let text = std::fs::read_to_string(dir.path().join("intervals.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(line["ticks"], 10_000);
    assert_eq!(line["loop_latency_us"]["count"], 10_000);
    assert_eq!(
        line["misses"],
        (0..10_000u64).filter(|k| k % 97 == 13).count()
    );
}
