//! The observer and controller stages of the loop for n joints: docs/design.md section 5 steps
//! 2 to 5 as state machines, as [`crate::stages`] has them for the const-generic code
//! (the plant stays there: it is the simulated arm, not the paper's method).

use crate::model::TwoLinkArm;
use crate::reference::Reference;
use crate::scenario::Scenario;
use crate::JOINTS;

use super::pad;
use super::{
    clip, Actuator, Arm, ClosedForm, Estimator, EstimatorLaw, Gains, JointVector, Nmpc, Observer,
    RefPoint, SaturationCount, State, StateBounds, Torque, Trajectory, MAX_JOINTS,
};

/// A reference of `N` joints as one of the capacity (the other joints' amplitude 0, so
/// their qr, qr', qr'' are 0).
pub fn pad_reference<const N: usize>(r: &Reference<N>) -> Reference<MAX_JOINTS> {
    match *r {
        Reference::Sine { amplitude, omega } => Reference::Sine {
            amplitude: pad(&amplitude),
            omega,
        },
        Reference::Step {
            amplitude,
            rise_time,
        } => Reference::Step {
            amplitude: pad(&amplitude),
            rise_time,
        },
    }
}

/// The observer stage: step 2.
#[derive(Debug, Clone)]
pub struct ObserverStage<A> {
    /// The nominal model.
    pub arm: A,
    /// The gains per joint.
    pub observer: Observer,
    /// x^_k after the last update.
    pub x: State,
    /// y of the last update.
    pub y_prev: Option<JointVector>,
    /// Period h, s.
    pub h: f64,
}

impl ObserverStage<ClosedForm<TwoLinkArm, JOINTS>> {
    /// The observer of a (two-link) scenario at its initial estimate.
    pub fn from_scenario(s: &Scenario) -> Self {
        Self {
            arm: ClosedForm(s.model),
            observer: Observer::uniform(JOINTS, s.observer.ka, s.observer.kb),
            x: State {
                q: pad(&s.observer_q0),
                v: pad(&s.observer_v0),
            },
            y_prev: None,
            h: s.h,
        }
    }
}

impl<A: Arm> ObserverStage<A> {
    /// Step 2 for tick k with y_k and the u_{k-1} + eta^_{k-1} the plant applied over
    /// [t_{k-1}, t_k): one RK4 step of (31), y interpolated. The first update keeps the
    /// initial estimate.
    #[inline]
    pub fn update(&mut self, y: &JointVector, u_eta_prev: &JointVector) -> State {
        if let Some(y_prev) = self.y_prev {
            self.x = self
                .observer
                .step(&mut self.arm, &self.x, &y_prev, y, u_eta_prev, self.h);
        }
        self.y_prev = Some(*y);
        self.x
    }

    /// Step 2 without a measurement: the model's own prediction (31) with zero gains; the
    /// next correction interpolates y from the predicted position.
    #[inline]
    pub fn predict(&mut self, u_eta_prev: &JointVector) -> State {
        let open_loop = Observer {
            ka: JointVector::zeros(),
            kb: JointVector::zeros(),
        };
        let q = self.x.q;
        self.x = open_loop.step(&mut self.arm, &self.x, &q, &q, u_eta_prev, self.h);
        self.y_prev = Some(self.x.q);
        self.x
    }

    /// Starts over from measurements: q^ = y_k and v^ = (y_k - y_{k-1}) / h when the
    /// measurement before is known (else 0).
    pub fn restart_from(&mut self, y: &JointVector, y_before: Option<&JointVector>) {
        let v = y_before.map_or_else(JointVector::zeros, |yb| (y - yb) / self.h);
        self.x = State { q: *y, v };
        self.y_prev = Some(*y);
    }
}

/// What the controller stage outputs for tick k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandOut {
    /// The (clipped) torque u_k.
    pub torque: Torque,
    /// eta^_k.
    pub eta: JointVector,
    /// The reference at t_k.
    pub reference: RefPoint,
}

/// The controller stage: steps 3 to 5.
#[derive(Debug, Clone)]
pub struct ControllerStage<A> {
    /// The nominal model.
    pub arm: A,
    /// The NMPC law (34).
    pub nmpc: Nmpc,
    /// The estimator (35)/(36) and its state.
    pub estimator: Estimator,
    /// qr(t), of the capacity (joints past n 0).
    pub reference: Trajectory,
    /// Period h, s.
    pub h: f64,
    /// Which joints the previous command clipped (the law's limit or the actuators').
    pub last_clipped: [bool; MAX_JOINTS],
    /// By how much the previous command exceeded what the actuators gave, per joint
    /// (asked minus given; 0 where not clipped, or not known).
    pub last_excess: JointVector,
    /// The actuators as the controller knows them: it commands only what they can give.
    pub actuator: Actuator,
    /// The physical set the estimates are saturated to before the law uses them.
    pub bounds: StateBounds,
    /// The torque the actuators hold, the base of the next command's rate limit: this
    /// controller's previous command, or what the plant says it applied (its measurement
    /// carries it) when that differs (a command not applied). At the start: what the
    /// actuators hold the arm with.
    pub last_u: JointVector,
    /// Ticks on which each joint's command saturated (the law asked for more than the
    /// actuator gives): the share per joint a report gives.
    pub saturation: SaturationCount,
}

impl ControllerStage<ClosedForm<TwoLinkArm, JOINTS>> {
    /// The controller of a (two-link) scenario; `None` for an integral estimator whose L is
    /// not diagonal (a scenario's always is).
    pub fn from_scenario(s: &Scenario) -> Option<Self> {
        Some(Self {
            arm: ClosedForm(s.model),
            nmpc: Nmpc {
                gains: Gains::uniform(JOINTS, s.controller.gains),
                torque_limit: s.controller.torque_limit.as_ref().map(pad),
            },
            estimator: Estimator::new(JOINTS, EstimatorLaw::from_fixed(&s.estimator)?),
            reference: Trajectory::Paper(pad_reference(&s.reference)),
            h: s.h,
            last_clipped: [false; MAX_JOINTS],
            last_excess: JointVector::zeros(),
            actuator: Actuator::unlimited(JOINTS),
            bounds: StateBounds::unbounded(JOINTS),
            last_u: JointVector::zeros(),
            saturation: SaturationCount::default(),
        })
    }
}

impl<A: Arm> ControllerStage<A> {
    /// A controller of the arm's `nv()` joints with unlimited actuators and unbounded
    /// estimates (the paper's), starting from u = 0.
    pub fn new(arm: A, nmpc: Nmpc, estimator: Estimator, reference: Trajectory, h: f64) -> Self {
        let n = arm.nv();
        Self {
            arm,
            nmpc,
            estimator,
            reference,
            h,
            last_clipped: [false; MAX_JOINTS],
            last_excess: JointVector::zeros(),
            actuator: Actuator::unlimited(n),
            bounds: StateBounds::unbounded(n),
            last_u: JointVector::zeros(),
            saturation: SaturationCount::default(),
        }
    }

    /// The same controller knowing the actuators `actuator`, which hold `u0` at the start,
    /// with its estimates saturated to `bounds`.
    pub fn with_actuator(
        mut self,
        actuator: Actuator,
        bounds: StateBounds,
        u0: JointVector,
    ) -> Self {
        self.actuator = actuator;
        self.bounds = bounds;
        self.last_u = u0;
        self
    }
}

impl<A: Arm> ControllerStage<A> {
    /// Which joints' estimators hold this tick (position error `e_q`): every joint after a
    /// command the plant did not apply; else those the last command clipped. With physical
    /// actuators and the integral law (36), a clipped joint still integrates where that
    /// takes its command back towards what the actuator gives (eta^_i = l_i (.. + k1_i
    /// z_i) and u = .. - eta^: z_i moves by h e_q_i against the excess): holding z_i there
    /// would keep the actuator saturated for good (wind-up frozen in, not undone).
    fn frozen(&self, previous_applied: bool, e_q: &JointVector) -> [bool; MAX_JOINTS] {
        if !previous_applied {
            return [true; MAX_JOINTS];
        }
        let mut frozen = self.last_clipped;
        if self.actuator.is_limited() && self.estimator.is_integral() {
            for (i, f) in frozen.iter_mut().enumerate().take(self.actuator.n) {
                let unwinds = self.last_excess[i] * e_q[i] > 0.0;
                if unwinds {
                    *f = false;
                }
            }
        }
        frozen
    }

    /// Steps 3-5 for tick k at t_k = k h with the estimate x^_k.
    #[inline]
    pub fn update(&mut self, k: u64, t_k: f64, x: &State) -> CommandOut {
        self.update_after(k, t_k, x, true)
    }

    /// [`ControllerStage::update`], told whether the plant applied this controller's command
    /// of tick k - 1. When it did not, no joint's estimator integrates this tick; when it
    /// did, the joints it clipped do not (conditional integration).
    #[inline]
    pub fn update_after(
        &mut self,
        k: u64,
        t_k: f64,
        x: &State,
        previous_applied: bool,
    ) -> CommandOut {
        let r = self.reference.at(t_k);
        // The law and the estimator see the estimate within the physical set: the
        // observer's peaking does not reach the torque (identity when unbounded).
        let x = self.bounds.saturate(x);
        let frozen = self.frozen(previous_applied, &(x.q - r.q));
        let eta = self
            .estimator
            .update(&mut self.arm, k, self.h, &x, &r, &frozen);
        // An estimate beyond what an actuator gives cannot be countered: eta^ within the
        // torque limit, for the law and the observer alike (identity when unlimited).
        let eta = self.actuator.bound_torque(&eta);
        let law = self.nmpc.torque(&mut self.arm, &x.q, &x.v, &r, &eta);
        // What the actuators can give after u_{k-1} (identity when unlimited).
        let mut torque = self.actuator.apply(&self.last_u, &law.u, self.h);
        for (c, l) in torque.clipped.iter_mut().zip(law.clipped) {
            *c |= l;
        }
        self.last_excess = law.u - torque.u;
        self.last_u = torque.u;
        self.last_clipped = torque.clipped;
        self.saturation.record(&torque.clipped);
        CommandOut {
            torque,
            eta,
            reference: r,
        }
    }

    /// Resumes a restarted controller from what the plant last applied (u, eta^) and the
    /// current estimate, so that the integral state is not lost.
    pub fn resume(
        &mut self,
        t_k: f64,
        x: &State,
        applied_u: &JointVector,
        applied_eta: &JointVector,
    ) {
        let r = self.reference.at(t_k);
        self.estimator
            .resume_from(applied_eta, &(x.q - r.q), &(x.v - r.dq));
        // The plant applied a clipped torque exactly at the limit.
        self.last_clipped = clip(
            self.arm.nv(),
            *applied_u * 2.0,
            self.nmpc.torque_limit.as_ref(),
        )
        .clipped;
        for i in 0..self.actuator.n {
            self.last_clipped[i] |= applied_u[i].abs() >= self.actuator.torque_limit[i];
        }
        self.last_excess = JointVector::zeros();
        self.last_u = *applied_u;
    }
}
