//! Runs the three loop binaries with a fake monitor (this process) and reports what the loop
//! did: exit codes, deadline misses, loop latency (truth.command_received_ns -
//! truth.measurement_published_ns), each hop, each stage's compute time, the plant's wake-up
//! lateness, and whether the trajectory is bit-identical to `nmpc_core::simulate`.
//!
//! A manual check, not the launcher: build the binaries first, then e.g.
//!
//! ```text
//! cargo build --release -p plant-proc -p observer-proc -p controller-proc --features plant-proc/tools --examples
//! target/release/examples/loop_probe --mode realtime --duration 5 --fifo
//! ```
//!
//! `--fifo` runs plant/observer/controller at SCHED_FIFO 80/79/79 on `--cpu` (default 1) with
//! `--mlock`, pins this monitor to CPU 0 and holds `/dev/cpu_dma_latency` at 0 (what the
//! launcher does).

#[path = "../tests/support/mod.rs"]
mod support;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use nmpc_core::Scenario;
use nmpc_msgs::RunId;
use support::*;

#[derive(Parser, Debug)]
#[command(about = "Run the loop binaries under a fake monitor and report its timing")]
struct Args {
    /// realtime or lockstep.
    #[arg(long, default_value = "realtime")]
    mode: String,
    /// Seconds to run.
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
    /// Scenario.
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    scenario: String,
    /// The plant's --budget-us.
    #[arg(long, default_value_t = 80)]
    budget_us: u64,
    /// SCHED_FIFO 80/79/79, pinned to --cpu, mlock; the monitor on CPU 0; DMA latency 0.
    #[arg(long)]
    fifo: bool,
    /// The loop's CPU with --fifo.
    #[arg(long, default_value_t = 1)]
    cpu: usize,
    /// Timer slack of the loop processes (normal scheduling), ns.
    #[arg(long)]
    timer_slack_ns: Option<u64>,
    /// Print the timeline of ticks `FROM..FROM+40` (relative to each tick's deadline).
    #[arg(long)]
    dump_from: Option<u64>,
    /// Print the timeline around the first run of 5 or more consecutive misses after tick 50.
    #[arg(long)]
    dump_burst: bool,
    /// Directory of the binaries (default: beside this example, ../).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Extra arguments of the plant (one string, split at spaces), e.g.
    /// "--priority 80 --cpu 1 --mlock --spin-us 50".
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    plant_args: String,
    /// Extra arguments of the observer (as `--plant-args`).
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    observer_args: String,
    /// Extra arguments of the controller (as `--plant-args`).
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    controller_args: String,
    /// Pin this probe (the monitor) to this CPU.
    #[arg(long)]
    monitor_cpu: Option<usize>,
    /// Print the timeline of every burst of 5 or more misses (up to this many bursts).
    #[arg(long, default_value_t = 1)]
    bursts: usize,
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

fn line(what: &str, mut v: Vec<u64>) {
    let n = v.len();
    let (p50, p99, max) = percentiles(&mut v);
    println!(
        "{what:<34} p50 {:>8.1} us  p99 {:>8.1} us  max {:>8.1} us  (n {n})",
        us(p50),
        us(p99),
        us(max)
    );
}

fn main() -> ExitCode {
    let args = Args::parse();
    let scenario = Scenario::load(&args.scenario)
        .and_then(|s| s.with_duration(args.duration))
        .unwrap_or_else(|e| panic!("{e}"));
    let exe = std::env::current_exe().unwrap();
    let plant = match &args.bin_dir {
        Some(d) => d.join("plant-proc"),
        None => exe.parent().unwrap().parent().unwrap().join("plant-proc"),
    };
    let bins = binaries_beside(&plant);
    let _dma = args
        .fifo
        .then(|| nmpc_rt::DmaLatencyGuard::zero().expect("hold /dev/cpu_dma_latency at 0"));

    let run = RunId::unique("probe").unwrap();
    // Declared first, dropped last: removes what the run left even if this probe panics.
    let _cleanup = nmpc_msgs::RemoveOnDrop::new(run.clone());
    let mut monitor = Monitor::new(&run);
    let common: Vec<String> = [
        "--run",
        run.as_str(),
        "--scenario",
        args.scenario.as_str(),
        "--mode",
        args.mode.as_str(),
        "--duration",
        &args.duration.to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let fifo = args.fifo;
    let cpu = args.cpu.to_string();
    let slack = args.timer_slack_ns;
    let role_args = [
        ("plant", args.plant_args.clone()),
        ("observer", args.observer_args.clone()),
        ("controller", args.controller_args.clone()),
    ];
    let per_role = move |role: &str| -> Vec<String> {
        let mut a: Vec<String> = role_args
            .iter()
            .filter(|(r, _)| *r == role)
            .flat_map(|(_, s)| s.split_whitespace().map(String::from))
            .collect();
        if fifo {
            let prio = if role == "plant" { "80" } else { "79" };
            a.extend(["--priority", prio, "--cpu", &cpu, "--mlock"].map(String::from));
        }
        if let Some(ns) = slack {
            a.extend(["--timer-slack-ns".to_string(), ns.to_string()]);
        }
        a
    };
    let log_dir = std::env::temp_dir().join(run.as_str());
    let mut procs = spawn_loop(
        &bins,
        &common,
        &["--budget-us".to_string(), args.budget_us.to_string()],
        per_role,
        &log_dir,
    );
    if args.fifo || args.monitor_cpu.is_some() {
        // After spawning: children inherit the affinity mask, and a child cannot pin itself
        // to a CPU outside the mask it inherited.
        nmpc_rt::pin_to_core(args.monitor_cpu.unwrap_or(0)).expect("pin the monitor");
    }
    run_to_end(
        &mut monitor,
        &mut procs,
        Duration::from_secs_f64(args.duration * 3.0 + 30.0),
    );

    println!(
        "run {run}: {} {} s ({} ticks), {}, budget {} us; logs in {}",
        args.scenario,
        args.duration,
        scenario.ticks,
        if fifo {
            format!(
                "FIFO 80/79/79 on CPU {} + mlock, monitor on CPU 0, DMA latency 0",
                args.cpu
            )
        } else {
            "normal scheduling".to_string()
        },
        args.budget_us,
        log_dir.display()
    );
    let mut ok = true;
    for p in &procs {
        let code = p.status.and_then(|s| s.code());
        ok &= code == Some(0);
        let summary = p
            .stderr()
            .lines()
            .filter(|l| l.contains("summary:"))
            .map(String::from)
            .next()
            .unwrap_or_default();
        println!("{:<10} exit {code:?}: {}", p.role, summary.trim());
    }
    let got = &monitor.got;
    let n = scenario.ticks;
    let truths = got.truths.len() as u64;
    let misses = got.misses();
    println!(
        "truths {truths}/{n}, estimates {}, commands {}, measurements {}, deadline misses {misses} ({:.3} %)",
        got.estimates.len(),
        got.commands,
        got.measurements,
        100.0 * misses as f64 / n.max(1) as f64
    );
    line("loop (meas published -> cmd recv)", got.loop_latencies());
    let mut hop1 = Vec::new();
    let mut hop2 = Vec::new();
    let mut hop3 = Vec::new();
    let mut obs = Vec::new();
    let mut ctl = Vec::new();
    for (k, (t, _)) in &got.truths {
        if let Some((e, _)) = got.estimates.get(k) {
            hop1.push(
                e.measurement_received_ns
                    .saturating_sub(t.measurement_published_ns),
            );
            obs.push(e.compute_ns);
            if let Some(c) = got.command_by_seq.get(k) {
                hop2.push(
                    c.estimate_received_ns
                        .saturating_sub(e.header.publish_time_ns),
                );
                ctl.push(c.compute_ns);
                if t.command_received_ns != 0 {
                    hop3.push(
                        t.command_received_ns
                            .saturating_sub(c.header.publish_time_ns),
                    );
                }
            }
        }
    }
    line("hop plant -> observer", hop1);
    line("hop observer -> controller", hop2);
    line("hop controller -> plant", hop3);
    line("observer compute", obs);
    line("controller compute", ctl);
    line(
        "plant integration",
        got.truths.values().map(|(t, _)| t.integration_ns).collect(),
    );
    line(
        "plant wake lateness",
        got.truths
            .values()
            .map(|(t, _)| t.wake_lateness_ns)
            .collect(),
    );

    let limit = scenario.bounds.divergence_limit;
    let diverged = got.truths.iter().find_map(|(k, (t, _))| {
        let bad_truth = [t.q, t.qdot, t.applied_u]
            .iter()
            .flat_map(|v| v.as_slice().iter())
            .any(|x| !x.is_finite() || x.abs() > limit);
        let bad_estimate = got.estimates.get(k).is_some_and(|(e, _)| {
            [e.qhat, e.vhat]
                .iter()
                .flat_map(|v| v.as_slice().iter())
                .any(|x| !x.is_finite() || x.abs() > limit)
        });
        (bad_truth || bad_estimate).then_some(*k)
    });
    match diverged {
        Some(k) => {
            ok = false;
            let before = (k.saturating_sub(1000)..k)
                .filter(|j| got.truths.get(j).is_some_and(|(t, _)| t.is_miss()))
                .count();
            println!(
                "DIVERGED at tick {k} ({before} deadline misses in the {} ticks before)",
                k.min(1000)
            );
        }
        None => println!("no divergence"),
    }
    // With misses, the run must be the simulation with the plant holding on those ticks.
    // Checked over the ticks with both a truth and an estimate, up to the first without.
    let complete = (0..n)
        .find(|k| !(got.truths.contains_key(k) && got.estimates.contains_key(k)))
        .unwrap_or(n);
    let replay = replay_with_misses(&scenario, |k| {
        got.truths.get(&k).is_some_and(|(t, _)| t.is_miss())
    });
    let checked = (replay.len() as u64).min(complete);
    let rows = got.rows(&scenario, checked);
    match first_difference(&rows, &replay[..checked as usize]) {
        None if checked == n && misses == 0 && rows == simulated_rows(&scenario) => {
            println!("trajectory: bit-identical to the simulation")
        }
        None => println!(
            "trajectory: bit-identical to the simulation with the same {misses} holds over ticks 0..{checked} of {n}{}",
            if (replay.len() as u64) < n { " (the replay diverges there)" } else { "" }
        ),
        Some(k) => {
            ok = false;
            println!("trajectory: DIFFERS from the simulation with the same holds at tick {k}");
        }
    }
    for (k, (t, _)) in got.truths.iter().take(6) {
        let hop1 = got.estimates.get(k).map(|(e, _)| {
            us(e.measurement_received_ns
                .saturating_sub(t.measurement_published_ns))
        });
        println!(
            "tick {k}: wake lateness {:.1} us, measurement published {:.1} us after the deadline, observer got it after {hop1:?} us, command {}",
            us(t.wake_lateness_ns),
            us(t.measurement_published_ns - (t.wake_ns - t.wake_lateness_ns)),
            if t.command_received_ns == 0 {
                "MISSED".to_string()
            } else {
                format!(
                    "after {:.1} us",
                    us(t.command_received_ns - t.measurement_published_ns)
                )
            }
        );
    }
    let mut starts: Vec<u64> = args.dump_from.into_iter().collect();
    if args.dump_burst {
        let mut k = 50;
        while k + 5 < n && starts.len() < args.bursts {
            if (k..k + 5).all(|j| got.truths.get(&j).is_some_and(|(t, _)| t.is_miss())) {
                starts.push(k.saturating_sub(5));
                k += 40;
            } else {
                k += 1;
            }
        }
    }
    for from in starts {
        println!("tick: wake / meas pub / obs recv / est pub / ctl recv / cmd pub / plant recv, us after the tick's deadline");
        for k in from..(from + 40).min(n) {
            let Some((t, _)) = got.truths.get(&k) else {
                continue;
            };
            let d = t.wake_ns - t.wake_lateness_ns;
            let rel = |ns: u64| {
                if ns == 0 {
                    f64::NAN
                } else {
                    (ns as f64 - d as f64) / 1e3
                }
            };
            let e = got.estimates.get(&k).map(|(e, _)| *e);
            let c = got.command_by_seq.get(&k);
            println!(
                "{k:>6}: {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1}{}",
                rel(t.wake_ns),
                rel(t.measurement_published_ns),
                e.map_or(f64::NAN, |e| rel(e.measurement_received_ns)),
                e.map_or(f64::NAN, |e| rel(e.header.publish_time_ns)),
                c.map_or(f64::NAN, |c| rel(c.estimate_received_ns)),
                c.map_or(f64::NAN, |c| rel(c.header.publish_time_ns)),
                rel(t.command_received_ns),
                if t.is_miss() { "  MISS" } else { "" }
            );
        }
    }
    if misses > 0 {
        let late: Vec<u64> = got
            .truths
            .values()
            .filter(|(t, _)| t.is_miss())
            .map(|(t, _)| t.header.seq)
            .take(20)
            .collect();
        println!("first missed ticks: {late:?}");
    }
    drop(monitor);
    drop(procs);
    match nmpc_msgs::remove_run_resources(&run) {
        Ok(_) => {
            let left = nmpc_msgs::run_files(&run).unwrap_or_default();
            println!("cleanup: {} file(s) of the run left", left.len());
        }
        Err(e) => println!("cleanup failed: {e}"),
    }
    if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}
