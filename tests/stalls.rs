//! Issue 25 item 2: `launch run --trace-stalls` explains every burst of missed ticks.
//!
//! The stall is caused here, so that any host reproduces it: a thread of this test at
//! SCHED_FIFO 99 (above every stage), pinned to the loop's CPU and named `stall-hog`,
//! spins 3 ms every 200 ms while the run goes. Each spin makes the loop miss ticks; the
//! stall report must cover every missed tick the monitor counted and put the spins' bursts
//! down to `stall-hog`. Realtime, root (tracefs, FIFO): the nextest group `realtime`.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use system_tests::{launch_command, report, require_loop_binaries, run_id};

/// The design whose stages all run on the last CPU.
const DESIGN: &str = "clock-one-cpu-handoff";

fn last_cpu() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()) - 1
}

/// Spins `spin` every `every` on `cpu` at SCHED_FIFO 99 until `stop`.
fn hog(
    cpu: usize,
    spin: Duration,
    every: Duration,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        // SAFETY: plain system calls on this thread with valid arguments.
        unsafe {
            let name = c"stall-hog";
            assert_eq!(libc::prctl(libc::PR_SET_NAME, name.as_ptr()), 0);
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            assert_eq!(
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set),
                0,
                "pinning the hog to CPU {cpu}"
            );
            let p = libc::sched_param { sched_priority: 99 };
            assert_eq!(
                libc::sched_setscheduler(0, libc::SCHED_FIFO, &p),
                0,
                "the hog at SCHED_FIFO 99 (root)"
            );
        }
        let mut spins = 0;
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(every);
            let t = Instant::now();
            while t.elapsed() < spin {
                std::hint::spin_loop();
            }
            spins += 1;
        }
        spins
    })
}

fn stalls(dir: &Path) -> serde_json::Value {
    let path = dir.join("stalls.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn instances_of(run: &str) -> Vec<String> {
    std::fs::read_dir("/sys/kernel/tracing/instances")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(&format!("-{run}")))
                .collect()
        })
        .unwrap_or_default()
}

/// `launch run` of `duration_s` with `--trace-stalls` on the tests' design, into `dir`.
fn traced_run(duration_s: &str, id: &str, dir: &Path) -> std::process::Command {
    launch_command(&[
        "run",
        "--duration",
        duration_s,
        "--design",
        DESIGN,
        "--no-plots",
        "--trace-stalls",
        "--run-id",
        id,
        "--out",
        dir.to_str().unwrap(),
    ])
}

#[test]
fn a_fifo_hog_on_the_loop_s_cpu_is_named_and_every_miss_is_covered() {
    require_loop_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let id = run_id("stalls");
    let stop = Arc::new(AtomicBool::new(false));
    let h = hog(
        last_cpu(),
        Duration::from_millis(3),
        Duration::from_millis(200),
        stop.clone(),
    );
    let out = traced_run("3", &id, &dir).output().unwrap();
    stop.store(true, Ordering::Relaxed);
    let spins = h.join().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.code().is_some_and(|c| c <= 1),
        "the run: {out:?}"
    );
    assert!(spins >= 10, "the hog spun {spins} times");
    let r = report(&dir);
    let s = stalls(&dir);
    // Every missed tick the monitor counted is in a burst.
    let misses = r["timing"]["deadline_misses"].as_u64().unwrap();
    assert!(misses > 0, "the hog made no miss: {r}");
    let bursts = s["bursts"].as_array().unwrap();
    let in_bursts: u64 = bursts
        .iter()
        .map(|b| b["missed_ticks"].as_u64().unwrap())
        .sum();
    assert_eq!(in_bursts, misses, "{}", s["summary"]);
    assert_eq!(s["summary"]["missed_ticks"].as_u64(), Some(misses));
    for k in r["timing"]["deadline_miss_ticks"].as_array().unwrap() {
        let k = k.as_u64().unwrap();
        assert!(
            bursts
                .iter()
                .any(|b| b["first_tick"].as_u64().unwrap() <= k
                    && k <= b["last_tick"].as_u64().unwrap()),
            "missed tick {k} is in no burst"
        );
    }
    // The hog's spins are named: bursts where it held the CPU a millisecond or more are put
    // down to it, as a task of the host.
    let hogged: Vec<&serde_json::Value> = bursts
        .iter()
        .filter(|b| {
            b["culprits"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c["name"] == "stall-hog" && c["time_us"].as_f64().unwrap() >= 1000.0)
        })
        .collect();
    assert!(
        hogged.len() >= 5,
        "{} bursts with the hog of {spins} spins: {}",
        hogged.len(),
        s["summary"]
    );
    for b in &hogged {
        assert_eq!(b["category"], "host", "{b}");
        assert!(
            b["cause"].as_str().unwrap().starts_with("stall-hog ran "),
            "{b}"
        );
        assert_eq!(b["cpu"].as_u64(), Some(last_cpu() as u64), "{b}");
    }
    assert!(
        s["summary"]["causes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["name"] == "stall-hog" && c["category"] == "host"),
        "{}",
        s["summary"]
    );
    assert!(stdout.contains("stalls   "), "{stdout}");
    assert!(
        instances_of(&id).is_empty(),
        "left: {:?}",
        instances_of(&id)
    );
}

#[test]
fn a_stopped_run_removes_its_trace_instance() {
    require_loop_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let id = run_id("stallstop");
    let mut child = traced_run("30", &id, &dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while instances_of(&id).is_empty() && t.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        instances_of(&id).len(),
        1,
        "the run's instance never appeared"
    );
    std::thread::sleep(Duration::from_secs(2));
    // SAFETY: kill(2) of our own child.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let status = child.wait().unwrap();
    // A stopped run is inconclusive (4), unless a bound broke before the stop (1: the
    // verdict of the ticks it checked; a loaded host's misses can do that).
    let r = report(&dir);
    let expected = if r["status"] == "bounds_violated" || r["status"] == "diverged" {
        1
    } else {
        4
    };
    assert_eq!(status.code(), Some(expected), "the exit code of {r:#}");
    assert!(
        instances_of(&id).is_empty(),
        "left: {:?}",
        instances_of(&id)
    );
    // What ran was analysed.
    let s = stalls(&dir);
    assert!(s["summary"]["missed_ticks"].as_u64().is_some(), "{s}");
}

/// Issue 25's targets, relative to the floor: a realtime run ends with cyclictest for
/// `--floor-s` on the plant's CPU and judges its four timing targets against it, printed and
/// in report.json, each limit computed from the floor figure it names (whether a host meets
/// them is the bench's business, docs/stalls.md; this holds the arithmetic and the wiring).
#[test]
fn a_realtime_run_judges_its_targets_against_the_floor_it_measured() {
    require_loop_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let id = run_id("targets");
    let out = launch_command(&[
        "run",
        "--duration",
        "1",
        "--design",
        DESIGN,
        "--no-plots",
        "--no-record",
        "--floor-s",
        "1",
        "--run-id",
        &id,
        "--out",
        dir.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("met against this host's floor (cyclictest 1 s after the run"),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r = report(&dir);
    let t = &r["targets"];
    let floor = &t["floor"];
    let p = |k: &str| floor["percentiles_us"][k].as_f64().unwrap();
    let samples = floor["samples"].as_f64().unwrap();
    assert!(samples > 5_000.0, "cyclictest ran 1 s at 100 us: {floor}");
    let late = floor["late_by_a_period"].as_f64().unwrap() * 1e6 / samples;
    // The steal: the larger of /proc/stat's over the run and the spinning probe's lost time
    // on the plant's CPU after it (1 s at FIFO 1).
    let spin = &floor["spin"];
    assert!(spin["spun_ns"].as_f64().unwrap() >= 1e9, "{floor}");
    assert_eq!(spin["fifo"], true, "{floor}");
    let spun = spin["lost_ns"].as_f64().unwrap() * 1e6 / spin["spun_ns"].as_f64().unwrap();
    let steal = t["steal_per_million"].as_f64().unwrap().max(spun);
    let judged = t["judged"].as_array().unwrap();
    let names: Vec<&str> = judged.iter().map(|j| j["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "loop_p50",
            "loop_p99",
            "misses_per_million",
            "max_wake_lateness"
        ]
    );
    let limits: Vec<f64> = judged
        .iter()
        .map(|j| j["limit"].as_f64().unwrap())
        .collect();
    let expected = [
        3.0 * p("p50"),
        p("p99") + 30.0,
        2.0 * (late + steal) + 50.0,
        5000.0,
    ];
    for (got, want) in limits.iter().zip(expected) {
        assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{t:#}");
    }
    let timing = &r["timing"];
    let values = [
        timing["loop_latency_us"]["p50"].as_f64().unwrap(),
        timing["loop_latency_us"]["p99"].as_f64().unwrap(),
        timing["deadline_misses"].as_f64().unwrap() * 1e6 / r["ticks_recorded"].as_f64().unwrap(),
        timing["wake_lateness_us"]["max"].as_f64().unwrap(),
    ];
    for (j, v) in judged.iter().zip(values) {
        assert_eq!(j["value"].as_f64().unwrap(), v, "{j}");
        let limit = j["limit"].as_f64().unwrap();
        let met = if j["name"] == "max_wake_lateness" {
            v < limit
        } else {
            v <= limit
        };
        assert_eq!(j["met"], met, "{j}");
        let line = j["text"].as_str().unwrap();
        assert!(stdout.contains(line), "{line} not printed:\n{stdout}");
    }
}
