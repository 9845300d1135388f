//! Round-trip latency of the wait/notify design at 10 kHz between two processes.
//!
//! ```text
//! cargo run --release -p nmpc-msgs --features tools --example pingpong               # the two required scenarios
//! cargo run --release -p nmpc-msgs --features tools --example pingpong -- --all      # plus two informative ones
//! cargo run --release -p nmpc-msgs --features tools --example pingpong -- --secs 2 --scenario fifo-core1
//! ```
//!
//! The parent spawns itself twice per scenario, as `ping` and `pong`, with a fresh run id (so
//! a fresh iceoryx2 prefix). `ping` wakes at absolute deadlines `t0 + k*100us`, publishes
//! `Measurement k` and waits (WaitSet + listener + timerfd) for `Command k` until the next
//! tick's deadline; `pong` waits for each measurement and answers at once. The round trip is
//! `ping's receive time - Measurement.publish_time_ns`; one hop is
//! `pong's receive time - Measurement.publish_time_ns` (both CLOCK_MONOTONIC). A reply that
//! misses its tick is counted as a miss (and recorded as the full 100 us budget in the
//! "incl. misses" percentiles, so misses are not silently dropped).
//!
//! Scenarios: `normal` (SCHED_OTHER, unpinned, nothing else), `fifo-core1` (both processes
//! SCHED_FIFO 80 pinned on core 1, mlockall, stack prefaulted, /dev/cpu_dma_latency held at 0),
//! and with `--all` also `fifo-cross` (ping on core 0, pong on core 1) and `normal-dma`
//! (SCHED_OTHER unpinned with DMA latency 0 and 1 ns timer slack).

use std::io::{BufRead, BufReader};
use std::process::{Command as Proc, Stdio};

use hdrhistogram::Histogram;
use nmpc_msgs::*;
use nmpc_rt::{now_ns, Pacer, RtConfig};

const PERIOD_NS: u64 = 100_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scenario {
    Normal,
    FifoCore1,
    FifoCross,
    NormalDma,
}

impl Scenario {
    fn name(self) -> &'static str {
        match self {
            Scenario::Normal => "normal",
            Scenario::FifoCore1 => "fifo-core1",
            Scenario::FifoCross => "fifo-cross",
            Scenario::NormalDma => "normal-dma",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        [
            Scenario::Normal,
            Scenario::FifoCore1,
            Scenario::FifoCross,
            Scenario::NormalDma,
        ]
        .into_iter()
        .find(|x| x.name() == s)
    }

    fn describe(self) -> &'static str {
        match self {
            Scenario::Normal => "SCHED_OTHER, unpinned, no DMA latency request",
            Scenario::FifoCore1 => "SCHED_FIFO 80, both pinned on core 1, mlockall, DMA latency 0",
            Scenario::FifoCross => {
                "SCHED_FIFO 80, ping on core 0 / pong on core 1, mlockall, DMA latency 0"
            }
            Scenario::NormalDma => "SCHED_OTHER, unpinned, DMA latency 0, timer slack 1 ns",
        }
    }

    fn rt_config(self, role: &str) -> RtConfig {
        match self {
            Scenario::Normal => RtConfig::default(),
            Scenario::FifoCore1 => RtConfig::realtime(80, 1),
            Scenario::FifoCross => RtConfig::realtime(80, if role == "ping" { 0 } else { 1 }),
            Scenario::NormalDma => RtConfig {
                dma_latency: true,
                timer_slack_ns: Some(1),
                ..RtConfig::default()
            },
        }
    }
}

struct Args {
    role: Option<String>,
    run: Option<String>,
    scenario: Option<Scenario>,
    secs: f64,
    all: bool,
}

fn parse_args() -> Args {
    let mut args = Args {
        role: None,
        run: None,
        scenario: None,
        secs: 5.0,
        all: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--role" => args.role = it.next(),
            "--run" => args.run = it.next(),
            "--scenario" => {
                let s = it.next().unwrap_or_default();
                args.scenario =
                    Some(Scenario::parse(&s).unwrap_or_else(|| panic!("unknown scenario {s}")));
            }
            "--secs" => args.secs = it.next().and_then(|s| s.parse().ok()).expect("--secs N"),
            "--all" => args.all = true,
            other => panic!("unknown argument {other}"),
        }
    }
    args
}

fn main() {
    let args = parse_args();
    match args.role.as_deref() {
        None => orchestrate(&args),
        Some(role) => {
            let run = RunId::new(args.run.as_deref().expect("--run")).expect("run id");
            let scenario = args.scenario.expect("--scenario");
            // Real-time setup first (before the node maps shared memory, so mlockall's
            // MCL_FUTURE covers it); refusals are printed and the run goes on.
            let report = nmpc_rt::apply(&scenario.rt_config(role));
            for (kind, err) in report.refused() {
                eprintln!("[{role}] WARNING: {kind} refused: {err}");
            }
            match role {
                "ping" => ping(&run, scenario, args.secs),
                "pong" => pong(&run),
                other => panic!("unknown role {other}"),
            }
            drop(report);
        }
    }
}

fn spawn(role: &str, run: &RunId, scenario: Scenario, secs: f64) -> std::process::Child {
    Proc::new(std::env::current_exe().expect("current exe"))
        .args(["--role", role, "--run", run.as_str()])
        .args(["--scenario", scenario.name(), "--secs", &secs.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn child")
}

fn orchestrate(args: &Args) {
    let scenarios: Vec<Scenario> = match (args.scenario, args.all) {
        (Some(s), _) => vec![s],
        (None, false) => vec![Scenario::Normal, Scenario::FifoCore1],
        (None, true) => vec![
            Scenario::Normal,
            Scenario::FifoCore1,
            Scenario::FifoCross,
            Scenario::NormalDma,
        ],
    };
    let mut summaries = Vec::new();
    for scenario in scenarios {
        let run = RunId::unique("pingpong").expect("run id");
        let shm_before = count_shm(&run);
        println!(
            "\n=== {} ({}), {} s at 10 kHz, run {run} ===",
            scenario.name(),
            scenario.describe(),
            args.secs
        );
        let mut pong = spawn("pong", &run, scenario, args.secs);
        let mut ping = spawn("ping", &run, scenario, args.secs);
        let ping_out = BufReader::new(ping.stdout.take().expect("ping stdout"));
        for line in ping_out.lines().map_while(Result::ok) {
            if let Some(rest) = line.strip_prefix("SUMMARY ") {
                summaries.push((scenario, rest.to_owned()));
            } else {
                println!("{line}");
            }
        }
        let ping_status = ping.wait().expect("wait ping");
        let pong_status = pong.wait().expect("wait pong");
        let shm_during = count_shm(&run);
        let removal = remove_run_resources(&run);
        let shm_after = count_shm(&run);
        println!(
            "ping {ping_status}, pong {pong_status}; run files before {shm_before}, after exit \
             {shm_during}, after remove_run_resources {shm_after} ({:?})",
            removal.map(|r| r.removed.len())
        );
    }
    println!("\n=== summary (us) ===");
    println!(
        "{:<11} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>7} {:>7} | {:>7} {:>7} | {:>6} {:>6}",
        "scenario",
        "rtt50",
        "rtt99",
        "rtt99.9",
        "rttmax",
        "rttmean",
        "hop50",
        "hop99",
        "wake50",
        "wake99",
        "misses",
        "n"
    );
    for (scenario, line) in summaries {
        let v: Vec<&str> = line.split_whitespace().collect();
        println!(
            "{:<11} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>7} {:>7} | {:>7} {:>7} | {:>6} {:>6}",
            scenario.name(),
            v[0],
            v[1],
            v[2],
            v[3],
            v[4],
            v[5],
            v[6],
            v[7],
            v[8],
            v[9],
            v[10]
        );
    }
}

fn count_shm(run: &RunId) -> usize {
    run_files(run).map(|f| f.len()).unwrap_or(0)
}

fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

fn print_hist(label: &str, h: &Histogram<u64>) {
    println!(
        "  {label:<22} p50 {:>7} us  p99 {:>7} us  p99.9 {:>7} us  max {:>8} us  mean {:>7} us  (n={})",
        us(h.value_at_quantile(0.5)),
        us(h.value_at_quantile(0.99)),
        us(h.value_at_quantile(0.999)),
        us(h.max()),
        us(h.mean() as u64),
        h.len()
    );
}

fn ping(run: &RunId, scenario: Scenario, secs: f64) {
    let node = create_node(run, "ping").expect("node");
    let topics = run.topics();
    let out = Publisher::<Measurement>::create(&node, &topics).expect("publisher");
    let replies =
        Subscriber::<Command>::create(&node, &topics, SubscriberOptions::for_loop()).expect("sub");
    let ctx = WaitCtx::new().expect("waitset");
    let waiter = ctx.waiter(&[replies.listener()]).expect("attach");

    // Handshake: ping until pong answers (it may still be starting up).
    let mut seq = 0u64;
    let give_up = now_ns() + 10_000_000_000;
    loop {
        assert!(now_ns() < give_up, "pong never answered");
        out.publish(&Measurement {
            header: Header::new(seq, 0),
            ..Measurement::default()
        })
        .expect("publish");
        let r = waiter
            .recv_seq_until(&replies, seq, now_ns() + 20_000_000)
            .expect("wait");
        seq += 1;
        if matches!(r.outcome, Recv::Sample(_)) {
            break;
        }
    }
    // Warm-up: 0.2 s untimed at full rate, so caches, page tables and the scheduler settle.
    let n = (secs * 1e9 / PERIOD_NS as f64).round() as u64;
    let warmup = 2_000u64;
    let mut rtt = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("hist");
    let mut rtt_incl_miss = rtt.clone();
    let mut hop = rtt.clone();
    let mut wake = rtt.clone();
    let mut publish_cost = rtt.clone();
    let mut misses = 0u64;
    let mut stale = 0u64;
    let mut pacer = Pacer::starting_in(5_000_000, PERIOD_NS);
    let base = seq;
    for i in 0..warmup + n {
        let k = base + i;
        let w = pacer.wait_tick(i);
        let mut m = Measurement {
            header: Header::new(k, pacer.sample_time_ns(i)),
            y: JointVec::from([0.1, 0.2]),
            ..Measurement::default()
        };
        m.applied_seq = k.wrapping_sub(1);
        let before_publish = now_ns();
        let published = out.publish(&m).expect("publish");
        let publish_ns = now_ns() - before_publish;
        let r = waiter
            .recv_seq_until(&replies, k, pacer.deadline_ns(i + 1))
            .expect("wait");
        let received = now_ns();
        stale += r.discarded as u64;
        if i < warmup {
            continue;
        }
        wake.saturating_record(w.lateness_ns.max(1));
        publish_cost.saturating_record(publish_ns.max(1));
        match r.outcome {
            Recv::Sample(c) if c.header.seq == k => {
                let t = (received - published.publish_time_ns).max(1);
                rtt.saturating_record(t);
                rtt_incl_miss.saturating_record(t);
                hop.saturating_record(
                    c.estimate_received_ns
                        .saturating_sub(published.publish_time_ns)
                        .max(1),
                );
            }
            Recv::TerminationRequested => break,
            _ => {
                misses += 1;
                rtt_incl_miss.saturating_record(PERIOD_NS);
            }
        }
    }
    drop(out); // pong sees PublisherGone and exits
    println!("  scenario {}: {} timed round trips", scenario.name(), n);
    print_hist("round trip", &rtt);
    print_hist("round trip incl. misses", &rtt_incl_miss);
    print_hist("one hop (ping->pong)", &hop);
    print_hist("ping wake lateness", &wake);
    print_hist("publish() call", &publish_cost);
    println!(
        "  misses (no reply within the 100 us tick): {misses} of {n} ({:.3} %), late replies discarded: {stale}",
        100.0 * misses as f64 / n as f64
    );
    println!(
        "SUMMARY {} {} {} {} {} {} {} {} {} {} {}",
        us(rtt.value_at_quantile(0.5)),
        us(rtt.value_at_quantile(0.99)),
        us(rtt.value_at_quantile(0.999)),
        us(rtt.max()),
        us(rtt.mean() as u64),
        us(hop.value_at_quantile(0.5)),
        us(hop.value_at_quantile(0.99)),
        us(wake.value_at_quantile(0.5)),
        us(wake.value_at_quantile(0.99)),
        misses,
        n
    );
}

fn pong(run: &RunId) {
    let node = create_node(run, "pong").expect("node");
    let topics = run.topics();
    let requests = Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_loop())
        .expect("sub");
    let out = Publisher::<Command>::create(&node, &topics).expect("publisher");
    let ctx = WaitCtx::new().expect("waitset");
    let waiter = ctx.waiter(&[requests.listener()]).expect("attach");
    // Ends on PublisherGone (ping dropped its publisher), a 5 s silence, or SIGINT/SIGTERM.
    while let Recv::Sample(m) = waiter
        .recv_until(&requests, now_ns() + 5_000_000_000)
        .expect("wait")
    {
        let received = now_ns();
        let c = Command {
            header: Header::new(m.header.seq, m.header.sample_time_ns),
            u: m.y,
            estimate_received_ns: received,
            ..Command::default()
        };
        out.publish(&c).expect("publish");
    }
}
