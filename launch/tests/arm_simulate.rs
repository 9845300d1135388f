//! `launch simulate --scenario panda-tracking` and `panda-point-to-point` (issue 24 item 7,
//! in simulation: the loop's tasks in one process): the 7-joint Panda with its actuators
//! ends ok, every torque within its limit and every torque step within rate x h
//! (report.json), the same bytes on every run; what the arm scenarios do not take yet (a
//! replay's what-if) is refused with exit 2.

use std::path::Path;
use std::process::{Command, Output};

fn launch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_launch"))
        .args(args)
        .output()
        .expect("launch runs")
}

fn simulate(scenario: &str, duration: &str, out: &Path) -> (Output, serde_json::Value) {
    let o = launch(&[
        "simulate",
        "--scenario",
        scenario,
        "--duration",
        duration,
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = std::fs::read_to_string(out.join("report.json")).unwrap_or_default();
    let report = serde_json::from_str(&text).unwrap_or(serde_json::Value::Null);
    (o, report)
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Ends ok within every limit; the trajectory has 7 joints' columns and a row per tick.
fn check_within_limits(scenario: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (o, r) = simulate(scenario, "2", dir.path());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{scenario}: {err}\n{r:#}");
    assert_eq!(r["status"], "ok", "{r:#}");
    assert_eq!(r["actuators"], "limited", "{r:#}");
    assert_eq!(r["joints"].as_array().map(Vec::len), Some(7), "{r:#}");
    assert_eq!(r["ticks"], 20000);
    let limit = numbers(&r["torque_limit_n_m"]);
    assert_eq!(limit, [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]);
    let rate = numbers(&r["torque_rate_limit_n_m_s"]);
    let (max_u, max_rate) = (
        numbers(&r["max_torque_n_m"]),
        numbers(&r["max_torque_rate_n_m_s"]),
    );
    for i in 0..7 {
        assert!(max_u[i] <= limit[i], "{scenario} joint {i}: {r:#}");
        assert!(
            max_rate[i] <= rate[i] * (1.0 + 1e-9),
            "{scenario} joint {i}: {r:#}"
        );
    }
    let shares = numbers(&r["saturated_share"]);
    assert!(shares.iter().all(|&s| (0.0..0.05).contains(&s)), "{r:#}");
    let csv = std::fs::read_to_string(dir.path().join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 1 + 8 * 7);
    assert_eq!((header[1], header[56]), ("q1", "eta7"));
    assert_eq!(lines.count(), 20000);
}

#[test]
fn the_panda_tracks_within_its_actuators_limits() {
    check_within_limits("panda-tracking");
}

#[test]
fn the_panda_moves_point_to_point_within_its_actuators_limits() {
    check_within_limits("panda-point-to-point");
}

#[test]
fn an_arm_simulation_gives_the_same_bytes_every_run() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (oa, _) = simulate("panda-tracking", "0.3", a.path());
    let (ob, _) = simulate("panda-tracking", "0.3", b.path());
    // 0.3 s is before the bounds window: nothing checked, exit 4 (unchecked).
    assert_eq!((oa.status.code(), ob.status.code()), (Some(4), Some(4)));
    let read = |d: &Path| std::fs::read(d.join("trajectory.csv")).unwrap();
    assert!(read(a.path()) == read(b.path()), "trajectories differ");
}

#[test]
fn bad_arm_arguments_and_a_what_if_of_an_arm_are_refused_with_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    let (o, _) = simulate("panda-tracking", "0", &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--duration"), "{err}");
    // An empty directory for the what-if: its scenario is judged before the record is read.
    let d = dir.path().to_str().unwrap();
    let o = launch(&["replay", d, "--scenario", "panda-tracking"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("`launch replay --scenario")
            && err.contains("`launch simulate --scenario panda-tracking` run it"),
        "{err}"
    );
}
