//! The compute-only yardstick of `launch simulate`, as a whole process: loads a scenario
//! (the default one, or the name or arm scenario file given as the only argument), runs it
//! once and drops every row (no assessment, no CSV, no report), then prints the tick count
//! and the last angle so that nothing of the work can be optimised away. The paper's arm
//! runs through `nmpc_core::simulate`, as `launch simulate` runs it; an arm of n joints
//! through the loop's tasks in one process (`nmpc_node::tasks::chain::run_chain`), as
//! `launch simulate` runs that.
//!
//! Timed from outside beside `launch simulate --no-plots`, the difference is what the
//! process spends on its outputs:
//!
//! ```text
//! cargo build --release --manifest-path benches/core/Cargo.toml --example compute_only
//! /usr/bin/time -v benches/core/target/release/examples/compute_only [panda-tracking]
//! ```

use std::process::ExitCode;

use nmpc_core::faults::{FaultPlan, SupervisorEvent};
use nmpc_core::{simulate, DEFAULT_SCENARIO};
use nmpc_msgs::{Command, Estimate, Measurement, Truth};
use nmpc_node::tasks::chain::{run_chain, ChainModel, ChainSink};

/// Keeps the last truth's first angle and drops everything else.
struct Drop {
    last: f64,
}

impl ChainSink for Drop {
    fn measurement(&mut self, _m: &Measurement) {}
    fn estimate(&mut self, _e: &Estimate) {}
    fn command(&mut self, _c: &Command) {}
    fn truth(&mut self, t: &Truth) -> bool {
        self.last = t.q.as_slice()[0];
        true
    }
    fn event(&mut self, _e: SupervisorEvent) {}
}

fn main() -> ExitCode {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| DEFAULT_SCENARIO.into());
    let s = match nmpc_urdf::loop_scenario::load(&name, None) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let (ticks, last) = if s.tree.is_none() {
        let mut last = 0.0;
        let outcome = simulate(&s, |r| last = r.q[0]);
        (outcome.ticks, last)
    } else {
        let mut sink = Drop { last: 0.0 };
        let end = run_chain(&s, &FaultPlan::empty(), &ChainModel::for_scenario(&s), &mut sink);
        (end.ticks, sink.last)
    };
    println!("{name}: {ticks} ticks, q1 at the end {last}");
    ExitCode::SUCCESS
}
