//! An arm's kinematic tree from its URDF file: parsed by `urdf-rs`, checked and built by
//! [`nmpc_core::rbd::Model::build`] (which names the link or joint at fault).
//!
//! ```no_run
//! let locked = [("panda_finger_joint1".to_string(), 0.0), ("panda_finger_joint2".to_string(), 0.0)];
//! let model = nmpc_urdf::load(std::path::Path::new("models/panda.urdf"), &locked).unwrap();
//! assert_eq!(model.nv(), 7);
//! ```
//!
//! [`arm_file`]: an arm scenario file (the paper's controller on any URDF); [`scenarios`]:
//! the shipped ones (the Panda, the paper's arm with limited actuators).

use std::path::Path;

use nmpc_core::rbd::spec::{
    InertialSpec, JointSpec, JointTypeSpec, LimitSpec, LinkSpec, PoseSpec, RobotSpec,
};
use nmpc_core::rbd::{Model, ModelError};
use thiserror::Error;

/// The largest URDF file read, bytes (the Panda's is 7 KB; meshes are separate files). A
/// larger one, or one without an end, is refused after reading this much.
pub const MAX_URDF_BYTES: u64 = 16 << 20;

/// Why a file could not be loaded as a tree. Every variant names the file; the CLI exits 2
/// (bad input) for all of them.
#[derive(Debug, Error)]
pub enum UrdfError {
    /// The file could not be read, is not a regular file (a FIFO, a directory, a device:
    /// refused without reading, checked on the descriptor that would be read) or is larger
    /// than the cap.
    #[error(transparent)]
    Input(#[from] nmpc_fs::InputError),
    /// Not UTF-8 text.
    #[error("{path}: not UTF-8 text ({error})")]
    NotText {
        /// The file.
        path: String,
        /// Where it is not.
        error: std::string::FromUtf8Error,
    },
    /// Not XML, or not a URDF `urdf-rs` reads.
    #[error("{path}: not a readable URDF: {message}")]
    Parse {
        /// The file.
        path: String,
        /// urdf-rs's message.
        message: String,
    },
    /// A URDF whose tree was refused.
    #[error("{path}: {error}")]
    Model {
        /// The file.
        path: String,
        /// What is wrong, naming the link or joint.
        #[source]
        error: ModelError,
    },
}

/// Reads a regular file as UTF-8 text, at most `limit` bytes, through
/// [`nmpc_fs::read_regular`]: a FIFO, a directory or a device is refused before anything is
/// read (opening a FIFO does not block).
pub fn read_regular_file(path: &Path, limit: u64) -> Result<String, UrdfError> {
    let bytes = nmpc_fs::read_regular(path, limit)?;
    String::from_utf8(bytes).map_err(|error| UrdfError::NotText {
        path: path.display().to_string(),
        error,
    })
}

/// Loads the URDF at `path` and builds its tree, with the joints in `locked` fixed at their
/// value (name, rad or m).
pub fn load(path: &Path, locked: &[(String, f64)]) -> Result<Model, UrdfError> {
    let text = read_regular_file(path, MAX_URDF_BYTES)?;
    parse(&text, &path.display().to_string(), locked)
}

/// Builds the tree of URDF text; `source` names it in errors.
pub fn parse(text: &str, source: &str, locked: &[(String, f64)]) -> Result<Model, UrdfError> {
    let spec = spec_from_str(text, source)?;
    Model::build(&spec, locked).map_err(|error| UrdfError::Model {
        path: source.to_string(),
        error,
    })
}

/// The robot as the URDF text describes it, unchecked.
pub fn spec_from_str(text: &str, source: &str) -> Result<RobotSpec, UrdfError> {
    let robot = urdf_rs::read_from_string(text).map_err(|e| UrdfError::Parse {
        path: source.to_string(),
        message: e.to_string(),
    })?;
    Ok(RobotSpec {
        name: robot.name.clone(),
        links: robot.links.iter().map(link).collect(),
        joints: robot.joints.iter().map(joint).collect(),
    })
}

fn pose(p: &urdf_rs::Pose) -> PoseSpec {
    PoseSpec {
        xyz: p.xyz.0,
        rpy: p.rpy.0,
    }
}

/// A link; urdf-rs gives a link without `<inertial>` an all-zero one, which the tree reads
/// as a massless frame, as it reads no inertial.
fn link(l: &urdf_rs::Link) -> LinkSpec {
    let i = &l.inertial;
    LinkSpec {
        name: l.name.clone(),
        inertial: Some(InertialSpec {
            origin: pose(&i.origin),
            mass: i.mass.value,
            inertia: [
                i.inertia.ixx,
                i.inertia.ixy,
                i.inertia.ixz,
                i.inertia.iyy,
                i.inertia.iyz,
                i.inertia.izz,
            ],
        }),
    }
}

fn joint(j: &urdf_rs::Joint) -> JointSpec {
    use urdf_rs::JointType as T;
    let kind = match j.joint_type {
        T::Revolute => JointTypeSpec::Revolute,
        T::Continuous => JointTypeSpec::Continuous,
        T::Prismatic => JointTypeSpec::Prismatic,
        T::Fixed => JointTypeSpec::Fixed,
        T::Floating => JointTypeSpec::Floating,
        T::Planar => JointTypeSpec::Planar,
        T::Spherical => JointTypeSpec::Spherical,
    };
    let (damping, friction) = j
        .dynamics
        .as_ref()
        .map_or((0.0, 0.0), |d| (d.damping, d.friction));
    JointSpec {
        name: j.name.clone(),
        kind,
        origin: pose(&j.origin),
        parent: j.parent.link.clone(),
        child: j.child.link.clone(),
        axis: j.axis.xyz.0,
        limit: Some(LimitSpec {
            lower: j.limit.lower,
            upper: j.limit.upper,
            effort: j.limit.effort,
            velocity: j.limit.velocity,
        }),
        damping,
        friction,
        mimic: j.mimic.as_ref().map(|m| m.joint.clone()),
    }
}

#[cfg(test)]
mod tests;

pub mod arm_file;
pub mod loop_scenario;
pub mod scenarios;
