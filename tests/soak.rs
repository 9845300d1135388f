//! `launch soak`: a short soak's interval logs parse back, the report's figures come from
//! them, a healthy 30 s soak passes every verdict, and a soak killed midway leaves readable
//! logs.

use std::path::Path;
use std::time::{Duration, Instant};

use system_tests::{assert_exit, launch_command, require_loop_binaries, run_id};

#[test]
fn a_short_soak_logs_every_interval_and_reports_verdicts() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("soak");
    let out = launch_command(&[
        "soak",
        "--duration",
        "6s",
        "--interval",
        "2s",
        "--run-id",
        &id,
    ])
    .args(["--out", dir.path().to_str().unwrap()])
    .output()
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    // 3 intervals: 1 warm-up, the last one's samples the shutdown's: too short to tell the
    // growths (inconclusive, 4), or a verdict of the host's timing failed (1).
    assert!(
        out.status.code().is_some_and(|c| [0, 1, 4].contains(&c)),
        "{out:?}"
    );
    let hlog = nmpc_soak::hlog::read_hlog(&dir.path().join("latency.hlog")).unwrap();
    assert_eq!(hlog.intervals.len(), 3, "three 2 s intervals in 6 s");
    let counts: u64 = hlog
        .intervals
        .iter()
        .map(|iv| iv.histogram(nmpc_soak::hlog::LOOP_LATENCY).unwrap().len())
        .sum();
    assert_eq!(counts, 60_000, "every tick's loop latency is in the log");
    let jsonl = std::fs::read_to_string(dir.path().join("intervals.jsonl")).unwrap();
    assert_eq!(jsonl.lines().count(), 3);
    let procs = std::fs::read_to_string(dir.path().join("procstat.jsonl")).unwrap();
    assert!(procs.lines().count() >= 2, "procstat samples: {procs}");
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("soak_report.json")).unwrap(),
    )
    .unwrap();
    let rows = report["intervals"].as_array().expect("intervals");
    assert_eq!(rows.len(), 3);
    // The report's per-interval p99 is the log's.
    for (row, iv) in rows.iter().zip(&hlog.intervals) {
        let h = iv.histogram(nmpc_soak::hlog::LOOP_LATENCY).unwrap();
        let p99 = h.value_at_quantile(0.99) as f64 / 1000.0;
        let got = row["p99_us"].as_f64().unwrap();
        assert!(
            (got - p99).abs() <= 0.01 * p99.max(1.0),
            "p99 {got} vs log {p99}"
        );
    }
    let verdicts = report["verdicts"]["verdicts"].as_array().expect("verdicts");
    for name in ["p99_drift", "misses_per_million", "bounds"] {
        assert!(
            verdicts.iter().any(|v| v["name"] == name),
            "{name} missing in {verdicts:?}"
        );
    }
    assert!(verdicts
        .iter()
        .any(|v| v["name"].as_str().unwrap().starts_with("rss_growth")));
    assert!(dir.path().join("soak_report.md").exists());
    assert!(stdout.contains("p99"), "{stdout}");
    assert!(
        !dir.path().join("trajectory.csv").exists(),
        "a soak keeps no trajectory"
    );
    assert!(system_tests::leftovers(&id).is_empty());
}

#[test]
fn a_killed_soak_leaves_readable_logs() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("kill");
    let mut child = launch_command(&[
        "soak",
        "--duration",
        "30s",
        "--interval",
        "1s",
        "--run-id",
        &id,
    ])
    .args(["--out", dir.path().to_str().unwrap()])
    .stdout(std::process::Stdio::null())
    .spawn()
    .unwrap();
    // Wait for three complete intervals, then kill the launcher outright.
    let jsonl = dir.path().join("intervals.jsonl");
    let start = Instant::now();
    loop {
        let n = std::fs::read_to_string(&jsonl)
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if n >= 3 {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(25),
            "no intervals written"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // Its processes end with it (parent-death signal); wait for them, then read the logs.
    let run = nmpc_msgs::RunId::new(&id).unwrap();
    let start = Instant::now();
    while nmpc_msgs::list_nodes(&run)
        .map(|v| {
            v.iter()
                .any(|n| n.liveness == nmpc_msgs::NodeLiveness::Alive)
        })
        .unwrap_or(false)
    {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the run's processes outlived their launcher"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let hlog = nmpc_soak::hlog::read_hlog(&dir.path().join("latency.hlog")).unwrap();
    assert!(
        hlog.intervals.len() >= 3,
        "{} intervals",
        hlog.intervals.len()
    );
    for line in std::fs::read_to_string(&jsonl).unwrap().lines() {
        let v: serde_json::Value =
            serde_json::from_str(line).expect("every jsonl line is complete JSON");
        assert!(v["ticks"].as_u64().unwrap() > 0);
    }
    // The launcher could not clean up after itself: do it here.
    let _ = nmpc_msgs::remove_run_resources(&run);
    assert!(system_tests::leftovers(&id).is_empty());
}

/// The fault tests' scenario: bounds no host stall breaks, a fault not recovered does.
fn fault_tests_scenario() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/fault-tests.toml")
}

/// `launch soak ARGS` in intervals of 5 s on [`fault_tests_scenario`] with no drift target and
/// no flight recorder, into `dir`: asserts exit 0 (`what`) and returns `soak_report.json`.
fn healthy_soak(args: &[&str], id: &str, dir: &Path, what: &str) -> serde_json::Value {
    require_loop_binaries();
    let scenario = fault_tests_scenario();
    let out = launch_command(&["soak"])
        .args(args)
        .args(["--interval", "5s", "--scenario", scenario.to_str().unwrap()])
        .args(["--p99-drift-max-pct", "inf", "--flight-recorder-s", "0"])
        .args(["--run-id", id, "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert_exit(&out, 0, what);
    serde_json::from_str(&std::fs::read_to_string(dir.join("soak_report.json")).unwrap()).unwrap()
}

/// The command on a healthy loop, `launch soak --duration 30s --interval 5s`, made so
/// that no host can break it: the fault tests' scenario (bounds no host stall breaks) and no
/// target on the p99 drift (`inf`: a host's timing is not a leak), so that what is judged is
/// memory and fd growth, which a healthy loop does not have on any host. The last interval's
/// samples, taken once the loop had ended (the monitor writing its outputs: one fd more), are
/// kept in the table but not judged. 30 s of loop plus the start and the report.
#[test]
fn a_healthy_30_s_soak_exits_0_on_every_verdict() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("soak30");
    let report = healthy_soak(
        &["--duration", "30s"],
        &id,
        dir.path(),
        "a healthy 30 s soak",
    );
    let v = &report["verdicts"];
    assert_eq!(v["outcome"], "pass", "{v:#}");
    let verdicts = v["verdicts"].as_array().unwrap();
    for kind in ["rss_growth[", "fd_growth["] {
        let growths: Vec<&serde_json::Value> = verdicts
            .iter()
            .filter(|x| x["name"].as_str().unwrap().starts_with(kind))
            .collect();
        assert_eq!(growths.len(), 4, "one {kind}] per process: {v:#}");
        assert!(growths
            .iter()
            .any(|x| x["name"].as_str().unwrap().contains("monitor")));
        for x in growths {
            assert_eq!(x["outcome"], "pass", "{x:#}");
            // Judged on the 3 in-loop samples after the 2 warm-up intervals.
            let why = x["explanation"].as_str().unwrap();
            assert!(why.contains("3 samples") && why.contains("pass:"), "{why}");
        }
    }
    let rows = report["intervals"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    let marked: Vec<bool> = rows
        .iter()
        .map(|r| r["sampled_after_loop"].as_bool().unwrap())
        .collect();
    assert_eq!(marked, [false, false, false, false, false, true]);
    let procs = std::fs::read_to_string(dir.path().join("procstat.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(procs.lines().last().unwrap()).unwrap();
    assert_eq!(
        (&last["index"], &last["in_loop"]),
        (&5.into(), &false.into())
    );
    assert!(system_tests::leftovers(&id).is_empty());
}

/// A test-only leak in a real process (`NMPC_TEST_LEAK`: the observer takes 1 MiB more, or
/// opens one more fd, every second) fails the soak on that process's growth verdict alone:
/// exit 1, every other growth verdict passing. 12 s in intervals of 2 s, on the healthy
/// soak's terms (no drift target, bounds no host stall breaks).
#[test]
fn a_leaking_observer_fails_its_own_growth_verdict_and_no_other() {
    require_loop_binaries();
    let scenario = fault_tests_scenario();
    for (kind, failing) in [
        ("rss", "rss_growth[observer]"),
        ("fds", "fd_growth[observer]"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let id = run_id(&format!("leak{kind}"));
        let out = launch_command(&["soak"])
            .env("NMPC_TEST_LEAK", format!("observer:{kind}"))
            .args(["--duration", "12s", "--interval", "2s"])
            .args(["--scenario", scenario.to_str().unwrap()])
            .args(["--p99-drift-max-pct", "inf", "--flight-recorder-s", "0"])
            .args(["--run-id", &id, "--out", dir.path().to_str().unwrap()])
            .output()
            .unwrap();
        assert_exit(&out, 1, &format!("a soak with the observer leaking {kind}"));
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("soak_report.json")).unwrap(),
        )
        .unwrap();
        let verdicts = report["verdicts"]["verdicts"].as_array().unwrap();
        let failed: Vec<&str> = verdicts
            .iter()
            .filter(|v| v["outcome"] == "fail")
            .map(|v| v["name"].as_str().unwrap())
            .collect();
        // The leak's verdict fails, and no verdict of the other kind (a fd leak fails no RSS
        // verdict, an RSS leak no fd one).
        assert!(failed.contains(&failing), "{:#}", report["verdicts"]);
        let other = if kind == "rss" {
            "fd_growth["
        } else {
            "rss_growth["
        };
        assert!(
            failed.iter().all(|n| !n.starts_with(other)),
            "{failed:?}: {:#}",
            report["verdicts"]
        );
        let f = verdicts.iter().find(|v| v["name"] == failing).unwrap();
        assert!(f["explanation"].as_str().unwrap().contains("FAIL"), "{f:#}");
        assert!(system_tests::leftovers(&id).is_empty());
    }
}

/// Issue 28's chaos soak, in CI's 60 s: `launch soak --chaos 2` orders every fault kind of
/// the plans at the seed's times (each after the previous one's window), each is analysed
/// over its own window, and on a healthy loop every one recovers: exit 0 with
/// `chaos_recovery` pass. On the fault tests' scenario (bounds no host stall breaks) and no
/// drift target, as the healthy soak above, so that what is judged is the recoveries and the
/// leaks, which no host causes. The schedule is the seed's (the same file twice) and runs in
/// simulation too. Seed 2 because its 60 s schedule holds all five kinds and a kill of each
/// process that is respawned (the monitor's too: its successor must keep the intervals and
/// the fault entries before it).
#[test]
fn a_60_s_chaos_soak_recovers_from_every_fault_and_exits_0() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("chaos");
    let scenario = fault_tests_scenario();
    let report = healthy_soak(
        &["--chaos", "2", "--duration", "60s"],
        &id,
        dir.path(),
        "a 60 s chaos soak",
    );
    let chaos = &report["chaos"];
    assert_eq!(chaos["seed"], 2);
    let faults = chaos["faults"].as_array().unwrap();
    let kinds: std::collections::BTreeSet<&str> =
        faults.iter().map(|f| f["kind"].as_str().unwrap()).collect();
    assert!(faults.len() >= 8, "{chaos:#}");
    assert_eq!(kinds.len(), 5, "{kinds:?}");
    for f in faults {
        assert_eq!(f["analysed"], true, "{f:#}");
        assert_eq!(f["recovered"], true, "{f:#}");
    }
    for target in ["observer", "controller", "monitor"] {
        assert!(
            faults
                .iter()
                .any(|f| f["kind"] == "kill" && f["target"] == target),
            "no {target} kill: {chaos:#}"
        );
    }
    let v = report["verdicts"]["verdicts"].as_array().unwrap();
    let recovery = v.iter().find(|x| x["name"] == "chaos_recovery").unwrap();
    assert_eq!(recovery["outcome"], "pass", "{recovery:#}");
    // Every interval was written, whatever was killed (the monitor's kill included).
    let lines = std::fs::read_to_string(dir.path().join("intervals.jsonl")).unwrap();
    let index: Vec<u64> = lines
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["index"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(index, (0..12).collect::<Vec<u64>>());
    // The plan file is the seed's schedule, and simulation runs it to the same faults.
    let plan = dir.path().join("chaos-plan.toml");
    let text = std::fs::read_to_string(&plan).unwrap();
    assert_eq!(text.matches("[[fault]]").count(), faults.len(), "{text}");
    let sim = tempfile::tempdir().unwrap();
    let out = launch_command(&[
        "simulate",
        "--scenario",
        scenario.to_str().unwrap(),
        "--faults",
        plan.to_str().unwrap(),
        "--duration",
        "60",
        "--no-plots",
        "--out",
        sim.path().to_str().unwrap(),
    ])
    .output()
    .unwrap();
    // It runs the whole schedule and judges every fault (exit 0 passed, 1 a verdict failed;
    // seed 2's plan diverges in simulation at 22 s, which the realtime soak does not: a
    // difference of the simulated faults' model, reported, not hidden).
    assert!(
        out.status.code().is_some_and(|c| c <= 1),
        "launch simulate --faults chaos-plan.toml: {out:?}"
    );
    let sim_report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sim.path().join("report.json")).unwrap())
            .unwrap();
    assert_eq!(
        sim_report["faults"]["faults"].as_array().map(Vec::len),
        Some(faults.len()),
        "{sim_report:#}"
    );
    assert!(system_tests::leftovers(&id).is_empty());
}
