//! A fake monitor and a tiny launcher for the loop's end-to-end checks: it subscribes to every
//! topic of a run (before the plant starts, so the plant's connection count includes it),
//! spawns the three real loop binaries, drains its subscribers every millisecond while they
//! run, and turns truth + estimate of every tick into `nmpc_core::Row`s.
//!
//! Shared by `tests/loop.rs` and `examples/loop_probe.rs` (through `#[path]`).

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Proc, ExitStatus, Stdio};
use std::time::{Duration, Instant};

pub use nmpc_core::sim::Fate;
use nmpc_core::{Row, Scenario, JOINTS};
use nmpc_msgs::iceoryx2::prelude::Node;
use nmpc_msgs::{
    Command, Control, ControlCommand, Estimate, HoldReason, Measurement, RunId, Subscriber,
    SubscriberOptions, Svc, Truth,
};

/// Where the sibling binaries are: the directory of `plant` (`target/<profile>/`).
pub fn binaries_beside(plant: &Path) -> [PathBuf; 3] {
    let dir = plant.parent().expect("the plant binary has a directory");
    let ext = std::env::consts::EXE_SUFFIX;
    let bins = ["plant-proc", "observer-proc", "controller-proc"]
        .map(|name| dir.join(format!("{name}{ext}")));
    for b in &bins {
        assert!(
            b.exists(),
            "{} is missing: build the loop binaries first (cargo build [--release] -p plant-proc -p observer-proc -p controller-proc)",
            b.display()
        );
    }
    bins
}

/// Everything the fake monitor received.
#[derive(Debug, Default)]
pub struct Received {
    /// Truths by seq, with how often each seq arrived.
    pub truths: BTreeMap<u64, (Truth, u32)>,
    /// Estimates by seq, with how often each seq arrived.
    pub estimates: BTreeMap<u64, (Estimate, u32)>,
    /// Measurements received.
    pub measurements: u64,
    /// Commands received.
    pub commands: u64,
    /// Commands by seq (the last one of each seq).
    pub command_by_seq: BTreeMap<u64, Command>,
    /// Control messages in order.
    pub controls: Vec<Control>,
    /// Warm-up rounds' measurements, estimates and commands received.
    pub warmup_measurements: u64,
    /// See [`Received::warmup_measurements`].
    pub warmup_estimates: u64,
    /// See [`Received::warmup_measurements`].
    pub warmup_commands: u64,
}

impl Received {
    /// The plant's final Stop/Abort, if it came.
    pub fn end(&self) -> Option<Control> {
        self.controls.iter().copied().find(|c| {
            matches!(
                c.command(),
                Ok(ControlCommand::Stop | ControlCommand::Abort)
            )
        })
    }

    /// The rows of ticks `0..n` (panics on a tick without truth or estimate).
    pub fn rows(&self, s: &Scenario, n: u64) -> Vec<Row<JOINTS>> {
        (0..n)
            .map(|k| {
                let (t, _) = self
                    .truths
                    .get(&k)
                    .unwrap_or_else(|| panic!("no truth {k}"));
                let (e, _) = self
                    .estimates
                    .get(&k)
                    .unwrap_or_else(|| panic!("no estimate {k}"));
                nmpc_node::wire::row(s, t, e)
                    .expect("truth and estimate of one tick")
                    .head()
            })
            .collect()
    }

    /// Loop latencies (command received - measurement published) of the ticks whose command
    /// arrived, ns.
    pub fn loop_latencies(&self) -> Vec<u64> {
        self.truths
            .values()
            .filter(|(t, _)| t.command_received_ns != 0)
            .map(|(t, _)| t.command_received_ns - t.measurement_published_ns)
            .collect()
    }

    /// Truths flagged as a deadline miss.
    pub fn misses(&self) -> u64 {
        self.truths.values().filter(|(t, _)| t.is_miss()).count() as u64
    }
}

/// The fake monitor: a node named `monitor` with a subscriber on every topic.
pub struct Monitor {
    measurement: Subscriber<Measurement>,
    estimate: Subscriber<Estimate>,
    command: Subscriber<Command>,
    truth: Subscriber<Truth>,
    control: Subscriber<Control>,
    /// What arrived so far.
    pub got: Received,
    // Last, so that it is dropped after the ports.
    _node: Node<Svc>,
}

impl Monitor {
    /// Subscribes to every topic of `run` (monitor-deep buffers).
    pub fn new(run: &RunId) -> Self {
        let node = nmpc_msgs::create_node(run, "monitor").expect("monitor node");
        let topics = run.topics();
        let deep = SubscriberOptions::for_monitor();
        Self {
            measurement: Subscriber::create(&node, &topics, deep).unwrap(),
            estimate: Subscriber::create(&node, &topics, deep).unwrap(),
            command: Subscriber::create(&node, &topics, deep).unwrap(),
            truth: Subscriber::create(&node, &topics, deep).unwrap(),
            control: Subscriber::create(&node, &topics, SubscriberOptions::for_control()).unwrap(),
            got: Received::default(),
            _node: node,
        }
    }

    /// Drains every subscriber.
    pub fn poll(&mut self) {
        let got = &mut self.got;
        // Warm-up rounds are not ticks of the run: counted apart.
        self.truth
            .drain(|t| {
                let e = got.truths.entry(t.header.seq).or_insert((*t, 0));
                e.1 += 1;
            })
            .unwrap();
        self.estimate
            .drain(|x| {
                if x.header.is_warm_up() {
                    got.warmup_estimates += 1;
                    return;
                }
                let e = got.estimates.entry(x.header.seq).or_insert((*x, 0));
                e.1 += 1;
            })
            .unwrap();
        self.measurement
            .drain(|m| {
                if m.header.is_warm_up() {
                    got.warmup_measurements += 1;
                } else {
                    got.measurements += 1;
                }
            })
            .unwrap();
        self.command
            .drain(|c| {
                if c.header.is_warm_up() {
                    got.warmup_commands += 1;
                    return;
                }
                got.commands += 1;
                got.command_by_seq.insert(c.header.seq, *c);
            })
            .unwrap();
        self.control.drain(|c| got.controls.push(*c)).unwrap();
    }
}

/// One spawned loop process.
pub struct Spawned {
    /// `plant`, `observer` or `controller`.
    pub role: &'static str,
    /// The child (stderr captured into a file).
    pub child: Child,
    /// Where its stderr goes.
    pub log: PathBuf,
    /// Its exit status, once it exited.
    pub status: Option<ExitStatus>,
}

impl Drop for Spawned {
    /// A process still running when its test fails is killed, not left behind.
    fn drop(&mut self) {
        if self.status.is_none() && matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

impl Spawned {
    /// Sends `signal` to the process.
    pub fn signal(&self, signal: i32) {
        // SAFETY: plain kill(2) on our own child's pid.
        let rc = unsafe { libc::kill(self.child.id() as i32, signal) };
        assert_eq!(rc, 0, "kill({}, {signal})", self.child.id());
    }

    /// Its stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// Spawns controller, observer and plant with `common` args (plus `plant_extra` for the
/// plant, and `per_role(role)` for each), stderr into `log_dir/<role>.log`.
pub fn spawn_loop(
    bins: &[PathBuf; 3],
    common: &[String],
    plant_extra: &[String],
    per_role: impl Fn(&str) -> Vec<String>,
    log_dir: &Path,
) -> Vec<Spawned> {
    std::fs::create_dir_all(log_dir).unwrap();
    let [plant, observer, controller] = bins;
    let mut out = Vec::new();
    for (role, bin) in [
        ("controller", controller),
        ("observer", observer),
        ("plant", plant),
    ] {
        let log = log_dir.join(format!("{role}.log"));
        let mut args: Vec<String> = common.to_vec();
        args.extend(per_role(role));
        if role == "plant" {
            args.extend_from_slice(plant_extra);
        }
        let child = Proc::new(bin)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {}: {e}", bin.display()));
        out.push(Spawned {
            role,
            child,
            log,
            status: None,
        });
    }
    out
}

/// Polls `monitor` every millisecond until every process exited (or `timeout`: then the
/// survivors are killed and this panics), then drains once more.
pub fn run_to_end(monitor: &mut Monitor, procs: &mut [Spawned], timeout: Duration) {
    let start = Instant::now();
    loop {
        monitor.poll();
        for p in procs.iter_mut() {
            if p.status.is_none() {
                p.status = p.child.try_wait().unwrap();
            }
        }
        if procs.iter().all(|p| p.status.is_some()) {
            break;
        }
        if start.elapsed() > timeout {
            for p in procs.iter_mut().filter(|p| p.status.is_none()) {
                let _ = p.child.kill();
                let _ = p.child.wait();
            }
            let logs: Vec<_> = procs
                .iter()
                .map(|p| format!("--- {} ---\n{}", p.role, p.stderr()))
                .collect();
            panic!(
                "the loop did not finish within {timeout:?}:\n{}",
                logs.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    monitor.poll();
}

/// True when every value of the two rows has the same bits.
pub fn same_bits(a: &Row<JOINTS>, b: &Row<JOINTS>) -> bool {
    a.values()
        .zip(b.values())
        .all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The first tick whose rows differ, if any.
pub fn first_difference(got: &[Row<JOINTS>], expect: &[Row<JOINTS>]) -> Option<usize> {
    got.iter()
        .zip(expect)
        .position(|(a, b)| !same_bits(a, b))
        .or(if got.len() == expect.len() {
            None
        } else {
            Some(got.len().min(expect.len()))
        })
}

/// The simulation's rows of `s`.
pub fn simulated_rows(s: &Scenario) -> Vec<Row<JOINTS>> {
    let mut rows = Vec::with_capacity(s.ticks as usize);
    let outcome = nmpc_core::simulate(s, |r| rows.push(*r));
    assert_eq!(
        outcome.diverged_at, None,
        "the reference simulation diverged"
    );
    rows
}

/// The in-process algorithm with the plant holding its torque on exactly the ticks where
/// `missed(k)`: what a realtime run with those deadline misses must reproduce bit for bit,
/// since the observer and the controller still see every tick (they only answer late), and
/// the plant holds through the same gate. Stops after the first diverged row.
pub fn replay_with_misses(s: &Scenario, missed: impl Fn(u64) -> bool) -> Vec<Row<JOINTS>> {
    replay_fates(s, |k| if missed(k) { Fate::Late } else { Fate::Applied })
}

/// The rows of `nmpc_core::sim::simulate_fates` (stopped after the first diverged row).
pub fn replay_fates(s: &Scenario, fate: impl FnMut(u64) -> Fate) -> Vec<Row<JOINTS>> {
    let mut rows = Vec::with_capacity(s.ticks as usize);
    nmpc_core::sim::simulate_fates(s, fate, |r| rows.push(*r));
    rows
}

/// What became of each tick's command in a realtime run, from its truths (the plant's hold
/// reasons) and the commands the monitor saw: the fates to replay it with. A skipped tick
/// was not asked; a command the controller marked rejected (a stale or invalid estimate)
/// moved nothing, whether it came in time or late; any other hold is a command computed but
/// not applied.
pub fn fates_of(got: &Received) -> impl Fn(u64) -> Fate + '_ {
    move |k| {
        let hold = got
            .truths
            .get(&k)
            .map(|(t, _)| HoldReason::from_u32(t.hold_reason));
        let rejected = got
            .command_by_seq
            .get(&k)
            .is_some_and(|c| !c.status().is_valid());
        match hold {
            Some(HoldReason::Skipped) => Fate::Skipped,
            _ if rejected => Fate::Rejected,
            Some(HoldReason::Applied) | None => Fate::Applied,
            Some(_) => Fate::Late,
        }
    }
}

/// `(p50, p99, max)` of `values` (sorted in place), ns.
pub fn percentiles(values: &mut [u64]) -> (u64, u64, u64) {
    if values.is_empty() {
        return (0, 0, 0);
    }
    values.sort_unstable();
    let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99), *values.last().unwrap())
}
