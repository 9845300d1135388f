//! `observer-proc`: the high-gain state observer of a run (docs/processes.md step 5).
//!
//! ```text
//! observer-proc --run ID [--scenario NAME|FILE] [--duration S] [--mode realtime|lockstep]
//!               [--priority N] [--cpu C] [--mlock] [--timer-slack-ns NS]
//! ```
//!
//! On measurement `k`: `ObserverStage::update(y_k, applied_u + applied_eta)` and publish
//! estimate `k` (with the measurement's receive time and the update's compute time). An
//! invalid measurement (wrong joint count, not finite, seq not progressing) is skipped and
//! counted. Exits on the plant's `Control::stop`/`Abort` or SIGINT/SIGTERM with a summary.
//!
//! Exit codes: 0 stopped/aborted/terminated, 1 run failure (IPC error, or the plant vanished
//! without a stop), 2 bad arguments or scenario.

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use nmpc_core::model::TwoLinkArm;
use nmpc_core::stages::ObserverStage;
use nmpc_core::{Scenario, JOINTS};
use nmpc_msgs::{
    Control, Estimate, Measurement, Publisher, RunId, Subscriber, SubscriberOptions, WaitCtx,
};
use nmpc_node::follower::{self, follow, FollowerPorts, FollowerStats, Step};
use nmpc_node::wire::{self, SeqTracker, SeqVerdict};
use nmpc_node::{NodeArgs, EXIT_USAGE};
use tracing::{error, info, warn};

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

/// The observer's per-tick work, a pure function of its state and the measurement.
struct Observer {
    stage: ObserverStage<JOINTS, TwoLinkArm>,
    seq: SeqTracker,
}

impl Observer {
    fn new(s: &Scenario) -> Self {
        Self {
            stage: ObserverStage::new(s),
            seq: SeqTracker::new(),
        }
    }

    /// Measurement `k` -> estimate `k`. `clock` reads CLOCK_MONOTONIC ns (a parameter so that
    /// tests can fake it).
    fn step(
        &mut self,
        m: &Measurement,
        received_ns: u64,
        mut clock: impl FnMut() -> u64,
    ) -> Step<Estimate> {
        let Ok(input) = wire::observer_input(m) else {
            return Step::Invalid;
        };
        let missed = match self.seq.accept(m.header.seq) {
            SeqVerdict::Stale => return Step::Stale,
            SeqVerdict::Next => 0,
            // Issue for later: across a gap the observer integrates one step from an older y;
            // it should keep predicting over the missing ticks instead.
            SeqVerdict::Gap { missed } => missed,
        };
        let start = clock();
        let x = self.stage.update(&input.y, &input.u_eta);
        let compute_ns = clock().saturating_sub(start);
        Step::Publish {
            output: wire::estimate(
                m.header.seq,
                m.header.sample_time_ns,
                &x,
                received_ns,
                compute_ns,
            ),
            compute_ns,
            missed,
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    nmpc_node::init_logging();
    let scenario = nmpc_node::scenario_or_exit(&args.node, "observer");
    let run_id = match args.node.run_id() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("observer: error: {e:#}");
            return ExitCode::from(EXIT_USAGE as u8);
        }
    };
    // Before the node, so that mlockall covers its shared memory. Kept alive for the run.
    let _rt = args.node.apply_rt("observer");
    match run(&scenario, &run_id) {
        Ok(code) => code,
        Err(e) => {
            error!("observer: run failed: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(scenario: &Scenario, run_id: &RunId) -> Result<ExitCode> {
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
    let mut observer = Observer::new(scenario);
    let mut stats = FollowerStats::default();
    info!(
        "observer: run {run_id}, scenario {}: waiting for measurements",
        scenario.source
    );

    let allocs_before = nmpc_rt::allocations();
    let end = follow(&ports, &mut stats, |m, received_ns| {
        observer.step(m, received_ns, nmpc_rt::now_ns)
    });
    let loop_allocs = nmpc_rt::allocations() - allocs_before;

    let code = match &end {
        Ok(end) => {
            if end.exit_code() == 0 {
                info!("observer: {end}");
            } else {
                warn!("observer: {end}");
            }
            ExitCode::from(end.exit_code())
        }
        Err(e) => {
            error!("observer: IPC failure: {e}");
            ExitCode::FAILURE
        }
    };
    info!(
        "observer: summary: {}; allocations in loop {loop_allocs}",
        stats.summary()
    );
    Ok(code)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::Vector;
    use nmpc_node::wire::AppliedTick;

    fn scenario() -> Scenario {
        Scenario::load(nmpc_core::DEFAULT_SCENARIO).unwrap()
    }

    fn fake_clock() -> impl FnMut() -> u64 {
        let mut t = 1_000;
        move || {
            t += 250;
            t
        }
    }

    #[test]
    fn steps_like_the_stage_and_stamps_the_estimate() {
        let s = scenario();
        let mut obs = Observer::new(&s);
        let mut reference = ObserverStage::new(&s);
        let prev = AppliedTick {
            u: Vector::<JOINTS>::new(2.7e7, -3.0),
            eta: Vector::<JOINTS>::new(0.5, 0.25),
            seq: 0,
            held: false,
        };
        for k in 0..3u64 {
            let y = Vector::<JOINTS>::new(1e-3 * k as f64, -2e-3 * k as f64);
            let applied = if k == 0 { AppliedTick::none() } else { prev };
            let m = wire::measurement(k, k * 100_000, &y, &applied);
            let Step::Publish {
                output,
                compute_ns,
                missed,
            } = obs.step(&m, 42, fake_clock())
            else {
                panic!("tick {k} not handled");
            };
            let x = reference.update(&y, &(applied.u + applied.eta));
            let back = wire::observer_state(&output).unwrap();
            assert_eq!(back, x);
            assert_eq!(back.q.map(f64::to_bits), x.q.map(f64::to_bits));
            assert_eq!(
                (output.header.seq, output.header.sample_time_ns),
                (k, k * 100_000)
            );
            assert_eq!(
                (output.measurement_received_ns, output.compute_ns),
                (42, 250)
            );
            assert_eq!((compute_ns, missed), (250, 0));
        }
    }

    #[test]
    fn skips_invalid_and_stale_measurements_and_counts_gaps() {
        let s = scenario();
        let mut obs = Observer::new(&s);
        let zero = Vector::<JOINTS>::zeros();
        let m0 = wire::measurement(0, 0, &zero, &AppliedTick::none());
        assert!(matches!(
            obs.step(&m0, 0, fake_clock()),
            Step::Publish { .. }
        ));
        assert_eq!(obs.step(&m0, 0, fake_clock()), Step::Stale);
        let mut bad = wire::measurement(1, 0, &zero, &AppliedTick::none());
        bad.y[0] = f64::NAN;
        assert_eq!(obs.step(&bad, 0, fake_clock()), Step::Invalid);
        // The invalid one did not consume seq 1; seq 3 then misses 1 and 2.
        let m3 = wire::measurement(3, 0, &zero, &AppliedTick::none());
        assert!(matches!(
            obs.step(&m3, 0, fake_clock()),
            Step::Publish { missed: 2, .. }
        ));
    }
}
