//! The plant's loop over ticks `0..N` (docs/processes.md step 4): no allocation, no logging,
//! no node or port creation in here; every wait is bounded by a timerfd or `clock_nanosleep`.

use nmpc_core::njoint::JointVector;
use nmpc_core::safe::PlantMode;
use nmpc_msgs::TimingMode;
use nmpc_msgs::{
    Command, Header, IpcError, Measurement, Publisher, Recv, SeqRecv, Subscriber, TickKind, Truth,
    WaitPlan, Waiter,
};
use nmpc_node::latency::LatencyStats;
use nmpc_node::tasks::plant::{command_deadline_ns, next_tick_reserve_ns};
use nmpc_node::tasks::plant::{CommandIn, PlantTask};
use nmpc_node::wire::{self, AppliedTick, PlantTick, TickTiming};
use nmpc_rt::{now_ns, Pacer};
use tracing::info;

/// The timing plan of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    /// Realtime or lockstep.
    pub mode: TimingMode,
    /// Ticks `N`.
    pub n_ticks: u64,
    /// `h` in ns.
    pub period_ns: u64,
    /// When tick 0 is due (realtime; informational in lockstep).
    pub t0_ns: u64,
    /// Realtime: how long after publishing measurement `k` the plant waits for command `k`
    /// (the loop-latency budget).
    pub budget_ns: u64,
    /// Lockstep: how long the plant waits for command `k` before the run fails.
    pub watchdog_ns: u64,
    /// How the plant waits for command `k` after publishing measurement `k`.
    pub command_wait: CommandWait,
    /// Realtime: the priority the plant waits for command `k` at, below its followers on its
    /// CPU (none: its own).
    pub handoff: Option<Handoff>,
    /// Warm-up rounds before tick 0 (see `nmpc_msgs::TickKind::WarmUp`).
    pub warmup_ticks: u64,
    /// Realtime: how many periods late a wake-up may be and still run its tick (late, with
    /// its whole budget, the following ones back to back until the plant is on schedule
    /// again); at this many periods late or more, the ticks that fell due are skipped.
    pub catch_up_ticks: u64,
}

/// How the plant waits for command `k` once it has published measurement `k`: look first
/// `release_after_ns` after the publish (0: at once), poll for up to `spin_ns`, then block on
/// the command's event until the deadline. The spin is bounded far below the period, so a
/// FIFO plant never keeps its CPU busy long enough for RT throttling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CommandWait {
    /// Sleep this long after the publish before looking (a clock release), ns.
    pub release_after_ns: u64,
    /// Poll this long (after the release) before blocking, ns.
    pub spin_ns: u64,
}

/// The command wait in words.
impl core::fmt::Display for CommandWait {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.release_after_ns > 0 {
            write!(
                f,
                "clock ({} us after the measurement)",
                self.release_after_ns / 1_000
            )?;
        } else {
            f.write_str("event")?;
        }
        if self.spin_ns > 0 {
            write!(f, ", spin {} us", self.spin_ns / 1_000)?;
        }
        Ok(())
    }
}

impl CommandWait {
    /// The wait for command `k`, measurement `k` published at `published_ns`, until
    /// `deadline_ns`.
    #[inline]
    pub fn plan(&self, published_ns: u64, deadline_ns: u64) -> WaitPlan {
        let release_ns = if self.release_after_ns > 0 {
            published_ns.saturating_add(self.release_after_ns)
        } else {
            0
        };
        WaitPlan {
            release_ns,
            spin_until_ns: if self.spin_ns > 0 {
                published_ns
                    .saturating_add(self.release_after_ns)
                    .saturating_add(self.spin_ns)
            } else {
                0
            },
            deadline_ns,
        }
    }
}

/// The plant's hand-off of its CPU to the followers while it waits for the command (a
/// `SCHED_FIFO` plant sharing its CPU with the observer and the controller, both released by
/// the clock at the tick's deadline and so already runnable when the plant has published the
/// measurement): it drops to `wait_priority`, below them, and the kernel runs them at once,
/// in priority order, each finding its input in shared memory; the plant runs again only when
/// the controller, done, sleeps, and its poll finds the command at the first look. One
/// `sched_setparam` each way a tick, no wake-up by event on any hop. The plant is back at
/// `run_priority` as soon as it has the command (or the wait ended), before it integrates and
/// sleeps, so that it is the first to run at the next deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Handoff {
    /// While waiting for the command.
    pub wait_priority: i32,
    /// Otherwise (the plant's `--priority`).
    pub run_priority: i32,
}

impl Handoff {
    /// Drops to the waiting priority; a refusal is counted, not fatal (the plant then waits at
    /// its own priority, which only costs the chain its wake-ups).
    #[inline]
    fn lower(&self, stats: &mut PlantStats) {
        if nmpc_rt::set_fifo_priority(self.wait_priority).is_err() {
            stats.handoff_refused += 1;
        }
    }

    /// Back to the running priority.
    #[inline]
    fn restore(&self, stats: &mut PlantStats) {
        if nmpc_rt::set_fifo_priority(self.run_priority).is_err() {
            stats.handoff_refused += 1;
        }
    }
}

impl Plan {
    /// How late a wake-up may be before its tick is skipped, ns (at least one period: a tick
    /// whose own period has not passed yet always runs).
    #[inline]
    pub fn skip_after_ns(&self) -> u64 {
        self.catch_up_ticks.max(1).saturating_mul(self.period_ns)
    }

    /// When the wait for command `k` ends. Lockstep: `watchdog` after measurement `k` was
    /// published. Realtime: `budget` after it (a budget on the loop latency, so that a plant
    /// woken a little late still gives the loop its time), but never later than
    /// [`Plan::next_tick_reserve_ns`] before tick `k + 1` is due: a late command is a miss
    /// either way, and waiting for it into the next period would make the next tick late too,
    /// and the one after it, a spiral (the followers, released by the schedule, would then
    /// miss their inputs as well).
    #[inline]
    pub fn command_deadline(&self, k: u64, measurement_published_ns: u64) -> u64 {
        match self.mode {
            TimingMode::Realtime => command_deadline_ns(
                self.t0_ns,
                self.period_ns,
                self.budget_ns,
                k,
                measurement_published_ns,
            ),
            TimingMode::Lockstep => measurement_published_ns.saturating_add(self.watchdog_ns),
        }
    }

    /// What the plant keeps of a period for the end of a tick ([`next_tick_reserve_ns`]).
    #[inline]
    pub fn next_tick_reserve_ns(&self) -> u64 {
        next_tick_reserve_ns(self.period_ns)
    }
}

/// What the wait for command `k` produced.
///
/// The command is held by value (264 bytes in ABI v4): this is the loop's, which never
/// allocates.
#[derive(Debug, Clone, Copy, PartialEq)]
#[allow(clippy::large_enum_variant)]
pub enum Incoming {
    /// Command `k`.
    Command(Command),
    /// No command `k`: the deadline passed.
    Timeout,
    /// The controller's publisher is gone and nothing is buffered.
    PublisherGone,
    /// A SIGINT/SIGTERM ended the wait.
    Terminated,
    /// A command of a *newer* seq (the plant fell behind its controller: cannot happen in this
    /// protocol, where command `k` answers measurement `k`).
    Unexpected {
        /// Its seq.
        seq: u64,
    },
}

impl Incoming {
    /// Classifies the outcome of `recv_seq_until(command, k, ..)`.
    pub fn classify(outcome: &Recv<Command>, k: u64) -> Self {
        match outcome {
            Recv::Sample(c) if c.header.seq == k => Incoming::Command(*c),
            Recv::Sample(c) => Incoming::Unexpected { seq: c.header.seq },
            Recv::DeadlineReached => Incoming::Timeout,
            Recv::PublisherGone => Incoming::PublisherGone,
            Recv::TerminationRequested => Incoming::Terminated,
        }
    }

    /// The command, if command `k` came.
    pub fn command(&self) -> Option<&Command> {
        match self {
            Incoming::Command(c) => Some(c),
            _ => None,
        }
    }
}

/// Why a run failed inside the loop (lockstep only: a realtime plant holds and goes on).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Failure {
    /// The tick whose command did not come.
    pub tick: u64,
    /// What the wait ended with.
    pub incoming: Incoming,
    /// How long the plant waited, ns.
    pub waited_ns: u64,
    /// Subscribers that measurement `tick` was delivered to.
    pub measurement_delivered: usize,
}

/// How the loop ended (a failure by value, with its command: the loop never allocates).
#[derive(Debug, Clone, Copy, PartialEq)]
#[allow(clippy::large_enum_variant)]
pub enum LoopEnd {
    /// All `N` ticks ran.
    Completed,
    /// A termination request; the tick in progress was finished.
    Terminated,
    /// The run failed (lockstep: a silent peer).
    Failed(Failure),
}

/// Counters and histograms of the loop (preallocated before it; recording never allocates).
#[derive(Debug, Clone, Default)]
pub struct PlantStats {
    /// Ticks completed (truth published).
    pub ticks: u64,
    /// Deadline misses: command `k` did not arrive in time (held), or tick `k` was skipped.
    pub misses: u64,
    /// Of the misses, ticks skipped: the plant woke a whole period or more late and ran them
    /// without awaiting a command (the world does not wait).
    pub skipped: u64,
    /// Stretches of consecutive skipped ticks (how often the plant fell behind).
    pub skip_bursts: u64,
    /// The longest stretch of consecutive skipped ticks: after a stall, the plant was back on
    /// schedule this many ticks later.
    pub longest_skip_burst: u64,
    /// Consecutive skipped ticks so far (the current stretch).
    skip_run: u64,
    /// Warm-up rounds done, and how many of their commands did not come in time.
    pub warmup: u64,
    /// See [`PlantStats::warmup`].
    pub warmup_misses: u64,
    /// Warm-up rounds skipped because the plant was a period or more late for them.
    pub warmup_skipped: u64,
    /// Loop latency of the warm-up rounds, ns.
    pub warmup_latency: LatencyStats,
    /// Holds because command `k` was not finite.
    pub holds_not_finite: u64,
    /// Holds because command `k` was out of range.
    pub holds_out_of_range: u64,
    /// Holds because command `k` did not answer tick `k` (sample time, causality).
    pub holds_stale: u64,
    /// Holds because the controller marked command `k` as rejected.
    pub holds_rejected: u64,
    /// Ticks in the safe state.
    pub safe_ticks: u64,
    /// Late commands of older ticks discarded.
    pub discarded: u64,
    /// Commands with a newer seq than expected.
    pub unexpected: u64,
    /// Ticks that woke a whole period or more behind their deadline (caught up, not skipped).
    pub behind: u64,
    /// Priority changes of the hand-off the OS refused (0 unless the plant lost its
    /// `CAP_SYS_NICE` mid-run).
    pub handoff_refused: u64,
    /// Wake-up lateness, ns (realtime).
    pub lateness: LatencyStats,
    /// Loop latency: command `k` received - measurement `k` published, ns (received ones).
    pub loop_latency: LatencyStats,
    /// Integration time, ns.
    pub integration: LatencyStats,
    /// The process's allocations and page faults when the warm-up rounds were done (none
    /// until then): the loop after it must add none.
    pub warm: Option<nmpc_rt::Hygiene>,
}

impl PlantStats {
    /// Records completed tick `tick`.
    #[inline]
    pub fn record(&mut self, tick: &PlantTick, period_ns: u64, mode: TimingMode) {
        use nmpc_msgs::HoldReason;
        self.ticks += 1;
        if tick.hold == HoldReason::Skipped {
            if self.skip_run == 0 {
                self.skip_bursts += 1;
            }
            self.skip_run += 1;
            self.longest_skip_burst = self.longest_skip_burst.max(self.skip_run);
        } else {
            self.skip_run = 0;
        }
        match tick.hold {
            HoldReason::Applied => {}
            HoldReason::Missing => self.misses += 1,
            HoldReason::Skipped => {
                self.misses += 1;
                self.skipped += 1;
            }
            HoldReason::NotFinite => self.holds_not_finite += 1,
            HoldReason::OutOfRange => self.holds_out_of_range += 1,
            HoldReason::Stale => self.holds_stale += 1,
            HoldReason::Rejected => self.holds_rejected += 1,
        }
        if tick.applied.mode == PlantMode::Safe {
            self.safe_ticks += 1;
        }
        let t = &tick.timing;
        if mode == TimingMode::Realtime {
            self.lateness.record(t.wake_lateness_ns);
            if t.wake_lateness_ns >= period_ns {
                self.behind += 1;
            }
        }
        if t.command_received_ns != 0 {
            self.loop_latency.record(
                t.command_received_ns
                    .saturating_sub(t.measurement_published_ns),
            );
        }
        self.integration.record(t.integration_ns);
    }

    /// Holds of any reason (misses included).
    pub fn holds(&self) -> u64 {
        self.misses
            + self.holds_not_finite
            + self.holds_out_of_range
            + self.holds_stale
            + self.holds_rejected
    }

    /// The one summary line after the loop.
    ///
    /// `after_warmup`: the loop's allocations and page faults after the warm-up (none when it
    /// did not get that far).
    pub fn log_summary(
        &self,
        plant: &PlantTask,
        plan: &Plan,
        loop_allocs: u64,
        after_warmup: Option<nmpc_rt::Hygiene>,
        safe_entries: u64,
    ) {
        let s = self;
        let lateness = if plan.mode == TimingMode::Realtime {
            format!(
                "; wake lateness {}; {} tick(s) skipped (woke a period or more late) in {} stretch(es), the longest {} tick(s)",
                s.lateness, s.skipped, s.skip_bursts, s.longest_skip_burst
            )
        } else {
            String::new()
        };
        let warmup = format!(
            "; warm-up {} round(s) ({} skipped, late), {} without a command in time, latency {}",
            s.warmup, s.warmup_skipped, s.warmup_misses, s.warmup_latency
        );
        info!(
            "plant: summary: {} of {} ticks ({}), deadline misses {}, holds {} (not finite {}, out of range {}, stale {}, rejected by the controller {}), safe state {} tick(s) in {} entry(ies), non-finite torques blocked {}, faults injected: {}, late commands discarded {}, unexpected {}, hand-off priority changes refused {}; loop latency {}; integration {}{lateness}{warmup}; allocations in loop {loop_allocs}; {}",
            s.ticks,
            plan.n_ticks,
            plan.mode.name(),
            s.misses,
            s.holds(),
            s.holds_not_finite,
            s.holds_out_of_range,
            s.holds_stale,
            s.holds_rejected,
            s.safe_ticks,
            safe_entries,
            plant.nonfinite_blocked,
            plant.injected,
            s.discarded,
            s.unexpected,
            s.handoff_refused,
            s.loop_latency,
            s.integration,
            nmpc_node::hygiene_words(after_warmup.as_ref()),
        );
    }
}

/// The ports and waiters the loop uses (all created before it).
pub struct Ports<'a, 'w> {
    /// Measurement publisher.
    pub measurement: &'a Publisher<Measurement>,
    /// Truth publisher.
    pub truth: &'a Publisher<Truth>,
    /// Control publisher: connected to late subscribers (a restarted process) between ticks,
    /// so that they get the `Start` from its history.
    pub control: &'a Publisher<nmpc_msgs::Control>,
    /// Command subscriber.
    pub command: &'a Subscriber<Command>,
    /// The hand faults' orders (`launch inject`), looked at every 100 ticks after the tick.
    pub orders: &'a Subscriber<nmpc_msgs::FaultOrder>,
    /// Waiter on the command listener that reports termination requests.
    pub waiter: &'a Waiter<'w>,
    /// Waiter on the command listener that ignores signals: used once, to finish the tick in
    /// progress after a termination request.
    pub grace: &'a Waiter<'w>,
}

/// The command of the wanted `kind` and `seq` as `plan` says: commands of another kind (a
/// warm-up round's late answer during the ticks, say) are discarded like older ones.
fn recv_command(
    ports: &Ports<'_, '_>,
    waiter: &Waiter<'_>,
    kind: TickKind,
    seq: u64,
    plan: &WaitPlan,
) -> Result<SeqRecv<Command>, IpcError> {
    let mut discarded = 0u32;
    loop {
        let got = waiter.recv_seq_planned(ports.command, seq, plan)?;
        discarded = discarded.saturating_add(got.discarded);
        match got.outcome {
            Recv::Sample(c) if c.header.tick_kind() != Some(kind) => {
                discarded = discarded.saturating_add(1);
            }
            outcome => return Ok(SeqRecv { outcome, discarded }),
        }
    }
}

/// Waits for command `seq` as `wait` says, at the hand-off's priority when the plan has one
/// (back at the plant's own priority on return), and says when the wait ended: stamped
/// before the priority goes back up, so that the loop latency ends when the command was
/// taken, not after the plant's own system call.
fn await_command(
    plan: &Plan,
    ports: &Ports<'_, '_>,
    stats: &mut PlantStats,
    kind: TickKind,
    seq: u64,
    wait: &WaitPlan,
) -> (Result<SeqRecv<Command>, IpcError>, u64) {
    if let Some(h) = &plan.handoff {
        h.lower(stats);
    }
    let got = recv_command(ports, ports.waiter, kind, seq, wait);
    let received_ns = now_ns();
    if let Some(h) = &plan.handoff {
        h.restore(stats);
    }
    (got, received_ns)
}

/// The warm-up rounds before tick 0: per round, (realtime) sleep until it is due, publish a
/// warm-up measurement of the arm's initial angles, wait for the warm-up command as for a
/// tick. Nothing is integrated; the gate and the safe state do not see these commands.
fn warm_up(
    plan: &Plan,
    ports: &Ports<'_, '_>,
    (y, n): (&JointVector, usize),
    stats: &mut PlantStats,
) -> Result<bool, IpcError> {
    let period = plan.period_ns;
    for w in 0..plan.warmup_ticks {
        if plan.mode == TimingMode::Realtime {
            // Paced like the ticks, and like them skipped when a period or more late (the
            // first rounds are the cold ones): tick 0 comes on time whatever they cost.
            let before = (plan.warmup_ticks - w).saturating_mul(period);
            let due = plan.t0_ns.saturating_sub(before);
            if now_ns() >= due.saturating_add(period) {
                stats.warmup_skipped += 1;
                continue;
            }
            nmpc_rt::sleep_until_ns(due);
        }
        let mut msg = wire::measurement(w, 0, y, &AppliedTick::none(), n);
        msg.header = Header::of_kind(w, 0, TickKind::WarmUp);
        let published = ports.measurement.publish(&msg)?;
        // A warm-up round is due like tick `w - warmup` would be: it ends a reserve before
        // the next round.
        let deadline = match plan.mode {
            TimingMode::Realtime => published
                .publish_time_ns
                .saturating_add(plan.budget_ns)
                .min(
                    plan.t0_ns
                        .saturating_sub((plan.warmup_ticks - w - 1).saturating_mul(period))
                        .saturating_sub(plan.next_tick_reserve_ns()),
                ),
            TimingMode::Lockstep => plan.command_deadline(0, published.publish_time_ns),
        };
        let wait = plan.command_wait.plan(published.publish_time_ns, deadline);
        let (got, received_ns) = await_command(plan, ports, stats, TickKind::WarmUp, w, &wait);
        let got = got?;
        stats.warmup += 1;
        // The start check counts subscribers, and the launcher's own `control` subscriber
        // can stand in for a follower's not yet made (a follower makes it last): once a round
        // is answered the follower has it, and connecting delivers the `Start` (the topic's
        // history) to it now, not with the next publish, the stop at the run's end.
        ports.control.connect()?;
        match got.outcome {
            Recv::Sample(c) if c.header.seq == w => stats
                .warmup_latency
                .record(received_ns.saturating_sub(published.publish_time_ns)),
            Recv::TerminationRequested => return Ok(false),
            _ => stats.warmup_misses += 1,
        }
    }
    Ok(true)
}

/// Runs ticks `0..plan.n_ticks` after the warm-up rounds. Returns how it ended and how many
/// ticks completed.
///
/// Per tick (realtime): sleep until `t0 + k h`; publish measurement `k`; wait for command `k`
/// as [`Plan::command_wait`] says, until `budget` after the publish (older commands are
/// discarded); pass it through the gate (a missing or invalid command holds the last valid
/// torque, within the hold limit) and the safe state; integrate; publish truth `k`.
///
/// A plant that wakes late runs the tick late, with its whole budget after the measurement,
/// and the next ones back to back until it is on schedule again, as long as it is fewer than
/// [`Plan::catch_up_ticks`] periods behind (a burst of at most that many round trips). At that
/// many periods late or more, it does not wait for the controller: the world does not wait.
/// It runs tick `k` as skipped: measures and publishes `y_k` (marked skipped: the observer
/// keeps up with it, the controller answers for the record only), applies what the gate and
/// the safe state say for a tick without a command, integrates exactly h, and publishes truth
/// `k` (hold reason skipped, a deadline miss). It goes on so, a few microseconds per skipped
/// tick, until it is within a period of the clock: after any stall it is back on schedule at
/// once (a long stall) or within about `catch_up_ticks` round trips (a short one).
///
/// Lockstep: no clock, no skipping; the wait is bounded by the watchdog, and a silent peer
/// fails the run.
pub fn run(
    plan: &Plan,
    ports: &Ports<'_, '_>,
    plant: &mut PlantTask,
    stats: &mut PlantStats,
    orders: &mut nmpc_node::orders::Orders,
) -> Result<(u64, LoopEnd), IpcError> {
    if !warm_up(plan, ports, (&plant.angles(), plant.joints()), stats)? {
        return Ok((0, LoopEnd::Terminated));
    }
    stats.warm = Some(nmpc_rt::Hygiene::at_warm_up());
    let mut pacer = Pacer::new(plan.t0_ns, plan.period_ns);
    let mut control_subscribers = ports.control.subscriber_count();
    let mut skipping = false;
    for k in 0..plan.n_ticks {
        let (wake_ns, wake_lateness_ns) = match plan.mode {
            TimingMode::Realtime => {
                let w = pacer.wait_tick(k);
                (w.woke_ns, w.lateness_ns)
            }
            TimingMode::Lockstep => (now_ns(), 0),
        };
        // Skip from `catch_up_ticks` periods late on, and then every tick whose own period has
        // passed: back on schedule at once after a long stall.
        skipping = plan.mode == TimingMode::Realtime
            && (wake_lateness_ns >= plan.skip_after_ns()
                || (skipping && wake_lateness_ns >= plan.period_ns));
        let skipped = skipping;
        let sample_time_ns = pacer.sample_time_ns(k);

        // Step 1: measure and publish y_k with what was applied over [t_{k-1}, t_k)
        // (unless a fault of the plant's own plan delays, drops or corrupts it).
        let (msg, injected) = plant.measure(k, sample_time_ns, skipped, &mut now_ns);
        let published = match injected {
            nmpc_node::Injected::Withhold => nmpc_msgs::Published {
                publish_time_ns: now_ns(),
                delivered: 0,
            },
            // A skipped tick's measurement wakes nobody: the observer takes it with the next
            // one, so that a burst of them costs the chain no wake-ups.
            nmpc_node::Injected::Publish if skipped => ports.measurement.publish_quiet(&msg)?,
            nmpc_node::Injected::Publish => ports.measurement.publish(&msg)?,
        };

        // Wait for command k (not for a skipped tick).
        let (incoming, received_ns, mut terminate) = if skipped {
            (Incoming::Timeout, now_ns(), false)
        } else {
            let taken = take_command(plan, ports, stats, k, published.publish_time_ns)?;
            if plan.mode == TimingMode::Lockstep
                && !taken.terminate
                && taken.incoming.command().is_none()
            {
                let failure = Failure {
                    tick: k,
                    incoming: taken.incoming,
                    waited_ns: taken.received_ns.saturating_sub(published.publish_time_ns),
                    measurement_delivered: published.delivered,
                };
                return Ok((k, LoopEnd::Failed(failure)));
            }
            (taken.incoming, taken.received_ns, taken.terminate)
        };

        // The gate, the safe state and step 6 (the task's), then truth k.
        let command = match (skipped, incoming.command()) {
            (true, _) => CommandIn::Skipped,
            (false, Some(c)) => CommandIn::Got {
                command: c,
                published_after_ns: published.publish_time_ns,
            },
            (false, None) => CommandIn::Missing,
        };
        let timing = TickTiming {
            wake_ns,
            wake_lateness_ns,
            measurement_published_ns: published.publish_time_ns,
            command_received_ns: if incoming.command().is_some() {
                received_ns
            } else {
                0
            },
            integration_ns: 0,
        };
        let tick = plant.finish(k, sample_time_ns, command, timing, &mut now_ns);
        ports
            .truth
            .publish(&wire::truth(k, sample_time_ns, &tick, plant.joints()))?;
        stats.record(&tick, plan.period_ns, plan.mode);
        between_ticks(k, ports, plant, orders, &mut control_subscribers)?;
        // A SIGTERM that came while the command was taken by spinning (no wait saw it):
        // looked at every 10 ticks (an uncontended lock and a swap), so that a stop ends the
        // run within a millisecond whatever the wait plan.
        if !terminate && k % 10 == 9 && nmpc_msgs::termination_requested() {
            terminate = true;
        }
        if terminate {
            return Ok((k + 1, LoopEnd::Terminated));
        }
    }
    Ok((plan.n_ticks, LoopEnd::Completed))
}

/// Command `k` as the plant took it: what came, when, and whether a termination came with
/// it (the tick is finished, then the run stops).
struct Taken {
    incoming: Incoming,
    received_ns: u64,
    terminate: bool,
}

/// Waits for command `k` of the measurement published at `published_ns`, by the plan's
/// wait. A termination request in the wait finishes the tick: its command is awaited as
/// usual with the signal-blind waiter, then the run stops after it.
#[inline]
fn take_command(
    plan: &Plan,
    ports: &Ports<'_, '_>,
    stats: &mut PlantStats,
    k: u64,
    published_ns: u64,
) -> Result<Taken, IpcError> {
    let deadline = plan.command_deadline(k, published_ns);
    let wait = plan.command_wait.plan(published_ns, deadline);
    let (first, taken_ns) = await_command(plan, ports, stats, TickKind::Tick, k, &wait);
    let mut received_ns = taken_ns;
    let first = first?;
    let mut discarded = first.discarded;
    let mut got: SeqRecv<Command> = first;
    let mut terminate = false;
    if matches!(first.outcome, Recv::TerminationRequested) {
        terminate = true;
        got = recv_command(
            ports,
            ports.grace,
            TickKind::Tick,
            k,
            &WaitPlan::event(deadline),
        )?;
        discarded += got.discarded;
        received_ns = now_ns();
    }
    stats.discarded += u64::from(discarded);
    let incoming = Incoming::classify(&got.outcome, k);
    if let Incoming::Unexpected { .. } = incoming {
        stats.unexpected += 1;
    }
    Ok(Taken {
        incoming,
        received_ns,
        terminate,
    })
}

/// After tick `k`'s work: every 100 ticks the hand faults' orders (a shared-memory look; a
/// merge copies one range), and, half a period of that apart, a new control subscriber (a
/// restarted observer, controller or monitor) gets its connection, and with it the history
/// that holds the Start. Reading the count is a shared-memory load; connecting happens once
/// per restart (tens of us, at the end of a tick, not while a command is awaited).
#[inline]
fn between_ticks(
    k: u64,
    ports: &Ports<'_, '_>,
    plant: &mut PlantTask,
    orders: &mut nmpc_node::orders::Orders,
    control_subscribers: &mut usize,
) -> Result<(), IpcError> {
    if k % nmpc_node::orders::POLL_EVERY == 49 {
        while let Some(o) = ports.orders.try_recv()? {
            orders.merge(&o, plant.faults_mut(), k);
        }
    }
    if k % 100 == 99 {
        let n = ports.control.subscriber_count();
        if n != *control_subscribers {
            *control_subscribers = n;
            ports.control.connect()?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::{Header, HoldReason};

    /// Needs SCHED_FIFO (root or CAP_SYS_NICE, as the loop): without it this test fails and
    /// says so.
    #[test]
    fn the_handoff_lowers_and_restores_the_priority_and_counts_a_refusal() {
        std::thread::spawn(|| {
            let h = Handoff {
                wait_priority: 2,
                run_priority: 5,
            };
            let mut stats = PlantStats::default();
            // Not under SCHED_FIFO: the priority cannot be changed, and each refusal counts.
            h.lower(&mut stats);
            assert_eq!(stats.handoff_refused, 1);
            nmpc_rt::set_fifo(5).unwrap_or_else(|e| {
                panic!("this test needs SCHED_FIFO (root or CAP_SYS_NICE): {e}")
            });
            let mut stats = PlantStats::default();
            h.lower(&mut stats);
            assert_eq!(
                nmpc_rt::current_scheduler().unwrap(),
                nmpc_rt::SchedPolicy::Fifo(2)
            );
            h.restore(&mut stats);
            assert_eq!(
                nmpc_rt::current_scheduler().unwrap(),
                nmpc_rt::SchedPolicy::Fifo(5)
            );
            assert_eq!(stats.handoff_refused, 0);
        })
        .join()
        .unwrap();
    }

    fn cmd(seq: u64) -> Command {
        Command {
            header: Header::new(seq, 0),
            ..Command::default()
        }
    }

    #[test]
    fn classifies_every_outcome() {
        assert_eq!(
            Incoming::classify(&Recv::Sample(cmd(5)), 5),
            Incoming::Command(cmd(5))
        );
        assert_eq!(
            Incoming::classify(&Recv::Sample(cmd(6)), 5),
            Incoming::Unexpected { seq: 6 }
        );
        assert_eq!(
            Incoming::classify(&Recv::DeadlineReached, 5),
            Incoming::Timeout
        );
        assert_eq!(
            Incoming::classify(&Recv::PublisherGone, 5),
            Incoming::PublisherGone
        );
        assert_eq!(
            Incoming::classify(&Recv::TerminationRequested, 5),
            Incoming::Terminated
        );
        assert!(Incoming::Timeout.command().is_none());
        assert_eq!(Incoming::Command(cmd(1)).command(), Some(&cmd(1)));
    }

    #[test]
    fn command_deadlines_per_mode() {
        let mut plan = Plan {
            mode: TimingMode::Realtime,
            n_ticks: 10,
            period_ns: 100_000,
            t0_ns: 1_000_000,
            budget_ns: 80_000,
            watchdog_ns: 2_000_000_000,
            command_wait: CommandWait::default(),
            handoff: None,
            warmup_ticks: 0,
            catch_up_ticks: 10,
        };
        assert_eq!(plan.skip_after_ns(), 1_000_000);
        // Realtime: the loop's budget from when measurement k was published (tick 3 is due at
        // 1_300_000)...
        assert_eq!(plan.command_deadline(3, 1_300_000), 1_380_000);
        // ...but never into the next period: the wait ends 15 us before tick 4 is due.
        assert_eq!(plan.next_tick_reserve_ns(), 15_000);
        assert_eq!(plan.command_deadline(3, 1_330_000), 1_385_000);
        assert_eq!(plan.command_deadline(3, 9_999_999), 1_385_000);
        plan.mode = TimingMode::Lockstep;
        assert_eq!(plan.command_deadline(3, 5_000), 2_000_005_000);
        plan.watchdog_ns = u64::MAX;
        assert_eq!(plan.command_deadline(3, 5_000), u64::MAX);
    }

    #[test]
    fn the_command_wait_plans_release_spin_and_deadline() {
        let event = CommandWait::default().plan(1_000, 101_000);
        assert_eq!(event, WaitPlan::event(101_000));
        let spin = CommandWait {
            release_after_ns: 0,
            spin_ns: 30_000,
        }
        .plan(1_000, 101_000);
        assert_eq!((spin.release_ns, spin.spin_until_ns), (0, 31_000));
        let clock = CommandWait {
            release_after_ns: 12_000,
            spin_ns: 20_000,
        }
        .plan(1_000, 101_000);
        assert_eq!(
            (clock.release_ns, clock.spin_until_ns, clock.deadline_ns),
            (13_000, 33_000, 101_000)
        );
    }

    #[test]
    fn stats_count_misses_holds_and_catch_up() {
        let mut s = PlantStats::default();
        let mut tick = PlantTick {
            q: nmpc_core::Vector::zeros(),
            qdot: nmpc_core::Vector::zeros(),
            applied: AppliedTick::none(),
            hold: HoldReason::Applied,
            disturbance: nmpc_core::Vector::zeros(),
            timing: TickTiming {
                wake_ns: 0,
                wake_lateness_ns: 5_000,
                measurement_published_ns: 100,
                command_received_ns: 30_100,
                integration_ns: 2_000,
            },
        };
        s.record(&tick, 100_000, TimingMode::Realtime);
        tick.hold = HoldReason::Missing;
        tick.timing.command_received_ns = 0;
        tick.timing.wake_lateness_ns = 250_000;
        s.record(&tick, 100_000, TimingMode::Realtime);
        tick.hold = HoldReason::NotFinite;
        s.record(&tick, 100_000, TimingMode::Realtime);
        tick.hold = HoldReason::OutOfRange;
        s.record(&tick, 100_000, TimingMode::Lockstep);
        assert_eq!(s.ticks, 4);
        assert_eq!(
            (s.misses, s.holds_not_finite, s.holds_out_of_range),
            (1, 1, 1)
        );
        assert_eq!(s.holds(), 3);
        assert_eq!(s.behind, 2);
        assert_eq!(s.lateness.count(), 3);
        assert_eq!(s.loop_latency.count(), 1);
        assert_eq!(s.loop_latency.max(), 30_000);
        assert_eq!(s.integration.count(), 4);
    }
}
