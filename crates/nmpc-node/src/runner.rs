//! The one runner of the observer's and the controller's processes: from the command line to
//! the summary line, around a [`FollowerTask`]. A binary is its `Args` and one call:
//!
//! ```ignore
//! fn main() -> ExitCode {
//!     let args = Args::parse();
//!     nmpc_node::runner::run_follower(&args.node, ObserverTask::new)
//! }
//! ```
//!
//! In order: logging; the scenario and the task's faults (exit 2 on a bad one); the
//! real-time setup, before the node, so that `mlockall` covers its shared memory; the node
//! and the role's ports in the topology's order (`nmpc_core::topology::ports_of`: the output,
//! the input, a restarted controller's measurements, control last); the follower loop
//! ([`crate::follower::follow`]); the end and the summary.

use std::cell::RefCell;
use std::process::ExitCode;

use nmpc_core::faults::TickFaults;
use nmpc_core::topology::When;
use nmpc_core::Role;
use nmpc_core::Scenario;
use nmpc_msgs::{
    FaultOrder, Measurement, Message, Publisher, RunId, Subscriber, SubscriberOptions, WaitCtx,
};
use tracing::{error, info};

use crate::follower::{self, follow_with, FollowerPorts, FollowerStats};
use crate::orders::Orders;
use crate::tasks::FollowerTask;
use crate::{NodeArgs, EXIT_USAGE};

/// What every loop process has once its command line is read: the scenario (alive for the
/// whole process), its own faults, the run id and the real-time setup (kept for the run).
pub struct Started {
    /// The validated scenario (with `--duration` applied).
    pub scenario: &'static Scenario,
    /// The faults this process injects itself.
    pub faults: TickFaults,
    /// The run.
    pub run_id: RunId,
    /// The real-time setup, applied before any node so that `mlockall` covers its shared
    /// memory; dropping it undoes nothing, keep it for the run.
    pub rt: nmpc_rt::RtReport,
    /// A restarted process's CPU, left out of [`Started::rt`]: taken once its node and ports
    /// are set up ([`join_loop_cpu`]), so that the set-up (the segments mapped and locked,
    /// tens of ms) runs where the launcher started it, off the loop's CPU, yet at its FIFO
    /// priority (at normal priority, beside the monitor and the launcher busy with the
    /// respawn, it took 170 ms instead of 35). `None` at a first start (all of it applied).
    pub join: Option<nmpc_rt::RtConfig>,
}

/// Takes the CPU a restarted process deferred ([`Started::join`]), logging a refusal.
pub fn join_loop_cpu(who: &str, join: Option<&nmpc_rt::RtConfig>) {
    if let Some(cfg) = join {
        nmpc_rt::apply(cfg).log(who);
    }
}

/// The start every loop process shares: logging, the scenario and `process`'s faults, the run
/// id, then the real-time setup. A bad scenario, plan or run id ends the process with
/// [`EXIT_USAGE`] (the error named on stderr).
pub fn start(args: &NodeArgs, process: Role) -> Result<Started, ExitCode> {
    nmpc_msgs::capture_termination_signals();
    crate::init_logging();
    let who = process.name();
    crate::leave_loop_cpu_on_panic(who);
    let scenario: &'static Scenario = Box::leak(Box::new(crate::scenario_or_exit(args, who)));
    let faults = crate::tick_faults_or_exit(args, scenario, process);
    let run_id = match args.run_id() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("{who}: error: {e:#}");
            return Err(ExitCode::from(EXIT_USAGE));
        }
    };
    let (rt, join) = if args.restarted && args.cpu.is_some() {
        let mut early = args.rt_config();
        let join = nmpc_rt::RtConfig {
            core: early.core.take(),
            ..nmpc_rt::RtConfig::default()
        };
        let rt = nmpc_rt::apply(&early);
        rt.log(who);
        nmpc_msgs::set_spin_yields(args.wake.spin_yields);
        (rt, Some(join))
    } else {
        (args.apply_rt(who), None)
    };
    Ok(Started {
        scenario,
        faults,
        run_id,
        rt,
        join,
    })
}

/// Runs the process of task `T`, built by `make(scenario, its faults, restarted)`, and returns
/// its exit code (docs/processes.md: 0 stopped, aborted or terminated; 1 a run failure or a
/// plant that vanished without a stop; 2 bad arguments, scenario or fault plan; 3 its shared
/// memory or ports could not be set up or used).
///
/// The scenario lives as long as the process (the task may borrow it).
pub fn run_follower<T: FollowerTask>(
    args: &NodeArgs,
    make: impl FnOnce(&'static Scenario, TickFaults, bool) -> T,
) -> ExitCode {
    let started = match start(args, T::ROLE) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let who = T::ROLE.name();
    let task = make(started.scenario, started.faults.clone(), args.restarted);
    match drive(task, &started, args) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            error!("{who}: run failed: {}", crate::chain_text(&e));
            ExitCode::from(crate::run_failure_code(&e))
        }
    }
}

/// What ended a follower's run early: its shared memory or ports (3, the machine's).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A node, port or wait could not be set up or used.
    #[error(transparent)]
    Ipc(#[from] nmpc_msgs::IpcError),
}

fn drive<T: FollowerTask>(task: T, started: &Started, args: &NodeArgs) -> Result<u8, RunError> {
    let (scenario, run_id) = (started.scenario, &started.run_id);
    let who = T::ROLE.name();
    // A stop during the set-up is seen by the first wait, not as a failed set-up.
    let setting_up = nmpc_msgs::DeferTermination::now();
    let node = nmpc_msgs::create_node(run_id, who)?;
    let topics = run_id.topics();
    let output = Publisher::<T::Out>::create(&node, &topics)?;
    let input = Subscriber::<T::In>::create_for(&node, &topics, T::ROLE)?;
    // A subscription the topology gives this role only when restarted: a restarted
    // controller's measurements (what the plant applied).
    let applied = match Measurement::TOPIC.link().subscription(T::ROLE) {
        Some(s) if s.when == When::Restarted && args.restarted => {
            Some(Subscriber::<Measurement>::create(
                &node,
                &topics,
                SubscriberOptions {
                    buffer_size: s.depth,
                    history_request: s.history,
                },
            )?)
        }
        _ => None,
    };
    let orders_sub = Subscriber::<FaultOrder>::create_for(&node, &topics, T::ROLE)?;
    let control = Subscriber::create_for(&node, &topics, T::ROLE)?;
    let ctx = WaitCtx::new()?;
    let waiter = ctx.waiter(&[input.listener(), control.listener()])?;
    // A restarted process has made its node and ports where the launcher started it; it
    // joins the loop's CPU now. (Its input's connection is left to its first receive: a
    // subscriber connected early would fill its buffer with estimates gone stale before its
    // first tick, and the restarted controller would work through them for good.)
    join_loop_cpu(who, started.join.as_ref());
    drop(setting_up);
    let ports = FollowerPorts {
        input: &input,
        control: &control,
        output: &output,
        waiter: &waiter,
    };
    let wake = args.wake.stage();
    let restart = if args.restarted {
        format!(" (restarted: {})", task.restart_note())
    } else {
        String::new()
    };
    info!(
        "{who}: run {run_id}, scenario {}, wake {wake}{restart}: waiting for {}s",
        scenario.source,
        T::In::TOPIC.name()
    );

    let mut latest: Option<Measurement> = None;
    let mut stats = FollowerStats::default();
    let mut orders = Orders::new(T::ROLE, scenario.h);
    let mut leak = crate::test_leak::TestLeak::from_env(who, scenario.h);
    // The step and the order poll both reach the task; never at once (a flag check).
    let task = RefCell::new(task);
    let allocs_before = nmpc_rt::allocations();
    let end = follow_with(
        &ports,
        &mut stats,
        &wake,
        |x, received_ns, start| {
            let mut task = task.borrow_mut();
            if task.wants_applied() {
                if let Some(sub) = &applied {
                    // Once, with the first input: the newest measurement wins.
                    while let Ok(Some(m)) = sub.try_recv() {
                        latest = Some(m);
                    }
                }
            }
            task.step(x, received_ns, start, latest.as_ref(), &mut nmpc_rt::now_ns)
        },
        |seq| {
            if let (Some(l), Some(s)) = (&mut leak, seq) {
                l.after(s);
            }
            // Once every 100 ticks, after the tick's output: the hand faults' orders.
            if orders.due(seq) {
                let mut task = task.borrow_mut();
                while let Ok(Some(o)) = orders_sub.try_recv() {
                    orders.merge(&o, task.faults_mut(), seq.unwrap_or(0));
                }
            }
        },
    );
    let end_hygiene = nmpc_rt::Hygiene::at_loop_end();
    // Out of the loop: the rest (its summary, its ports' and node's teardown, the exit's
    // unmapping of its locked memory) off the loop's CPU and below the stages' priority.
    crate::leave_loop_cpu(who);
    let after_warmup = stats.warm.map(|w| end_hygiene.since(&w));
    let task = task.into_inner();
    let loop_allocs = end_hygiene.allocations - allocs_before;
    let code = follower::log_end(who, &end);
    info!(
        "{who}: summary: {}; {}; {}; allocations in loop {loop_allocs}; {}",
        stats.summary(),
        task.summary(),
        orders.summary(),
        crate::hygiene_words(after_warmup.as_ref()),
    );
    crate::log_trapped_allocation(who);
    crate::write_loop_hygiene(
        who,
        args.hygiene_out.as_deref(),
        after_warmup.as_ref(),
        stats.handled.saturating_sub(stats.warm_handled),
    );
    Ok(code)
}
