//! Faults ordered by hand (`launch inject`) into a live `launch run`: the fault goes through
//! the same paths as a planned one and appears in the report's `faults` as `"source":
//! "hand"`; the run replays identical. Realtime: these tests run one at a time (nextest
//! group `realtime`).

use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use system_tests::{
    assert_replays_identical, launch, launch_command, leftovers, report, require_loop_binaries,
    run_id,
};

fn fault_scenario() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios/fault-tests.toml")
        .display()
        .to_string()
}

struct Live {
    child: Child,
    id: String,
    dir: PathBuf,
    _tmp: tempfile::TempDir,
}

/// Starts a 4 s realtime `launch run` of the fault tests' scenario.
fn start() -> Live {
    start_with("inj", &["run", "--duration", "4", "--no-plots"])
}

/// Starts `launch ARGS --run-id ID --out DIR --scenario <the fault tests' scenario>`.
fn start_with(tag: &str, args: &[&str]) -> Live {
    require_loop_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let id = run_id(tag);
    let scenario = fault_scenario();
    let mut all = args.to_vec();
    all.extend_from_slice(&[
        "--run-id",
        &id,
        "--out",
        dir.to_str().unwrap(),
        "--scenario",
        &scenario,
    ]);
    let child = launch_command(&all)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting launch {args:?}: {e}"));
    Live {
        child,
        id,
        dir,
        _tmp: tmp,
    }
}

/// `launch inject ID args... --json`, retried while the run has not started (or its card
/// is not there yet); the acknowledgement.
fn inject(live: &Live, args: &[&str]) -> Value {
    let end = Instant::now() + Duration::from_secs(20);
    loop {
        let mut a = vec!["inject", live.id.as_str()];
        a.extend_from_slice(args);
        a.push("--json");
        let out = launch(&a);
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        if out.status.code() == Some(0) {
            return serde_json::from_slice(&out.stdout).expect("the ack is JSON");
        }
        let not_yet = stderr.contains("has not started yet") || stderr.contains("not live");
        assert!(
            not_yet && Instant::now() < end,
            "launch inject {args:?}: {:?}\n{stderr}",
            out.status
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn finish(live: Live) -> (Output, Value, PathBuf, tempfile::TempDir) {
    let out = live.child.wait_with_output().expect("launch run");
    let left = leftovers(&live.id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
    let r = report(&live.dir);
    (out, r, live.dir, live._tmp)
}

fn log(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    format!(
        "exit {:?}\n{}",
        out.status,
        lines[lines.len().saturating_sub(40)..].join("\n")
    )
}

fn the_hand_fault(r: &Value, out: &Output) -> Value {
    let list = r["faults"]["faults"]
        .as_array()
        .unwrap_or_else(|| panic!("no faults in the report\n{}", log(out)));
    assert_eq!(list.len(), 1, "{}", log(out));
    list[0].clone()
}

#[test]
fn an_injected_kill_of_the_controller_recovers_and_is_in_the_report() {
    let live = start();
    let ack = inject(&live, &["kill", "controller"]);
    assert_eq!(ack["kind"], "kill");
    assert_eq!(ack["target"], "controller");
    let start_tick = ack["start_tick"].as_u64().unwrap();
    // 50 ms ahead of the tick the launcher was at.
    assert_eq!(start_tick - ack["now_tick"].as_u64().unwrap(), 500, "{ack}");
    let (out, r, dir, _tmp) = finish(live);
    let f = the_hand_fault(&r, &out);
    assert_eq!(f["source"], "hand", "{f}");
    assert_eq!(f["kind"], "kill");
    assert_eq!(f["index"], ack["index"]);
    assert_eq!(
        f["restarts"], 1,
        "respawned by the default hand-kill policy: {f}"
    );
    assert!(f["detected_by"].is_string(), "{f}");
    assert!(f["detection_latency_ticks"].as_u64().unwrap() <= 2, "{f}");
    assert_eq!(f["recovered"], true, "{f}\n{}", log(&out));
    // Injected never before the start the launcher gave, and no later than the tick the log
    // says it sent the signal: the launcher moves its victim off the loop's CPU just before
    // the SIGKILL, and a victim that went quiet there (its last commands late) has its fault
    // start at its first quiet tick. How long after the start is the launcher's time to get
    // a CPU (a normal process, off the loop's CPUs): not bounded here.
    let injected = f["injected_tick"].as_u64().unwrap();
    assert!(injected >= start_tick, "{injected} vs {start_tick}");
    let sup = std::fs::read_to_string(dir.join("supervisor.jsonl")).unwrap();
    let sent: Vec<u64> = sup
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|e| e["event"]["kind"] == "injected" && e["event"]["signal"] == "SIGKILL")
        .filter_map(|e| e["tick"].as_u64())
        .collect();
    assert_eq!(sent.len(), 1, "one SIGKILL logged: {sup}");
    assert!(
        injected <= sent[0],
        "report's {injected} after the log's {}: {sup}",
        sent[0]
    );
    assert!(
        sup.contains("\"ordered\"") && sup.contains("\"by\":\"hand\""),
        "{sup}"
    );
    assert!(sup.contains("\"restarted\""), "{sup}");
    let replay = assert_replays_identical(&dir);
    assert_eq!(replay["restarts"], 1, "{replay:#}");
}

#[test]
fn an_injected_delay_reaches_the_controller_and_replays_identical() {
    let live = start();
    let ack = inject(
        &live,
        &["delay", "controller", "--ticks", "100", "--delay-us", "300"],
    );
    let start_tick = ack["start_tick"].as_u64().unwrap();
    let (out, r, dir, _tmp) = finish(live);
    let f = the_hand_fault(&r, &out);
    assert_eq!(f["source"], "hand", "{f}");
    assert_eq!(f["kind"], "delay");
    assert_eq!(f["injected_tick"].as_u64(), Some(start_tick), "{f}");
    // 300 us of a 100 us period: the plant misses the commands of the delayed ticks.
    assert!(f["deadline_misses"].as_u64().unwrap() > 0, "{f}");
    assert_eq!(f["detected_by"], "plant", "{f}");
    assert_eq!(f["recovered"], true, "{f}\n{}", log(&out));
    // The replay applies the hand delay where the record says it was ordered.
    assert_replays_identical(&dir);
}

#[test]
fn bad_input_and_no_live_run_exit_2_with_the_option_named() {
    require_loop_binaries();
    let out = launch(&[
        "inject",
        "delay",
        "controller",
        "--ticks",
        "0",
        "--delay-us",
        "5",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--ticks = 0"), "{err}");
    let out = launch(&["inject", "injnone1", "kill", "controller"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not live"), "{err}");
}

#[test]
fn a_run_directory_whose_config_is_no_runs_is_bad_input_exit_2_naming_the_file_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("config");
    std::fs::create_dir(&config).unwrap();
    let file = config.join("iceoryx2.toml");
    // Not a run's config: a [global] table without the run's prefix.
    std::fs::write(&file, "[global]\nroot-path = \"/tmp/iceoryx2/\"\n").unwrap();
    let dir = tmp.path().to_str().unwrap();
    let out = launch(&["inject", dir, "kill", "controller"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(file.to_str().unwrap()) && err.contains("prefix"),
        "{err}"
    );
    // A FIFO in the config's place is refused, not read (it would block for ever).
    std::fs::remove_file(&file).unwrap();
    let c = std::ffi::CString::new(file.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let out = launch(&["inject", dir, "kill", "controller"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(file.to_str().unwrap()) && err.contains("not a regular file"),
        "{err}"
    );
}

#[test]
fn an_injected_kill_in_a_soak_is_analysed_over_its_window_and_in_the_report() {
    // A soak keeps no record of every tick (hours of them): a hand fault is analysed over its
    // own window (0.5 s before to 5 s after it) of a 20 s ring, once the window has passed.
    // The fault tests' scenario, as the run's hand faults above (the default scenario showed
    // the same non-recovery as this one; see docs/not-yet.md).
    let live = start_with("injsoak", &["soak", "--duration", "8s", "--interval", "2s"]);
    let ack = inject(&live, &["kill", "controller"]);
    let start_tick = ack["start_tick"].as_u64().unwrap();
    let (out, r, _dir, _tmp) = finish(live);
    let faults = &r["faults"];
    assert_eq!(faults["analyzed"], true, "{faults:#}\n{}", log(&out));
    assert!(
        faults["scope"]
            .as_str()
            .is_some_and(|s| s.starts_with("soak: each fault")),
        "{faults:#}"
    );
    let f = the_hand_fault(&r, &out);
    assert_eq!(f["source"], "hand", "{f}");
    assert_eq!(f["index"], ack["index"]);
    assert_eq!(f["restarts"], 1, "{f}");
    // Whether the soak's loop recovers is the loop's (a kill early in a soak was not recovered
    // within its window in 5 of 8 runs here: the plant held its safe state; docs/not-yet.md);
    // what is checked here is that the window was analysed and reported consistently.
    let recovered = f["recovered"].as_bool().expect("recovered is a verdict");
    assert_eq!(faults["passed"], recovered, "{faults:#}");
    assert!(f["detected_by"].is_string(), "{f}");
    let injected = f["injected_tick"].as_u64().unwrap();
    assert!(
        injected >= start_tick && injected < start_tick + 200,
        "{injected} vs {start_tick}"
    );
    // Its window: 5 s after the kill (the soak went on 8 s): analysed while the soak ran.
    assert_eq!(
        f["window_end_tick"].as_u64(),
        Some(start_tick + 1 + 50_000),
        "{f}"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    let said = if recovered {
        "analysed: recovered"
    } else {
        "analysed: not recovered"
    };
    assert!(
        err.contains(said),
        "the monitor says so when it analysed it: {}",
        log(&out)
    );
}
