//! End to end: the three real loop binaries over iceoryx2, with this test as the monitor.
//!
//! Needs `observer-proc` and `controller-proc` built beside `plant-proc`
//! (`cargo build [--release] -p plant-proc -p observer-proc -p controller-proc`; CI builds every
//! binary first). The tests of this file run one at a time (a lock here, and the `realtime`
//! test group of `.config/nextest.toml` across binaries).

mod support;

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use nmpc_core::Scenario;
use nmpc_msgs::{ControlCommand, HoldReason, PlantState, RemoveOnDrop, RunId};
use support::*;

const SCENARIO: &str = "paper-disturbance-integral";

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn bins() -> [PathBuf; 3] {
    binaries_beside(Path::new(env!("CARGO_BIN_EXE_plant-proc")))
}

fn log_dir(run: &RunId) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join(run.as_str())
}

fn common(run: &RunId, mode: &str, duration: &str) -> Vec<String> {
    [
        "--run",
        run.as_str(),
        "--scenario",
        SCENARIO,
        "--mode",
        mode,
        "--duration",
        duration,
    ]
    .map(String::from)
    .to_vec()
}

fn strings(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

fn logs(procs: &[Spawned]) -> String {
    procs
        .iter()
        .map(|p| format!("--- {} ({:?}) ---\n{}", p.role, p.status, p.stderr()))
        .collect::<Vec<_>>()
        .join("\n")
}

fn exit_codes(procs: &[Spawned]) -> Vec<(&'static str, Option<i32>)> {
    procs
        .iter()
        .map(|p| (p.role, p.status.and_then(|s| s.code())))
        .collect()
}

fn plant(procs: &[Spawned]) -> &Spawned {
    procs.iter().find(|p| p.role == "plant").unwrap()
}

/// The number after `key` in the plant's summary line.
fn summary_number(stderr: &str, key: &str) -> u64 {
    let line = stderr
        .lines()
        .find(|l| l.contains("plant: summary:"))
        .unwrap_or_else(|| panic!("no summary line in:\n{stderr}"));
    let rest = &line[line
        .find(key)
        .unwrap_or_else(|| panic!("no {key:?} in {line}"))
        + key.len()..];
    rest.trim_start()
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// After the processes and the monitor are gone: remove what the run left and check that
/// nothing of it remains in /dev/shm (or under iceoryx2's root). (Each test also holds a
/// `RemoveOnDrop` guard, so that a failing test does not leave its run behind either.)
fn assert_cleaned_up(run: &RunId) {
    let report = nmpc_msgs::remove_run_resources(run).expect("no live node is left");
    let left = nmpc_msgs::run_files(run).unwrap();
    assert!(
        left.is_empty(),
        "left behind: {left:?} (removed {report:?})"
    );
}

/// Every tick 0..n exactly once, in truth and estimate.
fn assert_every_tick_once(got: &Received, n: u64) {
    let seqs: Vec<u64> = got.truths.keys().copied().collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "truth seqs");
    assert!(
        got.truths.values().all(|(_, c)| *c == 1),
        "a truth arrived twice"
    );
    let est: Vec<u64> = got.estimates.keys().copied().collect();
    assert_eq!(est, (0..n).collect::<Vec<_>>(), "estimate seqs");
    assert!(
        got.estimates.values().all(|(_, c)| *c == 1),
        "an estimate arrived twice"
    );
}

fn report_timing(what: &str, got: &Received) {
    let (p50, p99, max) = percentiles(&mut got.loop_latencies());
    let mut late: Vec<u64> = got
        .truths
        .values()
        .map(|(t, _)| t.wake_lateness_ns)
        .collect();
    let (l50, l99, lmax) = percentiles(&mut late);
    eprintln!(
        "{what}: loop latency p50 {:.1} us, p99 {:.1} us, max {:.1} us; wake lateness p50 {:.1} us, p99 {:.1} us, max {:.1} us; misses {}",
        p50 as f64 / 1e3,
        p99 as f64 / 1e3,
        max as f64 / 1e3,
        l50 as f64 / 1e3,
        l99 as f64 / 1e3,
        lmax as f64 / 1e3,
        got.misses()
    );
}

#[test]
fn lockstep_run_is_bit_identical_to_the_simulation() {
    let _serial = serial();
    let run = RunId::unique("lockstep").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let scenario = Scenario::load(SCENARIO)
        .unwrap()
        .with_duration(0.2)
        .unwrap();
    let n = scenario.ticks;
    assert_eq!(n, 2000);
    let mut monitor = Monitor::new(&run);
    let mut procs = spawn_loop(
        &bins(),
        &common(&run, "lockstep", "0.2"),
        &[],
        |_| Vec::new(),
        &log_dir(&run),
    );
    run_to_end(&mut monitor, &mut procs, Duration::from_secs(60));
    assert_eq!(
        exit_codes(&procs),
        [
            ("controller", Some(0)),
            ("observer", Some(0)),
            ("plant", Some(0))
        ],
        "{}",
        logs(&procs)
    );
    let got = &monitor.got;
    let end = got.end().expect("the plant's stop");
    assert_eq!((end.command(), end.n_ticks), (Ok(ControlCommand::Stop), n));
    assert_every_tick_once(got, n);
    assert_eq!((got.measurements, got.commands), (n, n));
    assert!(got.truths.values().all(|(t, _)| !t.is_miss()
        && HoldReason::from_u32(t.hold_reason) == HoldReason::Applied
        && t.applied_seq == t.header.seq
        && t.wake_lateness_ns == 0));

    let rows = got.rows(&scenario, n);
    let expect = simulated_rows(&scenario);
    assert_eq!(
        first_difference(&rows, &expect),
        None,
        "lockstep differs from the simulation"
    );
    assert_eq!(
        summary_number(&plant(&procs).stderr(), "deadline misses"),
        0
    );
    report_timing("lockstep", got);

    drop(monitor);
    drop(procs);
    assert_cleaned_up(&run);
}

#[test]
fn realtime_run_runs_every_tick() {
    let _serial = serial();
    let run = RunId::unique("realtime").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let scenario = Scenario::load(SCENARIO)
        .unwrap()
        .with_duration(0.5)
        .unwrap();
    let n = scenario.ticks;
    let mut monitor = Monitor::new(&run);
    let mut procs = spawn_loop(
        &bins(),
        &common(&run, "realtime", "0.5"),
        &strings(&["--budget-us", "80"]),
        |_| strings(&["--timer-slack-ns", "1"]),
        &log_dir(&run),
    );
    run_to_end(&mut monitor, &mut procs, Duration::from_secs(60));
    assert_eq!(
        exit_codes(&procs),
        [
            ("controller", Some(0)),
            ("observer", Some(0)),
            ("plant", Some(0))
        ],
        "{}",
        logs(&procs)
    );
    let got = &monitor.got;
    let end = got.end().expect("the plant's stop");
    assert_eq!((end.command(), end.n_ticks), (Ok(ControlCommand::Stop), n));
    // Every tick ran, exactly once, misses or not.
    let seqs: Vec<u64> = got.truths.keys().copied().collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "truth seqs");
    assert!(got.truths.values().all(|(_, c)| *c == 1));

    let misses = got.misses();
    assert_eq!(
        summary_number(&plant(&procs).stderr(), "deadline misses"),
        misses,
        "the plant's count vs the truths flagged"
    );
    // Every hold says why; a miss carries no receive time.
    for (k, (t, _)) in &got.truths {
        let hold = HoldReason::from_u32(t.hold_reason);
        assert_eq!(
            t.is_miss(),
            matches!(hold, HoldReason::Missing | HoldReason::Skipped),
            "tick {k}"
        );
        if hold == HoldReason::Applied {
            assert_eq!(t.applied_seq, *k);
            continue;
        }
        if t.is_miss() {
            assert_eq!(t.command_received_ns, 0);
        }
        // Any hold (a miss, or an invalid command of a diverging loop) keeps the previous
        // tick's torque, until the safe state takes over.
        if *k > 0 && PlantState::from_u32(t.plant_state) == PlantState::Holding {
            let (prev, _) = &got.truths[&(k - 1)];
            assert_eq!(t.applied_u, prev.applied_u, "tick {k} did not hold");
            assert_eq!(t.applied_seq, prev.applied_seq);
        }
    }
    report_timing("realtime", got);

    // With no miss the trajectory is the simulation's, bit for bit. With misses it is the
    // simulation's with the plant holding on exactly those ticks, bit for bit (the observer
    // and the controller still handle every tick, only late).
    let replay = replay_fates(&scenario, fates_of(got));
    // Up to the replay's divergence, if it diverges (then an observer may skip a non-finite
    // measurement, so stop at the first tick without an estimate too).
    let with_estimate = (0..n).find(|k| !got.estimates.contains_key(k)).unwrap_or(n);
    let checked = (replay.len() as u64).min(with_estimate);
    let rows = got.rows(&scenario, checked);
    assert_eq!(
        first_difference(&rows, &replay[..checked as usize]),
        None,
        "realtime ({misses} misses) differs from the simulation with the same holds"
    );
    if misses == 0 {
        assert_every_tick_once(got, n);
        assert_eq!(rows, simulated_rows(&scenario));
    } else {
        eprintln!(
            "realtime: {misses} deadline miss(es); {checked} of {n} ticks checked against the replay"
        );
    }

    drop(monitor);
    drop(procs);
    assert_cleaned_up(&run);
}

#[test]
fn a_stopped_plant_is_back_on_schedule_at_once_and_skips_what_fell_due() {
    let _serial = serial();
    let run = RunId::unique("stall").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let mut monitor = Monitor::new(&run);
    let mut procs = spawn_loop(
        &bins(),
        &common(&run, "realtime", "0.5"),
        &[],
        |_| Vec::new(),
        &log_dir(&run),
    );
    let start = std::time::Instant::now();
    while monitor.got.truths.len() < 500 {
        monitor.poll();
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{}",
            logs(&procs)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    // Freeze the plant for 30 ms (300 periods). The world does not wait: the ticks that fell
    // due meanwhile run as skipped (integrated with the held or safe torque, no command
    // awaited), and the first tick after them is on time: no catch-up burst of the chain.
    let stopped_at = std::time::Instant::now();
    plant(&procs).signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(30));
    plant(&procs).signal(libc::SIGCONT);
    let stopped = stopped_at.elapsed();
    run_to_end(&mut monitor, &mut procs, Duration::from_secs(30));
    assert_eq!(
        exit_codes(&procs),
        [
            ("controller", Some(0)),
            ("observer", Some(0)),
            ("plant", Some(0))
        ],
        "{}",
        logs(&procs)
    );
    let got = &monitor.got;
    let n = 5000;
    let seqs: Vec<u64> = got.truths.keys().copied().collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "every tick ran once");
    let skipped =
        |k: u64| HoldReason::from_u32(got.truths[&k].0.hold_reason) == HoldReason::Skipped;
    // The longest stretch of skipped ticks is the stop.
    let (mut best, mut run_start, mut len) = ((0u64, 0u64), 0u64, 0u64);
    for k in 0..n {
        if skipped(k) {
            if len == 0 {
                run_start = k;
            }
            len += 1;
            if len > best.1 {
                best = (run_start, len);
            }
        } else {
            len = 0;
        }
    }
    let (first, stretch) = best;
    let stop_ticks = (stopped.as_nanos() / 100_000) as u64;
    // How long the plant was away as it saw it: the stop, and any stall of the host inside it
    // (a VM stopped by its host's quota for 100 ms at a time, seen under load).
    let away_ticks = stop_ticks.max(got.truths[&first].0.wake_lateness_ns / 100_000);
    // At least the half of the stop that surely fell inside it (the signals may land a few ms
    // late), at most twice the time away and 20 ms more: what fell due while the plant,
    // normally scheduled here and sharing a loaded CPU, ran the skipped ticks (a few us each
    // when it has the CPU). A plant that caught up instead skips nothing; one that never
    // caught up again skips to the end (and has no tick after the stretch, below).
    assert!(
        stretch >= stop_ticks / 2 && stretch <= 2 * away_ticks + 200,
        "{stretch} ticks skipped from tick {first} for a stop of {stopped:?} ({stop_ticks} ticks; away {away_ticks} ticks)"
    );
    // Each skipped tick was integrated and says so; the first tick after the stretch is on
    // schedule (woke within a period of its deadline) and awaited its command again.
    for k in first..first + stretch {
        let (t, _) = &got.truths[&k];
        assert!(t.is_miss() && t.command_received_ns == 0, "tick {k}");
        assert!(t.wake_lateness_ns >= 100_000, "tick {k}: {t:?}");
    }
    let (after, _) = &got.truths[&(first + stretch)];
    assert!(
        after.wake_lateness_ns < 100_000,
        "tick {} after the stretch: {after:?}",
        first + stretch
    );
    // The observer kept up with every measurement, skipped ones included; the controller
    // answered the skipped ones for the record only.
    assert_every_tick_once(got, n);
    for k in first..first + stretch {
        let c = &got.command_by_seq[&k];
        assert_eq!(
            c.status(),
            nmpc_msgs::CommandStatus::SkippedTick,
            "tick {k}"
        );
    }
    let stderr = plant(&procs).stderr();
    assert_eq!(
        summary_number(&stderr, "deadline misses"),
        got.misses(),
        "{stderr}"
    );
    let total_skipped = (0..n).filter(|&k| skipped(k)).count() as u64;
    assert!(
        stderr.contains(&format!("{total_skipped} tick(s) skipped")),
        "{stderr}"
    );

    drop(monitor);
    drop(procs);
    assert_cleaned_up(&run);
}

#[test]
fn a_stalled_observer_works_through_its_backlog_in_order() {
    let _serial = serial();
    let run = RunId::unique("backlog").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let scenario = Scenario::load(SCENARIO)
        .unwrap()
        .with_duration(0.3)
        .unwrap();
    let n = scenario.ticks;
    let mut monitor = Monitor::new(&run);
    let mut procs = spawn_loop(
        &bins(),
        &common(&run, "realtime", "0.3"),
        &[],
        |_| Vec::new(),
        &log_dir(&run),
    );
    let start = std::time::Instant::now();
    while monitor.got.truths.len() < 200 {
        monitor.poll();
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{}",
            logs(&procs)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    // 30 ms (300 ticks) without the observer: the plant holds and goes on; the observer then
    // finds 300 measurements waiting and must handle every one of them, in order.
    let observer = procs.iter().find(|p| p.role == "observer").unwrap();
    let stopped_at = std::time::Instant::now();
    observer.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(30));
    observer.signal(libc::SIGCONT);
    let stopped = stopped_at.elapsed();
    run_to_end(&mut monitor, &mut procs, Duration::from_secs(30));
    assert_eq!(
        exit_codes(&procs),
        [
            ("controller", Some(0)),
            ("observer", Some(0)),
            ("plant", Some(0))
        ],
        "{}",
        logs(&procs)
    );
    let got = &monitor.got;
    // Every tick of the stop misses: each waits its whole 100 us budget after its
    // measurement, so the stop covers at least stopped / (budget + integration) ticks; allow
    // for the signals landing a few ms late by asking for half of that.
    let expected = (stopped.as_nanos() / 210_000) as u64;
    assert!(
        got.misses() >= expected,
        "only {} misses in a {stopped:?} stop (expected at least {expected})",
        got.misses()
    );
    let observer_log = procs
        .iter()
        .find(|p| p.role == "observer")
        .unwrap()
        .stderr();
    assert!(
        observer_log.contains(&format!("{n} handled, "))
            && observer_log.contains("0 stale skipped, 0 withheld, 0 input tick(s) missed"),
        "{observer_log}"
    );
    let controller_log = procs
        .iter()
        .find(|p| p.role == "controller")
        .unwrap()
        .stderr();
    assert!(
        controller_log.contains("0 stale skipped, 0 withheld, 0 input tick(s) missed"),
        "{controller_log}"
    );
    // An estimate of every tick, once. (Whether the loop stays stable through 300 held
    // torques is the control law's business, not this test's: a slow debug build, for one,
    // misses so many deadlines that it diverges.)
    assert_eq!(got.estimates.len() as u64, n);
    assert!(got.estimates.values().all(|(_, c)| *c == 1));

    drop(monitor);
    drop(procs);
    assert_cleaned_up(&run);
}

#[test]
fn lockstep_watchdog_names_a_stopped_controller() {
    let _serial = serial();
    let run = RunId::unique("watchdog").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let mut monitor = Monitor::new(&run);
    let mut procs = spawn_loop(
        &bins(),
        &common(&run, "lockstep", "60"),
        &strings(&["--watchdog-ms", "300"]),
        |_| Vec::new(),
        &log_dir(&run),
    );
    // Let the run get going, then freeze the controller.
    let start = std::time::Instant::now();
    while monitor.got.truths.len() < 100 {
        monitor.poll();
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{}",
            logs(&procs)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let controller = procs.iter().find(|p| p.role == "controller").unwrap();
    controller.signal(libc::SIGSTOP);
    // The plant fails the run; then let the controller see the abort.
    let plant_idx = procs.iter().position(|p| p.role == "plant").unwrap();
    let t = std::time::Instant::now();
    while procs[plant_idx].status.is_none() {
        monitor.poll();
        procs[plant_idx].status = procs[plant_idx].child.try_wait().unwrap();
        assert!(t.elapsed() < Duration::from_secs(30), "{}", logs(&procs));
        std::thread::sleep(Duration::from_millis(1));
    }
    procs
        .iter()
        .find(|p| p.role == "controller")
        .unwrap()
        .signal(libc::SIGCONT);
    run_to_end(&mut monitor, &mut procs, Duration::from_secs(30));
    assert_eq!(
        exit_codes(&procs),
        [
            ("controller", Some(0)),
            ("observer", Some(0)),
            ("plant", Some(1))
        ],
        "{}",
        logs(&procs)
    );
    let stderr = plant(&procs).stderr();
    assert!(
        stderr.contains("within the 300 ms watchdog (waited ")
            && stderr.contains("ms): the controller is silent")
            && stderr.contains("controller is alive but stopped"),
        "{stderr}"
    );
    let end = monitor.got.end().expect("the plant's abort");
    assert_eq!(end.command(), Ok(ControlCommand::Abort));
    assert_eq!(end.n_ticks, monitor.got.truths.len() as u64);

    drop(monitor);
    drop(procs);
    assert_cleaned_up(&run);
}

#[test]
fn sigterm_finishes_the_tick_and_stops_cleanly() {
    let _serial = serial();
    let run = RunId::unique("sigterm").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let scenario = Scenario::load(SCENARIO)
        .unwrap()
        .with_duration(60.0)
        .unwrap();
    let mut monitor = Monitor::new(&run);
    let mut procs = spawn_loop(
        &bins(),
        &common(&run, "lockstep", "60"),
        &[],
        |_| Vec::new(),
        &log_dir(&run),
    );
    let start = std::time::Instant::now();
    while monitor.got.truths.len() < 500 {
        monitor.poll();
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{}",
            logs(&procs)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    plant(&procs).signal(libc::SIGTERM);
    run_to_end(&mut monitor, &mut procs, Duration::from_secs(30));
    assert_eq!(
        exit_codes(&procs),
        [
            ("controller", Some(0)),
            ("observer", Some(0)),
            ("plant", Some(0))
        ],
        "{}",
        logs(&procs)
    );
    let got = &monitor.got;
    let end = got.end().expect("the plant's stop");
    assert_eq!(end.command(), Ok(ControlCommand::Stop));
    let n = end.n_ticks;
    assert!(n >= 500 && n < scenario.ticks, "n_ticks {n}");
    // The stop counts exactly the ticks whose truth was published, and the tick in progress
    // was finished with its own command: the prefix is the simulation's, bit for bit.
    let seqs: Vec<u64> = got.truths.keys().copied().collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>());
    assert!(got.truths.values().all(|(t, _)| !t.is_miss()));
    let rows = got.rows(&scenario, n);
    let mut short = scenario.clone();
    short.ticks = n;
    assert_eq!(first_difference(&rows, &simulated_rows(&short)), None);

    drop(monitor);
    drop(procs);
    assert_cleaned_up(&run);
}

#[test]
fn start_timeout_names_the_missing_peers_and_fails() {
    let _serial = serial();
    let run = RunId::unique("timeout").unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let [plant_bin, _, _] = bins();
    let out = std::process::Command::new(plant_bin)
        .args(common(&run, "lockstep", "0.1"))
        .args(["--start-timeout-ms", "300"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("not connected: estimate: 0 of 1 publisher (observer)"),
        "{stderr}"
    );
    assert!(stderr.contains("did not connect within 300 ms"), "{stderr}");
    assert_cleaned_up(&run);
}

#[test]
fn bad_arguments_exit_with_2() {
    let _serial = serial();
    let bins = bins();
    for bin in &bins {
        let run = RunId::unique("badargs").unwrap();
        let _guard = RemoveOnDrop::new(run.clone());
        for args in [
            vec!["--run", run.as_str(), "--scenario", "no-such-scenario"],
            vec!["--run", "not a valid id!"],
            vec!["--run", run.as_str(), "--duration", "-1"],
            vec!["--run", run.as_str(), "--mode", "sometimes"],
        ] {
            let out = std::process::Command::new(bin)
                .args(&args)
                .output()
                .unwrap();
            assert_eq!(
                out.status.code(),
                Some(2),
                "{} {args:?}: {}",
                bin.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        assert_cleaned_up(&run);
    }
    let out = std::process::Command::new(&bins[0])
        .args(["--run", "x", "--budget-us", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}
