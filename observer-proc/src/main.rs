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
//! The per-tick work is [`nmpc_node::tasks::ObserverTask`]; this binary is its command line;
//! [`nmpc_node::runner::run_follower`] does the rest (real-time setup, ports, loop, summary).
//!
//! Exit codes: 0 stopped/aborted/terminated, 1 run failure (IPC error, or the plant vanished
//! without a stop), 2 bad arguments or scenario.

use std::process::ExitCode;

use clap::Parser;
use nmpc_node::tasks::ObserverTask;
use nmpc_node::NodeArgs;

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
    nmpc_node::runner::run_follower(&args.node, ObserverTask::new)
}
