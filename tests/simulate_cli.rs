//! `launch simulate` and `launch scenarios` as a user runs them.

use system_tests::{assert_exit, launch, report, trajectory};

#[test]
fn simulate_writes_the_trajectory_report_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let out = launch(&[
        "simulate",
        "--scenario",
        "paper-nominal",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert_exit(&out, 0, "simulate paper-nominal");
    let csv = trajectory(dir.path());
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t,q1,q2,dq1,dq2,qhat1,qhat2,dqhat1,dqhat2,qr1,qr2,dqr1,dqr2,u1,u2,eta1,eta2"
    );
    assert_eq!(lines.count(), 60_000);
    let r = report(dir.path());
    assert_eq!(r["scenario"], "paper-nominal");
    assert_eq!(r["mode"], "simulate");
    assert_eq!(r["status"], "ok");
    assert_eq!(r["ticks"], 60_000);
    assert!(r["tracking_error"]["rms_rad"][0].as_f64().unwrap() < 1e-6);
    for png in [
        "angles.png",
        "torques.png",
        "observer_errors.png",
        "eta.png",
    ] {
        let bytes = std::fs::read(dir.path().join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("status   ok"), "{stdout}");
}

#[test]
fn a_diverging_scenario_exits_1_and_says_when() {
    let dir = tempfile::tempdir().unwrap();
    let out = launch(&[
        "simulate",
        "--scenario",
        "paper-disturbance-lyapunov",
        "--no-plots",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert_exit(&out, 1, "simulate paper-disturbance-lyapunov");
    let r = report(dir.path());
    assert_eq!(r["status"], "diverged");
    let t = r["diverged_at_s"].as_f64().unwrap();
    assert!((t - 0.094).abs() <= 1e-3, "diverged at {t} s, not 0.094 s");
    assert!(String::from_utf8_lossy(&out.stdout).contains("DIVERGED at t ="));
}

#[test]
fn bad_input_exits_2_naming_what_was_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = nmpc_core::scenario::BUILTIN[0]
        .1
        .replace("period_us = 100.0", "period_us = -5.0");
    std::fs::write(&bad, text).unwrap();
    let out = launch(&["simulate", "--scenario", bad.to_str().unwrap()]);
    assert_exit(&out, 2, "bad scenario");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("period_us") && err.contains("-5"),
        "{err}"
    );
    assert_exit(
        &launch(&["simulate", "--duration", "abc"]),
        2,
        "bad --duration",
    );
    assert_exit(
        &launch(&["simulate", "--duration", "-1"]),
        2,
        "negative --duration",
    );
    assert_exit(
        &launch(&["simulate", "--scenario", "nope"]),
        2,
        "unknown scenario",
    );
}

#[test]
fn scenarios_lists_the_builtins() {
    let out = launch(&["scenarios"]);
    assert_exit(&out, 0, "scenarios");
    let s = String::from_utf8_lossy(&out.stdout);
    for name in [
        "paper-nominal",
        "paper-disturbance-none",
        "paper-disturbance-lyapunov",
        "paper-disturbance-integral",
        "paper-mismatch-lyapunov",
        "paper-mismatch-integral",
        "paper-disturbance-lyapunov-q18",
        "paper-disturbance-lyapunov-p2x2",
        "paper-mismatch-none",
        "paper-mismatch-lyapunov-q18",
        "paper-mismatch-lyapunov-p2x2",
        "step-disturbance-none",
        "panda-tracking",
        "panda-point-to-point",
        "paper-integral-limited",
    ] {
        assert!(
            s.lines().any(|l| l.split_whitespace().next() == Some(name)),
            "{name} missing from\n{s}"
        );
    }
    assert_eq!(s.lines().count(), 15, "{s}");
    let panda = s.lines().filter(|l| l.contains("7-joint Panda"));
    assert_eq!(panda.count(), 2, "{s}");
}

/// The two readings of (35) that work (issue 11) and their baseline run as a user runs them:
/// exit 0, status ok, and a report whose steady-state figures give the reduction against the
/// uncompensated run of the same plant (at least 10x on joint 1 and 2x on joint 2 for P from
/// (18) with Q = diag(1e12 I, I) on the nominal arm; some reduction for every one).
#[test]
fn the_working_lyapunov_readings_simulate_ok_and_report_their_steady_error() {
    let mean = |name: &str| {
        let dir = tempfile::tempdir().unwrap();
        let out = launch(&[
            "simulate",
            "--scenario",
            name,
            "--no-plots",
            "--out",
            dir.path().to_str().unwrap(),
        ]);
        assert_exit(&out, 0, name);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            stdout.contains("status   ok") && stdout.contains("mean |e| [2, 4] s"),
            "{stdout}"
        );
        let r = report(dir.path());
        assert_eq!(r["status"], "ok", "{name}");
        assert_eq!(r["steady"]["mean_error_from_s"], 2.0);
        assert_eq!(r["steady"]["eta_at_s"], 3.0);
        assert_eq!(r["steady"]["eta_n_m"].as_array().unwrap().len(), 2);
        let e = &r["steady"]["mean_abs_error_rad"];
        [e[0].as_f64().unwrap(), e[1].as_f64().unwrap()]
    };
    for plant in ["disturbance", "mismatch"] {
        let none = mean(&format!("paper-{plant}-none"));
        for reading in ["q18", "p2x2"] {
            let e = mean(&format!("paper-{plant}-lyapunov-{reading}"));
            let r = [none[0] / e[0], none[1] / e[1]];
            assert!(r[0] > 1.0 && r[1] > 1.0, "{plant} {reading}: ratio {r:?}");
            if (plant, reading) == ("disturbance", "q18") {
                assert!(r[0] >= 10.0 && r[1] >= 2.0, "ratio {r:?}");
            }
        }
    }
}

/// Runs `launch args` with its stdout a pipe whose reader is already gone (as `launch ... |
/// head` leaves it once `head` has its lines): every write fails with EPIPE from the first.
fn launch_into_a_closed_pipe(args: &[&str]) -> std::process::Output {
    use std::process::Stdio;
    let mut child = system_tests::launch_command(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("running launch");
    drop(child.stdout.take());
    child.wait_with_output().expect("waiting for launch")
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("run");
    let scenario =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/fault-tests.toml");
    let cases: [Vec<&str>; 4] = [
        vec!["faults"],
        vec!["scenarios"],
        vec![
            "simulate",
            "--no-plots",
            "--duration",
            "0.6",
            "--out",
            dir.path().to_str().unwrap(),
        ],
        // The launcher and the monitor both print into the pipe; the run still cleans up.
        vec![
            "run",
            "--no-plots",
            "--duration",
            "0.6",
            "--scenario",
            scenario.to_str().unwrap(),
            "--out",
            out_dir.to_str().unwrap(),
        ],
    ];
    for args in cases {
        let out = launch_into_a_closed_pipe(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "launch {args:?}: {stderr}");
        assert_eq!(out.status.code(), Some(0), "launch {args:?}: {stderr}");
    }
    // The run's report was written in full all the same.
    assert_eq!(report(&out_dir)["status"], "ok");
}

/// The report without what measures the run's own cost (its wall time).
fn without_cost(mut r: serde_json::Value) -> serde_json::Value {
    let m = r.as_object_mut().unwrap();
    m.remove("wall_time_s");
    m.remove("ticks_per_second");
    r
}

fn simulate_faults(plan: &str, dir: &std::path::Path) -> std::process::Output {
    launch(&[
        "simulate",
        "--faults",
        plan,
        "--no-plots",
        "--out",
        dir.to_str().unwrap(),
    ])
}

#[test]
fn simulate_with_a_fault_plan_recovers_and_gives_the_same_bytes_every_run() {
    let (a, b, clean) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let out = simulate_faults("controller-kill", a.path());
    assert_exit(&out, 0, "simulate --faults controller-kill");
    assert_exit(
        &simulate_faults("controller-kill", b.path()),
        0,
        "the same again",
    );
    let ra = report(a.path());
    let f = &ra["faults"];
    assert_eq!(f["passed"], true, "{f}");
    assert_eq!(f["faults"][0]["recovered"], true, "{f}");
    assert_eq!(f["faults"][0]["restarts"], 1, "{f}");
    assert_eq!(ra["timing_model"]["respawn_ms"], 15.0);
    assert_eq!(trajectory(a.path()), trajectory(b.path()));
    assert_eq!(without_cost(ra.clone()), without_cost(report(b.path())));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("kill controller"), "{stdout}");

    // Without the plan: the reference, and not the same run.
    let out = launch(&[
        "simulate",
        "--no-plots",
        "--out",
        clean.path().to_str().unwrap(),
    ]);
    assert_exit(&out, 0, "simulate");
    assert_ne!(trajectory(a.path()), trajectory(clean.path()));
    assert!(report(clean.path())["faults"].is_null());
}

#[test]
fn every_shipped_plan_simulates_to_its_verdict() {
    let list = launch(&["faults"]);
    assert_exit(&list, 0, "launch faults");
    let names: Vec<String> = String::from_utf8_lossy(&list.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect();
    assert!(names.len() >= 10, "{names:?}");
    for name in names {
        let dir = tempfile::tempdir().unwrap();
        let out = simulate_faults(&name, dir.path());
        let r = report(dir.path());
        let f = &r["faults"];
        if name == "plant-kill" {
            // The plant cannot be restarted: the run ends at the kill and fails.
            assert_exit(&out, 1, &name);
            assert_eq!(f["passed"], false, "{name}: {f}");
            assert_eq!(r["ticks_recorded"], 15_000, "{name}");
        } else {
            assert_exit(&out, 0, &name);
            assert_eq!(f["passed"], true, "{name}: {f}");
        }
    }
}

#[test]
fn a_bad_fault_plan_for_simulate_exits_2_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = simulate_faults("no-such-plan", dir.path());
    assert_exit(&out, 2, "an unknown plan");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no-such-plan"), "{stderr}");
}
