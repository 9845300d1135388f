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
//! Exit codes: 0 stopped/aborted/terminated, 1 run failure (IPC error, or the observer vanished
//! without a stop), 2 bad arguments or scenario.

use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use nmpc_core::model::TwoLinkArm;
use nmpc_core::stages::ControllerStage;
use nmpc_core::{Scenario, JOINTS};
use nmpc_msgs::{
    Command, Control, Estimate, Publisher, RunId, Subscriber, SubscriberOptions, WaitCtx,
};
use nmpc_node::follower::{self, follow, FollowerPorts, FollowerStats, Step};
use nmpc_node::wire::{self, SeqTracker, SeqVerdict};
use nmpc_node::{NodeArgs, EXIT_USAGE};
use tracing::{error, info, warn};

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

/// The controller's per-tick work, a pure function of its state and the estimate.
struct Controller<'s> {
    scenario: &'s Scenario,
    stage: ControllerStage<JOINTS, TwoLinkArm>,
    seq: SeqTracker,
}

impl<'s> Controller<'s> {
    fn new(scenario: &'s Scenario) -> Self {
        Self {
            scenario,
            stage: ControllerStage::new(scenario),
            seq: SeqTracker::new(),
        }
    }

    /// Estimate `k` -> command `k`. `clock` reads CLOCK_MONOTONIC ns (a parameter so that
    /// tests can fake it).
    fn step(
        &mut self,
        e: &Estimate,
        received_ns: u64,
        mut clock: impl FnMut() -> u64,
    ) -> Step<Command> {
        let Ok(x) = wire::observer_state(e) else {
            return Step::Invalid;
        };
        let k = e.header.seq;
        let missed = match self.seq.accept(k) {
            SeqVerdict::Stale => return Step::Stale,
            SeqVerdict::Next => 0,
            SeqVerdict::Gap { missed } => missed,
        };
        let start = clock();
        let out = self.stage.update(k, self.scenario.time_of(k), &x);
        let compute_ns = clock().saturating_sub(start);
        Step::Publish {
            output: wire::command(k, e.header.sample_time_ns, &out, received_ns, compute_ns),
            compute_ns,
            missed,
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    nmpc_node::init_logging();
    let scenario = nmpc_node::scenario_or_exit(&args.node, "controller");
    let run_id = match args.node.run_id() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("controller: error: {e:#}");
            return ExitCode::from(EXIT_USAGE as u8);
        }
    };
    // Before the node, so that mlockall covers its shared memory. Kept alive for the run.
    let _rt = args.node.apply_rt("controller");
    match run(&scenario, &run_id) {
        Ok(code) => code,
        Err(e) => {
            error!("controller: run failed: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(scenario: &Scenario, run_id: &RunId) -> Result<ExitCode> {
    let node = nmpc_msgs::create_node(run_id, "controller")?;
    let topics = run_id.topics();
    let commands = Publisher::<Command>::create(&node, &topics)?;
    // Every estimate, in order (see FOLLOWER_BUFFER).
    let estimates = Subscriber::<Estimate>::create(&node, &topics, follower::input_options())?;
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
    let mut controller = Controller::new(scenario);
    let mut stats = FollowerStats::default();
    info!(
        "controller: run {run_id}, scenario {}: waiting for estimates",
        scenario.source
    );

    let allocs_before = nmpc_rt::allocations();
    let end = follow(&ports, &mut stats, |e, received_ns| {
        controller.step(e, received_ns, nmpc_rt::now_ns)
    });
    let loop_allocs = nmpc_rt::allocations() - allocs_before;

    let code = match &end {
        Ok(end) => {
            if end.exit_code() == 0 {
                info!("controller: {end}");
            } else {
                warn!("controller: {end}");
            }
            ExitCode::from(end.exit_code())
        }
        Err(e) => {
            error!("controller: IPC failure: {e}");
            ExitCode::FAILURE
        }
    };
    info!(
        "controller: summary: {}; allocations in loop {loop_allocs}",
        stats.summary()
    );
    Ok(code)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::observer::ObserverState;
    use nmpc_core::Vector;

    fn fake_clock() -> impl FnMut() -> u64 {
        let mut t = 0;
        move || {
            t += 100;
            t
        }
    }

    fn x(a: f64) -> ObserverState<JOINTS> {
        ObserverState {
            q: Vector::<JOINTS>::new(0.1 + a, 0.1 - a),
            v: Vector::<JOINTS>::new(a, 2.0 * a),
        }
    }

    #[test]
    fn steps_like_the_stage_at_t_k_from_the_tick_index() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = Controller::new(&s);
        let mut reference = ControllerStage::new(&s);
        for k in 0..4u64 {
            // A header time that disagrees with k h: the controller must not use it.
            let e = wire::estimate(k, 12_345 + k, &x(1e-3 * k as f64), 9, 0);
            let Step::Publish { output, missed, .. } = c.step(&e, 77, fake_clock()) else {
                panic!("tick {k} not handled");
            };
            let out = reference.update(k, s.time_of(k), &x(1e-3 * k as f64));
            let (u, eta) = wire::gate_input(&output).unwrap();
            assert_eq!(u.map(f64::to_bits), out.torque.u.map(f64::to_bits));
            assert_eq!(eta.map(f64::to_bits), out.eta.map(f64::to_bits));
            assert_eq!(output.header.seq, k);
            assert_eq!(output.header.sample_time_ns, 12_345 + k);
            assert_eq!((output.estimate_received_ns, output.compute_ns), (77, 100));
            assert_eq!(missed, 0);
        }
    }

    #[test]
    fn clip_mask_and_skips() {
        let s = Scenario::load("paper-disturbance-integral").unwrap();
        let mut c = Controller::new(&s);
        let e0 = wire::estimate(0, 0, &x(0.0), 0, 0);
        let Step::Publish { output, .. } = c.step(&e0, 0, fake_clock()) else {
            panic!("tick 0 not handled");
        };
        // No torque limit in this scenario: nothing is ever clipped.
        assert_eq!(output.clipped_mask, 0);
        let text = nmpc_core::scenario::BUILTIN
            .iter()
            .find(|(n, _)| *n == "paper-disturbance-integral")
            .unwrap()
            .1
            .replace(
                "horizon_s = 1e-3",
                "horizon_s = 1e-3\ntorque_limit_n_m = [500.0, 1e9]",
            );
        let limited = Scenario::from_toml(&text, "limited").unwrap();
        let mut c2 = Controller::new(&limited);
        let Step::Publish { output, .. } = c2.step(&e0, 0, fake_clock()) else {
            panic!("tick 0 not handled");
        };
        // The first torque is about 2.7e7 N m on joint 1: clipped to the limit there only.
        assert_eq!(output.clipped_mask, 0b01, "{output:?}");
        assert_eq!(output.u[0].abs(), 500.0);
        assert_eq!(c.step(&e0, 0, fake_clock()), Step::Stale);
        let mut bad = wire::estimate(1, 0, &x(0.0), 0, 0);
        bad.vhat[1] = f64::INFINITY;
        assert_eq!(c.step(&bad, 0, fake_clock()), Step::Invalid);
        let e2 = wire::estimate(2, 0, &x(0.0), 0, 0);
        assert!(matches!(
            c.step(&e2, 0, fake_clock()),
            Step::Publish { missed: 1, .. }
        ));
    }
}
