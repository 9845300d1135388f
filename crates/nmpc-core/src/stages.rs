//! The three stages of the loop, each a pure state machine that one process (or the
//! in-process simulation) drives in the order of docs/design.md section 5.

use crate::controller::{clip, Nmpc, Torque};
use crate::disturbance::Disturbance;
use crate::estimator::Estimator;
use crate::model::{ArmModel, TwoLinkArm};
use crate::observer::{HighGainObserver, ObserverState};
use crate::plant::ArmPlant;
use crate::reference::{RefPoint, Reference};
use crate::scenario::Scenario;
use crate::{Vector, JOINTS};

/// The plant stage: the true arm, its disturbance and the zero-order hold of step 6.
#[derive(Debug, Clone)]
pub struct PlantStage<const N: usize, M> {
    /// The true arm and its state.
    pub arm: ArmPlant<N, M>,
    /// b(t).
    pub disturbance: Disturbance<N>,
    /// Period h, s.
    pub h: f64,
    /// RK4 substeps per period.
    pub substeps: u32,
}

impl PlantStage<JOINTS, TwoLinkArm> {
    /// The plant of a scenario at its initial state.
    pub fn new(s: &Scenario) -> Self {
        Self {
            arm: ArmPlant {
                model: s.plant_model,
                friction: s.friction,
                q: s.q0,
                dq: s.dq0,
            },
            disturbance: s.disturbance.clone(),
            h: s.h,
            substeps: s.substeps,
        }
    }
}

impl<const N: usize, M: ArmModel<N>> PlantStage<N, M> {
    /// Step 1: the measured angle y_k = q(t_k) (exact).
    #[inline]
    pub fn measure(&self) -> Vector<N> {
        self.arm.q
    }

    /// Step 6: integrates from t_k to t_{k+1} with u_k + b(t_k) held; returns b(t_k).
    #[inline]
    pub fn advance(&mut self, t_k: f64, u: &Vector<N>) -> Vector<N> {
        let b = self.disturbance.at(t_k);
        self.arm.advance(&(u + b), self.h, self.substeps);
        b
    }
}

/// The observer stage: step 2.
#[derive(Debug, Clone)]
pub struct ObserverStage<const N: usize, M> {
    /// The nominal model.
    pub model: M,
    /// The gains.
    pub observer: HighGainObserver,
    /// x^_k after the last update.
    pub x: ObserverState<N>,
    /// y of the last update.
    pub y_prev: Option<Vector<N>>,
    /// Period h, s.
    pub h: f64,
}

impl ObserverStage<JOINTS, TwoLinkArm> {
    /// The observer of a scenario at its initial estimate.
    pub fn new(s: &Scenario) -> Self {
        Self {
            model: s.model,
            observer: s.observer,
            x: ObserverState {
                q: s.observer_q0,
                v: s.observer_v0,
            },
            y_prev: None,
            h: s.h,
        }
    }
}

impl<const N: usize, M: ArmModel<N>> ObserverStage<N, M> {
    /// Step 2 for tick k with y_k and the u_{k-1} + eta^_{k-1} that the plant applied over
    /// [t_{k-1}, t_k). The first update keeps the initial estimate.
    #[inline]
    pub fn update(&mut self, y: &Vector<N>, u_eta_prev: &Vector<N>) -> ObserverState<N> {
        if let Some(y_prev) = self.y_prev {
            self.x = self
                .observer
                .step(&self.model, &self.x, &y_prev, y, u_eta_prev, self.h);
        }
        self.y_prev = Some(*y);
        self.x
    }

    /// Step 2 without a measurement (measurement k missing or rejected): the model's own
    /// prediction from t_{k-1} to t_k with u_{k-1} + eta^_{k-1} held (the observer (31) with
    /// zero gains). The next correction interpolates y from the predicted angle.
    #[inline]
    pub fn predict(&mut self, u_eta_prev: &Vector<N>) -> ObserverState<N> {
        let open_loop = HighGainObserver { ka: 0.0, kb: 0.0 };
        self.x = open_loop.step(
            &self.model,
            &self.x,
            &self.x.q,
            &self.x.q,
            u_eta_prev,
            self.h,
        );
        self.y_prev = Some(self.x.q);
        self.x
    }

    /// Starts over from measurements (a restarted observer): q^ = y_k and, when the
    /// measurement of the tick before is known, v^ = (y_k - y_{k-1}) / h (else 0). With the
    /// difference quotient the velocity error is O(h q''), a few 1e-4 rad/s, instead of the
    /// whole joint speed: the controller's first commands after the restart stay sane.
    pub fn restart_from(&mut self, y: &Vector<N>, y_before: Option<&Vector<N>>) {
        let v = y_before.map_or_else(Vector::zeros, |yb| (y - yb) / self.h);
        self.x = ObserverState { q: *y, v };
        self.y_prev = Some(*y);
    }
}

/// What the controller stage outputs for tick k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandOut<const N: usize> {
    /// The (clipped) torque u_k, N m.
    pub torque: Torque<N>,
    /// eta^_k, N m.
    pub eta: Vector<N>,
    /// The reference at t_k.
    pub reference: RefPoint<N>,
}

/// The controller stage: steps 3 to 5.
#[derive(Debug, Clone)]
pub struct ControllerStage<const N: usize, M> {
    /// The nominal model.
    pub model: M,
    /// The NMPC law.
    pub nmpc: Nmpc<N>,
    /// The estimator and its state.
    pub estimator: Estimator<N>,
    /// qr(t).
    pub reference: Reference<N>,
    /// Period h, s.
    pub h: f64,
    /// Which joints the previous command clipped.
    pub last_clipped: [bool; N],
}

impl ControllerStage<JOINTS, TwoLinkArm> {
    /// The controller of a scenario.
    pub fn new(s: &Scenario) -> Self {
        Self {
            model: s.model,
            nmpc: s.controller,
            estimator: Estimator::new(s.estimator),
            reference: s.reference,
            h: s.h,
            last_clipped: [false; JOINTS],
        }
    }
}

impl<const N: usize, M: ArmModel<N>> ControllerStage<N, M> {
    /// Steps 3-5 for tick k at t_k = k h with the estimate x^_k.
    #[inline]
    pub fn update(&mut self, k: u64, t_k: f64, x: &ObserverState<N>) -> CommandOut<N> {
        self.update_after(k, t_k, x, true)
    }

    /// [`ControllerStage::update`], told whether the plant applied this controller's command
    /// of tick k - 1 over [t_{k-1}, t_k) (the measurement says what it applied). When it did
    /// not (a deadline miss, a skipped tick, the safe state), the estimator does not integrate
    /// this tick: the error it sees comes from a torque the law did not choose.
    #[inline]
    pub fn update_after(
        &mut self,
        k: u64,
        t_k: f64,
        x: &ObserverState<N>,
        previous_applied: bool,
    ) -> CommandOut<N> {
        let r = self.reference.at(t_k);
        // Conditional integration: joints whose previous torque was clipped do not integrate,
        // nor any joint when the previous command was not applied.
        let frozen = if previous_applied {
            self.last_clipped
        } else {
            [true; N]
        };
        let eta = self
            .estimator
            .update(&self.model, k, self.h, x, &r, &frozen);
        let torque = self.nmpc.torque(&self.model, &x.q, &x.v, &r, &eta);
        self.last_clipped = torque.clipped;
        CommandOut {
            torque,
            eta,
            reference: r,
        }
    }

    /// Resumes a restarted controller from what the plant says it last applied (u, eta^)
    /// and the current estimate, so that the integral state is not lost.
    pub fn resume(
        &mut self,
        t_k: f64,
        x: &ObserverState<N>,
        applied_u: &Vector<N>,
        applied_eta: &Vector<N>,
    ) {
        let r = self.reference.at(t_k);
        self.estimator
            .resume_from(applied_eta, &(x.q - r.q), &(x.v - r.dq));
        // The plant applied a clipped torque exactly at the limit.
        self.last_clipped = clip(*applied_u * 2.0, self.nmpc.torque_limit.as_ref()).clipped;
    }
}
