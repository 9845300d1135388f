//! `launch model` as a user runs it: the tree of the project's models as a table and as
//! JSON, every kind of bad URDF refused with exit 2 naming the link or joint, bad state rows
//! naming their line and value, a FIFO refused without blocking, a closed pipe ending
//! quietly.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn launch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_launch"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn model_file(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../models")
        .join(name)
        .display()
        .to_string()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A rod link.
fn link(name: &str, mass: &str, inertia: &str) -> String {
    format!(
        r#"<link name="{name}"><inertial><origin xyz="0.5 0 0"/><mass value="{mass}"/><inertia {inertia}/></inertial></link>"#
    )
}

const ROD: &str = r#"ixx="0.01" ixy="0" ixz="0" iyy="0.4" iyz="0" izz="0.4""#;

fn joint(name: &str, kind: &str, parent: &str, child: &str, extra: &str) -> String {
    format!(
        r#"<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/><origin xyz="1 0 0"/><axis xyz="0 -1 0"/>{extra}</joint>"#
    )
}

fn robot(parts: &[String]) -> String {
    format!("<robot name=\"fixture\">{}</robot>", parts.join("\n"))
}

/// A good two-joint arm, whose parts the bad ones change.
fn good() -> Vec<String> {
    vec![
        "<link name=\"base\"/>".into(),
        link("l1", "2", ROD),
        link("l2", "1", ROD),
        joint(
            "j1",
            "revolute",
            "base",
            "l1",
            r#"<limit lower="-1" upper="1" effort="10" velocity="2"/>"#,
        ),
        joint("j2", "continuous", "l1", "l2", ""),
    ]
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

/// The good arm with part `k` replaced.
fn with(k: usize, part: String) -> String {
    let mut p = good();
    p[k] = part;
    robot(&p)
}

/// A chain of 13 revolute joints, one more than the capacity.
fn thirteen() -> Vec<String> {
    let mut parts = vec!["<link name=\"l0\"/>".to_string()];
    for i in 1..=13 {
        parts.push(link(&format!("l{i}"), "1", ROD));
        parts.push(joint(
            &format!("j{i}"),
            "revolute",
            &format!("l{}", i - 1),
            &format!("l{i}"),
            "",
        ));
    }
    parts
}

/// Each kind of bad URDF: a name, the file's text, what the error must say.
fn bad_urdfs() -> Vec<(&'static str, String, &'static str)> {
    let mut two_parents = good();
    two_parents.push(joint("extra", "fixed", "l2", "l1", ""));
    let mut two_roots = good();
    two_roots.push(link("stray", "1", ROD));
    vec![
        (
            "floating",
            with(4, joint("j2", "floating", "l1", "l2", "")),
            "joint `j2`: type `floating` is not supported",
        ),
        (
            "planar",
            with(4, joint("j2", "planar", "l1", "l2", "")),
            "joint `j2`: type `planar` is not supported",
        ),
        (
            "mimic",
            with(
                4,
                joint("j2", "revolute", "l1", "l2", r#"<mimic joint="j1"/>"#),
            ),
            "joint `j2` mimics `j1`",
        ),
        (
            "loop",
            robot(&two_parents),
            "link `l1` has two parents: joints `j1` and `extra`",
        ),
        (
            "cycle",
            with(3, joint("j1", "fixed", "l2", "l1", "")),
            "closed loop: links `l1`, `l2` are not reachable from the root",
        ),
        (
            "roots",
            robot(&two_roots),
            "more than one root: links `base`, `stray`",
        ),
        (
            "no-inertial",
            with(2, "<link name=\"l2\"/>".into()),
            "link `l2`: no <inertial>",
        ),
        (
            "massless",
            with(2, link("l2", "-0.5", ROD)),
            "link `l2`: non-physical inertial: mass -0.5 kg <= 0",
        ),
        (
            "zero-mass",
            with(2, link("l2", "0", ROD)),
            "link `l2`: non-physical inertial: mass 0 kg <= 0",
        ),
        (
            "not-pd",
            with(
                1,
                link(
                    "l1",
                    "2",
                    r#"ixx="1" ixy="2" ixz="0" iyy="1" iyz="0" izz="1""#,
                ),
            ),
            "link `l1`: non-physical inertial: inertia tensor not positive definite",
        ),
        (
            "triangle",
            with(
                1,
                link(
                    "l1",
                    "2",
                    r#"ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.5""#,
                ),
            ),
            "link `l1`: non-physical inertial: triangle inequality broken",
        ),
        (
            "thirteen",
            robot(&thirteen()),
            "joint `j13` is moving joint 13: more than 12",
        ),
        (
            "not-xml",
            "<robot name=\"x\"><link name=\"a\"></robot>".into(),
            "not a readable URDF",
        ),
    ]
}

#[test]
fn every_bad_urdf_exits_2_naming_the_link_or_joint() {
    let dir = tempfile::tempdir().unwrap();
    for (name, text, expect) in bad_urdfs() {
        let path = write(dir.path(), &format!("{name}.urdf"), &text);
        for json in [false, true] {
            let args: Vec<&str> = ["model", path.as_str()]
                .into_iter()
                .chain(json.then_some("--json"))
                .collect();
            let out = launch(&args);
            assert_eq!(out.status.code(), Some(2), "{name}: {}", stderr(&out));
            let err = stderr(&out);
            assert!(err.contains(&path) && err.contains(expect), "{name}: {err}");
            assert!(
                out.stdout.is_empty(),
                "{name}: printed {:?}",
                String::from_utf8_lossy(&out.stdout)
            );
        }
    }
}

#[test]
fn twelve_joints_a_locked_mimic_and_bad_locks() {
    let dir = tempfile::tempdir().unwrap();
    // Twelve moving joints are the capacity: the thirteenth locked, the tree is built.
    let path = write(dir.path(), "twelve.urdf", &robot(&thirteen()));
    let out = launch(&["model", &path, "--lock", "j13=0", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let tree: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(tree["joints"].as_array().unwrap().len(), 12, "{tree}");
    assert_eq!(tree["joints"][11]["name"], "j12");
    // The good one, and a mimic joint once it is locked.
    let path = write(dir.path(), "good.urdf", &robot(&good()));
    assert_eq!(launch(&["model", &path]).status.code(), Some(0));
    let path = write(
        dir.path(),
        "mimic.urdf",
        &with(
            4,
            joint("j2", "revolute", "l1", "l2", r#"<mimic joint="j1"/>"#),
        ),
    );
    let out = launch(&["model", &path, "--lock", "j2=0.5"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let out = launch(&["model", &path, "--lock", "j9=0.5"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("locked joint `j9`: no joint of that name"),
        "{}",
        stderr(&out)
    );
    let out = launch(&["model", &path, "--lock", "j2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("expected NAME=VALUE"),
        "{}",
        stderr(&out)
    );
    let out = launch(&["model", "/nonexistent/arm.urdf"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("/nonexistent/arm.urdf: cannot read"));
}

#[test]
fn the_tree_is_printed_as_a_table_and_as_json_in_one_order() {
    let panda = model_file("panda.urdf");
    let lock = [
        "--lock",
        "panda_finger_joint1=0.04",
        "--lock",
        "panda_finger_joint2=0.04",
    ];
    let args: Vec<&str> = ["model", panda.as_str()].into_iter().chain(lock).collect();
    let out = launch(&args);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.starts_with("panda ("), "{text}");
    assert!(text.contains("7 moving joints on `panda_link0`"), "{text}");
    assert!(text.contains("locked: panda_finger_joint1 = 0.04, panda_finger_joint2 = 0.04"));
    let row4 = text
        .lines()
        .find(|l| l.trim_start().starts_with("4  panda_joint4"))
        .unwrap();
    for field in [
        "revolute",
        "panda_joint3",
        "(0, 0, 1)",
        "[-3.0718, -0.0698]",
        "2.175",
        "87",
        "3.5879",
    ] {
        assert!(row4.contains(field), "{field} in {row4}");
    }

    let args: Vec<&str> = args.into_iter().chain(["--json"]).collect();
    let out = launch(&args);
    assert_eq!(out.status.code(), Some(0));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let joints = v["joints"].as_array().unwrap();
    assert_eq!(joints.len(), 7);
    for (i, j) in joints.iter().enumerate() {
        assert_eq!(j["name"], format!("panda_joint{}", i + 1));
        assert_eq!(j["type"], "revolute");
        assert_eq!(j["index"], i);
    }
    assert_eq!(joints[0]["parent"], serde_json::Value::Null);
    assert_eq!(joints[6]["parent"], "panda_joint6");
    assert_eq!(joints[6]["limits"]["effort"], 12.0);
    assert_eq!(joints[6]["limits"]["velocity"], 2.61);
    assert_eq!(joints[3]["limits"]["upper"], -0.0698);
    assert_eq!(v["locked"][1]["name"], "panda_finger_joint2");
    assert_eq!(v["gravity_m_s2"], serde_json::json!([0.0, 0.0, -9.81]));

    let out = launch(&["model", &model_file("two-link.urdf"), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["joints"][1]["type"], "continuous");
    assert_eq!(v["joints"][1]["axis"], serde_json::json!([0.0, -1.0, 0.0]));
    assert_eq!(v["joints"][1]["mass_kg"], 5.0);
}

#[test]
fn eval_gives_the_dynamics_per_row_and_names_a_bad_line() {
    let dir = tempfile::tempdir().unwrap();
    let two = model_file("two-link.urdf");
    // At rest, q = (0, 0), qdd = 0: tau = g = ((10*0.5 + 5*1) * 9.81 + 5*0.5*9.81, 5*0.5*9.81).
    let states = write(
        dir.path(),
        "s.csv",
        "# q1,q2,qd1,qd2,qdd1,qdd2\n0,0,0,0,0,0\n\n0.3, -0.2, 1, 2, 0.5, -1\n",
    );
    let out = launch(&["model", &two, "--eval", &states, "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let rows: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 2);
    let tau = rows[0]["tau"].as_array().unwrap();
    assert!(
        (tau[0].as_f64().unwrap() - 12.5 * 9.81).abs() < 1e-12,
        "{tau:?}"
    );
    assert!(
        (tau[1].as_f64().unwrap() - 2.5 * 9.81).abs() < 1e-12,
        "{tau:?}"
    );
    assert_eq!(rows[0]["coriolis"], serde_json::json!([0.0, 0.0]));
    let qdd = rows[1]["qdd"].as_array().unwrap();
    assert!(
        (qdd[0].as_f64().unwrap() - 0.5).abs() < 1e-12
            && (qdd[1].as_f64().unwrap() + 1.0).abs() < 1e-12
    );
    assert_eq!(rows[1]["M"].as_array().unwrap().len(), 2);

    for (text, expect) in [
        (
            "0,0,0,0,0,0\n0,0,0,0,0\n",
            "s.csv:2: 5 values, expected 6 (q, qd, qdd of 2 joints)",
        ),
        (
            "# c\n0,0,0,x1,0,0\n",
            "s.csv:2: value 4 `x1` is not a finite number",
        ),
        (
            "0,0,0,0,0,NaN\n",
            "s.csv:1: value 6 `NaN` is not a finite number",
        ),
    ] {
        let states = write(dir.path(), "s.csv", text);
        let out = launch(&["model", &two, "--eval", &states, "--json"]);
        assert_eq!(out.status.code(), Some(2), "{text}");
        assert!(stderr(&out).contains(expect), "{}", stderr(&out));
        assert!(out.stdout.is_empty(), "a bad file prints no row");
    }
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    assert_eq!(
        unsafe { libc::mkfifo(c.as_ptr(), 0o600) },
        0,
        "mkfifo {}",
        path.display()
    );
}

/// Runs `launch` and fails if it has not ended within 10 s (it would block on the FIFO).
fn launch_bounded(args: &[&str]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_launch"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(10) {
            child.kill().unwrap();
            panic!("launch {args:?} blocked for 10 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn a_fifo_is_refused_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("arm.urdf");
    mkfifo(&fifo);
    let f = fifo.display().to_string();
    let out = launch_bounded(&["model", &f]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains(&format!("{f}: not a regular file (a FIFO): refused")),
        "{}",
        stderr(&out)
    );
    let out = launch_bounded(&[
        "model",
        &model_file("two-link.urdf"),
        "--eval",
        &f,
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("not a regular file (a FIFO)"),
        "{}",
        stderr(&out)
    );
    let out = launch_bounded(&["model", "/dev/null"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("a character device"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let row = "0.1,0.2,0.3,0.4,0.5,0.6,0.7,0,0,0,0,0,0,0,1,1,1,1,1,1,1\n";
    let states = write(dir.path(), "s.csv", &row.repeat(20_000));
    let mut child = Command::new(env!("CARGO_BIN_EXE_launch"))
        .args([
            "model",
            &model_file("panda.urdf"),
            "--lock",
            "panda_finger_joint1=0",
            "--lock",
            "panda_finger_joint2=0",
        ])
        .args(["--eval", &states, "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    assert!(first.starts_with("{\"M\":"), "{first}");
    // The reader is dropped here: the rest of the output goes into a closed pipe.
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert!(out.stderr.is_empty(), "{}", stderr(&out));
}
