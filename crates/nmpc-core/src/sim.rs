//! The whole algorithm of DESIGN.md section 5 in one process, with no IPC: the reference
//! that the distributed modes are held against.

use crate::row::Row;
use crate::scenario::{Scenario, JOINTS};
use crate::stages::{ControllerStage, ObserverStage, PlantStage};
use crate::Vector;

/// How a simulation ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOutcome {
    /// Rows produced (ticks run).
    pub ticks: u64,
    /// The first tick whose row diverged, if any (the run stops there).
    pub diverged_at: Option<u64>,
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
            };
        }
        plant.advance(t, &cmd.torque.u);
        u_eta_prev = cmd.torque.u + cmd.eta;
    }
    SimOutcome {
        ticks: s.ticks,
        diverged_at: None,
    }
}
