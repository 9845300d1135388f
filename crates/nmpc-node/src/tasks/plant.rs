//! The plant's task (docs/processes.md step 4, docs/design.md section 5 steps 1 and 6): the true
//! arm, the gate that judges each command, the safe state over ticks without a valid one,
//! and the plant's own delay, drop and corrupt faults. The plant's loop (its pacing, waits,
//! skipping and ports) is the process's; what a tick does with what it got is here.

use nmpc_core::faults::TickFaults;
use nmpc_core::gate::{CommandGate, Reject};
use nmpc_core::njoint::{JointVector, LoopArm, LoopPlant, SaturationCount, MAX_JOINTS};
use nmpc_core::safe::SafeSupervisor;
use nmpc_core::Scenario;
use nmpc_msgs::{Command, Measurement, TickKind};

use super::Clock;
use crate::wire::{self, AppliedTick, PlantTick, TickTiming};
use crate::{Injected, InjectedCounts};

/// What the plant keeps of a period for the end of a tick (integration and truth, a few
/// microseconds) when it waits for the command: 15 % of the period, 15 us at 10 kHz.
#[inline]
pub const fn next_tick_reserve_ns(period_ns: u64) -> u64 {
    period_ns * 15 / 100
}

/// The realtime plant's deadline for command `k` (the one rule, for the process and for the
/// chain's model): the loop's budget after measurement `k` was published at `published_ns`,
/// but never later than [`next_tick_reserve_ns`] before tick `k + 1` is due (tick `k` is due at
/// `t0_ns + k * period_ns`). A late command is a miss either way, and waiting for it into the
/// next period would make the next tick late too, and the one after it: a spiral.
#[inline]
pub fn command_deadline_ns(
    t0_ns: u64,
    period_ns: u64,
    budget_ns: u64,
    k: u64,
    published_ns: u64,
) -> u64 {
    let next_due = k
        .saturating_add(1)
        .saturating_mul(period_ns)
        .saturating_add(t0_ns);
    published_ns
        .saturating_add(budget_ns)
        .min(next_due.saturating_sub(next_tick_reserve_ns(period_ns)))
}

/// What the plant has of command `k` when it ends tick `k`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandIn<'a> {
    /// Command `k`, received; `published_after_ns` is when measurement `k` was published (a
    /// command must come after it: causality).
    Got {
        /// The command.
        command: &'a Command,
        /// When measurement `k` was published, ns.
        published_after_ns: u64,
    },
    /// It did not come in time (a deadline miss; the plant holds).
    Missing,
    /// The plant ran the tick without awaiting one (it woke a period or more late).
    Skipped,
}

/// The plant's per-tick work: a pure function of its state, what it got and the clock (which
/// only times the integration).
#[derive(Debug, Clone)]
pub struct PlantTask {
    /// The true arm, its actuators and its disturbance.
    pub stage: LoopPlant,
    /// The arm's joint count n.
    n: usize,
    /// Validates each command and holds the last valid torque.
    pub gate: CommandGate<MAX_JOINTS>,
    /// Counts ticks without a valid command; the safe state.
    pub supervisor: SafeSupervisor<MAX_JOINTS>,
    /// The nominal model (the safe state's gravity compensation).
    model: LoopArm,
    /// Period h, s (t_k = k h, bit-identical to the simulation).
    h: f64,
    /// The plant's own delay, drop and corrupt faults.
    faults: TickFaults,
    /// What was applied over the last tick (the next measurement says so).
    prev: AppliedTick,
    /// Ticks whose measurement the plant's own faults changed.
    pub injected: InjectedCounts,
    /// Torques that were not finite after the gate and the safe state (never integrated:
    /// replaced by zero). Always 0 unless there is a bug.
    pub nonfinite_blocked: u64,
}

impl PlantTask {
    /// Its own in-process faults, to merge a hand fault's order into.
    pub fn faults_mut(&mut self) -> &mut TickFaults {
        &mut self.faults
    }

    /// The plant of a scenario at its initial state, with its own faults.
    pub fn new(s: &Scenario, faults: TickFaults) -> Self {
        Self {
            stage: s.plant_stage(),
            n: s.joints(),
            gate: CommandGate::new(s.bounds.divergence_limit, s.torque_limit()),
            supervisor: s.safe_supervisor(),
            model: s.loop_arm(),
            h: s.h,
            faults,
            prev: AppliedTick {
                u: s.initial_torque(),
                ..AppliedTick::none()
            },
            injected: InjectedCounts::default(),
            nonfinite_blocked: 0,
        }
    }

    /// Step 1 of tick `k`: measurement `y_k` with what was applied over `[t_{k-1}, t_k)`,
    /// marked skipped when the plant runs the tick without awaiting a command, after the
    /// plant's own faults (a delay burns its time here; a corrupt one changes `y`). With
    /// [`Injected::Withhold`] (a drop fault) it must not be published.
    #[inline]
    pub fn measure(
        &mut self,
        k: u64,
        sample_time_ns: u64,
        skipped: bool,
        clock: &mut impl Clock,
    ) -> (Measurement, Injected) {
        let y = self.stage.measure();
        let mut msg = wire::measurement(k, sample_time_ns, &y, &self.prev, self.n);
        if skipped {
            msg.header.kind = TickKind::Skipped as u32;
        }
        let injected = crate::inject(&self.faults, k, &mut self.injected, |v| msg.y[0] = v, clock);
        (msg, injected)
    }

    /// The rest of tick `k`: the gate judges what came (command `k` if present and valid: of
    /// tick `k`, published after measurement `k`, marked valid by the controller, finite,
    /// within the limits; else the last applied torque, held), the safe state after
    /// `safe_after_ticks` such ticks, then step 6: integrate from `t_k` to `t_{k+1}` with
    /// `u_k + b(t_k)` held. `timing` is the loop's; its `integration_ns` is measured here with
    /// `clock`.
    #[inline]
    pub fn finish(
        &mut self,
        k: u64,
        sample_time_ns: u64,
        command: CommandIn<'_>,
        mut timing: TickTiming,
        clock: &mut impl Clock,
    ) -> PlantTick {
        let judged = match command {
            CommandIn::Skipped => Err(Reject::Skipped),
            CommandIn::Missing => Err(Reject::Missing),
            CommandIn::Got {
                command,
                published_after_ns,
            } => wire::judge_command(command, sample_time_ns, published_after_ns, self.n),
        };
        let verdict = self.gate.apply_checked(judged);
        let (q, qdot) = self.stage.state();
        let safe = self.supervisor.step(&mut self.model, &verdict, &q, &qdot);
        let mut applied = AppliedTick::after_safety(k, &verdict, &safe, self.prev.seq);
        if !applied.u.iter().all(|x| x.is_finite()) {
            // Unreachable by construction (the gate and the safe torque are finite); a last
            // line of defence: a NaN never reaches the integrator.
            self.nonfinite_blocked += 1;
            applied.u = JointVector::zeros();
        }
        let t_k = k as f64 * self.h;
        let integration_start = clock.now_ns();
        // The actuators give what they can of the torque (the paper's: all of it).
        let actuated = self.stage.advance(t_k, &applied.u);
        applied.u = actuated.u;
        let disturbance = actuated.b;
        timing.integration_ns = clock.now_ns().saturating_sub(integration_start);
        self.prev = applied;
        PlantTick {
            q,
            qdot,
            applied,
            hold: wire::hold_reason(verdict.held),
            disturbance,
            timing,
        }
    }

    /// The measured angles now (the warm-up rounds' `y`).
    pub fn angles(&self) -> JointVector {
        self.stage.measure()
    }

    /// The arm's joint count n.
    pub fn joints(&self) -> usize {
        self.n
    }

    /// Ticks each actuator saturated (none for the paper's arm).
    pub fn saturation(&self) -> SaturationCount {
        self.stage.saturation()
    }
}
