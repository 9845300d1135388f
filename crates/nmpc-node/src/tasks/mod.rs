//! The loop's tasks: the observer's and the controller's per-tick work and the plant's,
//! each a pure state machine built from the scenario, its fault plan and whether it is a
//! restart, stepped with its input and a clock passed in. The processes drive them live
//! (`observer-proc`, `controller-proc`, `plant-proc`, through [`crate::follower`] and the
//! plant's loop); [`chain`] drives the same tasks in one process, tick by tick, for
//! `launch simulate`. Every rule of the loop (gate, safe state, rejection, staleness,
//! prediction over gaps, restart, resume from the applied eta^, injected faults) lives here,
//! once.

pub mod chain;
pub mod controller;
pub mod observer;
pub mod plant;

use nmpc_core::faults::DelayMode;
use nmpc_core::Role;
use nmpc_msgs::{Control, Measurement, Message};

pub use controller::ControllerTask;
pub use observer::ObserverTask;
pub use plant::PlantTask;

/// What a step made of one input sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step<Out> {
    /// Publish this output; `missed` input ticks were skipped before this one (0 normally).
    Publish {
        /// The output of this tick.
        output: Out,
        /// Its compute time, ns.
        compute_ns: u64,
        /// Input ticks that never arrived before this one.
        missed: u64,
    },
    /// A warm-up round's answer (computed on a copy of the state, which did not change):
    /// publish it, count it apart.
    WarmUp(Out),
    /// The input was invalid (wrong joint count, not finite): skipped, no output.
    Invalid,
    /// An output was made but is withheld (a drop fault, or a restarted observer's first
    /// measurement, which only seeds its velocity): nothing published.
    Withheld,
    /// The input's seq did not progress (a duplicate or older sample): skipped.
    Stale,
    /// An output for the record only: a skipped tick's command, which the plant does not
    /// await (it ran the tick without the controller). Published, counted apart.
    Record(Out),
}

/// The shape the observer's and the controller's tasks share, so that one runner
/// ([`crate::runner::run_follower`]) drives either as a process: one input topic in, one
/// output topic out, the plant's `Start` for the schedule, and (a restarted controller only)
/// the newest measurement, for what the plant applied.
pub trait FollowerTask {
    /// The input message (measurement, estimate).
    type In: Message;
    /// The output message (estimate, command).
    type Out: Message;
    /// Its role: its ports in the topology, its faults in a plan.
    const ROLE: Role;

    /// One input: `received_ns` when it was taken, `start` the plant's `Start` once seen,
    /// `applied` the newest measurement when [`FollowerTask::wants_applied`] asked for it.
    fn step(
        &mut self,
        input: &Self::In,
        received_ns: u64,
        start: Option<&Control>,
        applied: Option<&Measurement>,
        clock: &mut impl Clock,
    ) -> Step<Self::Out>;

    /// True while the task wants the newest measurement with its next input.
    fn wants_applied(&self) -> bool {
        false
    }

    /// What a restarted task does first, for the start line.
    fn restart_note(&self) -> &'static str;

    /// Its own in-process faults, to merge a hand fault's order into.
    fn faults_mut(&mut self) -> &mut nmpc_core::faults::TickFaults;

    /// What the task did, for the process's summary line.
    fn summary(&self) -> String;
}

/// The clock a task reads (its compute time, the integration's) and that a delay fault
/// spends. In a process: CLOCK_MONOTONIC and a real sleep or spin (any `FnMut() -> u64` is
/// such a clock, e.g. `nmpc_rt::now_ns`); in the in-process chain: [`ModelClock`], whose time
/// is the model's.
pub trait Clock {
    /// Now, ns.
    fn now_ns(&mut self) -> u64;
    /// A delay fault's extra time.
    fn burn(&mut self, extra_ns: u64, mode: DelayMode);
}

impl<F: FnMut() -> u64> Clock for F {
    #[inline]
    fn now_ns(&mut self) -> u64 {
        self()
    }

    #[inline]
    fn burn(&mut self, extra_ns: u64, mode: DelayMode) {
        crate::burn(extra_ns, mode);
    }
}

/// The chain's clock: time moves only by what the model adds (a stage's modelled latency, a
/// delay fault's extra time), so that a run is a pure function of its inputs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ModelClock {
    /// Now, ns.
    pub now_ns: u64,
}

impl Clock for ModelClock {
    #[inline]
    fn now_ns(&mut self) -> u64 {
        self.now_ns
    }

    #[inline]
    fn burn(&mut self, extra_ns: u64, _mode: DelayMode) {
        self.now_ns = self.now_ns.saturating_add(extra_ns);
    }
}
