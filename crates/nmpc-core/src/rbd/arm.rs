//! A kinematic tree as an [`ArmModel`] of `N` joints: the const-generic observer,
//! controller and plant can run on any arm whose tree has `N` moving joints.

use std::cell::RefCell;

use super::algorithms::{self, Data};
use super::model::{Model, ModelError};
use crate::model::{ArmModel, Dynamics};
use crate::{Matrix, Vector};

/// A [`Model`] with its [`Data`], seen as an arm of `N` joints (checked when made). The
/// work space is behind a `RefCell` because [`ArmModel`]'s methods take `&self`; each call
/// borrows it for its own duration only, so a `TreeArm` is used from one thread at a time
/// (each stage owns its own).
#[derive(Debug, Clone)]
pub struct TreeArm<const N: usize> {
    model: Model,
    data: RefCell<Data>,
}

impl<const N: usize> TreeArm<N> {
    /// `model` as an arm of `N` joints; refused when it has another number.
    pub fn new(model: Model) -> Result<Self, ModelError> {
        if model.nv() != N {
            return Err(ModelError::WrongJointCount {
                expected: N,
                found: model.nv(),
            });
        }
        let data = RefCell::new(Data::new(&model));
        Ok(Self { model, data })
    }

    /// The tree.
    pub fn model(&self) -> &Model {
        &self.model
    }
}

fn top_left<const N: usize>(m: &super::JointMatrix) -> Matrix<N> {
    m.fixed_view::<N, N>(0, 0).into_owned()
}

fn head<const N: usize>(v: &[f64]) -> Vector<N> {
    Vector::<N>::from_column_slice(&v[..N])
}

impl<const N: usize> ArmModel<N> for TreeArm<N> {
    /// D by CRBA, C by [`algorithms::coriolis_matrix`] (so `C qd` is RNEA's), G by RNEA at
    /// rest.
    fn dynamics(&self, q: &Vector<N>, dq: &Vector<N>) -> Dynamics<N> {
        let data = &mut *self.data.borrow_mut();
        let (q, dq) = (q.as_slice(), dq.as_slice());
        algorithms::crba(&self.model, data, q);
        let d = top_left(&data.m);
        algorithms::coriolis_matrix(&self.model, data, q, dq);
        let c = top_left(&data.c);
        let g = head(algorithms::gravity(&self.model, data, q));
        Dynamics { d, c, g }
    }

    fn inertia(&self, q: &Vector<N>) -> Matrix<N> {
        let data = &mut *self.data.borrow_mut();
        algorithms::crba(&self.model, data, q.as_slice());
        top_left(&data.m)
    }

    fn potential_energy(&self, q: &Vector<N>) -> f64 {
        algorithms::potential_energy(&self.model, &mut self.data.borrow_mut(), q.as_slice())
    }

    /// Forward dynamics by CRBA and Cholesky directly (no C matrix needed).
    fn acceleration(&self, q: &Vector<N>, dq: &Vector<N>, tau: &Vector<N>) -> Option<Vector<N>> {
        let data = &mut *self.data.borrow_mut();
        algorithms::forward_dynamics(
            &self.model,
            data,
            q.as_slice(),
            dq.as_slice(),
            tau.as_slice(),
        )
        .map(head)
    }
}
