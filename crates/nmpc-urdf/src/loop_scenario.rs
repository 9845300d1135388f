//! Any scenario the loop's processes run, by name or path: an arm scenario of
//! [`crate::scenarios`] as a [`Scenario`] whose [`Scenario::tree`] is its n-joint loop, or
//! one of nmpc-core's two-link scenarios (a built-in or a TOML file).
//!
//! An arm scenario's [`Scenario`] takes the period, duration, bounds and `[safety]` of the
//! two-link default file, with the arm's own name, description, duration and bounds: the
//! processes' rules (the gate, the safe state after `safe_after_ticks`, staleness) are the
//! same for every arm.

use nmpc_core::njoint::{JointVector, TreeArm};
use nmpc_core::{Scenario, ScenarioError, DEFAULT_SCENARIO};
use thiserror::Error;

use crate::scenarios::{builtin, ArmScenario};
use crate::UrdfError;

/// Why a scenario could not be loaded.
#[derive(Debug, Error)]
pub enum LoadError {
    /// A two-link scenario (or the default an arm's is based on) was refused.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// An arm scenario's model was refused.
    #[error(transparent)]
    Urdf(#[from] UrdfError),
}

/// The scenario `name_or_path`: a built-in arm scenario, else nmpc-core's
/// [`Scenario::load`].
pub fn load(name_or_path: &str) -> Result<Scenario, LoadError> {
    match builtin(name_or_path) {
        Some(arm) => Ok(from_arm(arm?)?),
        None => Ok(Scenario::load(name_or_path)?),
    }
}

/// The scenario a run record kept (its file's TOML, see [`Scenario::from_record`]): an arm
/// scenario's file names it, and it is rebuilt from its name.
pub fn from_record(text: &str, source_name: &str, duration_s: f64) -> Result<Scenario, LoadError> {
    let s = Scenario::from_record(text, source_name, duration_s)?;
    match builtin(&s.file.name) {
        Some(arm) => Ok(from_arm(arm?)?.with_duration(duration_s)?),
        None => Ok(s),
    }
}

/// The damping of an arm's safe state `gravity-damping`: a tenth of each actuator's torque
/// limit per rad/s (the arm comes to rest within its actuators), 10 N m s/rad unlimited.
fn safe_damping(arm: &ArmScenario) -> JointVector {
    let a = &arm.arm_loop.plant.actuator;
    JointVector::from_fn(|i, _| match a.torque_limit[i] {
        _ if i >= a.n => 0.0,
        l if l.is_finite() => 0.1 * l,
        _ => 10.0,
    })
}

/// `arm` as the scenario the processes run.
pub fn from_arm(arm: ArmScenario) -> Result<Scenario, ScenarioError> {
    let base = Scenario::load(DEFAULT_SCENARIO)?;
    let mut file = base.file;
    file.name = arm.name.to_string();
    file.description = arm.description.to_string();
    file.duration_s = arm.duration_s;
    file.period_us = arm.h * 1e6;
    file.bounds.window_start_s = arm.bounds.window_start_s;
    file.bounds.window_end_s = Some(arm.bounds.window_end_s);
    file.bounds.tracking_error_rad = arm.bounds.tracking_error_rad;
    file.bounds.observer_angle_error_rad = arm.bounds.observer_angle_error_rad;
    file.bounds.observer_velocity_error_rad_s = arm.bounds.observer_velocity_error_rad_s;
    file.bounds.divergence_limit = arm.bounds.divergence_limit;
    file.steady = None;
    file.fault.clear();
    let s = Scenario::from_file_struct(file, &format!("builtin:{}", arm.name))?;
    let safe_damping = safe_damping(&arm);
    Ok(s.with_tree(TreeArm {
        joints: arm.joints,
        model_file: arm.model_file.to_string(),
        u0: arm.u0,
        safe_damping,
        arm_loop: arm.arm_loop,
    }))
}
