//! Issue 10, items 3 to 5, as a user meets them: resource limits, honest outputs and exit
//! codes, and the small ones (closed pipes, /dev/full, bad arguments, runs that would do
//! other than asked).

use std::os::unix::fs::symlink;
use std::path::Path;
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use system_tests::{assert_exit, launch, launch_command, report, run_id};

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `launch args` with stdout on /dev/full (every write fails with ENOSPC).
fn launch_into_dev_full(args: &[&str]) -> Output {
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    launch_command(args)
        .stdout(Stdio::from(full))
        .stderr(Stdio::piped())
        .output()
        .unwrap()
}

/// Runs `launch args` and returns its exit code and peak RSS in bytes (`wait4`'s rusage).
/// The child is reaped by `wait4`, not by `Child::wait`.
#[allow(clippy::zombie_processes)]
fn launch_with_max_rss(args: &[&str]) -> (i32, u64) {
    let child = launch_command(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut status = 0;
    // SAFETY: plain wait4 on our own child, with out-parameters we own.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut ru) };
    assert_eq!(pid, child.id() as i32);
    assert!(libc::WIFEXITED(status), "status {status}");
    (libc::WEXITSTATUS(status), ru.ru_maxrss as u64 * 1024)
}

#[test]
fn a_run_whose_bounds_window_holds_no_tick_is_unchecked_not_ok() {
    for (duration, ticks) in [("0.4", 4000), ("1e-4", 1)] {
        let dir = tempfile::tempdir().unwrap();
        let out = launch(&[
            "simulate",
            "--no-plots",
            "--duration",
            duration,
            "--out",
            s(dir.path()),
        ]);
        assert_exit(&out, 4, &format!("simulate --duration {duration}"));
        let r = report(dir.path());
        assert_eq!(r["status"], "unchecked");
        assert_eq!(r["window_ticks"], 0);
        assert_eq!(r["ticks_recorded"], ticks);
        assert!(stdout(&out).contains("UNCHECKED"), "{}", stdout(&out));
        assert!(
            stderr(&out).contains("no tick is checked"),
            "{}",
            stderr(&out)
        );
    }
}

#[test]
fn a_run_too_long_for_the_disk_is_refused_before_it_starts_with_the_figure() {
    let dir = tempfile::tempdir().unwrap();
    let started = Instant::now();
    // 1e11 ticks: 36 TB of trajectory (the 1e5 s aborted allocating 136 GB).
    let out = launch(&[
        "simulate",
        "--no-plots",
        "--duration",
        "1e7",
        "--out",
        s(dir.path()),
    ]);
    assert_exit(&out, 2, "simulate --duration 1e7");
    let e = stderr(&out);
    assert!(
        e.contains("refused before the start") && e.contains("needs about 36000000.0 MB"),
        "{e}"
    );
    assert!(started.elapsed() < Duration::from_secs(10));
    assert!(!dir.path().join("trajectory.csv").exists());
    assert!(!dir.path().join("report.json").exists());

    // A real small filesystem: a 1 MB tmpfs cannot hold 1 s (3.6 MB) of trajectory.
    let mnt = tempfile::tempdir().unwrap();
    let mount = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=1m", "tmpfs", s(mnt.path())])
        .status()
        .expect("mount (the test needs root, as .ci/run has)");
    assert!(mount.success(), "mounting a tmpfs needs root");
    let out = launch(&["simulate", "--duration", "1", "--out", s(mnt.path())]);
    let _ = std::process::Command::new("umount")
        .arg(mnt.path())
        .status();
    assert_exit(&out, 2, "simulate onto a 1 MB tmpfs");
    assert!(stderr(&out).contains("MB free under"), "{}", stderr(&out));
}

#[test]
fn simulate_memory_does_not_grow_with_the_duration() {
    // The trajectory goes to /dev/null (its temporary file is a link there), so only memory
    // is measured: 10 s and 100 s (1,000,000 ticks; the rows alone were 136 MB before).
    let mut rss = Vec::new();
    for duration in ["10", "100"] {
        let dir = tempfile::tempdir().unwrap();
        symlink("/dev/null", dir.path().join("trajectory.csv.partial")).unwrap();
        let (code, max_rss) = launch_with_max_rss(&[
            "simulate",
            "--no-plots",
            "--duration",
            duration,
            "--out",
            s(dir.path()),
        ]);
        assert_eq!(code, 0, "simulate --duration {duration}");
        rss.push(max_rss);
    }
    assert!(
        rss[1] < rss[0] + 8_000_000,
        "peak RSS {} B at 10 s, {} B at 100 s",
        rss[0],
        rss[1]
    );
}

#[test]
fn an_endless_scenario_file_is_refused_with_a_capped_read() {
    let started = Instant::now();
    let out = launch(&["simulate", "--scenario", "/dev/zero"]);
    assert_exit(&out, 2, "--scenario /dev/zero");
    let e = stderr(&out);
    assert!(
        e.contains("/dev/zero") && e.contains("1048576 bytes"),
        "{e}"
    );
    assert!(started.elapsed() < Duration::from_secs(10));
    let out = launch(&["run", "--faults", "/dev/zero"]);
    assert_exit(&out, 2, "--faults /dev/zero");
    assert!(stderr(&out).contains("/dev/zero"), "{}", stderr(&out));
}

#[test]
fn a_full_disk_is_an_io_failure_and_leaves_no_report_old_or_new() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // An earlier run's outputs, which must not survive beside this run's.
    std::fs::write(d.join("report.json"), "{\"status\": \"ok\"}").unwrap();
    std::fs::write(d.join("trajectory.csv"), "old").unwrap();
    symlink("/dev/full", d.join("trajectory.csv.partial")).unwrap();
    let out = launch(&["simulate", "--no-plots", "--out", s(d)]);
    assert_exit(&out, 3, "simulate onto a full device");
    let e = stderr(&out);
    assert!(
        e.contains("trajectory.csv") && e.contains("No space left"),
        "{e}"
    );
    assert!(!e.contains("panicked"), "{e}");
    assert!(!d.join("report.json").exists(), "a stale report survived");
    assert!(!d.join("trajectory.csv").exists());
}

#[test]
fn a_full_disk_under_run_is_an_io_failure_not_a_verdict() {
    system_tests::require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("report.json"), "{\"status\": \"ok\"}").unwrap();
    symlink("/dev/full", d.join("trajectory.csv.partial")).unwrap();
    let id = run_id("full");
    let out = launch(&[
        "run",
        "--mode",
        "lockstep",
        "--no-plots",
        "--duration",
        "0.6",
        "--run-id",
        &id,
        "--out",
        s(d),
    ]);
    assert_exit(&out, 3, "run onto a full device");
    assert!(!d.join("report.json").exists(), "a stale report survived");
    assert!(system_tests::leftovers(&id).is_empty());
}

#[test]
fn stdout_on_a_full_device_is_an_io_failure_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec!["scenarios"],
        vec!["faults"],
        vec![
            "simulate",
            "--no-plots",
            "--duration",
            "0.6",
            "--out",
            s(dir.path()),
        ],
    ] {
        let out = launch_into_dev_full(&args);
        let e = stderr(&out);
        assert!(!e.contains("panicked"), "{args:?}: {e}");
        assert_eq!(out.status.code(), Some(3), "{args:?}: {e}");
        assert!(e.contains("writing to stdout failed"), "{args:?}: {e}");
    }
    // The run's own outputs were written all the same.
    assert_eq!(report(dir.path())["status"], "ok");
}

#[test]
fn bad_run_arguments_are_refused_with_2_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let cases: [(Vec<&str>, &str); 4] = [
        (vec!["run", "--run-id", "bad id!"], "--run-id"),
        (vec!["run", "--out", s(&file)], "creating output directory"),
        (vec!["run", "--out", "/proc/nmpc-out"], "/proc/nmpc-out"),
        (
            vec!["simulate", "--out", s(&file)],
            "creating output directory",
        ),
    ];
    for (args, what) in cases {
        let started = Instant::now();
        let out = launch(&args);
        assert_exit(&out, 2, &format!("{args:?}"));
        assert!(stderr(&out).contains(what), "{args:?}: {}", stderr(&out));
        assert!(started.elapsed() < Duration::from_secs(10), "{args:?}");
    }
}

#[test]
fn a_fault_past_the_end_and_a_disturbance_after_the_end_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let plan = dir.path().join("late.toml");
    std::fs::write(
        &plan,
        "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.9\nticks = 2000\nextra_us = 10\n",
    )
    .unwrap();
    let out = launch(&["run", "--faults", s(&plan), "--duration", "1"]);
    assert_exit(&out, 2, "a fault past the end");
    let e = stderr(&out);
    assert!(
        e.contains("late.toml") && e.contains("past the run's end"),
        "{e}"
    );

    let scenario = dir.path().join("late-disturbance.toml");
    let text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == "paper-disturbance-none")
        .unwrap()
        .1
        .replace(
            "start_s = 0.5\nend_s = 4.0",
            "start_s = 100.0\nend_s = 101.0",
        );
    std::fs::write(&scenario, text).unwrap();
    let out = launch(&["simulate", "--scenario", s(&scenario)]);
    assert_exit(&out, 2, "a disturbance at 100 s in a 6 s run");
    assert!(
        stderr(&out).contains("disturbance[0].start_s"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn a_duration_that_is_not_a_whole_number_of_periods_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let out = launch(&[
        "simulate",
        "--no-plots",
        "--duration",
        "0.60003",
        "--out",
        s(dir.path()),
    ]);
    assert_exit(&out, 0, "--duration 0.60003");
    let e = stderr(&out);
    assert!(
        e.contains("not a whole number of 100 us periods") && e.contains("6000 ticks"),
        "{e}"
    );
    assert_eq!(report(dir.path())["ticks"], 6000);
}
