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
//! The per-tick work is [`nmpc_node::tasks::ControllerTask`]; this binary is its command
//! line; [`nmpc_node::runner::run_follower`] does the rest (real-time setup, ports, loop,
//! summary).
//!
//! Exit codes: 0 stopped/aborted/terminated, 1 run failure (IPC error, or the observer vanished
//! without a stop), 2 bad arguments or scenario.

use std::process::ExitCode;

use clap::Parser;
use nmpc_node::tasks::ControllerTask;
use nmpc_node::NodeArgs;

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
    let mode = args.node.mode;
    nmpc_node::runner::run_follower(&args.node, |s, faults, restarted| {
        ControllerTask::new(s, faults, restarted).with_mode(mode)
    })
}
