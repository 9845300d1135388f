//! `launch soak`: a short soak's interval logs parse back, the report's figures come from
//! them, and a soak killed midway leaves readable logs.

use std::time::{Duration, Instant};

use system_tests::{launch_command, require_loop_binaries, run_id};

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
    assert!(out.status.code().is_some_and(|c| c <= 1), "{out:?}");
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
