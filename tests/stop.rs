//! Issue 29, cases 2 and 3: SIGINT and SIGTERM to the launcher stop the run after the current
//! tick at every point of its life (start-up, warm-up, mid-run, during a respawn); every
//! process ends, nothing of the run is left in shared memory, and the report says where the
//! run stopped and by which signal, counting every tick that never ran as unchecked (exit
//! 4). A SIGKILLed launcher leaves no report claiming anything: the record says it was cut
//! short. Real-time processes: nextest group `realtime`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use system_tests::{fault_scenario, launch, leftovers, pid_alive, wait_until_dead, Started};

/// Where in the run's life the signal is sent.
#[derive(Debug, Clone, Copy)]
enum Point {
    /// Once the launcher starts the processes, before any tick.
    StartUp,
    /// When the plant's peers are connected: the warm-up rounds.
    WarmUp,
    /// 1 s into the ticks (inside the bounds window, which opens at 0.5 s).
    MidRun,
    /// Right after the controller-kill plan's SIGKILL, before its respawn is due.
    Respawn,
}

impl Point {
    fn extra(self) -> Vec<String> {
        // The fault tests' bounds, which no host's stalls break: what is tested is the stop.
        let mut v = vec![
            "--duration".to_string(),
            "3".to_string(),
            "--scenario".to_string(),
            fault_scenario(),
        ];
        if let Point::Respawn = self {
            v.extend(["--faults".into(), "controller-kill".into()]);
        }
        v
    }

    /// Waits in `run`'s stderr for this point.
    fn wait(self, run: &Started) {
        match self {
            Point::StartUp => {
                run.wait_for_stderr("starting plant, observer, controller and monitor")
            }
            Point::WarmUp => run.wait_for_stderr("every peer connected"),
            Point::MidRun => {
                run.wait_for_stderr("run started");
                std::thread::sleep(Duration::from_millis(1000));
            }
            Point::Respawn => run.wait_for_stderr("controller: SIGKILL sent"),
        }
    }
}

/// The pids of the processes whose command line names run `id`.
fn processes_of(id: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let cmdline = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let args: Vec<_> = cmdline.split(|b| *b == 0).collect();
        if args.contains(&id.as_bytes()) && pid != std::process::id() as i32 {
            pids.push(pid);
        }
    }
    pids
}

fn stop_at(point: Point, signal: libc::c_int, name: &str) {
    let extra = point.extra();
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let run = Started::new("stop", &extra);
    point.wait(&run);
    // SAFETY: kill(2) of our own child.
    assert_eq!(unsafe { libc::kill(run.child.id() as i32, signal) }, 0);
    let sent = Instant::now();
    let id = run.id.clone();
    let (status, stderr, report, _run) = run.wait();
    let what = format!("{name} at {point:?} (run {id})");
    assert!(
        sent.elapsed() < Duration::from_secs(10),
        "{what}: the launcher took {:?} to end",
        sent.elapsed()
    );
    assert_eq!(
        status.code(),
        Some(4),
        "{what}: {status}, status {}, bounds {}\n{stderr}",
        report["status"],
        report["bounds"]
    );
    let stopped = report["stopped"].as_str().unwrap_or_default();
    assert!(
        stopped.contains(&format!("by {name} (to the launcher)")),
        "{what}: report.stopped = {:?}\n{stderr}",
        report["stopped"]
    );
    let r = &report["run"];
    let completed = r["n_ticks_completed"].as_u64().unwrap();
    let never = r["ticks_never_run"].as_u64().unwrap();
    assert_eq!(completed + never, 30_000, "{what}: {r:#}");
    assert!(never > 0, "{what}: the run went to its end: {r:#}");
    assert!(
        report["ticks_unchecked"].as_u64().unwrap() >= never,
        "{what}: ticks that never ran must count as unchecked: {report:#}"
    );
    match point {
        Point::StartUp => {
            assert_eq!(completed, 0, "{what}");
            assert_eq!(report["status"], "unchecked", "{what}");
        }
        Point::MidRun => assert_eq!(report["status"], "incomplete", "{what}: {report:#}"),
        Point::WarmUp | Point::Respawn => {}
    }
    if let Point::Respawn = point {
        assert!(
            // Dropped: the stop came before the death was seen, or the plant had already
            // ended the run by then.
            stderr.contains("not restarted: a stop was requested")
                || stderr.contains("controller: not restarted: the run has ended")
                || stderr.contains("controller: restarted"),
            "{what}: the respawn was neither dropped nor done:\n{stderr}"
        );
    }
    let left = processes_of(&id);
    wait_until_dead(&left);
    assert!(
        leftovers(&id).is_empty(),
        "{what}: files left: {:?}",
        leftovers(&id)
    );
}

#[test]
fn sigint_and_sigterm_stop_the_run_at_start_up() {
    stop_at(Point::StartUp, libc::SIGTERM, "SIGTERM");
    stop_at(Point::StartUp, libc::SIGINT, "SIGINT");
}

#[test]
fn sigint_and_sigterm_stop_the_run_in_the_warm_up() {
    stop_at(Point::WarmUp, libc::SIGINT, "SIGINT");
    stop_at(Point::WarmUp, libc::SIGTERM, "SIGTERM");
}

#[test]
fn sigint_and_sigterm_stop_the_run_mid_run() {
    stop_at(Point::MidRun, libc::SIGTERM, "SIGTERM");
    stop_at(Point::MidRun, libc::SIGINT, "SIGINT");
}

#[test]
fn sigint_and_sigterm_stop_the_run_during_a_respawn() {
    stop_at(Point::Respawn, libc::SIGINT, "SIGINT");
    stop_at(Point::Respawn, libc::SIGTERM, "SIGTERM");
}

/// Case 2: a launcher SIGKILLed mid-run leaves no report (nobody knows how the run ended);
/// the record holds what was received and `launch replay` says it was cut short.
#[test]
fn a_sigkilled_launcher_leaves_no_report_and_replay_says_cut_short() {
    let mut run = Started::new("kill9", &["--duration", "5"]);
    run.wait_for_stderr("run started");
    std::thread::sleep(Duration::from_millis(800));
    let pids = run.wait_for_the_loop();
    // SAFETY: kill(2) of our own child.
    assert_eq!(
        unsafe { libc::kill(run.child.id() as i32, libc::SIGKILL) },
        0
    );
    run.child.wait().unwrap();
    wait_until_dead(&pids);
    assert!(pids.iter().all(|p| !pid_alive(*p)));
    let dir: PathBuf = run.dir.clone();
    assert!(
        !dir.join("report.json").exists(),
        "a report after the launcher's SIGKILL: {}",
        std::fs::read_to_string(dir.join("report.json")).unwrap_or_default()
    );
    assert!(dir.join("record.nmpcrec").exists(), "no record kept");
    let out = launch(&["replay", dir.to_str().unwrap()]);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("cut short"),
        "replay of a killed run:\n{text}"
    );
    // What the dead run left is removed by `launch clean` (tests/trust.rs checks it fully).
    assert_eq!(launch(&["clean"]).status.code(), Some(0));
    assert!(leftovers(&run.id).is_empty(), "{:?}", leftovers(&run.id));
}
