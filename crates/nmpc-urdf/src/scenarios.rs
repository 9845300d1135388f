//! The built-in arm scenarios: arm scenario files ([`crate::arm_file`]) shipped in
//! `models/` beside the URDF they run, built into the binaries so that a name runs them
//! from anywhere. Each file's comments say why its numbers are what they are.

use crate::arm_file::{self, ArmFile, ArmFileError};

pub use crate::arm_file::ArmScenario;

pub use crate::arm_file::H;

/// The project's Panda (see the file's comment for its sources).
pub const PANDA_URDF: &str = include_str!("../../../models/panda.urdf");
/// The paper's two-link arm as a URDF (its closed form's twin).
pub const TWO_LINK_URDF: &str = include_str!("../../../models/two-link.urdf");

/// A shipped arm scenario: its file, and the URDF it names.
struct Shipped {
    /// The scenario's name (the file's `name`).
    name: &'static str,
    /// The file's path in the repository.
    path: &'static str,
    /// The file.
    text: &'static str,
    /// The URDF's path in the repository.
    urdf_path: &'static str,
    /// The URDF.
    urdf: &'static str,
}

const SHIPPED: [Shipped; 3] = [
    Shipped {
        name: "panda-tracking",
        path: "models/panda-tracking.toml",
        text: include_str!("../../../models/panda-tracking.toml"),
        urdf_path: "models/panda.urdf",
        urdf: PANDA_URDF,
    },
    Shipped {
        name: "panda-point-to-point",
        path: "models/panda-point-to-point.toml",
        text: include_str!("../../../models/panda-point-to-point.toml"),
        urdf_path: "models/panda.urdf",
        urdf: PANDA_URDF,
    },
    Shipped {
        name: "paper-integral-limited",
        path: "models/paper-integral-limited.toml",
        text: include_str!("../../../models/paper-integral-limited.toml"),
        urdf_path: "models/two-link.urdf",
        urdf: TWO_LINK_URDF,
    },
];

fn shipped(name: &str) -> Option<&'static Shipped> {
    SHIPPED.iter().find(|s| s.name == name)
}

/// The built-in arm scenarios' names and descriptions.
pub fn builtins() -> Vec<(&'static str, String)> {
    SHIPPED
        .iter()
        .map(|s| {
            let desc = ArmFile::parse(s.text, s.path)
                .map(|f| f.description)
                .unwrap_or_else(|e| format!("(invalid: {e})"));
            (s.name, desc)
        })
        .collect()
}

/// Whether `name` is a built-in arm scenario.
pub fn is_builtin(name: &str) -> bool {
    shipped(name).is_some()
}

/// The shipped file of the built-in arm scenario `name`, parsed.
pub fn builtin_file(name: &str) -> Option<Result<ArmFile, ArmFileError>> {
    shipped(name).map(|s| ArmFile::parse(s.text, s.path))
}

/// The built-in arm scenario `name`, or `None` when there is none of that name.
pub fn builtin(name: &str) -> Option<Result<ArmScenario, ArmFileError>> {
    let s = shipped(name)?;
    Some(ArmFile::parse(s.text, s.path).and_then(|f| from_shipped(&f, name)))
}

/// `file` (a built-in's file, perhaps changed: a test's variant) on the built-in `name`'s
/// URDF.
pub fn from_shipped(file: &ArmFile, name: &str) -> Result<ArmScenario, ArmFileError> {
    let s = shipped(name).expect("a built-in arm scenario's name");
    arm_file::build(file, s.path, s.urdf, s.urdf_path)
}
