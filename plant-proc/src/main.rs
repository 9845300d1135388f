//! `plant-proc`: the true two-link arm of a run (docs/processes.md).
//!
//! ```text
//! plant-proc --run ID [--scenario NAME|FILE] [--duration S] [--mode realtime|lockstep]
//!            [--priority N] [--cpu C] [--mlock] [--timer-slack-ns NS]
//!            [--budget-us US] [--watchdog-ms MS] [--start-timeout-ms MS]
//! ```
//!
//! It waits (polling every 1 ms, at most `--start-timeout-ms`) until every topic of the run has
//! its ports, publishes `Control::start` (tick 0 due 5 ms later in realtime), runs ticks
//! `0..N` ([`ticks::run`]), publishes `Control::stop` with the ticks it completed, and prints a
//! summary. The math is `nmpc_core::stages::PlantStage` behind `nmpc_core::gate::CommandGate`.
//!
//! Exit codes: 0 the run completed (or was terminated by SIGINT/SIGTERM after finishing the tick
//! in progress), 1 the run failed (start timeout, a silent peer in lockstep), 2 bad arguments
//! or scenario, 3 its shared memory or ports could not be set up or used (an IPC error).

mod diagnose;
mod startup;
mod ticks;

use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use nmpc_core::faults::TickFaults;
use nmpc_core::Role;
use nmpc_core::Scenario;
use nmpc_msgs::iceoryx2::prelude::SignalHandlingMode;
use nmpc_msgs::{
    Command, Control, ControlCommand, Estimate, FaultOrder, Measurement, PortCounts, Publisher,
    RunId, Subscriber, TimingMode, TopicWatch, Truth, WaitCtx,
};
use nmpc_node::tasks::PlantTask;
use nmpc_node::{NodeArgs, EXIT_USAGE};
use nmpc_rt::now_ns;
use tracing::{error, info, warn};

use crate::startup::StartWait;
use crate::ticks::{LoopEnd, Plan, PlantStats, Ports};

#[global_allocator]
static ALLOC: nmpc_rt::CountingAlloc = nmpc_rt::CountingAlloc;

/// How far ahead of now the first warm-up round (or tick 0) is scheduled in realtime mode:
/// time for every follower to see the `Start` and set up its connections.
const START_LEAD_NS: u64 = 5_000_000;

/// The plant process of a run.
#[derive(Parser, Debug)]
#[command(
    name = "plant-proc",
    version,
    about = "The plant: the true two-link arm of a run"
)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
    /// Realtime: how long after publishing measurement k the plant waits for command k, us
    /// (the loop-latency budget; a later command is a deadline miss).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    budget_us: u64,
    /// With `--wake clock`: look for command k first this long after publishing measurement
    /// k, us (then `--spin-us`, then the event until the budget ends).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=100))]
    command_release_us: u64,
    /// Realtime, with `--priority P`: wait for command k at this SCHED_FIFO priority (below
    /// P, and below the observer and the controller on the plant's CPU), handing them the CPU
    /// at once; back to P before the next tick (`ticks::Handoff`).
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=98))]
    wait_priority: Option<i32>,
    /// Realtime: a wake-up fewer than this many periods late runs its tick late (with its
    /// whole budget), the next ones back to back until on schedule; one this many periods late
    /// or more skips the ticks that fell due, until the plant is within a period of the clock
    /// (1: skip any tick whose period has passed).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=1000))]
    catch_up_ticks: u64,
    /// Warm-up rounds before tick 0 (a measurement, an estimate and a command each, nothing
    /// integrated): the loop is warm when tick 0 comes.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(0..=10_000))]
    warmup_ticks: u64,
    /// Lockstep: how long the plant waits for any command before failing the run as a dead
    /// peer, ms.
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..))]
    watchdog_ms: u64,
    /// How long the plant waits for every peer to connect before tick 0, ms.
    #[arg(long, default_value_t = 20000, value_parser = clap::value_parser!(u64).range(1..))]
    start_timeout_ms: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let started = match nmpc_node::runner::start(&args.node, Role::Plant) {
        Ok(s) => s,
        Err(code) => return code,
    };
    if let Some(w) = args.wait_priority {
        match args.node.priority {
            Some(p) if w < p => {}
            Some(p) => {
                eprintln!("plant: error: --wait-priority {w}: must be below --priority {p} (the plant hands its CPU to the stages above it while it waits)");
                return ExitCode::from(EXIT_USAGE);
            }
            None => {
                eprintln!(
                    "plant: error: --wait-priority {w}: needs --priority (a SCHED_FIFO plant)"
                );
                return ExitCode::from(EXIT_USAGE);
            }
        }
    }
    if args.node.restarted {
        eprintln!("plant: error: --restarted: a plant cannot be restarted (it holds the true arm's state)");
        return ExitCode::from(EXIT_USAGE);
    }
    match run(&args, started.scenario, &started.run_id, &started.faults) {
        Ok(code) => code,
        Err(e) => {
            error!("plant: run failed: {e:#}");
            ExitCode::from(nmpc_node::run_failure_code(e.as_ref()))
        }
    }
}

fn run(args: &Args, scenario: &Scenario, run_id: &RunId, faults: &TickFaults) -> Result<ExitCode> {
    // A stop during the set-up is seen by the wait for the peers, not as a failed set-up.
    let setting_up = nmpc_msgs::DeferTermination::now();
    let node = nmpc_msgs::create_node(run_id, "plant")?;
    let topics = run_id.topics();
    let measurement = Publisher::<Measurement>::create(&node, &topics)?;
    let truth = Publisher::<Truth>::create(&node, &topics)?;
    let control = Publisher::<Control>::create(&node, &topics)?;
    let command = Subscriber::<Command>::create_for(&node, &topics, Role::Plant)?;
    let orders = Subscriber::<FaultOrder>::create_for(&node, &topics, Role::Plant)?;
    let estimate = TopicWatch::<Estimate>::open(&node, &topics)?;
    let ctx = WaitCtx::new()?;
    let grace_ctx = WaitCtx::with_signal_handling(SignalHandlingMode::Disabled)?;
    let waiter = ctx.waiter(&[command.listener()])?;
    let grace = grace_ctx.waiter(&[command.listener()])?;
    drop(setting_up);

    let period_ns = scenario.period_ns();
    let mode = args.node.mode;
    if mode == TimingMode::Realtime && args.budget_us * 1_000 > period_ns {
        warn!(
            "plant: --budget-us {} is above the period ({} us): a slow command delays the next ticks",
            args.budget_us,
            period_ns / 1_000
        );
    }
    let counts = || -> [PortCounts; 6] {
        [
            measurement.counts(),
            estimate.counts(),
            command.counts(),
            truth.counts(),
            control.counts(),
            orders.counts(),
        ]
    };

    info!(
        "plant: run {run_id}, scenario {} ({} ticks of {} us, {}), waiting up to {} ms for the peers",
        scenario.source,
        scenario.ticks,
        period_ns / 1_000,
        mode.name(),
        args.start_timeout_ms
    );
    let connect = || -> Result<()> {
        measurement.connect()?;
        truth.connect()?;
        control.connect()?;
        command.connect()?;
        Ok(())
    };
    if let Some(code) = await_peers(&node, args, counts, connect, &control)? {
        return Ok(code);
    }

    let mut plant = PlantTask::new(scenario, faults.clone());
    let mut stats = PlantStats::default();
    let plan = plan_of(args, scenario.ticks, period_ns);
    let ports = Ports {
        measurement: &measurement,
        truth: &truth,
        control: &control,
        command: &command,
        orders: &orders,
        waiter: &waiter,
        grace: &grace,
    };
    control
        .publish(&start_of(&plan))
        .context("publishing Control::start")?;
    log_start(&plan, args);

    let allocs_before = nmpc_rt::allocations();
    let mut hand = nmpc_node::orders::Orders::new(Role::Plant, scenario.h);
    let result = ticks::run(&plan, &ports, &mut plant, &mut stats, &mut hand);
    let end_hygiene = nmpc_rt::Hygiene::at_loop_end();
    nmpc_node::leave_loop_cpu("plant");
    let after_warmup = stats.warm.map(|w| end_hygiene.since(&w));
    let safe_entries = plant.supervisor.entries;
    let loop_allocs = end_hygiene.allocations - allocs_before;
    let summary = |stats: &PlantStats| {
        stats.log_summary(&plant, &plan, loop_allocs, after_warmup, safe_entries);
        nmpc_node::log_trapped_allocation("plant");
        info!("plant: {}", hand.summary());
    };

    let (completed, end) = match result {
        Ok(r) => r,
        Err(e) => {
            error!("plant: IPC failure in tick {}: {e}", stats.ticks);
            publish_end(&control, ControlCommand::Abort, stats.ticks)?;
            summary(&stats);
            return Ok(ExitCode::FAILURE);
        }
    };
    let code = publish_loop_end(
        end,
        completed,
        &control,
        args,
        run_id,
        (&estimate, &command),
    )?;
    summary(&stats);
    // The warm-up rounds come before tick 0: every tick run is after them.
    nmpc_node::write_loop_hygiene(
        "plant",
        args.node.hygiene_out.as_deref(),
        after_warmup.as_ref(),
        stats.ticks,
    );
    Ok(code)
}

/// Waits for every peer and sets up the connections (now, not in tick 0); `Some(code)` when
/// the run ends before its start: the peers did not come (an abort), or a termination came
/// first (a stop).
fn await_peers(
    node: &nmpc_msgs::iceoryx2::node::Node<nmpc_msgs::Svc>,
    args: &Args,
    counts: impl Fn() -> [PortCounts; 6],
    connect: impl FnOnce() -> Result<()>,
    control: &Publisher<Control>,
) -> Result<Option<ExitCode>> {
    match startup::wait_for_peers(node, Duration::from_millis(args.start_timeout_ms), counts) {
        StartWait::Ready { waited } => {
            let t = now_ns();
            connect()?;
            info!(
                "plant: every peer connected after {} ms (connections set up in {} us)",
                waited.as_millis(),
                (now_ns() - t) / 1_000
            );
            Ok(None)
        }
        StartWait::TimedOut(now) => {
            for line in startup::describe_missing(&now) {
                error!("plant: not connected: {line}");
            }
            error!(
                "plant: the peers did not connect within {} ms; aborting",
                args.start_timeout_ms
            );
            publish_end(control, ControlCommand::Abort, 0)?;
            Ok(Some(ExitCode::FAILURE))
        }
        StartWait::Terminated => {
            info!("plant: termination requested before the start");
            publish_end(control, ControlCommand::Stop, 0)?;
            Ok(Some(ExitCode::SUCCESS))
        }
    }
}

/// The loop's plan from the command line, for `n_ticks` ticks of `period_ns`: tick 0 due a
/// lead and the warm-up rounds from now (lockstep: now), the command wait, and the hand-off
/// of the CPU while waiting when the plant runs at the FIFO priority it asked for.
fn plan_of(args: &Args, n_ticks: u64, period_ns: u64) -> Plan {
    let mode = args.node.mode;
    let warmup_ns = args.warmup_ticks.saturating_mul(period_ns);
    let t0_ns = match mode {
        TimingMode::Realtime => now_ns() + START_LEAD_NS + warmup_ns,
        TimingMode::Lockstep => now_ns(),
    };
    let wake = args.node.wake;
    let command_wait = ticks::CommandWait {
        release_after_ns: if wake.wake == nmpc_node::pacing::Wake::Clock
            && mode == TimingMode::Realtime
        {
            args.command_release_us * 1_000
        } else {
            0
        },
        spin_ns: wake.spin_us * 1_000,
    };
    let handoff = match (mode, args.wait_priority, args.node.priority) {
        (TimingMode::Realtime, Some(wait_priority), Some(run_priority)) => {
            match nmpc_rt::current_scheduler() {
                Ok(nmpc_rt::SchedPolicy::Fifo(p)) if p == run_priority => Some(ticks::Handoff {
                    wait_priority,
                    run_priority,
                }),
                other => {
                    warn!("plant: --wait-priority {wait_priority} not used: the plant is not under SCHED_FIFO {run_priority} ({other:?}; see the real-time setup's warnings above)");
                    None
                }
            }
        }
        _ => None,
    };
    Plan {
        mode,
        handoff,
        n_ticks,
        period_ns,
        t0_ns,
        budget_ns: args.budget_us * 1_000,
        watchdog_ns: args.watchdog_ms * 1_000_000,
        command_wait,
        warmup_ticks: args.warmup_ticks,
        catch_up_ticks: args.catch_up_ticks,
    }
}

/// The `Control::start` of `plan` (a lockstep run's carries its watchdog).
fn start_of(plan: &Plan) -> Control {
    let mut start = Control::start(0, plan.mode, plan.t0_ns, plan.period_ns, plan.n_ticks);
    start.warmup_ticks = plan.warmup_ticks;
    if plan.mode == TimingMode::Lockstep {
        start.watchdog_ns = plan.watchdog_ns;
    }
    start
}

/// The start's line: the ticks, the warm-up, the budget, the catch-up, the wait.
fn log_start(plan: &Plan, args: &Args) {
    info!(
        "plant: started {} ticks after {} warm-up round(s) ({}, budget {} us, catch up fewer than {} periods late, else skip; watchdog {} ms, command wait: {}{})",
        plan.n_ticks,
        plan.warmup_ticks,
        plan.mode.name(),
        args.budget_us,
        plan.catch_up_ticks,
        args.watchdog_ms,
        plan.command_wait,
        match &plan.handoff {
            Some(h) => format!(", at SCHED_FIFO {} (handing the CPU to the stages above it)", h.wait_priority),
            None => String::new(),
        },
    );
}

/// Tells the peers how the loop ended (a stop after the ticks completed, or an abort, with a
/// failure explained) and returns the plant's exit code.
fn publish_loop_end(
    end: LoopEnd,
    completed: u64,
    control: &Publisher<Control>,
    args: &Args,
    run_id: &RunId,
    (estimate, command): (&TopicWatch<Estimate>, &Subscriber<Command>),
) -> Result<ExitCode> {
    Ok(match end {
        LoopEnd::Completed => {
            publish_end(control, ControlCommand::Stop, completed)?;
            ExitCode::SUCCESS
        }
        LoopEnd::Terminated => {
            info!("plant: termination requested: stopped after {completed} ticks");
            publish_end(control, ControlCommand::Stop, completed)?;
            ExitCode::SUCCESS
        }
        LoopEnd::Failed(f) => {
            error!(
                "plant: {}",
                diagnose::explain(&f, args.watchdog_ms, run_id, estimate, command)
            );
            publish_end(control, ControlCommand::Abort, completed)?;
            ExitCode::FAILURE
        }
    })
}

/// Publishes `Stop`/`Abort` with the ticks completed.
fn publish_end(control: &Publisher<Control>, what: ControlCommand, n_ticks: u64) -> Result<()> {
    let mut msg = Control::stop(1, what);
    msg.n_ticks = n_ticks;
    control
        .publish(&msg)
        .with_context(|| format!("publishing Control::{what:?}"))?;
    Ok(())
}
