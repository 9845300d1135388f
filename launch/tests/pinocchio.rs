//! Our rigid-body dynamics held to Pinocchio's, which nobody here wrote, through the CLI a
//! user checks a model with: for each arm, `launch model FILE --json` gives the joint order,
//! `tools/pinocchio_oracle.py` (in the venv `.ci/run` makes) draws 1000 seeded random
//! states and computes Pinocchio's M, RNEA, gravity, C qd and ABA at them, and
//! `launch model FILE --eval STATES.csv --json` computes ours.
//!
//! The error of a quantity at a state is `max|ours - pinocchio| / max(max|pinocchio|, 1)`
//! (max norms over its entries: relative where it is larger than 1, absolute below), held
//! to 1e-10 at every state.
//!
//! Without the venv or one of its packages the test fails, naming what is missing and the
//! command that installs it: it never skips.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

const TOLERANCE: f64 = 1e-10;
const STATES: usize = 1000;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let py = root().join("target/oracle-venv/bin/python");
    assert!(
        py.exists(),
        "the Pinocchio oracle's venv is missing: no {} (made by `.ci/run`; alone: `.ci/oracle-venv`)",
        py.display()
    );
    py
}

fn run(cmd: &mut Command, what: &str) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    assert!(
        out.status.success(),
        "{what}: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The robots directory of example-robot-data, found from the installed package; fails
/// naming a missing package.
fn example_robot_data(py: &Path) -> PathBuf {
    let script = "import importlib.metadata as m\n\
        for p in ('pin', 'example-robot-data'):\n\
        \x20   try: m.version(p)\n\
        \x20   except m.PackageNotFoundError: raise SystemExit(f'package {p} is not installed')\n\
        import pinocchio\n\
        print(m.distribution('example-robot-data').locate_file('cmeel.prefix/share/example-robot-data/robots'))";
    let out = Command::new(py).args(["-c", script]).output().unwrap();
    assert!(
        out.status.success(),
        "the Pinocchio oracle's venv is incomplete: {} (install with `.ci/oracle-venv`, which `.ci/run` runs)",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
}

fn launch() -> Command {
    Command::new(env!("CARGO_BIN_EXE_launch"))
}

fn max_abs(v: &Value) -> f64 {
    match v {
        Value::Array(a) => a.iter().map(max_abs).fold(0.0, f64::max),
        Value::Number(n) => n.as_f64().unwrap().abs(),
        _ => panic!("not a number: {v}"),
    }
}

fn max_diff(a: &Value, b: &Value) -> f64 {
    match (a, b) {
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "sizes differ: {a} vs {b}");
            x.iter()
                .zip(y)
                .map(|(p, q)| max_diff(p, q))
                .fold(0.0, f64::max)
        }
        _ => (a.as_f64().unwrap() - b.as_f64().unwrap()).abs(),
    }
}

/// Compares one arm; returns the worst error of each quantity.
fn compare(py: &Path, name: &str, urdf: &Path, locks: &[&str], seed: u64) -> Vec<(String, f64)> {
    let dir = tempfile::tempdir().unwrap();
    let lock_args: Vec<String> = locks
        .iter()
        .flat_map(|l| ["--lock".into(), l.to_string()])
        .collect();
    let tree: Value = serde_json::from_str(&run(
        launch()
            .arg("model")
            .arg(urdf)
            .arg("--json")
            .args(&lock_args),
        &format!("{name}: launch model --json"),
    ))
    .unwrap();
    let joints: Vec<&str> = tree["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["name"].as_str().unwrap())
        .collect();
    let (states, expected) = (dir.path().join("states.csv"), dir.path().join("pin.jsonl"));
    run(
        Command::new(py)
            .arg(root().join("tools/pinocchio_oracle.py"))
            .arg("--urdf")
            .arg(urdf)
            .args(&lock_args)
            .args(["--joints", &joints.join(",")])
            .args(["--states", &STATES.to_string(), "--seed", &seed.to_string()])
            .arg("--states-out")
            .arg(&states)
            .arg("--expected-out")
            .arg(&expected),
        &format!("{name}: the Pinocchio oracle"),
    );
    let ours = run(
        launch()
            .arg("model")
            .arg(urdf)
            .args(&lock_args)
            .arg("--eval")
            .arg(&states)
            .arg("--json"),
        &format!("{name}: launch model --eval"),
    );
    let theirs = std::fs::read_to_string(&expected).unwrap();
    assert_eq!(ours.lines().count(), STATES, "{name}: rows of ours");
    assert_eq!(
        theirs.lines().count(),
        STATES,
        "{name}: rows of Pinocchio's"
    );
    let keys = ["M", "tau", "gravity", "coriolis", "qdd"];
    let mut worst = vec![0.0f64; keys.len()];
    for (row, (a, b)) in ours.lines().zip(theirs.lines()).enumerate() {
        let (a, b): (Value, Value) = (
            serde_json::from_str(a).unwrap(),
            serde_json::from_str(b).unwrap(),
        );
        for (k, key) in keys.iter().enumerate() {
            let err = max_diff(&a[key], &b[key]) / max_abs(&b[key]).max(1.0);
            assert!(
                err <= TOLERANCE,
                "{name}: {key} at state {} differs from Pinocchio's by {err:e} (> {TOLERANCE:e}):\n ours {}\n pin  {}",
                row + 1,
                a[key],
                b[key]
            );
            worst[k] = worst[k].max(err);
        }
    }
    keys.iter().map(|k| k.to_string()).zip(worst).collect()
}

#[test]
fn our_dynamics_match_pinocchios_on_every_arm() {
    let py = python();
    let erd = example_robot_data(&py);
    let models = root().join("models");
    let fingers = ["panda_finger_joint1=0.02", "panda_finger_joint2=0.02"];
    let arms: [(&str, PathBuf, &[&str]); 5] = [
        (
            "example-robot-data panda (mimic fingers locked)",
            erd.join("panda_description/urdf/panda.urdf"),
            &["panda_finger_joint1=0.0", "panda_finger_joint2=0.0"],
        ),
        (
            "example-robot-data ur5",
            erd.join("ur_description/urdf/ur5_robot.urdf"),
            &[],
        ),
        (
            "models/panda.urdf (fingers locked)",
            models.join("panda.urdf"),
            &fingers,
        ),
        (
            "models/panda.urdf (9 joints, prismatic fingers)",
            models.join("panda.urdf"),
            &[],
        ),
        ("models/two-link.urdf", models.join("two-link.urdf"), &[]),
    ];
    for (seed, (name, urdf, locks)) in arms.iter().enumerate() {
        assert!(urdf.exists(), "{name}: no file {}", urdf.display());
        let worst = compare(&py, name, urdf, locks, seed as u64 + 1);
        eprintln!("{name}: worst errors {worst:?}");
    }
}
