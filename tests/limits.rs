//! Issue 10, items 3 to 5, as a user meets them: resource limits, honest outputs and exit
//! codes, and the small ones (closed pipes, /dev/full, bad arguments, runs that would do
//! other than asked).

use std::path::Path;
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use system_tests::{
    assert_exit, launch, launch_command, launch_with_max_rss, report, run_id, Tmpfs,
};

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
    let small = Tmpfs::mount(1 << 20);
    let out = launch(&["simulate", "--duration", "1", "--out", s(small.path())]);
    assert_exit(&out, 2, "simulate onto a 1 MB tmpfs");
    assert!(stderr(&out).contains("MB free under"), "{}", stderr(&out));
}

#[test]
fn simulate_memory_does_not_grow_with_the_duration() {
    // 10 s and 100 s (1,000,000 ticks; the rows alone were 136 MB before). The trajectory
    // goes to disk (about 330 MB for 100 s), which takes page cache but not the run's RSS.
    let mut rss = Vec::new();
    for duration in ["10", "100"] {
        let dir = tempfile::tempdir().unwrap();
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

/// Issue 29, case 10: a FIFO or a device given as an input is refused before it is read
/// (a FIFO with no writer blocked the reader for ever; /dev/zero never ends).
#[test]
fn inputs_that_are_not_regular_files_are_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("input.fifo");
    let c = std::ffi::CString::new(s(&fifo)).unwrap();
    // SAFETY: mkfifo with a NUL-terminated path we own.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let run_dir = tempfile::tempdir().unwrap();
    let record = run_dir.path().join("record.nmpcrec");
    let c = std::ffi::CString::new(s(&record)).unwrap();
    // SAFETY: as above.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let f = s(&fifo);
    let cases: [(Vec<&str>, &str, &str); 7] = [
        (vec!["simulate", "--scenario", f], f, "a FIFO"),
        (
            vec!["simulate", "--scenario", "/dev/zero"],
            "/dev/zero",
            "a character device",
        ),
        (vec!["run", "--faults", f], f, "a FIFO"),
        (
            vec!["run", "--faults", "/dev/zero"],
            "/dev/zero",
            "a character device",
        ),
        (vec!["run", "--rt-config", f], f, "a FIFO"),
        (
            vec!["replay", s(run_dir.path())],
            "record.nmpcrec",
            "a FIFO",
        ),
        (vec!["replay", s(&record)], "record.nmpcrec", "a FIFO"),
    ];
    for (args, names, kind) in cases {
        let started = Instant::now();
        let out = launch(&args);
        assert_exit(&out, 2, &format!("{args:?}"));
        let e = stderr(&out);
        assert!(
            e.contains(names) && e.contains("not a regular file") && e.contains(kind),
            "{args:?}: {e}"
        );
        assert!(started.elapsed() < Duration::from_secs(10), "{args:?}");
    }
}

/// Bytes the free-space check asks for a run of 0.6 s: 6,000 ticks of
/// `nmpc_node::limits::TRAJECTORY_ROW_BYTES` (360).
const CHECKED_BYTES_0_6_S: u64 = 6_000 * 360;

/// The bytes a `launch ARGS --no-plots --out D` run writes into D (measured, so that a
/// filesystem can be sized to fill at the figures and not before).
fn bytes_written_without_figures(args: &[&str]) -> u64 {
    let probe = tempfile::tempdir().unwrap();
    let mut a = args.to_vec();
    a.extend(["--no-plots", "--out", s(probe.path())]);
    let out = launch(&a);
    assert_exit(&out, 0, "the probe run");
    system_tests::bytes_in(probe.path())
}

#[test]
fn a_full_disk_is_an_io_failure_and_leaves_no_report_old_or_new() {
    // Room for what the free-space check asks and for the trajectory, not for the figures:
    // the disk fills mid-run with ENOSPC, as a real one does.
    let args = ["simulate", "--duration", "0.6"];
    let need = bytes_written_without_figures(&args).max(CHECKED_BYTES_0_6_S);
    let fs = Tmpfs::mount(need + 128 * 1024);
    let d = fs.path();
    // An earlier run's outputs, which must not survive beside this run's.
    std::fs::write(d.join("report.json"), "{\"status\": \"ok\"}").unwrap();
    std::fs::write(d.join("trajectory.csv"), "old").unwrap();
    let out = launch(&[&args[..], &["--out", s(d)]].concat());
    assert_exit(&out, 3, "simulate onto a full disk");
    let e = stderr(&out);
    assert!(e.contains("No space left"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert!(
        !d.join("report.json").exists(),
        "a report beside lost figures"
    );
    if let Ok(t) = std::fs::read_to_string(d.join("trajectory.csv")) {
        assert_ne!(t, "old", "the earlier run's trajectory survived");
    }
}

#[test]
fn a_full_disk_under_run_is_an_io_failure_not_a_verdict() {
    system_tests::require_loop_binaries();
    // Room for the checked trajectory; the record (about 1 kB a tick) fills it mid-run.
    let fs = Tmpfs::mount(CHECKED_BYTES_0_6_S + 128 * 1024);
    let d = fs.path();
    std::fs::write(d.join("report.json"), "{\"status\": \"ok\"}").unwrap();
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
    assert_exit(&out, 3, "run onto a full disk");
    assert!(!d.join("report.json").exists(), "a stale report survived");
    assert!(system_tests::leftovers(&id).is_empty());
}

#[test]
fn figures_lost_to_a_full_disk_under_run_exit_3_and_say_so() {
    system_tests::require_loop_binaries();
    let args = ["run", "--mode", "lockstep", "--duration", "0.6"];
    let id = run_id("figp");
    let need = bytes_written_without_figures(&[&args[..], &["--run-id", &id]].concat());
    // Everything but the figures fits (a lockstep run writes the same bytes each time).
    let fs = Tmpfs::mount(need.max(CHECKED_BYTES_0_6_S) + 128 * 1024);
    let d = fs.path();
    let id = run_id("figs");
    let out = launch(&[&args[..], &["--run-id", &id, "--out", s(d)]].concat());
    assert_exit(&out, 3, "figures onto a full disk");
    let r = report(d);
    let errors = r["figures_errors"]
        .as_array()
        .expect("figures_errors in report.json");
    assert!(
        errors
            .iter()
            .any(|e| e.as_str().unwrap_or("").contains("No space left")),
        "{r:#}"
    );
    assert_eq!(r["status"], "ok", "the run itself was fine: {r:#}");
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
        (vec!["run", "--out", s(&file)], "not a directory"),
        (vec!["run", "--out", "/proc/nmpc-out"], "/proc/nmpc-out"),
        (vec!["simulate", "--out", s(&file)], "not a directory"),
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

/// Issue 29, case 9: a command started with stdout closed (`launch faults >&-`) cannot print
/// what it was asked for: exit 3, said on stderr (the run's files are written all the same).
#[test]
fn a_closed_stdout_is_an_io_failure() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("out");
    for args in [
        vec!["faults"],
        vec!["scenarios"],
        vec![
            "simulate",
            "--no-plots",
            "--duration",
            "0.6",
            "--out",
            s(&out_dir),
        ],
    ] {
        let mut c = launch_command(&args);
        // SAFETY: close(2) only, between fork and exec.
        unsafe {
            c.pre_exec(|| {
                libc::close(1);
                Ok(())
            });
        }
        let out = c.stderr(Stdio::piped()).output().unwrap();
        let e = stderr(&out);
        assert_eq!(out.status.code(), Some(3), "{args:?}: {e}");
        assert!(e.contains("writing to stdout failed"), "{args:?}: {e}");
    }
    assert_eq!(report(&out_dir)["status"], "ok");
    // Into a closed pipe is not a failure: `launch faults | head -1` ends quietly with 0.
    let mut child = launch_command(&["faults"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    assert_exit(&out, 0, "launch faults into a closed pipe");
    assert!(stderr(&out).is_empty(), "{}", stderr(&out));
}

/// Issue 29, case 9: shared memory that cannot be set up (32 file descriptors are too few
/// for the run's services) is an I/O failure, exit 3, and leaves nothing of the run behind.
#[test]
fn too_few_file_descriptors_for_shared_memory_is_an_io_failure() {
    use std::os::unix::process::CommandExt;
    system_tests::require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("nofile");
    let mut c = launch_command(&[
        "run",
        "--mode",
        "lockstep",
        "--no-plots",
        "--duration",
        "0.6",
        "--run-id",
        &id,
        "--out",
        s(dir.path()),
    ]);
    // SAFETY: setrlimit only, between fork and exec.
    unsafe {
        c.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: 32,
                rlim_max: 32,
            };
            if libc::setrlimit(libc::RLIMIT_NOFILE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let out = c.output().unwrap();
    assert_exit(&out, 3, "run with RLIMIT_NOFILE 32");
    assert!(!dir.path().join("report.json").exists());
    assert!(
        system_tests::leftovers(&id).is_empty(),
        "{:?}",
        system_tests::leftovers(&id)
    );
}
