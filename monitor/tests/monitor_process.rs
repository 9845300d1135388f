//! The monitor binary end to end, without the other processes: the test plays plant,
//! observer and controller itself, publishing a run built from `nmpc_core::simulate`, and
//! checks the monitor's outputs against the simulation. Soak mode too: a 3.5 s run at
//! `--soak-interval-s 1`, and one whose monitor is SIGKILLed after 2.5 intervals.

use std::path::Path;
use std::process::{Child, Command as Process, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use monitor::hgrm;
use nmpc_core::{simulate, Assessor, CsvWriter, Row, Scenario, Vector, JOINTS};
use nmpc_msgs::{
    create_node, remove_run_resources, run_files, Command, Control, ControlCommand, Estimate,
    Header, HoldReason, JointVec, Measurement, PlantState, Publisher, RemoveOnDrop, RunId,
    TimingMode, Truth,
};
use nmpc_rt::now_ns;
use nmpc_soak::hlog::{read_hlog, LOOP_LATENCY, SOAK_TAGS};
use serde_json::Value;

const SCENARIO: &str = "paper-disturbance-integral";
const DURATION: &str = "0.3";
const BUDGET_US: u64 = 80;

fn scenario() -> Scenario {
    Scenario::load(SCENARIO)
        .unwrap()
        .with_duration(DURATION.parse().unwrap())
        .unwrap()
}

/// The simulation's rows and its CSV.
fn simulated(s: &Scenario) -> (Vec<Row<JOINTS>>, String) {
    let mut rows = Vec::new();
    simulate(s, |r| rows.push(*r));
    let mut w = CsvWriter::new(Vec::new(), JOINTS).unwrap();
    for r in &rows {
        w.write_row(r).unwrap();
    }
    (rows, String::from_utf8(w.finish().unwrap()).unwrap())
}

fn jv(v: &Vector<JOINTS>) -> JointVec {
    JointVec::from_slice(v.as_slice()).unwrap()
}

/// The test's stand-in for plant, observer and controller: the five publishers of a run.
struct FakeLoop {
    measurement: Publisher<Measurement>,
    estimate: Publisher<Estimate>,
    command: Publisher<Command>,
    truth: Publisher<Truth>,
    control: Publisher<Control>,
    _node: nmpc_msgs::iceoryx2::node::Node<nmpc_msgs::Svc>,
}

impl FakeLoop {
    fn new(run: &RunId) -> Self {
        let node = create_node(run, "fakeloop").unwrap();
        let t = run.topics();
        Self {
            measurement: Publisher::create(&node, &t).unwrap(),
            estimate: Publisher::create(&node, &t).unwrap(),
            command: Publisher::create(&node, &t).unwrap(),
            truth: Publisher::create(&node, &t).unwrap(),
            control: Publisher::create(&node, &t).unwrap(),
            _node: node,
        }
    }

    /// Waits until the monitor subscribed to every topic.
    fn wait_for_monitor(&self, child: &mut Child) {
        let start = Instant::now();
        loop {
            let counts = [
                self.measurement.subscriber_count(),
                self.estimate.subscriber_count(),
                self.command.subscriber_count(),
                self.truth.subscriber_count(),
                self.control.subscriber_count(),
            ];
            if counts.iter().all(|&c| c >= 1) {
                return;
            }
            if let Some(s) = child.try_wait().unwrap() {
                panic!("the monitor exited before it subscribed: {s}");
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "the monitor did not subscribe: {counts:?}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn start(&self, n: u64) {
        self.control
            .publish(&Control::start(
                0,
                TimingMode::Realtime,
                now_ns(),
                100_000,
                n,
            ))
            .unwrap();
    }

    fn stop(&self, n: u64) {
        let mut stop = Control::stop(1, ControlCommand::Stop);
        stop.n_ticks = n;
        self.control.publish(&stop).unwrap();
    }

    /// Publishes tick `k` as the loop would: measurement, estimate, command, truth. With
    /// `skip_estimate` estimate k is not sent; with `miss` the truth reports a deadline miss
    /// and command k comes after it.
    fn tick(&self, k: u64, rows: &[Row<JOINTS>], skip_estimate: bool, miss: bool) {
        let r = &rows[k as usize];
        let prev = k.checked_sub(1).map(|p| &rows[p as usize]);
        let t_ns = k * 100_000;
        let wake = now_ns();
        let m = Measurement {
            header: Header::new(k, t_ns),
            y: jv(&r.q),
            applied_u: prev.map_or(JointVec::zeros(JOINTS), |p| jv(&p.u)),
            applied_eta: prev.map_or(JointVec::zeros(JOINTS), |p| jv(&p.eta)),
            applied_seq: k.checked_sub(1).unwrap_or(nmpc_msgs::NO_SEQ),
            ..Measurement::default()
        };
        let m_pub = self.measurement.publish(&m).unwrap().publish_time_ns;
        if !skip_estimate {
            let e = Estimate {
                header: Header::new(k, t_ns),
                qhat: jv(&r.qhat),
                vhat: jv(&r.dqhat),
                measurement_received_ns: now_ns(),
                compute_ns: 1_500,
                ..Estimate::default()
            };
            self.estimate.publish(&e).unwrap();
        }
        let c = Command {
            header: Header::new(k, t_ns),
            u: jv(&r.u),
            eta: jv(&r.eta),
            estimate_received_ns: now_ns(),
            compute_ns: 4_000,
            ..Command::default()
        };
        if !miss {
            self.command.publish(&c).unwrap();
        }
        let tr = Truth {
            header: Header::new(k, t_ns),
            q: jv(&r.q),
            qdot: jv(&r.dq),
            applied_u: jv(&r.u),
            disturbance: JointVec::zeros(JOINTS),
            applied_eta: jv(&r.eta),
            applied_seq: k,
            wake_ns: wake,
            wake_lateness_ns: 700,
            measurement_published_ns: m_pub,
            command_received_ns: if miss { 0 } else { now_ns() },
            integration_ns: 9_000,
            deadline_miss: u32::from(miss),
            hold_reason: if miss {
                HoldReason::Missing as u32
            } else {
                HoldReason::Applied as u32
            },
            plant_state: if miss {
                PlantState::Holding as u32
            } else {
                PlantState::Normal as u32
            },
            invalid_streak: u32::from(miss),
        };
        self.truth.publish(&tr).unwrap();
        if miss {
            std::thread::sleep(Duration::from_micros(200));
            self.command.publish(&c).unwrap();
        }
    }

    /// Publishes tick `k` of an observer that drops its output: measurement `k`, no
    /// estimate, hence no command, and a truth that holds the torque (the `streak`-th tick
    /// in a row without a command).
    fn tick_dropped(&self, k: u64, rows: &[Row<JOINTS>], streak: u32) {
        let r = &rows[k as usize];
        let t_ns = k * 100_000;
        let m = Measurement {
            header: Header::new(k, t_ns),
            y: jv(&r.q),
            ..Measurement::default()
        };
        let m_pub = self.measurement.publish(&m).unwrap().publish_time_ns;
        let tr = Truth {
            header: Header::new(k, t_ns),
            q: jv(&r.q),
            qdot: jv(&r.dq),
            applied_u: jv(&r.u),
            disturbance: JointVec::zeros(JOINTS),
            applied_eta: jv(&r.eta),
            applied_seq: k.saturating_sub(u64::from(streak)),
            wake_ns: now_ns(),
            measurement_published_ns: m_pub,
            deadline_miss: 1,
            hold_reason: HoldReason::Missing as u32,
            plant_state: PlantState::Holding as u32,
            invalid_streak: streak,
            ..Truth::default()
        };
        self.truth.publish(&tr).unwrap();
    }
}

fn spawn_monitor(run: &RunId, dir: &Path, extra: &[&str]) -> Child {
    spawn_monitor_for(run, dir, DURATION, extra)
}

fn spawn_monitor_for(run: &RunId, dir: &Path, duration: &str, extra: &[&str]) -> Child {
    Process::new(env!("CARGO_BIN_EXE_monitor"))
        .args([
            "--run",
            run.as_str(),
            "--scenario",
            SCENARIO,
            "--duration",
            duration,
        ])
        .args(["--mode", "realtime", "--out", dir.to_str().unwrap()])
        .args(["--budget-us", &BUDGET_US.to_string()])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting the monitor")
}

/// Waits for the monitor's exit; returns its status and output.
fn finish(child: Child) -> (ExitStatus, String) {
    let start = Instant::now();
    let pid = child.id();
    let waiter = std::thread::spawn(move || child.wait_with_output().unwrap());
    while !waiter.is_finished() {
        if start.elapsed() > Duration::from_secs(60) {
            // SAFETY: killing our own child that did not exit.
            unsafe {
                libc::kill(pid as libc::pid_t, libc::SIGKILL);
            }
            panic!("the monitor did not exit within 60 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let out = waiter.join().unwrap();
    let text = format!(
        "--- stdout\n{}\n--- stderr\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status, text)
}

fn report(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("report.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn csv(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("trajectory.csv")).unwrap()
}

/// Removes the run's shared memory and checks nothing is left.
fn cleanup(run: &RunId, fake: Option<FakeLoop>) {
    drop(fake);
    remove_run_resources(run).unwrap();
    let left = run_files(run).unwrap();
    assert!(left.is_empty(), "files of run {run} left: {left:?}");
    let shm: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&run.prefix()))
        .collect();
    assert!(shm.is_empty(), "/dev/shm has {shm:?}");
}

#[test]
fn a_complete_run_gives_the_simulation_s_trajectory_and_every_figure() {
    let s = scenario();
    let (rows, expected_csv) = simulated(&s);
    let n = rows.len() as u64;
    assert_eq!(n, s.ticks);
    let mut assessor = Assessor::<JOINTS>::new(s.bounds);
    rows.iter().for_each(|r| assessor.push(r));
    let expected_status = assessor.finish().status;

    let run = RunId::unique("monok").unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Cleans up after a failed assertion too (declared first: dropped after the node).
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor(&run, dir.path(), &[]);
    fake.wait_for_monitor(&mut child);
    fake.start(n);
    const MISS_TICK: u64 = 5;
    for k in 0..n {
        fake.tick(k, &rows, false, k == MISS_TICK);
        if k % 500 == 499 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    fake.stop(n);
    let (status, out) = finish(child);
    assert_eq!(
        status.code(),
        Some(i32::from(expected_status.exit_code())),
        "status {expected_status:?}\n{out}"
    );

    let got = csv(dir.path());
    assert!(
        got == expected_csv,
        "trajectory.csv differs from the simulation's\n{out}"
    );
    let r = report(dir.path());
    assert_eq!(r["mode"], "realtime");
    assert_eq!(r["ticks_recorded"], n);
    assert_eq!(r["status"], serde_json::to_value(expected_status).unwrap());
    let samples = &r["samples"];
    assert_eq!(samples["lost"], 0, "{samples}");
    assert_eq!(samples["lost_ticks"], 0);
    assert_eq!(samples["published"], 4 * n);
    assert_eq!(samples["received"], 4 * n);
    for topic in ["measurement", "estimate", "command", "truth"] {
        assert_eq!(samples[topic]["published"], n, "{topic}");
        assert_eq!(samples[topic]["received"], n, "{topic}");
        assert_eq!(samples[topic]["lost"], 0, "{topic}");
        assert_eq!(samples[topic]["gaps"], 0, "{topic}");
    }
    assert_eq!(samples["control"]["received"], 2);
    let timing = &r["timing"];
    assert_eq!(timing["deadline_misses"], 1);
    assert_eq!(
        timing["deadline_miss_ticks"],
        serde_json::json!([MISS_TICK])
    );
    assert_eq!(timing["hold_reasons"]["missing"], 1);
    assert_eq!(timing["hold_reasons"]["applied"], n - 1);
    // The miss is in the loop latency (coordinated omission): count = every tick, and its
    // latency (its command came 200 us after its truth) is at least the budget.
    let lat = &timing["loop_latency_us"];
    assert_eq!(lat["count"], n);
    assert!(lat["max"].as_f64().unwrap() >= BUDGET_US as f64, "{lat}");
    assert!(lat["p50"].as_f64().unwrap() <= lat["p99"].as_f64().unwrap());
    for key in [
        "wake_lateness_us",
        "observer_compute_us",
        "controller_compute_us",
        "plant_integration_us",
        "hop_measurement_observer_us",
        "hop_estimate_controller_us",
    ] {
        assert_eq!(timing[key]["count"], n, "{key}");
    }
    // The missed command was discarded by the plant: no command -> plant hop for it.
    assert_eq!(timing["hop_command_plant_us"]["count"], n - 1);
    assert_eq!(r["run"]["n_ticks_completed"], n);
    assert_eq!(r["run"]["aborted"], false);
    assert_eq!(r["run"]["end"], "stop");
    assert_eq!(r["run"]["monitor_restarted"], false);
    assert_eq!(r["run"]["missed_ticks"], serde_json::json!([]));
    // No fault plan: the section is there, null, and there is no faults.png.
    assert!(
        r.get("faults").is_some_and(Value::is_null),
        "{}",
        r["faults"]
    );
    assert!(!dir.path().join("faults.png").exists());
    for stem in [
        "loop_latency",
        "hop_measurement_observer",
        "hop_estimate_controller",
        "hop_command_plant",
        "observer_compute",
        "controller_compute",
        "plant_integration",
        "wake_lateness",
    ] {
        let text = std::fs::read_to_string(dir.path().join(format!("{stem}.hgrm"))).unwrap();
        let p = hgrm::parse(&text).unwrap_or_else(|| panic!("{stem}.hgrm:\n{text}"));
        let expected_count = if stem == "hop_command_plant" {
            n - 1
        } else {
            n
        };
        assert_eq!(p.total_count, expected_count, "{stem}");
        assert_eq!(
            p.lines.last().unwrap().total_count,
            expected_count,
            "{stem}"
        );
    }
    // latency.png and the run figures (those `launch simulate` draws too).
    let mut pngs: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .collect();
    pngs.sort();
    assert!(pngs.contains(&"latency.png".to_string()), "{pngs:?}\n{out}");
    assert!(pngs.len() >= 2, "run figures missing: {pngs:?}\n{out}");
    assert!(out.contains("timing (us)"), "{out}");
    cleanup(&run, Some(fake));
}

#[test]
fn a_lost_estimate_is_counted_and_its_row_is_missing() {
    let s = scenario();
    let (rows, expected_csv) = simulated(&s);
    let n = rows.len() as u64;
    const SKIP: u64 = 7;
    let run = RunId::unique("monlost").unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Cleans up after a failed assertion too (declared first: dropped after the node).
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor(&run, dir.path(), &["--no-plots"]);
    fake.wait_for_monitor(&mut child);
    fake.start(n);
    for k in 0..n {
        fake.tick(k, &rows, k == SKIP, false);
    }
    fake.stop(n);
    let (status, out) = finish(child);
    // A 0.3 s run has no tick in the bounds window [0.5 s, end]: nothing was checked, and a
    // tick without a row is not checked either (exit 4, never ok).
    assert_eq!(
        status.code(),
        Some(4),
        "a tick without a row is not an ok run\n{out}"
    );

    let r = report(dir.path());
    assert_eq!(r["status"], "unchecked");
    assert_eq!(r["ticks_unchecked"], 1);
    let samples = &r["samples"];
    assert_eq!(samples["estimate"]["lost"], 1, "{samples}");
    assert_eq!(samples["estimate"]["gaps"], 1);
    assert_eq!(
        samples["estimate"]["missing_seqs"],
        serde_json::json!([SKIP])
    );
    assert_eq!(samples["estimate"]["received"], n - 1);
    assert_eq!(samples["lost"], 1);
    assert_eq!(samples["lost_ticks"], 1);
    assert_eq!(samples["lost_tick_list"], serde_json::json!([SKIP]));
    assert_eq!(r["ticks_recorded"], n - 1);
    // The CSV is the simulation's without row SKIP (line SKIP + 1 after the header).
    let expected: Vec<&str> = expected_csv
        .lines()
        .enumerate()
        .filter(|(i, _)| *i as u64 != SKIP + 1)
        .map(|(_, l)| l)
        .collect();
    let got = csv(dir.path());
    assert_eq!(got.lines().collect::<Vec<_>>(), expected);
    assert!(!dir.path().join("latency.png").exists(), "--no-plots");
    assert!(dir.path().join("loop_latency.hgrm").exists());
    cleanup(&run, Some(fake));
}

#[test]
fn sigterm_without_a_stop_still_writes_the_report() {
    let s = scenario();
    let (rows, _) = simulated(&s);
    let run = RunId::unique("monterm").unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Cleans up after a failed assertion too (declared first: dropped after the node).
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor(&run, dir.path(), &["--no-plots", "--drain-ms", "200"]);
    fake.wait_for_monitor(&mut child);
    fake.start(rows.len() as u64);
    const SENT: u64 = 100;
    for k in 0..SENT {
        fake.tick(k, &rows, false, false);
    }
    std::thread::sleep(Duration::from_millis(50));
    // SAFETY: signalling our own child; iceoryx2's handler is installed before it subscribed.
    assert_eq!(
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    let (status, out) = finish(child);
    assert_eq!(status.code(), Some(1), "{out}");
    let r = report(dir.path());
    assert_eq!(r["run"]["end"], "terminated", "{}", r["run"]);
    assert_eq!(r["run"]["aborted"], true);
    assert_eq!(r["run"]["termination_requested"], true);
    assert_eq!(r["run"]["n_ticks_completed"], SENT);
    assert_eq!(r["ticks_recorded"], SENT);
    assert_eq!(r["samples"]["lost"], 0, "{}", r["samples"]);
    assert_eq!(r["timing"]["loop_latency_us"]["count"], SENT);
    cleanup(&run, Some(fake));
}

#[test]
fn no_start_ends_with_a_report_after_the_start_timeout() {
    let run = RunId::unique("monnostart").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let child = spawn_monitor(
        &run,
        dir.path(),
        &["--no-plots", "--start-timeout-ms", "300"],
    );
    let (status, out) = finish(child);
    assert_eq!(status.code(), Some(1), "{out}");
    let r = report(dir.path());
    assert_eq!(r["run"]["end"], "no_start");
    assert_eq!(r["run"]["aborted"], true);
    assert_eq!(r["ticks_recorded"], 0);
    assert_eq!(csv(dir.path()).lines().count(), 1, "header only");
    cleanup(&run, None);
}

#[test]
fn bad_arguments_exit_with_2() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().to_str().unwrap();
    let cases: [&[&str]; 5] = [
        &["--run", "ok1", "--out", out_dir, "--poll-us", "0"],
        &["--run", "ok1", "--out", out_dir, "--budget-us", "x"],
        &[
            "--run",
            "ok1",
            "--out",
            out_dir,
            "--scenario",
            "no-such-scenario",
        ],
        &["--run", "bad_id", "--out", out_dir],
        &["--run", "ok1"],
    ];
    for args in cases {
        let out = Process::new(env!("CARGO_BIN_EXE_monitor"))
            .args(args)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}: {out:?}");
    }
    // A bad fault plan: exit 2 before subscribing, naming the file and the key.
    let plan = dir.path().join("bad-plan.toml");
    std::fs::write(
        &plan,
        "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.1\n",
    )
    .unwrap();
    let missing = dir.path().join("no-such-plan.toml");
    for (file, expect) in [(&plan, "fault[0].ticks"), (&missing, "no-such-plan.toml")] {
        let out = Process::new(env!("CARGO_BIN_EXE_monitor"))
            .args(["--run", "ok1", "--out", out_dir, "--faults"])
            .arg(file)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(expect), "{expect} in {err}");
    }
}

// ---- Faults ----

/// A plan file in `dir`.
fn plan_file(dir: &Path, text: &str) -> String {
    let path = dir.join("plan.toml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_string()
}

#[test]
fn an_observer_drop_of_the_plan_is_detected_recovered_and_plotted() {
    let s = scenario();
    let (rows, _) = simulated(&s);
    let n = rows.len() as u64;
    let run = RunId::unique("mondrop").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let plan_dir = tempfile::tempdir().unwrap();
    let plan = plan_file(
        plan_dir.path(),
        "name = \"drop5\"\n[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.01\nticks = 5\n",
    );
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor(&run, dir.path(), &["--faults", &plan]);
    fake.wait_for_monitor(&mut child);
    fake.start(n);
    for k in 0..n {
        if (100..105).contains(&k) {
            fake.tick_dropped(k, &rows, (k - 99) as u32);
        } else {
            fake.tick(k, &rows, false, false);
        }
        if k % 500 == 499 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    fake.stop(n);
    let (status, out) = finish(child);
    // The losses are the fault's: the run passes.
    assert_eq!(status.code(), Some(0), "{out}");
    let r = report(dir.path());
    let f = &r["faults"];
    assert_eq!(f["plan"], "drop5", "{f}");
    assert_eq!(f["analyzed"], true);
    assert_eq!(f["passed"], true, "{f}");
    assert_eq!(f["unexplained_gaps"]["total"], 0);
    assert_eq!(f["nonfinite_applied"], 0);
    let o = &f["faults"][0];
    assert_eq!(o["injected_tick"], 100);
    assert_eq!(o["ended_tick"], 105);
    assert_eq!(o["detected_by"], "plant", "{o}");
    assert_eq!(o["detected_tick"], 100);
    assert_eq!(o["deadline_misses"], 5);
    assert_eq!(o["samples_lost"]["estimate"], 5);
    assert_eq!(o["samples_lost"]["command"], 5);
    assert_eq!(o["recovered"], true, "{o}");
    // The plain account still shows the loss.
    assert_eq!(r["samples"]["lost_ticks"], 5);
    assert!(out.contains("drop observer"), "{out}");
    assert!(dir.path().join("faults.png").exists(), "{out}");
    assert!(dir.path().join("angles.png").exists(), "{out}");
    cleanup(&run, Some(fake));
}

#[test]
fn a_plant_that_vanishes_ends_the_run_as_plant_gone() {
    let s = scenario();
    let (rows, _) = simulated(&s);
    let run = RunId::unique("mongone").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let plan_dir = tempfile::tempdir().unwrap();
    let plan = plan_file(
        plan_dir.path(),
        "[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nstart_s = 0.01\n",
    );
    // What the launcher logs of the kill.
    std::fs::write(
        dir.path().join("supervisor.jsonl"),
        "{\"t_ns\":1,\"tick\":100,\"process\":\"plant\",\"event\":{\"kind\":\"injected\",\"fault\":0,\"signal\":\"SIGKILL\"}}\n\
         {\"t_ns\":2,\"tick\":101,\"process\":\"plant\",\"event\":{\"kind\":\"exited\",\"status\":\"signal 9 (SIGKILL)\",\"expected\":false}}\n",
    )
    .unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor(&run, dir.path(), &["--no-plots", "--faults", &plan]);
    fake.wait_for_monitor(&mut child);
    fake.start(rows.len() as u64);
    const SENT: u64 = 100;
    for k in 0..SENT {
        fake.tick(k, &rows, false, false);
    }
    // The plant vanishes without a stop: its publishers go.
    let gone_at = Instant::now();
    drop(fake);
    let (status, out) = finish(child);
    assert!(
        gone_at.elapsed() < Duration::from_secs(5),
        "the monitor took {:?} to notice\n{out}",
        gone_at.elapsed()
    );
    assert_eq!(status.code(), Some(1), "{out}");
    let r = report(dir.path());
    assert_eq!(r["run"]["end"], "plant_gone", "{}", r["run"]);
    assert_eq!(r["run"]["aborted"], true);
    assert_eq!(r["run"]["n_ticks_completed"], SENT);
    assert_eq!(r["samples"]["lost"], 0);
    let f = &r["faults"];
    assert_eq!(f["plant_died"]["source"], "supervisor.jsonl", "{f}");
    assert_eq!(f["plant_died"]["tick"], 101);
    let o = &f["faults"][0];
    assert_eq!(o["recovered"], false);
    assert_eq!(o["detected_by"], "launcher", "{o}");
    let note = o["note"].as_str().unwrap();
    assert!(
        note.contains("the plant died: the run ended at tick 100"),
        "{note}"
    );
    assert!(out.contains("the plant died at tick 101"), "{out}");
    cleanup(&run, None);
}

/// A monitor started (`--restarted`) after the loop ran `MISSED` ticks. With
/// `update_control`, the control publisher updates its connections once the monitor
/// subscribed (the start comes from the history); without, the monitor derives the start
/// from the first truth it gets and sees the ticks after it. Checks the accounts and the
/// trajectory; returns the first tick the monitor saw.
fn restarted_run(tag: &str, update_control: bool) -> u64 {
    let s = scenario();
    let (rows, expected_csv) = simulated(&s);
    let n = rows.len() as u64;
    const MISSED: u64 = 1000;
    let run = RunId::unique(tag).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    // The first monitor's part of the run: nobody listens.
    fake.start(n);
    for k in 0..MISSED {
        fake.tick(k, &rows, false, false);
    }
    let mut child = spawn_monitor(&run, dir.path(), &["--no-plots", "--restarted"]);
    fake.wait_for_monitor(&mut child);
    if update_control {
        fake.control.connect().unwrap();
    } else {
        // Past the monitor's wait for the history.
        std::thread::sleep(Duration::from_millis(300));
    }
    for k in MISSED..n {
        fake.tick(k, &rows, false, false);
        if k % 500 == 499 {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    fake.stop(n);
    let (status, out) = finish(child);
    let r = report(dir.path());
    let first = if update_control { MISSED } else { MISSED + 1 };
    assert_eq!(r["run"]["monitor_restarted"], true, "{}", r["run"]);
    assert_eq!(
        r["run"]["start_derived"], !update_control,
        "{}\n{out}",
        r["run"]
    );
    assert_eq!(
        r["run"]["missed_ticks"],
        serde_json::json!([[0, first]]),
        "{}\n{out}",
        r["run"]
    );
    assert_eq!(r["run"]["end"], "stop");
    let samples = &r["samples"];
    assert_eq!(samples["lost"], 0, "{samples}");
    assert_eq!(samples["lost_ticks"], 0, "{samples}");
    for topic in ["measurement", "estimate", "command", "truth"] {
        assert_eq!(samples[topic]["published"], n, "{topic}");
        assert_eq!(samples[topic]["missed_before_start"], first, "{topic}");
        assert_eq!(samples[topic]["received"], n - first, "{topic}");
    }
    assert_eq!(r["ticks_recorded"], n - first);
    // The trajectory is the simulation's from the first tick the monitor saw.
    let expected: Vec<&str> = expected_csv
        .lines()
        .enumerate()
        .filter(|(i, _)| *i == 0 || *i as u64 > first)
        .map(|(_, l)| l)
        .collect();
    assert_eq!(csv(dir.path()).lines().collect::<Vec<_>>(), expected);
    let mut assessor = Assessor::<JOINTS>::new(s.bounds);
    rows[first as usize..].iter().for_each(|r| assessor.push(r));
    assert_eq!(
        status.code(),
        Some(i32::from(assessor.finish().status.exit_code())),
        "missed ticks are not a failure\n{out}"
    );
    cleanup(&run, Some(fake));
    first
}

#[test]
fn a_restarted_monitor_reports_the_ticks_it_missed_and_loses_none() {
    restarted_run("monrestart", true);
}

#[test]
fn a_restarted_monitor_without_the_control_history_derives_the_start_from_a_truth() {
    restarted_run("monrestart2", false);
}

// ---- Soak mode ----

/// 3.5 s of sample time: 35 000 ticks, 4 intervals of 1 s (the last one 0.5 s).
const SOAK_DURATION: &str = "3.5";
const SOAK_INTERVAL: &str = "1";
const TICKS_PER_INTERVAL: u64 = 10_000;

fn soak_scenario() -> Scenario {
    Scenario::load(SCENARIO)
        .unwrap()
        .with_duration(SOAK_DURATION.parse().unwrap())
        .unwrap()
}

/// The simulation's rows of the soak scenario (computed once: a few seconds in debug).
fn soak_rows() -> &'static [Row<JOINTS>] {
    static ROWS: OnceLock<Vec<Row<JOINTS>>> = OnceLock::new();
    ROWS.get_or_init(|| {
        let mut rows = Vec::new();
        simulate(&soak_scenario(), |r| rows.push(*r));
        rows
    })
}

/// Publishes ticks `from..to` at twice real time (20 ticks a millisecond), so that the
/// monitor's 8192-deep buffers never overflow however slow a debug build is.
fn publish_paced(
    fake: &FakeLoop,
    rows: &[Row<JOINTS>],
    from: u64,
    to: u64,
    skip_estimate: u64,
    miss: u64,
) {
    let t0 = Instant::now();
    for k in from..to {
        fake.tick(k, rows, k == skip_estimate, k == miss);
        if k % 20 == 19 {
            let due = t0 + Duration::from_micros((k + 1 - from) * 50);
            if let Some(d) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
    }
}

fn jsonl(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("intervals.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

/// Per-interval maxima and bounds of `rows` (all but `skip`), as the monitor computes them.
struct Expected {
    tracking_max: Vec<[f64; JOINTS]>,
    bounds_ok: Vec<bool>,
}

fn expected_intervals(
    s: &Scenario,
    rows: &[Row<JOINTS>],
    skip: u64,
    n_intervals: usize,
) -> Expected {
    let mut e = Expected {
        tracking_max: vec![[0.0; JOINTS]; n_intervals],
        bounds_ok: vec![true; n_intervals],
    };
    let b = &s.bounds;
    for (k, r) in rows.iter().enumerate() {
        if k as u64 == skip {
            continue;
        }
        let i = k / TICKS_PER_INTERVAL as usize;
        let in_window = r.t >= b.window_start_s && r.t <= b.window_end_s;
        let (te, qe, ve) = (
            r.tracking_error(),
            r.observer_angle_error(),
            r.observer_velocity_error(),
        );
        for j in 0..JOINTS {
            e.tracking_max[i][j] = e.tracking_max[i][j].max(te[j].abs());
            if in_window
                && !(te[j].abs() <= b.tracking_error_rad
                    && qe[j].abs() <= b.observer_angle_error_rad
                    && ve[j].abs() <= b.observer_velocity_error_rad_s)
            {
                e.bounds_ok[i] = false;
            }
        }
    }
    e
}

#[test]
fn a_soak_run_writes_an_hlog_and_a_json_line_per_interval_and_no_trajectory() {
    let s = soak_scenario();
    let rows = soak_rows();
    let n = rows.len() as u64;
    assert_eq!(n, 35_000);
    // The last tick of interval 0 misses its deadline, its command comes after its truth:
    // interval 0 must wait for it (coordinated omission). Estimate SKIP is lost.
    const MISS_TICK: u64 = TICKS_PER_INTERVAL - 1;
    const SKIP: u64 = 25_000;
    let mut assessor = Assessor::<JOINTS>::new(s.bounds);
    rows.iter()
        .enumerate()
        .filter(|(k, _)| *k as u64 != SKIP)
        .for_each(|(_, r)| assessor.push(r));
    let expected_status = assessor.finish().status;
    let expected = expected_intervals(&s, rows, SKIP, 4);

    let run = RunId::unique("monsoak").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor_for(
        &run,
        dir.path(),
        SOAK_DURATION,
        &["--soak-interval-s", SOAK_INTERVAL],
    );
    fake.wait_for_monitor(&mut child);
    fake.start(n);
    publish_paced(&fake, rows, 0, n, SKIP, MISS_TICK);
    fake.stop(n);
    let (status, out) = finish(child);
    // The bounds held on every row checked, but one tick had no row: incomplete, exit 4.
    assert_eq!(expected_status, nmpc_core::Status::Ok);
    assert_eq!(
        status.code(),
        Some(4),
        "a lost tick is not an ok run\n{out}"
    );
    assert!(out.contains("INCOMPLETE"), "{out}");
    assert!(out.contains("soak     4 intervals of 1 s"), "{out}");

    // Bounded memory: no trajectory, no run figures (latency.png only).
    assert!(!dir.path().join("trajectory.csv").exists(), "{out}");
    let pngs: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .collect();
    assert_eq!(pngs, vec!["latency.png".to_string()], "{out}");

    // report.json: complete, whole-run figures as in a normal run.
    let r = report(dir.path());
    assert_eq!(r["status"], "incomplete");
    assert_eq!(r["ticks_unchecked"], 1);
    assert_eq!(r["ticks_recorded"], n - 1);
    assert_eq!(r["run"]["end"], "stop");
    assert_eq!(r["run"]["n_ticks_completed"], n);
    assert_eq!(r["samples"]["lost"], 1, "{}", r["samples"]);
    assert_eq!(r["samples"]["lost_tick_list"], serde_json::json!([SKIP]));
    assert_eq!(r["timing"]["loop_latency_us"]["count"], n);
    assert_eq!(r["timing"]["deadline_misses"], 1);
    // The window is [0.5 s, 3.5 s): 30 000 ticks, less the lost one.
    assert_eq!(r["window_ticks"], 29_999);
    assert!(r["tracking_error"].is_object() && r["observer_error"].is_object());
    let soak = &r["soak"];
    assert_eq!(soak["interval_s"], 1.0, "{soak}");
    assert_eq!(soak["intervals_written"], 4);
    assert_eq!(soak["intervals_closed_early"], 0);
    assert!(soak["error"].is_null());
    let hgrm_text = std::fs::read_to_string(dir.path().join("loop_latency.hgrm")).unwrap();
    assert_eq!(hgrm::parse(&hgrm_text).unwrap().total_count, n);

    // latency.hlog: 4 intervals of every tag; the loop latency counts sum to the ticks.
    let c = read_hlog(&dir.path().join("latency.hlog")).unwrap();
    assert_eq!(c.tags, SOAK_TAGS.to_vec());
    assert_eq!(c.truncated_tail_bytes, 0);
    assert!(!c.dropped_incomplete_interval);
    assert_eq!(c.intervals.len(), 4);
    let sizes = [10_000u64, 10_000, 10_000, 5_000];
    for (i, iv) in c.intervals.iter().enumerate() {
        assert_eq!(iv.start_offset, Duration::from_secs(i as u64), "{i}");
        let len = if i == 3 { 500 } else { 1000 };
        assert_eq!(iv.length, Duration::from_millis(len), "{i}");
        let count = |tag: &str| iv.histogram(tag).unwrap().len();
        assert_eq!(count(LOOP_LATENCY), sizes[i], "interval {i}");
        assert_eq!(count("wake_lateness"), sizes[i], "interval {i}");
        // The missed command was discarded by the plant; the lost estimate joins nothing.
        let cp = sizes[i] - u64::from(i == 0);
        assert_eq!(count("hop_command_plant"), cp, "interval {i}");
        let est = sizes[i] - u64::from(i == 2);
        assert_eq!(count("hop_measurement_observer"), est, "interval {i}");
        assert_eq!(count("hop_estimate_controller"), est, "interval {i}");
    }
    let merged = c.merged(LOOP_LATENCY).unwrap();
    assert_eq!(merged.len(), n);
    // The miss (its command 200 us after its truth) is in interval 0, at least the budget.
    let max0 = c.intervals[0].histogram(LOOP_LATENCY).unwrap().max();
    assert!(max0 >= BUDGET_US * 1000, "{max0}");

    // intervals.jsonl: 4 lines.
    let l = jsonl(dir.path());
    assert_eq!(l.len(), 4, "{l:?}");
    let ticks: Vec<u64> = l.iter().map(|v| v["ticks"].as_u64().unwrap()).collect();
    assert_eq!(ticks, vec![10_000, 10_000, 9_999, 5_000]);
    let lost: Vec<u64> = l.iter().map(|v| v["lost"].as_u64().unwrap()).collect();
    assert_eq!(lost, vec![0, 0, 1, 0]);
    let misses: Vec<u64> = l.iter().map(|v| v["misses"].as_u64().unwrap()).collect();
    assert_eq!(misses, vec![1, 0, 0, 0]);
    let mut last_wall = 0;
    for (i, v) in l.iter().enumerate() {
        assert_eq!(v["index"], i, "{v}");
        assert_eq!(v["start_s"], i as f64);
        assert_eq!(v["length_s"], if i == 3 { 0.5 } else { 1.0 });
        assert_eq!(v["holds"]["missing"], u64::from(i == 0));
        assert_eq!(v["holds"]["applied"], sizes[i] - u64::from(i == 0));
        let lat = &v["loop_latency_us"];
        assert_eq!(lat["count"], sizes[i]);
        for key in ["p50", "p99", "p99_9", "max"] {
            assert!(lat[key].as_f64().unwrap() > 0.0, "{key}: {v}");
        }
        assert!(lat["p50"].as_f64() <= lat["p99"].as_f64());
        assert!(lat["p99_9"].as_f64() <= lat["max"].as_f64());
        assert_eq!(v["wake_lateness_us"]["max"], 0.7, "{v}");
        for j in 0..JOINTS {
            let got = v["tracking_max_rad"][j].as_f64().unwrap();
            let want = expected.tracking_max[i][j];
            assert!(
                (got - want).abs() <= 1e-12 * want.abs().max(1e-12),
                "{i}.{j}: {got} {want}"
            );
            assert!(v["observer_angle_max_rad"][j].as_f64().is_some());
            assert!(v["observer_velocity_max_rad_s"][j].as_f64().is_some());
        }
        assert_eq!(v["bounds_ok"], expected.bounds_ok[i], "{i}: {v}");
        assert_eq!(v["closed_early"], false);
        let wall = v["wall_time_ns"].as_u64().unwrap();
        assert!(wall >= last_wall);
        last_wall = wall;
    }
    // Interval 0 (before the window starts at 0.5 s) has its window rows only from 0.5 s on.
    assert_eq!(l[0]["window_ticks"], 5_000);
    assert_eq!(l[1]["window_ticks"], 10_000);
    cleanup(&run, Some(fake));
}

#[test]
fn a_soak_killed_mid_way_leaves_its_complete_intervals_readable() {
    let rows = soak_rows();
    let n = rows.len() as u64;
    let run = RunId::unique("monsoakkill").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let _guard = RemoveOnDrop::new(run.clone());
    let fake = FakeLoop::new(&run);
    let mut child = spawn_monitor_for(
        &run,
        dir.path(),
        SOAK_DURATION,
        &["--soak-interval-s", SOAK_INTERVAL],
    );
    fake.wait_for_monitor(&mut child);
    fake.start(n);
    // 2.5 intervals' worth of ticks, then nothing (no stop).
    let sent = 2 * TICKS_PER_INTERVAL + TICKS_PER_INTERVAL / 2;
    publish_paced(&fake, rows, 0, sent, u64::MAX, u64::MAX);
    let lines = |dir: &Path| {
        std::fs::read_to_string(dir.join("intervals.jsonl")).map_or(0, |t| t.lines().count())
    };
    let t = Instant::now();
    while lines(dir.path()) < 2 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "2 intervals not written"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // Time for a (wrong) third interval to show, then the kill.
    std::thread::sleep(Duration::from_millis(300));
    // SAFETY: killing our own child.
    assert_eq!(
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGKILL) },
        0
    );
    let (status, out) = finish(child);
    assert_eq!(status.code(), None, "killed by a signal\n{out}");

    let c = read_hlog(&dir.path().join("latency.hlog")).unwrap();
    assert_eq!(c.intervals.len(), 2, "{out}");
    assert_eq!(c.truncated_tail_bytes, 0);
    for (i, iv) in c.intervals.iter().enumerate() {
        assert_eq!(iv.start_offset, Duration::from_secs(i as u64));
        assert_eq!(
            iv.histogram(LOOP_LATENCY).unwrap().len(),
            TICKS_PER_INTERVAL
        );
    }
    let l = jsonl(dir.path());
    assert_eq!(l.len(), 2);
    for (i, v) in l.iter().enumerate() {
        assert_eq!(v["index"], i);
        assert_eq!(v["ticks"], TICKS_PER_INTERVAL);
        assert_eq!(v["lost"], 0);
    }
    assert!(!dir.path().join("trajectory.csv").exists());
    assert!(
        !dir.path().join("report.json").exists(),
        "killed before the end"
    );
    cleanup(&run, Some(fake));
}

#[test]
fn a_soak_interval_shorter_than_the_period_is_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().to_str().unwrap();
    for bad in ["0.00001", "0", "-1", "nan", "inf", "x"] {
        let out = Process::new(env!("CARGO_BIN_EXE_monitor"))
            .args(["--run", "ok1", "--out", out_dir, "--soak-interval-s", bad])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{bad}: {out:?}");
    }
    let help = Process::new(env!("CARGO_BIN_EXE_monitor"))
        .arg("--help")
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    assert!(help.contains("--soak-interval-s <S>"), "{help}");
    assert!(
        help.contains("latency.hlog") && help.contains("intervals.jsonl"),
        "{help}"
    );
}
