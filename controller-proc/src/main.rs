//! `controller-proc`: the NMPC law and the disturbance estimator of a run
//! (docs/processes.md step 5).
//!
//! ```text
//! controller-proc --run ID [--scenario NAME|FILE] [--duration S] [--mode realtime|lockstep]
//!                 [--priority N] [--cpu C] [--mlock] [--timer-slack-ns NS]
//! ```
//!
//! On estimate `k`: `ControllerStage::update(k, scenario.time_of(k), x^_k)` (t_k from the
//! tick index, bit-identical to the simulation, never from a header's ns) and publish command
//! `k` (clipped u_k, eta^_k, clipped mask, the estimate's receive time, compute time). An
//! invalid estimate (wrong joint count, not finite, seq not progressing) is skipped and
//! counted. Exits on the plant's `Control::stop`/`Abort` or SIGINT/SIGTERM with a summary.
//!
//! The per-tick work is [`nmpc_node::tasks::ControllerTask`]; this binary is its ports and
//! its real-time setup.
//!
//! Exit codes: 0 stopped/aborted/terminated, 1 run failure (IPC error, or the observer vanished
//! without a stop), 2 bad arguments or scenario.

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use nmpc_core::faults::{Process, TickFaults};
use nmpc_core::Scenario;
use nmpc_msgs::{
    Command, Control, Estimate, Measurement, Publisher, RunId, Subscriber, SubscriberOptions,
    WaitCtx,
};
use nmpc_node::follower::{self, follow, FollowerPorts, FollowerStats};
use nmpc_node::tasks::ControllerTask;
use nmpc_node::{NodeArgs, EXIT_USAGE};
use tracing::{error, info};

#[global_allocator]
static ALLOC: nmpc_rt::CountingAlloc = nmpc_rt::CountingAlloc;

/// The controller process of a run.
#[derive(Parser, Debug)]
#[command(
    name = "controller-proc",
    version,
    about = "The NMPC controller and disturbance estimator of a run"
)]
struct Args {
    #[command(flatten)]
    node: NodeArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    nmpc_node::init_logging();
    let scenario = nmpc_node::scenario_or_exit(&args.node, "controller");
    let faults = nmpc_node::tick_faults_or_exit(&args.node, &scenario, Process::Controller);
    let run_id = match args.node.run_id() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("controller: error: {e:#}");
            return ExitCode::from(EXIT_USAGE as u8);
        }
    };
    // Before the node, so that mlockall covers its shared memory. Kept alive for the run.
    let _rt = args.node.apply_rt("controller");
    match run(&scenario, &run_id, faults, &args.node) {
        Ok(code) => code,
        Err(e) => {
            error!("controller: run failed: {e:#}");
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
    let node = nmpc_msgs::create_node(run_id, "controller")?;
    let topics = run_id.topics();
    let commands = Publisher::<Command>::create(&node, &topics)?;
    // Every estimate, in order (see FOLLOWER_BUFFER).
    let estimates = Subscriber::<Estimate>::create(&node, &topics, follower::input_options())?;
    // A restarted controller reads the measurements too, once: what the plant applied.
    let measurements = if restarted {
        Some(Subscriber::<Measurement>::create(
            &node,
            &topics,
            SubscriberOptions::for_loop(),
        )?)
    } else {
        None
    };
    // Control last: the plant starts once every control subscriber is there.
    let control = Subscriber::<Control>::create(&node, &topics, SubscriberOptions::for_control())?;
    let ctx = WaitCtx::new()?;
    let waiter = ctx.waiter(&[estimates.listener(), control.listener()])?;
    let ports = FollowerPorts {
        input: &estimates,
        control: &control,
        output: &commands,
        waiter: &waiter,
    };
    let mut controller = ControllerTask::new(scenario, faults, restarted);
    let mut latest: Option<Measurement> = None;
    let mut stats = FollowerStats::default();
    let wake = args.wake.stage();
    info!(
        "controller: run {run_id}, scenario {}, wake {}{}: waiting for estimates",
        scenario.source,
        wake,
        if restarted {
            " (restarted: resuming the estimator from the plant's applied eta^)"
        } else {
            ""
        }
    );

    let allocs_before = nmpc_rt::allocations();
    let end = follow(&ports, &mut stats, &wake, |e, received_ns, start| {
        if controller.wants_applied() {
            if let Some(sub) = &measurements {
                // Once, for the first estimate: the newest measurement wins.
                while let Ok(Some(m)) = sub.try_recv() {
                    latest = Some(m);
                }
            }
        }
        controller.step(e, received_ns, start, latest.as_ref(), &mut nmpc_rt::now_ns)
    });
    let loop_allocs = nmpc_rt::allocations() - allocs_before;

    let code = ExitCode::from(follower::log_end("controller", &end));
    info!(
        "controller: summary: {}; {}; allocations in loop {loop_allocs}",
        stats.summary(),
        controller.summary(),
    );
    Ok(code)
}
