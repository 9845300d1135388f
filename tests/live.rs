//! The live view: `launch top` attached to a running run (in tmux, as a person would use
//! it), `--once --json` for scripts, and `launch run --tui`.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use system_tests::{bin, launch_command, report, require_loop_binaries, run_id};

/// tmux on a socket of this test's own, so that nothing else's sessions are touched.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn new(tag: &str) -> Self {
        Self {
            socket: format!("nmpc-{tag}-{}", std::process::id()),
        }
    }

    fn run(&self, args: &[&str]) -> Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .args(args)
            .output()
            .expect("tmux is needed for this test (.ci/run installs it: apt-get install tmux)")
    }

    /// Starts `cmd` in a detached 160x45 session.
    fn start(&self, session: &str, cmd: &str) {
        let made = self.run(&[
            "new-session",
            "-d",
            "-s",
            session,
            "-x",
            "160",
            "-y",
            "45",
            cmd,
        ]);
        assert!(
            made.status.success(),
            "{}",
            String::from_utf8_lossy(&made.stderr)
        );
    }

    fn capture(&self, session: &str) -> String {
        String::from_utf8_lossy(&self.run(&["capture-pane", "-p", "-t", session]).stdout).into()
    }

    fn alive(&self, session: &str) -> bool {
        self.run(&["has-session", "-t", session]).status.success()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.run(&["kill-server"]);
    }
}

/// Starts a realtime run of `secs` s in `dir` with id `id`.
fn start_run(id: &str, dir: &Path, secs: &str, extra: &[&str]) -> Child {
    let mut args = vec![
        "run",
        "--duration",
        secs,
        "--no-plots",
        "--no-record",
        "--run-id",
        id,
        "--out",
        dir.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    launch_command(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starting launch run")
}

/// `launch top ID --once --json`, retried until the run's monitor publishes (bounded).
fn status_json(id: &str) -> serde_json::Value {
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let out = launch_command(&["top", id, "--once", "--json", "--wait-ms", "500"])
            .output()
            .unwrap();
        if out.status.success() {
            return serde_json::from_slice(&out.stdout).expect("one JSON object");
        }
        assert!(
            Instant::now() < until,
            "no status from run {id} in 30 s: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The `N` of `N of M ticks` in a captured screen.
fn ticks_shown(screen: &str) -> Option<u64> {
    let at = screen.find(" of ")?;
    screen[..at]
        .rsplit(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

fn wait_exit(child: &mut Child, secs: u64) -> std::process::ExitStatus {
    let until = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > until {
            let _ = child.kill();
            panic!("the run did not end within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn top_in_tmux_shows_numbers_that_change_and_q_leaves_the_run_running() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("top");
    let mut run = start_run(&id, dir.path(), "8", &[]);
    status_json(&id);
    let tmux = Tmux::new("top");
    let cmd = format!("{} top {id}", bin("launch").display());
    tmux.start("v", &cmd);
    let until = Instant::now() + Duration::from_secs(10);
    let first = loop {
        let s = tmux.capture("v");
        if ticks_shown(&s).is_some_and(|n| n > 0) {
            break s;
        }
        assert!(Instant::now() < until, "the view shows no ticks:\n{s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    std::thread::sleep(Duration::from_millis(1500));
    let second = tmux.capture("v");
    for want in [
        &format!("run {id}"),
        "loop",
        "cmd -> plant",
        "wake lateness",
        "per million",
        "errors / bound",
        "tracking",
        "processes",
        "controller",
        "running",
        "restarts",
    ] {
        assert!(
            second.contains(want),
            "{want:?} not on the screen:\n{second}"
        );
    }
    let (a, b) = (ticks_shown(&first).unwrap(), ticks_shown(&second).unwrap());
    assert!(
        b > a,
        "the tick count did not move in 1.5 s ({a} -> {b}):\n{second}"
    );
    assert!(b <= 80_000, "{b}");
    tmux.run(&["send-keys", "-t", "v", "q"]);
    let until = Instant::now() + Duration::from_secs(5);
    while tmux.alive("v") {
        assert!(Instant::now() < until, "q did not end the view");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        run.try_wait().unwrap().is_none(),
        "the run ended with the view: q must leave it running"
    );
    wait_exit(&mut run, 60);
    let r = report(dir.path());
    assert_eq!(r["run"]["end"], "stop", "{}", r["run"]);
    assert_eq!(r["run"]["n_ticks_completed"], 80_000);
}

#[test]
fn the_status_json_follows_the_run() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("topjson");
    let mut run = start_run(&id, dir.path(), "5", &[]);
    let a = status_json(&id);
    std::thread::sleep(Duration::from_millis(1200));
    let b = status_json(&id);
    assert_eq!(a["run"], id.as_str());
    assert_eq!(b["ticks_planned"], 50_000);
    assert!(
        b["ticks_done"].as_u64() > a["ticks_done"].as_u64(),
        "{a}\n{b}"
    );
    assert!(b["seq"].as_u64() > a["seq"].as_u64());
    let procs = b["processes"].as_array().unwrap();
    assert_eq!(procs.len(), 4);
    for p in procs {
        assert!(p["pid"].as_u64().unwrap() > 0, "{p}");
        assert_eq!(p["state"], "running", "{p}");
        assert!(p["rss_bytes"].as_u64().unwrap() > 1 << 20, "{p}");
    }
    let lat = &b["latency"]["loop"]["run"];
    assert!(lat["count"].as_u64().unwrap() > 0 && lat["p50_us"].as_f64().unwrap() > 0.0);
    wait_exit(&mut run, 60);
    // Once the run is over there is nothing to attach to: a clear error, exit 2.
    let out = launch_command(&["top", &id, "--once", "--wait-ms", "300"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("no status from run"));
}

#[test]
fn run_with_tui_shows_the_view_and_gives_the_terminal_back() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("tui");
    let tmux = Tmux::new("tui");
    let cmd = format!(
        "{} run --tui --no-calibrate --duration 3 --no-plots --no-record --run-id {id} --out {}; echo EXITED $?; sleep 30",
        bin("launch").display(),
        dir.path().display()
    );
    tmux.start("t", &cmd);
    let until = Instant::now() + Duration::from_secs(20);
    let mut saw_view = false;
    let screen = loop {
        let s = tmux.capture("t");
        saw_view |= s.contains("latency (run | last second)");
        if s.contains("EXITED") {
            break s;
        }
        assert!(Instant::now() < until, "the run did not end in 20 s:\n{s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(saw_view, "the view never showed");
    assert!(
        screen.contains("misses "),
        "the run's last lines are missing:\n{screen}"
    );
    assert!(screen.contains("launch.log"), "{screen}");
    let log = std::fs::read_to_string(dir.path().join("launch.log")).unwrap();
    assert!(log.contains("run finished"), "{log}");
    assert_eq!(report(dir.path())["run"]["n_ticks_completed"], 30_000);
}

#[test]
fn a_kill_from_the_view_is_seen_live_and_in_the_report() {
    require_loop_binaries();
    let dir = tempfile::tempdir().unwrap();
    let id = run_id("topkill");
    let mut run = start_run(&id, dir.path(), "6", &[]);
    status_json(&id);
    let tmux = Tmux::new("topkill");
    tmux.start("v", &format!("{} top {id}", bin("launch").display()));
    let until = Instant::now() + Duration::from_secs(10);
    while ticks_shown(&tmux.capture("v")).is_none_or(|n| n <= 10_000) {
        assert!(Instant::now() < until, "the view shows no ticks");
        std::thread::sleep(Duration::from_millis(100));
    }
    // 3: the controller (the default target too), k: kill it.
    tmux.run(&["send-keys", "-t", "v", "3"]);
    tmux.run(&["send-keys", "-t", "v", "k"]);
    let until = Instant::now() + Duration::from_secs(10);
    let mut last = String::new();
    let screen = loop {
        let s = tmux.capture("v");
        if !s.trim().is_empty() {
            last = s.clone();
        }
        // The process table's row: controller, pid, running, CPU, RSS, restarts 1.
        let respawned = s.lines().any(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            w.windows(6)
                .any(|r| r[0].ends_with("controller") && r[2] == "running" && r[5].starts_with('1'))
        });
        if s.contains("kill the controller at tick") && s.contains("restarted") && respawned {
            break s;
        }
        assert!(
            Instant::now() < until,
            "the kill and the respawn never showed:\n{last}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(screen.contains("controller injected fault[0]"), "{screen}");
    tmux.run(&["send-keys", "-t", "v", "q"]);
    wait_exit(&mut run, 60);
    let r = report(dir.path());
    let f = &r["faults"]["faults"][0];
    assert_eq!(f["source"], "hand", "{f}");
    assert_eq!(f["kind"], "kill", "{f}");
    assert_eq!(f["target"], "controller", "{f}");
    assert!(f["detected_by"].is_string(), "{f}");
    assert_eq!(f["recovered"], true, "{f}");
}
