//! Fault injection with the real processes: one test per shipped fault plan, each started by
//! `launch run --faults NAME` (3 s; every plan injects at 1.5 s) on `scenarios/fault-tests.toml`:
//! the default scenario with the fault tests' budget, bounds that no stall of the host breaks
//! and a fault that is not recovered does.
//!
//! Pass/fail comes from the run's report (`report.json`, section `faults`), never from
//! timing: the loop recovers (errors back within the scenario's bounds and the plant out of
//! its safe state) within the run, no NaN or infinity ever reaches the plant's integrator, every seq gap is
//! explained by a fault, the bounds held outside the fault, and no shared memory of the run
//! is left behind. A fault whose effect is counted exactly (the corrupt commands held) runs in
//! lockstep, where no command is ever late: in realtime a host stall could make one of them a
//! deadline miss instead. These tests pin FIFO processes: they run one at a time (nextest
//! group `realtime`).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::Value;
use system_tests::{
    assert_replays_identical, launch, leftovers, replay, report, require_loop_binaries, run_id,
};

/// The scenario's `safety.safe_after_ticks` (the default).
const SAFE_AFTER_TICKS: u64 = 10;

struct FaultRun {
    out: std::process::Output,
    dir: PathBuf,
    report: Value,
    /// `launch replay DIR --json`.
    replay: Value,
    wall: Duration,
    _tmp: tempfile::TempDir,
}

impl FaultRun {
    fn log(&self) -> String {
        format!(
            "exit {:?}\n--- stdout\n{}\n--- stderr (tail)\n{}",
            self.out.status,
            String::from_utf8_lossy(&self.out.stdout),
            tail(&String::from_utf8_lossy(&self.out.stderr), 60)
        )
    }

    fn faults(&self) -> &Value {
        let f = &self.report["faults"];
        assert!(
            f.is_object(),
            "no faults section in the report\n{}",
            self.log()
        );
        f
    }

    /// The outcome of the plan's only fault.
    fn fault(&self) -> &Value {
        let list = self.faults()["faults"].as_array().expect("faults.faults");
        assert_eq!(list.len(), 1, "{}", self.log());
        &list[0]
    }

    fn u(&self, v: &Value, key: &str) -> u64 {
        v[key]
            .as_u64()
            .unwrap_or_else(|| panic!("`{key}` missing or not a count in {v}\n{}", self.log()))
    }
}

fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// The fault tests' scenario (see the module documentation).
fn fault_scenario() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios/fault-tests.toml")
        .display()
        .to_string()
}

/// Runs a shipped plan for 3 s in realtime on the fault tests' scenario; checks that no shared
/// memory is left behind.
fn run_plan(plan: &str) -> FaultRun {
    let scenario = fault_scenario();
    run_with(&["--faults", plan, "--scenario", &scenario])
}

/// Runs a shipped plan for 3 s in lockstep on the fault tests' scenario.
fn run_plan_lockstep(plan: &str) -> FaultRun {
    let scenario = fault_scenario();
    run_with(&[
        "--faults",
        plan,
        "--scenario",
        &scenario,
        "--mode",
        "lockstep",
    ])
}

/// Runs the plan `text` (written to `<name>.toml`) for 3 s in realtime on the fault tests'
/// scenario.
fn run_inline_plan(name: &str, text: &str) -> FaultRun {
    let plans = tempfile::tempdir().unwrap();
    let plan = plans.path().join(format!("{name}.toml"));
    std::fs::write(&plan, text).unwrap();
    run_plan(plan.to_str().unwrap())
}

/// Runs `launch run` with `extra` arguments for 3 s (realtime unless they say otherwise; see
/// [`run_plan`]).
fn run_with(extra: &[&str]) -> FaultRun {
    let plan = extra.join(" ");
    require_loop_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let id = run_id("fault");
    let started = Instant::now();
    let mut args = vec![
        "run",
        "--duration",
        "3",
        "--no-plots",
        "--run-id",
        &id,
        "--out",
        dir.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let out = launch(&args);
    let wall = started.elapsed();
    let left = leftovers(&id);
    assert!(
        left.is_empty(),
        "{plan}: shared memory left behind by run {id}: {left:?}"
    );
    assert!(
        dir.join("report.json").is_file(),
        "{plan}: run {id} wrote no report ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let report = report(&dir);
    // Every fault run replays bit for bit through the tasks, restarts included; a killed
    // monitor's record has a hole (what it did not receive), which its test checks.
    let replay = if plan.contains("monitor-kill") {
        replay(&dir).0
    } else {
        assert_replays_identical(&dir)
    };
    FaultRun {
        out,
        dir,
        report,
        replay,
        wall,
        _tmp: tmp,
    }
}

/// `text` without its terminal colour sequences (`ESC [ ... m`).
fn without_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Every start of `who` in the run (`starts`: the first and each respawn) pinned itself to
/// its CPU of the placement: a respawn, started by a launcher that keeps off the loop's CPUs,
/// still reaches its own (it sets up where it was started, then joins).
fn assert_every_start_pinned(r: &FaultRun, who: &str, starts: usize) {
    let err = without_ansi(&String::from_utf8_lossy(&r.out.stderr));
    let tag = format!("process=\"{who}\"");
    let pins: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("rt: pin to core") && l.contains(&tag))
        .collect();
    assert_eq!(pins.len(), starts, "{who}: {pins:#?}\n{}", r.log());
    assert!(
        pins.iter().all(|l| l.contains(" applied")),
        "{who}: a pin refused: {pins:#?}"
    );
}

/// What every recovering plan must show; its fault is planned at 1.5 s (tick 15000).
fn assert_recovered(r: &FaultRun, plan: &str) {
    // Planned at 1.5 s = tick 15000 on the clock; a signal lands a few ms after it (the
    // launcher is normally scheduled), and it is placed on the tick the plant was in. In
    // lockstep the faults the target injects itself are exact in ticks.
    assert_recovered_from(r, plan, 15_000..16_000);
}

/// What every recovering plan must show, its fault injected at a tick in `injected_in`.
fn assert_recovered_from(r: &FaultRun, plan: &str, injected_in: std::ops::Range<u64>) {
    let f = r.faults();
    let fault = r.fault();
    let b = &f["bounds_outside_faults"];
    assert_eq!(
        b["held"],
        true,
        "{plan}: the bounds did not hold outside the fault: {b}\n{}",
        r.log()
    );
    assert_eq!(
        r.out.status.code(),
        Some(0),
        "{plan}: the run must pass\n{}",
        r.log()
    );
    assert_eq!(fault["recovered"], true, "{plan}: {fault}\n{}", r.log());
    assert_eq!(f["all_recovered"], true, "{plan}: {f}");
    assert_eq!(
        r.u(f, "nonfinite_applied"),
        0,
        "{plan}: a non-finite torque reached the integrator"
    );
    assert_eq!(
        r.u(&f["unexplained_gaps"], "total"),
        0,
        "{plan}: seq gaps no fault explains: {}",
        f["unexplained_gaps"]
    );
    let injected = r.u(fault, "injected_tick");
    assert!(
        injected_in.contains(&injected),
        "{plan}: injected at tick {injected}; supervisor.jsonl:\n{}",
        std::fs::read_to_string(r.dir.join("supervisor.jsonl")).unwrap_or_default()
    );
    // Recovered within the run (the 1.5 s after the injection). How soon is a figure of the
    // host (a stall of the follower's CPU puts the plant back in its safe state and restarts
    // the confirmation): docs/operations.md's fault table measures it, no test times it.
    assert!(
        fault["recovery_s"].as_f64().is_some(),
        "{plan}: no recovery time: {fault}"
    );
    assert!(
        fault["detected_tick"].as_u64().is_some(),
        "{plan}: nobody detected the fault: {fault}"
    );
}

#[test]
fn controller_kill_and_restart_recovers() {
    let r = run_plan("controller-kill");
    assert_recovered(&r, "controller-kill");
    assert_every_start_pinned(&r, "controller", 2);
    let fault = r.fault();
    assert_eq!(fault["kind"], "kill");
    assert_eq!(fault["target"], "controller");
    assert_eq!(r.u(fault, "restarts"), 1, "{fault}");
    // Without a controller the plant held, then went to its safe state.
    assert!(r.u(fault, "deadline_misses") >= SAFE_AFTER_TICKS, "{fault}");
    assert!(r.u(fault, "safe_state_ticks") > 0, "{fault}");
    let by = fault["detected_by"].as_str().unwrap();
    assert!(by == "plant" || by == "launcher", "{fault}");
    assert!(r.u(fault, "detection_latency_ticks") <= 2, "{fault}");
    let log = std::fs::read_to_string(r.dir.join("supervisor.jsonl")).unwrap();
    assert!(log.contains("\"restarted\""), "{log}");
    // Replayed identical (run_with), through one restarted controller resumed as it was.
    assert_eq!(r.replay["restarts"], 1, "{:#}", r.replay);
    assert_eq!(r.replay["restarted_tasks"], 1, "{:#}", r.replay);
}

#[test]
fn observer_stop_puts_the_plant_in_its_safe_state_and_out_again() {
    let r = run_plan("observer-stop");
    assert_recovered(&r, "observer-stop");
    let fault = r.fault();
    // The plant notices at once (command missing); the controller's rejection of the stale
    // backlog comes 50 ms later, whatever seq it carries.
    assert_eq!(fault["detected_by"], "plant", "{fault}");
    let detected = r.u(fault, "detected_tick");
    assert!(
        r.u(fault, "detection_latency_ticks") <= 2,
        "the plant misses the first command after the stop: {fault}"
    );
    // Safe within the stop: from the 10th awaited tick without a command, or at once when
    // the torque to hold is beyond the hold limit (a host stall just before had the
    // controller correcting hard: seen in a fresh-clone run, safe at the detected tick). Both
    // rules are unit-tested in `nmpc_core::safe`; here ticks the plant skipped can fall in
    // between.
    let entered = r.u(fault, "safe_entered_tick");
    let ended = r.u(fault, "ended_tick");
    assert!(
        entered >= detected && entered < ended,
        "safe state entered at {entered}, detected at {detected}, continued at {ended}: {fault}"
    );
    let left = r.u(fault, "safe_left_tick");
    assert!(
        left >= ended,
        "left the safe state at {left}, before the observer was continued at {ended}"
    );
    // About 500 ticks stopped: the plant spent most of them in its safe state.
    assert!(r.u(fault, "safe_state_ticks") >= 400, "{fault}");
    assert_eq!(r.u(fault, "restarts"), 0);
}

#[test]
fn a_stopped_plant_skips_what_fell_due_and_is_on_schedule_again_at_once() {
    let r = run_plan("plant-stop");
    assert_recovered(&r, "plant-stop");
    let fault = r.fault();
    // The plant reports its own stop (the ticks it skips on resume). The controller may come
    // first, at the injected tick itself: in one fresh-clone run (AMD EPYC host, 23 December
    // 2026) it rejected the estimate of that tick as stale (received more than
    // `stale_estimate_ticks` periods after its measurement was published), and the plant,
    // stopped inside that tick, held the rejected command when it was continued instead of
    // missing it. Which of the two sees it first depends on where in the tick the signal lands
    // and on how the followers' CPU ran meanwhile (not pinned down further); either is a
    // detection of this fault at the tick it was injected.
    let by = fault["detected_by"].as_str().unwrap();
    let controller_at_once = by == "controller"
        && r.u(fault, "detected_tick") == r.u(fault, "injected_tick")
        && r.u(fault, "controller_rejected_ticks") >= 1;
    assert!(by == "plant" || controller_at_once, "{fault}");
    // 50 ms stopped: about 500 ticks fell due; each was run as skipped (a deadline miss,
    // integrated with the held, then the safe torque), none awaited a command.
    let skipped = &r.report["timing"]["skipped"];
    let longest = r.u(skipped, "longest_stretch_ticks");
    assert!((250..=1500).contains(&longest), "{skipped}");
    assert!(r.u(fault, "deadline_misses") >= longest, "{fault}");
    assert_eq!(r.u(fault, "restarts"), 0);
    // Back on schedule: the tick after the stretch awaited its command again, and the run
    // ends with every tick (no catch-up burst that falls behind for good).
    assert_eq!(r.u(&r.report["run"], "n_ticks_completed"), 30_000);
    assert_eq!(r.u(&r.faults()["unexplained_gaps"], "total"), 0);
}

#[test]
fn observer_kill_and_restart_recovers() {
    let r = run_plan("observer-kill");
    assert_recovered(&r, "observer-kill");
    assert_every_start_pinned(&r, "observer", 2);
    let fault = r.fault();
    assert_eq!(r.u(fault, "restarts"), 1, "{fault}");
    assert!(r.u(fault, "safe_state_ticks") > 0, "{fault}");
}

#[test]
fn controller_delay_misses_deadlines_and_recovers() {
    let r = run_plan("controller-delay");
    assert_recovered(&r, "controller-delay");
    let fault = r.fault();
    // 150 us extra in a 100 us budget: every delayed tick's command is late.
    assert!(r.u(fault, "deadline_misses") >= 100, "{fault}");
    assert_eq!(fault["detected_by"], "plant", "{fault}");
}

#[test]
fn observer_drop_holds_then_goes_safe_and_accounts_for_every_lost_estimate() {
    let r = run_plan("observer-drop");
    assert_recovered(&r, "observer-drop");
    let fault = r.fault();
    // 20 estimates never published: lost, and explained by the fault.
    assert_eq!(r.u(&fault["samples_lost"], "estimate"), 20, "{fault}");
    assert!(r.u(fault, "deadline_misses") >= 20, "{fault}");
    // 20 ticks without a command: holds for 9, the safe state from the 10th.
    assert!(
        r.u(fault, "safe_state_ticks") >= 20 - (SAFE_AFTER_TICKS - 1),
        "{fault}"
    );
}

#[test]
fn controller_corrupt_nan_is_held_and_never_integrated() {
    // Lockstep: each of the 5 NaN commands reaches the plant (none can be late) and is held.
    let r = run_plan_lockstep("controller-corrupt");
    assert_recovered(&r, "controller-corrupt");
    let fault = r.fault();
    assert_eq!(r.u(fault, "injected_tick"), 15_000, "{fault}");
    assert_eq!(r.u(fault, "invalid_commands"), 5, "{fault}");
    assert_eq!(fault["detected_by"], "plant", "{fault}");
    assert_eq!(r.u(fault, "detection_latency_ticks"), 0, "{fault}");
    assert_eq!(r.u(fault, "deadline_misses"), 0, "{fault}");
    assert_eq!(r.u(fault, "safe_state_ticks"), 0, "{fault}");
}

#[test]
fn controller_corrupt_in_realtime_is_never_integrated() {
    // The same plan in realtime: a corrupt command that a stall of the host made late is a
    // miss instead (under load all 5 can be), so the plant holds at most 5 for not being
    // finite (the run's count: the fault is their only source); none is ever integrated.
    // (The fault's `invalid_commands` also counts the commands the controller rejected over
    // its window, to the run's end: after a stall of the host elsewhere, stale estimates.)
    // That the plant holds each one that reaches it is the lockstep test's (exactly 5).
    let r = run_plan("controller-corrupt");
    assert_recovered(&r, "controller-corrupt");
    let fault = r.fault();
    let not_finite = r.u(&r.report["timing"]["hold_reasons"], "not_finite");
    assert!(not_finite <= 5, "{}", r.report["timing"]);
    assert!(r.u(fault, "invalid_commands") >= not_finite, "{fault}");
    assert_eq!(r.u(r.faults(), "nonfinite_applied"), 0);
}

#[test]
fn plant_corrupt_measurement_is_rejected_and_predicted_over() {
    // Lockstep: who detects first is exact (in realtime a deadline miss of the host's at the
    // same tick is the plant's finding, and it wins the tick).
    let r = run_plan_lockstep("plant-corrupt");
    assert_recovered(&r, "plant-corrupt");
    let fault = r.fault();
    assert_eq!(r.u(fault, "observer_predicted_ticks"), 5, "{fault}");
    assert_eq!(fault["detected_by"], "observer", "{fault}");
    assert_eq!(r.u(fault, "detection_latency_ticks"), 0, "{fault}");
}

#[test]
fn monitor_kill_leaves_the_loop_alone_and_the_restarted_monitor_reports_what_it_missed() {
    let r = run_plan("monitor-kill");
    assert_recovered(&r, "monitor-kill");
    let run = &r.report["run"];
    assert_eq!(run["monitor_restarted"], true, "{run}");
    let missed = run["missed_ticks"].to_string();
    assert!(
        missed.contains('0'),
        "the ticks before the restart: {missed}"
    );
    // The killed monitor's trajectory was kept aside.
    let kept: Vec<_> = std::fs::read_dir(&r.dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("trajectory.before-restart"))
        .collect();
    assert_eq!(kept.len(), 1, "{kept:?}");
    // Two monitors wrote the record, the killed one's segment cut short: the replay says
    // which message it lacks, and that the monitor lost it, rather than claim identical.
    let v = &r.replay;
    assert_eq!(
        (v["segments"].as_u64(), v["segments_cut_short"].as_u64()),
        (Some(2), Some(1)),
        "{v:#}"
    );
    assert_eq!(v["identical"], false, "{v:#}");
    let why = v["incomplete"].to_string();
    assert!(why.contains("the monitor lost"), "{v:#}");
}

#[test]
fn plant_kill_ends_the_run_with_a_clear_report_not_a_hang() {
    let r = run_plan("plant-kill");
    assert_eq!(r.out.status.code(), Some(1), "{}", r.log());
    assert!(
        r.wall < Duration::from_secs(30),
        "took {:?}: the run must end promptly after the plant died",
        r.wall
    );
    let fault = r.fault();
    assert_eq!(fault["recovered"], false, "{fault}");
    assert!(
        fault["note"].as_str().unwrap_or("").contains("plant"),
        "{fault}"
    );
    let completed = r.u(&r.report["run"], "n_ticks_completed");
    assert!(
        (15_000..30_000).contains(&completed),
        "the run ended at the kill, after {completed} ticks"
    );
    let stderr = String::from_utf8_lossy(&r.out.stderr);
    assert!(stderr.contains("plant died"), "{}", tail(&stderr, 30));
}

#[test]
fn a_controller_killed_without_restart_leaves_the_plant_safe_and_the_fault_unrecovered() {
    let r = run_inline_plan(
        "no-restart",
        "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 1.5\n",
    );
    assert_eq!(r.out.status.code(), Some(1), "{}", r.log());
    let fault = r.fault();
    assert_eq!(fault["recovered"], false, "{fault}");
    assert_eq!(r.u(fault, "restarts"), 0, "{fault}");
    // From the 10th tick without a command to the end of the run (3 s), the plant is safe.
    let safe = r.u(fault, "safe_state_ticks");
    assert!(safe >= 15_000 - 2 * SAFE_AFTER_TICKS - 200, "{fault}");
    assert_eq!(r.u(r.faults(), "nonfinite_applied"), 0);
    let log = std::fs::read_to_string(r.dir.join("supervisor.jsonl")).unwrap();
    assert!(log.contains("\"not-restarted\""), "{log}");
    // The plant completed the run without its controller.
    assert_eq!(r.u(&r.report["run"], "n_ticks_completed"), 30_000);
}

#[test]
fn a_scenario_can_carry_its_own_fault_plan() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = dir.path().join("with-faults.toml");
    let base = std::fs::read_to_string(fault_scenario()).unwrap();
    std::fs::write(
        &scenario,
        format!(
            "{base}\n[[fault]]\nkind = \"corrupt\"\ntarget = \"controller\"\nstart_s = 1.5\nticks = 3\nvalue = \"out-of-range\"\n"
        ),
    )
    .unwrap();
    // Lockstep: the 3 corrupt commands all reach the plant.
    let r = run_with(&[
        "--scenario",
        scenario.to_str().unwrap(),
        "--mode",
        "lockstep",
    ]);
    assert_eq!(r.out.status.code(), Some(0), "{}", r.log());
    let fault = r.fault();
    assert_eq!(fault["kind"], "corrupt");
    // 1e12 N m is beyond the divergence limit: held, never integrated.
    assert_eq!(r.u(fault, "invalid_commands"), 3, "{fault}");
    assert_eq!(fault["recovered"], true, "{fault}");
}

#[test]
fn a_controller_late_over_the_start_up_transient_cannot_make_the_arm_diverge() {
    // Every command of ticks 0-20 late (150 us extra in a 100 us budget): the start-up
    // transient's torques (up to 2.7e7 N m) are never held (the hold limit), the estimator
    // does not integrate against what it did not command, and the arm ends in bounds.
    let r = run_inline_plan(
        "late-start",
        "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.0\nticks = 21\nextra_us = 150\n",
    );
    // Injected by the controller itself from tick 0.
    assert_recovered_from(&r, "late-start", 0..1);
    assert_eq!(r.report["status"], "ok", "{}", r.log());
    let fault = r.fault();
    assert!(r.u(fault, "deadline_misses") >= 21, "{fault}");
    // The arm stayed near its reference over the whole run, start-up included (the old hold
    // of the transient's torque threw it to 1e3 rad): the simulation's own start-up transient
    // reaches 0.06 rad.
    let whole: Vec<f64> = r.report["tracking_error"]["max_whole_run_rad"]
        .as_array()
        .expect("tracking_error.max_whole_run_rad")
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(
        whole.iter().all(|m| *m < 0.5),
        "tracking error over the run {whole:?}\n{}",
        r.log()
    );
}

#[test]
fn a_bad_fault_plan_is_refused_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let plan = dir.path().join("bad.toml");
    std::fs::write(
        &plan,
        "[[fault]]\nkind = \"delay\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 5\nextra_us = -3\n",
    )
    .unwrap();
    let out = launch(&["run", "--faults", plan.to_str().unwrap(), "--no-plots"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("bad.toml")
            && stderr.contains("fault[0].extra_us")
            && stderr.contains("-3"),
        "{stderr}"
    );
    let out = launch(&["run", "--faults", "no-such-plan", "--no-plots"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("controller-kill"),
        "lists the shipped plans: {stderr}"
    );
}
