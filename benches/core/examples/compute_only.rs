//! The compute-only yardstick of `launch simulate`, as a whole process: loads a scenario
//! (the default one, or the name given as the only argument), simulates it once and drops
//! every row (no assessment, no CSV, no report), then prints the tick count and the last
//! angle so that nothing of the work can be optimised away.
//!
//! Timed from outside beside `launch simulate --no-plots`, the difference is what the
//! process spends on its outputs:
//!
//! ```text
//! cargo build --release --manifest-path benches/core/Cargo.toml --example compute_only
//! /usr/bin/time -v benches/core/target/release/examples/compute_only
//! ```

use std::process::ExitCode;

use nmpc_core::{simulate, Scenario, DEFAULT_SCENARIO};

fn main() -> ExitCode {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| DEFAULT_SCENARIO.into());
    let s = match Scenario::load(&name) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let mut last = 0.0;
    let outcome = simulate(&s, |r| last = r.q[0]);
    println!("{name}: {} ticks, q1 at the end {last}", outcome.ticks);
    ExitCode::SUCCESS
}
