//! `launch simulate --scenario panda-tracking` and `panda-point-to-point` (issue 24 item 7,
//! in simulation: the loop's tasks in one process): the 7-joint Panda with its actuators
//! ends ok, every torque within its limit and every torque step within rate x h
//! (report.json), the same bytes on every run; a lockstep record of the Panda replayed as a
//! what-if with its own scenario gives its trajectory again, with a changed gain says where
//! it differs, and with the two-link arm is refused with exit 2. A user's arm scenario file runs the same arm
//! (its URDF beside it or given with `--urdf`), and bad ones exit 2 naming the key; the
//! limited twin of the paper's default keeps every torque within its limits.

use std::path::Path;
use std::process::{Command, Output};

fn launch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_launch"))
        .args(args)
        .output()
        .expect("launch runs")
}

fn simulate(scenario: &str, duration: &str, out: &Path) -> (Output, serde_json::Value) {
    simulate_with(&["--scenario", scenario], duration, out)
}

fn simulate_with(args: &[&str], duration: &str, out: &Path) -> (Output, serde_json::Value) {
    let mut all = vec!["simulate", "--no-plots", "--duration", duration, "--out"];
    all.push(out.to_str().unwrap());
    all.extend_from_slice(args);
    let o = launch(&all);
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
fn bad_arm_arguments_are_refused_with_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    let (o, _) = simulate("panda-tracking", "0", &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("--duration"), "{err}");
}

/// `launch run --mode lockstep` of `scenario` for `duration` s into `out` (the built-in
/// placement, no calibration, as the system tests run it); its output. Lockstep keeps no
/// deadline (normal scheduling), so no real-time privilege or lock is needed.
fn lockstep_record(scenario: &str, duration: &str, out: &Path) -> Output {
    let id = format!("twhatif{}", std::process::id());
    let o = Command::new(env!("CARGO_BIN_EXE_launch"))
        .args(["run", "--scenario", scenario, "--mode", "lockstep"])
        .args([
            "--duration",
            duration,
            "--no-plots",
            "--run-id",
            &id,
            "--out",
        ])
        .arg(out)
        .env("NMPC_STATE_DIR", out.with_file_name("no-placement"))
        .env("NMPC_NO_CALIBRATION", "1")
        .output()
        .expect("launch runs");
    let id = nmpc_msgs::RunId::new(&id).unwrap();
    let left = nmpc_msgs::run_files(&id).unwrap();
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
    o
}

fn what_if(record: &Path, scenario: &str, out: &Path) -> (Output, serde_json::Value) {
    let o = launch(&[
        "replay",
        record.to_str().unwrap(),
        "--scenario",
        scenario,
        "--out",
        out.to_str().unwrap(),
        "--no-plots",
    ]);
    let text = std::fs::read_to_string(out.join("comparison.json")).unwrap_or_default();
    (
        o,
        serde_json::from_str(&text).unwrap_or(serde_json::Value::Null),
    )
}

/// A what-if of an arm's record (`launch replay DIR --scenario`): the record's own scenario
/// under its own timing gives its trajectory again, bit for bit (lockstep applied every
/// command); a changed gain runs and says where it differs; the paper's two-link arm is
/// refused with exit 2, naming both joint counts. (In the `realtime` test group: it starts
/// the four processes.)
#[test]
fn a_lockstep_record_of_the_panda_replays_as_a_what_if_of_its_arm() {
    let dir = tempfile::tempdir().unwrap();
    let (d, record) = (dir.path(), dir.path().join("run"));
    let o = lockstep_record("panda-tracking", "0.3", &record);
    // 0.3 s is before the bounds window: nothing checked, exit 4 (unchecked).
    assert_eq!(
        o.status.code(),
        Some(4),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let recorded = std::fs::read(record.join("trajectory.csv")).unwrap();

    // (a) Its own scenario: the recorded trajectory, bit for bit.
    let (o, cmp) = what_if(&record, "panda-tracking", &d.join("same"));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("replay identical: 3000 ticks"), "{stdout}");
    assert!(stdout.contains("equals the recorded one"), "{stdout}");
    assert_eq!(cmp["commands_not_applied"], 0, "{cmp:#}");
    assert_eq!(
        cmp["trajectory_first_difference_tick"],
        serde_json::Value::Null
    );
    assert!(cmp["recomputed"]
        .as_str()
        .unwrap()
        .contains("run_chain_fates"));
    let again = std::fs::read(d.join("same").join("trajectory.csv")).unwrap();
    assert!(
        again == recorded,
        "the what-if's trajectory is not the record's"
    );
    // With its figures: the arm's four, a row of 300 px panels per joint.
    let figs = d.join("figures");
    let o = launch(&[
        "replay",
        record.to_str().unwrap(),
        "--scenario",
        "panda-tracking",
        "--out",
        figs.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for (name, w, h) in run_figures(&figs) {
        assert!(w >= 1440 && h == 50 + 7 * 300, "{name}: {w} x {h}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("same/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["mode"], "replay-what-if", "{report:#}");
    assert_eq!(
        report["joints"].as_array().map(Vec::len),
        Some(7),
        "{report:#}"
    );
    assert_eq!(report["comparison"], cmp);

    // (b) An arm file with a changed gain (the shipped file, its URDF beside it).
    std::fs::write(d.join("panda.urdf"), repo_file("models/panda.urdf")).unwrap();
    let shipped = repo_file("models/panda-tracking.toml");
    let changed = shipped.replacen("horizon_s = 0.02", "horizon_s = 0.03", 1);
    assert_ne!(changed, shipped);
    let file = d.join("longer-horizon.toml");
    std::fs::write(&file, changed).unwrap();
    let (o, cmp) = what_if(&record, file.to_str().unwrap(), &d.join("changed"));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("replay with the changed scenario differs at tick 0: command."),
        "{stdout}"
    );
    let k = cmp["trajectory_first_difference_tick"].as_u64();
    assert!(k.is_some_and(|k| k < 3000), "{cmp:#}");
    assert!(
        stdout.contains(&format!(
            "first differs from the recorded one at tick {}",
            k.unwrap()
        )),
        "{stdout}"
    );
    assert_eq!(cmp["replay_first_difference"]["tick"], 0, "{cmp:#}");
    assert!(
        cmp["what_if"]["status"].is_string() && cmp["original"]["status"].is_string(),
        "{cmp:#}"
    );
    let csv = std::fs::read_to_string(d.join("changed").join("trajectory.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3001);
    assert!(csv.lines().next().unwrap().ends_with(",eta7"));

    // (c) The paper's two-link arm for the Panda's record: refused, naming both.
    let (o, _) = what_if(&record, "paper-disturbance-integral", &d.join("two"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("paper-disturbance-integral")
            && err.contains("(paper-disturbance-integral, 2 joints)")
            && err.contains("the arm scenario panda-tracking (7 joints)"),
        "{err}"
    );
    assert!(
        !d.join("two").exists(),
        "a refused what-if wrote its directory"
    );
}

fn repo_file(name: &str) -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(name);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_users_arm_file_runs_the_same_arm_beside_its_urdf_or_with_urdf() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The shipped file as a user's, with its URDF beside it, and with it elsewhere.
    std::fs::write(d.join("panda.urdf"), repo_file("models/panda.urdf")).unwrap();
    std::fs::write(d.join("mine.toml"), repo_file("models/panda-tracking.toml")).unwrap();
    let other = d.join("elsewhere");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("arm.urdf"), repo_file("models/panda.urdf")).unwrap();
    let mine = d.join("mine.toml");
    let mine = mine.to_str().unwrap();
    let urdf = other.join("arm.urdf");
    let runs = [
        vec!["--scenario", "panda-tracking"],
        vec!["--scenario", mine],
        vec!["--scenario", mine, "--urdf", urdf.to_str().unwrap()],
    ];
    let mut trajectories = Vec::new();
    for (i, args) in runs.iter().enumerate() {
        let out = d.join(format!("out{i}"));
        let (o, r) = simulate_with(args, "1.2", &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {err}\n{r:#}");
        assert_eq!(r["joints"].as_array().map(Vec::len), Some(7), "{r:#}");
        trajectories.push(std::fs::read(out.join("trajectory.csv")).unwrap());
    }
    assert!(
        trajectories[0] == trajectories[1],
        "the user's file ran another arm"
    );
    assert!(trajectories[0] == trajectories[2], "--urdf ran another arm");
    // --urdf with a two-link scenario is refused, naming both.
    let (o, _) = simulate_with(&["--urdf", urdf.to_str().unwrap()], "1", &d.join("x"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--urdf") && err.contains("paper-disturbance-integral"),
        "{err}"
    );
}

#[test]
fn a_bad_arm_file_exits_2_naming_the_file_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("panda.urdf"), repo_file("models/panda.urdf")).unwrap();
    let shipped = repo_file("models/panda-tracking.toml");
    let cases = [
        (
            "amplitude_rad = [0.3, 0.2, 0.3, 0.3, 0.4, 0.3, 0.5]",
            "amplitude_rad = [0.3, 0.2]",
            "reference.amplitude_rad",
        ),
        (
            "horizon_s = 0.02",
            "horizon_s = 0.0",
            "controller.horizon_s = 0.0",
        ),
        (
            "link = \"panda_hand\"",
            "link = \"no_hand\"",
            "payload.link = \"no_hand\"",
        ),
        (
            "pole_per_s = 200.0",
            "pole_per_s = 200.0\nspeed = 1",
            "speed",
        ),
        (
            "urdf = \"panda.urdf\"",
            "urdf = \"missing.urdf\"",
            "missing.urdf",
        ),
    ];
    for (from, to, named) in cases {
        assert!(shipped.contains(from), "{from}");
        let file = d.join("bad.toml");
        std::fs::write(&file, shipped.replacen(from, to, 1)).unwrap();
        let (o, _) = simulate(file.to_str().unwrap(), "1", &d.join("out"));
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{to}: {err}");
        assert!(
            err.contains("bad.toml") || err.contains("missing.urdf"),
            "{to}: {err}"
        );
        assert!(err.contains(named), "{to}: wants {named:?} in {err}");
        assert!(!d.join("out").join("report.json").exists());
    }
}

#[test]
fn the_limited_twin_of_the_default_keeps_its_torques_within_limits_from_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let (o, r) = simulate("paper-integral-limited", "1", dir.path());
    let err = String::from_utf8_lossy(&o.stderr);
    // The paper's gains with these limits lose the reference (docs/arms.md): exit 1.
    assert_eq!(o.status.code(), Some(1), "{err}\n{r:#}");
    assert_eq!(r["status"], "bounds_violated", "{r:#}");
    assert_eq!(r["actuators"], "limited", "{r:#}");
    let (limit, rate) = (
        numbers(&r["torque_limit_n_m"]),
        numbers(&r["torque_rate_limit_n_m_s"]),
    );
    assert_eq!(limit, [250.0, 50.0]);
    assert_eq!(rate, [1e5, 1e5]);
    let (max_u, max_rate) = (
        numbers(&r["max_torque_n_m"]),
        numbers(&r["max_torque_rate_n_m_s"]),
    );
    for i in 0..2 {
        assert!(max_u[i] <= limit[i], "joint {i}: {r:#}");
        assert!(max_rate[i] <= rate[i] * (1.0 + 1e-9), "joint {i}: {r:#}");
    }
    // The first tick's torque is within the limits, where the unlimited default's is not.
    let csv = std::fs::read_to_string(dir.path().join("trajectory.csv")).unwrap();
    let first: Vec<f64> = csv
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let u1 = header.iter().position(|h| *h == "u1").unwrap();
    assert!(
        first[u1].abs() <= 250.0 && first[u1 + 1].abs() <= 50.0,
        "{:?}",
        &first[u1..u1 + 2]
    );
}

/// Soak and bench take `--urdf` as simulate and run do: the arm is built (or refused, exit 2
/// naming the file) before anything runs.
#[test]
fn soak_and_bench_take_urdf_and_refuse_a_missing_one_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("mine.toml"), repo_file("models/panda-tracking.toml")).unwrap();
    let mine = d.join("mine.toml");
    let missing = d.join("no-such-arm.urdf");
    for cmd in [
        vec!["soak", "--duration", "2s", "--interval", "1s"],
        vec!["bench", "--duration", "2s", "--rounds", "1"],
    ] {
        let mut args = cmd.clone();
        args.extend([
            "--scenario",
            mine.to_str().unwrap(),
            "--urdf",
            missing.to_str().unwrap(),
            "--out",
        ]);
        let out = d.join(format!("out-{}", cmd[0]));
        args.push(out.to_str().unwrap());
        let o = launch(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{cmd:?}: {err}");
        assert!(err.contains("no-such-arm.urdf"), "{cmd:?}: {err}");
        assert!(!out.exists(), "{cmd:?} made its output before refusing");
    }
}

/// The four run figures in `dir`, each checked to be a PNG: (name, width, height) from its
/// header.
fn run_figures(dir: &Path) -> Vec<(&'static str, u32, u32)> {
    [
        "angles.png",
        "torques.png",
        "observer_errors.png",
        "eta.png",
    ]
    .into_iter()
    .map(|name| {
        let path = dir.join(name);
        let b = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            b.len() > 24 && b[..8] == *b"\x89PNG\r\n\x1a\n" && b[12..16] == *b"IHDR",
            "{} is not a PNG",
            path.display()
        );
        let be = |x: &[u8]| u32::from_be_bytes(x.try_into().unwrap());
        (name, be(&b[16..20]), be(&b[20..24]))
    })
    .collect()
}

/// With its figures (no `--no-plots`): the Panda's four, a row of panels per joint (7 of
/// 300 px under the title; its observer's errors and eta^ with their twins after the first
/// 10 ms, which they dominate), and the paper's default its four as they were, a column per
/// joint.
#[test]
fn an_arm_simulation_draws_the_run_figures_and_the_default_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let panda = dir.path().join("panda");
    let p = panda.to_str().unwrap();
    let o = launch(&[
        "simulate",
        "--scenario",
        "panda-tracking",
        "--duration",
        "1",
        "--out",
        p,
    ]);
    // 1 s is the bounds window's start: nothing checked, exit 4 (unchecked).
    assert_eq!(
        o.status.code(),
        Some(4),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let h = 50 + 7 * 300;
    assert_eq!(
        run_figures(&panda),
        [
            ("angles.png", 1440, h),
            ("torques.png", 1440, h),
            ("observer_errors.png", 2880, h),
            ("eta.png", 1440, h),
        ]
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(panda.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["plot_stride_ticks"], 1, "{report:#}");

    let paper = dir.path().join("paper");
    let o = launch(&[
        "simulate",
        "--duration",
        "1",
        "--out",
        paper.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        run_figures(&paper),
        [
            ("angles.png", 1440, 1040),
            ("torques.png", 1440, 710),
            ("observer_errors.png", 1440, 1370),
            ("eta.png", 1440, 710),
        ]
    );
}
