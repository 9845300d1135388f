//! The closed loop of n joints in one process: docs/design.md section 5's steps 1-6 on the
//! n-joint plant, observer and controller stages, tick by tick, as
//! [`crate::simulate`] runs the const-generic stages for the paper's arm. Optionally the
//! loop stalls for a span of ticks (no observer, no controller; the plant holds its
//! torque), the host stall of issue 24, in simulation and deterministic.

use super::{
    Applied, Arm, ControllerStage, JointVector, ObserverStage, PlantStage, RefPoint, State,
    MAX_JOINTS,
};

/// What tick k recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// k.
    pub k: u64,
    /// t_k = k h, s.
    pub t: f64,
    /// The true q(t_k).
    pub q: JointVector,
    /// The true q'(t_k).
    pub v: JointVector,
    /// The observer's estimate x^_k (the one before the stall on a stalled tick).
    pub x: State,
    /// qr at t_k.
    pub reference: RefPoint,
    /// The torque the actuators applied over [t_k, t_{k+1}).
    pub applied: Applied,
    /// eta^ of the command the plant holds.
    pub eta: JointVector,
    /// The loop stalled on this tick: no new command.
    pub stalled: bool,
}

/// The loop: the three stages and an optional stall.
#[derive(Debug, Clone)]
pub struct ArmLoop<A> {
    /// The true arm and its actuators.
    pub plant: PlantStage<A>,
    /// The observer (31).
    pub observer: ObserverStage<A>,
    /// The controller (34) with its estimator (35)/(36).
    pub controller: ControllerStage<A>,
    /// Ticks [from, to) on which the loop stalls.
    pub stall: Option<(u64, u64)>,
}

impl<A: Arm> ArmLoop<A> {
    /// Runs ticks 0..`ticks`, giving each to `sink`; stops after the tick whose true q has
    /// a non-finite entry or one beyond `divergence_limit` and returns that tick.
    pub fn run(
        &mut self,
        ticks: u64,
        divergence_limit: f64,
        mut sink: impl FnMut(&Tick),
    ) -> Option<u64> {
        let n = self.plant.actuator.n;
        let h = self.plant.h;
        let (mut u_eta, mut eta, mut missed) = (JointVector::zeros(), JointVector::zeros(), false);
        for k in 0..ticks {
            let t = k as f64 * h;
            let (q, v) = (self.plant.q, self.plant.v);
            let stalled = self.stall.is_some_and(|(a, b)| k >= a && k < b);
            let (x, reference, applied) = if stalled {
                let held = self.plant.applied;
                let applied = self.plant.advance(t, &held);
                missed = true;
                (self.observer.x, self.controller.reference.at(t), applied)
            } else {
                let x = self.observer.update(&q, &u_eta);
                let c = self.controller.update_after(k, t, &x, !missed);
                missed = false;
                let applied = self.plant.advance(t, &c.torque.u);
                // The measurement says what the plant applied: the base of the next
                // command's rate step, and what the observer integrates.
                self.controller.last_u = applied.u;
                eta = c.eta;
                u_eta = applied.u + eta;
                (x, c.reference, applied)
            };
            sink(&Tick {
                k,
                t,
                q,
                v,
                x,
                reference,
                applied,
                eta,
                stalled,
            });
            let q = &self.plant.q;
            if !(0..n).all(|i| q[i].is_finite() && q[i].abs() <= divergence_limit) {
                return Some(k);
            }
        }
        None
    }
}

/// The largest torque and torque step per joint the actuators applied, from their torque
/// at the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueMeter {
    /// max |u_i|, N m.
    pub max_torque: [f64; MAX_JOINTS],
    /// max |u_i(t_k) - u_i(t_{k-1})| / h, N m/s.
    pub max_rate: [f64; MAX_JOINTS],
    prev: JointVector,
    h: f64,
}

impl TorqueMeter {
    /// A meter of actuators that held `u0` before the first tick, period `h`.
    pub fn new(u0: JointVector, h: f64) -> Self {
        Self {
            max_torque: [0.0; MAX_JOINTS],
            max_rate: [0.0; MAX_JOINTS],
            prev: u0,
            h,
        }
    }

    /// Counts the torque applied over one period.
    pub fn push(&mut self, u: &JointVector) {
        for i in 0..MAX_JOINTS {
            self.max_torque[i] = self.max_torque[i].max(u[i].abs());
            self.max_rate[i] = self.max_rate[i].max((u[i] - self.prev[i]).abs() / self.h);
        }
        self.prev = *u;
    }
}
