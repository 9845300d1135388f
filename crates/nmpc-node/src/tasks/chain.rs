//! The loop's tasks in one process, tick by tick, on a modelled clock: `launch simulate`
//! with a fault plan. The same [`PlantTask`], [`ObserverTask`] and [`ControllerTask`] the
//! processes drive, handed the same messages, so that the rules they follow (the gate, the
//! safe state, rejection, staleness, prediction over gaps, restart and resume, injected
//! faults) are the processes' own; only the timing is a model ([`ChainModel`]).
//!
//! The timing model, per tick `k` (t0 = 0, so tick `k` is due at `k h`):
//! - the plant publishes measurement `k` at `k h` (plus its own delay fault's extra time);
//! - the observer's estimate is out [`ChainModel::observer_ns`] after the measurement it
//!   answers, the controller's command at the plant [`ChainModel::controller_ns`] after that
//!   estimate, each plus its stage's delay fault's extra time;
//! - command `k` is applied when it is at the plant by the plant's deadline (the budget after
//!   the measurement, never later than 15 % of a period before tick `k + 1`, as the process
//!   computes it); else it is late (a deadline miss: the plant holds). Stages do not queue
//!   behind a slow tick: each tick's latency is its own.
//! - a kill takes the process away from the tick it is due; it comes back (per its restart
//!   policy) after the backoff (doubled for each further respawn) plus
//!   [`ChainModel::respawn_ns`], through the same restart path as a respawned process
//!   (`restarted`: the observer starts from two measurements, the controller resumes from the
//!   applied eta^). A killed plant ends the run there.
//! - a stop silences the process for its duration: its inputs queue (at most
//!   [`FOLLOWER_BUFFER`], the oldest lost beyond), and at
//!   the tick of the SIGCONT it works through the backlog in order; a stopped plant's ticks
//!   are skipped (the world does not wait).
//! - the monitor's kill and stop are the sink's business: [`ChainSink::recording`] says
//!   whether a monitor is there to see tick `k`'s messages.
//!
//! The launcher's events (kill, exit, respawn, stop, continue) go to the sink as
//! [`SupervisorEvent`]s at their tick, so the fault analysis reads them as it reads the
//! launcher's log. Nothing here reads a real clock: the same plan gives the same bytes.
//!
//! [`run_chain_fates`] holds fixed what became of each tick's command instead of letting
//! the model's timing decide it (a replay's what-if of an arm: a recorded run's fates
//! through another scenario); see [`Fate`] for what each one does to the tasks.

use std::collections::VecDeque;

use nmpc_core::faults::{
    FaultAction, FaultPlan, RestartPolicyKind, SupervisorEvent, SupervisorEventKind, TickFaults,
};
use nmpc_core::sim::Fate;
use nmpc_core::Role;
use nmpc_core::Scenario;
use nmpc_msgs::{Command, CommandStatus, Control, Estimate, Measurement, TimingMode, Truth};

use super::plant::CommandIn;
use super::{ControllerTask, ModelClock, ObserverTask, PlantTask, Step};
use crate::follower::FOLLOWER_BUFFER;
use crate::wire::{self, TickTiming};
use crate::Injected;

/// The chain's timing model (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChainModel {
    /// The period h, ns.
    pub period_ns: u64,
    /// Measurement published -> estimate published (a hop and the observer), ns.
    pub observer_ns: u64,
    /// Estimate published -> command at the plant (two hops and the controller), ns.
    pub controller_ns: u64,
    /// The plant's loop-latency budget after the measurement, ns.
    pub budget_ns: u64,
    /// A killed process's respawn after its backoff (death seen, dead node cleaned, process
    /// started, node and ports made), ns.
    pub respawn_ns: u64,
}

impl ChainModel {
    /// The observer's modelled latency: 10 us.
    pub const OBSERVER_NS: u64 = 10_000;
    /// The controller's: 20 us. Together 30 us, the loop latency `launch run` shows at p99 on
    /// this machine kind's slower (Intel Xeon 2.0 GHz) host with the default placement.
    pub const CONTROLLER_NS: u64 = 20_000;
    /// 15 ms: on that host the launcher respawned a killed process 15-22 ms after the SIGKILL
    /// (10 ms of it the shipped plans' backoff) and the new process published 8-10 ms later,
    /// 23-32 ms in all; 10 ms of backoff plus 15 ms is 25 ms.
    pub const RESPAWN_NS: u64 = 15_000_000;

    /// The model for a scenario with the plant's default budget (the period).
    pub fn for_scenario(s: &Scenario) -> Self {
        let period_ns = s.period_ns();
        Self {
            period_ns,
            observer_ns: Self::OBSERVER_NS,
            controller_ns: Self::CONTROLLER_NS,
            budget_ns: period_ns,
            respawn_ns: Self::RESPAWN_NS,
        }
    }

    /// The plant's deadline for command `k`, measurement `k` published at `published_ns`
    /// (the plant's own rule, [`super::plant::command_deadline_ns`], with tick 0 due at 0).
    pub fn deadline_ns(&self, k: u64, published_ns: u64) -> u64 {
        super::plant::command_deadline_ns(0, self.period_ns, self.budget_ns, k, published_ns)
    }

    /// Ticks from `ns` (rounded up).
    fn ticks(&self, ns: u64) -> u64 {
        ns.div_ceil(self.period_ns.max(1))
    }
}

/// Where the chain's messages go, in the order a monitor would see them within a tick.
pub trait ChainSink {
    /// Whether a monitor is there to see tick `k`'s messages (a killed monitor is not).
    fn recording(&mut self, _k: u64) -> bool {
        true
    }
    /// Measurement `k` was published.
    fn measurement(&mut self, m: &Measurement);
    /// An estimate was published.
    fn estimate(&mut self, e: &Estimate);
    /// A command was published.
    fn command(&mut self, c: &Command);
    /// Truth `k` was published; false stops the run (a diverged row, say).
    fn truth(&mut self, t: &Truth) -> bool;
    /// What the launcher would have logged.
    fn event(&mut self, e: SupervisorEvent);
}

/// How a chain run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChainEnd {
    /// Ticks the plant completed.
    pub ticks: u64,
    /// The plant was killed (the run ended at that tick).
    pub plant_gone: bool,
    /// The sink stopped the run.
    pub stopped: bool,
    /// Commands that reached the plant after its deadline (deadline misses of the model).
    pub late_commands: u64,
}

/// A follower's life in the chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Life {
    Up,
    /// Dead; back (restarted) at this tick, or never.
    Down(Option<u64>),
    /// Stopped by fault `.1` until tick `.0` (its SIGCONT).
    Stopped(u64, usize),
}

impl Life {
    fn works(self) -> bool {
        self == Life::Up
    }

    fn hears(self) -> bool {
        matches!(self, Life::Up | Life::Stopped(..))
    }
}

/// A bounded input queue (a subscriber's buffer: the oldest sample is lost on overflow).
struct Inbox<T> {
    q: VecDeque<(T, u64)>,
}

impl<T> Inbox<T> {
    fn new() -> Self {
        Self {
            q: VecDeque::with_capacity(FOLLOWER_BUFFER),
        }
    }

    fn push(&mut self, item: T, at_ns: u64) {
        if self.q.len() == FOLLOWER_BUFFER {
            self.q.pop_front();
        }
        self.q.push_back((item, at_ns));
    }
}

struct Lives {
    life: [Life; 4],
    restarts: [u32; 4],
}

/// Hands `sink` the launcher's event `e` about `p` at tick `k`.
fn emit(sink: &mut impl ChainSink, period_ns: u64, k: u64, p: Role, e: SupervisorEventKind) {
    sink.event(SupervisorEvent {
        t_ns: k.saturating_mul(period_ns),
        tick: Some(k),
        process: p,
        event: e,
    });
}

/// Runs `scenario` with `plan` through the tasks; every message goes to `sink`.
pub fn run_chain(
    scenario: &Scenario,
    plan: &FaultPlan,
    model: &ChainModel,
    sink: &mut impl ChainSink,
) -> ChainEnd {
    run(scenario, plan, model, None, sink)
}

/// [`run_chain`] with what became of each tick's command held fixed: `fate(k)` for command
/// `k`, whatever the model's timing says (what the processes computed with those fates, as
/// [`nmpc_core::sim::simulate_fates`] is for the paper's arm in one loop, but through the
/// tasks, so for any arm):
/// - [`Fate::Applied`]: command `k` reaches the plant in time (the plant's gate still
///   judges it);
/// - [`Fate::Late`]: the controller computes it (its state moves on), it reaches the plant
///   after the deadline: the plant holds;
/// - [`Fate::Rejected`]: estimate `k` is not handed to the controller (its state does not
///   move, as a rejection leaves it) and the command the controller publishes for a stale
///   estimate reaches the plant, which holds;
/// - [`Fate::Skipped`]: the plant runs tick `k` without awaiting a command (its measurement
///   says so, the controller answers with a skipped tick's command), as a stopped plant's.
pub fn run_chain_fates(
    scenario: &Scenario,
    plan: &FaultPlan,
    model: &ChainModel,
    mut fate: impl FnMut(u64) -> Fate,
    sink: &mut impl ChainSink,
) -> ChainEnd {
    run(scenario, plan, model, Some(&mut fate), sink)
}

/// The plant's input for tick `k` from the controller's command `k` (if any, with when it is
/// at the plant), by the fate held fixed or else by the deadline; counts the late ones.
fn plant_input<'c>(
    command_k: &'c Option<(Command, u64)>,
    skipped: bool,
    fate: Option<Fate>,
    deadline: u64,
    published_ns: u64,
    end: &mut ChainEnd,
) -> (CommandIn<'c>, u64) {
    match command_k {
        _ if skipped => (CommandIn::Skipped, 0),
        Some((c, at)) if fate.map_or(*at <= deadline, |f| f != Fate::Late) => (
            CommandIn::Got {
                command: c,
                published_after_ns: published_ns,
            },
            *at,
        ),
        Some(_) => {
            end.late_commands += 1;
            (CommandIn::Missing, 0)
        }
        None => (CommandIn::Missing, 0),
    }
}

/// The chain's state between ticks: the three tasks, what the model's launcher knows of
/// each process, the plant's stop, and the followers' inboxes.
struct Chain<'a> {
    scenario: &'a Scenario,
    plan: &'a FaultPlan,
    model: &'a ChainModel,
    plant: PlantTask,
    observer: ObserverTask,
    controller: ControllerTask<'a>,
    observer_faults: TickFaults,
    controller_faults: TickFaults,
    start: Control,
    lives: Lives,
    /// The plant's stop: until which tick, by which fault.
    plant_stopped_until: Option<(u64, usize)>,
    measurements: Inbox<Measurement>,
    estimates: Inbox<Estimate>,
    end: ChainEnd,
}

/// The chain: each tick's fate from `fates` when given, else from the timing model.
fn run(
    scenario: &Scenario,
    plan: &FaultPlan,
    model: &ChainModel,
    mut fates: Option<&mut dyn FnMut(u64) -> Fate>,
    sink: &mut impl ChainSink,
) -> ChainEnd {
    let mut chain = Chain::new(scenario, plan, model);
    for k in 0..scenario.ticks {
        // The launcher's side: faults due at k, respawns and SIGCONTs due at k.
        if chain.launcher_faults(k, sink) {
            return chain.end;
        }
        chain.respawns(k, sink);
        let skipped = chain.plant_stopped(k, sink);
        let fate = fates.as_mut().map(|f| f(k));
        if !chain.tick(k, skipped || fate == Some(Fate::Skipped), fate, sink) {
            return chain.end;
        }
    }
    chain.end
}

impl<'a> Chain<'a> {
    fn new(scenario: &'a Scenario, plan: &'a FaultPlan, model: &'a ChainModel) -> Self {
        let observer_faults = plan.tick_faults(Role::Observer);
        let controller_faults = plan.tick_faults(Role::Controller);
        Self {
            scenario,
            plan,
            model,
            plant: PlantTask::new(scenario, plan.tick_faults(Role::Plant)),
            observer: ObserverTask::new(scenario, observer_faults.clone(), false),
            controller: ControllerTask::new(scenario, controller_faults.clone(), false)
                .with_mode(TimingMode::Realtime),
            observer_faults,
            controller_faults,
            start: Control::start(0, TimingMode::Realtime, 0, model.period_ns, scenario.ticks),
            lives: Lives {
                life: [Life::Up; 4],
                restarts: [0; 4],
            },
            plant_stopped_until: None,
            measurements: Inbox::new(),
            estimates: Inbox::new(),
            end: ChainEnd {
                ticks: 0,
                plant_gone: false,
                stopped: false,
                late_commands: 0,
            },
        }
    }

    /// The kills and stops due at tick `k`, as the launcher would send them; `true` when the
    /// plant was killed (the run ends there).
    fn launcher_faults(&mut self, k: u64, sink: &mut impl ChainSink) -> bool {
        let period = self.model.period_ns;
        for f in self.plan.signal_faults().filter(|f| f.start_tick == k) {
            let p = f.target;
            match f.action {
                FaultAction::Kill => {
                    let signal = "SIGKILL".into();
                    let injected = SupervisorEventKind::Injected {
                        fault: f.index,
                        signal,
                    };
                    emit(sink, period, k, p, injected);
                    let exited = SupervisorEventKind::Exited {
                        status: "signal 9 (SIGKILL)".into(),
                        expected: false,
                    };
                    emit(sink, period, k, p, exited);
                    if p == Role::Plant {
                        self.end.plant_gone = true;
                        self.end.ticks = k;
                        return true;
                    }
                    self.killed(k, p, sink);
                }
                FaultAction::Stop { .. } => {
                    let injected = SupervisorEventKind::Injected {
                        fault: f.index,
                        signal: "SIGSTOP".into(),
                    };
                    emit(sink, period, k, p, injected);
                    let until = k + f.active_ticks(self.scenario.h);
                    if p == Role::Plant {
                        self.plant_stopped_until = Some((until, f.index));
                    } else {
                        self.lives.life[p.index()] = Life::Stopped(until, f.index);
                    }
                }
                _ => {}
            }
        }
        false
    }

    /// Follower `p` killed at tick `k`: down until its respawn by its restart policy (the
    /// backoff doubling with each restart, then the model's respawn time), or for good; its
    /// inbox is gone with it.
    fn killed(&mut self, k: u64, p: Role, sink: &mut impl ChainSink) {
        let i = p.index();
        let policy = self.plan.restart.of(p);
        let restarts = self.lives.restarts[i];
        let back = (policy.policy == RestartPolicyKind::OnCrash && restarts < policy.max_restarts)
            .then(|| {
                let backoff_ns = policy
                    .backoff_ms
                    .saturating_mul(1_000_000)
                    .saturating_mul(1 << restarts.min(20));
                k + self
                    .model
                    .ticks(backoff_ns.saturating_add(self.model.respawn_ns))
                    .max(1)
            });
        if back.is_none() {
            let reason = if policy.policy == RestartPolicyKind::Never {
                "policy never".into()
            } else {
                "no restarts left".into()
            };
            let kind = SupervisorEventKind::NotRestarted { reason };
            emit(sink, self.model.period_ns, k, p, kind);
        }
        self.lives.life[i] = Life::Down(back);
        match p {
            Role::Observer => self.measurements.q.clear(),
            Role::Controller => self.estimates.q.clear(),
            _ => {}
        }
    }

    /// The respawns and SIGCONTs due at tick `k`: a respawned follower is a new task.
    fn respawns(&mut self, k: u64, sink: &mut impl ChainSink) {
        let period = self.model.period_ns;
        for p in Role::PROCESSES {
            let i = p.index();
            match self.lives.life[i] {
                Life::Down(Some(back)) if back == k => {
                    self.lives.restarts[i] += 1;
                    let kind = SupervisorEventKind::Restarted {
                        attempt: self.lives.restarts[i],
                        pid: 0,
                    };
                    emit(sink, period, k, p, kind);
                    let scenario = self.scenario;
                    match p {
                        Role::Observer => {
                            self.observer =
                                ObserverTask::new(scenario, self.observer_faults.clone(), true)
                        }
                        Role::Controller => {
                            self.controller =
                                ControllerTask::new(scenario, self.controller_faults.clone(), true)
                                    .with_mode(TimingMode::Realtime)
                        }
                        _ => {}
                    }
                    self.lives.life[i] = Life::Up;
                }
                Life::Stopped(until, fault) if until == k => {
                    emit(sink, period, k, p, SupervisorEventKind::Continued { fault });
                    self.lives.life[i] = Life::Up;
                }
                _ => {}
            }
        }
    }

    /// Whether the plant is stopped at tick `k` (its tick then runs as skipped); its SIGCONT
    /// when the stop ends there.
    fn plant_stopped(&mut self, k: u64, sink: &mut impl ChainSink) -> bool {
        match self.plant_stopped_until {
            Some((until, _)) if k < until => true,
            Some((until, fault)) => {
                if k == until {
                    let kind = SupervisorEventKind::Continued { fault };
                    emit(sink, self.model.period_ns, k, Role::Plant, kind);
                }
                self.plant_stopped_until = None;
                false
            }
            None => false,
        }
    }

    /// Tick `k` through the chain: the plant measures, the followers work through their
    /// backlogs, the plant ends the tick. `false` when the sink wants no more.
    fn tick(
        &mut self,
        k: u64,
        skipped: bool,
        fate: Option<Fate>,
        sink: &mut impl ChainSink,
    ) -> bool {
        let recording = sink.recording(k);
        let due = k.saturating_mul(self.model.period_ns);
        // Step 1: the plant measures.
        let mut clock = ModelClock { now_ns: due };
        let (mut m, injected) = self.plant.measure(k, due, skipped, &mut clock);
        let published_ns = clock.now_ns;
        m.header.publish_time_ns = published_ns;
        let published = injected == Injected::Publish;
        if published {
            if recording {
                sink.measurement(&m);
            }
            if self.lives.life[Role::Observer.index()].hears() {
                self.measurements.push(m, published_ns);
            }
        }
        self.observe(due, recording, sink);
        let deadline = self.model.deadline_ns(k, published_ns);
        let latest = published.then_some(&m);
        let command_k = self.control(k, due, (skipped, fate, deadline), latest, recording, sink);

        // The plant ends the tick.
        let (command, received_ns) = plant_input(
            &command_k,
            skipped,
            fate,
            deadline,
            published_ns,
            &mut self.end,
        );
        let timing = TickTiming {
            wake_ns: due,
            wake_lateness_ns: 0,
            measurement_published_ns: published_ns,
            command_received_ns: received_ns,
            integration_ns: 0,
        };
        let mut clock = ModelClock {
            now_ns: deadline.max(received_ns),
        };
        let tick = self.plant.finish(k, due, command, timing, &mut clock);
        let truth = wire::truth(k, due, &tick, self.plant.joints());
        self.end.ticks = k + 1;
        if recording && !sink.truth(&truth) {
            self.end.stopped = true;
            return false;
        }
        true
    }

    /// The observer: its backlog in order, when it runs.
    fn observe(&mut self, due: u64, recording: bool, sink: &mut impl ChainSink) {
        if !self.lives.life[Role::Observer.index()].works() {
            return;
        }
        while let Some((m_in, at)) = self.measurements.q.pop_front() {
            let received = at.max(due);
            let mut clock = ModelClock { now_ns: received };
            let mut e = match self.observer.step(&m_in, received, &mut clock) {
                Step::Publish { output, .. } | Step::Record(output) => output,
                _ => continue,
            };
            let out_ns = clock.now_ns.saturating_add(self.model.observer_ns);
            e.header.publish_time_ns = out_ns;
            if recording {
                sink.estimate(&e);
            }
            if self.lives.life[Role::Controller.index()].hears() {
                self.estimates.push(e, out_ns);
            }
        }
    }

    /// The controller: its backlog in order, when it runs (a restarted one given `latest`,
    /// the measurement of the tick, when it asks for what was applied); returns command `k`
    /// and when it is at the plant, if it counts for the tick (`fate` rejects estimate `k` or
    /// holds its command late).
    fn control(
        &mut self,
        k: u64,
        due: u64,
        (skipped, fate, deadline): (bool, Option<Fate>, u64),
        latest: Option<&Measurement>,
        recording: bool,
        sink: &mut impl ChainSink,
    ) -> Option<(Command, u64)> {
        let mut command_k = None;
        if !self.lives.life[Role::Controller.index()].works() {
            return command_k;
        }
        while let Some((e_in, at)) = self.estimates.q.pop_front() {
            let received = at.max(due);
            let latest = latest.filter(|_| self.controller.wants_applied());
            let mut clock = ModelClock { now_ns: received };
            let ours = e_in.header.seq == k;
            let step = if ours && fate == Some(Fate::Rejected) {
                let c = wire::rejected_command(
                    k,
                    e_in.header.sample_time_ns,
                    CommandStatus::StaleEstimate,
                    received,
                    self.plant.joints(),
                );
                Step::Publish {
                    output: c,
                    compute_ns: 0,
                    missed: 0,
                }
            } else {
                let start = Some(&self.start);
                self.controller
                    .step(&e_in, received, start, latest, &mut clock)
            };
            let (mut c, counts) = match step {
                Step::Publish { output, .. } => (output, true),
                Step::Record(output) => (output, false),
                _ => continue,
            };
            let mut at_plant = clock.now_ns.saturating_add(self.model.controller_ns);
            if ours && fate == Some(Fate::Late) {
                // Held late: it reaches the plant after the deadline, as a miss's does.
                at_plant = at_plant.max(deadline.saturating_add(1));
            }
            c.header.publish_time_ns = at_plant;
            if recording {
                sink.command(&c);
            }
            if counts && c.header.seq == k && !skipped {
                command_k = Some((c, at_plant));
            }
        }
        command_k
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::{simulate, Row, JOINTS};
    use nmpc_msgs::{CommandStatus, EstimateStatus, HoldReason, PlantState};

    /// Rows from truth k and estimate k, as the monitor assembles them.
    #[derive(Default)]
    struct Rows {
        est: Vec<Option<Estimate>>,
        rows: Vec<(u64, [f64; 8])>,
        commands: u64,
        events: Vec<SupervisorEvent>,
    }

    impl ChainSink for Rows {
        fn measurement(&mut self, _m: &Measurement) {}
        fn estimate(&mut self, e: &Estimate) {
            let k = e.header.seq as usize;
            if self.est.len() <= k {
                self.est.resize(k + 1, None);
            }
            self.est[k] = Some(*e);
        }
        fn command(&mut self, _c: &Command) {
            self.commands += 1;
        }
        fn truth(&mut self, t: &Truth) -> bool {
            let k = t.header.seq;
            if let Some(Some(e)) = self.est.get(k as usize) {
                self.rows.push((
                    k,
                    [
                        t.q[0],
                        t.q[1],
                        e.qhat[0],
                        e.qhat[1],
                        t.applied_u[0],
                        t.applied_u[1],
                        t.applied_eta[0],
                        t.applied_eta[1],
                    ],
                ));
            }
            true
        }
        fn event(&mut self, e: SupervisorEvent) {
            self.events.push(e);
        }
    }

    fn short(name: &str, secs: f64) -> Scenario {
        Scenario::load(name).unwrap().with_duration(secs).unwrap()
    }

    #[test]
    fn without_faults_the_chain_is_the_simulation_bit_for_bit() {
        let s = short("paper-disturbance-integral", 0.3);
        let plan = FaultPlan::empty();
        let mut sink = Rows::default();
        let end = run_chain(&s, &plan, &ChainModel::for_scenario(&s), &mut sink);
        assert_eq!(end.ticks, s.ticks);
        assert_eq!(end.late_commands, 0);
        let mut expected: Vec<Row<JOINTS>> = Vec::new();
        simulate(&s, |r| expected.push(*r));
        assert_eq!(sink.rows.len(), expected.len());
        for ((k, got), want) in sink.rows.iter().zip(&expected) {
            let want = [
                want.q[0],
                want.q[1],
                want.qhat[0],
                want.qhat[1],
                want.u[0],
                want.u[1],
                want.eta[0],
                want.eta[1],
            ];
            assert_eq!(got.map(f64::to_bits), want.map(f64::to_bits), "tick {k}");
        }
    }

    /// Everything a test looks at, per tick.
    #[derive(Default)]
    struct Log {
        holds: Vec<HoldReason>,
        safe: Vec<bool>,
        truths: Vec<Truth>,
        estimates: Vec<(u64, EstimateStatus)>,
        commands: Vec<(u64, CommandStatus)>,
        events: Vec<SupervisorEvent>,
    }

    impl ChainSink for Log {
        fn measurement(&mut self, _m: &Measurement) {}
        fn estimate(&mut self, e: &Estimate) {
            self.estimates.push((e.header.seq, e.status()));
        }
        fn command(&mut self, c: &Command) {
            self.commands.push((c.header.seq, c.status()));
        }
        fn truth(&mut self, t: &Truth) -> bool {
            self.holds.push(HoldReason::from_u32(t.hold_reason));
            self.safe
                .push(PlantState::from_u32(t.plant_state) == PlantState::Safe);
            self.truths.push(*t);
            true
        }
        fn event(&mut self, e: SupervisorEvent) {
            self.events.push(e);
        }
    }

    /// The default scenario for 0.1 s (1000 ticks) with `faults` (TOML), the fault at tick 100.
    fn run_plan(faults: &str) -> (Scenario, ChainEnd, Log) {
        let s = short("paper-disturbance-integral", 0.1);
        let plan = FaultPlan::from_toml(faults, "t.toml", "t", s.h, 0.1).unwrap();
        let mut log = Log::default();
        let end = run_chain(&s, &plan, &ChainModel::for_scenario(&s), &mut log);
        (s, end, log)
    }

    /// The ticks whose hold reason is not `Applied`, as one range (or none).
    fn held(log: &Log) -> Option<(u64, u64)> {
        let ticks: Vec<u64> = (0..log.holds.len() as u64)
            .filter(|&k| log.holds[k as usize] != HoldReason::Applied)
            .collect();
        let (&a, &b) = (ticks.first()?, ticks.last()?);
        assert_eq!(
            ticks.len() as u64,
            b - a + 1,
            "holds not one stretch: {ticks:?}"
        );
        Some((a, b + 1))
    }

    fn safe_ticks(log: &Log) -> (u64, Option<u64>) {
        let n = log.safe.iter().filter(|s| **s).count() as u64;
        (n, log.safe.iter().position(|s| *s).map(|k| k as u64))
    }

    /// The safe state comes on the `safe_after_ticks`-th tick without a valid command.
    fn safe_from(s: &Scenario, first_miss: u64) -> u64 {
        first_miss + u64::from(s.safety.safe_after_ticks) - 1
    }

    #[test]
    fn a_drop_of_the_observer_holds_then_makes_the_plant_safe_for_the_rest_of_it() {
        let (s, end, log) = run_plan(
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.01\nticks = 20\n",
        );
        assert_eq!(end.ticks, 1000);
        assert_eq!(held(&log), Some((100, 120)));
        assert!(log.holds[100..120]
            .iter()
            .all(|h| *h == HoldReason::Missing));
        let first = safe_from(&s, 100);
        assert_eq!(safe_ticks(&log), (120 - first, Some(first)));
        assert!(!log.estimates.iter().any(|(k, _)| (100..120).contains(k)));
    }

    #[test]
    fn a_corrupt_command_is_held_by_the_gate_and_never_reaches_the_arm() {
        let (_, _, log) = run_plan(
            "[[fault]]\nkind = \"corrupt\"\ntarget = \"controller\"\nstart_s = 0.01\nticks = 5\nvalue = \"nan\"\n",
        );
        assert_eq!(held(&log), Some((100, 105)));
        assert!(log.holds[100..105]
            .iter()
            .all(|h| *h == HoldReason::NotFinite));
        assert_eq!(
            safe_ticks(&log).0,
            0,
            "5 ticks are fewer than safe_after_ticks"
        );
        assert!(log
            .truths
            .iter()
            .all(|t| t.applied_u.as_slice().iter().all(|u| u.is_finite())));
    }

    #[test]
    fn a_corrupt_measurement_is_predicted_over_by_the_observer() {
        let (_, _, log) = run_plan(
            "[[fault]]\nkind = \"corrupt\"\ntarget = \"plant\"\nstart_s = 0.01\nticks = 5\nvalue = \"inf\"\n",
        );
        let predicted: Vec<u64> = log
            .estimates
            .iter()
            .filter(|(_, st)| *st == EstimateStatus::Predicted)
            .map(|(k, _)| *k)
            .collect();
        assert_eq!(predicted, (100..105).collect::<Vec<_>>());
        assert_eq!(held(&log), None, "every command applied");
    }

    #[test]
    fn a_delay_is_a_miss_exactly_when_the_modelled_loop_passes_the_deadline() {
        let m = ChainModel::for_scenario(&short("paper-disturbance-integral", 0.1));
        // Tick k is due at k h; command k must be at the plant by 85 us after (15 % of the
        // period kept for the tick's end), and the loop's model takes 30 us.
        let spare_us = (m.deadline_ns(100, 100 * m.period_ns)
            - 100 * m.period_ns
            - m.observer_ns
            - m.controller_ns)
            / 1_000;
        assert_eq!(spare_us, 55);
        let plan = |extra: u64| {
            format!(
                "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.01\nticks = 200\nextra_us = {extra}\n"
            )
        };
        let (_, end, log) = run_plan(&plan(spare_us));
        assert_eq!((held(&log), end.late_commands), (None, 0));
        let (s, end, log) = run_plan(&plan(spare_us + 1));
        assert_eq!(held(&log), Some((100, 300)));
        assert_eq!(end.late_commands, 200);
        let first = safe_from(&s, 100);
        assert_eq!(safe_ticks(&log), (300 - first, Some(first)));
    }

    #[test]
    fn a_killed_controller_comes_back_after_its_backoff_and_resumes() {
        let (s, end, log) = run_plan(
            "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 0.01\n\
             [restart.controller]\npolicy = \"on-crash\"\nbackoff_ms = 10\n",
        );
        let m = ChainModel::for_scenario(&s);
        let back = 100 + (10_000_000 + m.respawn_ns) / m.period_ns;
        assert_eq!(back, 350);
        assert_eq!(end.ticks, 1000);
        assert_eq!(held(&log), Some((100, back)));
        assert!(log.commands.contains(&(back, CommandStatus::Resumed)));
        assert!(!log.commands.iter().any(|(k, _)| (100..back).contains(k)));
        let first = safe_from(&s, 100);
        assert_eq!(safe_ticks(&log), (back - first, Some(first)));
        let kinds: Vec<_> = log
            .events
            .iter()
            .map(|e| (e.tick, std::mem::discriminant(&e.event)))
            .collect();
        assert_eq!(kinds.len(), 3, "{:?}", log.events);
        assert_eq!(kinds[2].0, Some(back));
    }

    #[test]
    fn a_killed_observer_restarts_from_two_measurements() {
        let (_, _, log) = run_plan(
            "[[fault]]\nkind = \"kill\"\ntarget = \"observer\"\nstart_s = 0.01\n\
             [restart.observer]\npolicy = \"on-crash\"\nbackoff_ms = 10\n",
        );
        // Back at tick 350: its first measurement seeds the velocity, the second answers.
        assert!(log.estimates.contains(&(351, EstimateStatus::Restarted)));
        assert!(!log.estimates.iter().any(|(k, _)| (100..351).contains(k)));
        assert_eq!(held(&log), Some((100, 351)));
    }

    #[test]
    fn a_stopped_observer_works_through_its_backlog_which_the_controller_rejects_as_stale() {
        let (s, _, log) = run_plan(
            "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 0.01\nduration_s = 0.05\n",
        );
        // SIGCONT at tick 600: estimates 100..599 come then, all at once, in order.
        let late: Vec<u64> = log
            .estimates
            .iter()
            .map(|(k, _)| *k)
            .filter(|k| (100..600).contains(k))
            .collect();
        assert_eq!(late, (100..600).collect::<Vec<_>>());
        // Estimate j reaches the controller at 600 h + the observer's latency: older than
        // stale_estimate_ticks periods since measurement j, it is rejected; the fresher ones
        // are answered, but too late for their ticks.
        let m = ChainModel::for_scenario(&s);
        let stale = u64::from(s.safety.stale_estimate_ticks) * m.period_ns;
        let expected = (100..600u64)
            .filter(|j| (600 - j) * m.period_ns + m.observer_ns > stale)
            .count();
        let rejected = log
            .commands
            .iter()
            .filter(|(_, st)| *st == CommandStatus::StaleEstimate)
            .count();
        assert_eq!((rejected, expected), (491, 491));
        assert_eq!(held(&log), Some((100, 600)));
    }

    #[test]
    fn a_stopped_plant_skips_the_ticks_that_fell_due() {
        let (_, _, log) = run_plan(
            "[[fault]]\nkind = \"stop\"\ntarget = \"plant\"\nstart_s = 0.01\nduration_s = 0.05\n",
        );
        assert_eq!(held(&log), Some((100, 600)));
        assert!(log.holds[100..600]
            .iter()
            .all(|h| *h == HoldReason::Skipped));
        assert!(log
            .commands
            .iter()
            .filter(|(k, _)| (100..600).contains(k))
            .all(|(_, st)| *st == CommandStatus::SkippedTick));
    }

    #[test]
    fn a_killed_plant_ends_the_run_at_its_tick() {
        let (_, end, log) =
            run_plan("[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nstart_s = 0.01\n");
        assert!(end.plant_gone);
        assert_eq!((end.ticks, log.truths.len()), (100, 100));
    }

    #[test]
    fn the_same_plan_gives_the_same_bits() {
        let plan = "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 0.01\n\
                    [restart.controller]\npolicy = \"on-crash\"\nbackoff_ms = 10\n";
        let (_, _, a) = run_plan(plan);
        let (_, _, b) = run_plan(plan);
        let bits = |l: &Log| -> Vec<u64> {
            l.truths
                .iter()
                .flat_map(|t| {
                    t.q.as_slice()
                        .iter()
                        .chain(t.applied_u.as_slice())
                        .map(|v| v.to_bits())
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        assert_eq!(bits(&a), bits(&b));
        assert_eq!(a.events, b.events);
    }

    /// What became of each command of a logged run, as `launch replay` reads a record's:
    /// a skipped tick, a command the controller rejected, any other hold (computed, not
    /// applied), else applied.
    fn fates_of(log: &Log) -> Vec<Fate> {
        let rejected: std::collections::HashSet<u64> = log
            .commands
            .iter()
            .filter(|(_, st)| st.is_rejected())
            .map(|(k, _)| *k)
            .collect();
        (0..log.holds.len() as u64)
            .map(|k| match log.holds[k as usize] {
                HoldReason::Skipped => Fate::Skipped,
                _ if rejected.contains(&k) => Fate::Rejected,
                HoldReason::Applied => Fate::Applied,
                _ => Fate::Late,
            })
            .collect()
    }

    /// The truths' values, by their bits: the true state, the applied torque and eta^, the
    /// safe state.
    fn truth_bits(log: &Log) -> Vec<Vec<u64>> {
        log.truths
            .iter()
            .map(|t| {
                let mut v: Vec<u64> = [&t.q, &t.qdot, &t.applied_u, &t.applied_eta]
                    .iter()
                    .flat_map(|x| x.as_slice().iter().map(|v| v.to_bits()))
                    .collect();
                v.push(u64::from(t.plant_state));
                v
            })
            .collect()
    }

    #[test]
    fn a_faulted_runs_fates_held_fixed_reproduce_it_bit_for_bit_without_the_faults() {
        let plans = [
            // Late commands.
            "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.01\nticks = 200\nextra_us = 60\n",
            // Stale estimates rejected, the freshest of the backlog computed too late.
            "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 0.01\nduration_s = 0.05\n",
            // Skipped ticks.
            "[[fault]]\nkind = \"stop\"\ntarget = \"plant\"\nstart_s = 0.01\nduration_s = 0.05\n",
        ];
        for plan in plans {
            let (s, _, faulted) = run_plan(plan);
            let fates = fates_of(&faulted);
            let kinds = [Fate::Late, Fate::Rejected, Fate::Skipped];
            assert!(
                kinds.iter().any(|f| fates.contains(f)),
                "{plan}: every command applied"
            );
            let mut log = Log::default();
            let end = run_chain_fates(
                &s,
                &FaultPlan::empty(),
                &ChainModel::for_scenario(&s),
                |k| fates[k as usize],
                &mut log,
            );
            assert_eq!(end.ticks, s.ticks);
            assert_eq!(fates_of(&log), fates, "{plan}");
            let (a, b) = (truth_bits(&faulted), truth_bits(&log));
            assert_eq!(a.len(), b.len());
            let first = a.iter().zip(&b).position(|(x, y)| x != y);
            assert_eq!(first, None, "{plan}: truths differ");
            // Not so without the fates: they are what made the run what it was.
            let mut plain = Log::default();
            let model = ChainModel::for_scenario(&s);
            run_chain(&s, &FaultPlan::empty(), &model, &mut plain);
            assert!(
                truth_bits(&plain) != a,
                "{plan}: the faults changed nothing"
            );
        }
    }

    #[test]
    fn with_every_command_applied_the_fates_are_the_plain_chain_for_an_arm_too() {
        let arm = nmpc_urdf::loop_scenario::load("panda-tracking", None)
            .unwrap()
            .with_duration(0.02)
            .unwrap();
        let plain = short("paper-disturbance-integral", 0.05);
        for s in [plain, arm] {
            let model = ChainModel::for_scenario(&s);
            let (mut a, mut b) = (Log::default(), Log::default());
            run_chain(&s, &FaultPlan::empty(), &model, &mut a);
            run_chain_fates(&s, &FaultPlan::empty(), &model, |_| Fate::Applied, &mut b);
            assert_eq!(a.truths.len() as u64, s.ticks);
            assert!(truth_bits(&a) == truth_bits(&b), "{}", s.source);
            assert_eq!(a.commands, b.commands);
        }
    }

    #[test]
    fn a_held_fate_acts_on_its_tick_alone() {
        let s = short("paper-disturbance-integral", 0.02);
        let fate = |k: u64| match k {
            50 => Fate::Late,
            60 => Fate::Rejected,
            70 => Fate::Skipped,
            _ => Fate::Applied,
        };
        let mut log = Log::default();
        let end = run_chain_fates(
            &s,
            &FaultPlan::empty(),
            &ChainModel::for_scenario(&s),
            fate,
            &mut log,
        );
        assert_eq!(end.late_commands, 1);
        let holds: Vec<(usize, HoldReason)> = log
            .holds
            .iter()
            .copied()
            .enumerate()
            .filter(|(_, h)| *h != HoldReason::Applied)
            .collect();
        assert_eq!(
            holds,
            [
                (50, HoldReason::Missing),
                (60, HoldReason::Rejected),
                (70, HoldReason::Skipped)
            ]
        );
        let status = |k: u64| log.commands.iter().find(|(j, _)| *j == k).unwrap().1;
        assert_eq!(status(50), CommandStatus::Valid);
        assert_eq!(status(60), CommandStatus::StaleEstimate);
        assert_eq!(status(70), CommandStatus::SkippedTick);
    }
}
