//! `observer-proc`: the high-gain state observer of a run (docs/processes.md step 5).
//!
//! ```text
//! observer-proc --run ID [--scenario NAME|FILE] [--duration S] [--mode realtime|lockstep]
//!               [--priority N] [--cpu C] [--mlock] [--timer-slack-ns NS]
//! ```
//!
//! On measurement `k`: `ObserverStage::update(y_k, applied_u + applied_eta)` and publish
//! estimate `k` (with the measurement's receive time and the update's compute time). An
//! invalid measurement (wrong joint count, not finite, beyond `safety.measurement_limit_rad`)
//! is rejected and predicted over (`status = Predicted`); missing ones are predicted over; a
//! restarted observer (`--restarted`) initialises from the next two measurements. Exits on the plant's `Control::stop`/`Abort` or SIGINT/SIGTERM with a summary.
//!
//! The per-tick work is [`nmpc_node::tasks::ObserverTask`]; this binary is its ports and its
//! real-time setup.
//!
//! Exit codes: 0 stopped/aborted/terminated, 1 run failure (IPC error, or the plant vanished
//! without a stop), 2 bad arguments or scenario.

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use nmpc_core::faults::{Process, TickFaults};
use nmpc_core::Scenario;
use nmpc_msgs::{
    Control, Estimate, Measurement, Publisher, RunId, Subscriber, SubscriberOptions, WaitCtx,
};
use nmpc_node::follower::{self, follow, FollowerPorts, FollowerStats};
use nmpc_node::tasks::ObserverTask;
use nmpc_node::{NodeArgs, EXIT_USAGE};
use tracing::{error, info};

#[global_allocator]
static ALLOC: nmpc_rt::CountingAlloc = nmpc_rt::CountingAlloc;

/// The observer process of a run.
#[derive(Parser, Debug)]
#[command(
    name = "observer-proc",
    version,
    about = "The high-gain state observer of a run"
)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    nmpc_node::init_logging();
    let scenario = nmpc_node::scenario_or_exit(&args.node, "observer");
    let faults = nmpc_node::tick_faults_or_exit(&args.node, &scenario, Process::Observer);
    let run_id = match args.node.run_id() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("observer: error: {e:#}");
            return ExitCode::from(EXIT_USAGE as u8);
        }
    };
    // Before the node, so that mlockall covers its shared memory. Kept alive for the run.
    let _rt = args.node.apply_rt("observer");
    match run(&scenario, &run_id, faults, &args.node) {
        Ok(code) => code,
        Err(e) => {
            error!("observer: run failed: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(
    scenario: &Scenario,
    run_id: &RunId,
    faults: TickFaults,
    args: &NodeArgs,
) -> Result<ExitCode> {
    let restarted = args.restarted;
    let node = nmpc_msgs::create_node(run_id, "observer")?;
    let topics = run_id.topics();
    let estimates = Publisher::<Estimate>::create(&node, &topics)?;
    // Every measurement, in order (see FOLLOWER_BUFFER).
    let measurements =
        Subscriber::<Measurement>::create(&node, &topics, follower::input_options())?;
    // Control last: the plant starts once every control subscriber is there.
    let control = Subscriber::<Control>::create(&node, &topics, SubscriberOptions::for_control())?;
    let ctx = WaitCtx::new()?;
    let waiter = ctx.waiter(&[measurements.listener(), control.listener()])?;
    let ports = FollowerPorts {
        input: &measurements,
        control: &control,
        output: &estimates,
        waiter: &waiter,
    };
    let mut observer = ObserverTask::new(scenario, faults, restarted);
    let mut stats = FollowerStats::default();
    info!(
        "observer: run {run_id}, scenario {}, wake {}{}: waiting for measurements",
        scenario.source,
        args.wake.stage(),
        if restarted {
            " (restarted: initialising from the next two measurements)"
        } else {
            ""
        }
    );

    let allocs_before = nmpc_rt::allocations();
    let wake = args.wake.stage();
    let end = follow(&ports, &mut stats, &wake, |m, received_ns, _| {
        observer.step(m, received_ns, &mut nmpc_rt::now_ns)
    });
    let loop_allocs = nmpc_rt::allocations() - allocs_before;

    let code = ExitCode::from(follower::log_end("observer", &end));
    info!(
        "observer: summary: {}; {}; allocations in loop {loop_allocs}",
        stats.summary(),
        observer.summary(),
    );
    Ok(code)
}
