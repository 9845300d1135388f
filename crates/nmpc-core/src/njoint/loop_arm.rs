//! The arm a run's processes use, whatever its joint count: the paper's two-link arm (its
//! closed form, the const-generic plant) or a kinematic tree (a URDF's, n <= 12 joints), so
//! that one observer, one controller and one plant task run either. Vectors are of the
//! capacity [`MAX_JOINTS`]; entries past the arm's n are 0.
//!
//! The paper's arm goes through exactly the code it always did (the closed form of
//! [`crate::model::TwoLinkArm`] on 2-vectors, the const-generic [`crate::stages::PlantStage`]),
//! padded and cut at the edges, which copies values: its runs keep their bits.

use std::sync::Arc;

use crate::model::TwoLinkArm;
use crate::safe::{SafeDynamics, SafeSupervisor};
use crate::scenario::Scenario;
use crate::{stages, JOINTS};

use super::arm::head;
use super::{
    pad, Actuator, Applied, Arm, ArmLoop, ClosedForm, ControllerStage, JointVector, ObserverStage,
    PlantStage, RefPoint, SaturationCount, TreeDynamics, MAX_JOINTS,
};

/// An arm scenario's loop (a tree from a URDF) and what its reports name: what a
/// [`Scenario`]'s two-link fields stand for when [`Scenario::tree`] is set.
#[derive(Debug, Clone)]
pub struct TreeArm {
    /// The joints' names, in the loop's order.
    pub joints: Vec<String>,
    /// The model file it loads.
    pub model_file: String,
    /// The torque the actuators hold at the start.
    pub u0: JointVector,
    /// The damping of the safe state `gravity-damping`, N m s/rad per joint.
    pub safe_damping: JointVector,
    /// The loop at its start (plant, observer, controller).
    pub arm_loop: ArmLoop<TreeDynamics>,
    /// The scenario as a run's record keeps it (its file, with the URDF in it):
    /// [`crate::Scenario::to_toml`] of a tree.
    pub record_toml: String,
}

impl TreeArm {
    /// The joint count n.
    pub fn n(&self) -> usize {
        self.joints.len()
    }
}

/// The nominal model of a run's observer and controller (and the plant's safe state).
// One per stage, built once at the start: the variants' sizes differ, and boxing the tree
// would only put the loop's model behind a pointer.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum LoopArm {
    /// The paper's two-link arm, its closed form.
    Paper(ClosedForm<TwoLinkArm, JOINTS>),
    /// A kinematic tree.
    Tree(TreeDynamics),
}

impl Arm for LoopArm {
    #[inline]
    fn nv(&self) -> usize {
        match self {
            Self::Paper(a) => a.nv(),
            Self::Tree(a) => a.nv(),
        }
    }

    #[inline]
    fn inverse_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        a: &JointVector,
        out: &mut JointVector,
    ) {
        match self {
            Self::Paper(m) => m.inverse_dynamics(q, qd, a, out),
            Self::Tree(m) => m.inverse_dynamics(q, qd, a, out),
        }
    }

    #[inline]
    fn forward_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        tau: &JointVector,
        out: &mut JointVector,
    ) -> bool {
        match self {
            Self::Paper(m) => m.forward_dynamics(q, qd, tau, out),
            Self::Tree(m) => m.forward_dynamics(q, qd, tau, out),
        }
    }

    #[inline]
    fn solve_inertia(&mut self, q: &JointVector, b: &JointVector, out: &mut JointVector) -> bool {
        match self {
            Self::Paper(m) => m.solve_inertia(q, b, out),
            Self::Tree(m) => m.solve_inertia(q, b, out),
        }
    }
}

impl SafeDynamics<MAX_JOINTS> for LoopArm {
    /// G0(q): the paper's closed form as [`crate::safe::SafeSupervisor`] always evaluated it;
    /// a tree's by RNEA at rest.
    fn gravity(&mut self, q: &JointVector) -> JointVector {
        match self {
            Self::Paper(m) => pad(&SafeDynamics::<JOINTS>::gravity(
                &mut m.0,
                &head::<JOINTS>(q),
            )),
            Self::Tree(m) => {
                let mut g = JointVector::zeros();
                let z = JointVector::zeros();
                m.inverse_dynamics(q, &z, &z, &mut g);
                g
            }
        }
    }

    /// G0 + C0 q' - D0 q' / tau_b; a tree's by RNEA with q'' = -q' / tau_b.
    fn brake(&mut self, q: &JointVector, dq: &JointVector, tau_s: f64) -> JointVector {
        match self {
            Self::Paper(m) => pad(&SafeDynamics::<JOINTS>::brake(
                &mut m.0,
                &head::<JOINTS>(q),
                &head::<JOINTS>(dq),
                tau_s,
            )),
            Self::Tree(m) => {
                let mut out = JointVector::zeros();
                m.inverse_dynamics(q, dq, &(-dq / tau_s), &mut out);
                out
            }
        }
    }
}

/// The true arm of a run: the paper's const-generic plant, or an n-joint tree with its
/// actuators.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum LoopPlant {
    /// The paper's two-link plant (unlimited actuators).
    Paper(stages::PlantStage<JOINTS, TwoLinkArm>),
    /// A tree and its actuators.
    Tree(PlantStage<TreeDynamics>),
}

impl LoopPlant {
    /// The true (q, q') now.
    #[inline]
    pub fn state(&self) -> (JointVector, JointVector) {
        match self {
            Self::Paper(p) => (pad(&p.arm.q), pad(&p.arm.dq)),
            Self::Tree(p) => (p.q, p.v),
        }
    }

    /// Step 1: y_k = q(t_k).
    #[inline]
    pub fn measure(&self) -> JointVector {
        self.state().0
    }

    /// Step 6 with command `u` for tick k at `t_k`: what the actuators applied (the paper's
    /// take `u` as it is) and b(t_k).
    #[inline]
    pub fn advance(&mut self, t_k: f64, u: &JointVector) -> Applied {
        match self {
            Self::Paper(p) => {
                let b = p.advance(t_k, &head::<JOINTS>(u));
                Applied {
                    u: *u,
                    b: pad(&b),
                    saturated: [false; MAX_JOINTS],
                }
            }
            Self::Tree(p) => p.advance(t_k, u),
        }
    }

    /// Ticks each actuator saturated (none for the paper's).
    pub fn saturation(&self) -> SaturationCount {
        match self {
            Self::Paper(_) => SaturationCount::default(),
            Self::Tree(p) => p.saturation,
        }
    }

    /// The actuators (the paper's: unlimited).
    pub fn actuator(&self) -> Actuator {
        match self {
            Self::Paper(_) => Actuator::unlimited(JOINTS),
            Self::Tree(p) => p.actuator,
        }
    }
}

impl Scenario {
    /// The gate's and the safe state's torque limit per joint: the two-link law's
    /// `torque_limit_n_m`, or a tree's actuators' (none when unlimited).
    pub fn torque_limit(&self) -> Option<JointVector> {
        match &self.tree {
            None => self.controller.torque_limit.as_ref().map(pad),
            Some(t) => {
                let a = &t.arm_loop.plant.actuator;
                a.is_limited().then_some(a.torque_limit)
            }
        }
    }

    /// The plant's supervisor of the scenario's `[safety]`: for a tree, its damping
    /// ([`TreeArm::safe_damping`]) and a hold limit at its actuators' torque limit.
    pub fn safe_supervisor(&self) -> SafeSupervisor<MAX_JOINTS> {
        let (damping, hold_limit) = match &self.tree {
            None => (pad(&self.safety.damping), pad(&self.safety.hold_limit)),
            Some(t) => (
                t.safe_damping,
                self.torque_limit()
                    .unwrap_or(JointVector::repeat(f64::INFINITY)),
            ),
        };
        SafeSupervisor::of_safety(self, damping, hold_limit, self.torque_limit())
    }

    /// An assessor of this scenario's rows (of the capacity) against `bounds`: of its n
    /// joints, and for a tree from the torque its actuators hold before tick 0.
    pub fn assessor(&self, bounds: crate::scenario::Bounds) -> crate::Assessor<MAX_JOINTS> {
        let a = crate::Assessor::new(bounds).with_joints(self.joints());
        match &self.tree {
            None => a,
            Some(t) => {
                let act = &t.arm_loop.plant.actuator;
                let step = act.rate_limit * self.h;
                a.with_initial_torque(t.u0.into())
                    .with_actuator_limits(act.torque_limit.into(), step.into())
            }
        }
    }

    /// The arm's joint count n.
    pub fn joints(&self) -> usize {
        self.tree.as_ref().map_or(JOINTS, |t| t.n())
    }

    /// The scenario of an arm's loop `tree`, on the base of `self` (its period, duration,
    /// bounds and safety settings are the run's).
    pub fn with_tree(mut self, tree: TreeArm) -> Self {
        self.tree = Some(Arc::new(tree));
        self
    }

    /// qr, qr', qr'' at `t` (the paper's reference as its const-generic code evaluates it).
    #[inline]
    pub fn reference_at(&self, t: f64) -> RefPoint {
        match &self.tree {
            None => RefPoint::from(&self.reference.at(t)),
            Some(tree) => tree.arm_loop.controller.reference.at(t),
        }
    }

    /// The nominal model.
    pub fn loop_arm(&self) -> LoopArm {
        match &self.tree {
            None => LoopArm::Paper(ClosedForm(self.model)),
            Some(tree) => LoopArm::Tree(tree.arm_loop.controller.arm.clone()),
        }
    }

    /// The actuators the plant has and the controller knows.
    pub fn actuator(&self) -> Actuator {
        self.tree
            .as_ref()
            .map_or(Actuator::unlimited(JOINTS), |t| t.arm_loop.plant.actuator)
    }

    /// The torque the actuators hold before tick 0.
    pub fn initial_torque(&self) -> JointVector {
        self.tree.as_ref().map_or(JointVector::zeros(), |t| t.u0)
    }

    /// The observer stage at its initial estimate.
    pub fn observer_stage(&self) -> ObserverStage<LoopArm> {
        match &self.tree {
            None => {
                let o = ObserverStage::from_scenario(self);
                let arm = LoopArm::Paper(o.arm);
                observer_with_arm(o, arm)
            }
            Some(tree) => {
                let o = tree.arm_loop.observer.clone();
                let arm = LoopArm::Tree(o.arm.clone());
                observer_with_arm(o, arm)
            }
        }
    }

    /// The controller stage at its start; `None` for a two-link integral estimator whose L
    /// is not diagonal (a validated scenario's always is).
    pub fn controller_stage(&self) -> Option<ControllerStage<LoopArm>> {
        Some(match &self.tree {
            None => {
                let c = ControllerStage::from_scenario(self)?;
                let arm = LoopArm::Paper(c.arm);
                controller_with_arm(c, arm)
            }
            Some(tree) => {
                let c = tree.arm_loop.controller.clone();
                let arm = LoopArm::Tree(c.arm.clone());
                controller_with_arm(c, arm)
            }
        })
    }

    /// The true arm at its initial state.
    pub fn plant_stage(&self) -> LoopPlant {
        match &self.tree {
            None => LoopPlant::Paper(stages::PlantStage::new(self)),
            Some(tree) => LoopPlant::Tree(tree.arm_loop.plant.clone()),
        }
    }
}

/// `o` with the model `arm`.
fn observer_with_arm<A, B>(o: ObserverStage<A>, arm: B) -> ObserverStage<B> {
    ObserverStage {
        arm,
        observer: o.observer,
        x: o.x,
        y_prev: o.y_prev,
        h: o.h,
    }
}

/// `c` with the model `arm`.
fn controller_with_arm<A, B>(c: ControllerStage<A>, arm: B) -> ControllerStage<B> {
    ControllerStage {
        arm,
        nmpc: c.nmpc,
        estimator: c.estimator,
        reference: c.reference,
        h: c.h,
        last_clipped: c.last_clipped,
        last_excess: c.last_excess,
        actuator: c.actuator,
        bounds: c.bounds,
        last_u: c.last_u,
        saturation: c.saturation,
    }
}
