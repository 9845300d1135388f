//! Rigid-body dynamics of any fixed-base kinematic tree (an arm from its URDF), in
//! Pinocchio's pattern: a [`Model`] is data (a parent index, a joint, a placement and a body
//! inertia per moving joint), an algorithm is a function over `&Model` and a preallocated
//! `&mut` [`Data`], and none allocates, so that they can run in the real-time loop.
//!
//! - [`spec`]: a robot as a file describes it (links, joints), before checking;
//!   [`Model::build`] checks it (every refusal a [`ModelError`] naming the link or joint) and
//!   builds the tree: fixed and locked joints merged into their parent body.
//! - [`algorithms`]: [`rnea`], [`crba`], [`gravity`], [`coriolis`] (C qd),
//!   [`coriolis_matrix`], [`forward_dynamics`] (CRBA + Cholesky), [`aba`],
//!   [`inertia_solve`] (M(q)^-1 b), [`potential_energy`].
//! - [`TreeArm`]: a tree as an [`crate::model::ArmModel`] of `N` joints, for the
//!   const-generic loop code.
//! - [`spatial`]: the spatial algebra they use.
//!
//! Joint vectors are slices of length `model.nv()`, in the tree's order (depth first from
//! the root, a link's children in the file's order): the order of every command's output.

pub mod algorithms;
mod arm;
pub mod model;
pub mod spatial;
pub mod spec;

#[cfg(test)]
pub(crate) mod tests;

pub use algorithms::{
    aba, coriolis, coriolis_matrix, crba, forward_dynamics, gravity, inertia_solve,
    potential_energy, rnea, Data, JointMatrix, JointVector,
};
pub use arm::TreeArm;
pub use model::{JointInfo, JointType, Limits, Model, ModelError};

/// The most moving joints a tree may have (a 7-joint arm with a two-finger gripper, two
/// 6-joint arms): the capacity of every fixed-size array of [`Model`] and [`Data`].
pub const MAX_JOINTS: usize = 12;
