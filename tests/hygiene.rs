//! What the three loop processes do after their warm-up that a real-time loop must not:
//! allocate, fault a page, or make a system call its design does not name. Each process
//! counts its own (`nmpc_rt::Hygiene`: its allocator, `getrusage`, and the kernel's
//! `sys_enter` tracepoints for its loop thread) and the launcher puts the figures into
//! `report.json`'s `rt_hygiene`; these tests read them from a lockstep run (which any host
//! keeps: no deadline) and a short realtime run. docs/hygiene.md states the design.

use std::path::Path;

use serde_json::Value;
use system_tests::{launch_command, require_loop_binaries, run_id};

/// `launch run` of `seconds` of the default scenario in `mode`: its `report.json`'s
/// `rt_hygiene` and the run's stderr. The allocation trap is armed for every allocation
/// (`NMPC_ALLOC_TRAP=all`): an allocation after a warm-up leaves its backtrace in stderr, for
/// the failure message.
fn run(mode: &str, seconds: &str, dir: &Path) -> (Value, String) {
    require_loop_binaries();
    let id = run_id("hygiene");
    let out = launch_command(&[
        "run",
        "--mode",
        mode,
        "--duration",
        seconds,
        "--no-plots",
        "--no-record",
        "--run-id",
        &id,
        "--out",
        dir.to_str().unwrap(),
    ])
    .env("NMPC_ALLOC_TRAP", "all")
    .output()
    .expect("running launch");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    // The figures are asserted whatever the bounds said (a loaded host misses deadlines).
    assert!(
        out.status.code().is_some_and(|c| c <= 1),
        "launch run --mode {mode}: {out:?}"
    );
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report.json")).expect("the run's report.json"),
    )
    .expect("report.json parses");
    (report["rt_hygiene"].clone(), stderr)
}

/// The backtraces the allocation trap left in `stderr` (its warnings and the frames after).
fn trapped(stderr: &str) -> String {
    let mut out = String::new();
    let mut inside = false;
    for line in stderr.lines() {
        if line.contains("(NMPC_ALLOC_TRAP)") {
            inside = true;
        } else if inside && !line.starts_with(' ') {
            inside = false;
        }
        if inside {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// The loop processes and the publishes each makes a tick (the notifications it may send).
const LOOPS: [(&str, f64); 3] = [("plant", 2.0), ("observer", 1.0), ("controller", 1.0)];

/// The system calls outside the design a loop process may make after its warm-up, in all:
/// the run's edges, not its ticks (docs/hygiene.md; measured 0 to 10): the plant's first
/// notification at tick 0 makes its socket non-blocking (`fcntl` twice), and a follower's
/// receive after the plant stopped unmaps the plant's segment (`fchmod`, `unlink`, two
/// `munmap`, two `close`). A call made once a tick, or once in a hundred, is thousands.
const EDGE_SYSCALLS: u64 = 16;

fn u(v: &Value, who: &str, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("rt_hygiene.{who}.{key} is not a count: {v}"))
}

fn per_tick(v: &Value, who: &str, kind: &str) -> f64 {
    v["syscalls_per_tick_by_kind"][kind]
        .as_f64()
        .unwrap_or_else(|| panic!("rt_hygiene.{who}: no {kind} per tick: {v}"))
}

#[test]
fn lockstep_loops_make_no_allocation_no_fault_and_only_the_design_s_system_calls() {
    let dir = tempfile::tempdir().unwrap();
    let (h, stderr) = run("lockstep", "2", dir.path());
    for (who, publishes) in LOOPS {
        let v = &h[who];
        eprintln!("lockstep {who}: {v}");
        assert!(u(v, who, "ticks") >= 19_000, "the {who} ran its ticks: {v}");
        assert_eq!(
            u(v, who, "allocations"),
            0,
            "the {who} allocated after its warm-up: {v}\n{}",
            trapped(&stderr)
        );
        assert_eq!(u(v, who, "minor_faults"), 0, "the {who}: {v}");
        assert_eq!(u(v, who, "major_faults"), 0, "the {who}: {v}");
        assert!(
            v["syscalls_per_tick"].is_f64(),
            "the {who}'s system calls were not counted (root and tracefs at /sys/kernel/tracing are needed): {v}"
        );
        assert!(
            u(v, who, "syscalls_outside_design") <= EDGE_SYSCALLS,
            "the {who} made system calls its design does not name: {v}"
        );
        // Lockstep's design: no clock; a hop polls (a `sched_yield` a look) and at most
        // once a tick falls back to the event (a deadline, a wait, a drain), and a publish
        // sends a notification only to a listener that drained the last one.
        assert_eq!(per_tick(v, who, "clock_nanosleep"), 0.0, "the {who}: {v}");
        for kind in ["epoll_wait", "timerfd_settime"] {
            assert!(per_tick(v, who, kind) <= 1.0, "the {who}'s {kind}: {v}");
        }
        assert!(
            per_tick(v, who, "sendto") <= publishes,
            "the {who}'s notifications: {v}"
        );
    }
}

#[test]
fn realtime_loops_make_no_allocation_and_no_major_fault() {
    let dir = tempfile::tempdir().unwrap();
    let (h, stderr) = run("realtime", "1", dir.path());
    for (who, _) in LOOPS {
        let v = &h[who];
        eprintln!("realtime {who}: {v}");
        assert_eq!(
            u(v, who, "allocations"),
            0,
            "the {who} allocated after its warm-up: {v}\n{}",
            trapped(&stderr)
        );
        assert_eq!(u(v, who, "major_faults"), 0, "the {who}: {v}");
    }
}

#[test]
fn the_trapped_backtraces_are_cut_out_of_stderr() {
    let stderr = "INFO plant: summary: x\nWARN observer: the first allocation after the warm-up (NMPC_ALLOC_TRAP):\n   0: nmpc_rt::alloc::note_allocation\n   1: observer_proc::main\n\nINFO launch::run: run finished\n";
    assert_eq!(
        trapped(stderr),
        "WARN observer: the first allocation after the warm-up (NMPC_ALLOC_TRAP):\n   0: nmpc_rt::alloc::note_allocation\n   1: observer_proc::main\n"
    );
    assert_eq!(trapped("INFO nothing\n"), "");
}
