//! The loop of a process that follows the plant (observer, controller): on every input sample
//! of tick `k` (measurement, estimate) run one pure step and publish its output of tick `k`
//! (estimate, command), until the plant's `Control::stop`/`Abort` or a termination request.
//!
//! One [`Waiter`] holds both listeners (input and control). It is used through
//! [`Waiter::wait_until`] rather than `recv_until(input)`, which would drain a control
//! notification while looking only at the input subscriber. Each wake-up drains the input
//! subscriber first (every sample in order: the stages need every tick), then the control one.
//! The subscribers are drained once before the first wait, and on the plant's `Start` (sent
//! once every peer is there, ahead of tick 0) the input and output ports set up their
//! connections, so that tick 0 does not pay for them. No logging inside [`follow`]; no
//! allocation of its own (the wait is an epoll of `nmpc_msgs`, not iceoryx2's WaitSet, which
//! allocated on every wake-up). iceoryx2 0.10's sample loan still allocates in each publish:
//! counted apart ([`nmpc_rt::foreign`]); the summary's `after the warm-up` figures say how
//! many.

use core::fmt;

use nmpc_msgs::{
    sleep_until_or_terminated, spin_until_available, Control, Header, IpcError, Message, Publisher,
    Subscriber, WaitEvent, Waiter,
};
use nmpc_rt::now_ns;

use crate::latency::LatencyStats;
use crate::pacing::{Schedule, StageWake, Wake};
pub use crate::tasks::Step;
use crate::wire::{control_event, ControlEvent};

/// Depth of a follower's input buffer (the topology's: why every tick, in order, see
/// [`nmpc_core::topology::FOLLOWER_BUFFER`]).
pub use nmpc_core::topology::FOLLOWER_BUFFER;

/// How long one wait lasts when nothing arrives (then the loop checks whether its publisher is
/// gone, and waits again). Not a poll: the wait ends at once on a notification.
pub const IDLE_WAIT_NS: u64 = 1_000_000_000;

/// The ports of a follower (all created before the loop).
pub struct FollowerPorts<'a, 'w, In: Message, Out: Message> {
    /// The input topic (measurement or estimate).
    pub input: &'a Subscriber<In>,
    /// The run's control topic.
    pub control: &'a Subscriber<Control>,
    /// The output topic (estimate or command).
    pub output: &'a Publisher<Out>,
    /// A waiter with `input` and `control`'s listeners attached.
    pub waiter: &'a Waiter<'w>,
}

/// How a follower's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FollowerEnd {
    /// The plant's `Control::stop` after `n_ticks` ticks.
    Stopped {
        /// Ticks the plant completed.
        n_ticks: u64,
    },
    /// The plant's `Control::abort` (the run failed elsewhere).
    Aborted {
        /// Ticks the plant completed.
        n_ticks: u64,
    },
    /// SIGINT/SIGTERM.
    Terminated,
    /// The plant (the control topic's publisher) went away without a stop, after the run had
    /// started. A vanished *input* publisher is not an end: a killed observer (or controller)
    /// may be respawned, and its followers wait for it.
    PublisherGone,
}

impl FollowerEnd {
    /// 0 for a stop, an abort (the failure is the plant's to report) or a termination; 1 when
    /// the plant vanished without a stop.
    pub fn exit_code(&self) -> u8 {
        match self {
            FollowerEnd::PublisherGone => crate::EXIT_FAILED,
            _ => crate::EXIT_OK,
        }
    }
}

impl fmt::Display for FollowerEnd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FollowerEnd::Stopped { n_ticks } => {
                write!(f, "stopped by the plant after {n_ticks} ticks")
            }
            FollowerEnd::Aborted { n_ticks } => {
                write!(f, "aborted by the plant after {n_ticks} ticks")
            }
            FollowerEnd::Terminated => write!(f, "termination requested"),
            FollowerEnd::PublisherGone => write!(f, "the plant is gone without a stop"),
        }
    }
}

/// Logs how a follower's loop ended (info for a normal end, warn for a vanished plant, error
/// for an IPC failure) and returns the process exit code.
pub fn log_end(who: &str, end: &Result<FollowerEnd, IpcError>) -> u8 {
    match end {
        Ok(end) if end.exit_code() == 0 => {
            tracing::info!("{who}: {end}");
            0
        }
        Ok(end) => {
            tracing::warn!("{who}: {end}");
            end.exit_code()
        }
        Err(e) => {
            tracing::error!("{who}: IPC failure: {e}");
            1
        }
    }
}

/// What a follower counted.
#[derive(Debug, Clone, Default)]
pub struct FollowerStats {
    /// Inputs handled (outputs published).
    pub handled: u64,
    /// Invalid inputs skipped.
    pub invalid: u64,
    /// Stale inputs skipped.
    pub stale: u64,
    /// Outputs withheld (drop faults, a restart's first input).
    pub withheld: u64,
    /// Warm-up rounds answered.
    pub warmup: u64,
    /// Inputs of skipped ticks answered for the record only ([`Step::Record`]).
    pub unanswered: u64,
    /// Waits that fell back to the input's event (clock or spin: the input was not there by
    /// the end of the spin).
    pub fallbacks: u64,
    /// Input ticks that never arrived (gaps in the seqs).
    pub missed: u64,
    /// Control messages with an unknown command.
    pub unknown_control: u64,
    /// The plant's `Start`, once seen.
    pub start: Option<Control>,
    /// When the `Start` was received (CLOCK_MONOTONIC ns) and how long setting up the
    /// connections then took, ns.
    pub start_received_ns: u64,
    /// See [`FollowerStats::start_received_ns`].
    pub connect_ns: u64,
    /// Compute time of the step, ns.
    pub compute: LatencyStats,
    /// The process's allocations and page faults when the first input of a tick (not a
    /// warm-up round's) came: the loop after it must add none.
    pub warm: Option<nmpc_rt::Hygiene>,
    /// [`FollowerStats::handled`] when [`FollowerStats::warm`] was taken.
    pub warm_handled: u64,
}

impl FollowerStats {
    /// The summary line's body.
    pub fn summary(&self) -> String {
        let start = match &self.start {
            Some(c) => format!(
                "start seen {:.1} ms before tick 0, connections set up in {:.1} us",
                c.t0_ns.saturating_sub(self.start_received_ns) as f64 / 1e6,
                self.connect_ns as f64 / 1e3
            ),
            None => "no start seen".to_string(),
        };
        format!(
            "{} handled, {} invalid skipped, {} stale skipped, {} withheld, {} input tick(s) missed, {} skipped tick(s) recorded, {} warm-up round(s), {} wait(s) fell back to the event, {} unknown control message(s); compute {}; {start}",
            self.handled, self.invalid, self.stale, self.withheld, self.missed, self.unanswered, self.warmup, self.fallbacks, self.unknown_control, self.compute
        )
    }
}

/// Runs `step` on one input and publishes what it made.
fn handle<In: Message, Out: Message>(
    ports: &FollowerPorts<'_, '_, In, Out>,
    stats: &mut FollowerStats,
    last: &mut Option<Header>,
    input: &In,
    step: &mut impl FnMut(&In, u64, Option<&Control>) -> Step<Out>,
) -> Result<(), IpcError> {
    let received_ns = now_ns();
    // The warm-up ends at the first run tick after the start (whose connections allocate):
    // a run tick may overtake the start on another topic.
    if stats.warm.is_none() && stats.start.is_some() && input.header().is_run_tick() {
        stats.warm = Some(nmpc_rt::Hygiene::at_warm_up());
        stats.warm_handled = stats.handled;
    }
    *last = Some(*input.header());
    match step(input, received_ns, stats.start.as_ref()) {
        Step::Publish {
            output,
            compute_ns,
            missed,
        } => {
            // A skipped tick's output is for the record: nobody waits for it.
            if output.header().is_skipped() {
                ports.output.publish_quiet(&output)?;
            } else {
                ports.output.publish(&output)?;
            }
            stats.handled += 1;
            stats.missed += missed;
            stats.compute.record(compute_ns);
        }
        Step::WarmUp(output) => {
            ports.output.publish(&output)?;
            stats.warmup += 1;
        }
        Step::Invalid => stats.invalid += 1,
        Step::Stale => stats.stale += 1,
        Step::Withheld => stats.withheld += 1,
        Step::Record(output) => {
            ports.output.publish_quiet(&output)?;
            stats.unanswered += 1;
        }
    }
    Ok(())
}

/// How long a stopped follower waits for the inputs of the ticks the plant completed.
pub const FINISH_WAIT_NS: u64 = 200_000_000;

/// After the plant's stop after `n_ticks` ticks: handles the inputs still coming for ticks
/// below `n_ticks` (the stage before this one may be finishing its last one), for at most
/// [`FINISH_WAIT_NS`], so that every completed tick has its output on the topic.
fn finish_inputs<In: Message, Out: Message>(
    ports: &FollowerPorts<'_, '_, In, Out>,
    stats: &mut FollowerStats,
    last: &mut Option<Header>,
    n_ticks: u64,
    step: &mut impl FnMut(&In, u64, Option<&Control>) -> Step<Out>,
) -> Result<(), IpcError> {
    let until = now_ns().saturating_add(FINISH_WAIT_NS);
    let done = |last: &Option<Header>| {
        n_ticks == 0 || last.is_some_and(|h| h.is_run_tick() && h.seq.saturating_add(1) >= n_ticks)
    };
    while !done(last) && now_ns() < until {
        match ports.input.try_recv()? {
            Some(input) => handle(ports, stats, last, &input, step)?,
            None if ports.input.publisher_count() == 0 => break,
            None => std::thread::sleep(std::time::Duration::from_micros(100)),
        }
    }
    Ok(())
}

/// Takes the control messages at hand: the start (its connections set up, its schedule
/// kept), or the end a stop or an abort makes.
fn take_controls<In: Message, Out: Message>(
    ports: &FollowerPorts<'_, '_, In, Out>,
    stats: &mut FollowerStats,
    last: &mut Option<Header>,
    schedule: &mut Option<Schedule>,
    step: &mut impl FnMut(&In, u64, Option<&Control>) -> Step<Out>,
) -> Result<Option<FollowerEnd>, IpcError> {
    if stats.start.is_none() {
        // Before the start (the warm-up's, where set-up may allocate): connect to the
        // plant's control publisher now, not at the next idle wait, which inputs that never
        // run dry put off to the run's end.
        ports.control.connect()?;
    }
    while let Some(c) = ports.control.try_recv()? {
        match control_event(&c) {
            ControlEvent::Start => {
                // Once, before tick 0 (and its warm-up rounds): every peer is there now, so set
                // up the connections that the first round would pay for.
                let t = now_ns();
                ports.input.connect()?;
                ports.output.connect()?;
                stats.start_received_ns = t;
                stats.connect_ns = now_ns().saturating_sub(t);
                *schedule = Some(Schedule::of_start(&c));
                stats.start = Some(c);
                if stats.warm.is_none() && last.is_some_and(|h| h.is_run_tick()) {
                    stats.warm = Some(nmpc_rt::Hygiene::at_warm_up());
                    stats.warm_handled = stats.handled;
                }
            }
            ControlEvent::Stop { n_ticks } => {
                // Answer every tick the plant completed before leaving: its last input may
                // still be on its way (the stage before this one finishing it too).
                finish_inputs(ports, stats, last, n_ticks, step)?;
                return Ok(Some(FollowerEnd::Stopped { n_ticks }));
            }
            ControlEvent::Abort { n_ticks } => return Ok(Some(FollowerEnd::Aborted { n_ticks })),
            ControlEvent::Unknown => stats.unknown_control += 1,
        }
    }
    Ok(None)
}

/// Runs the follower loop: `step(input, received_ns, start)` for every input sample
/// (`start`: the plant's `Control::start` once seen), publishing what it returns, until a
/// stop, an abort, a termination request or a vanished plant.
///
/// `wake` says how it waits for the next input once nothing is pending: with
/// [`Wake::Clock`] in a realtime run it sleeps until the next input
/// is due (from the `Start`'s schedule) minus the lead, then polls for up to `spin_ns` (not at
/// all when that release time has passed already: a stage behind the schedule does not hold
/// its CPU); with [`Wake::Event`] it polls for up to `spin_ns` at
/// once. Then (and before the `Start`, and in lockstep) it blocks on the input's and the
/// control's events.
///
/// The outputs of skipped ticks are published without a notification (nobody waits for them:
/// the reader takes them with the next notified one), so that a burst of them wakes nobody.
pub fn follow<In: Message, Out: Message>(
    ports: &FollowerPorts<'_, '_, In, Out>,
    stats: &mut FollowerStats,
    wake: &StageWake,
    step: impl FnMut(&In, u64, Option<&Control>) -> Step<Out>,
) -> Result<FollowerEnd, IpcError> {
    follow_with(ports, stats, wake, step, |_| {})
}

/// [`follow`], calling `between(last input's seq)` once the inputs at hand are answered and
/// before the wait for the next (outside the tick's critical path): where a follower looks
/// for its hand faults' orders.
pub fn follow_with<In: Message, Out: Message>(
    ports: &FollowerPorts<'_, '_, In, Out>,
    stats: &mut FollowerStats,
    wake: &StageWake,
    mut step: impl FnMut(&In, u64, Option<&Control>) -> Step<Out>,
    mut between: impl FnMut(Option<u64>),
) -> Result<FollowerEnd, IpcError> {
    let mut started = false;
    let mut idle = false;
    let mut schedule: Option<Schedule> = None;
    // The header of the last input, and the due time whose release and spin were spent.
    let mut last: Option<Header> = None;
    let mut released_for: Option<u64> = None;
    loop {
        while let Some(input) = ports.input.try_recv()? {
            started = true;
            handle(ports, stats, &mut last, &input, &mut step)?;
            // Until the start is seen, the control topic after every input: inputs that never
            // run dry (lockstep, the stages sharing a CPU) would hold it off to the run's end.
            if stats.start.is_none() {
                if let Some(end) = take_controls(ports, stats, &mut last, &mut schedule, &mut step)?
                {
                    return Ok(end);
                }
            }
        }
        if let Some(end) = take_controls(ports, stats, &mut last, &mut schedule, &mut step)? {
            return Ok(end);
        }
        started |= stats.start.is_some();
        between(last.map(|h| h.seq));
        if idle && started && ports.control.publisher_count() == 0 {
            return Ok(FollowerEnd::PublisherGone);
        }
        // Nothing pending: wait for the next input, by the clock and a spin first if asked.
        let clock = match (wake.wake, &schedule) {
            (Wake::Clock, Some(s)) if s.realtime => Some(s.next_due_ns(last.as_ref())),
            _ => None,
        };
        let due = clock.unwrap_or_else(|| last.map_or(0, |h| h.seq));
        if (clock.is_some() || wake.spin_ns > 0) && released_for != Some(due) {
            released_for = Some(due);
            let now = now_ns();
            let mut spin_until = now.saturating_add(wake.spin_ns);
            if let Some(due_ns) = clock {
                let release = due_ns.saturating_sub(wake.lead_ns);
                if release > now {
                    if sleep_until_or_terminated(release) {
                        return Ok(FollowerEnd::Terminated);
                    }
                    spin_until = release.saturating_add(wake.spin_ns);
                } else {
                    // Behind the schedule (a stall, a backlog just worked off): no spin, which
                    // would hold this CPU while a stage below this one has work; look once,
                    // then the event.
                    spin_until = 0;
                }
            }
            if !spin_until_available(ports.input, spin_until)? {
                stats.fallbacks += 1;
            }
            // Back to the top: take the input, or look at the control topic once more before
            // blocking on the events (a stop may have come meanwhile).
            continue;
        }
        match ports
            .waiter
            .wait_until(now_ns().saturating_add(IDLE_WAIT_NS))?
        {
            WaitEvent::Notified => idle = false,
            WaitEvent::DeadlineReached => idle = true,
            WaitEvent::TerminationRequested => return Ok(FollowerEnd::Terminated),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::{
        ControlCommand, Estimate, Header, Measurement, RemoveOnDrop, RunId, SubscriberOptions,
        TimingMode, WaitCtx,
    };

    #[test]
    fn follows_inputs_in_order_until_the_stop() {
        let run = RunId::unique("follow").unwrap();
        let _cleanup = RemoveOnDrop::new(run.clone());
        let topics = run.topics();
        let node = nmpc_msgs::create_node(&run, "observer").unwrap();
        let input =
            Subscriber::<Measurement>::create(&node, &topics, SubscriberOptions::for_loop())
                .unwrap();
        let control =
            Subscriber::<Control>::create(&node, &topics, SubscriberOptions::for_control())
                .unwrap();
        let output = Publisher::<Estimate>::create(&node, &topics).unwrap();
        let probe =
            Subscriber::<Estimate>::create(&node, &topics, SubscriberOptions::for_monitor())
                .unwrap();
        let ctx = WaitCtx::new().unwrap();
        let waiter = ctx.waiter(&[input.listener(), control.listener()]).unwrap();

        let plant_run = run.clone();
        let plant = std::thread::spawn(move || {
            let node = nmpc_msgs::create_node(&plant_run, "plant").unwrap();
            let topics = plant_run.topics();
            let m = Publisher::<Measurement>::create(&node, &topics).unwrap();
            let c = Publisher::<Control>::create(&node, &topics).unwrap();
            c.publish(&Control::start(0, TimingMode::Lockstep, 0, 100_000, 4))
                .unwrap();
            for k in [0u64, 1, 1, 3] {
                std::thread::sleep(std::time::Duration::from_millis(5));
                let mut msg = Measurement {
                    header: Header::new(k, k * 100_000),
                    ..Measurement::default()
                };
                if k == 3 {
                    msg.y = nmpc_msgs::JointVec::from([f64::NAN]);
                }
                m.publish(&msg).unwrap();
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
            let mut stop = Control::stop(1, ControlCommand::Stop);
            stop.n_ticks = 4;
            c.publish(&stop).unwrap();
            // Stay until the follower has seen the stop.
            std::thread::sleep(std::time::Duration::from_millis(200));
        });

        let ports = FollowerPorts {
            input: &input,
            control: &control,
            output: &output,
            waiter: &waiter,
        };
        let mut stats = FollowerStats::default();
        let mut last = None;
        let end = follow(
            &ports,
            &mut stats,
            &StageWake::EVENT,
            |m: &Measurement, received_ns, _| {
                let k = m.header.seq;
                if m.y.as_slice().iter().any(|x| !x.is_finite()) {
                    return Step::Invalid;
                }
                if last.is_some_and(|l| k <= l) {
                    return Step::Stale;
                }
                last = Some(k);
                Step::Publish {
                    output: Estimate {
                        header: Header::new(k, m.header.sample_time_ns),
                        measurement_received_ns: received_ns,
                        ..Estimate::default()
                    },
                    compute_ns: 7,
                    missed: 0,
                }
            },
        )
        .unwrap();
        plant.join().unwrap();
        assert_eq!(end, FollowerEnd::Stopped { n_ticks: 4 });
        assert_eq!(end.exit_code(), 0);
        assert_eq!((stats.handled, stats.stale, stats.invalid), (2, 1, 1));
        assert!(stats.start.is_some());
        assert_eq!(stats.compute.max(), 7);
        let mut seqs = Vec::new();
        probe.drain(|e| seqs.push(e.header.seq)).unwrap();
        assert_eq!(seqs, [0, 1]);
        assert!(stats
            .summary()
            .starts_with("2 handled, 1 invalid skipped, 1 stale skipped, 0 withheld"));
    }
}
