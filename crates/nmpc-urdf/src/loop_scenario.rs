//! Any scenario the loop's processes run, by name or path: an arm scenario (a shipped one
//! of [`crate::scenarios`], or a user's file of [`crate::arm_file`]) as a [`Scenario`]
//! whose [`Scenario::tree`] is its n-joint loop, or one of nmpc-core's two-link scenarios
//! (a built-in or a TOML file).
//!
//! An arm scenario's [`Scenario`] takes the period, duration, bounds and `[safety]` of the
//! two-link default file, with the arm's own name, description, duration and bounds: the
//! processes' rules (the gate, the safe state after `safe_after_ticks`, staleness) are the
//! same for every arm.

use std::path::{Path, PathBuf};

use nmpc_core::njoint::{JointVector, TreeArm};
use nmpc_core::{Scenario, ScenarioError, DEFAULT_SCENARIO};
use thiserror::Error;

use crate::arm_file::{self, ArmFile, ArmFileError};
use crate::scenarios::{builtin, ArmScenario};
use crate::{read_regular_file, UrdfError, MAX_URDF_BYTES};

/// The largest scenario file read, bytes.
const MAX_SCENARIO_BYTES: u64 = 1 << 20;

/// Why a scenario could not be loaded.
#[derive(Debug, Error)]
pub enum LoadError {
    /// A two-link scenario (or the default an arm's is based on) was refused.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// An arm scenario file was refused.
    #[error(transparent)]
    Arm(#[from] ArmFileError),
    /// A file could not be read.
    #[error(transparent)]
    Urdf(#[from] UrdfError),
    /// `--urdf` was given with a scenario that is not an arm's.
    #[error("--urdf {urdf}: {scenario} is a scenario of the paper's two-link arm, not an arm scenario file (one with an [arm] table)")]
    UrdfWithoutArm {
        /// The `--urdf` file.
        urdf: String,
        /// The scenario.
        scenario: String,
    },
    /// An arm scenario file names no URDF and `--urdf` was not given.
    #[error("{scenario}: [arm] names no urdf (nor urdf_text): give one, or --urdf FILE")]
    NoUrdf {
        /// The scenario file.
        scenario: String,
    },
}

/// The scenario `name_or_path`: a built-in arm scenario, an arm scenario file (its URDF
/// `urdf` when given, else the one its `[arm] urdf` names, beside it), else nmpc-core's
/// [`Scenario::load`].
pub fn load(name_or_path: &str, urdf: Option<&Path>) -> Result<Scenario, LoadError> {
    if let Some(arm) = builtin(name_or_path) {
        return match urdf {
            None => Ok(from_arm(arm?)?),
            Some(u) => {
                let file = crate::scenarios::builtin_file(name_or_path).expect("a built-in")?;
                Ok(from_arm(with_urdf(&file, name_or_path, u)?)?)
            }
        };
    }
    let path = Path::new(name_or_path);
    let two_link = nmpc_core::scenario::BUILTIN
        .iter()
        .any(|(n, _)| *n == name_or_path);
    if !two_link && path.exists() {
        let text = read_regular_file(path, MAX_SCENARIO_BYTES)?;
        if arm_file::is_arm_file(&text) {
            let file = ArmFile::parse(&text, name_or_path)?;
            return Ok(from_arm(from_user_file(&file, path, urdf)?)?);
        }
    }
    if let Some(u) = urdf {
        return Err(LoadError::UrdfWithoutArm {
            urdf: u.display().to_string(),
            scenario: name_or_path.to_string(),
        });
    }
    match Scenario::load(name_or_path) {
        Err(ScenarioError::Unknown { name, mut builtin }) => {
            builtin.extend(crate::scenarios::builtins().into_iter().map(|(n, _)| n));
            Err(ScenarioError::Unknown { name, builtin }.into())
        }
        other => Ok(other?),
    }
}

/// `file` on the URDF at `urdf`.
fn with_urdf(file: &ArmFile, source: &str, urdf: &Path) -> Result<ArmScenario, LoadError> {
    let text = read_regular_file(urdf, MAX_URDF_BYTES)?;
    Ok(arm_file::build(
        file,
        source,
        &text,
        &urdf.display().to_string(),
    )?)
}

/// A user's arm file read from `path`: on `urdf`, else on what its `[arm]` names.
fn from_user_file(
    file: &ArmFile,
    path: &Path,
    urdf: Option<&Path>,
) -> Result<ArmScenario, LoadError> {
    let source = path.display().to_string();
    if let Some(u) = urdf {
        return with_urdf(file, &source, u);
    }
    match (&file.arm.urdf, &file.arm.urdf_text) {
        (Some(rel), None) => {
            let beside: PathBuf = path.parent().unwrap_or(Path::new("")).join(rel);
            with_urdf(file, &source, &beside)
        }
        (None, Some(text)) => Ok(arm_file::build(
            file,
            &source,
            text,
            &format!("{source} [arm] urdf_text"),
        )?),
        (Some(_), Some(_)) => Err(ArmFileError::Invalid {
            file: source,
            key: "arm.urdf_text".into(),
            value: "(the URDF)".into(),
            why: "give urdf or urdf_text, not both".into(),
        }
        .into()),
        (None, None) => Err(LoadError::NoUrdf { scenario: source }),
    }
}

/// The scenario a run record kept (its file's TOML, see [`Scenario::from_record`]): an arm
/// scenario's file holds its URDF and is rebuilt from it; a record written before arm
/// files names a built-in arm scenario, rebuilt from its name.
pub fn from_record(text: &str, source_name: &str, duration_s: f64) -> Result<Scenario, LoadError> {
    if arm_file::is_arm_file(text) {
        let file = ArmFile::parse(text, source_name)?;
        let Some(urdf) = &file.arm.urdf_text else {
            return Err(LoadError::NoUrdf {
                scenario: source_name.to_string(),
            });
        };
        let arm = arm_file::build(
            &file,
            source_name,
            urdf,
            &format!("{source_name} urdf_text"),
        )?;
        return Ok(from_arm(arm)?.with_duration(duration_s)?);
    }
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
    file.name = arm.name.clone();
    file.description = arm.description.clone();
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
    let s = Scenario::from_file_struct(file, &format!("arm:{}", arm.name))?;
    let safe_damping = safe_damping(&arm);
    Ok(s.with_tree(TreeArm {
        joints: arm.joints,
        model_file: arm.model_file,
        u0: arm.u0,
        safe_damping,
        arm_loop: arm.arm_loop,
        record_toml: arm.record_toml,
    }))
}
