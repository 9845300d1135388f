//! Issue 29, case 10: `launch replay` of a run whose monitor was stopped for seconds (its
//! buffers overflowed, so the record lacks stretches of every topic) reports no difference
//! the run did not have: each task stops at the first input the record lacks and says so.
//! And a what-if (`launch replay --scenario`) with another control period than the
//! record's is refused (exit 2 naming both periods). Realtime (nextest group `realtime`).

use std::path::Path;
use std::time::{Duration, Instant};

use nmpc_msgs::{list_nodes, NodeLiveness, RunId};
use system_tests::{launch, launch_command, replay, require_loop_binaries, run_id};

/// The pid of run `id`'s monitor, once its node is alive.
fn monitor_pid(id: &RunId) -> i32 {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let monitor = list_nodes(id)
            .unwrap()
            .into_iter()
            .find(|n| n.liveness == NodeLiveness::Alive && n.name.as_deref() == Some("monitor"));
        if let Some(pid) = monitor.and_then(|n| n.pid) {
            return pid;
        }
        assert!(
            Instant::now() < deadline,
            "the monitor of {id} did not come up"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A realtime run of 6 s whose monitor is SIGSTOPped for 3 s from about 1 s in; its output
/// directory.
fn run_with_a_stopped_monitor(dir: &Path) {
    require_loop_binaries();
    let id = RunId::new(&run_id("hole")).unwrap();
    let mut child = launch_command(&[
        "run",
        "--duration",
        "6",
        "--no-plots",
        "--run-id",
        id.as_str(),
        "--out",
        dir.to_str().unwrap(),
    ])
    .stdout(std::process::Stdio::null())
    .stderr(std::process::Stdio::null())
    .spawn()
    .expect("starting launch");
    let pid = monitor_pid(&id);
    std::thread::sleep(Duration::from_millis(1500));
    // SAFETY: signals to the run's monitor, a child of our child.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    child.wait().unwrap();
    assert!(
        dir.join("record.nmpcrec").exists(),
        "the run left no record"
    );
}

#[test]
fn a_replay_across_a_stopped_monitors_hole_stops_at_the_first_missing_input_without_a_false_difference(
) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    run_with_a_stopped_monitor(&dir);
    let (v, code) = replay(&dir);
    assert_eq!(
        v["first_difference"],
        serde_json::Value::Null,
        "a false difference across the monitor's hole: {v:#}"
    );
    // The record lacks what the monitor lost: the replay says which input each task lacked
    // (it does not claim to be identical over ticks it could not check).
    let incomplete: Vec<String> = v["incomplete"]
        .as_array()
        .expect("incomplete")
        .iter()
        .map(|s| s.as_str().unwrap_or_default().to_owned())
        .collect();
    assert_eq!(code, Some(1), "{v:#}");
    assert!(
        !incomplete.is_empty() && incomplete.iter().all(|s| s.contains("not in the record")),
        "{v:#}"
    );
    for task in ["observer", "controller", "plant"] {
        assert!(
            incomplete.iter().any(|s| s.starts_with(task)),
            "the {task} did not say where it stopped: {v:#}"
        );
    }

    // What if, with another period than the record's: refused, naming both.
    let scenario = tmp.path().join("other-period.toml");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/fault-tests.toml"),
    )
    .unwrap()
    .replace("period_us = 100.0", "period_us = 200.0");
    std::fs::write(&scenario, text).unwrap();
    let out = launch(&[
        "replay",
        dir.to_str().unwrap(),
        "--scenario",
        scenario.to_str().unwrap(),
        "--no-plots",
        "--out",
        tmp.path().join("whatif").to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("200") && stderr.contains("100") && stderr.contains("period"),
        "{stderr}"
    );
    assert!(!tmp.path().join("whatif").exists(), "a what-if was written");
}
