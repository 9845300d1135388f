//! The three things the law, the observer and the estimators ask of an arm's nominal model
//! D0, C0, G0 (1): its inverse dynamics (for (34)), its forward dynamics (for (31)) and a
//! solve with its inertia matrix (for (35)).

use crate::model::{solve, ArmModel};
use crate::rbd::{self, Data, Model, ModelError};
use crate::Vector;

use super::JointVector;

/// An arm of `nv()` joints as the n-joint laws use it. Vectors are of the capacity; entries
/// past `nv()` are 0 on input and left 0 on output. `&mut self`: a model may keep its work
/// space (a tree's [`Data`]); each stage owns its own.
pub trait Arm {
    /// The number of joints n.
    fn nv(&self) -> usize;

    /// `D0(q) a + C0(q, qd) qd + G0(q)` into `out`: the torque (1) needs for acceleration
    /// `a` (for a tree, RNEA).
    fn inverse_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        a: &JointVector,
        out: &mut JointVector,
    );

    /// `D0(q)^-1 (tau - C0(q, qd) qd - G0(q))` into `out`; false where D0 is singular
    /// (never for a physical arm at a finite state).
    fn forward_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        tau: &JointVector,
        out: &mut JointVector,
    ) -> bool;

    /// `D0(q)^-1 b` into `out`; false where D0 is singular.
    fn solve_inertia(&mut self, q: &JointVector, b: &JointVector, out: &mut JointVector) -> bool;
}

/// An [`ArmModel`] of `N` joints (the paper's two-link arm's closed form) as an [`Arm`]:
/// the same expressions as the const-generic code, so the results are the same bits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosedForm<M, const N: usize>(pub M);

/// The first `N` entries of a vector of the capacity.
pub(super) fn head<const N: usize>(v: &JointVector) -> Vector<N> {
    v.fixed_rows::<N>(0).into_owned()
}

fn put<const N: usize>(v: &Vector<N>, out: &mut JointVector) {
    out.fill(0.0);
    out.fixed_rows_mut::<N>(0).copy_from(v);
}

impl<M: ArmModel<N>, const N: usize> Arm for ClosedForm<M, N> {
    fn nv(&self) -> usize {
        N
    }

    /// (34)'s model terms as [`crate::controller::Nmpc::torque`] evaluates them:
    /// `D0 a + C0 qd + G0`.
    fn inverse_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        a: &JointVector,
        out: &mut JointVector,
    ) {
        let (q, qd, a) = (head::<N>(q), head::<N>(qd), head::<N>(a));
        let dy = self.0.dynamics(&q, &qd);
        put(&(dy.d * a + dy.c * qd + dy.g), out);
    }

    /// As [`crate::observer::HighGainObserver::derivative`] evaluates it.
    fn forward_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        tau: &JointVector,
        out: &mut JointVector,
    ) -> bool {
        let (q, qd, tau) = (head::<N>(q), head::<N>(qd), head::<N>(tau));
        let dy = self.0.dynamics(&q, &qd);
        match solve(&dy.d, &(tau - dy.c * qd - dy.g)) {
            Some(acc) => {
                put(&acc, out);
                true
            }
            None => false,
        }
    }

    /// As [`crate::estimator::Estimator::update`]'s Lyapunov law evaluates it.
    fn solve_inertia(&mut self, q: &JointVector, b: &JointVector, out: &mut JointVector) -> bool {
        let d0 = self.0.inertia(&head::<N>(q));
        match solve(&d0, &head::<N>(b)) {
            Some(x) => {
                put(&x, out);
                true
            }
            None => false,
        }
    }
}

/// A kinematic tree ([`Model`], e.g. from a URDF) with its work space, as an [`Arm`]:
/// inverse dynamics by RNEA, forward dynamics by CRBA and Cholesky, the inertia solve by
/// CRBA and Cholesky. O(n) and O(n^3) in n <= 12, no allocation.
#[derive(Debug, Clone)]
pub struct TreeDynamics {
    model: Model,
    data: Data,
}

impl TreeDynamics {
    /// `model` with a fresh work space.
    pub fn new(model: Model) -> Self {
        let data = Data::new(&model);
        Self { model, data }
    }

    /// The tree.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Refused unless the tree has `n` joints (the count a scenario or a message says).
    pub fn expect_joints(&self, n: usize) -> Result<(), ModelError> {
        if self.model.nv() == n {
            Ok(())
        } else {
            Err(ModelError::WrongJointCount {
                expected: n,
                found: self.model.nv(),
            })
        }
    }
}

fn copy_out(src: &[f64], out: &mut JointVector) {
    out.fill(0.0);
    out.as_mut_slice()[..src.len()].copy_from_slice(src);
}

impl Arm for TreeDynamics {
    fn nv(&self) -> usize {
        self.model.nv()
    }

    fn inverse_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        a: &JointVector,
        out: &mut JointVector,
    ) {
        let n = self.model.nv();
        let tau = rbd::rnea(
            &self.model,
            &mut self.data,
            &q.as_slice()[..n],
            &qd.as_slice()[..n],
            &a.as_slice()[..n],
        );
        copy_out(tau, out);
    }

    fn forward_dynamics(
        &mut self,
        q: &JointVector,
        qd: &JointVector,
        tau: &JointVector,
        out: &mut JointVector,
    ) -> bool {
        let n = self.model.nv();
        match rbd::forward_dynamics(
            &self.model,
            &mut self.data,
            &q.as_slice()[..n],
            &qd.as_slice()[..n],
            &tau.as_slice()[..n],
        ) {
            Some(acc) => {
                copy_out(acc, out);
                true
            }
            None => false,
        }
    }

    fn solve_inertia(&mut self, q: &JointVector, b: &JointVector, out: &mut JointVector) -> bool {
        let n = self.model.nv();
        match rbd::inertia_solve(
            &self.model,
            &mut self.data,
            &q.as_slice()[..n],
            &b.as_slice()[..n],
        ) {
            Some(x) => {
                copy_out(x, out);
                true
            }
            None => false,
        }
    }
}
