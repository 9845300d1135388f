//! The outputs of the paper's scenarios, an arm from its URDF and a fault run, byte for byte
//! as the build before the house's redesign (f9848da) wrote them, wall times aside: each
//! case's `report.json` against `tests/golden/<case>/report.json` (its wall-clock figures,
//! `wall_time_s` and `ticks_per_second`, written as 0), and its `trajectory.csv` against the
//! row count and FNV-1a 64 fingerprint in `tests/golden/<case>/trajectory.txt`.
//!
//! `NMPC_GOLDEN_WRITE=1` writes the golden files from the binary `NMPC_GOLDEN_LAUNCH` (a
//! `launch` built at the baseline commit) instead of comparing: how they were made.

use std::path::{Path, PathBuf};
use std::process::Command;

use system_tests::bin;

/// Each case: its name and `launch simulate`'s arguments (`--out` and `--no-plots` added).
const CASES: [(&str, &[&str]); 7] = [
    (
        "paper-nominal",
        &["--scenario", "paper-nominal", "--duration", "2"],
    ),
    (
        "paper-disturbance-none",
        &["--scenario", "paper-disturbance-none", "--duration", "2"],
    ),
    (
        "paper-disturbance-integral",
        &["--scenario", "paper-disturbance-integral"],
    ),
    (
        "paper-disturbance-lyapunov",
        &[
            "--scenario",
            "paper-disturbance-lyapunov",
            "--duration",
            "1",
        ],
    ),
    (
        "paper-mismatch-integral",
        &["--scenario", "paper-mismatch-integral", "--duration", "2"],
    ),
    (
        "panda-tracking",
        &["--scenario", "panda-tracking", "--duration", "2"],
    ),
    ("faults-controller-kill", &["--faults", "controller-kill"]),
];

fn golden_dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(case)
}

/// FNV-1a, 64 bits: a fingerprint of a file too large to keep (not a security hash).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// `report.json` with the values of its wall-clock keys written as 0, every other byte kept.
fn without_wall_times(text: &str) -> String {
    text.lines()
        .map(|l| {
            let t = l.trim_start();
            if t.starts_with("\"wall_time_s\":") || t.starts_with("\"ticks_per_second\":") {
                let key = &l[..l.find(':').unwrap() + 1];
                let comma = if l.trim_end().ends_with(',') { "," } else { "" };
                format!("{key} 0{comma}")
            } else {
                l.to_owned()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Runs one case with `launch` into a fresh directory: (its exit code, report, trajectory
/// summary).
fn run_case(launch: &Path, args: &[&str]) -> (i32, String, String) {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(launch)
        .arg("simulate")
        .args(args)
        .args(["--no-plots", "--out"])
        .arg(dir.path())
        .env("NMPC_NO_CALIBRATION", "1")
        .output()
        .expect("running launch simulate");
    let report = std::fs::read_to_string(dir.path().join("report.json")).unwrap_or_else(|e| {
        panic!(
            "{args:?}: report.json: {e}; stderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    let csv = std::fs::read(dir.path().join("trajectory.csv")).unwrap();
    let rows = csv.iter().filter(|&&b| b == b'\n').count();
    let traj = format!("rows {rows}\nfnv1a64 {:016x}\n", fnv1a64(&csv));
    (
        out.status.code().unwrap_or(-1),
        without_wall_times(&report),
        traj,
    )
}

#[test]
fn outputs_are_byte_identical_to_the_baseline_wall_times_aside() {
    if std::env::var_os("NMPC_GOLDEN_WRITE").is_some() {
        let launch = std::env::var_os("NMPC_GOLDEN_LAUNCH").expect("NMPC_GOLDEN_LAUNCH");
        for (case, args) in CASES {
            let (code, report, traj) = run_case(Path::new(&launch), args);
            let dir = golden_dir(case);
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("report.json"), report).unwrap();
            std::fs::write(dir.join("trajectory.txt"), format!("exit {code}\n{traj}")).unwrap();
        }
        return;
    }
    let launch = bin("launch");
    for (case, args) in CASES {
        let (code, report, traj) = run_case(&launch, args);
        let dir = golden_dir(case);
        let want_report = std::fs::read_to_string(dir.join("report.json")).unwrap();
        let want_traj = std::fs::read_to_string(dir.join("trajectory.txt")).unwrap();
        assert_eq!(
            format!("exit {code}\n{traj}"),
            want_traj,
            "{case}: trajectory.csv"
        );
        if report != want_report {
            let first = report
                .lines()
                .zip(want_report.lines())
                .position(|(a, b)| a != b);
            panic!(
                "{case}: report.json differs from the baseline's (first at line {first:?}):\n{report}"
            );
        }
    }
}

#[test]
fn the_fingerprint_and_the_wall_times_rule() {
    // FNV-1a's published test vectors.
    assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    let text = "{\n  \"wall_time_s\": 1.25,\n  \"ticks\": 3,\n  \"ticks_per_second\": 9.5\n}";
    assert_eq!(
        without_wall_times(text),
        "{\n  \"wall_time_s\": 0,\n  \"ticks\": 3,\n  \"ticks_per_second\": 0\n}"
    );
}
