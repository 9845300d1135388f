//! The paper's method for an n-joint manipulator, with the joint count known at run time:
//! the analytic NMPC law (34), the high-gain observer (29)-(31) integrated as docs/design.md
//! section 5 step 2 says, and the disturbance estimators (35) (Lyapunov) and (36)
//! (integral) in the discrete form of step 4. docs/design.md writes them for the paper's two
//! joints with one gain for all; here every gain is per joint.
//!
//! Every vector and matrix is a stack array of the capacity [`MAX_JOINTS`] (a
//! [`JointVector`], a [`JointMatrix`]) of which the first n entries are used and the rest
//! stay 0: nothing allocates, so that the loop can run them. The arm is an [`Arm`]: the
//! paper's closed form ([`ClosedForm`], any [`ArmModel`]) or any kinematic tree
//! ([`TreeDynamics`], an arm from its URDF). [`ObserverStage`] and [`ControllerStage`] are
//! docs/design.md section 5 steps 2-5 as the processes run them (update, predict, restart,
//! resume), as [`crate::stages`] has them for the const-generic code; [`PlantStage`] is
//! the simulated true arm of n joints (steps 1 and 6).
//!
//! Actuators ([`Actuator`], issue 24 item 6): per joint a torque limit and a torque-rate
//! limit, applied by the plant as the physical actuator and known to the controller, which
//! commands only what they can give, saturates the estimates to the physical set
//! ([`StateBounds`]) before the law uses them, holds a saturated joint's integral state,
//! and counts the ticks each joint saturated ([`SaturationCount`]). Unlimited, they change
//! nothing, bit for bit. References ([`Trajectory`]): the paper's, and two that start at
//! an arm's pose at rest (a swing, a quintic point-to-point move). [`ArmLoop`] runs the
//! three stages in one process, as [`crate::simulate`] does for the paper's arm.
//!
//! For n = 2 on the paper's arm with uniform gains, each function computes what the
//! const-generic code ([`crate::controller`], [`crate::observer`], [`crate::estimator`])
//! computes, operation for operation: the tests hold them equal bit for bit.

mod actuator;
mod arm;
mod law;
mod loop_arm;
mod plant;
mod reference;
mod sim;
mod stages;

#[cfg(test)]
mod tests;

pub use actuator::{Actuator, SaturationCount, StateBounds};
pub use arm::{Arm, ClosedForm, TreeDynamics};
pub use law::{
    clip, pad, pad_matrix, Estimator, EstimatorLaw, Gains, Nmpc, Observer, RefPoint, State, Torque,
};
pub use loop_arm::{LoopArm, LoopPlant, TreeArm};
pub use plant::{friction_from_model, Applied, PlantStage};
pub use reference::Trajectory;
pub use sim::{ArmLoop, Tick, TorqueMeter};
pub use stages::{pad_reference, CommandOut, ControllerStage, ObserverStage};

pub use crate::rbd::{JointMatrix, JointVector, MAX_JOINTS};
