//! The whole algorithm of docs/design.md section 5 in one process, with no IPC: the reference
//! that the distributed modes are held against.

use crate::row::Row;
use crate::scenario::Scenario;
use crate::stages::{ControllerStage, ObserverStage, PlantStage};
use crate::{Vector, JOINTS};

/// How a simulation ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOutcome {
    /// Rows produced (ticks run).
    pub ticks: u64,
    /// The first tick whose row diverged, if any (the run stops there).
    pub diverged_at: Option<u64>,
    /// Ticks the plant spent in its safe state ([`simulate_fates`]; 0 for [`simulate`],
    /// where every command is applied).
    pub safe_ticks: u64,
}

/// Runs the scenario, handing every recorded row to `on_row` in tick order. Stops at the
/// first row that diverges (non-finite, or beyond the divergence limit): that row is
/// recorded and its command is never integrated.
pub fn simulate(s: &Scenario, mut on_row: impl FnMut(&Row<JOINTS>)) -> SimOutcome {
    let mut plant = PlantStage::new(s);
    let mut observer = ObserverStage::new(s);
    let mut controller = ControllerStage::new(s);
    let mut u_eta_prev = Vector::<JOINTS>::zeros();
    for k in 0..s.ticks {
        let t = s.time_of(k);
        let y = plant.measure();
        let x = observer.update(&y, &u_eta_prev);
        let cmd = controller.update(k, t, &x);
        let row = Row {
            t,
            q: plant.arm.q,
            dq: plant.arm.dq,
            qhat: x.q,
            dqhat: x.v,
            qr: cmd.reference.q,
            dqr: cmd.reference.dq,
            u: cmd.torque.u,
            eta: cmd.eta,
        };
        on_row(&row);
        if row.diverged(s.bounds.divergence_limit) {
            return SimOutcome {
                ticks: k + 1,
                diverged_at: Some(k),
                safe_ticks: 0,
            };
        }
        plant.advance(t, &cmd.torque.u);
        u_eta_prev = cmd.torque.u + cmd.eta;
    }
    SimOutcome {
        ticks: s.ticks,
        diverged_at: None,
        safe_ticks: 0,
    }
}

/// What became of a tick's command in a real-time run, as far as the algorithm is concerned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Command `k` was applied.
    Applied,
    /// Command `k` came too late (a deadline miss): the controller computed it (its state moved
    /// on), the plant never applied it.
    Late,
    /// The controller rejected estimate `k` (stale or invalid): its state did not move, the
    /// plant applied nothing of it.
    Rejected,
    /// The plant skipped tick `k` (it woke a period or more late): the controller was not asked.
    Skipped,
}

/// [`simulate`] with the plant's side of a real-time loop whose commands can be missing: the
/// plant's [`CommandGate`](crate::gate::CommandGate) and
/// [`SafeSupervisor`](crate::safe::SafeSupervisor) decide what is applied, the observer is
/// fed what was applied, and the controller is told whether its previous command was applied
/// (as the processes do through the measurement). `fate(k)` says what became of command `k`.
///
/// This is what a realtime run with those fates computes, bit for bit (the observer sees every
/// measurement, the controller every estimate it answers, the plant holds through the same
/// gate). With every command applied, the rows are bit-identical to [`simulate`]'s. The
/// recorded torque of a row is the one applied. Stops at the first diverged row.
pub fn simulate_fates(
    s: &Scenario,
    mut fate: impl FnMut(u64) -> Fate,
    mut on_row: impl FnMut(&Row<JOINTS>),
) -> SimOutcome {
    use crate::gate::{CommandGate, Reject};
    use crate::safe::SafeSupervisor;
    let mut plant = PlantStage::new(s);
    let mut observer = ObserverStage::new(s);
    let mut controller = ControllerStage::new(s);
    let mut gate = CommandGate::new(s.bounds.divergence_limit, s.controller.torque_limit);
    let mut supervisor = SafeSupervisor::for_scenario(s);
    let mut u_eta_prev = Vector::<JOINTS>::zeros();
    let mut previous_applied = true;
    for k in 0..s.ticks {
        let t = s.time_of(k);
        let y = plant.measure();
        let x = observer.update(&y, &u_eta_prev);
        let judged = match fate(k) {
            Fate::Applied => {
                let cmd = controller.update_after(k, t, &x, previous_applied);
                Ok((cmd.torque.u, cmd.eta))
            }
            Fate::Late => {
                controller.update_after(k, t, &x, previous_applied);
                Err(Reject::Missing)
            }
            Fate::Rejected => Err(Reject::Rejected),
            Fate::Skipped => Err(Reject::Skipped),
        };
        let verdict = gate.apply_checked(judged);
        let applied = supervisor.step(&mut { s.model }, &verdict, &plant.arm.q, &plant.arm.dq);
        let r = s.reference.at(t);
        let row = Row {
            t,
            q: plant.arm.q,
            dq: plant.arm.dq,
            qhat: x.q,
            dqhat: x.v,
            qr: r.q,
            dqr: r.dq,
            u: applied.u,
            eta: applied.eta,
        };
        on_row(&row);
        if row.diverged(s.bounds.divergence_limit) {
            return SimOutcome {
                ticks: k + 1,
                diverged_at: Some(k),
                safe_ticks: supervisor.safe_ticks,
            };
        }
        plant.advance(t, &applied.u);
        u_eta_prev = applied.u + applied.eta;
        previous_applied = verdict.held.is_none();
    }
    SimOutcome {
        ticks: s.ticks,
        diverged_at: None,
        safe_ticks: supervisor.safe_ticks,
    }
}

/// [`simulate_fates`] where `missed(k)` makes command `k` [`Fate::Late`] and every other one
/// applied.
pub fn simulate_with_misses(
    s: &Scenario,
    mut missed: impl FnMut(u64) -> bool,
    on_row: impl FnMut(&Row<JOINTS>),
) -> SimOutcome {
    simulate_fates(
        s,
        |k| if missed(k) { Fate::Late } else { Fate::Applied },
        on_row,
    )
}

/// SplitMix64: a seeded generator with no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in lo..=hi.
    fn range(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next() % (hi - lo + 1)
    }
}

/// A seeded pseudo-random burst of deadline misses, as a host's stalls come in dense bursts
/// (docs/not-yet.md, issue 9): the fate of each tick in `[start, start + len)`, every
/// other command applied. The same seed gives the same burst on every build.
#[derive(Debug, Clone, PartialEq)]
pub struct MissBurst {
    /// The burst's first tick.
    pub start: u64,
    /// The fate of each of its ticks.
    pub fates: Vec<Fate>,
}

impl MissBurst {
    /// The window cut into stretches of 1..=400 ticks, each one of: every command applied;
    /// every one missing (Late, Skipped or Rejected, one kind for the stretch); or each tick's
    /// missing with probability 1/2 (Late or Skipped at random): about half the window's
    /// commands missing, in the clustered way a host's stalls come.
    pub fn seeded(seed: u64, start: u64, len: u64) -> Self {
        let mut rng = Rng(seed);
        let mut fates = Vec::with_capacity(len as usize);
        while (fates.len() as u64) < len {
            let n = rng.range(1, 400);
            let kind = rng.next() % 6;
            for _ in 0..n {
                let coin = rng.next();
                fates.push(match kind {
                    0 | 1 => Fate::Applied,
                    2 => Fate::Late,
                    3 => {
                        if coin.is_multiple_of(2) {
                            Fate::Skipped
                        } else {
                            Fate::Rejected
                        }
                    }
                    _ => match coin % 4 {
                        0 | 1 => Fate::Applied,
                        2 => Fate::Late,
                        _ => Fate::Skipped,
                    },
                });
            }
        }
        fates.truncate(len as usize);
        Self { start, fates }
    }

    /// The fate of command `k`.
    pub fn fate(&self, k: u64) -> Fate {
        k.checked_sub(self.start)
            .and_then(|i| self.fates.get(i as usize).copied())
            .unwrap_or(Fate::Applied)
    }

    /// The commands of the burst that are not applied.
    pub fn missing(&self) -> usize {
        self.fates.iter().filter(|f| **f != Fate::Applied).count()
    }
}
