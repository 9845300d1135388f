//! The real-time loop as four real processes, started by `launch run`.
//!
//! These tests pin FIFO processes to one CPU: they run one at a time (the nextest group
//! `realtime`, see `.config/nextest.toml`). They assert function, not timing: every tick
//! ran, every sample is accounted for, the trajectory is the simulation's. The run's report
//! gives the timing figures.

use std::path::Path;
use std::time::{Duration, Instant};

use system_tests::{
    assert_exit, assert_replays_identical, first_difference, launch, launch_command, leftovers,
    replay, report, require_loop_binaries, run_id, trajectory,
};

fn simulate(scenario: &str, duration: Option<&str>, dir: &Path) -> String {
    let mut args = vec![
        "simulate",
        "--scenario",
        scenario,
        "--no-plots",
        "--out",
        dir.to_str().unwrap(),
    ];
    if let Some(d) = duration {
        args.extend(["--duration", d]);
    }
    let out = launch(&args);
    assert!(
        out.status.code().is_some_and(|c| c <= 1),
        "simulate {scenario}: {out:?}"
    );
    trajectory(dir)
}

fn run(
    scenario: &str,
    mode: &str,
    duration: Option<&str>,
    dir: &Path,
    extra: &[&str],
) -> (std::process::Output, String) {
    require_loop_binaries();
    let id = run_id("run");
    let mut args = vec![
        "run",
        "--scenario",
        scenario,
        "--mode",
        mode,
        "--no-plots",
        "--run-id",
        &id,
        "--out",
        dir.to_str().unwrap(),
    ];
    if let Some(d) = duration {
        args.extend(["--duration", d]);
    }
    args.extend_from_slice(extra);
    let out = launch(&args);
    let left = leftovers(&id);
    assert!(
        left.is_empty(),
        "shared memory left behind by run {id}: {left:?}"
    );
    // Every run replays through the tasks bit for bit (unless asked not to record).
    if !extra.contains(&"--no-record") {
        assert_replays_identical(dir);
    }
    (out, id)
}

fn assert_identical(a: &str, b: &str, what: &str) {
    if let Some((line, x, y)) = first_difference(a, b) {
        panic!("{what}: first difference at line {line}:\n  {x}\n  {y}");
    }
}

fn samples_lost(r: &serde_json::Value) -> u64 {
    r["samples"]["lost"]
        .as_u64()
        .unwrap_or_else(|| panic!("samples.lost missing in {r}"))
}

#[test]
fn lockstep_is_byte_identical_to_simulate() {
    let sim = tempfile::tempdir().unwrap();
    let dist = tempfile::tempdir().unwrap();
    let expected = simulate("paper-disturbance-integral", None, sim.path());
    let (out, _) = run(
        "paper-disturbance-integral",
        "lockstep",
        None,
        dist.path(),
        &[],
    );
    assert_exit(&out, 0, "lockstep run");
    assert_identical(&trajectory(dist.path()), &expected, "lockstep vs simulate");
    let r = report(dist.path());
    assert_eq!(r["mode"], "lockstep");
    assert_eq!(r["status"], "ok");
    assert_eq!(r["ticks_recorded"], 60_000);
    assert_eq!(samples_lost(&r), 0);
    // The paper's actuators are unlimited, and say so; the torque figures are simulate's.
    let simulated = report(sim.path());
    assert_eq!(r["actuators"], "unlimited", "{r:#}");
    for key in ["torque_limit_n_m", "torque_rate_limit_n_m_s"] {
        assert_eq!(r[key], serde_json::json!([null, null]), "{key}: {r:#}");
    }
    for key in ["max_torque_n_m", "max_torque_rate_n_m_s"] {
        let rates = r[key].as_array().unwrap_or_else(|| panic!("{key}: {r:#}"));
        assert!(rates.len() == 2 && rates.iter().all(|v| v.as_f64().unwrap() > 0.0));
        assert_eq!(r[key], simulated[key], "{key}");
    }
}

/// The 7-joint Panda through the four processes: lockstep gives simulate's bytes (both run
/// the loop's tasks), every torque within its actuator's limit and every step within rate x h.
#[test]
fn the_panda_in_lockstep_is_byte_identical_to_simulate_within_its_limits() {
    let sim = tempfile::tempdir().unwrap();
    let dist = tempfile::tempdir().unwrap();
    let expected = simulate("panda-tracking", Some("1.5"), sim.path());
    let (out, _) = run("panda-tracking", "lockstep", Some("1.5"), dist.path(), &[]);
    assert_exit(&out, 0, "lockstep run of the Panda");
    assert_identical(&trajectory(dist.path()), &expected, "lockstep vs simulate");
    assert!(expected.lines().next().unwrap().ends_with(",eta7"));
    let r = report(dist.path());
    assert_eq!(
        (&r["mode"], &r["status"]),
        (&"lockstep".into(), &"ok".into())
    );
    assert_eq!(r["ticks_recorded"], 15_000);
    assert_eq!(samples_lost(&r), 0);
    assert_eq!(r["actuators"], "limited", "{r:#}");
    let figures = |key: &str| -> Vec<f64> {
        r[key]
            .as_array()
            .unwrap_or_else(|| panic!("{key}: {r:#}"))
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let (limit, rate) = (
        figures("torque_limit_n_m"),
        figures("torque_rate_limit_n_m_s"),
    );
    let (u, du) = (figures("max_torque_n_m"), figures("max_torque_rate_n_m_s"));
    assert_eq!(limit.len(), 7);
    for i in 0..7 {
        assert!(
            u[i] <= limit[i] && du[i] <= rate[i] * (1.0 + 1e-9),
            "joint {i}: {r:#}"
        );
    }
    assert_eq!(r["max_torque_n_m"], report(sim.path())["max_torque_n_m"]);
}

/// The monitor draws an arm's run figures as `launch simulate` does: the Panda in lockstep
/// writes the four, a row of 300 px panels per joint under the title, beside `latency.png`.
#[test]
fn the_panda_in_lockstep_writes_its_run_figures() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("fig");
    let out = launch(&[
        "run",
        "--scenario",
        "panda-tracking",
        "--mode",
        "lockstep",
        "--duration",
        "0.5",
        "--no-record",
        "--run-id",
        &id,
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    // 0.5 s is before the bounds window: nothing checked, exit 4 (unchecked).
    assert_exit(&out, 4, "lockstep run of the Panda with figures");
    assert!(leftovers(&id).is_empty(), "shared memory left by {id}");
    for png in [
        "angles.png",
        "torques.png",
        "observer_errors.png",
        "eta.png",
        "latency.png",
    ] {
        let b = std::fs::read(dir.path().join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert!(b.len() > 24 && b[..8] == *b"\x89PNG\r\n\x1a\n", "{png}");
        let height = u32::from_be_bytes(b[20..24].try_into().unwrap());
        if png != "latency.png" {
            assert_eq!(height, 50 + 7 * 300, "{png}");
        }
    }
}

/// A user's arm scenario file (the shipped point-to-point move under another name, its URDF
/// beside it) run by the four processes with `--urdf`: the same bytes as simulate, and the
/// record replays identical after both files are gone (the record keeps the file with the
/// URDF in it).
#[test]
fn a_users_arm_file_runs_in_lockstep_and_replays_after_its_files_are_gone() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let files = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(repo.join("models/panda-point-to-point.toml")).unwrap();
    let text = text.replacen("name = \"panda-point-to-point\"", "name = \"my-arm\"", 1);
    let (scenario, urdf) = (
        files.path().join("my-arm.toml"),
        files.path().join("arm.urdf"),
    );
    std::fs::write(&scenario, text).unwrap();
    std::fs::copy(repo.join("models/panda.urdf"), &urdf).unwrap();
    let (scenario, urdf) = (scenario.to_str().unwrap(), urdf.to_str().unwrap());
    let sim = tempfile::tempdir().unwrap();
    let dist = tempfile::tempdir().unwrap();
    let out = launch(&[
        "simulate",
        "--scenario",
        scenario,
        "--urdf",
        urdf,
        "--duration",
        "1.2",
        "--no-plots",
        "--out",
        sim.path().to_str().unwrap(),
    ]);
    assert_exit(&out, 0, "simulate of the user's arm");
    let (out, _) = run(
        scenario,
        "lockstep",
        Some("1.2"),
        dist.path(),
        &["--urdf", urdf],
    );
    assert_exit(&out, 0, "lockstep run of the user's arm");
    let expected = trajectory(sim.path());
    assert_identical(&trajectory(dist.path()), &expected, "lockstep vs simulate");
    let r = report(dist.path());
    assert_eq!(
        (&r["scenario"], &r["joints"].as_array().map(Vec::len)),
        (&"my-arm".into(), &Some(7)),
        "{r:#}"
    );
    drop(files);
    assert_replays_identical(dist.path());
}

/// A realtime run of 2 s of `paper-disturbance-integral` with `extra` placement arguments
/// against the simulation: every tick recorded, no sample lost, the trajectory the
/// simulation's bit for bit up to the first deadline miss (all of it with none). Returns the
/// run's stderr (the processes' logs) and its directory.
fn realtime_against_simulate(extra: &[&str]) -> (String, tempfile::TempDir) {
    let sim = tempfile::tempdir().unwrap();
    let dist = tempfile::tempdir().unwrap();
    let expected = simulate("paper-disturbance-integral", Some("2"), sim.path());
    let (out, _) = run(
        "paper-disturbance-integral",
        "realtime",
        Some("2"),
        dist.path(),
        extra,
    );
    let r = report(dist.path());
    assert!(out.status.code().is_some_and(|c| c <= 1), "{out:?}");
    assert_eq!(r["ticks_recorded"], 20_000);
    assert_eq!(samples_lost(&r), 0);
    let got = trajectory(dist.path());
    let misses = r["timing"]["deadline_misses"]
        .as_u64()
        .expect("timing.deadline_misses");
    if misses == 0 {
        assert_identical(&got, &expected, "realtime without a miss vs simulate");
    } else {
        // With misses the report says which ticks; up to the first one the runs agree.
        let ticks: Vec<u64> = r["timing"]["deadline_miss_ticks"]
            .as_array()
            .expect("timing.deadline_miss_ticks")
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(ticks.len() as u64, misses.min(1000), "{r}");
        let first = ticks[0] as usize;
        let (line, _, _) =
            first_difference(&got, &expected).expect("a missed tick changes the run");
        // Line 0 is the header; the row of tick k is line k + 1. A miss at tick k holds
        // torque k - 1 over [t_k, t_k+1), which shows in row k (u_k) first.
        assert!(
            line > first,
            "first difference at line {line} before the first miss {first}"
        );
        eprintln!(
            "{misses} deadline misses (first at tick {first}): trajectory identical up to it"
        );
    }
    (String::from_utf8_lossy(&out.stderr).into_owned(), dist)
}

#[test]
fn realtime_matches_simulate_unless_a_deadline_was_missed() {
    realtime_against_simulate(&[]);
}

/// `clock-one-cpu-handoff`: the plant, once it has published the measurement, drops below
/// the observer and the controller on its CPU and polls for the command; the chain runs every
/// tick, in order, with the simulation's arithmetic, and no priority change is refused.
#[test]
fn the_handoff_design_runs_the_chain_and_matches_simulate_up_to_a_miss() {
    let (log, dir) = realtime_against_simulate(&["--design", "clock-one-cpu-handoff"]);
    assert!(
        log.contains("at SCHED_FIFO 77 (handing the CPU to the stages above it)"),
        "the plant did not hand its CPU off:\n{log}"
    );
    assert!(
        log.contains("hand-off priority changes refused 0;"),
        "the OS refused priority changes of the hand-off:\n{log}"
    );
    let used = std::fs::read_to_string(dir.path().join("placement.toml")).unwrap();
    assert!(
        used.contains("clock-one-cpu-handoff, a design of `launch bench`'s matrix (--design)")
            && used.contains("wait_priority = 77"),
        "{used}"
    );
    // The chain answers in time on most ticks: a stall of the host misses ticks by the
    // thousand (100 per 10 ms), not half the run.
    let r = report(dir.path());
    let misses = r["timing"]["deadline_misses"].as_u64().unwrap();
    assert!(
        misses < 10_000,
        "{misses} of 20,000 ticks missed: {}",
        r["timing"]
    );
}

#[test]
fn an_unknown_design_is_refused_with_the_names_of_the_known_ones() {
    let out = launch(&[
        "run",
        "--design",
        "clock-two-cpu-nonsense",
        "--duration",
        "0.1",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--design \"clock-two-cpu-nonsense\"")
            && stderr.contains("clock-one-cpu-handoff")
            && stderr.contains("clock-split-spin"),
        "{stderr}"
    );
}

#[test]
fn a_ten_second_realtime_run_completes_every_tick() {
    let dist = tempfile::tempdir().unwrap();
    let (out, _) = run(
        "paper-disturbance-integral",
        "realtime",
        Some("10"),
        dist.path(),
        &[],
    );
    assert!(out.status.code().is_some_and(|c| c <= 1), "{out:?}");
    let r = report(dist.path());
    assert_eq!(r["ticks"], 100_000);
    assert_eq!(r["ticks_recorded"], 100_000);
    assert_eq!(samples_lost(&r), 0, "{}", r["samples"]);
    let lat = &r["timing"]["loop_latency_us"];
    for key in ["p50", "p90", "p99", "p99_9", "p99_99", "max"] {
        let v = lat[key]
            .as_f64()
            .unwrap_or_else(|| panic!("loop_latency_us.{key} in {lat}"));
        assert!(v > 0.0, "loop_latency_us.{key} = {v}");
    }
    assert_eq!(lat["count"], 100_000);
    assert!(
        lat["p50"].as_f64() <= lat["p99"].as_f64() && lat["p99"].as_f64() <= lat["max"].as_f64()
    );
    for h in [
        "wake_lateness_us",
        "observer_compute_us",
        "plant_integration_us",
    ] {
        assert_eq!(r["timing"][h]["count"], 100_000, "{h}");
    }
    // The controller computes a torque for every tick but those it rejected (a stale
    // estimate) or was not asked for (a skipped tick): their commands carry no compute time.
    // (A rejection that also came late counts as a miss.)
    let holds = &r["timing"]["hold_reasons"];
    let not_computed =
        holds["rejected"].as_u64().unwrap() + r["timing"]["deadline_misses"].as_u64().unwrap();
    let computed = r["timing"]["controller_compute_us"]["count"]
        .as_u64()
        .unwrap();
    assert!(
        computed <= 100_000 && computed + not_computed >= 100_000,
        "controller compute count {computed}, rejected or skipped {not_computed}: {holds}"
    );
    for f in [
        "loop_latency.hgrm",
        "hop_measurement_observer.hgrm",
        "hop_estimate_controller.hgrm",
        "hop_command_plant.hgrm",
        "wake_lateness.hgrm",
    ] {
        assert!(dist.path().join(f).exists(), "{f} missing");
    }
}

#[test]
fn a_diverging_controller_is_flagged_and_never_integrated() {
    let dist = tempfile::tempdir().unwrap();
    let (out, _) = run(
        "paper-disturbance-lyapunov",
        "lockstep",
        None,
        dist.path(),
        &[],
    );
    assert_exit(&out, 1, "lyapunov run");
    let r = report(dist.path());
    let status = r["status"].as_str().unwrap();
    assert!(
        status == "diverged" || status == "bounds_violated",
        "{status}"
    );
    // Whatever the controller sent, the plant integrated only finite torques within the limit.
    let csv = trajectory(dist.path());
    for line in csv.lines().skip(1) {
        let vals: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        for u in &vals[13..15] {
            assert!(
                u.is_finite() && u.abs() <= 1e8,
                "applied torque {u} in {line}"
            );
        }
        for q in &vals[1..5] {
            assert!(q.is_finite(), "non-finite state in {line}");
        }
    }
}

#[test]
fn two_runs_at_once_do_not_cross_talk() {
    require_loop_binaries();
    let scenarios = ["paper-nominal", "paper-mismatch-integral"];
    let dirs: Vec<_> = scenarios
        .iter()
        .map(|_| tempfile::tempdir().unwrap())
        .collect();
    let ids: Vec<_> = scenarios.iter().map(|_| run_id("pair")).collect();
    // Both at once, from two threads.
    let handles: Vec<_> = scenarios
        .iter()
        .zip(&dirs)
        .zip(&ids)
        .map(|((s, d), id)| {
            let (s, d, id) = (s.to_string(), d.path().to_path_buf(), id.clone());
            std::thread::spawn(move || {
                launch_command(&[
                    "run",
                    "--scenario",
                    &s,
                    "--mode",
                    "lockstep",
                    "--duration",
                    "1",
                    "--no-rt",
                    "--no-plots",
                ])
                .args(["--run-id", &id, "--out", d.to_str().unwrap()])
                .output()
                .unwrap()
            })
        })
        .collect();
    for (((h, s), d), id) in handles.into_iter().zip(scenarios).zip(&dirs).zip(&ids) {
        let out = h.join().unwrap();
        assert_exit(&out, 0, s);
        let sim = tempfile::tempdir().unwrap();
        let expected = simulate(s, Some("1"), sim.path());
        assert_identical(&trajectory(d.path()), &expected, s);
        assert!(leftovers(id).is_empty(), "{id} left shared memory");
    }
}

#[test]
fn ctrl_c_ends_the_run_with_a_report_and_no_leftovers() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("int");
    // The fault tests' bounds, which no host's stalls break: what is tested is the stop.
    let scenario = system_tests::fault_scenario();
    let mut child = launch_command(&[
        "run",
        "--no-plots",
        "--scenario",
        &scenario,
        "--run-id",
        &id,
        "--out",
        dir.path().to_str().unwrap(),
    ])
    .spawn()
    .unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    // SAFETY: signalling our own child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "launch did not stop on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    // Stopped on request: what ran is judged, the ticks that never ran are unchecked (4).
    let r = report(dir.path());
    assert_eq!(status.code(), Some(4), "{status}: status {}", r["status"]);
    assert_eq!(r["status"], "incomplete", "{}", r["run"]);
    let ticks = r["ticks_recorded"].as_u64().unwrap();
    assert!(ticks > 0 && ticks < 60_000, "recorded {ticks}");
    assert_eq!(samples_lost(&r), 0, "{}", r["samples"]);
    assert!(leftovers(&id).is_empty(), "shared memory left behind");
    // The record ends with the run: replayed to the last tick the plant completed.
    assert_replays_identical(dir.path());
}

#[test]
fn a_record_is_refused_when_corrupted_or_of_another_abi_and_a_changed_gain_is_compared() {
    use nmpc_msgs::record::{Entry, RecordReader, RecordWriter, RECORD_FILE};
    let dir = tempfile::tempdir().unwrap();
    let (out, _) = run(
        "paper-disturbance-integral",
        "lockstep",
        Some("1"),
        dir.path(),
        &[],
    );
    assert_exit(&out, 0, "lockstep run");
    let record = dir.path().join(RECORD_FILE);
    let bytes = std::fs::read(&record).unwrap();

    // One byte changed in the middle: refused, naming the byte and the corruption.
    let bad = tempfile::tempdir().unwrap();
    let mut corrupted = bytes.clone();
    let at = corrupted.len() / 2;
    corrupted[at] ^= 0x40;
    std::fs::write(bad.path().join(RECORD_FILE), &corrupted).unwrap();
    let out = launch(&["replay", bad.path().to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("corrupted") && stderr.contains("byte "),
        "{stderr}"
    );

    // The same record declared of the next ABI version: refused, naming both versions.
    let mut header = match RecordReader::new(&bytes[..]).next() {
        Some(Ok(Entry::Segment(h))) => h,
        other => panic!("no segment header: {other:?}"),
    };
    header.abi_version += 1;
    let (other_abi, _, _) = RecordWriter::begin(Vec::new(), &header)
        .unwrap()
        .end(0)
        .unwrap();
    std::fs::write(bad.path().join(RECORD_FILE), other_abi).unwrap();
    let out = launch(&["replay", bad.path().to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains(&format!("ABI version {}", header.abi_version))
            && stderr.contains(&format!("version {}", nmpc_msgs::ABI_VERSION)),
        "{stderr}"
    );

    // What if the NMPC horizon had been 1.2 ms: the replay says where the change first
    // shows (the first command), the what-if writes its run and the comparison.
    let changed = dir.path().join("longer-horizon.toml");
    let text = header
        .scenario_toml
        .replace("horizon_s = 0.001", "horizon_s = 0.0012");
    assert_ne!(
        text, header.scenario_toml,
        "the recorded scenario names its horizon"
    );
    std::fs::write(&changed, text).unwrap();
    let whatif = dir.path().join("whatif");
    let out = launch(&[
        "replay",
        dir.path().to_str().unwrap(),
        "--scenario",
        changed.to_str().unwrap(),
        "--out",
        whatif.to_str().unwrap(),
        "--no-plots",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("differs at tick 0: command.u["), "{stdout}");
    let cmp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whatif.join("comparison.json")).unwrap())
            .unwrap();
    assert_eq!(cmp["replay_first_difference"]["tick"], 0, "{cmp:#}");
    assert_eq!(cmp["trajectory_first_difference_tick"], 0, "{cmp:#}");
    assert!(cmp["what_if"]["status"].is_string(), "{cmp:#}");
    assert!(
        cmp["what_if"]["safe_state_ticks"].is_u64() && cmp["original_safe_state_ticks"].is_u64(),
        "{cmp:#}"
    );
    assert!(whatif.join("trajectory.csv").exists() && whatif.join("report.json").exists());
    // The original still replays identical, and its JSON says so.
    assert_replays_identical(dir.path());
    let (v, _) = replay(dir.path());
    assert_eq!(v["compared"]["truth"], 10_000, "{v:#}");
}

#[test]
fn the_first_run_on_an_unmeasured_host_calibrates_and_saves_and_the_next_reads_it() {
    // As a fresh machine: no saved placement, the calibration allowed.
    require_loop_binaries();
    let state = tempfile::tempdir().unwrap();
    let saved = state.path().join("placement.toml");
    let start = |tag: &str, dir: &Path| {
        let id = run_id(tag);
        let out = launch_command(&[
            "run",
            "--duration",
            "1",
            "--no-plots",
            "--no-record",
            "--run-id",
            &id,
            "--out",
            dir.to_str().unwrap(),
        ])
        .env("NMPC_STATE_DIR", state.path())
        .env_remove("NMPC_NO_CALIBRATION")
        .output()
        .expect("running launch");
        assert!(leftovers(&id).is_empty(), "shared memory left by {id}");
        out
    };
    let first = tempfile::tempdir().unwrap();
    let out = start("cal1", first.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    // Its run, whatever its verdict on this host, ran with the calibrated choice.
    assert!(
        out.status.code().is_some_and(|c| c <= 1),
        "first run: {out:?}"
    );
    assert!(
        stderr.contains("calibrating: this host has no measured placement"),
        "{stderr}"
    );
    // The calibration's runs print nothing on stdout: one status line, the run's.
    let statuses = stdout.lines().filter(|l| l.starts_with("status ")).count();
    assert_eq!(statuses, 1, "{stdout}");
    let text = std::fs::read_to_string(&saved).expect("the calibration saved its choice");
    let file: toml::Value = toml::from_str(&text).expect("the saved placement is TOML");
    let m = &file["measured"];
    assert_eq!(m["by"].as_str(), Some("calibration"), "{text}");
    let cands = m["candidates"].as_array().expect("its candidates");
    assert_eq!(cands.len(), 2, "{text}");
    let design = m["design"].as_str().unwrap().to_string();
    assert!(cands
        .iter()
        .any(|c| c["design"].as_str() == Some(design.as_str())));
    for c in cands {
        let misses = c["misses_per_million"].as_float().unwrap();
        let steal = c["steal_per_million"].as_float().unwrap();
        assert!((0.0..=1e6).contains(&misses) && steal >= 0.0, "{text}");
    }
    let used = std::fs::read_to_string(first.path().join("placement.toml")).unwrap();
    assert!(
        used.contains(&format!("{design}, calibrated on this host")),
        "{used}"
    );
    assert!(
        stdout.contains(&format!("placement {design}, calibrated on this host")),
        "{stdout}"
    );
    // The next run reads it and does not calibrate again.
    let second = tempfile::tempdir().unwrap();
    let out = start("cal2", second.path());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.code().is_some_and(|c| c <= 1),
        "second run: {out:?}"
    );
    assert!(!stderr.contains("calibrating"), "{stderr}");
    let used = std::fs::read_to_string(second.path().join("placement.toml")).unwrap();
    assert!(
        used.contains(&format!("{design}, calibrated on this host")),
        "{used}"
    );
    assert_eq!(
        std::fs::read_to_string(&saved).unwrap(),
        text,
        "the saved file is unchanged"
    );
    // --no-calibrate on an unmeasured host: the built-in default, nothing saved.
    let bare = tempfile::tempdir().unwrap();
    let out = launch_command(&[
        "run",
        "--no-calibrate",
        "--duration",
        "0.5",
        "--no-plots",
        "--no-record",
        "--out",
        bare.path().to_str().unwrap(),
    ])
    .env("NMPC_STATE_DIR", bare.path().join("state"))
    .env_remove("NMPC_NO_CALIBRATION")
    .output()
    .unwrap();
    assert!(out.status.code().is_some_and(|c| c <= 4), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("the built-in default"));
    assert!(!bare.path().join("state").exists());
}
