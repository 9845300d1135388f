//! The simulated true arm of n joints (12) and its actuators: docs/design.md section 5 steps 1
//! and 6 for any [`Arm`], with the actuator model of issue 24 item 6 between the command
//! and the arm.

use crate::disturbance::Disturbance;
use crate::model::Friction;
use crate::rbd::Model;

use super::{Actuator, Arm, JointVector, SaturationCount, MAX_JOINTS};

/// The friction a tree's URDF gives its joints: `damping` viscous (N m s/rad), `friction`
/// Coulomb (N m), both 0 where the file says nothing.
pub fn friction_from_model(model: &Model) -> Friction<MAX_JOINTS> {
    let mut f = Friction::none();
    for (i, j) in model.joints().iter().enumerate() {
        f.viscous[i] = j.damping;
        f.coulomb[i] = j.friction;
    }
    f
}

/// What the plant applied over one period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied {
    /// The actuators' torque u, N m: the command within the actuators' limits.
    pub u: JointVector,
    /// The disturbance b(t_k), N m.
    pub b: JointVector,
    /// Per joint: the actuator saturated (the command was beyond its torque or its rate).
    pub saturated: [bool; MAX_JOINTS],
}

/// The plant stage for n joints: the true arm, its friction, its state, the disturbance,
/// and the actuators with the torque they hold.
#[derive(Debug, Clone)]
pub struct PlantStage<A> {
    /// The true arm (the controller's model may differ: a payload it does not know).
    pub arm: A,
    /// The true friction Fr(q').
    pub friction: Friction<MAX_JOINTS>,
    /// Positions q.
    pub q: JointVector,
    /// Velocities q'.
    pub v: JointVector,
    /// b(t).
    pub disturbance: Disturbance<MAX_JOINTS>,
    /// The physical actuators.
    pub actuator: Actuator,
    /// The torque the actuators held over the last period (at the start: the torque they
    /// hold the arm with, e.g. its gravity torque).
    pub applied: JointVector,
    /// Ticks each actuator saturated.
    pub saturation: SaturationCount,
    /// Period h, s.
    pub h: f64,
    /// RK4 substeps per period.
    pub substeps: u32,
}

impl<A: Arm> PlantStage<A> {
    /// A plant at rest at `q0` whose actuators hold `u0`, without friction or disturbance.
    pub fn new(arm: A, q0: JointVector, actuator: Actuator, u0: JointVector, h: f64) -> Self {
        Self {
            arm,
            friction: Friction::none(),
            q: q0,
            v: JointVector::zeros(),
            disturbance: Disturbance::default(),
            actuator,
            applied: u0,
            saturation: SaturationCount::default(),
            h,
            substeps: 10,
        }
    }

    /// Step 1: the measured position y_k = q(t_k) (exact).
    #[inline]
    pub fn measure(&self) -> JointVector {
        self.q
    }

    /// Step 6: the actuators take the command `cmd` of tick k (a non-finite entry holds
    /// that joint's torque: no actuator can give it), then the arm is integrated from t_k
    /// to t_{k+1} with u + b(t_k) held.
    #[inline]
    pub fn advance(&mut self, t_k: f64, cmd: &JointVector) -> Applied {
        let mut held = *cmd;
        let mut refused = [false; MAX_JOINTS];
        for i in 0..self.actuator.n {
            if !cmd[i].is_finite() {
                held[i] = self.applied[i];
                refused[i] = true;
            }
        }
        let torque = self.actuator.apply(&self.applied, &held, self.h);
        let mut saturated = torque.clipped;
        for (s, r) in saturated.iter_mut().zip(refused) {
            *s |= r;
        }
        self.applied = torque.u;
        self.saturation.record(&saturated);
        let b = self.disturbance.at(t_k);
        self.integrate(&(torque.u + b));
        Applied {
            u: torque.u,
            b,
            saturated,
        }
    }

    /// q'' = D(q)^-1 (tau - C(q, q') q' - G(q) - Fr(q')); NaN where D is singular.
    #[inline(always)]
    fn acceleration(&mut self, q: &JointVector, v: &JointVector, tau: &JointVector) -> JointVector {
        let mut a = JointVector::zeros();
        let tau = tau - self.friction.torque(v);
        if !self.arm.forward_dynamics(q, v, &tau, &mut a) {
            a = JointVector::from_fn(|i, _| if i < self.actuator.n { f64::NAN } else { 0.0 });
        }
        a
    }

    /// One period with `tau` held: `substeps` classical RK4 steps of h / substeps.
    fn integrate(&mut self, tau: &JointVector) {
        let dt = self.h / self.substeps as f64;
        let (mut q, mut v) = (self.q, self.v);
        for _ in 0..self.substeps {
            let a1 = self.acceleration(&q, &v, tau);
            let (q2, v2) = (q + v * (0.5 * dt), v + a1 * (0.5 * dt));
            let a2 = self.acceleration(&q2, &v2, tau);
            let (q3, v3) = (q + v2 * (0.5 * dt), v + a2 * (0.5 * dt));
            let a3 = self.acceleration(&q3, &v3, tau);
            let (q4, v4) = (q + v3 * dt, v + a3 * dt);
            let a4 = self.acceleration(&q4, &v4, tau);
            q += (v + (v2 + v3) * 2.0 + v4) * (dt / 6.0);
            v += (a1 + (a2 + a3) * 2.0 + a4) * (dt / 6.0);
        }
        self.q = q;
        self.v = v;
    }
}
